"""Controllers of the simulated hopper: one interface, the PD baseline, plan following and
the online BVP controller and the library controller built on it."""

from .base import Controller, Observation
from .bvp_controller import BVPController, BVPControllerConfig
from .library_controller import LibraryController, LibraryControllerConfig
from .liftoff_shift import LiftoffShiftPlanner
from .pd import PDController, PDGains
from .plans import FlightPlanRef, SampledPlan, StancePlan
from .tracking import FeedbackGains, PlanTracker, TrackingConfig

__all__ = [
    "Controller",
    "Observation",
    "PDController",
    "PDGains",
    "PlanTracker",
    "TrackingConfig",
    "SampledPlan",
    "StancePlan",
    "FlightPlanRef",
    "BVPController",
    "BVPControllerConfig",
    "LibraryController",
    "LibraryControllerConfig",
    "LiftoffShiftPlanner",
    "FeedbackGains",
]

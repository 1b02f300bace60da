"""Controllers of the simulated hopper: one interface, the PD baseline and the online BVP."""

from .base import Controller, Observation
from .bvp_controller import BVPController, BVPControllerConfig, FeedbackGains
from .pd import PDController, PDGains

__all__ = [
    "Controller",
    "Observation",
    "PDController",
    "PDGains",
    "BVPController",
    "BVPControllerConfig",
    "FeedbackGains",
]

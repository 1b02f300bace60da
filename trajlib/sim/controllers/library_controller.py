"""Library controller: fly precomputed stance plans from a trajectory source (issue 11).

At each touchdown it asks a *trajectory source* for the stance plan from the measured
touchdown state; at each liftoff it plans the flight leg swing in closed form from the
measured state (:meth:`PlanTracker.closed_form_flight`, as the online BVP controller).
The source is anything with the interface of :meth:`trajlib.StanceLookup.query`:
``query(point, dpsi0=, psi0=, liftoff_shift=) -> LookupResult``, so the in-process
:class:`trajlib.StanceLookup` and the HTTP client ``client.http.ServiceLookup`` are
interchangeable. trajlib does not import the client: the source is injected, and so are
the client's exception classes (``source_errors``), each with the fallback cause it
counts as.

Between contact changes it is a :class:`PlanTracker`: the same tracking feedback,
friction-cone clip and feasibility guard as the online BVP controller.

**Attitude.** ψ is regulated through the liftoff angle exactly as in the online BVP
controller, with the same search (:class:`LiftoffShiftPlanner`): δ is passed to the
source as ``liftoff_shift``, which the lookup's boundary-exact correction applies to the
interpolated plan (the library has no δ axis), and the guard's re-plan loop
(δ, δ/2, 0; :func:`first_safe_plan`) asks the source again with the smaller shift.

**Fallbacks, in order**, per touchdown and per shift tried:

1. the source refuses or fails: the point is outside the grid (``outside_grid``), its
   cell has a failed corner (``unconverged_cell``), the answer is infeasible
   (``infeasible``: the source raised ``InfeasibleCellError`` or answered
   ``feasible=False``), the point is not a valid problem (``invalid_point``), or one of
   the injected ``source_errors`` (e.g. ``unreachable``, ``deadline`` for a timeout), or
   the answer came later than ``deadline`` (``deadline``) → the online solve
   (:func:`trajlib.solve_stance` of the same problem, as the online BVP controller;
   after ``unreachable``, ``deadline`` or another source error the source is not asked
   again at this touchdown);
2. the online solve fails too (``online_failed``) → the Raibert PD
   (:class:`PDController`) for the rest of that stance.

Every touchdown records where its plan came from (``plan_source``: 0 library, 1 online,
2 PD) and the latency of the query or solve that made it (``source_time``, s; the
tracker's ``solve_time`` is the whole phase change: δ search, query, guard and sampling);
:meth:`LibraryController.summary` counts the plans by source and the fallbacks by cause.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ...library.container import StanceLibrary
from ...library.lookup import (
    InfeasibleCellError,
    OutsideGridError,
    UnconvergedCellError,
)
from ...model.boundary import TouchdownState
from ...model.errors import ParameterError, TrajlibError
from ...model.params import GaitTarget, HopperParams, StanceCost, check_positive
from ...planning.stance_problem import SolverOptions
from ...planning.trajectory import Trajectory
from .base import Observation
from .bvp_controller import BVPControllerConfig
from .liftoff_shift import LiftoffShiftPlanner, first_safe_plan, guard_shifts
from .pd import PDController, PDGains
from .tracking import MIN_TOUCHDOWN_SINK_SPEED, PlanTracker, StancePlan, _time_stats

__all__ = [
    "DEFAULT_DEADLINE",
    "DEFAULT_LIBRARY_RHO_U",
    "PLAN_SOURCES",
    "FALLBACK_CAUSES",
    "LibraryControllerConfig",
    "LibraryController",
    "source_axis_names",
]

# s: longest wait for a stance plan from the source. The simulator waits for the answer
# (simulated time stands still), so the deadline is a budget on wall time, not physics:
# 10 ms is 5x the 2 ms target for the median answer through HTTP and below the
# median online solve (15 ms), so a missed deadline still leaves the fallback useful.
DEFAULT_DEADLINE = 0.01
DEFAULT_LIBRARY_RHO_U = 1e4  # 1/s², the effort weight of the embedded default library
PLAN_SOURCES = ("library", "online", "pd")  # codes 0, 1, 2 of ``plan_source``
FALLBACK_CAUSES = (
    "outside_grid",
    "unconverged_cell",
    "infeasible",
    "invalid_point",
    "unreachable",
    "deadline",
    "source_error",
    "online_failed",
)
# causes after which the source is not asked again at the same touchdown
_SOURCE_DOWN = ("unreachable", "deadline", "source_error")
# touchdown quantities a library axis may name
_POINT_INPUTS = ("gamma", "dx", "dy", "dl", "dpsi0")


@dataclass(frozen=True)
class LibraryControllerConfig(BVPControllerConfig):
    """Options of the library controller: those of :class:`BVPControllerConfig` and these.

    The inherited ``convention``, ``cost``, ``solver``, ``free_time`` and ``stance_time``
    define the online fallback solve; they should be the library's own problem
    (:meth:`from_library`). The attitude fields (``attitude``, ``attitude_gain``,
    ``max_liftoff_shift``, ``psi_d``) set the liftoff-angle shift.

    Attributes
    ----------
    deadline : float
        Longest wait for the source's answer, s; a later answer is discarded and counted
        as ``deadline``. Give the HTTP client the same timeout.
    require_feasible : bool
        Fall back on an answer with ``feasible=False`` (cause ``infeasible``).
    pd_gains : PDGains
        The PD of the last fallback.
    cost : StanceCost
        Default: the embedded default library's (ρ_u = 1e4, free time).
    """

    cost: StanceCost = field(default_factory=lambda: StanceCost(rho_u=DEFAULT_LIBRARY_RHO_U))
    deadline: float = DEFAULT_DEADLINE  # s
    require_feasible: bool = True
    pd_gains: PDGains = field(default_factory=PDGains)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive("deadline", self.deadline)

    @classmethod
    def from_library(cls, library: StanceLibrary, **options) -> LibraryControllerConfig:
        """The config whose online fallback solves ``library``'s own problem.

        Parameters
        ----------
        library : StanceLibrary
        **options
            Any other field (e.g. ``deadline``), or one of these to override.
        """
        spec = library.grid_spec
        fields = ("w_l", "w_gamma", "rho_u", "rho_t")
        cost = {k: spec["cost"][k] for k in fields if k in spec["cost"]}
        own = {
            "convention": library.convention,
            "cost": StanceCost(**cost),
            "solver": SolverOptions(**spec["solver"]),
        }
        return cls(**(own | options))


def source_axis_names(source) -> tuple[str, ...]:
    """The axis names of a trajectory source, in its order.

    :class:`trajlib.StanceLookup` has them as ``names``; the HTTP client in its
    ``library_info()["axes"]``.
    """
    names = getattr(source, "names", None)
    if names is None:
        names = [a["name"] for a in source.library_info()["axes"]]
    return tuple(names)


@dataclass(frozen=True)
class _Plan:
    """One stance plan for one shift: where it came from and what it cost."""

    trajectory: Trajectory | None  # None: no plan (PD)
    source: str  # of PLAN_SOURCES
    cause: str | None  # why the library's plan was not used
    latency: float  # s, of the query or solve that made it


class _NoPlan(Exception):
    """Neither the source nor the online solve gave a stance plan: PD for the phase."""

    def __init__(self, info: dict, log: dict):
        super().__init__("no stance plan")
        self.info, self.log = info, log


class LibraryController(PlanTracker):
    """Fly stance plans served by a trajectory source, with fallbacks (module docstring).

    Parameters
    ----------
    source : object
        ``query(point, dpsi0=, psi0=, liftoff_shift=) -> LookupResult`` and either
        ``names`` or ``library_info()``: :class:`trajlib.StanceLookup` or
        ``client.http.ServiceLookup``.
    params : HopperParams, optional
        The controller's model; it should be the library's.
    gait : GaitTarget, optional
        Should be the library's liftoff target (its ``gait_dx``, ``gait_apex``).
    config : LibraryControllerConfig, optional
    source_errors : mapping of exception class to str, optional
        Further exceptions of the source and the cause each counts as (checked in
        order, so list subclasses first), e.g. ``{ServiceUnreachable: "unreachable",
        ServiceTimeout: "deadline", ServiceError: "source_error"}``.

    Raises
    ------
    ParameterError
        A cause not in :data:`FALLBACK_CAUSES`, or a source axis the controller cannot
        fill from a touchdown (it knows :data:`_POINT_INPUTS`).
    """

    name = "library"

    def __init__(
        self,
        source,
        params: HopperParams | None = None,
        gait: GaitTarget | None = None,
        config: LibraryControllerConfig | None = None,
        *,
        source_errors: Mapping[type, str] | None = None,
    ):
        super().__init__(params, gait, config or LibraryControllerConfig())
        self.source = source
        self.source_errors = tuple((source_errors or {}).items())
        for _, cause in self.source_errors:
            if cause not in FALLBACK_CAUSES:
                raise ParameterError("source_errors", cause, f"must be one of {FALLBACK_CAUSES}")
        self.axis_names = source_axis_names(source)
        unknown = [n for n in self.axis_names if n not in _POINT_INPUTS]
        if unknown:
            raise ParameterError("source axes", unknown, f"must be among {_POINT_INPUTS}")
        self._shifts = LiftoffShiftPlanner(self.p, self.gait, self.cfg, self.target_angle)
        self._pd = PDController(self.p, self.gait, self.cfg.pd_gains)
        self._pd_phase = False
        self._warm = None
        self.sources: Counter = Counter()
        self.fallbacks: Counter = Counter()

    # --- planning ---------------------------------------------------------------------

    def point(self, td: TouchdownState, dpsi: float) -> dict[str, float]:
        """The source's query point of a touchdown (its axes only)."""
        dl = td.dy * math.cos(td.gamma) - td.dx * math.sin(td.gamma)
        values = {"gamma": td.gamma, "dx": td.dx, "dy": td.dy, "dl": dl, "dpsi0": dpsi}
        return {n: float(values[n]) for n in self.axis_names}

    def _ask_source(self, point: dict, obs: Observation, shift: float):
        """(LookupResult or None, cause or None, latency s)."""
        t0 = time.perf_counter()
        cause = None
        result = None
        try:
            result = self.source.query(point, dpsi0=obs.dpsi, psi0=0.0, liftoff_shift=shift)
        except OutsideGridError:
            cause = "outside_grid"
        except UnconvergedCellError:
            cause = "unconverged_cell"
        except InfeasibleCellError:
            cause = "infeasible"
        except Exception as exc:  # the injected classes first, then trajlib's own
            cause = next((c for cls, c in self.source_errors if isinstance(exc, cls)), None)
            if cause is None and isinstance(exc, TrajlibError):
                cause = "invalid_point" if isinstance(exc, ParameterError) else "source_error"
            if cause is None:
                raise
        latency = time.perf_counter() - t0
        if cause is None and latency > self.cfg.deadline:
            cause = "deadline"
        if cause is None and self.cfg.require_feasible and not result.feasible:
            cause = "infeasible"
        return result, cause, latency

    def _plan_at(self, td: TouchdownState, obs: Observation, shift: float, down: list) -> _Plan:
        """The plan for one shift: the source's, else the online solve's, else none."""
        cause = down[0] if down else None
        if cause is None:
            result, cause, latency = self._ask_source(self.point(td, obs.dpsi), obs, shift)
            if cause is None:
                return _Plan(result.trajectory, "library", None, latency)
            if cause in _SOURCE_DOWN:
                down.append(cause)
        t0 = time.perf_counter()
        try:
            sol = self._shifts.solve(td, obs, shift, self._warm)
            ok = sol.success
        except TrajlibError:  # e.g. a touchdown that is no valid problem
            sol, ok = None, False
        latency = time.perf_counter() - t0
        if not ok:
            return _Plan(None, "pd", cause, latency)
        self._warm = sol
        return _Plan(sol.trajectory, "online", cause, latency)

    def plan_stance(self, obs: Observation) -> StancePlan:
        """The stance plan from the source, guarded, with the fallbacks of the module docstring."""
        td = self._shifts.touchdown(obs, MIN_TOUCHDOWN_SINK_SPEED)
        shift = self._shifts.shift(td, obs)
        guard = self.cfg.feasibility_guard
        down: list = []
        chosen = first_safe_plan(
            guard_shifts(shift, guard),
            lambda d: self._plan_at(td, obs, d, down),
            (lambda pl: pl.trajectory is None or self.plan_is_safe(pl.trajectory))
            if guard
            else None,
        )
        plan = chosen.plan
        self.sources[plan.source] += 1
        if plan.cause is not None:
            self.fallbacks[plan.cause] += 1
        if plan.source == "pd":
            self.fallbacks["online_failed"] += 1
        info = {
            "fallback": int(plan.source != "library"),
            "plan_source": PLAN_SOURCES.index(plan.source),
            "source_time": plan.latency,
            "liftoff_shift": chosen.shift,
            "replans": chosen.replans,
            # NaN when the plan was not checked (guard off, or no plan: PD)
            "plan_feasible": (
                float(chosen.safe) if guard and plan.trajectory is not None else math.nan
            ),
        }
        log = {
            "source": plan.source,
            "cause": plan.cause,
            "source_time": plan.latency,
            "point": self.point(td, obs.dpsi),
            "dpsi0": obs.dpsi,
            "liftoff_shift": chosen.shift,
        }
        if plan.trajectory is None:
            raise _NoPlan(info, log)
        return StancePlan(plan.trajectory, info, log)

    # --- contact changes and the PD fallback --------------------------------------------

    def on_touchdown(self, obs: Observation) -> dict:
        self._pd.on_touchdown(obs)
        self._pd_phase = False
        late = self._late(obs)  # the tracker's record of it is lost when no plan is made
        t0 = time.perf_counter()
        try:
            return super().on_touchdown(obs)
        except _NoPlan as none:
            elapsed = time.perf_counter() - t0
            self.plan, self._pd_phase = None, True
            self.solves.append({"kind": "stance", "t": obs.t, "time": elapsed} | none.log)
            return late | none.info | {"solve_time": elapsed}

    def on_liftoff(self, obs: Observation) -> dict:
        self._pd.on_liftoff(obs)  # keeps its stance time and target current
        self._pd_phase = False
        return super().on_liftoff(obs)

    def command(self, obs: Observation) -> tuple[float, float]:
        if self._pd_phase:
            return self._pd.command(obs)
        return super().command(obs)

    def summary(self) -> dict:
        stance = [s for s in self.solves if s["kind"] == "stance"]
        by_source = {
            src: _time_stats([s["source_time"] for s in stance if s["source"] == src])
            for src in PLAN_SOURCES
        }
        return super().summary() | {
            "plan_sources": {k: int(self.sources.get(k, 0)) for k in PLAN_SOURCES},
            "fallbacks": {k: int(self.fallbacks.get(k, 0)) for k in FALLBACK_CAUSES},
            "source_time": by_source,
            "max_abs_liftoff_shift": float(
                np.max(np.abs([s["liftoff_shift"] for s in stance])) if stance else 0.0
            ),
        }

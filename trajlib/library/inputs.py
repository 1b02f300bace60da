"""The inputs of a library entry, and the stance problem they define.

A library is a grid over some inputs of the stance problem (its axes); the other inputs
are constants of the library or take their defaults. This module is the one place that
maps a full set of inputs to boundary conditions and to a :class:`~trajlib.StanceProblem`,
so that the build job, the lookup's boundary correction and the service's online solves
agree on what an entry means.

Touchdown velocity: ``dl`` (leg-length rate at l = l0) or ``dy`` (vertical CoM speed) is
given; with x = −l sin γ, y = l cos γ at l = l0, ẏ = (l̇ + ẋ sin γ) / cos γ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..model.boundary import StanceBoundary, TouchdownState, stance_boundary_arrays
from ..model.errors import ParameterError
from ..model.params import GaitTarget, HopperParams, StanceCost
from ..planning.stance_problem import AttitudeTarget, SolverOptions, StanceProblem

__all__ = [
    "InputSpec",
    "STANCE_INPUTS",
    "touchdown_dy",
    "problem_from_inputs",
    "boundary_arrays_from_inputs",
    "with_defaults",
    "solver_options",
]


@dataclass(frozen=True)
class InputSpec:
    """One input of the stance problem that a grid can vary.

    Attributes
    ----------
    units : str
    description : str
    default : float or None
        Value when neither an axis nor a constant; ``None`` means 'must be given' (or,
        for ``T``, a free final time).
    """

    units: str
    description: str
    default: float | None = None


STANCE_INPUTS: dict[str, InputSpec] = {
    "gamma": InputSpec("rad", "leg angle from the vertical at touchdown"),
    "dx": InputSpec("m/s", "forward CoM speed at touchdown"),
    "dl": InputSpec("m/s", "leg-length rate at touchdown (< 0); give this or dy"),
    "dy": InputSpec("m/s", "vertical CoM speed at touchdown (< 0); give this or dl"),
    "gait_dx": InputSpec("m/s", "liftoff target: forward speed", GaitTarget().dx),
    "gait_apex": InputSpec("m", "liftoff target: apex height of the CoM", GaitTarget().apex),
    "T": InputSpec("s", "fixed stance duration; absent means a free final time"),
    "psi_T": InputSpec("rad", "attitude target: body angle at liftoff relative to touchdown", 0.0),
    "dpsi_T": InputSpec("rad/s", "attitude target: body rate at liftoff", 0.0),
    "dpsi0": InputSpec("rad/s", "body rate at touchdown", 0.0),
}


def touchdown_dy(inputs: dict) -> np.ndarray:
    """Vertical CoM speed at touchdown, m/s, from ``dy`` or from ``dl`` (vectorised)."""
    if "dy" in inputs:
        return np.asarray(inputs["dy"], dtype=float)
    gamma = np.asarray(inputs["gamma"], dtype=float)
    return (np.asarray(inputs["dl"], dtype=float) + inputs["dx"] * np.sin(gamma)) / np.cos(gamma)


def with_defaults(inputs: dict) -> dict:
    """``inputs`` completed with the defaults of :data:`STANCE_INPUTS`."""
    out = {k: v.default for k, v in STANCE_INPUTS.items() if v.default is not None}
    out.update(inputs)
    return out


def boundary_arrays_from_inputs(
    inputs: dict, params: HopperParams, convention: str, liftoff_shift=0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Touchdown and liftoff flat states, each (6, m), of m input sets (arrays of shape (m,)).

    See :func:`trajlib.model.boundary.stance_boundary_arrays`; inputs are not validated.
    """
    v = with_defaults(inputs)
    return stance_boundary_arrays(
        v["gamma"],
        v["dx"],
        touchdown_dy(v),
        params,
        v["gait_dx"],
        v["gait_apex"],
        convention,
        liftoff_shift,
    )


def problem_from_inputs(
    inputs: dict[str, float],
    params: HopperParams,
    cost: StanceCost,
    convention: str,
    attitude: bool,
    liftoff_shift: float = 0.0,
) -> StanceProblem:
    """The stance problem of one full set of inputs.

    Parameters
    ----------
    inputs : dict of str to float
        Problem inputs by :data:`STANCE_INPUTS` name; missing ones take their defaults.
    params : HopperParams
    cost : StanceCost
    convention : {"consistent", "paper"}
    attitude : bool
        Add the attitude target (``psi_T``, ``dpsi_T``).
    liftoff_shift : float
        δ in the liftoff angle γ_lo = −γ_td + δ, rad.

    Raises
    ------
    trajlib.ParameterError
        If the inputs are not a valid problem (e.g. ẏ ≥ 0, an apex below the leg).
    """
    v = with_defaults(inputs)
    for name in ("gamma", "dx"):
        if name not in v:
            raise ParameterError(name, None, "must be given (an axis or a constant)")
    if "dl" not in v and "dy" not in v:
        raise ParameterError("dl", None, "or `dy` must be given (an axis or a constant)")
    touchdown = TouchdownState(v["gamma"], v["dx"], float(touchdown_dy(v)))
    gait = GaitTarget(dx=v["gait_dx"], apex=v["gait_apex"])
    start, end = stance_boundary_arrays(
        touchdown.gamma,
        touchdown.dx,
        touchdown.dy,
        params,
        gait.dx,
        gait.apex,
        convention,
        liftoff_shift,
    )
    boundary = StanceBoundary(start, end, convention)
    target = AttitudeTarget(v["psi_T"], v["dpsi_T"]) if attitude else None
    return StanceProblem(boundary, params, cost, T=v.get("T"), attitude=target, dpsi0=v["dpsi0"])


def solver_options(solver: dict, time_limit: float | None = None) -> SolverOptions:
    """:class:`SolverOptions` from a grid spec's ``solver`` table, optionally time-capped (s)."""
    opts = SolverOptions(**solver)
    if time_limit is None:
        return opts
    return replace(opts, time_limit=min(opts.time_limit, time_limit))

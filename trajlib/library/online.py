"""Online solves standing in for the library: its own problem, solved at any point.

:func:`solve_point` builds the library's stance problem at a point (its cost, convention
and solver settings, through :mod:`.inputs`), solves it with :func:`trajlib.solve_stance`
and answers like the lookup (:func:`.answer.serve_nodes`), with ``source="solver"``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..model.errors import ParameterError
from ..model.params import StanceCost, real
from ..planning.bvp import solve_stance
from ..planning.trajectory import derived_channels
from .answer import StanceAnswer, sample_times, serve_nodes
from .inputs import problem_from_inputs, solver_options
from .results import OnlineSolveError
from .schema import ERROR_CHANNELS, MARGIN_NAMES

if TYPE_CHECKING:
    from .lookup import StanceLookup

__all__ = ["solve_point"]


def solve_point(
    look: StanceLookup,
    point,
    *,
    time_limit: float | None = None,
    samples: int | None = None,
    times=None,
    channels=None,
    psi0=0.0,
    dpsi0=None,
    liftoff_shift=0.0,
) -> StanceAnswer:
    """Solve the library's problem at one point online, answered like :meth:`answer`.

    For points the library cannot answer (outside the grid, a failed cell). The point
    need not lie in the grid, but it must be a valid problem. The answer has
    ``source="solver"``, no cell and no error estimate (the solver's own tolerance
    holds).

    Parameters
    ----------
    point : mapping or array_like, shape (d,)
    time_limit : float, optional
        Wall-clock cap on the solve, s; default the library's solver setting.
    samples, times, channels, psi0, dpsi0, liftoff_shift : see :meth:`answer`

    Raises
    ------
    ParameterError
        Invalid inputs (the message names the field).
    OnlineSolveError
        The solve did not converge (including running out of time).
    """
    names = look._channel_names(channels)
    x = look.as_points(point)
    if x.shape[0] != 1:
        raise ParameterError("point", x.shape, "is expected to be one point")
    psi0 = look._per_point("psi0", psi0, 1)
    shift = float(look._per_point("liftoff_shift", liftoff_shift, 1)[0])
    rate0 = look._dpsi0(x, dpsi0)
    if time_limit is not None:
        time_limit = real("time_limit", time_limit)
    inputs = {**look._inputs(x), "dpsi0": rate0}
    spec = look.library.grid_spec
    problem = problem_from_inputs(
        {k: float(np.asarray(v).ravel()[0]) for k, v in inputs.items()},
        look.params,
        StanceCost(**spec["cost"]),
        look._convention,
        look._attitude,
        shift,
    )
    sol = solve_stance(problem, solver_options(spec["solver"], time_limit))
    if not sol.success:
        raise OnlineSolveError(
            f"the online solve at {dict(zip(look.names, x[0].tolist(), strict=True))} "
            f"did not converge ({sol.status.name}: {sol.message}).",
            sol.status,
            sol.message,
        )
    T = np.array([sol.duration])
    backend = sol.trajectory.backend
    flat = backend.flat(look.s)[None]  # (1, 2, 4, N)
    att = backend.attitude(look.s)
    d_t = np.moveaxis(flat / T[:, None, None, None] ** np.arange(4)[:, None], 0, 2)
    acc = derived_channels("stance", d_t, 0.0, 0.0, look.params, ("ddpsi", "dddpsi"))
    drift = rate0[0] * T[0]
    psi_own = np.stack([att[0] - drift * look.s, att[1] - drift, acc["ddpsi"][0] * T[0] ** 2])[None]
    return serve_nodes(
        look.s,
        T,
        flat,
        psi_own,
        acc["dddpsi"] * T[0] ** 3,
        look.params,
        names,
        psi0=psi0,
        dpsi0=rate0,
        s=sample_times(look.s, T, samples, times),
        uniform_samples=times is None,
        cell=None,
        cell_feasible=np.ones(1, dtype=bool),
        cell_margins={k: np.full(1, np.nan) for k in MARGIN_NAMES},
        error=np.full((1, len(ERROR_CHANNELS)), np.nan),
        source="solver",
    )

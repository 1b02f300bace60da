"""The service layer: request models in, encoded answers out, on the library held now.

Plain functions over :class:`~server.state.LoadedLibrary` and trajlib's lookup; the
routers only call these. Answers are encoded once, with orjson straight from the lookup's
NumPy arrays (no per-sample Python objects).
"""

from __future__ import annotations

import numpy as np
import orjson

import trajlib as tl
from client.arrays import ARRAYS, pack
from client.protocol import JSON

from .problems import ProblemError
from .state import LoadedLibrary

__all__ = [
    "encode",
    "render",
    "wants_arrays",
    "stance",
    "stance_batch",
    "flight",
    "online_fallback_allowed",
]

_ORJSON = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def encode(body: dict) -> bytes:
    """JSON bytes of an answer; NumPy arrays are written directly (NaN becomes null)."""
    return orjson.dumps(body, option=_ORJSON)


def render(body: dict, accept: str | bytes | None) -> tuple[bytes, str]:
    """The answer's bytes and media type for a request's ``Accept`` header: the binary
    layout of :mod:`client.arrays` where it asks for it (:func:`wants_arrays`), else JSON."""
    if wants_arrays(accept):
        return pack(body, dumps=encode), ARRAYS
    return encode(body), JSON


def wants_arrays(accept: str | bytes | None) -> bool:
    """Whether an ``Accept`` header lists the binary layout (:data:`client.arrays.ARRAYS`)
    with a non-zero quality; anything else gets JSON."""
    if not accept:
        return False
    if isinstance(accept, bytes):
        accept = accept.decode("latin-1")
    for item in accept.split(","):
        media, *params = (part.strip() for part in item.split(";"))
        if media.lower() != ARRAYS:
            continue
        q = next((p[2:] for p in params if p.lower().startswith("q=")), "1")
        try:
            return float(q) > 0
        except ValueError:
            return False
    return False


def _point(lib: LoadedLibrary, point) -> list[float]:
    return [getattr(point, a.name) for a in lib.axes]


def _margins(margins: dict[str, np.ndarray], i: int | None = None) -> dict:
    if i is None:
        return {k: np.ascontiguousarray(v) for k, v in margins.items()}
    return {k: float(v[i]) for k, v in margins.items()}


def _units(names) -> dict[str, str]:
    return {c: tl.CHANNEL_UNITS[c] for c in names}


def online_fallback_allowed(exc: Exception, require_feasible: bool) -> bool:
    """Whether an online solve may stand in for a library answer that failed with ``exc``.

    A failed cell, or an infeasible one when only feasible answers are wanted. (Points
    outside the grid do not reach the lookup: the schema bounds them; /v1/stance/solve
    takes them.)
    """
    if isinstance(exc, tl.OutsideGridError | tl.UnconvergedCellError):
        return True
    return require_feasible and isinstance(exc, tl.InfeasibleCellError)


def stance_answer_body(lib: LoadedLibrary, a: tl.StanceAnswer, include_nodes: bool) -> dict:
    """The JSON body of a one-point answer."""
    names = tuple(a.channels)
    body = {
        "source": a.source,
        "constrained": lib.constrained and a.source == "library",
        "checksum": lib.checksum,
        "units": _units(names),
        "duration": float(a.duration[0]),
        "cell": None if a.cell is None else a.cell[0].tolist(),
        "feasible": bool(a.feasible[0]),
        "margins": _margins(a.margins, 0),
        "cell_margins": _margins(a.cell_margins, 0),
        "error_estimate": a.error_estimate(0),
        "t": np.ascontiguousarray(a.t[0]),
        "channels": {c: np.ascontiguousarray(v[0]) for c, v in a.channels.items()},
    }
    if include_nodes:
        body["nodes"] = {
            "s": a.s_nodes,
            "flat": np.ascontiguousarray(a.flat_nodes[0]),
            "psi": np.ascontiguousarray(a.psi_nodes[0]),
            "psi0": float(a.psi0[0]),
        }
    return body


def _options(q) -> dict:
    """The lookup options of a one-point query."""
    return {
        "samples": q.samples,
        "times": q.times,
        "channels": q.channels,
        "psi0": q.psi0,
        "dpsi0": q.dpsi0,
        "liftoff_shift": q.liftoff_shift,
    }


def stance(lib: LoadedLibrary, q) -> tl.StanceAnswer:
    """The library's answer to a one-point query (raises trajlib's lookup errors)."""
    return lib.lookup.answer(
        [_point(lib, q.point)], require_feasible=q.require_feasible, **_options(q)
    )


def stance_online(lib: LoadedLibrary, q, time_limit: float) -> tl.StanceAnswer:
    """An online solve standing in for the library (runs in a worker thread)."""
    a = lib.lookup.solve(_point(lib, q.point), time_limit=time_limit, **_options(q))
    if q.require_feasible and not bool(a.feasible[0]):
        failing = {k: float(v[0]) for k, v in a.margins.items() if v[0] < 0}
        raise ProblemError(
            "infeasible",
            f"the online solution misses a margin on its samples ({failing}); "
            "require_feasible is set.",
        )
    return a


def stance_batch(lib: LoadedLibrary, q) -> dict:
    """The answer body of a batch query, one vectorised lookup for every point."""
    qs = q.queries
    points = np.array([_point(lib, p.point) for p in qs])
    dpsi0 = [p.dpsi0 for p in qs]
    a = lib.lookup.answer(
        points,
        samples=q.samples,
        times=q.times,
        channels=q.channels,
        psi0=np.array([p.psi0 for p in qs]),
        dpsi0=None if all(d is None for d in dpsi0) else _fill_dpsi0(lib, dpsi0),
        liftoff_shift=np.array([p.liftoff_shift for p in qs]),
        require_feasible=q.require_feasible,
    )
    names = tuple(a.channels)
    nodes = (
        {
            "s": a.s_nodes,
            "flat": np.ascontiguousarray(a.flat_nodes),
            "psi": np.ascontiguousarray(a.psi_nodes),
            "psi0": np.ascontiguousarray(a.psi0),
        }
        if q.include_nodes
        else None
    )
    return {
        "nodes": nodes,
        "source": "library",
        "constrained": lib.constrained,
        "checksum": lib.checksum,
        "units": _units(names),
        "duration": np.ascontiguousarray(a.duration),
        "cell": np.ascontiguousarray(a.cell),
        "feasible": np.ascontiguousarray(a.feasible),
        "margins": _margins(a.margins),
        "cell_margins": _margins(a.cell_margins),
        "error_estimate": {
            ch: np.ascontiguousarray(a.error[:, j]) for j, ch in enumerate(tl.ERROR_CHANNELS)
        },
        "t": np.ascontiguousarray(a.t),
        "channels": {c: np.ascontiguousarray(v) for c, v in a.channels.items()},
    }


def _fill_dpsi0(lib: LoadedLibrary, values: list) -> np.ndarray:
    default = float(lib.library.constants.get("dpsi0", 0.0))
    return np.array([default if v is None else v for v in values])


def flight(lib: LoadedLibrary, q) -> bytes:
    """The encoded closed-form flight plan from a liftoff state."""
    p = lib.library.params
    c = lib.library.constants
    gait = (
        tl.GaitTarget(q.gait.dx, q.gait.apex)
        if q.gait is not None
        else tl.GaitTarget(
            c.get("gait_dx", tl.STANCE_INPUTS["gait_dx"].default),
            c.get("gait_apex", tl.STANCE_INPUTS["gait_apex"].default),
        )
    )
    lo = q.liftoff
    liftoff = tl.LiftoffState(lo.gamma, lo.dgamma, lo.dx, lo.dy, lo.ddgamma, lo.y)
    gamma_d = q.gamma_d
    if gamma_d is None:
        gamma_d = float(
            tl.target_angle(lo.dx, gait.dx, p.stance_half_period, p, k_dx=tl.FOOT_PLACEMENT_GAIN)
        )
    dpsi0 = 0.0 if q.dpsi0 is None else q.dpsi0
    plan = tl.plan_flight(liftoff, gamma_d, p, psi0=q.psi0, dpsi0=dpsi0)
    traj = plan.trajectory
    if q.times is not None:
        t = np.asarray(q.times, dtype=float)
    else:
        t = traj.uniform_times(q.samples or tl.DEFAULT_SAMPLES)
    names = tuple(q.channels) if q.channels else tl.CHANNELS
    ch = traj.evaluate(t, names)
    return encode(
        {
            "source": "closed-form",
            "checksum": lib.checksum,
            "units": _units(names),
            "duration": float(plan.duration),
            "gamma_d": float(gamma_d),
            "touchdown": {
                "gamma": plan.touchdown.gamma,
                "dx": plan.touchdown.dx,
                "dy": plan.touchdown.dy,
            },
            "dgamma_td": float(plan.dgamma_td),
            "t": t,
            "channels": {k: np.ascontiguousarray(v) for k, v in ch.items()},
        }
    )

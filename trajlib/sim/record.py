"""The record of a simulation run: rows of state and input, events, and its NPZ file."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.dynamics import stance_rhs
from ..model.errors import ParameterError
from ..model.params import HopperParams
from .phases import (
    FLIGHT_DIM,
    PHASE_CODES,
    Terrain,
    stance_forces,
)

__all__ = [
    "RECORD_SCHEMA_VERSION",
    "SimRecord",
    "record_channels",
]

RECORD_SCHEMA_VERSION = 1
# arrays a schema-1 file may lack (older runs): loaded as None, in this order
_OPTIONAL_ARRAYS = ("measured_gamma", "u_command", "actuation")


@dataclass
class SimRecord:
    """Everything a run produced.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Row times, s. Around a contact change there are two rows at the event time: the
        state before the reset (old phase) and after it (new phase).
    phase : ndarray of int, shape (n,)
        Phase code per row (:data:`trajlib.sim.phases.PHASE_CODES`).
    state : ndarray, shape (n, 8)
        Continuous state per row, in its phase's layout (stance rows padded with 0).
    u : ndarray, shape (n, 2)
        Input [F_act (N), τ (N·m)] applied over the step that starts at the row,
        actuator noise included.
    events : list of dict
        ``kind``, ``t``, ``row`` (first row of the new phase, or the row before a
        marker), ``state`` (located state before the reset, length 8) and the numbers
        the controller returned.
    failure : dict or None
        ``reason`` (one of :data:`FAILURE_REASONS`), ``t`` and ``phase``.
    meta : dict
        Parameters, configuration, noise, seed, controller summary, wall time.
    measured_gamma : ndarray, shape (n,), optional
        The leg angle as the controller read it (measurement noise included), rad; NaN on
        the located event rows, which are never measured.
    u_command : ndarray, shape (n, 2), optional
        The input the controller asked for (actuator noise included), before the plant's
        limits (:func:`trajlib.sim.phases.actuate`); ``u`` is what was applied.
    actuation : ndarray of int8, shape (n,), optional
        Per row, the sum of the :data:`trajlib.sim.phases.ACTUATION_FLAGS` bits that acted
        on the input (0: applied as commanded).
    """

    t: np.ndarray
    phase: np.ndarray
    state: np.ndarray
    u: np.ndarray
    events: list
    failure: dict | None
    meta: dict
    measured_gamma: np.ndarray | None = None
    u_command: np.ndarray | None = None
    actuation: np.ndarray | None = None

    @property
    def params(self) -> HopperParams:
        return HopperParams(**self.meta["params"])

    @property
    def hops(self) -> int:
        return sum(1 for e in self.events if e["kind"] == "liftoff")

    def events_of(self, kind: str) -> list:
        return [e for e in self.events if e["kind"] == kind]

    @property
    def stance(self) -> np.ndarray:
        """Which rows are in contact (the two stance phases), bool."""
        return self.phase >= PHASE_CODES["loading"]

    def channels(self) -> dict[str, np.ndarray]:
        """Every channel per row; see :func:`record_channels`."""
        return record_channels(self)

    def save(self, path) -> Path:
        """Write an NPZ file (schema :data:`RECORD_SCHEMA_VERSION`)."""
        path = Path(path)
        keys = sorted({k for e in self.events for k in e} - {"kind", "state"})
        ev = {f"event_{k}": np.array([float(e.get(k, np.nan)) for e in self.events]) for k in keys}
        np.savez_compressed(
            path,
            schema_version=np.array(RECORD_SCHEMA_VERSION),
            t=self.t,
            phase=self.phase,
            state=self.state,
            u=self.u,
            event_kind=np.array([e["kind"] for e in self.events], dtype="U16"),
            event_state=np.array([e["state"] for e in self.events]).reshape(-1, FLIGHT_DIM),
            failure=np.array(json.dumps(self.failure)),
            meta=np.array(json.dumps(self.meta)),
            **{k: getattr(self, k) for k in _OPTIONAL_ARRAYS if getattr(self, k) is not None},
            **ev,
        )
        return path

    @classmethod
    def load(cls, path) -> SimRecord:
        """Read a file written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as z:
            version = int(z["schema_version"])
            if version != RECORD_SCHEMA_VERSION:
                raise ParameterError(
                    "schema_version", version, f"is expected to be {RECORD_SCHEMA_VERSION}"
                )
            keys = [
                k[6:]
                for k in z.files
                if k.startswith("event_") and k not in ("event_kind", "event_state")
            ]
            events = []
            for i, kind in enumerate(z["event_kind"]):
                e = {"kind": str(kind), "state": z["event_state"][i].tolist()}
                for k in keys:
                    v = float(z[f"event_{k}"][i])
                    if not math.isnan(v):
                        e[k] = int(v) if k == "row" else v
                events.append(e)
            return cls(
                z["t"],
                z["phase"],
                z["state"],
                z["u"],
                events,
                json.loads(str(z["failure"])),
                json.loads(str(z["meta"])),
                *(z[k] if k in z.files else None for k in _OPTIONAL_ARRAYS),
            )


def _ground(rec: SimRecord, x_foot: np.ndarray, stance: np.ndarray) -> np.ndarray | float:
    """Ground height under the foot on stance rows (0 on flat ground), m."""
    spec = rec.meta.get("config", {}).get("terrain")
    if not spec:
        return 0.0
    terrain = Terrain(tuple(spec["edges"]), tuple(spec["heights"]))
    if terrain.flat:
        return 0.0
    return np.where(stance, [terrain.height(x) for x in x_foot], 0.0)


def record_channels(rec: SimRecord) -> dict[str, np.ndarray]:
    """Named channels per row, computed in one vectorised pass.

    Returns
    -------
    dict
        ``t`` (s), ``stance`` (bool), ``x``, ``y`` (m), ``dx``, ``dy`` (m/s), ``l`` (m),
        ``dl`` (m/s), ``ddl`` (m/s², 0 in flight), ``gamma`` (rad), ``dgamma`` (rad/s),
        ``ddgamma`` (rad/s²), ``psi`` (rad), ``dpsi`` (rad/s), ``tau`` (N·m), ``F_act``
        (N), ``F`` (total leg force, N, 0 in flight), ``grf_n``, ``grf_t`` (ground
        force, N, 0 in flight), ``x_foot`` (m, NaN in flight).
    """
    p = rec.params
    S, u = rec.state.T, rec.u.T
    st = rec.stance
    out = {"t": rec.t, "stance": st}
    with np.errstate(all="ignore"):  # flight rows are not stance states; masked below
        sd = stance_rhs(S[:4], u, p)
        F, N, T = stance_forces(S[:7], u, p)
    l = np.where(st, S[0], p.l0)
    gam = np.where(st, S[1], S[4])
    dl = np.where(st, S[2], 0.0)
    dgam = np.where(st, S[3], S[5])
    s, c = np.sin(gam), np.cos(gam)
    xf = np.where(st, S[6], np.nan)
    out["x"] = np.where(st, S[6] - l * s, S[0])
    out["y"] = np.where(st, l * c + _ground(rec, S[6], st), S[1])
    out["dx"] = np.where(st, -dl * s - l * dgam * c, S[2])
    out["dy"] = np.where(st, dl * c - l * dgam * s, S[3])
    out["l"], out["dl"] = l, dl
    out["ddl"] = np.where(st, sd[2], 0.0)
    out["gamma"], out["dgamma"] = gam, dgam
    out["ddgamma"] = np.where(st, sd[3], u[1] / p.J_leg)
    out["psi"] = np.where(st, S[4], S[6])
    out["dpsi"] = np.where(st, S[5], S[7])
    out["tau"], out["F_act"] = u[1], np.where(st, u[0], 0.0)
    out["F"] = np.where(st, F, 0.0)
    out["grf_n"], out["grf_t"] = np.where(st, N, 0.0), np.where(st, T, 0.0)
    out["x_foot"] = xf
    return out

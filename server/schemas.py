"""The HTTP schemas of the service: every request and response body, in one module.

Request models are strict (unknown fields, NaN, Infinity and out-of-range values are
refused) and carry their bounds, so the OpenAPI document states exactly what is valid.
The touchdown model is built from the library being served: its fields are the library's
axes, bounded by the grid. Response models document the answers for OpenAPI; the answers
themselves are encoded with orjson straight from NumPy arrays (see :mod:`server.service`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

import trajlib as tl

__all__ = ["Schemas", "build_schemas", "Problem", "Health", "ChannelName", "AxisBounds"]

STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)  # no "0.1" for 0.1
MAX_PSI = math.pi  # rad, |ψ0|
MAX_BODY_RATE = 50.0  # rad/s, |ψ̇0|
MAX_LIFTOFF_SHIFT = 0.5  # rad, |δ| of the liftoff angle
MAX_TIME = 10.0  # s, explicit sample times
MAX_LEG_ANGLE = 1.5  # rad, |γ| (< π/2)
MAX_LEG_RATE = 100.0  # rad/s, |γ̇| at liftoff
MAX_LEG_ACCEL = 1.0e4  # rad/s², |γ̈| at liftoff
MAX_SPEED = 20.0  # m/s, CoM speed components
MAX_HEIGHT = 10.0  # m, CoM heights and apex

NODES_DOC = (
    "the plan's node data: s (N,), the normalised-time nodes; flat (2, 4, N), d^k/ds^k of "
    "[l (m), γ (rad)], k = 0..3; psi (3, N), ψ − ψ0, dψ/ds, d²ψ/ds² (rad); psi0 (rad). "
    "A quintic Hermite on (flat[:, :3], psi) rebuilds the plan (trajlib.SampledBackend)."
)
ChannelName = Literal[tuple(tl.CHANNELS)]  # type: ignore[valid-type]


@dataclass(frozen=True)
class AxisBounds:
    """An input axis as the request schema sees it."""

    name: str
    units: str
    description: str
    low: float
    high: float


class Problem(BaseModel):
    """An RFC 9457 problem document (``application/problem+json``)."""

    type: str = Field(description="`/problems/<slug>`; the slugs are listed in docs/service.md")
    title: str
    status: int
    detail: str
    instance: str | None = Field(None, description="the request path")
    field: str | None = Field(None, description="the offending field, dotted")
    value: Any = Field(None, description="the offending value (a string if not a finite number)")
    allowed: str | None = Field(None, description="the allowed range or values")
    errors: list[dict] | None = Field(None, description="every schema violation, for 422s")
    cell: list[int] | None = Field(None, description="grid cell (lower corner) concerned")
    index: int | None = Field(None, description="position of the point in a batch")


class Health(BaseModel):
    status: Literal["alive", "ready"]
    checksum: str | None = None


def _sampling_fields(max_samples: int) -> dict:
    Time = Annotated[float, Field(ge=0.0, le=MAX_TIME)]
    return {
        "samples": (
            int | None,
            Field(
                None,
                ge=tl.MIN_SAMPLES,
                le=max_samples,
                description="uniform samples over [0, T], ends included; default the "
                "library's nodes (usually 101), served exactly",
            ),
        ),
        "times": (
            list[Time] | None,
            Field(
                None,
                min_length=1,
                max_length=max_samples,
                description="explicit sample times from touchdown (liftoff in flight), s; "
                "each must lie in [0, T]",
            ),
        ),
        "channels": (
            list[ChannelName] | None,
            Field(
                None,
                min_length=1,
                max_length=len(tl.CHANNELS),
                description="channels to return; default all",
            ),
        ),
    }


def _attitude_fields() -> dict:
    return {
        "psi0": (float, Field(0.0, ge=-MAX_PSI, le=MAX_PSI, description="body angle, rad")),
        "dpsi0": (
            float | None,
            Field(
                None,
                ge=-MAX_BODY_RATE,
                le=MAX_BODY_RATE,
                description="body rate, rad/s; default the library's",
            ),
        ),
    }


# Physical domain of each library input, in its units: (bound keyword, value) pairs.
INPUT_DOMAINS: dict[str, dict[str, float]] = {
    "gamma": {"gt": -MAX_LEG_ANGLE, "lt": MAX_LEG_ANGLE},
    "dx": {"ge": -MAX_SPEED, "le": MAX_SPEED},
    "dl": {"ge": -MAX_SPEED, "lt": 0.0},
    "dy": {"ge": -MAX_SPEED, "lt": 0.0},
    "gait_dx": {"ge": -MAX_SPEED, "le": MAX_SPEED},
    "gait_apex": {"gt": 0.0, "le": MAX_HEIGHT},
    "T": {"gt": 0.0, "le": MAX_TIME},
    "psi_T": {"ge": -MAX_PSI, "le": MAX_PSI},
    "dpsi_T": {"ge": -MAX_BODY_RATE, "le": MAX_BODY_RATE},
    "dpsi0": {"ge": -MAX_BODY_RATE, "le": MAX_BODY_RATE},
}


def _axis_field(a: AxisBounds, *, grid: bool):
    """The field of one axis: bounded by the grid, or (for online solves) by physics."""
    if grid:
        bounds = {"ge": a.low, "le": a.high}
        where = "within the library's grid"
    else:
        bounds = INPUT_DOMAINS.get(a.name, {"ge": -1e6, "le": 1e6})
        where = f"anywhere physical (the grid is [{a.low!r}, {a.high!r}])"
    return Field(
        description=f"{a.description}, {a.units}; {where}",
        json_schema_extra={"units": a.units},
        **bounds,
    )


def _channels_model(name: str, shape: str) -> type[BaseModel]:
    fields = {
        c: (list[Any] | None, Field(None, description=f"{shape}, {u}"))
        for c, u in tl.CHANNEL_UNITS.items()
    }
    return create_model(name, **fields)


@dataclass(frozen=True)
class Schemas:
    """The request and response models of one service instance."""

    Point: type[BaseModel]
    StanceQuery: type[BaseModel]
    StanceSolveQuery: type[BaseModel]
    StancePoint: type[BaseModel]
    StanceBatchQuery: type[BaseModel]
    StanceAnswer: type[BaseModel]
    StanceBatchAnswer: type[BaseModel]
    FlightQuery: type[BaseModel]
    FlightAnswer: type[BaseModel]
    LibraryInfo: type[BaseModel]


def build_schemas(axes: list[AxisBounds], *, max_batch: int, max_samples: int) -> Schemas:
    """Models for a library with these axes (bounds in the axes' units)."""
    Point = create_model(
        "Point",
        __config__=STRICT,
        __doc__=(
            "A library point: its axes (the touchdown state and, where it is an axis, the "
            "liftoff target), each within the grid. Outside it, use /v1/stance/solve."
        ),
        **{a.name: (float, _axis_field(a, grid=True)) for a in axes},
    )
    AnyPoint = create_model(
        "AnyPoint",
        __config__=STRICT,
        __doc__="A point of the library's problem anywhere in its physical domain.",
        **{a.name: (float, _axis_field(a, grid=False)) for a in axes},
    )

    def point_fields(point_model) -> dict:
        return {
            "point": (point_model, ...),
            **_attitude_fields(),
            "liftoff_shift": (
                float,
                Field(
                    0.0,
                    ge=-MAX_LIFTOFF_SHIFT,
                    le=MAX_LIFTOFF_SHIFT,
                    description="δ of the liftoff angle γ_lo = −γ_td + δ, rad",
                ),
            ),
        }

    common = {
        **_sampling_fields(max_samples),
        "require_feasible": (
            bool,
            Field(False, description="refuse (422 infeasible) instead of flagging"),
        ),
        "include_nodes": (
            bool,
            Field(False, description="also return the node data a client rebuilds the plan from"),
        ),
    }
    StancePoint = create_model("StancePoint", __config__=STRICT, **point_fields(Point))
    StanceQuery = create_model(
        "StanceQuery",
        __config__=STRICT,
        **point_fields(Point),
        **common,
        solve_online=(
            bool,
            Field(
                False,
                description="solve online (under a time limit) where the library cannot "
                "answer in its grid: a failed cell, or with require_feasible an infeasible one",
            ),
        ),
    )
    StanceSolveQuery = create_model(
        "StanceSolveQuery", __config__=STRICT, **point_fields(AnyPoint), **common
    )
    StanceBatchQuery = create_model(
        "StanceBatchQuery",
        __config__=STRICT,
        queries=(list[StancePoint], Field(min_length=1, max_length=max_batch)),
        **common,
    )
    margins = dict[str, float | None]
    answer_common = {
        "source": (Literal["library", "solver"], ...),
        "constrained": (
            bool,
            Field(description="the plan came from a library built with the path limits"),
        ),
        "checksum": (str, Field(description="SHA-256 of the library file that answered")),
        "units": (dict[str, str], Field(description="unit of every channel returned")),
    }
    StanceAnswer = create_model(
        "StanceAnswer",
        **answer_common,
        duration=(float, Field(description="stance time T, s")),
        cell=(list[int] | None, Field(description="lower corner of the grid cell; null if solved")),
        feasible=(bool, Field(description="corners feasible and served samples within limits")),
        margins=(margins, Field(description="limit − value of the served samples (>= 0 passes)")),
        cell_margins=(margins, Field(description="smallest margin over the cell's corners")),
        error_estimate=(margins, Field(description="held-out error bound of the cell")),
        t=(list[float], Field(description="sample times from touchdown, s")),
        channels=(_channels_model("StanceChannels", "per sample"), ...),
        nodes=(dict | None, Field(None, description=NODES_DOC)),
    )
    StanceBatchAnswer = create_model(
        "StanceBatchAnswer",
        **answer_common,
        duration=(list[float], Field(description="stance time per query, s")),
        cell=(list[list[int]], ...),
        feasible=(list[bool], ...),
        margins=(dict[str, list[float | None]], ...),
        cell_margins=(dict[str, list[float | None]], ...),
        error_estimate=(dict[str, list[float | None]], ...),
        t=(list[list[float]], Field(description="sample times per query, s")),
        channels=(_channels_model("StanceBatchChannels", "per query, per sample"), ...),
        nodes=(dict | None, Field(None, description="as in StanceAnswer, one per query")),
    )
    Liftoff = create_model(
        "Liftoff",
        __config__=STRICT,
        gamma=(float, Field(ge=-MAX_LEG_ANGLE, le=MAX_LEG_ANGLE, description="leg angle, rad")),
        dgamma=(float, Field(ge=-MAX_LEG_RATE, le=MAX_LEG_RATE, description="leg rate, rad/s")),
        dx=(float, Field(ge=-MAX_SPEED, le=MAX_SPEED, description="forward CoM speed, m/s")),
        dy=(float, Field(gt=0.0, le=MAX_SPEED, description="vertical CoM speed (> 0), m/s")),
        ddgamma=(
            float,
            Field(0.0, ge=-MAX_LEG_ACCEL, le=MAX_LEG_ACCEL, description="leg accel., rad/s²"),
        ),
        y=(
            float | None,
            Field(None, gt=0.0, le=MAX_HEIGHT, description="CoM height; default l0·cos γ, m"),
        ),
    )
    Gait = create_model(
        "Gait",
        __config__=STRICT,
        dx=(float, Field(ge=-MAX_SPEED, le=MAX_SPEED, description="target speed, m/s")),
        apex=(float, Field(gt=0.0, le=MAX_HEIGHT, description="target apex height, m")),
    )
    FlightQuery = create_model(
        "FlightQuery",
        __config__=STRICT,
        liftoff=(Liftoff, ...),
        gait=(Gait | None, Field(None, description="default the library's liftoff target")),
        gamma_d=(
            float | None,
            Field(
                None,
                ge=-MAX_LEG_ANGLE,
                le=MAX_LEG_ANGLE,
                description="touchdown angle, rad; default Raibert placement for the gait",
            ),
        ),
        **_attitude_fields(),
        **_sampling_fields(max_samples),
    )
    FlightAnswer = create_model(
        "FlightAnswer",
        source=(Literal["closed-form"], ...),
        checksum=(
            str,
            Field(description="SHA-256 of the library whose hopper parameters were used"),
        ),
        units=(dict[str, str], ...),
        duration=(float, Field(description="flight time, s")),
        gamma_d=(float, Field(description="touchdown angle, rad")),
        touchdown=(dict[str, float], Field(description="gamma (rad), dx, dy (m/s)")),
        dgamma_td=(float, Field(description="leg rate the touchdown velocity implies, rad/s")),
        t=(list[float], Field(description="sample times from liftoff, s")),
        channels=(_channels_model("FlightChannels", "per sample"), ...),
    )
    LibraryInfo = create_model(
        "LibraryInfo",
        checksum=(str, ...),
        schema_=(str, Field(alias="schema")),
        schema_version=(str, ...),
        params=(dict[str, dict], Field(description="name → {value, units}")),
        cost=(dict, ...),
        convention=(str, ...),
        axes=(list[dict], Field(description="name, units, description, min, max, count, values")),
        entries=(int, ...),
        converged=(int, ...),
        feasible=(int, ...),
        channels=(dict[str, str], Field(description="channel → units")),
        provenance=(dict, ...),
    )
    return Schemas(
        Point,
        StanceQuery,
        StanceSolveQuery,
        StancePoint,
        StanceBatchQuery,
        StanceAnswer,
        StanceBatchAnswer,
        FlightQuery,
        FlightAnswer,
        LibraryInfo,
    )


def axis_bounds(library: tl.StanceLibrary | None) -> list[AxisBounds]:
    """The touchdown axes of a library; without one, the default preset's input names."""
    if library is None:
        return [
            AxisBounds(n, tl.STANCE_INPUTS[n].units, tl.STANCE_INPUTS[n].description, lo, hi)
            for n, lo, hi in (("gamma", -1.5, 1.5), ("dx", -20.0, 20.0), ("dl", -20.0, 0.0))
        ]
    return [
        AxisBounds(a.name, a.units, a.description, float(a.values[0]), float(a.values[-1]))
        for a in library.axes
    ]

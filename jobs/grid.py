"""Grid specification of a library build: a TOML file plus ``--set`` overrides.

Every input of the stance problem is either an axis (a range and count, or explicit
values, with units) or a constant. The spec also names the model parameters, the cost,
the boundary-condition convention, the attitude option, the solver options, the number of
normalised-time samples, the shard size and the held-out check. Unknown keys are errors:
a misspelled key never silently becomes a default.

Example (the embedded default is ``jobs/presets/default.toml``)::

    name = "default"
    [problem]
    convention = "consistent"
    attitude = false
    [cost]
    rho_u = 1e4
    [axes.gamma]
    units = "rad"
    start = 0.06
    stop = 0.12
    count = 5
    [constants]
    gait_dx = 0.4
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import sys
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from trajlib import (
    CONVENTIONS,
    DEFAULT_TIME_SAMPLES,
    STANCE_INPUTS,
    ConventionError,
    HopperParams,
    IllPosedProblemError,
    InputSpec,
    ParameterError,
    SolverOptions,
    StanceCost,
    StanceProblem,
    TrajlibError,
    problem_from_inputs,
)

__all__ = [
    "GridSpecError",
    "InputSpec",
    "INPUTS",
    "AxisSpec",
    "HeldoutSpec",
    "GridSpec",
    "load_spec",
    "spec_digest",
    "parse_spec",
    "apply_overrides",
    "preset_path",
    "PRESETS",
    "DEFAULT_SHARD_SIZE",
]

DEFAULT_SHARD_SIZE = 16  # grid points per shard: each shard has one cold start
DEFAULT_HELDOUT_RANDOM = 64  # random held-out points
DEFAULT_HELDOUT_SEED = 20240501
DEFAULT_SAFETY_FACTOR = 2.0  # held-out estimate = this × the largest error seen in a cell
MIN_AXIS_POINTS = 2  # an axis with fewer values is a constant
PRESETS = ("default", "large")


class GridSpecError(TrajlibError, ValueError):
    """A grid specification is invalid; the message names the key and the bad value."""


INPUTS = STANCE_INPUTS  # every input a grid can vary: trajlib.library.inputs owns them
_TOP_KEYS = {
    "name",
    "description",
    "problem",
    "params",
    "cost",
    "solver",
    "axes",
    "constants",
    "library",
    "heldout",
}
_SECTION_KEYS = {
    "problem": {"convention", "attitude", "constrained"},
    "params": {f.name for f in fields(HopperParams)},
    "cost": {f.name for f in fields(StanceCost)},
    "solver": {f.name for f in fields(SolverOptions)},
    "library": {"time_samples", "shard_size"},
    "heldout": {"random_points", "seed", "safety_factor", "midpoints"},
}
_AXIS_KEYS = {"units", "start", "stop", "count", "values"}


@dataclass(frozen=True)
class AxisSpec:
    """A grid axis: a problem input and its strictly increasing values in its units."""

    name: str
    values: tuple[float, ...]
    units: str

    @property
    def description(self) -> str:
        return INPUTS[self.name].description


@dataclass(frozen=True)
class HeldoutSpec:
    """Held-out accuracy check.

    Attributes
    ----------
    midpoints : bool
        Solve every cell midpoint.
    random_points : int
        Number of uniformly random points in the grid box.
    seed : int
    safety_factor : float
        The per-cell estimate is this times the largest error seen in the cell.
    """

    midpoints: bool = True
    random_points: int = DEFAULT_HELDOUT_RANDOM
    seed: int = DEFAULT_HELDOUT_SEED
    safety_factor: float = DEFAULT_SAFETY_FACTOR


@dataclass(frozen=True)
class GridSpec:
    """A validated, normalised grid specification (picklable; sent to every worker)."""

    name: str
    description: str
    axes: tuple[AxisSpec, ...]
    constants: tuple[tuple[str, float], ...]
    params: HopperParams
    cost: StanceCost
    convention: str
    attitude: bool
    solver: SolverOptions
    time_samples: int
    shard_size: int
    heldout: HeldoutSpec
    constrained: bool = False  # solve with the path limits (trajlib.solve_constrained)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(a.values) for a in self.axes)

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    @property
    def constants_dict(self) -> dict[str, float]:
        return dict(self.constants)

    def to_dict(self) -> dict[str, Any]:
        """Canonical JSON-able form (also what the library stores as ``grid_spec``)."""
        h = self.heldout
        return {
            "name": self.name,
            "description": self.description,
            # "constrained" only when set, so the digests of earlier specs do not change.
            "problem": {"convention": self.convention, "attitude": self.attitude}
            | ({"constrained": True} if self.constrained else {}),
            "params": self.params.to_dict(),
            "cost": {f.name: getattr(self.cost, f.name) for f in fields(StanceCost)},
            "solver": {f.name: getattr(self.solver, f.name) for f in fields(SolverOptions)},
            "axes": {a.name: {"units": a.units, "values": list(a.values)} for a in self.axes},
            "constants": self.constants_dict,
            "library": {"time_samples": self.time_samples, "shard_size": self.shard_size},
            "heldout": {
                "midpoints": h.midpoints,
                "random_points": h.random_points,
                "seed": h.seed,
                "safety_factor": h.safety_factor,
            },
        }

    @property
    def sha256(self) -> str:
        """Hash of everything that determines the data (not the name or description).

        The axis order is not part of it (``to_dict`` is hashed with sorted keys), although
        two specs that differ only in it lay the grid out otherwise and draw other random
        held-out points: compare :attr:`layout_sha256` (shards) or the axis names too (the
        up-to-date check) where that matters.
        """
        return spec_digest(self.to_dict())

    @property
    def layout_sha256(self) -> str:
        """:attr:`sha256` and the axis order, which fixes what a flat grid index means.

        Shard results are stored by flat index, so they are only valid for this layout.
        """
        return hashlib.sha256(f"{self.sha256}:{','.join(self.axis_names)}".encode()).hexdigest()

    def inputs(self, point: np.ndarray) -> dict[str, float]:
        """All problem inputs at one grid point ``point`` (d,) in axis order."""
        out = {k: v.default for k, v in INPUTS.items() if v.default is not None}
        out.update(self.constants_dict)
        out.update({a.name: float(x) for a, x in zip(self.axes, point, strict=True)})
        return out

    def problem(self, point: np.ndarray) -> StanceProblem:
        """The stance problem at one point.

        Raises
        ------
        trajlib.ParameterError
            If the inputs at this point are not a valid problem (e.g. ẏ ≥ 0).
        """
        return problem_from_inputs(
            self.inputs(point), self.params, self.cost, self.convention, self.attitude
        )


def spec_digest(spec_dict: dict[str, Any]) -> str:
    """SHA-256 of a :meth:`GridSpec.to_dict` result, ignoring its name and description."""
    d = {k: v for k, v in spec_dict.items() if k not in ("name", "description")}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


# --- parsing -------------------------------------------------------------------------------


def preset_path(name: str) -> Path:
    """Path of a preset shipped in ``jobs/presets``."""
    if name not in PRESETS:
        raise GridSpecError(f"unknown preset {name!r}; presets are {PRESETS}.")
    return Path(str(resources.files("jobs") / "presets" / f"{name}.toml"))


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``KEY.PATH=VALUE`` overrides (VALUE in TOML syntax, else a string) to a raw spec.

    Examples: ``cost.rho_u=1e3``, ``axes.gamma.count=3``, ``axes.dx.values=[0.3, 0.4]``,
    ``constants.gait_apex=0.9``. Setting ``axes.NAME=false`` removes an axis (one that
    is not there is an error, so that a misspelling never keeps every axis).
    """
    out = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise GridSpecError(f"override {item!r} is expected to look like KEY.PATH=VALUE.")
        key, _, text = item.partition("=")
        parts = key.strip().split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise GridSpecError(f"override {item!r}: `{p}` is not a table.")
        value = _parse_value(text.strip())
        if parts[0] == "axes" and len(parts) == 2 and value is False:
            if parts[1] not in node:  # a misspelled axis never silently keeps every axis
                raise GridSpecError(
                    f"override {item!r}: there is no axis `{parts[1]}` to remove; "
                    f"the axes are {sorted(node)}."
                )
            del node[parts[1]]
            continue
        if parts[0] == "axes" and len(parts) == 3 and parts[2] in ("start", "stop", "count"):
            node.pop("values", None)
        if parts[0] == "axes" and len(parts) == 3 and parts[2] == "values":
            for k in ("start", "stop", "count"):
                node.pop(k, None)
        node[parts[-1]] = value
    return out


def _table(raw: dict, key: str) -> dict:
    v = raw.get(key, {})
    if not isinstance(v, dict):
        raise GridSpecError(f"`{key}` is expected to be a table, but got {v!r}.")
    unknown = set(v) - _SECTION_KEYS.get(key, set(v))
    if unknown:
        raise GridSpecError(
            f"`{key}` has unknown keys {sorted(unknown)}; allowed: {sorted(_SECTION_KEYS[key])}."
        )
    return v


def _number(value: Any, key: str) -> float:
    """A finite real number (not a bool, not a string), else GridSpecError naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise GridSpecError(f"`{key}` is expected to be a finite number, but got {value!r}.")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond the float range
        v = math.inf
    if not math.isfinite(v):
        raise GridSpecError(f"`{key}` is expected to be a finite number, but got {value!r}.")
    return v


def _integer(value: Any, key: str, lo: int) -> int:
    """An integer >= ``lo`` (not a bool, not a float), else GridSpecError naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise GridSpecError(f"`{key}` is expected to be an integer >= {lo}, but got {value!r}.")
    return value


def _boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise GridSpecError(f"`{key}` is expected to be true or false, but got {value!r}.")
    return value


def _axis(name: str, raw: Any) -> AxisSpec:
    if name not in INPUTS:
        raise GridSpecError(
            f"`axes.{name}` is not a stance-problem input; inputs are {sorted(INPUTS)}."
        )
    if not isinstance(raw, dict):
        raise GridSpecError(f"`axes.{name}` is expected to be a table, but got {raw!r}.")
    unknown = set(raw) - _AXIS_KEYS
    if unknown:
        raise GridSpecError(f"`axes.{name}` has unknown keys {sorted(unknown)}.")
    units = raw.get("units")
    if units != INPUTS[name].units:
        raise GridSpecError(
            f"`axes.{name}.units` is expected to be {INPUTS[name].units!r}, but got {units!r}."
        )
    if "values" in raw:
        if {"start", "stop", "count"} & set(raw):
            raise GridSpecError(f"`axes.{name}` gives both `values` and a range.")
        values = raw["values"]
    else:
        missing = [k for k in ("start", "stop", "count") if k not in raw]
        if missing:
            raise GridSpecError(
                f"`axes.{name}` needs `values`, or `start`, `stop` and `count` (missing {missing})."
            )
        start = _number(raw["start"], f"axes.{name}.start")
        stop = _number(raw["stop"], f"axes.{name}.stop")
        count = _integer(raw["count"], f"axes.{name}.count", MIN_AXIS_POINTS)
        values = np.linspace(start, stop, count).tolist()
    if not isinstance(values, list):
        raise GridSpecError(
            f"`axes.{name}.values` is expected to be a list of numbers, but got {values!r}."
        )
    arr = np.array([_number(v, f"axes.{name}.values[{i}]") for i, v in enumerate(values)])
    if arr.ndim != 1 or arr.size < 2:
        raise GridSpecError(
            f"`axes.{name}` is expected to have 2 or more values, but has {arr.size}; "
            "use a constant instead."
        )
    if not np.all(np.isfinite(arr)) or np.any(np.diff(arr) <= 0):
        raise GridSpecError(
            f"`axes.{name}` values must be finite and strictly increasing, but got {arr.tolist()}."
        )
    return AxisSpec(name, tuple(float(x) for x in arr), units)


def _input_ranges(params: HopperParams) -> dict[str, tuple[Any, str]]:
    """Inputs with a range of their own: name → (test of one value, the allowed range).

    A value outside its range makes every problem it is in invalid, whatever the other
    inputs are, so the spec is refused before any solve. Ranges that depend on several
    inputs (an upward touchdown speed from ``dl``, ``dx`` and ``gamma``) are left to the
    per-point check, which records them as failed entries.
    """
    return {
        "gamma": (lambda v: abs(v) < math.pi / 2, "in (-pi/2, pi/2) rad (the foot below the hip)"),
        "dy": (lambda v: v < 0, "< 0 m/s (falling at touchdown)"),
        "T": (lambda v: v > 0, "> 0 s"),
        "gait_apex": (
            lambda v: v > params.l0,
            f"> params.l0 = {params.l0:g} m (the apex of the CoM must clear the rest leg length)",
        ),
    }


def _check_range(name: str, values, key: str, params: HopperParams, note: str = "") -> None:
    """Refuse a constant or axis of input ``name`` with a value outside its own range."""
    test, allowed = _input_ranges(params).get(name, (None, ""))
    if test is None:
        return
    bad = [v for v in values if not test(v)]
    if len(values) == 1 and bad:
        raise GridSpecError(f"`{key}` must be {allowed}, but got {values[0]!r}{note}.")
    if bad:
        raise GridSpecError(
            f"`{key}` must all be {allowed}, but got {list(values)} ({bad[0]!r} is not)."
        )


def _build(cls, raw: dict, key: str):
    """``cls(**raw)``; any rejection becomes a GridSpecError naming ``key.<field>``.

    No field of these dataclasses is a flag, so a boolean is refused here (the core's
    ``float(value)`` would take ``true`` as 1.0), and so is an integer beyond the float
    range (which the core's ``float(value)`` cannot convert).
    """
    for k, v in raw.items():
        if isinstance(v, bool) or (isinstance(v, int) and abs(v) > sys.float_info.max):
            raise GridSpecError(f"`{key}.{k}` is expected to be a finite number, but got {v!r}.")
    try:
        return cls(**raw)
    except ParameterError as exc:
        # The core names the field in its own terms (e.g. `options.max_nodes`).
        leaf = exc.field.split(".")[-1]
        name = f"{key}.{leaf}" if leaf in raw else f"{key} ({exc.field})"
        raise GridSpecError(f"`{name}` {exc.reason}, but got {exc.value!r}.") from exc
    except (TrajlibError, TypeError, ValueError) as exc:
        raise GridSpecError(f"`{key}`: {exc}") from exc


def parse_spec(raw: dict[str, Any]) -> GridSpec:
    """Validate a raw (TOML-decoded) spec into a :class:`GridSpec`.

    Raises
    ------
    GridSpecError
    """
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise GridSpecError(
            f"unknown top-level keys {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}."
        )
    problem = _table(raw, "problem")
    convention = problem.get("convention", "consistent")
    if convention not in CONVENTIONS:
        raise GridSpecError(
            f"`problem.convention` must be one of {CONVENTIONS}, but got {convention!r}."
        )
    attitude = _boolean(problem.get("attitude", False), "problem.attitude")
    constrained = _boolean(problem.get("constrained", False), "problem.constrained")
    if constrained and attitude:
        raise GridSpecError(
            "`problem.constrained = true` needs `problem.attitude = false`: the constrained "
            "solve has no attitude targets."
        )
    params = _build(HopperParams, _table(raw, "params"), "params")
    cost = _build(StanceCost, _table(raw, "cost"), "cost")
    solver = _build(SolverOptions, _table(raw, "solver"), "solver")
    axes_raw = raw.get("axes", {})
    if not isinstance(axes_raw, dict) or not axes_raw:
        raise GridSpecError("`axes` is expected to be a table with at least one axis.")
    axes = tuple(_axis(n, v) for n, v in axes_raw.items())
    consts_raw = raw.get("constants", {})
    if not isinstance(consts_raw, dict):
        raise GridSpecError(f"`constants` is expected to be a table, but got {consts_raw!r}.")
    constants = {}
    for k, v in consts_raw.items():
        if k not in INPUTS:
            raise GridSpecError(
                f"`constants.{k}` is not a stance-problem input; inputs are {sorted(INPUTS)}."
            )
        if k in axes_raw:
            raise GridSpecError(f"`{k}` is both an axis and a constant.")
        constants[k] = _number(v, f"constants.{k}")
    for k, v in constants.items():
        _check_range(k, [v], f"constants.{k}", params)
    for k, default in INPUTS.items():
        if default.default is not None and k not in constants and k not in axes_raw:
            _check_range(k, [default.default], f"constants.{k}", params, " (its default)")
    for a in axes:
        _check_range(a.name, a.values, f"axes.{a.name}.values", params)
    given = set(constants) | set(axes_raw)
    for k in ("gamma", "dx"):
        if k not in given:
            raise GridSpecError(f"`{k}` must be an axis or a constant.")
    if ("dl" in given) == ("dy" in given):
        raise GridSpecError("exactly one of `dl` and `dy` must be an axis or a constant.")
    if not attitude and ({"psi_T", "dpsi_T"} & given):
        raise GridSpecError("`psi_T` and `dpsi_T` need `problem.attitude = true`.")
    lib = _table(raw, "library")
    ts, ss = (
        lib.get("time_samples", DEFAULT_TIME_SAMPLES),
        lib.get("shard_size", DEFAULT_SHARD_SIZE),
    )
    ts = _integer(ts, "library.time_samples", 2)
    ss = _integer(ss, "library.shard_size", 1)
    ho = _table(raw, "heldout")
    safety = _number(ho.get("safety_factor", DEFAULT_SAFETY_FACTOR), "heldout.safety_factor")
    if not safety >= 1:
        raise GridSpecError(f"`heldout.safety_factor` is expected to be >= 1, but got {safety!r}.")
    heldout = HeldoutSpec(
        midpoints=_boolean(ho.get("midpoints", True), "heldout.midpoints"),
        random_points=_integer(
            ho.get("random_points", DEFAULT_HELDOUT_RANDOM), "heldout.random_points", 0
        ),
        seed=_integer(ho.get("seed", DEFAULT_HELDOUT_SEED), "heldout.seed", 0),
        safety_factor=safety,
    )
    name, desc = raw.get("name", "unnamed"), raw.get("description", "")
    if not isinstance(name, str) or not isinstance(desc, str):
        raise GridSpecError("`name` and `description` must be strings.")
    spec = GridSpec(
        name=name,
        description=desc,
        axes=axes,
        constants=tuple(sorted(constants.items())),
        params=params,
        cost=cost,
        convention=convention,
        attitude=attitude,
        constrained=constrained,
        solver=solver,
        time_samples=ts,
        shard_size=ss,
        heldout=heldout,
    )
    # Fail now, not in a worker, if the spec cannot make a well-posed problem at all (a
    # per-point failure, e.g. an upward touchdown velocity, is only recorded later).
    try:
        spec.problem(np.array([a.values[0] for a in axes]))
    except (IllPosedProblemError, ConventionError) as exc:
        raise GridSpecError(f"the spec does not define a valid stance problem: {exc}") from exc
    except TrajlibError:
        pass
    return spec


def load_spec(source: str | Path | None = None, overrides: list[str] | None = None) -> GridSpec:
    """Read a spec from a TOML file or a preset name (default: the ``default`` preset).

    Raises
    ------
    GridSpecError
        For a missing or unreadable file, one that is not UTF-8 TOML, or an invalid spec.
    """
    source = "default" if source is None else source
    path = preset_path(str(source)) if str(source) in PRESETS else Path(source)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise GridSpecError(f"no grid spec at {str(path)!r} (presets: {PRESETS}).") from None
    except UnicodeDecodeError as exc:
        raise GridSpecError(
            f"{str(path)!r} is not a TOML grid spec: not UTF-8 text ({exc.reason} at byte "
            f"{exc.start})."
        ) from None
    except OSError as exc:  # a directory, no permission, ...
        raise GridSpecError(
            f"cannot read the grid spec {str(path)!r}: {exc.strerror or exc}."
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise GridSpecError(f"{str(path)!r} is not valid TOML: {exc}") from None
    return parse_spec(apply_overrides(raw, overrides or []))

"""Shards: the units of work, their fixed solve order, and their crash-safe result files.

Grid points are ordered along a boustrophedon ("snake") path through the grid, on which
consecutive points are grid neighbours, and the path is cut into shards of
``shard_size`` points. Held-out points get the same treatment (midpoints in snake order
over the cells, then random points sorted by their cell's snake rank). A shard is solved
in that order with continuation, so its results depend on the spec only, never on the
worker count, the finishing order or a resume.

Each finished shard is saved by the single writer as ``<kind>-<index>.npz`` in the work
directory, temp-then-rename with fsync, so a crash leaves either the whole shard file or
none. A rerun loads the finished shards and solves only the rest.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajlib import TrajlibError, atomic_publish

from .grid import GridSpec

__all__ = [
    "ShardTask",
    "WorkDirError",
    "snake_order",
    "plan_grid",
    "plan_heldout",
    "heldout_points",
    "ShardStore",
    "work_dir_spec",
    "GRID",
    "HELDOUT",
]

GRID = "grid"
HELDOUT = "heldout"
SPEC_FILE = "spec.json"


class WorkDirError(TrajlibError, ValueError):
    """The work directory belongs to another spec, or cannot be used."""


@dataclass(frozen=True)
class ShardTask:
    """One unit of work.

    Attributes
    ----------
    kind : {"grid", "heldout"}
    index : int
        Shard number within its kind.
    ids : ndarray, shape (n,), int64
        Flat C-order grid index (grid) or held-out point number (heldout) of each point,
        in solve order.
    points : ndarray, shape (n, d)
        Problem inputs on the axes, in solve order.
    """

    kind: str
    index: int
    ids: np.ndarray
    points: np.ndarray

    @property
    def name(self) -> str:
        return f"{self.kind}-{self.index:06d}"


def snake_order(shape: tuple[int, ...]) -> np.ndarray:
    """Multi-indices (n, d) of a boustrophedon path through a grid of ``shape``.

    Axis k is traversed backwards whenever the number of completed sweeps along it is
    odd, so consecutive indices differ by one in exactly one axis.
    """
    shape = tuple(int(n) for n in shape)
    virtual = np.array(np.unravel_index(np.arange(int(np.prod(shape))), shape)).T
    actual = virtual.copy()
    for k in range(1, len(shape)):
        sweeps = np.ravel_multi_index(tuple(virtual[:, :k].T), shape[:k])
        rev = sweeps % 2 == 1
        actual[rev, k] = shape[k] - 1 - virtual[rev, k]
    return actual


def _chunk(kind: str, ids: np.ndarray, points: np.ndarray, size: int) -> list[ShardTask]:
    return [
        ShardTask(kind, i, ids[a : a + size], points[a : a + size])
        for i, a in enumerate(range(0, ids.size, size))
    ]


def plan_grid(spec: GridSpec) -> list[ShardTask]:
    """Grid shards of a spec, in a fixed order."""
    order = snake_order(spec.shape)
    axes = [np.asarray(a.values) for a in spec.axes]
    points = np.stack([axes[k][order[:, k]] for k in range(len(axes))], axis=1)
    ids = np.ravel_multi_index(tuple(order.T), spec.shape).astype(np.int64)
    return _chunk(GRID, ids, points, spec.shard_size)


def heldout_points(spec: GridSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Held-out points (m, d), their kind (m,) and cell (m, d), in solve order.

    Midpoints first (snake order over the cells), then the random points sorted by the
    snake rank of their cell. The random points come from ``numpy.random.default_rng(seed)``.
    """
    from trajlib import HELDOUT_MIDPOINT, HELDOUT_RANDOM

    axes = [np.asarray(a.values) for a in spec.axes]
    cshape = tuple(a.size - 1 for a in axes)
    corder = snake_order(cshape)
    rank = np.empty(int(np.prod(cshape)), dtype=np.int64)
    rank[np.ravel_multi_index(tuple(corder.T), cshape)] = np.arange(corder.shape[0])
    pts, kinds, cells = [], [], []
    if spec.heldout.midpoints:
        mids = np.stack(
            [0.5 * (axes[k][corder[:, k]] + axes[k][corder[:, k] + 1]) for k in range(len(axes))], 1
        )
        pts.append(mids)
        kinds.append(np.full(mids.shape[0], HELDOUT_MIDPOINT, dtype=np.int8))
        cells.append(corder)
    m = spec.heldout.random_points
    if m:
        rng = np.random.default_rng(spec.heldout.seed)
        lo = np.array([a[0] for a in axes])
        hi = np.array([a[-1] for a in axes])
        x = lo + (hi - lo) * rng.random((m, len(axes)))
        c = np.stack(
            [
                np.clip(np.searchsorted(axes[k], x[:, k], side="right") - 1, 0, axes[k].size - 2)
                for k in range(len(axes))
            ],
            axis=1,
        )
        order = np.argsort(rank[np.ravel_multi_index(tuple(c.T), cshape)], kind="stable")
        pts.append(x[order])
        kinds.append(np.full(m, HELDOUT_RANDOM, dtype=np.int8))
        cells.append(c[order])
    if not pts:
        d = len(axes)
        return np.empty((0, d)), np.empty(0, dtype=np.int8), np.empty((0, d), dtype=np.int64)
    return np.concatenate(pts), np.concatenate(kinds), np.concatenate(cells)


def plan_heldout(spec: GridSpec) -> list[ShardTask]:
    """Held-out shards of a spec, in a fixed order."""
    points, _, _ = heldout_points(spec)
    return _chunk(HELDOUT, np.arange(points.shape[0], dtype=np.int64), points, spec.shard_size)


def _atomic_write(path: Path, write) -> None:
    """Write through an open binary handle, published by :func:`trajlib.atomic_publish`.

    An OSError (a full disk) leaves no temporary and is re-raised naming ``path``.
    """

    def to_file(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            write(fh)

    try:
        atomic_publish(path, to_file)
    except OSError as exc:
        if exc.errno is None:
            raise
        raise OSError(exc.errno, exc.strerror, str(path)) from exc


def _work_dir_record(directory: str | os.PathLike) -> tuple[str, list[str] | None] | None:
    """The spec SHA-256 and axis order in a work directory's ``spec.json``, read once.

    ``None`` if it has no ``spec.json``; the axis order is ``None`` if not recorded (a
    directory written before it was).

    Raises
    ------
    WorkDirError
        If its ``spec.json`` cannot be read.
    """
    spec_file = Path(directory) / SPEC_FILE
    if not spec_file.exists():
        return None
    try:
        record = json.loads(spec_file.read_text())
        stored = record["sha256"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise WorkDirError(
            f"{str(spec_file)!r} is unreadable ({type(exc).__name__}: {exc}); "
            "remove the work directory."
        ) from None
    if not isinstance(stored, str):
        raise WorkDirError(f"{str(spec_file)!r} names no spec; remove the work directory.")
    axes = record.get("axes")
    return stored, (axes if isinstance(axes, list) else None)


def work_dir_spec(directory: str | os.PathLike) -> str | None:
    """SHA-256 of the grid spec whose shards a work directory holds; ``None`` if it has none.

    Raises
    ------
    WorkDirError
        If its ``spec.json`` cannot be read.
    """
    record = _work_dir_record(directory)
    return None if record is None else record[0]


class ShardStore:
    """Finished shard results of one spec in a work directory.

    Parameters
    ----------
    directory : path-like
        Created if missing. Holds ``spec.json`` and one ``.npz`` per finished shard.
    spec : GridSpec

    Raises
    ------
    WorkDirError
        If the directory holds shards of another spec, or of this one with its axes in
        another order.
    """

    def __init__(self, directory: str | os.PathLike, spec: GridSpec):
        self.dir = Path(directory)
        self.spec = spec
        self.dir.mkdir(parents=True, exist_ok=True)
        spec_file = self.dir / SPEC_FILE
        stored, axes = _work_dir_record(self.dir) or (None, None)
        if stored is not None and stored != spec.sha256:
            raise WorkDirError(
                f"work directory {str(self.dir)!r} holds shards of another grid spec "
                f"(sha256 {stored[:12]}, this one {spec.sha256[:12]}); "
                "remove it or use --restart."
            )
        if axes is not None and axes != list(spec.axis_names):
            raise WorkDirError(
                f"work directory {str(self.dir)!r} holds shards of this grid spec with its "
                f"axes in another order ({axes}, this one {list(spec.axis_names)}); a shard's "
                "flat indices mean other points there. Remove it or use --restart."
            )
        if axes is None:  # new, or written before the axis order was stored
            text = json.dumps(
                {"sha256": spec.sha256, "axes": list(spec.axis_names), "spec": spec.to_dict()},
                indent=1,
                sort_keys=True,
            )
            _atomic_write(spec_file, lambda fh: fh.write(text.encode()))

    def path(self, task: ShardTask) -> Path:
        return self.dir / f"{task.name}.npz"

    def save(self, task: ShardTask, result: dict[str, np.ndarray]) -> None:
        """Write one shard's result atomically (idempotent: a rerun writes the same data)."""
        payload = dict(result)
        payload["_ids"] = task.ids
        payload["_spec"] = np.frombuffer(self.spec.layout_sha256.encode(), dtype=np.uint8)
        _atomic_write(self.path(task), lambda fh: np.savez(fh, **payload))

    def load(self, task: ShardTask) -> dict[str, np.ndarray] | None:
        """A finished shard's result, or ``None`` if absent or not this task's."""
        p = self.path(task)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (  # truncated or damaged: in the zip structure or in a compressed member
            OSError,
            ValueError,
            EOFError,
            NotImplementedError,
            zipfile.BadZipFile,
            zlib.error,
        ):
            return None
        if "_spec" not in data or "_ids" not in data:  # not a shard of this job
            return None
        if bytes(data.pop("_spec")).decode(errors="replace") != self.spec.layout_sha256 or (
            not np.array_equal(data.pop("_ids"), task.ids)
        ):
            return None
        return data

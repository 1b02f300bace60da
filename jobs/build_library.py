"""``hopper-library``: build a stance library from a grid spec, or validate one.

Usage::

    hopper-library build [SPEC] --out PATH [--set KEY=VALUE ...] [--workers N]
                         [--scheduler ADDRESS] [--no-progress] [--restart] [--force]
    hopper-library validate PATH [--min-converged F] [--max-residual R] [--json]
                            [--check-heldout N] [--seed S]
    hopper-library spec [SPEC] [--set KEY=VALUE ...]

SPEC is a TOML file or a preset name (``default``, ``large``; default ``default``). The
build keeps finished shards in ``PATH.parts/`` and resumes from them; it publishes PATH
atomically, removes the work directory when done, and then validates what it published.
A library in which no entry converged is not published without ``--force``.
Exit codes: 0 success, 1 validation found problems (also after a build: the library is
published but, e.g., too few entries converged; or nothing converged and it was not
published), 2 usage, 3 bad spec, bad option value or work directory, 4 unreadable or
damaged library (missing, not HDF5, truncated, damaged metadata, checksum mismatch) or
I/O error (a full disk), 5 a missing optional dependency, 130 interrupted. Every error is
one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajlib import (
    LibraryError,
    ParameterError,
    TrajlibError,
    read_library,
    validate_library,
    write_library,
)

from .assemble import DEFAULT_FRESH_SEED, build_library_object, check_fresh_points
from .execute import MissingExtraError, progress_bar, run_shards
from .grid import GridSpec, GridSpecError, load_spec, parse_spec, spec_digest
from .options import OptionError, check_out_path, check_scheduler_address, check_workers
from .shards import ShardStore, WorkDirError, plan_grid, plan_heldout, work_dir_spec

__all__ = ["main", "build", "BuildReport", "NothingConvergedError"]

EXIT_OK = 0
EXIT_INVALID = 1
EXIT_USAGE = 2
EXIT_SPEC = 3
EXIT_LIBRARY = 4
EXIT_MISSING_EXTRA = 5
EXIT_INTERRUPTED = 130
PARTS_SUFFIX = ".parts"


class NothingConvergedError(TrajlibError):
    """No entry of a built library converged; it is published only with ``force``."""


@dataclass(frozen=True)
class BuildReport:
    """What one build run did.

    Attributes
    ----------
    path : Path
    entries : int
        Grid entries in the library.
    heldout : int
        Held-out points.
    solved : int
        Points (grid and held-out) solved by this run; the rest came from finished shards.
    resumed_shards : int
    wall_time : float
        s.
    up_to_date : bool
        The output already held a complete library of this spec; nothing was solved.
    removed_parts : bool
        A work directory left by the finished build of the library at the output (a
        kill after the final rename, or ``keep_parts``) was removed.
    """

    path: Path
    entries: int
    heldout: int
    solved: int
    resumed_shards: int
    wall_time: float
    up_to_date: bool = False
    removed_parts: bool = False


def _published_spec(out: Path) -> tuple[str | None, tuple[str, ...]]:
    """Spec SHA-256 and axis order of the complete, intact library at ``out``.

    ``(None, ())`` if there is none: a missing, damaged or incomplete file is no library,
    and a build replaces it.
    """
    try:
        lib = read_library(out, verify=True)
    except (LibraryError, OSError):
        return None, ()
    if not isinstance(lib.grid_spec, dict):
        return None, ()
    return spec_digest(lib.grid_spec), tuple(lib.axis_names)


def _remove_finished_parts(parts: Path, published: str) -> bool:
    """Remove ``parts`` if its shards are those of the published library (spec ``published``).

    Such a work directory is what a finished build leaves when it is killed after its
    final rename, or run with ``keep_parts``: everything in it is in the library. Shards
    of another spec (an unfinished build) are kept.
    """
    try:
        finished = parts.is_dir() and work_dir_spec(parts) == published
    except WorkDirError:  # unreadable: the build that uses it reports that
        return False
    if finished:
        shutil.rmtree(parts)
    return finished


def build(
    spec: GridSpec,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = False,
    restart: bool = False,
    force: bool = False,
    keep_parts: bool = False,
) -> BuildReport:
    """Build (or resume building) the library of ``spec`` at ``out``.

    Parameters
    ----------
    spec : GridSpec
    out : path-like
        Output file; replaced atomically, and only by a complete library.
    workers : int
        Local worker processes (1: in this process).
    scheduler : str, optional
        Dask distributed scheduler address (``tcp://host:8786``); overrides ``workers``.
    progress : bool
        Show a tqdm progress bar (rate and ETA).
    restart : bool
        Discard finished shards of an earlier run.
    force : bool
        Rebuild even if ``out`` already holds a complete library of this spec; publish
        the library even if no entry converged.
    keep_parts : bool
        Keep the work directory of shard files after publishing (and on an up-to-date
        rerun; without it, that rerun removes a finished build's work directory).

    Returns
    -------
    BuildReport

    Raises
    ------
    OptionError
        A bad ``out``, ``workers`` or ``scheduler``, before anything is read or solved.
    WorkDirError
        ``out.parts`` holds shards of another, unfinished spec.
    NothingConvergedError
        No entry converged and ``force`` is not set: nothing is published, ``out`` is
        unchanged and the shards are kept (a rerun with ``force`` publishes them).
    LibraryWriteError
        The library could not be written (e.g. a full disk); ``out`` is unchanged.
    """
    t0 = time.perf_counter()
    out = check_out_path(out)
    check_workers(workers)
    if scheduler is not None:
        check_scheduler_address(scheduler)
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = out.with_name(out.name + PARTS_SUFFIX)
    grid_tasks, held_tasks = plan_grid(spec), plan_heldout(spec)
    tasks = grid_tasks + held_tasks
    n_grid = sum(t.ids.size for t in grid_tasks)
    n_held = sum(t.ids.size for t in held_tasks)
    published, published_axes = _published_spec(out) if out.exists() else (None, ())
    # the same spec in another axis order is another layout: not up to date
    same = published == spec.sha256 and published_axes == spec.axis_names
    if not force and not restart and same:
        removed = not keep_parts and _remove_finished_parts(parts, published)
        elapsed = time.perf_counter() - t0
        return BuildReport(
            out, n_grid, n_held, 0, 0, elapsed, up_to_date=True, removed_parts=removed
        )
    if published is not None and published != spec.sha256:
        _remove_finished_parts(parts, published)  # another spec's finished build
    if restart and parts.exists():
        shutil.rmtree(parts)
    store = ShardStore(parts, spec)
    results: dict[str, dict] = {}
    for t in tasks:
        r = store.load(t)
        if r is not None:
            results[t.name] = r
    todo = [t for t in tasks if t.name not in results]
    resumed = len(results)
    done_points = sum(t.ids.size for t in tasks if t.name in results)
    stream = run_shards(spec, todo, workers=workers, scheduler=scheduler)
    bar = progress_bar(
        n_grid + n_held, enabled=progress, unit="entry", desc="stance solves", initial=done_points
    )
    solved = 0
    try:
        for task, result in stream:
            store.save(task, result)
            results[task.name] = result
            solved += task.ids.size
            if bar is not None:
                bar.update(task.ids.size)
    finally:
        if bar is not None:
            bar.close()
        close = getattr(stream, "close", None)
        if close is not None:
            close()
    lib = build_library_object(spec, [(t, results[t.name]) for t in tasks])
    if not force and not lib.converged.any():
        raise NothingConvergedError(
            f"none of the {lib.converged.size} entries converged, so the library was not "
            f"published ({str(out)!r} is unchanged); the shards are kept in {str(parts)!r}: "
            "fix the spec and rerun with --restart, or rerun with --force to publish it."
        )
    write_library(out, lib)
    if not keep_parts:
        shutil.rmtree(parts, ignore_errors=True)
    return BuildReport(out, n_grid, n_held, solved, resumed, time.perf_counter() - t0)


# --- CLI ------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hopper-library", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build or resume a library")
    b.add_argument("spec", nargs="?", default="default", help="TOML grid spec or preset name")
    b.add_argument("--out", "-o", required=True, help="output HDF5 file")
    b.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--workers", "-j", type=int, default=os.cpu_count() or 1, help="local processes")
    b.add_argument("--scheduler", metavar="ADDRESS", help="Dask distributed scheduler address")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument("--restart", action="store_true", help="discard shards of an earlier run")
    b.add_argument(
        "--force",
        action="store_true",
        help="rebuild even if up to date; publish even if no entry converged",
    )
    b.add_argument("--keep-parts", action="store_true", help="keep the shard files")
    v = sub.add_parser("validate", help="check a library file; non-zero exit on any problem")
    v.add_argument("path", type=Path)
    v.add_argument("--min-converged", type=float, default=0.9, help="fraction, default 0.9")
    v.add_argument("--max-residual", type=float, default=None, help="default: the solver tol")
    v.add_argument("--json", action="store_true", help="print the report as JSON")
    v.add_argument(
        "--check-heldout",
        type=int,
        default=0,
        metavar="N",
        help="also solve N fresh random points and compare them with the error estimate",
    )
    v.add_argument("--seed", type=int, default=DEFAULT_FRESH_SEED, help="seed of the fresh points")
    s = sub.add_parser("spec", help="print the normalised grid spec as JSON")
    s.add_argument("spec", nargs="?", default="default")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    return ap


def _print_problems(problems) -> None:
    for p in problems:
        print(f"PROBLEM: {p}", file=sys.stderr)


def _fresh_check(path: Path, n: int, seed: int) -> dict:
    if n < 1 or seed < 0:
        raise OptionError(f"`--check-heldout` must be >= 1 and `--seed` >= 0, got {n}, {seed}.")
    lib = read_library(path)
    chk = check_fresh_points(parse_spec(lib.grid_spec), lib, n, seed)
    return {
        "points": n,
        "seed": seed,
        "tested": chk.tested,
        "covered": chk.covered,
        "skipped": chk.skipped,
        "max_ratio": chk.max_ratio if chk.tested else None,
        "median_ratio": float(np.median(chk.ratios)) if chk.tested else None,
    }


def _validate(args) -> int:
    try:
        rep = validate_library(
            args.path, min_converged=args.min_converged, max_residual=args.max_residual
        )
    except ParameterError as exc:  # validate_library's own check, named as the option
        option = "--" + exc.field.replace("_", "-")
        raise OptionError(f"`{option}` {exc.reason}, but got {exc.value!r}.") from exc
    if rep.readable and args.check_heldout:
        try:
            rep.summary["fresh_check"] = _fresh_check(args.path, args.check_heldout, args.seed)
        except LibraryError as exc:  # validated, but not a library to look up (incomplete)
            rep.summary["fresh_check"] = f"not run: {type(exc).__name__}"
    if args.json:
        print(
            json.dumps(
                {
                    "path": rep.path,
                    "ok": rep.ok,
                    "problems": list(rep.problems),
                    "summary": rep.summary,
                },
                indent=1,
            )
        )
    else:
        for k, val in rep.summary.items():
            print(f"{k}: {val}")
        _print_problems(rep.problems)
        print(f"{rep.path}: {'OK' if rep.ok else f'{len(rep.problems)} problem(s)'}")
    if not rep.readable:
        return EXIT_LIBRARY
    return EXIT_OK if rep.ok else EXIT_INVALID


def _build(args) -> int:
    spec = load_spec(args.spec, args.overrides)
    progress = not args.no_progress and sys.stderr.isatty()
    rep = build(
        spec,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=progress,
        restart=args.restart,
        force=args.force,
        keep_parts=args.keep_parts,
    )
    if rep.up_to_date:
        print(f"{rep.path}: already a complete library of this spec (use --force to rebuild)")
        if rep.removed_parts:
            print(f"{rep.path}{PARTS_SUFFIX}: removed (the finished build's work directory)")
    else:
        rate = rep.solved / rep.wall_time if rep.wall_time > 0 else float("nan")
        print(
            f"{rep.path}: {rep.entries} entries + {rep.heldout} held-out points; solved "
            f"{rep.solved} in {rep.wall_time:.1f} s ({rate:.1f}/s), "
            f"{rep.resumed_shards} shards resumed"
        )
    check = validate_library(rep.path)
    summary = check.summary
    print(
        f"converged {summary.get('converged')}/{summary.get('entries')}, "
        f"feasible {summary.get('feasible')}, worst residual {summary.get('worst_residual')}"
    )
    if not check.ok:
        _print_problems(check.problems)
        print(
            f"hopper-library: {rep.path} was published but fails validation "
            f"({len(check.problems)} problem(s))",
            file=sys.stderr,
        )
        return EXIT_LIBRARY if not check.readable else EXIT_INVALID
    return EXIT_OK


def _error(text: object) -> None:
    """One line on stderr (HDF5 and OS messages can span several)."""
    print(f"hopper-library: {' '.join(str(text).split())}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``hopper-library``; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "validate":
            return _validate(args)
        if args.command == "spec":
            print(json.dumps(load_spec(args.spec, args.overrides).to_dict(), indent=1))
            return EXIT_OK
        return _build(args)
    except (GridSpecError, WorkDirError, OptionError) as exc:
        _error(exc)
        return EXIT_SPEC
    except NothingConvergedError as exc:
        _error(exc)
        return EXIT_INVALID
    except MissingExtraError as exc:
        _error(exc)
        return EXIT_MISSING_EXTRA
    except (LibraryError, OSError) as exc:
        _error(f"{type(exc).__name__}: {exc}")
        return EXIT_LIBRARY
    except KeyboardInterrupt:
        print(
            "hopper-library: interrupted; finished shards are kept, rerun to resume",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())

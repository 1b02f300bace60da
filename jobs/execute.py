"""Where shards run: in-process, on a local process pool, or on a Dask distributed cluster.

Workers only compute (:func:`jobs.solve.solve_shard` is pure); results come back to the
calling process, which is the one writer. On Dask a task may run twice (a lost worker's
tasks are recomputed); that is harmless because nothing is written by the task.
"""

from __future__ import annotations

import functools
import multiprocessing
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from trajlib import TrajlibError

from .allocator import relax_malloc_trim
from .grid import GridSpec
from .options import check_scheduler_address
from .shards import ShardTask
from .solve import solve_shard

__all__ = [
    "run_shards",
    "map_unordered",
    "progress_bar",
    "MissingExtraError",
    "DASK_RETRIES",
    "DASK_CONNECT_TIMEOUT",
]

DASK_RETRIES = 2  # resubmissions of a shard whose worker died
DASK_CONNECT_TIMEOUT = "30s"


class MissingExtraError(TrajlibError, ImportError):
    """An optional dependency (an extra of hopper-trajlib) is not installed."""


def progress_bar(total: int, *, enabled: bool, unit: str, desc: str, initial: int = 0):
    """A tqdm bar, or None when disabled or when tqdm (the ``progress`` extra) is missing."""
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        print("progress bar needs tqdm: pip install 'hopper-trajlib[progress]'", file=sys.stderr)
        return None
    return tqdm(total=total, initial=initial, unit=unit, desc=desc, dynamic_ncols=True)


def map_unordered(
    fn: Callable,
    items: Sequence,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    shared=None,
    key: Callable | None = None,
    initializer: Callable | None = None,
) -> Iterator[tuple[Any, Any]]:
    """``(item, fn(item))`` — or ``fn(shared, item)`` — as each finishes, in any order.

    In this process (``workers`` 1), on a forked local process pool, or on a Dask
    distributed scheduler, where ``shared`` is scattered once to every worker and ``key``
    names each item's task (same key, same task; without it a task is not pure). A lost
    Dask worker's tasks are resubmitted :data:`DASK_RETRIES` times, so ``fn`` must only
    compute. ``initializer`` runs in each pool worker.
    """
    args = () if shared is None else (shared,)
    if scheduler is not None:
        yield from _dask(fn, items, scheduler, shared, key)
        return
    if workers <= 1:
        for item in items:
            yield item, fn(*args, item)
        return
    # fork: workers start in milliseconds and inherit the imported scipy; every task is
    # submitted before the caller starts its progress-bar thread.
    ctx = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=initializer)
    try:
        futures = {pool.submit(fn, *args, item): item for item in items}
        for fut in as_completed(futures):
            yield futures.pop(fut), fut.result()
    finally:  # on an error or a signal, drop the queued tasks instead of running them
        pool.shutdown(wait=True, cancel_futures=True)


def _dask(fn, items, address: str, shared, key) -> Iterator[tuple[Any, Any]]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError as exc:
        raise MissingExtraError(
            "--scheduler needs Dask distributed: pip install 'hopper-trajlib[dask]'"
        ) from exc
    with Client(address, timeout=DASK_CONNECT_TIMEOUT, set_as_default=False) as client:
        args = ()
        if shared is not None:
            [shared_future] = client.scatter([shared], broadcast=True, hash=False)
            args = (shared_future,)
        task = functools.partial(_in_dask_worker, fn)
        futures = {}
        for item in items:
            opts = {"key": key(item)} if key is not None else {"pure": False}
            futures[client.submit(task, *args, item, retries=DASK_RETRIES, **opts)] = item
        for fut in dask_completed(list(futures), loop=client.loop):
            item = futures.pop(fut)
            result = fut.result()
            fut.release()
            yield item, result


def _in_dask_worker(fn: Callable, *args):
    """Run ``fn(*args)`` in a Dask worker, with its malloc trimming relaxed first."""
    relax_malloc_trim()
    return fn(*args)


def run_shards(
    spec: GridSpec,
    tasks: Sequence[ShardTask],
    *,
    workers: int = 1,
    scheduler: str | None = None,
) -> Iterator[tuple[ShardTask, dict]]:
    """Solve shards and yield ``(task, result)`` as each finishes, in any order.

    Parameters
    ----------
    spec : GridSpec
    tasks : sequence of ShardTask
    workers : int
        Local worker processes; 1 runs in this process. Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a Dask distributed scheduler, e.g. ``tcp://127.0.0.1:8786``.

    Raises
    ------
    OptionError
        If ``scheduler`` is not a valid address (checked before anything connects).
    MissingExtraError
        If ``scheduler`` is given but Dask distributed is not installed.
    """
    if scheduler is not None:
        check_scheduler_address(scheduler)
    if not tasks:
        return iter(())
    return map_unordered(
        solve_shard,
        tasks,
        workers=workers,
        scheduler=scheduler,
        shared=spec,
        # same key = same task: the layout's hash, since a task's flat ids depend on it
        key=lambda t: f"hopper-shard-{spec.layout_sha256[:16]}-{t.name}",
    )

"""Where shards run: in-process, on a local process pool, or on a Dask distributed cluster.

Workers only compute (:func:`jobs.solve.solve_shard` is pure); results come back to the
calling process, which is the one writer. On Dask a task may run twice (a lost worker's
tasks are recomputed); that is harmless because nothing is written by the task.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

from trajlib import TrajlibError

from .grid import GridSpec
from .options import check_scheduler_address
from .shards import ShardTask
from .solve import solve_shard

__all__ = ["run_shards", "MissingExtraError", "DASK_RETRIES", "DASK_CONNECT_TIMEOUT"]

DASK_RETRIES = 2  # resubmissions of a shard whose worker died
DASK_CONNECT_TIMEOUT = "30s"


class MissingExtraError(TrajlibError, ImportError):
    """An optional dependency (an extra of hopper-trajlib) is not installed."""


def _serial(spec: GridSpec, tasks: Sequence[ShardTask]) -> Iterator[tuple[ShardTask, dict]]:
    for t in tasks:
        yield t, solve_shard(spec, t)


def _pool(
    spec: GridSpec, tasks: Sequence[ShardTask], workers: int
) -> Iterator[tuple[ShardTask, dict]]:
    # fork: workers start in milliseconds and inherit the imported scipy; every task is
    # submitted before the caller starts its progress-bar thread.
    ctx = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    try:
        futures = {pool.submit(solve_shard, spec, t): t for t in tasks}
        for fut in as_completed(futures):
            yield futures.pop(fut), fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _dask(
    spec: GridSpec, tasks: Sequence[ShardTask], address: str
) -> Iterator[tuple[ShardTask, dict]]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError as exc:
        raise MissingExtraError(
            "--scheduler needs Dask distributed: pip install 'hopper-trajlib[dask]'"
        ) from exc
    with Client(address, timeout=DASK_CONNECT_TIMEOUT, set_as_default=False) as client:
        [spec_future] = client.scatter([spec], broadcast=True, hash=False)
        futures = {}
        for t in tasks:
            key = f"hopper-shard-{spec.sha256[:16]}-{t.name}"  # same key = same task
            futures[client.submit(solve_shard, spec_future, t, key=key, retries=DASK_RETRIES)] = t
        for fut in dask_completed(list(futures), loop=client.loop):
            task = futures.pop(fut)
            result = fut.result()
            fut.release()
            yield task, result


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
    if scheduler is not None:
        return _dask(spec, tasks, scheduler)
    if workers <= 1:
        return _serial(spec, tasks)
    return _pool(spec, tasks, workers)

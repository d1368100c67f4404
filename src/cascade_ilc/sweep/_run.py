"""Running a sweep: chunks of missing points on an executor, with retries.

In this process, on a pool of local worker processes (``--workers``) or on a running
Dask scheduler (``--scheduler``); a chunk whose task failed (its worker died) is
submitted again, and a pool that broke is replaced.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._executor import CHUNKS_PER_WORKER, check_executor, chunked, workers_of
from ..exceptions import SweepError
from ._description import Sweep, _integer
from ._points import _worker_setup, run_points
from ._results import SweepResults

__all__ = ["POOL_ATTEMPTS", "TASK_SAMPLES", "SweepRun", "run_sweep"]

#: Closed-loop samples a task should hold at least (about 0.3 s of the engine).
TASK_SAMPLES = 10_000_000
#: What the analysis of one plant (the ``verdict`` record) costs, in closed-loop samples
#: of the engine per ``(T + 1)^2``: measured 0.05, 0.15 and 0.67 s per plant at T = 100,
#: 200 and 400 beside 1.5-2e7 samples/s, about 60-90 ``(T + 1)^2`` (the eigenvalues of
#: the ``(T + 1)``-square batch map, growing a little faster than ``T^2`` at these sizes).
ANALYSIS_SAMPLES = 80
#: Pools a ``--workers`` run starts at most (a pool whose worker died is replaced).
POOL_ATTEMPTS = 3


@dataclass(frozen=True, eq=False)
class SweepRun:
    """What one call of :func:`run_sweep` did.

    Attributes
    ----------
    path : pathlib.Path
        The results file.
    points : int
        Points of the sweep.
    computed : int
        Points computed by this run.
    reused : int
        Points already in the file.
    missing : int
        Points still missing (a chunk that failed every attempt).
    invalid : int
        Points recorded as invalid or failed, in all.
    chunk : int
        Points per task.
    run : int
        The run's number in the file.
    seconds : float
        Wall time.
    busy : float
        Seconds spent computing the points of this run, summed over the points: beside
        ``workers * seconds``, what scheduling and waiting left of the workers' time.
    workers : int
        Tasks the executor ran at once.
    error : str
        The last failure of a task, if any.
    """

    path: Path
    points: int
    computed: int
    reused: int
    missing: int
    invalid: int
    chunk: int
    run: int
    seconds: float
    busy: float = 0.0
    workers: int = 1
    error: str = ""


def _chunk_size(sweep: Sweep, missing: int, workers: int) -> int:
    """Points per task: a task holds at least TASK_SAMPLES, a worker gets several tasks."""
    if sweep.chunk is not None:
        return sweep.chunk
    n = sweep.scenario.T + 1
    per_point = sweep.members * sweep.batches * n
    if "verdict" in sweep.record:  # then the analysis, not the runs, is most of the work
        per_point += len(sweep.plants) * ANALYSIS_SAMPLES * n**2
    wanted = math.ceil(TASK_SAMPLES / per_point)
    spread = max(1, math.ceil(missing / (CHUNKS_PER_WORKER * workers)))
    return max(1, min(wanted, spread))


def run_sweep(
    sweep: Sweep,
    results: str | Path,
    *,
    executor: Executor | None = None,
    on_chunk: Callable[[int, int], None] | None = None,
    retries: int = 2,
) -> SweepRun:
    """Compute the points of a sweep missing from its results file.

    Parameters
    ----------
    sweep : Sweep
        The sweep.
    results : str or pathlib.Path
        The SQLite results file (:class:`SweepResults`); points already in it are not
        computed again.
    executor : concurrent.futures.Executor, optional
        Where the chunks of points run (in this process when omitted).
    on_chunk : callable, optional
        Called as ``on_chunk(done, total)`` after every chunk written (``on_batch`` of
        :func:`~cascade_ilc.run_campaign` is its twin; ``progress`` is a bar on/off flag
        elsewhere, docs/api.md).
    retries : int, optional
        How many times a chunk whose task failed (e.g. its worker died) is submitted
        again.

    Returns
    -------
    SweepRun
        Counts, the chunk size and the last failure.
    """
    executor = check_executor(executor)
    start = time.perf_counter()
    store = SweepResults(results, sweep)
    try:
        total = len(sweep.points())
        todo = sorted(set(range(total)) - store.done())
        reused = total - len(todo)
        workers = workers_of(executor)
        size = _chunk_size(sweep, len(todo), workers)
        kind = "serial" if executor is None else type(executor).__name__
        run = store.start_run(kind, workers)
        computed, busy, error = 0, 0.0, ""
        chunks = chunked(todo, size)
        for _ in range(_integer("retries", retries, 0) + 1):
            if not chunks:
                break
            failed = []
            for part, outcome in _outcomes(executor, sweep, chunks):
                if isinstance(outcome, BaseException):
                    failed.append(part)
                    error = f"{type(outcome).__name__}: {outcome}"
                    continue
                store.write(outcome, run)
                computed += len(outcome)
                busy += sum(r.seconds for r in outcome)
                if on_chunk is not None:
                    on_chunk(reused + computed, total)
            chunks = failed
        seconds = time.perf_counter() - start
        store.end_run(run, computed, seconds)
        bad = store.failed()
        missing = total - len(store.done())
    finally:
        store.close()
    return SweepRun(
        path=Path(results),
        points=total,
        computed=computed,
        reused=reused,
        missing=missing,
        invalid=bad,
        chunk=size,
        run=run,
        seconds=seconds,
        busy=busy,
        workers=workers,
        error=error,
    )


def _outcomes(executor: Executor | None, sweep: Sweep, chunks: list[list[int]]):
    """``(chunk, results or the exception)`` as chunks finish."""
    if executor is None:
        for part in chunks:
            yield part, run_points(sweep, part)
        return
    futures = {}
    for part in chunks:
        try:
            futures[executor.submit(run_points, sweep, part)] = part
        except Exception as exc:  # e.g. a broken process pool: no task can start
            yield part, exc
    for f in as_completed(futures):
        try:
            yield futures[f], f.result()
        except Exception as exc:  # the worker died or the task failed: run it again
            yield futures[f], exc


def _pool(workers: int) -> Executor:
    """``workers`` fresh processes with one thread each for numba, OpenMP and BLAS."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    for name in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS"):  # inherited by the workers
        os.environ.setdefault(name, "1")
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that has threads
    return ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_setup)


def _client(address: str) -> Any:
    """A Dask client of a running scheduler (needs the ``distributed`` extra)."""
    try:
        from distributed import Client
    except ImportError:
        raise SweepError("--scheduler needs Dask: pip install 'cascade-ilc[distributed]'") from None
    try:
        return Client(address, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"--scheduler {address}: cannot reach the scheduler ({exc})") from None


def _execute(
    sweep: Sweep,
    results: Path,
    workers: int | None,
    scheduler: str | None,
    on_chunk: Callable[[int, int], None],
) -> SweepRun:
    """Run on a Dask scheduler, on ``workers`` local processes, or in this process.

    A pool whose worker died is broken for good: its missing points go to a new pool,
    up to :data:`POOL_ATTEMPTS` pools.
    """
    if scheduler is not None:
        client = _client(scheduler)
        try:
            caches = client.run(_worker_setup)  # worker address -> its numba cache
            print(f"Dask: {len(caches)} workers; numba cache: {sorted(set(caches.values()))}")
            return run_sweep(sweep, results, executor=client.get_executor(), on_chunk=on_chunk)
        finally:
            client.close()
    if workers is None:
        return run_sweep(sweep, results, on_chunk=on_chunk)
    for _ in range(POOL_ATTEMPTS):  # a pool whose worker died cannot be used again
        with _pool(workers) as pool:
            rep = run_sweep(sweep, results, executor=pool, on_chunk=on_chunk)
        if rep.missing == 0:
            break
    return rep

"""Map a plain function over items on any ``concurrent.futures.Executor``, in chunks.

What runs on a worker is :func:`_apply`, a module-level function of this importable
module, called with a module-level function of the library and plain data: nothing
jitted and no closure crosses a process boundary (numba #3026, dask/distributed #4597),
so a process pool and a Dask ``Client.get_executor()`` both take it. Items are grouped
into chunks (several per worker) so that scheduling costs little beside the work; the
results come back in the order of the items, whatever the order of completion.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from typing import Any

from .exceptions import ArgumentTypeError

#: Chunks per worker: enough to balance uneven work, few enough to keep scheduling cheap.
CHUNKS_PER_WORKER = 4


def check_executor(executor: Any) -> Executor | None:
    """``executor`` if it is ``None`` or an Executor, else a clear error."""
    if executor is None or isinstance(executor, Executor):
        return executor
    raise ArgumentTypeError(
        "executor must be a concurrent.futures.Executor (e.g. ProcessPoolExecutor, or a Dask "
        f"Client's get_executor()) or None, got {type(executor).__name__}"
    )


def workers_of(executor: Executor | None) -> int:
    """How many tasks the executor runs at once (a guess when it does not say)."""
    if executor is None:
        return 1
    count = getattr(executor, "_max_workers", None)  # thread and process pools
    client = getattr(executor, "_client", None)  # distributed.client.ClientExecutor
    if count is None and client is not None:
        try:
            count = sum(client.nthreads().values())
        except Exception:  # a scheduler that cannot be asked: fall back below
            count = None
    return max(1, int(count or os.cpu_count() or 1))


def chunked(items: Sequence[Any], size: int) -> list[list[Any]]:
    """``items`` in consecutive chunks of ``size`` (the last may be shorter)."""
    return [list(items[i : i + size]) for i in range(0, len(items), max(1, size))]


def _apply(fn: Callable, items: list[Any], args: tuple) -> list[Any]:
    """What a worker runs: ``fn(item, *args)`` for every item of a chunk."""
    return [fn(item, *args) for item in items]


def map_chunked(
    executor: Executor | None,
    fn: Callable,
    items: Sequence[Any],
    *args: Any,
    chunk: int | None = None,
) -> list[Any]:
    """``[fn(item, *args) for item in items]``, on ``executor`` when one is given.

    ``fn`` must be a module-level (importable) function; ``args`` go with every chunk.
    """
    executor = check_executor(executor)
    items = list(items)
    if executor is None or len(items) <= 1:
        return _apply(fn, items, args)
    size = chunk or math.ceil(len(items) / (CHUNKS_PER_WORKER * workers_of(executor)))
    futures = [executor.submit(_apply, fn, part, args) for part in chunked(items, size)]
    return [r for f in futures for r in f.result()]

"""Independent jobs in forked worker processes.

The SfM's focal candidates and the fusion's per-frame plane sweeps are many small numpy and
scipy calls that hold the GIL (a thread pool of two ran them no faster, docs/benchmarks.md),
so a second core only helps from a second process. Fork, because the jobs read large
arrays (frames, depths) that a forked child shares copy-on-write instead of pickling; where
fork is not available (Windows, or macOS if Python defaults to spawn) the jobs run in
this process. Progress callbacks stay in the parent: `in_worker()` tells code running in
a child to skip them.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

__all__ = ["parallel_map", "in_worker", "default_workers"]

_job: Callable[[Any], Any] | None = None  # the function the forked workers run
_items: Sequence[Any] = ()
_in_worker = False


def in_worker() -> bool:
    """Whether this code runs in a worker of `parallel_map`."""
    return _in_worker


def default_workers() -> int:
    """The CPU cores this process may use."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not on Linux
        return max(os.cpu_count() or 1, 1)


def _mark_worker() -> None:
    global _in_worker
    _in_worker = True


def _run(index: int) -> Any:
    return _job(_items[index])


def parallel_map(fn: Callable[[Any], Any], items: Sequence[Any], workers: int,
                 chunksize: int = 1) -> Iterator[Any]:
    """fn(item) for each item, in order, from up to `workers` forked processes.

    Serial (in this process) when workers <= 1, for a single item, inside a worker, while
    another map runs, or where fork is unavailable. fn may be a closure: the workers
    inherit it by fork, only the results are pickled. Results are yielded as they come, in
    the order of items.
    """
    global _job, _items
    # _job set: another map of this process is running (from another thread)
    if (workers <= 1 or len(items) <= 1 or _in_worker or _job is not None
            or "fork" not in multiprocessing.get_all_start_methods()):
        for item in items:
            yield fn(item)
        return
    _job, _items = fn, items
    pool = ProcessPoolExecutor(max_workers=min(workers, len(items)),
                               mp_context=multiprocessing.get_context("fork"),
                               initializer=_mark_worker)
    try:
        yield from pool.map(_run, range(len(items)), chunksize=max(chunksize, 1))
    finally:
        # a caller that stops early (an error, a cancelled run) drops the jobs not started
        pool.shutdown(wait=True, cancel_futures=True)
        _job, _items = None, ()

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
import signal
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

__all__ = ["parallel_map", "in_worker", "can_fork", "default_workers", "BackgroundJob"]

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


def _run_chunk(start: int, stop: int) -> list[Any]:
    return [_job(_items[i]) for i in range(start, stop)]


#: chunks a map keeps submitted per worker beyond the one the caller waits for: enough to
#: keep the workers busy, few enough that results a slow caller has not taken yet do not
#: pile up (a 1,000-frame fusion's per-frame voxel sums, ~9 MB each)
_CHUNKS_AHEAD = 2


def parallel_map(fn: Callable[[Any], Any], items: Sequence[Any], workers: int,
                 chunksize: int = 1) -> Iterator[Any]:
    """fn(item) for each item, in order, from up to `workers` forked processes.

    Serial (in this process) when workers <= 1, for a single item, inside a worker, while
    another map runs, or where fork is unavailable. fn may be a closure: the workers
    inherit it by fork, only the results are pickled. Results are yielded as they come, in
    the order of items; at most a few chunks per worker are computed ahead of the caller.
    """
    global _job, _items
    # _job set: another map of this process is running (from another thread)
    if workers <= 1 or len(items) <= 1 or _job is not None or not can_fork():
        for item in items:
            yield fn(item)
        return
    _job, _items = fn, items
    workers = min(workers, len(items))
    step = max(chunksize, 1)
    chunks = iter(range(0, len(items), step))
    pool = ProcessPoolExecutor(max_workers=workers,
                               mp_context=multiprocessing.get_context("fork"),
                               initializer=_mark_worker)
    try:
        pending: deque = deque()

        def submit() -> None:
            start = next(chunks, None)
            if start is not None:
                pending.append(pool.submit(_run_chunk, start, min(start + step, len(items))))

        for _ in range(workers * (1 + _CHUNKS_AHEAD)):
            submit()
        while pending:
            done = pending.popleft().result()
            submit()
            yield from done
    finally:
        # a caller that stops early (an error, a cancelled run) drops the jobs not started
        pool.shutdown(wait=True, cancel_futures=True)
        _job, _items = None, ()


def can_fork() -> bool:
    """Whether `BackgroundJob` can run its job in a child process from here."""
    return not _in_worker and "fork" in multiprocessing.get_all_start_methods()


def _run_in_child(fn: Callable[[], Any], conn) -> None:
    _mark_worker()
    # a SIGTERM handler inherited from the parent (a training loop's checkpoint-and-stop)
    # would only set a flag: `cancel` must stop this process
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        outcome = ("ok", fn())
    except BaseException as err:  # noqa: BLE001 -- handed to the parent, raised there
        err.add_note(f"raised in a background process:\n{traceback.format_exc()}")
        outcome = ("error", err)
    try:
        conn.send(outcome)
    except Exception as err:  # noqa: BLE001 -- e.g. a result that does not pickle
        conn.send(("error", RuntimeError(f"background job result not sent: {err}")))
    finally:
        conn.close()


class BackgroundJob:
    """fn() in a forked child process while the caller works on something else.

    `result()` waits for it and returns its value or raises its exception (once: call it
    once); `cancel()` stops it. Where a child cannot be forked (no fork, `start=False`, or
    already inside a worker), fn runs in this process when `result()` is called, so the
    caller's code is the same either way. fn may be a closure (the child inherits it by
    fork); its result is pickled back.
    """

    def __init__(self, fn: Callable[[], Any], start: bool = True):
        self._fn = fn
        self._process = None
        self._conn = None
        if start and can_fork():
            ctx = multiprocessing.get_context("fork")
            receive, send = ctx.Pipe(duplex=False)
            self._process = ctx.Process(target=_run_in_child, args=(fn, send), daemon=True)
            self._process.start()
            send.close()
            self._conn = receive

    @property
    def forked(self) -> bool:
        """Whether fn runs in a child process."""
        return self._process is not None

    def result(self, waiting: Callable[[], None] | None = None, every_s: float = 0.5) -> Any:
        """fn's return value (its exception is raised here). While a forked child is still
        at work, waiting() is called every every_s seconds (progress, cancellation); what
        it raises ends the wait and leaves the child running for `cancel()`."""
        if self._process is None:
            return self._fn()
        if waiting is not None:
            while not self._conn.poll(every_s):
                waiting()
        try:
            outcome = self._conn.recv()
        except EOFError:  # the child died without a word (killed, out of memory)
            outcome = None
        finally:
            self._conn.close()
            self._process.join()
        if outcome is None:
            raise RuntimeError(f"background job died (exit code {self._process.exitcode})")
        if outcome[0] == "ok":
            return outcome[1]
        raise outcome[1]

    def cancel(self) -> None:
        """Stop the child, if there is one and it is still running."""
        if self._process is None:
            return
        self._conn.close()  # a child blocked sending its result gets a broken pipe
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=2)
            if self._process.is_alive():  # SIGTERM caught or ignored after all
                self._process.kill()
                self._process.join()

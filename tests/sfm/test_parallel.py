"""Forked jobs: same results in the same order as a serial map, closures allowed, errors
passed back, no nesting, and the children know they are workers; a background job beside
the caller's own work."""

import os
import time

import numpy as np
import pytest

from sfm.parallel import BackgroundJob, can_fork, default_workers, in_worker, parallel_map


def test_results_match_a_serial_map_in_order_and_come_from_other_processes():
    data = np.arange(12.0)  # read by the children through the closure (fork)

    def job(i: int) -> tuple[float, int, bool]:
        return float(data[i] ** 2), os.getpid(), in_worker()

    out = list(parallel_map(job, list(range(12)), workers=2, chunksize=2))
    assert [v for v, _, _ in out] == [float(i * i) for i in range(12)]
    assert all(flag for _, _, flag in out)
    assert os.getpid() not in {pid for _, pid, _ in out}
    assert not in_worker()


def test_one_worker_or_one_item_runs_here():
    out = list(parallel_map(lambda i: (i, os.getpid()), [0, 1, 2], workers=1))
    assert out == [(i, os.getpid()) for i in range(3)]
    assert list(parallel_map(lambda i: os.getpid(), [5], workers=4)) == [os.getpid()]


def test_a_failing_job_raises_in_the_parent():
    def job(i: int) -> int:
        if i == 3:
            raise ValueError("job 3 failed")
        return i

    with pytest.raises(ValueError, match="job 3 failed"):
        list(parallel_map(job, list(range(6)), workers=2))


def test_nested_maps_run_serially_inside_a_worker():
    def inner(i: int) -> int:
        return os.getpid()

    def outer(i: int) -> bool:
        return len(set(parallel_map(inner, [0, 1, 2], workers=2))) == 1

    assert all(parallel_map(outer, [0, 1], workers=2))
    assert default_workers() >= 1


def test_a_caller_that_stops_early_leaves_the_pool_usable_again():
    results = parallel_map(lambda i: i, list(range(40)), workers=2)
    assert next(results) == 0
    results.close()  # e.g. a cancelled run
    assert list(parallel_map(lambda i: (i, in_worker()), [0, 1], workers=2)) == [
        (0, True), (1, True)]


def test_a_background_job_runs_in_a_child_beside_the_caller():
    data = np.arange(5.0)
    job = BackgroundJob(lambda: (float(data.sum()), os.getpid(), in_worker()))
    assert job.forked == can_fork()
    mine = float((data ** 2).sum())  # the caller's own work meanwhile
    total, pid, flag = job.result()
    assert (mine, total) == (30.0, 10.0)
    assert pid != os.getpid() and flag and not in_worker()


def test_a_background_job_not_started_runs_here_when_asked():
    job = BackgroundJob(lambda: (os.getpid(), in_worker()), start=False)
    assert not job.forked
    assert job.result() == (os.getpid(), False)


def test_a_background_job_inside_a_worker_runs_in_that_worker():
    def outer(i: int) -> bool:
        job = BackgroundJob(os.getpid)
        return not job.forked and job.result() == os.getpid()

    assert all(parallel_map(outer, [0, 1], workers=2))


def test_a_background_error_is_raised_by_result_with_the_child_traceback():
    def fails() -> None:
        raise KeyError("no such frame")

    job = BackgroundJob(fails)
    with pytest.raises(KeyError, match="no such frame") as info:
        job.result()
    assert any("background process" in note for note in getattr(info.value, "__notes__", []))


def test_cancel_stops_a_running_background_job():
    job = BackgroundJob(lambda: time.sleep(60))
    start = time.perf_counter()
    job.cancel()
    assert time.perf_counter() - start < 10
    job.cancel()  # twice is harmless


@pytest.mark.skipif(not can_fork(), reason="needs fork")
def test_the_wait_for_a_background_job_calls_back_and_can_be_ended_by_it():
    calls = []
    job = BackgroundJob(lambda: time.sleep(0.5) or 7)
    assert job.result(waiting=lambda: calls.append(1), every_s=0.05) == 7
    assert len(calls) >= 3  # the child slept 0.5 s: called about every 0.05 s meanwhile

    class Stop(Exception):
        pass

    def stop() -> None:
        raise Stop

    job = BackgroundJob(lambda: time.sleep(60))
    start = time.perf_counter()
    with pytest.raises(Stop):
        job.result(waiting=stop, every_s=0.05)
    job.cancel()  # the child the ended wait left running
    assert time.perf_counter() - start < 10


def test_a_slow_caller_is_not_buried_in_results_computed_ahead():
    import multiprocessing

    started = multiprocessing.get_context("fork").Value("i", 0)

    def job(i: int) -> int:
        with started.get_lock():
            started.value += 1
        return i

    results = parallel_map(job, list(range(40)), workers=2)
    assert next(results) == 0
    time.sleep(0.5)  # the workers would finish all 40 meanwhile if every job were queued
    assert started.value <= 1 + 2 * 3  # the chunk taken and three per worker ahead
    assert list(results) == list(range(1, 40))


def test_cancel_stops_a_child_blocked_on_a_big_result_despite_a_sigterm_handler():
    import signal

    # a handler that only sets a flag (as the training loops install) is not inherited
    # into the child's way, and a child blocked sending a result larger than the pipe's
    # buffer is not waited for
    previous = signal.signal(signal.SIGTERM, lambda *a: None)
    try:
        job = BackgroundJob(lambda: np.zeros(10_000_000))
        time.sleep(1.0)  # the child is blocked writing 80 MB into the pipe by now
        start = time.perf_counter()
        job.cancel()
        assert time.perf_counter() - start < 10
    finally:
        signal.signal(signal.SIGTERM, previous)

"""Forked jobs: same results in the same order as a serial map, closures allowed, errors
passed back, no nesting, and the children know they are workers."""

import os

import numpy as np
import pytest

from sfm.parallel import default_workers, in_worker, parallel_map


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

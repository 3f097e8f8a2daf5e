"""Limit BLAS threads while the solvers run.

The solvers make many small vector operations (LSMR inside least_squares); a multi-threaded
OpenBLAS wakes its threads for each one, which on a small, shared machine makes them
hundreds of times slower (a 23k-vector norm: 5 us on one thread, about 0.8 ms on two).
Uses threadpoolctl when it is installed, else does nothing.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

__all__ = ["blas_threads"]


@contextlib.contextmanager
def blas_threads(limit: int | None) -> Iterator[None]:
    """Context in which BLAS uses at most `limit` threads (None: leave it alone)."""
    if limit is None:
        yield
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional dependency
        yield
        return
    with threadpool_limits(limits=int(limit), user_api="blas"):
        yield

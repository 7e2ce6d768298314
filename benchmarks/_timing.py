"""The timing loop the benchmarks share: wall-clock seconds of repeated calls, each
one waited for on the device."""

from __future__ import annotations

import time

import jax

__all__ = ["timed"]


def timed(fn, repeats: int, warmup: int = 1):
    """``(seconds of each of ``repeats`` calls of fn, the result of the last warm-up call)``.

    ``warmup`` untimed calls come first (they compile); every call, timed or not, is
    waited for with ``jax.block_until_ready``, which returns non-JAX results as they
    are. Take the minimum for a best case or the median for a typical one.
    """
    out = None
    for _ in range(warmup):
        out = jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return times, out

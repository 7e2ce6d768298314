"""Resampling onto one clock: uniform grids, linear interpolation, gaps, causal holds.

Times are int64 nanoseconds throughout, so that a grid at a rate whose period is a
whole number of nanoseconds (50 Hz, 100 Hz, ...) hits recorded stamps exactly.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sorted_samples", "uniform_grid", "interp_linear", "latest_at_or_before", "gaps",
           "split_window"]


def sorted_samples(t, v):
    """Samples ``t [N]``, ``v [N, D]`` sorted by time; of equal stamps the last is kept."""
    t = np.asarray(t, np.int64)
    v = np.asarray(v)
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.ones(len(t), bool)
    keep[:-1] = t[1:] != t[:-1]
    return t[keep], v[keep]


def uniform_grid(t0: int, t1: int, step_ns: int) -> np.ndarray:
    """``t0 + k * step_ns`` for ``k = 0, 1, ...`` up to ``t1`` inclusive ([T] int64)."""
    if t1 < t0:
        return np.zeros(0, np.int64)
    n = (int(t1) - int(t0)) // int(step_ns) + 1
    return int(t0) + np.arange(n, dtype=np.int64) * int(step_ns)


def interp_linear(t, v, grid) -> np.ndarray:
    """Linear interpolation of ``v [N, D]`` at ``t [N]`` onto ``grid [T]`` -> ``[T, D]``.

    ``grid`` must lie within ``[t[0], t[-1]]`` (no extrapolation). Times are taken
    relative to ``t[0]`` in float64 so that nanosecond stamps of the epoch (~1.7e18)
    keep their precision.
    """
    t = np.asarray(t, np.int64)
    grid = np.asarray(grid, np.int64)
    if len(grid) and (grid[0] < t[0] or grid[-1] > t[-1]):
        raise ValueError("grid reaches outside the samples' time span")
    tr = (t - t[0]).astype(np.float64)
    gr = (grid - t[0]).astype(np.float64)
    v = np.asarray(v, np.float64).reshape(len(t), -1)
    return np.stack([np.interp(gr, tr, v[:, d]) for d in range(v.shape[1])], axis=1)


def latest_at_or_before(t, grid) -> np.ndarray:
    """Index of the last sample with ``t <= grid`` per grid time (-1 if none): causal."""
    return np.searchsorted(np.asarray(t, np.int64), np.asarray(grid, np.int64),
                           side="right") - 1


def gaps(t, max_gap_ns: int) -> list[tuple[int, int]]:
    """``(last stamp before, first stamp after)`` of every pause longer than ``max_gap_ns``."""
    t = np.asarray(t, np.int64)
    idx = np.flatnonzero(np.diff(t) > max_gap_ns)
    return [(int(t[i]), int(t[i + 1])) for i in idx]


def split_window(window: tuple[int, int], cuts) -> list[tuple[int, int]]:
    """Splits ``(start, end)`` by removing each open interval ``(a, b)`` in ``cuts``."""
    pieces = [window]
    for a, b in sorted(cuts):
        nxt = []
        for s, e in pieces:
            if b <= s or a >= e:
                nxt.append((s, e))
                continue
            if a > s:
                nxt.append((s, a))
            if b < e:
                nxt.append((b, e))
        pieces = nxt
    return pieces

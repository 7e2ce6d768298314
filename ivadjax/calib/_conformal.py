"""Split-conformal thresholds and the binomial interval of a measured false-alarm rate.

Given n normal calibration scores s_1..s_n and a fresh normal score s exchangeable with
them, the threshold t = s_(r), the r-th smallest with

    r = ceil((n + 1)(1 - a)),

satisfies P(s > t) <= a (and, without ties, P(s > t) >= a - 1 / (n + 1)), whatever the
scores' distribution. The rank needs r <= n, i.e. n >= (1 - a) / a normal scores:
about 99 for a = 1 %, 19 for 5 %, 9 for 10 %.
"""

from __future__ import annotations

import math
from fractions import Fraction

import jax.numpy as jnp
import numpy as np

from ivadjax._checks import (as_float_array, check_finite, check_int, check_range, check_rank,
                             is_concrete)

__all__ = ["conformal_rank", "min_calibration_size", "conformal_threshold",
           "binomial_interval", "false_alarm_rate"]


def _exact(a: float) -> Fraction:
    # The decimal the user wrote (0.1, not 0.1000000000000000055...), so that
    # (n + 1)(1 - a) lands on the integer it should, e.g. 90 for n = 99, a = 0.1.
    return Fraction(repr(float(a)))


def conformal_rank(n: int, false_alarm_rate: float) -> int:
    """``r = ceil((n + 1)(1 - a))``, the 1-based rank of the conformal threshold.

    May exceed n (then no finite threshold gives the guarantee; see
    ``min_calibration_size``).
    """
    n = check_int("n", n, minimum=1)
    a = check_range("false_alarm_rate", false_alarm_rate, low=0.0, high=1.0,
                    low_open=True, high_open=True)
    return math.ceil((n + 1) * (1 - _exact(a)))


def min_calibration_size(false_alarm_rate: float) -> int:
    """The smallest n with ``ceil((n + 1)(1 - a)) <= n``, i.e. ``ceil(1 / a) - 1``."""
    a = check_range("false_alarm_rate", false_alarm_rate, low=0.0, high=1.0,
                    low_open=True, high_open=True)
    q = _exact(a)
    n = max(1, math.ceil((1 - q) / q))
    while math.ceil((n + 1) * (1 - q)) > n:  # guard; the closed form is exact in Fractions
        n += 1
    return n


def _concrete_scores(name, x) -> np.ndarray:
    """``x`` as a 1-D floating numpy array (at least float32), checked finite."""
    try:
        s = np.asarray(x)
    except Exception as err:  # ragged lists and the like
        raise ValueError(f"{name} must be array-like: {err}") from None
    if not (np.issubdtype(s.dtype, np.floating) or np.issubdtype(s.dtype, np.integer)):
        raise ValueError(f"{name} must be numeric, got dtype {s.dtype}")
    check_rank(name, s, 1, "[N]")
    s = s.astype(np.promote_types(s.dtype, np.float32)) if np.issubdtype(s.dtype, np.floating) \
        else s.astype(np.float64)
    check_finite(name, s)
    return s


def conformal_threshold(normal_scores, false_alarm_rate: float, *,
                        allow_infinite: bool = False):
    """The split-conformal threshold: the ``ceil((N + 1)(1 - a))``-th smallest score.

    A fresh normal score exchangeable with the calibration scores exceeds it with
    probability at most ``a`` (an anomaly is ``score > threshold``).

    Args:
        normal_scores: ``[N]`` finite scores of normal calibration frames or episodes that
            no fit used.
        false_alarm_rate: ``a`` in (0, 1).
        allow_infinite: when ``N`` is too small for ``a`` (``ceil((N + 1)(1 - a)) > N``),
            return ``+inf`` (never alarm) instead of raising.

    Returns:
        A scalar in the scores' dtype: a numpy scalar for concrete scores (float64
        scores stay float64), a jax scalar under ``jit``.

    Raises:
        ValueError: bad arguments, or too few scores (the message says how many are
            needed) unless ``allow_infinite``.

    Example:
        >>> float(conformal_threshold(jnp.arange(1.0, 100.0), 0.1))  # r = ceil(100 * 0.9)
        90.0
    """
    concrete = is_concrete(normal_scores)
    if concrete:  # numpy keeps float64 scores exact and compiles nothing per size
        s = _concrete_scores("normal_scores", normal_scores)
    else:
        s = as_float_array("normal_scores", normal_scores, rank=1)
    n = int(s.shape[0])
    if n < 1:
        raise ValueError("normal_scores must not be empty")
    r = conformal_rank(n, false_alarm_rate)
    if r > n:
        if allow_infinite:
            return s.dtype.type(np.inf) if concrete else jnp.asarray(jnp.inf, s.dtype)
        raise ValueError(
            f"normal_scores has {n} scores; a false_alarm_rate of {false_alarm_rate:g} needs at "
            f"least {min_calibration_size(false_alarm_rate)} (ceil((n + 1)(1 - a)) <= n), or pass "
            "allow_infinite=True to get +inf")
    if concrete:
        return np.partition(s, r - 1)[r - 1]
    return jnp.sort(s)[r - 1]


def _log_binom_pmf_table(n: int):
    k = np.arange(n + 1)
    # log C(n, k) by a cumulative sum of log((n - j + 1) / j): exact to rounding, no scipy.
    steps = np.log(np.arange(n, 0, -1, dtype=np.float64)) - np.log(np.arange(1, n + 1))
    return k, np.concatenate([[0.0], np.cumsum(steps)])


def _tail(logc, ks, p, upper: bool, k: int):
    """``P(X >= k)`` (upper) or ``P(X <= k)`` for X ~ Binomial(n, p), in float64."""
    n = ks.size - 1
    sel = ks >= k if upper else ks <= k
    lp = logc[sel] + ks[sel] * math.log(p) + (n - ks[sel]) * math.log1p(-p)
    top = lp.max()
    return math.exp(top) * float(np.exp(lp - top).sum())


def _bisect(fn, target, increasing: bool, iters: int = 200):
    lo, hi = 0.0, 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if (fn(mid) < target) == increasing:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def binomial_interval(k: int, n: int, confidence_level: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson (exact) interval for a binomial proportion ``k / n``.

    ``low`` solves ``P(X >= k | p) = (1 - c) / 2`` and ``high`` solves
    ``P(X <= k | p) = (1 - c) / 2`` (X ~ Binomial(n, p)), found by bisection on the
    binomial tails summed in float64 (log space). ``low = 0`` if ``k = 0``,
    ``high = 1`` if ``k = n``. Its coverage is at least ``c`` for every p.

    Args:
        k: number of events (false alarms), ``0 <= k <= n``.
        n: number of trials (normal frames or episodes), ``n >= 1``.
        confidence_level: ``c`` in (0, 1).

    Returns:
        ``(low, high)`` floats.
    """
    n = check_int("n", n, minimum=1)
    k = check_int("k", k, minimum=0, maximum=n)
    c = check_range("confidence_level", confidence_level, low=0.0, high=1.0,
                    low_open=True, high_open=True)
    half = 0.5 * (1.0 - c)
    ks, logc = _log_binom_pmf_table(n)
    low = 0.0 if k == 0 else _bisect(lambda p: _tail(logc, ks, p, True, k), half, True)
    high = 1.0 if k == n else _bisect(lambda p: _tail(logc, ks, p, False, k), half, False)
    return low, high


def false_alarm_rate(normal_scores, threshold, confidence_level: float = 0.95) -> dict:
    """The achieved false-alarm rate of ``score > threshold`` on fresh normal scores.

    Args:
        normal_scores: ``[N]`` scores of normal frames or episodes not used to calibrate.
        threshold: the decision threshold.
        confidence_level: of the Clopper-Pearson interval.

    Returns:
        ``{"rate", "low", "high", "alarms", "n"}``.
    """
    s = _concrete_scores("normal_scores", normal_scores)
    if s.size == 0:
        raise ValueError("normal_scores must hold at least one score, got none")
    try:
        t = float(threshold)
    except (TypeError, ValueError):
        raise ValueError(f"threshold must be a number, got {threshold!r}") from None
    if np.isnan(t):
        raise ValueError("threshold must be a number (inf for never), got NaN")
    k = int(np.sum(s > t))
    low, high = binomial_interval(k, s.size, confidence_level)
    return {"rate": k / s.size, "low": low, "high": high, "alarms": k, "n": int(s.size)}

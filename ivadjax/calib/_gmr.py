"""Conformal thresholds for the GMR detector, per mixture component (Mondrian) or per episode.

The detector decides ``anomaly = max_m D_m / D_max[m, k*] > 1`` (eq. 4, modalities fused).
Calibration keeps the relative scale of the modalities' thresholds from the fit and
rescales each component's column: with the fused calibration score

    s_n = max_m D_m(n) / D_max[m, k*_n]      (the fitted detector's fused eps)

``frame`` level, per component: ``t_k`` = conformal threshold of {s_n : k*_n = k} at rate a
and ``D_max'[:, k] = t_k D_max[:, k]``, so that ``eps' > 1  <=>  s > t_k``, and a fresh
normal frame whose active component is k raises a false alarm with probability <= a
(Mondrian, i.e. class-conditional, conformal prediction; hence also overall).
A component with too few calibration frames for the rate takes the threshold pooled
over all frames (listed in ``stats["pooled_components"]``; its guarantee is then only
the pooled, marginal one).

``episode`` level: ``s_e = max over the episode's frames of s_n``, one threshold t over
episodes, ``D_max' = t D_max``: a fresh normal episode has any false alarm with
probability <= a.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np

from ivadjax._checks import as_float_array, check_choice, check_range
from ivadjax.calib._conformal import conformal_rank, conformal_threshold, min_calibration_size
from ivadjax.gmm import GMRDetector, condition, gmr_detect

__all__ = ["ThresholdCalibration", "DEFAULT_TABLE_RATES", "gmr_calibration_scores",
           "calibrate_gmr", "calibrate_gmr_thresholds"]

DEFAULT_TABLE_RATES = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)


class ThresholdCalibration(NamedTuple):
    """A conformal calibration of a GMR detector's thresholds.

    Attributes:
        detector: the detector with thresholds ``d_max`` set at ``false_alarm_rate``.
        false_alarm_rate: the target a.
        level: ``"frame"`` or ``"episode"``.
        rates: ``[L]`` rates of the threshold table (those with enough data).
        table: ``[L, M, K]`` thresholds ``D_max'`` at each rate of ``rates``.
        stats: scalars and flat lists: ``num_scores``, ``component_counts`` ``[K]``,
            ``pooled_components``, ``scale`` ``[K]`` (the factors t_k), ``min_scores``.
    """

    detector: GMRDetector
    false_alarm_rate: float
    level: str
    rates: np.ndarray  # [L]
    table: np.ndarray  # [L, M, K]
    stats: dict


def gmr_calibration_scores(detector: GMRDetector, x_in, x_out):
    """Fused eps and the active component of each calibration frame.

    Returns:
        ``(s [N], k [N])`` numpy: ``s_n = max_m D_m / D_max[m, k*_n]`` and ``k*_n``.
    """
    out = gmr_detect(detector, x_in, x_out)
    i = detector.num_inputs
    cond = condition(detector.gmm, x_in, tuple(range(i)),
                     tuple(range(i, i + detector.num_outputs)))
    return np.asarray(out.eps, np.float64), np.asarray(jnp.argmax(cond.weights, axis=1))


def _scales(s, comp, k, rate, level, episode_ids, per_component):
    """Per-component scale factors ``t [K]`` and the components that were pooled."""
    if level == "episode":
        _, inv = np.unique(episode_ids, return_inverse=True)
        ep = np.full(inv.max() + 1, -np.inf)
        np.maximum.at(ep, inv, s)
        return np.full(k, float(conformal_threshold(ep, rate))), [], ep.size
    pooled = float(conformal_threshold(s, rate))
    if not per_component:
        return np.full(k, pooled), [], s.size
    t, pooled_ids = np.empty(k), []
    for j in range(k):
        sj = s[comp == j]
        if sj.size and conformal_rank(sj.size, rate) <= sj.size:
            t[j] = float(conformal_threshold(sj, rate))
        else:
            t[j] = pooled
            pooled_ids.append(j)
    return t, pooled_ids, s.size


def calibrate_gmr(detector: GMRDetector, x_in, x_out, false_alarm_rate: float, *,
                  level: str = "frame", episode_ids=None, per_component: bool = True,
                  table_rates: Sequence[float] = DEFAULT_TABLE_RATES) -> ThresholdCalibration:
    """Sets the detector's thresholds by split-conformal calibration on normal data.

    Args:
        detector: a fitted ``GMRDetector`` (its thresholds fix the modalities' relative
            scale; calibration rescales each component).
        x_in: ``[N, I]`` inputs of normal calibration frames that no fit used.
        x_out: ``[N, O]`` their outputs.
        false_alarm_rate: target a in (0, 1): per frame (``level="frame"``) or per
            episode (``level="episode"``, an episode alarms if any frame does).
        level: ``"frame"`` or ``"episode"``.
        episode_ids: ``[N]`` integer episode of each frame (required for ``"episode"``).
        per_component: frame level only: one threshold per mixture component (Mondrian)
            rather than one pooled over frames.
        table_rates: further rates for the threshold table stored in exports (an
            operator may switch ``false_alarm_rate`` between them on the robot); rates
            without enough data for the guarantee are left out.

    Returns:
        ``ThresholdCalibration``.

    Raises:
        ValueError: bad arguments, or fewer calibration scores than the rate needs
            (the message says how many).
    """
    level = check_choice("level", level, ("frame", "episode"))
    a = check_range("false_alarm_rate", false_alarm_rate, low=0.0, high=1.0,
                    low_open=True, high_open=True)
    x_in = as_float_array("x_in", x_in, rank=2)
    x_out = as_float_array("x_out", x_out, rank=2)
    n = x_in.shape[0]
    if level == "episode":
        if episode_ids is None:
            raise ValueError("episode_ids ([N] episode of each frame) is required for "
                             "level='episode'")
        episode_ids = np.asarray(episode_ids)
        if episode_ids.shape != (n,) or not np.issubdtype(episode_ids.dtype, np.integer):
            raise ValueError(f"episode_ids must be an integer array of shape [N] = ({n},), got "
                             f"{episode_ids.dtype} {episode_ids.shape}")
    s, comp = gmr_calibration_scores(detector, x_in, x_out)
    k = int(detector.gmm.num_components)
    t, pooled, num_scores = _scales(s, comp, k, a, level, episode_ids, per_component)
    d_max = np.asarray(detector.d_max, np.float64)
    rates = sorted({float(r) for r in table_rates} | {a})
    kept, table = [], []
    for r in rates:
        if num_scores < min_calibration_size(r):
            continue
        tr = t if r == a else _scales(s, comp, k, r, level, episode_ids, per_component)[0]
        kept.append(r)
        table.append(d_max * tr[None, :])
    new = detector.replace(d_max=jnp.asarray(d_max * t[None, :], detector.d_max.dtype))
    stats: dict[str, Any] = {
        "num_scores": int(num_scores),
        "component_counts": np.bincount(comp, minlength=k).astype(int).tolist(),
        "pooled_components": pooled,
        "scale": t.tolist(),
        "min_scores": int(min_calibration_size(a)),
        "per_component": bool(per_component and level == "frame"),
    }
    return ThresholdCalibration(detector=new, false_alarm_rate=a, level=level,
                                rates=np.asarray(kept), table=np.stack(table), stats=stats)


def calibrate_gmr_thresholds(detector: GMRDetector, x_in, x_out, false_alarm_rate: float,
                             **kwargs) -> GMRDetector:
    """``calibrate_gmr(...).detector``: the detector with conformal thresholds."""
    return calibrate_gmr(detector, x_in, x_out, false_alarm_rate, **kwargs).detector

"""Evaluation of an experiment's methods, as a robot would see them online.

Raw per-frame decisions pass through the **causal** majority filter (the decision at
frame t reads frames up to t only) before any headline metric; the offline
(centred) filter of seed 002 is reported beside it as a labelled extra. Metrics are
``ivadjax.eval.frame_metrics`` pooled over the test episodes and per anomaly kind.

The delay / false-alarm trade-off sweeps each method's decision threshold and
records, per point, the event delay and the false alarms per normal episode (plus
early false alarms in anomalous episodes): a method detects earlier than another
when its curve lies below the other's.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence, Union

import numpy as np

from ivadjax._checks import check_episodes, check_positive_int
from ivadjax._types import Episodes

__all__ = ["evaluate", "tradeoff_curve", "filtered", "METRIC_NAMES"]

#: The columns of the results table (seed 002's Table I plus event delay and early
#: false alarms).
METRIC_NAMES = ("accuracy", "precision", "recall", "f1", "f1_at_50", "delay", "event_delay",
                "early_false_alarms")


def filtered(pred, window: int, *, causal: bool = True) -> np.ndarray:
    """``pred [B, T]`` through the majority filter (causal by default)."""
    from ivadjax import eval as ev

    return np.asarray(ev.majority_filter(np.asarray(pred, bool), window, causal=causal))


def evaluate(preds: Mapping[str, np.ndarray], episodes: Episodes, *,
             window: Union[int, Mapping[str, int]] = 8, offline_column: bool = True) -> dict:
    """Frame metrics per method, overall and per anomaly kind.

    Args:
        preds: ``{method: [B, T] raw boolean decisions}``.
        episodes: the episodes they were made on (labels, anomaly kinds, ``dt``).
        window: majority-filter window in frames (seed 002: 8), or ``{method:
            window}`` naming every method's own window.
        offline_column: also report the offline-filtered metrics under ``"offline"``.

    Returns:
        ``{method: {metric: value, ..., "window": frames, "per_anomaly": {kind:
        {...}}, "offline": {...}}}``; headline values use the causal filter.
    """
    from ivadjax import eval as ev

    check_episodes(episodes)
    windows = _windows(window, preds)
    label = np.asarray(episodes.label, bool)
    anomaly = np.asarray(episodes.anomaly)
    dt = float(episodes.dt)
    out = {}
    for method, raw in preds.items():
        raw = np.asarray(raw, bool)
        if raw.shape != label.shape:
            raise ValueError(f"preds[{method!r}] must have shape {label.shape}, got {raw.shape}")
        w = windows[method]
        f = filtered(raw, w, causal=True)
        res = ev.frame_metrics(f, label, dt=dt)
        res["window"] = w
        res["per_anomaly"] = {
            kind: ev.frame_metrics(f[anomaly == a], label[anomaly == a], dt=dt)
            for a, kind in enumerate(episodes.anomaly_names) if (anomaly == a).any()}
        if offline_column:
            res["offline"] = ev.frame_metrics(filtered(raw, w, causal=False), label, dt=dt)
        out[method] = res
    return out


def _windows(window, methods) -> dict:
    """``{method: window}`` from one window or a mapping that names every method."""
    if not isinstance(window, Mapping):
        w = check_positive_int("window", window)
        return {m: w for m in methods}
    missing = [m for m in methods if m not in window]
    if missing:
        raise ValueError(f"window names no window for method(s) {missing}")
    return {m: check_positive_int(f"window[{m!r}]", window[m]) for m in methods}


def tradeoff_curve(decide, thresholds: Sequence[float], episodes: Episodes, *,
                   window: int = 8) -> dict:
    """Event delay against false alarms as a decision threshold moves.

    Args:
        decide: ``threshold -> [B, T]`` raw boolean decisions of one method.
        thresholds: the thresholds to try (e.g. a scale on every expert's threshold,
            or the gate's probability threshold).
        episodes: the episodes decided on.
        window: majority-filter window (causal).

    Returns:
        ``{"threshold": [...], "event_delay": [...], "false_alarms_per_normal": [...],
        "early_false_alarms": [...], "recall": [...], "f1_at_50": [...]}`` (lists).
    """
    from ivadjax import eval as ev

    label = np.asarray(episodes.label, bool)
    normal = ~label.any(axis=1)
    rows = {k: [] for k in ("threshold", "event_delay", "false_alarms_per_normal",
                            "early_false_alarms", "recall", "f1_at_50")}
    for thr in thresholds:
        f = filtered(decide(float(thr)), window, causal=True)
        m = ev.frame_metrics(f, label, dt=float(episodes.dt))
        rows["threshold"].append(float(thr))
        rows["event_delay"].append(m["event_delay"])
        rows["false_alarms_per_normal"].append(
            float(np.sum(f[normal].any(axis=1)) / max(int(normal.sum()), 1)))
        rows["early_false_alarms"].append(m["early_false_alarms"])
        rows["recall"].append(m["recall"])
        rows["f1_at_50"].append(m["f1_at_50"])
    return rows


def curve_below(a: Mapping, b: Mapping, *, grid: Sequence[float] = None) -> float:
    """Share of false-alarm levels at which curve ``a``'s event delay is at most ``b``'s.

    Both curves are read as the lowest event delay reached at or under each level of
    false alarms per normal episode (a step function). A level that only one curve
    reaches at any of its thresholds counts for that curve (the other has no operating
    point with so few false alarms); levels that neither reaches are skipped.
    """
    grid = np.linspace(0.0, 0.5, 26) if grid is None else np.asarray(grid)

    def best(c, level):
        d = [e for e, fa in zip(c["event_delay"], c["false_alarms_per_normal"])
             if fa <= level + 1e-12 and e is not None and math.isfinite(e)]
        return min(d) if d else None

    wins = total = 0
    for g in grid:
        da, db = best(a, g), best(b, g)
        if da is None and db is None:
            continue
        total += 1
        wins += db is None or (da is not None and da <= db + 1e-9)
    return wins / total if total else math.nan

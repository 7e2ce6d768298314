"""Frame-wise and event metrics of seed 002 (§IV), and the majority post-filter.

Definitions (per task, pooled over its episodes ``[B, T]``):

- accuracy, precision, recall, F1: over all frames of all episodes.
- F1@50: an anomalous episode counts as detected (true positive) when the IoU of its
  predicted and ground-truth anomalous frames exceeds 0.5; otherwise it is a false
  negative. Every episode with predicted frames whose IoU with its ground truth is at
  most 0.5 (a normal episode with any alarm included) is a false positive, so a badly
  placed detection is both a miss and a false alarm. F1@50 = 2TP / (2TP + FP + FN).
- delay: over anomalous episodes with at least one predicted frame, the mean of
  (first predicted frame - first ground-truth frame) * dt, in seconds; negative means
  the alarm came early. Anomalous episodes without any alarm are counted in
  ``missed`` and left out of the mean; with none detected the delay is NaN (and
  ``detected`` is 0).
- event_delay: the delay of the alarm that actually meets the anomaly. Over anomalous
  episodes where some predicted frame is also a ground-truth frame, the mean of
  (first frame of the run of consecutive predicted frames that holds the first such
  frame - first ground-truth frame) * dt. An alarm that ends before the anomaly
  starts is a false alarm, not an early detection: ``delay`` counts it as early,
  ``event_delay`` does not. An alarm that starts early and lasts into the anomaly
  counts as early in both. ``early_false_alarms`` counts the anomalous episodes
  with such a separate alarm before their detection.
"""

from __future__ import annotations

import functools
import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import check_positive_int, is_concrete

__all__ = ["frame_metrics", "majority_filter", "detection_runs"]


def _as_bool_bt(name: str, x) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2:
        raise ValueError(f"{name} must have shape [B, T] (or [T]), got {x.shape}")
    if x.dtype != bool:
        if not np.isin(x, (0, 1)).all():
            raise ValueError(f"{name} must be boolean (or 0/1), got values outside {{0, 1}}")
        x = x.astype(bool)
    return x


def _pred_and_label(pred, label):
    """Both as boolean ``[B, T]`` arrays of one shape (named errors otherwise)."""
    pred = _as_bool_bt("pred", pred)
    label = _as_bool_bt("label", label)
    if pred.shape != label.shape:
        raise ValueError(f"pred and label must have the same shape, got {pred.shape} "
                         f"and {label.shape}")
    return pred, label


def _runs(pred: np.ndarray, label: np.ndarray) -> dict:
    """The detecting alarm run of each episode (checked boolean ``[B, T]`` inputs)."""
    b = pred.shape[0]
    hit = np.any(pred & label, axis=1)
    first_hit = np.argmax(pred & label, axis=1)
    idx = np.arange(pred.shape[1])
    last_off = np.maximum.accumulate(np.where(pred, -1, idx[None]), axis=1)  # [B, T]
    run_start = last_off[np.arange(b), first_hit] + 1
    first_label = np.where(label.any(axis=1), np.argmax(label, axis=1), -1)
    return {"first_label": first_label, "hit": hit, "run_start": np.where(hit, run_start, -1),
            "first_alarm": np.where(pred.any(axis=1), np.argmax(pred, axis=1), -1)}


def detection_runs(pred, label) -> dict:
    """Where each episode's detecting alarm run starts (the run ``event_delay`` measures).

    Args:
        pred: ``[B, T]`` (or ``[T]``) boolean predictions, usually filtered.
        label: ``[B, T]`` boolean ground truth.

    Returns:
        dict of int ``[B]`` arrays (``-1`` where there is none) and one bool ``[B]``:
        ``first_label`` (the first ground-truth frame), ``first_alarm`` (the first
        predicted frame), ``hit`` (some predicted frame is a ground-truth frame) and
        ``run_start`` (the first frame of the run of consecutive predicted frames
        that holds the first such frame). ``run_start < first_label`` is an alarm
        run that began before the anomaly and lasted into it; ``event_delay`` is the
        mean of ``(run_start - first_label) * dt`` over the hit episodes.
    """
    return _runs(*_pred_and_label(pred, label))


def frame_metrics(pred, label, *, dt: float) -> dict:
    """Frame-wise accuracy, precision, recall, F1, F1@50 and detection delay.

    Args:
        pred: ``[B, T]`` (or ``[T]``) boolean predictions, usually filtered.
        label: ``[B, T]`` boolean ground truth.
        dt: seconds between frames (> 0).

    Returns:
        dict with ``accuracy, precision, recall, f1, f1_at_50`` (floats in [0, 1]),
        ``delay`` and ``event_delay`` (seconds, NaN if nothing was detected), and the
        counts ``episodes, anomalous, detected, missed, false_alarms,
        early_false_alarms`` (definitions in the module docstring).
    """
    pred, label = _pred_and_label(pred, label)
    if not (isinstance(dt, numbers.Real) and not isinstance(dt, bool) and math.isfinite(dt)
            and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if pred.size == 0:
        raise ValueError(f"pred and label must hold at least one episode and frame, got shape "
                         f"{pred.shape}")
    tp = float(np.sum(pred & label)); fp = float(np.sum(pred & ~label))
    fn = float(np.sum(~pred & label)); tn = float(np.sum(~pred & ~label))
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0
    inter = np.sum(pred & label, axis=1); union = np.sum(pred | label, axis=1)
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    anomalous = label.any(axis=1); alarmed = pred.any(axis=1)
    ev_tp = int(np.sum(anomalous & (iou > 0.5)))
    ev_fn = int(np.sum(anomalous)) - ev_tp
    ev_fp = int(np.sum(alarmed & (iou <= 0.5)))
    f1_50 = 2 * ev_tp / (2 * ev_tp + ev_fp + ev_fn) if ev_tp + ev_fp + ev_fn else 1.0
    det = anomalous & alarmed
    runs = _runs(pred, label)  # the run of alarms holding the first alarmed label frame
    first_pred, first_gt = runs["first_alarm"], runs["first_label"]
    hit, run_start = runs["hit"], runs["run_start"]
    delays = (first_pred - first_gt)[det] * float(dt)
    event_delays = (run_start - first_gt)[hit] * float(dt)
    return {
        "accuracy": (tp + tn) / pred.size,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "f1_at_50": f1_50,
        "delay": float(np.mean(delays)) if delays.size else math.nan,
        "event_delay": float(np.mean(event_delays)) if event_delays.size else math.nan,
        "episodes": int(pred.shape[0]),
        "anomalous": int(np.sum(anomalous)),
        "detected": int(np.sum(det)),
        "missed": int(np.sum(anomalous & ~alarmed)),
        "false_alarms": int(np.sum(~anomalous & alarmed)),
        "early_false_alarms": int(np.sum(hit & (first_pred < run_start))),
    }


@functools.partial(jax.jit, static_argnames=("causal",))
def _majority(pred: jax.Array, window: jax.Array, causal: bool) -> jax.Array:
    # ``window`` is traced, so every window of one shape runs one compiled program
    t = pred.shape[1]
    c = jnp.concatenate([jnp.zeros((pred.shape[0], 1), jnp.int32),
                         jnp.cumsum(pred.astype(jnp.int32), axis=1)], axis=1)  # [B, T+1]
    idx = jnp.arange(t)
    if causal:
        lo, hi = jnp.maximum(idx - window + 1, 0), idx + 1
    else:  # window of `window` frames around t: `window // 2` before, the rest after
        lo = jnp.maximum(idx - window // 2, 0)
        hi = jnp.minimum(idx - window // 2 + window, t)
    votes = c[:, hi] - c[:, lo]
    return 2 * votes > (hi - lo)[None]


def majority_filter(pred, window: int = 8, *, causal: bool = False) -> jax.Array:
    """Majority vote over a sliding window of frames (seed 002 uses 8).

    A frame is anomalous when more than half of the frames in its window are.
    Offline (``causal=False``) the window spans ``window // 2`` frames before and the
    rest after the frame; online (``causal=True``) it is the last ``window`` frames,
    so the decision at frame t uses no future frame. Windows are cut at the
    episode's ends and the majority is taken over the frames inside.

    Args:
        pred: ``[B, T]`` (or ``[T]``) boolean predictions.
        window: window length in frames (>= 1).
        causal: use only past frames.

    Returns:
        Boolean array of the same shape as ``pred``.
    """
    window = check_positive_int("window", window)
    if is_concrete(pred):
        p = jnp.asarray(_as_bool_bt("pred", pred).reshape(np.shape(pred)))
    else:  # traced: the 0/1 check needs values
        p = jnp.asarray(pred)
    if p.ndim not in (1, 2):
        raise ValueError(f"pred must have shape [B, T] or [T], got {tuple(p.shape)}")
    if p.shape[-1] == 0:
        raise ValueError(f"pred must hold at least one frame, got shape {tuple(p.shape)}")
    out = _majority(p.reshape((-1, p.shape[-1])).astype(bool), np.int32(window), bool(causal))
    return out.reshape(p.shape)

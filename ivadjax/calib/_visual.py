"""Conformal threshold of the visual k-NN expert.

The visual k-NN expert (``ivadjax.moe.VisualKNN``) has one threshold: the image score at
``eps = 1`` (``eps = score / threshold``, an anomaly above 1). Its split-conformal value
comes from the image scores of normal calibration episodes that no fit used (neither
the memory bank nor the expert's own threshold fit):

* frame level: the scores of all their camera frames, pooled; a fresh normal camera
  frame alarms with probability ``<= a``;
* episode level: the largest score of each episode; a fresh normal episode has any
  visual alarm with probability ``<= a``.

This module takes the scores (``[B, Tf]``, one per camera frame), so that it needs
neither the backbone nor the bank; ``ivadjax.pipeline.calibrate_run`` computes them.
"""

from __future__ import annotations

import numpy as np

from ivadjax._checks import check_choice, check_range
from ivadjax.calib._conformal import conformal_threshold, false_alarm_rate

__all__ = ["calibrate_visual_threshold", "visual_false_alarm_rate"]


def _scores(image_scores, level: str) -> np.ndarray:
    s = np.asarray(image_scores)
    if s.ndim != 2 or s.shape[0] < 1 or s.shape[1] < 1:
        raise ValueError(f"image_scores must have shape [B, Tf] (episodes x camera frames), "
                         f"got {s.shape}")
    if not np.issubdtype(s.dtype, np.number) or not np.isfinite(s).all():
        raise ValueError("image_scores must be finite numbers")
    s = s.astype(np.float64)
    return s.max(axis=1) if level == "episode" else s.reshape(-1)


def calibrate_visual_threshold(image_scores, false_alarm_rate: float, *,
                               level: str = "frame"):
    """The visual k-NN expert's threshold at a false-alarm rate, by split conformal.

    Args:
        image_scores: ``[B, Tf]`` image scores of the camera frames of ``B`` normal
            calibration episodes that no fit used.
        false_alarm_rate: ``a`` in (0, 1), per camera frame or per episode.
        level: ``"frame"`` (pooled camera frames) or ``"episode"`` (max per episode).

    Returns:
        ``(threshold, stats)``: the ``ceil((n + 1)(1 - a))``-th smallest of the n
        calibration scores (n = ``B * Tf`` frames or ``B`` episodes), and
        ``{"threshold", "false_alarm_rate", "level", "calibration_scores"}``.

    Raises:
        ValueError: bad arguments, or too few scores for ``a`` (the message says how
            many are needed).
    """
    level = check_choice("level", level, ("frame", "episode"))
    a = check_range("false_alarm_rate", false_alarm_rate, low=0.0, high=1.0, low_open=True,
                    high_open=True)
    s = _scores(image_scores, level)
    thr = float(conformal_threshold(s, a))
    return thr, {"threshold": thr, "false_alarm_rate": a, "level": level,
                 "calibration_scores": int(s.size)}


def visual_false_alarm_rate(image_scores, threshold, *, level: str = "frame",
                            confidence_level: float = 0.95) -> dict:
    """The achieved false-alarm rate of ``score > threshold`` on fresh normal episodes.

    Args:
        image_scores: ``[B, Tf]`` image scores of fresh normal episodes.
        threshold: the visual threshold.
        level: ``"frame"`` or ``"episode"``, as calibrated.
        confidence_level: of the Clopper-Pearson interval.

    Returns:
        ``{"rate", "low", "high", "alarms", "n"}`` (see ``false_alarm_rate``).
    """
    level = check_choice("level", level, ("frame", "episode"))
    return false_alarm_rate(_scores(image_scores, level), threshold, confidence_level)

"""Image- and pixel-level anomaly detection metrics: ROC AUC, PR AUC (AP), AUPRO, F1.

These run on the host in numpy float64: they are evaluation statistics over up to
millions of pixels, where float32 cumulative sums would lose counts (2**24 is
only 16.7M), and they sort, which gains nothing from jit. Inputs may be numpy or
JAX arrays of any shape; they are flattened.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["roc_auc", "pr_auc", "pixel_roc_auc", "aupro", "pro_curve", "f1_optimal_threshold", "F1Threshold"]


def _prepare(scores, labels, name="scores"):
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel()
    if s.shape != y.shape:
        raise ValueError(
            f"{name} and labels must have the same number of elements, got {np.shape(scores)} and {np.shape(labels)}"
        )
    if s.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{name} contains NaN or inf values")
    if y.dtype != bool:
        uniq = np.unique(y)
        if not np.all(np.isin(uniq, (0, 1))):
            raise ValueError(f"labels must be boolean or 0/1, got values {uniq[:5].tolist()}")
        y = y.astype(bool)
    return s, y


def _binary_clf_curve(s: np.ndarray, y: np.ndarray):
    """Cumulative (fps, tps, thresholds) at each distinct score, highest first (ties grouped)."""
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(np.diff(s)), s.size - 1]  # last index of each run of equal scores
    tps = np.cumsum(y, dtype=np.float64)[last]
    fps = (last + 1) - tps
    return fps, tps, s[last]


def roc_auc(scores, labels) -> float:
    """Area under the ROC curve, equal to ``sklearn.metrics.roc_auc_score``.

    Tied scores form one step of the curve (trapezoid over it), i.e. a tie between
    a positive and a negative counts one half, as in the Mann-Whitney U statistic.

    Args:
        scores: ``[...]`` anomaly scores (larger = more anomalous).
        labels: ``[...]`` boolean or 0/1, True = anomaly.

    Returns:
        The AUROC in [0, 1].

    Raises:
        ValueError: mismatched sizes, NaN scores, or only one class present.
    """
    s, y = _prepare(scores, labels)
    n_pos = int(y.sum())
    if n_pos == 0 or n_pos == y.size:
        raise ValueError("roc_auc needs both classes in labels (got only one)")
    fps, tps, _ = _binary_clf_curve(s, y)
    fpr = np.r_[0.0, fps] / fps[-1]
    tpr = np.r_[0.0, tps] / tps[-1]
    return float(np.trapezoid(tpr, fpr) if hasattr(np, "trapezoid") else np.trapz(tpr, fpr))


def _pr_curve(scores, labels, who: str):
    """Precision, recall and threshold at every distinct score (descending), as
    scikit-learn's ``precision_recall_curve`` before its final (1, 0) point."""
    s, y = _prepare(scores, labels)
    if not y.any():
        raise ValueError(f"{who} needs at least one positive label")
    fps, tps, thr = _binary_clf_curve(s, y)
    return tps / (tps + fps), tps / tps[-1], thr


def pr_auc(scores, labels) -> float:
    """Area under the precision-recall curve as average precision (AP).

    ``AP = sum_n (R_n - R_{n-1}) P_n`` over distinct thresholds, highest first, equal
    to ``sklearn.metrics.average_precision_score`` (no interpolation; ties grouped).

    Args:
        scores: ``[...]`` anomaly scores.
        labels: ``[...]`` boolean or 0/1.

    Returns:
        AP in [0, 1].

    Raises:
        ValueError: mismatched sizes, NaN scores, or no positive label.
    """
    precision, recall, _ = _pr_curve(scores, labels, "pr_auc")
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def pixel_roc_auc(maps, masks) -> float:
    """Pixel-level AUROC: every pixel of every map is one sample.

    Args:
        maps: ``[N, H, W]`` anomaly maps at mask resolution.
        masks: ``[N, H, W]`` ground truth, nonzero = anomalous pixel.
    """
    maps = np.asarray(maps)
    masks = np.asarray(masks)
    if maps.shape != masks.shape:
        raise ValueError(f"maps and masks must have the same shape, got {maps.shape} and {masks.shape}")
    return roc_auc(maps, masks != 0)


def _label_regions(mask: np.ndarray):
    """8-connected components of a binary mask (MVTec AD uses a 3x3 structuring element)."""
    import cv2

    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return lab, n - 1


def pro_curve(maps, masks):
    """Per-region overlap curve (MVTec AD evaluation).

    At each threshold ``t``, the false positive rate is the fraction of normal
    pixels (over all images) with score ``>= t``, and the PRO is the mean, over
    every connected ground-truth region of every image, of the fraction of the
    region's pixels with score ``>= t``.

    Args:
        maps: ``[N, H, W]`` anomaly maps.
        masks: ``[N, H, W]`` ground truth masks, nonzero = anomalous.

    Returns:
        ``(fpr, pro)`` float64 arrays from (0, 0) to (1, 1), one point per distinct score.
    """
    maps = np.asarray(maps, np.float64)
    masks = np.asarray(masks)
    if maps.shape != masks.shape or maps.ndim != 3:
        raise ValueError(f"maps and masks must both be [N, H, W], got {maps.shape} and {masks.shape}")
    if not np.all(np.isfinite(maps)):
        raise ValueError("maps contains NaN or inf values")
    fp_change = np.zeros(maps.shape, np.float64)
    pro_change = np.zeros(maps.shape, np.float64)
    num_ok = 0
    num_regions = 0
    for i in range(maps.shape[0]):
        lab, n = _label_regions(masks[i] != 0)
        ok = lab == 0
        num_ok += int(ok.sum())
        num_regions += n
        fp_change[i][ok] = 1.0
        if n:
            sizes = np.bincount(lab.ravel(), minlength=n + 1).astype(np.float64)
            region = ~ok
            pro_change[i][region] = 1.0 / sizes[lab[region]]
    if num_regions == 0:
        raise ValueError("aupro needs at least one anomalous region in masks")
    if num_ok == 0:
        raise ValueError("aupro needs at least one normal pixel in masks")
    s = maps.ravel()
    order = np.argsort(-s, kind="mergesort")
    s = s[order]
    fprs = np.cumsum(fp_change.ravel()[order])
    pros = np.cumsum(pro_change.ravel()[order])
    keep = np.r_[np.diff(s) != 0, True]
    fprs = np.clip(fprs[keep] / num_ok, None, 1.0)
    pros = np.clip(pros[keep] / num_regions, None, 1.0)
    return np.r_[0.0, fprs, 1.0], np.r_[0.0, pros, 1.0]


def _area_to(x: np.ndarray, y: np.ndarray, x_max: float) -> float:
    """Trapezoid area under y(x) for x in [0, x_max], y interpolated linearly at x_max."""
    inside = x <= x_max
    xs, ys = x[inside], y[inside]
    if xs[-1] < x_max:
        j = np.searchsorted(x, x_max)  # first point beyond x_max
        y_at = ys[-1] + (y[j] - ys[-1]) * (x_max - xs[-1]) / (x[j] - xs[-1])
        xs, ys = np.r_[xs, x_max], np.r_[ys, y_at]
    return float(np.sum(np.diff(xs) * (ys[1:] + ys[:-1]) / 2.0))


def aupro(maps, masks, *, max_fpr: float = 0.3) -> float:
    """Normalised area under the PRO curve up to ``max_fpr`` (MVTec AD, default 0.3).

    ``AUPRO = (1 / max_fpr) * integral_0^max_fpr PRO(FPR) dFPR``, trapezoids over
    the curve of :func:`pro_curve`, the last segment interpolated at ``max_fpr``.
    A perfect map gives 1.

    Args:
        maps: ``[N, H, W]`` anomaly maps at mask resolution.
        masks: ``[N, H, W]`` ground truth (normal images have all-zero masks).
        max_fpr: integration limit in (0, 1].

    Returns:
        AUPRO in [0, 1].
    """
    if not 0.0 < max_fpr <= 1.0:
        raise ValueError(f"max_fpr must be in (0, 1], got {max_fpr}")
    fpr, pro = pro_curve(maps, masks)
    return _area_to(fpr, pro, max_fpr) / max_fpr


class F1Threshold(NamedTuple):
    """Best F1 over thresholds: predict anomaly where ``score >= threshold``."""

    threshold: float
    f1: float
    precision: float
    recall: float


def f1_optimal_threshold(scores, labels) -> F1Threshold:
    """Threshold maximising F1 = 2PR / (P + R) over the distinct scores.

    Args:
        scores: ``[...]`` anomaly scores.
        labels: ``[...]`` boolean or 0/1.

    Returns:
        :class:`F1Threshold` with the threshold (one of the scores; predict
        ``score >= threshold``), its F1, precision and recall. Ties in F1 go to the
        higher threshold.
    """
    precision, recall, thr = _pr_curve(scores, labels, "f1_optimal_threshold")
    denom = precision + recall
    f1 = np.where(denom > 0, 2 * precision * recall / np.where(denom > 0, denom, 1.0), 0.0)
    j = int(np.argmax(f1))
    return F1Threshold(float(thr[j]), float(f1[j]), float(precision[j]), float(recall[j]))

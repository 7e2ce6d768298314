"""Metrics (frame-wise, event, delay, ROC/PR AUC, AUPRO), temporal filters, plots."""

__all__: list[str] = []

# Image-level metrics (visual expert).
from ivadjax.eval._image_metrics import (  # noqa: E402
    F1Threshold,
    aupro,
    f1_optimal_threshold,
    pixel_roc_auc,
    pr_auc,
    pro_curve,
    roc_auc,
)

__all__ += ["F1Threshold", "aupro", "f1_optimal_threshold", "pixel_roc_auc", "pr_auc", "pro_curve", "roc_auc"]

# The visual expert on an image folder (MVTec AD layout).
from ivadjax.eval._visual_folder import evaluate_image_folder, heatmap_overlay  # noqa: E402

__all__ += ["evaluate_image_folder", "heatmap_overlay"]

# Episode timelines (signals, phase, skill, labels, expert outputs).
from ivadjax.eval._plots import plot_episode, plot_reliability  # noqa: E402

__all__ += ["plot_episode", "plot_reliability"]

# Frame-wise and event metrics, detection delay, majority post-filter (seed 002 §IV).
from ivadjax.eval._frame_metrics import detection_runs, frame_metrics, majority_filter  # noqa: E402

__all__ += ["frame_metrics", "majority_filter", "detection_runs"]

"""Episode timelines: signals, DMP phase and skill, ground truth, expert outputs.

Figures are built with matplotlib's object API on the Agg canvas (no pyplot, no display
needed, the global backend is left alone).
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence, Union

import numpy as np

__all__ = ["plot_episode", "plot_reliability"]

_SKILL_COLORS = ("#dbe9f6", "#fde9d9", "#e2f0d9", "#ede1f5", "#fff2cc", "#e0e0e0")


def _as_outputs(outputs) -> dict:
    if outputs is None:
        return {}
    if isinstance(outputs, Mapping):
        return dict(outputs)
    if isinstance(outputs, (list, tuple)) and not hasattr(outputs, "_fields"):
        return {f"expert {i}": o for i, o in enumerate(outputs)}
    return {"expert": outputs}


def plot_episode(
    episodes,
    index: int,
    *,
    outputs: Union[None, Mapping[str, object], Sequence[object], object] = None,
    features: Optional[Sequence[str]] = None,
    ax=None,
    path: Optional[str] = None,
    title: Optional[str] = None,
):
    """Plot one episode over time: signals, phase and skill, label, expert outputs.

    Rows, sharing the time axis (seconds, ``frame * episodes.dt``):

    1. the selected feature columns (default: every ``force*`` column, else all);
    2. the normalised DMP phase with the active skill shaded and named;
    3. the ground-truth label (red) and, per expert in ``outputs``, its confidence
       ``conf`` (line) and prediction ``pred`` (dots at the top where anomalous).

    Args:
        episodes: an :class:`~ivadjax._types.Episodes` batch.
        index: which episode, ``0 <= index < B``.
        outputs: per-expert results for the whole batch, each with ``conf`` and
            ``pred`` of shape ``[B, T]`` (e.g. :class:`~ivadjax.moe.ExpertOutput`):
            a mapping ``name -> output``, a sequence, or one output.
        features: feature names to draw in row 1.
        ax: optional sequence of 3 matplotlib axes to draw into (the caller owns the
            figure); by default a new figure is made.
        path: if given, save the figure there (format from the suffix).
        title: figure title; default names the episode, its anomaly and taxonomy class.

    Returns:
        The matplotlib ``Figure``.

    Raises:
        ValueError: ``index`` out of range, unknown feature names, a wrong number of
            axes, or outputs whose shape does not match ``label``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    B, T = episodes.label.shape
    if not isinstance(index, (int, np.integer)) or not 0 <= index < B:
        raise ValueError(f"index must be an int in [0, {B}), got {index!r}")
    names = tuple(episodes.feature_names)
    if features is None:
        features = [n for n in names if n.startswith("force")] or list(names)
    for n in features:
        if n not in names:
            raise ValueError(f"feature {n!r} is not one of {list(names)}")
    outs = _as_outputs(outputs)
    for name, o in outs.items():
        for field in ("conf", "pred"):
            shape = np.shape(getattr(o, field))
            if shape != (B, T):
                raise ValueError(f"outputs[{name!r}].{field} must have shape {(B, T)}, got {shape}")

    if ax is None:
        fig = Figure(figsize=(8.0, 6.0), constrained_layout=True)
        FigureCanvasAgg(fig)
        axes = fig.subplots(3, 1, sharex=True, gridspec_kw=dict(height_ratios=[2.2, 1.2, 1.4]))
    else:
        axes = list(ax)
        if len(axes) != 3:
            raise ValueError(f"ax must be a sequence of 3 axes, got {len(axes)}")
        fig = axes[0].figure

    t = np.arange(T) * float(episodes.dt)
    x = np.asarray(episodes.features[index])
    for n in features:
        axes[0].plot(t, x[:, names.index(n)], lw=1.2, label=n)
    axes[0].set_ylabel("features")
    axes[0].legend(loc="upper left", fontsize=7, ncol=min(4, len(features)))
    axes[0].grid(alpha=0.3)

    skill = np.asarray(episodes.skill[index])
    phase = np.asarray(episodes.phase[index])
    edges = np.flatnonzero(np.diff(skill)) + 1
    bounds = np.concatenate([[0], edges, [T]])
    skill_names = tuple(episodes.skill_names)
    for a, b in zip(bounds[:-1], bounds[1:]):
        k = int(skill[a])
        color = _SKILL_COLORS[k % len(_SKILL_COLORS)]
        end = t[b - 1] + float(episodes.dt)
        for axis in axes:
            axis.axvspan(t[a], end, color=color, alpha=0.5, lw=0, zorder=0)
        name = skill_names[k] if k < len(skill_names) else str(k)
        axes[1].text((t[a] + end) / 2, 1.06, name, ha="center", va="bottom", fontsize=7)
    axes[1].plot(t, phase, color="k", lw=1.2)
    axes[1].set_ylim(-0.05, 1.3)
    axes[1].set_ylabel("phase")

    label = np.asarray(episodes.label[index]).astype(float)
    axes[2].step(t, label, where="post", color="tab:red", lw=1.8, label="ground truth")
    for i, (name, o) in enumerate(outs.items()):
        conf = np.asarray(o.conf)[index]
        pred = np.asarray(o.pred)[index].astype(bool)
        line = axes[2].plot(t, conf, lw=1.0, label=f"{name} conf")[0]
        y = 1.08 + 0.06 * i
        axes[2].plot(t[pred], np.full(pred.sum(), y), ".", ms=2.5, color=line.get_color())
    axes[2].set_ylim(-0.05, 1.1 + 0.06 * max(1, len(outs)))
    axes[2].set_ylabel("anomaly")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(loc="upper left", fontsize=7)

    if title is None:
        kind = int(np.asarray(episodes.anomaly)[index])
        an = tuple(episodes.anomaly_names)
        kind_name = an[kind] if kind < len(an) else str(kind)
        tax = tuple(getattr(episodes, "anomaly_taxonomy", ()) or ())
        title = f"episode {index}: {kind_name}" + (f" ({tax[kind]})" if kind < len(tax) and kind > 0 else "")
    axes[0].set_title(title, fontsize=10)
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def plot_reliability(
    curves: Mapping[str, tuple],
    *,
    num_bins: int = 10,
    low: float = 0.0,
    high: float = 1.0,
    ax=None,
    path: Optional[str] = None,
    title: Optional[str] = None,
):
    """Reliability diagram: accuracy against confidence per bin, one curve per entry.

    Bins are those of ``ivadjax.calib.reliability_bins`` (equal width over
    ``[low, high]``); each curve's legend gives its expected calibration error,
    ``ECE = sum_b (n_b / N) |accuracy_b - confidence_b|``. A perfectly calibrated
    expert lies on the diagonal. A lower panel shows the share of frames per bin.

    Args:
        curves: ``{name: (conf[N], correct[N])}``, e.g. ``{"before": (...), "after": (...)}``
            with ``correct = pred == label``.
        num_bins, low, high: the confidence bins (eq. 5's confidences lie in [0.5, 1]).
        ax: optional sequence of 2 axes (diagram, counts) to draw into.
        path: if given, save the figure there.
        title: figure title.

    Returns:
        The matplotlib ``Figure``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ivadjax.calib._confidence import expected_calibration_error, reliability_bins

    if not isinstance(curves, Mapping) or not curves:
        raise ValueError("curves must be a non-empty mapping {name: (conf, correct)}")
    if ax is None:
        fig = Figure(figsize=(5.0, 5.6), constrained_layout=True)
        FigureCanvasAgg(fig)
        axes = fig.subplots(2, 1, sharex=True, gridspec_kw=dict(height_ratios=[3.0, 1.0]))
    else:
        axes = list(ax)
        if len(axes) != 2:
            raise ValueError(f"ax must be a sequence of 2 axes, got {len(axes)}")
        fig = axes[0].figure
    axes[0].plot([low, high], [low, high], "--", color="0.5", lw=1.0, label="calibrated")
    width = (high - low) / num_bins
    for i, (name, pair) in enumerate(curves.items()):
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise ValueError(f"curves[{name!r}] must be a pair (conf, correct)")
        conf, correct = pair
        b = reliability_bins(conf, correct, num_bins, low=low, high=high)
        ece = expected_calibration_error(conf, correct, num_bins, low=low, high=high)
        ok = b["count"] > 0
        axes[0].plot(b["confidence"][ok], b["accuracy"][ok], "o-", ms=4, lw=1.4,
                     label=f"{name} (ECE {ece:.3f})")
        centers = b["edges"][:-1] + width * (i + 0.5) / len(curves)
        axes[1].bar(centers, b["count"] / b["count"].sum(), width=width / len(curves),
                    alpha=0.7, label=name)
    axes[0].set_xlim(low, high)
    axes[0].set_ylim(min(low, 0.0), 1.02)
    axes[0].set_ylabel("accuracy")
    axes[0].legend(loc="lower right", fontsize=8)
    axes[0].grid(alpha=0.3)
    axes[1].set_xlabel("confidence")
    axes[1].set_ylabel("share of frames")
    axes[0].set_title(title or "reliability diagram", fontsize=10)
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig

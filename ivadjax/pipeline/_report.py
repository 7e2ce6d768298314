"""Tables and plots of a run: the results table in the layout of seed 002's Table I,
one timeline per anomaly kind, and the delay / false-alarm trade-off."""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

__all__ = ["table_markdown", "plot_timeline", "plot_tradeoff"]


def table_markdown(metrics: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """Markdown table ``{task: {method: metrics}}`` (percent, delays in seconds).

    Columns: seed 002's accuracy, precision, recall, F1, F1@50 and first-alarm delay,
    then the event delay and the count of early false alarms (see
    ``ivadjax.eval.frame_metrics``), and the window of the causal majority filter
    that every value is taken after (``window`` of each method's metrics).
    """
    lines = ["| task | method | accuracy | precision | recall | F1 | F1@50 | delay [s] "
             "| event delay [s] | early false alarms | filter [frames] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    sec = lambda d: "n/a" if d is None or not math.isfinite(d) else f"{d:.2f}"  # noqa: E731
    for task, methods in metrics.items():
        for method, m in methods.items():
            pct = [f"{100 * m[k]:.1f}" for k in ("accuracy", "precision", "recall", "f1",
                                                   "f1_at_50")]
            lines.append(f"| {task} | {method} | " + " | ".join(pct)
                         + f" | {sec(m['delay'])} | {sec(m.get('event_delay'))} "
                         f"| {m.get('early_false_alarms', 'n/a')} | {m.get('window', 'n/a')} |")
    return "\n".join(lines) + "\n"


def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, constrained_layout=True)
    FigureCanvasAgg(fig)
    return fig


def plot_timeline(path: str, episodes, index: int, outputs: Mapping, gate_out,
                  input_names: Sequence[str]) -> None:
    """One episode's features, expert scores and decisions, and the gate's weights."""
    from ivadjax import eval as ev

    fig = _figure((8.5, 7.5))
    rows = 4 if gate_out is not None else 3
    ratios = [2, 1, 1.6, 1.2][:rows]
    axes = fig.subplots(rows, 1, sharex=True, gridspec_kw=dict(height_ratios=ratios))
    ev.plot_episode(episodes, index, outputs=outputs, ax=axes[:3])
    if gate_out is not None:
        t = np.arange(episodes.num_steps) * float(episodes.dt)
        w = np.asarray(gate_out.weights)[index]
        axes[3].stackplot(t, w.T, labels=list(input_names), alpha=0.8)
        axes[3].set_ylim(0, 1)
        axes[3].set_ylabel("gate weights")
        axes[3].set_xlabel("time [s]")
        axes[3].legend(loc="upper left", fontsize=7, ncol=len(input_names))
    fig.savefig(path, dpi=100)


def plot_tradeoff(path, curves: Mapping[str, Mapping], title: str = "") -> None:
    """Event delay against false alarms per normal episode, one line per method, as a
    PNG into ``path`` (a file name or a binary file object)."""
    fig = _figure((5.5, 4.0))
    ax = fig.subplots()
    for name, c in curves.items():
        fa = np.asarray(c["false_alarms_per_normal"], float)
        d = np.asarray([np.nan if v is None else v for v in c["event_delay"]], float)
        order = np.argsort(fa)
        ax.plot(fa[order], d[order], marker="o", ms=3, label=name)
    ax.set_xlabel("false alarms per normal episode")
    ax.set_ylabel("event delay [s]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=100, format="png")

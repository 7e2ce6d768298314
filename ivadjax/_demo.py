"""The demo job behind ``ivadjax demo``: the shipped mixture-of-experts experiment
(``experiments/moe/``) for seed 002's two tasks, box grasping and pouring.

Each task is one run of ``ivadjax.pipeline.run_experiment`` into ``OUT/TASK/`` (a
complete run folder that ``ivadjax eval`` can load); this module only runs them in
turn and writes the combined ``OUT/metrics.json`` and ``OUT/table.md`` (the layout of
seed 002's Table I, after the causal majority filter).
"""

from __future__ import annotations

import os
from typing import Callable, Sequence

__all__ = ["run_demo", "has_results", "TASKS"]

TASKS = ("box_grasp", "pour")


def has_results(out_dir: str) -> bool:
    """Whether ``out_dir`` holds the combined results of an earlier demo."""
    return os.path.exists(os.path.join(out_dir, "metrics.json"))


def run_demo(out_dir: str, run_task: Callable[[str, str], dict],
             tasks: Sequence[str] = TASKS, *, overwrite: bool = False) -> dict:
    """Runs ``run_task(task, OUT/TASK)`` per task and writes the combined results.

    Args:
        out_dir: the demo's folder.
        run_task: runs one task's experiment into a folder and returns its metrics
            (the command line passes the gin-configured ``run_experiment``).
        tasks: the tasks to run.
        overwrite: replace existing results.

    Returns:
        ``{task: metrics}``.
    """
    from ivadjax.pipeline import table_markdown
    from ivadjax.pipeline._runs import write_json

    if not tasks:
        raise ValueError("tasks must name at least one task")
    combined = os.path.join(out_dir, "metrics.json")
    if has_results(out_dir) and not overwrite:
        raise ValueError(f"{out_dir!r} holds earlier demo results; choose another --out or "
                         "pass --overwrite")
    results = {t: run_task(t, os.path.join(out_dir, t)) for t in tasks}
    table = table_markdown({t: {k: m[k] for k in m["methods"]} for t, m in results.items()})
    write_json(combined, results)
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write(table)
    return results

"""The demo job behind ``ivadjax demo``: the shipped mixture-of-experts experiment
(``experiments/moe/``) for seed 002's two tasks, box grasping and pouring.

Each task is one run of ``ivadjax.pipeline.run_experiment`` into ``OUT/TASK/`` (a
complete run folder that ``ivadjax eval`` can load); this module only runs them, in
turn or ``jobs`` at a time, and writes the combined ``OUT/metrics.json`` and
``OUT/table.md`` (the layout of seed 002's Table I, after the causal majority filter).
"""

from __future__ import annotations

import concurrent.futures
import os
from typing import Callable, Sequence

__all__ = ["run_demo", "has_results", "TASKS"]

TASKS = ("box_grasp", "pour")


def has_results(out_dir: str) -> bool:
    """Whether ``out_dir`` holds the combined results of an earlier demo."""
    return os.path.exists(os.path.join(out_dir, "metrics.json"))


def run_demo(out_dir: str, run_task: Callable[[str, str], dict],
             tasks: Sequence[str] = TASKS, *, overwrite: bool = False,
             jobs: int = 1) -> dict:
    """Runs ``run_task(task, OUT/TASK)`` per task and writes the combined results.

    Args:
        out_dir: the demo's folder.
        run_task: runs one task's experiment into a folder and returns its metrics
            (the command line passes the gin-configured ``run_experiment``, or with
            ``--jobs`` a function that runs it in a process of its own).
        tasks: the tasks to run.
        overwrite: replace existing results.
        jobs: how many ``run_task`` calls run at the same time (threads that wait on
            them; 1: in turn), so with ``jobs > 1`` ``run_task`` must be safe to call
            from several threads: the command line's runs each task in a process of
            its own (the in-process run is not, gin's configuration is global).
            Every task runs to its end before an error is raised.

    Returns:
        ``{task: metrics}``.
    """
    from ivadjax._checks import check_positive_int
    from ivadjax.pipeline import table_markdown
    from ivadjax.pipeline._runs import write_json

    if not tasks:
        raise ValueError("tasks must name at least one task")
    repeated = sorted({t for t in tasks if list(tasks).count(t) > 1})
    if repeated:
        raise ValueError(f"tasks names {repeated} more than once; each task is one run "
                         "folder")
    combined = os.path.join(out_dir, "metrics.json")
    if has_results(out_dir) and not overwrite:
        raise ValueError(f"{out_dir!r} holds earlier demo results; choose another --out or "
                         "pass --overwrite")
    if check_positive_int("jobs", jobs) == 1:
        results = {t: run_task(t, os.path.join(out_dir, t)) for t in tasks}
    else:
        with concurrent.futures.ThreadPoolExecutor(min(jobs, len(tasks))) as pool:
            futures = {t: pool.submit(run_task, t, os.path.join(out_dir, t)) for t in tasks}
        errors = [f.exception() for f in futures.values() if f.exception() is not None]
        if errors:
            raise errors[0]
        results = {t: f.result() for t, f in futures.items()}
    table = table_markdown({t: {k: m[k] for k in m["methods"]} for t, m in results.items()})
    write_json(combined, results)
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write(table)
    return results

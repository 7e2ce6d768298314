"""MJCF tasks, DMP motion, anomaly injection, batched rollouts, cameras (seed 002).

Example::

    import jax
    from ivadjax import sim

    task = sim.make_task("box_grasp")
    episodes = sim.rollout(task, jax.random.key(0), 64)  # default anomaly mix
    pushes = sim.rollout(task, jax.random.key(1), 16, anomalies=("push_free",))

Module map (arrows point the way imports go; nothing imports back up):

* ``_spec.py``: :class:`TaskSpec` (a task's behaviour), :class:`Task` (its settings),
  ``TAXONOMY``. The leaf: imports nothing from the package.
* ``_model.py``: MuJoCo model files and the ``Plan`` / ``Signals`` pytrees passed
  between a task's planner and a physics backend.
* ``_dmp.py``: Dynamical Movement Primitives (fit, integrate, chain skills of any
  duration, phase).
* ``_kit.py``: the task kit, the pieces every task shares (demonstrations, random
  ranges, the DMP skill loop, force windows, model randomisation, id look-ups,
  segmentation classes) -> ``_dmp``, ``_model``.
* ``_box_grasp.py``, ``_pour.py``: one task each, ``SPEC = TaskSpec(...)`` with only
  what makes that task itself -> ``_kit``, ``_spec``.
* ``_registry.py``: ``make_task``, ``task_names``, ``register_task`` -> the task
  modules, ``_spec``, ``_model``.
* ``_labels.py``: ground-truth labels from nominal twins.
* ``_native_backend.py``, ``_mjx_backend.py``: physics (``mujoco.rollout``, MJX) ->
  ``_model``.
* ``_render.py``: camera frames and segmentation -> ``_model``.
* ``_timing.py``: per-episode skill durations, onsets moved onto the episode's
  timeline, phase and skill per frame. Imports nothing from the package.
* ``_rollout.py``: ``rollout``, the batched pipeline, and ``rollout_batches``, several
  batches through one simulation -> ``_spec``, ``_dmp``, ``_labels``,
  ``_timing``, ``_model``, the backends, ``_render``.
* ``_patrol.py``: the mobile-camera ``patrol`` task (seed 001) and its shifted condition,
  ``SPEC`` and ``SHIFTED_SPEC`` -> ``_spec``; ``_patrol_rollout.py``: ``patrol_rollout``,
  its own rollout (no arm skills, no physics), the same ``Episodes`` -> ``_patrol``, ``_model``.
"""

import os

# Offscreen rendering needs an OpenGL platform chosen before mujoco is imported;
# EGL works headless (a user's own MUJOCO_GL setting is kept).
os.environ.setdefault("MUJOCO_GL", "egl")

from ivadjax.sim._dmp import DMP, DMPTrajectory, dmp_phase, fit_dmp, integrate_dmp, integrate_skills  # noqa: E402
from ivadjax.sim._labels import twin_labels  # noqa: E402
from ivadjax.sim._patrol_rollout import patrol_rollout, patrol_task, render_patrol  # noqa: E402
from ivadjax.sim._registry import make_task, register_task, task_names  # noqa: E402
from ivadjax.sim._rollout import BACKENDS, phase_and_skill, resolve_backend, rollout, rollout_batches  # noqa: E402
from ivadjax.sim._spec import TAXONOMY, Task, TaskSpec  # noqa: E402

__all__ = [
    "BACKENDS",
    "DMP",
    "DMPTrajectory",
    "TAXONOMY",
    "Task",
    "TaskSpec",
    "dmp_phase",
    "fit_dmp",
    "integrate_dmp",
    "integrate_skills",
    "make_task",
    "patrol_rollout",
    "patrol_task",
    "phase_and_skill",
    "register_task",
    "render_patrol",
    "resolve_backend",
    "rollout",
    "rollout_batches",
    "task_names",
    "twin_labels",
]

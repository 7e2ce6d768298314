"""Task registry: :func:`make_task`, :func:`task_names` and :func:`register_task`.

The registry imports the task modules and files their specs under their names; the
task modules never import it (they import only ``_spec``, ``_kit`` and ``_dmp``), so
the arrows run one way. A user's own task is one more :class:`TaskSpec`, filed with
:func:`register_task`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ivadjax._checks import check_choice, check_int, check_positive_int, check_range
from ivadjax.sim import _box_grasp, _pour
from ivadjax.sim import _patrol
from ivadjax.sim._model import body_id, load_model
from ivadjax.sim._spec import TAXONOMY, Task, TaskSpec

__all__ = ["make_task", "register_task", "task_names"]

_REGISTRY: dict[str, TaskSpec] = {}

# TaskSpec fields that hold sequences, normalised to tuples when a spec is registered.
_SEQUENCES = (
    "skill_names", "skill_durations", "anomaly_names", "anomaly_taxonomy", "persistent",
    "feature_names", "noise_std", "truth_names", "truth_tol", "segmentation_classes",
)
_CALLABLES = ("demos", "sample_episode", "sample_anomaly", "plan", "observe", "truth", "geom_classes")
# Task fields that make_task does not take as overrides.
_FIXED = ("name", "spec")


def task_names() -> tuple[str, ...]:
    """Names of the registered tasks, sorted."""
    return tuple(sorted(_REGISTRY))


def register_task(name: str, spec: TaskSpec, *, overwrite: bool = False) -> None:
    """File a task's :class:`TaskSpec` under ``name``, for :func:`make_task`.

    The spec's sequences are stored as tuples and checked for consistency (one entry
    per skill, anomaly kind, feature and ground-truth channel); :func:`make_task`
    checks it against its MJCF model. A :class:`Task` made before a name is
    overwritten keeps the spec it was made with.

    Example: a slower ``box_grasp``, the same task with longer default skills::

        from ivadjax import sim

        spec = sim.make_task("box_grasp").spec._replace(skill_durations=(2.0, 1.6, 1.0, 1.6))
        sim.register_task("box_grasp_slow", spec)
        task = sim.make_task("box_grasp_slow")  # 310 nominal control frames instead of 230

    A new task is a module that builds its spec from the task kit
    (``ivadjax/sim/_kit.py``), as ``ivadjax/sim/_box_grasp.py`` does.

    Args:
        name: the task's name, a non-empty string.
        spec: its :class:`TaskSpec`.
        overwrite: replace a task already registered under ``name``.

    Raises:
        ValueError: ``name`` is taken (and ``overwrite`` is False), not a string, or the
            spec is inconsistent.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"a task named {name!r} is already registered; pass overwrite=True to replace it")
    _REGISTRY[name] = _checked_spec(spec)


def _checked_spec(spec: TaskSpec) -> TaskSpec:
    if not isinstance(spec, TaskSpec):
        raise ValueError(f"spec must be a TaskSpec, got {type(spec).__name__}")
    seqs = {}
    for f in _SEQUENCES:
        value = getattr(spec, f)
        if isinstance(value, str) or not hasattr(value, "__iter__"):
            raise ValueError(f"spec.{f} must be a sequence, got {value!r}")
        seqs[f] = tuple(value)
    seqs["skill_durations"] = tuple(
        check_range(f"spec.skill_durations[{i}]", d, low=0.0, low_open=True)
        for i, d in enumerate(seqs["skill_durations"]))
    seqs["persistent"] = tuple(bool(p) for p in seqs["persistent"])
    for f in ("noise_std", "truth_tol"):
        seqs[f] = tuple(check_range(f"spec.{f}[{i}]", v, low=0.0) for i, v in enumerate(seqs[f]))
    spec = spec._replace(**seqs)
    for a, b in (("skill_durations", "skill_names"), ("anomaly_taxonomy", "anomaly_names"),
                 ("persistent", "anomaly_names"), ("noise_std", "feature_names"),
                 ("truth_tol", "truth_names")):
        if len(getattr(spec, a)) != len(getattr(spec, b)):
            raise ValueError(f"spec.{a} must have one entry per name of spec.{b} "
                             f"{list(getattr(spec, b))}, got {list(getattr(spec, a))}")
    if not spec.skill_names:
        raise ValueError("spec.skill_names must name at least one skill")
    if not spec.anomaly_names or spec.anomaly_names[0] != "none" or spec.anomaly_taxonomy[0] != "none":
        raise ValueError(f"spec.anomaly_names and spec.anomaly_taxonomy must start with 'none', got "
                         f"{list(spec.anomaly_names)} and {list(spec.anomaly_taxonomy)}")
    for i, cls in enumerate(spec.anomaly_taxonomy[1:], start=1):
        check_choice(f"spec.anomaly_taxonomy[{i}]", cls, TAXONOMY)
    if not spec.segmentation_classes or spec.segmentation_classes[0] != "background":
        raise ValueError(f"spec.segmentation_classes must start with 'background', got "
                         f"{list(spec.segmentation_classes)}")
    for f in _CALLABLES:
        if not callable(getattr(spec, f)):
            raise ValueError(f"spec.{f} must be callable, got {getattr(spec, f)!r}")
    for f in ("xml", "force_body"):
        if not isinstance(getattr(spec, f), str):
            raise ValueError(f"spec.{f} must be a string, got {getattr(spec, f)!r}")
    return spec._replace(max_chunk=check_positive_int("spec.max_chunk", spec.max_chunk),
                         duration_jitter=check_range("spec.duration_jitter", spec.duration_jitter,
                                                     low=0.0, high=0.5))


def make_task(name: str, **overrides: Any) -> Task:
    """Build a task by name, with optional setting overrides.

    Args:
        name: one of :func:`task_names` (``"box_grasp"``, ``"pour"``, and any task
            filed with :func:`register_task`).
        **overrides: any :class:`Task` field except ``name`` and ``spec``, e.g.
            ``make_task("box_grasp", image_size=96, randomize=0.5)``; numpy numbers
            are accepted where Python numbers are.

    Returns:
        The :class:`Task`.

    Raises:
        ValueError: unknown task or setting name, or an invalid value.
    """
    check_choice("task name", name, task_names())
    spec = _REGISTRY[name]
    fields = [f.name for f in dataclasses.fields(Task) if f.name not in _FIXED]
    for key in overrides:
        check_choice("make_task setting", key, fields)
    task = Task(name, spec, skill_durations=spec.skill_durations, duration_jitter=spec.duration_jitter)
    task = dataclasses.replace(task, **overrides)
    return _validated(task)


def _model(xml: str):
    try:
        return load_model(xml)
    except Exception as err:  # mujoco raises ValueError, a missing file others
        raise ValueError(f"cannot load the task's MJCF file {xml!r}: {err}") from None


def _validated(task: Task) -> Task:
    """``task`` with its settings checked and normalised to Python numbers."""
    spec = task.spec
    try:
        durations = tuple(task.skill_durations)
    except TypeError:
        raise ValueError(f"skill_durations must be a sequence, got {task.skill_durations!r}") from None
    if len(durations) != len(spec.skill_names):
        raise ValueError(
            f"skill_durations must have one entry per skill {list(spec.skill_names)}, got {durations}")
    control_dt = check_range("control_dt", task.control_dt, low=0.0, low_open=True)
    substeps = check_positive_int("substeps", task.substeps)
    model = _model(spec.xml)
    timestep = float(model.opt.timestep)
    if abs(control_dt / substeps - timestep) > 1e-9:
        raise ValueError(
            f"control_dt / substeps must equal the model timestep {timestep} s, got "
            f"{control_dt} / {substeps} = {control_dt / substeps}")
    durations = tuple(
        check_range(f"skill_durations[{i}] (at least 5 control frames)", d, low=5 * control_dt)
        for i, d in enumerate(durations))
    jitter = check_range("duration_jitter", task.duration_jitter, low=0.0, high=0.5)
    randomize = check_range("randomize", task.randomize, low=0.0)
    if jitter * randomize > 0.5:
        raise ValueError(f"duration_jitter * randomize must be at most 0.5, got {jitter} * {randomize}")
    cams = [model.camera(i).name for i in range(model.ncam)]
    if body_id(model, spec.force_body) < 0:
        raise ValueError(f"spec.force_body {spec.force_body!r} is not a body of {spec.xml}")
    return dataclasses.replace(
        task,
        skill_durations=durations,
        control_dt=control_dt,
        substeps=substeps,
        normal_fraction=check_range("normal_fraction", task.normal_fraction, low=0.0, high=1.0),
        duration_jitter=jitter,
        randomize=randomize,
        sensor_noise=check_range("sensor_noise", task.sensor_noise, low=0.0),
        anomaly_scale=check_range("anomaly_scale", task.anomaly_scale, low=0.0, low_open=True),
        label_tolerance=check_range("label_tolerance", task.label_tolerance, low=0.0),
        image_size=check_int("image_size", task.image_size, minimum=16, maximum=1024),
        frame_every=check_positive_int("frame_every", task.frame_every),
        camera=check_choice("camera", task.camera, cams),
    )


# The packaged tasks: one direction, the task modules never import this registry.
for _name, _module in (("box_grasp", _box_grasp), ("pour", _pour)):
    register_task(_name, _module.SPEC)
for _name, _spec in (("patrol", _patrol.SPEC), ("patrol_shifted", _patrol.SHIFTED_SPEC)):
    register_task(_name, _spec)

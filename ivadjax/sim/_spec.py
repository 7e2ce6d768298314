"""What a task is: :class:`TaskSpec` (its behaviour) and :class:`Task` (its settings).

This is the leaf of ``ivadjax.sim``'s import graph: it imports nothing from the
package, so the task modules (``_box_grasp.py``, ``_pour.py``), the task kit
(``_kit.py``), the registry (``_registry.py``) and the rollout (``_rollout.py``) can
all import it without forming a circle.

A :class:`TaskSpec` says how one task behaves (MJCF file, skills, anomalies,
demonstrations, randomisation, anomaly injection, observation and ground truth); the
task modules each define one, and :func:`~ivadjax.sim.register_task` files it under a
name. A :class:`Task` is the hashable pair of such a spec and the plain settings a run
may override (durations, rates, randomisation scales, image size); it is made by
:func:`~ivadjax.sim.make_task`.
"""

from __future__ import annotations

import dataclasses
import types
from typing import Callable, NamedTuple

__all__ = ["TAXONOMY", "TaskSpec", "Task", "episode_names"]

#: Classes of the anomaly taxonomy of the robotics anomaly-detection survey (seed 000, 2.1).
TAXONOMY = ("structural", "logical", "semantic", "temporal_kinematic")


class TaskSpec(NamedTuple):
    """Behaviour of one simulated task.

    The data fields are tuples; the callables are pure functions of arrays that
    :func:`~ivadjax.sim.rollout` traces under ``jax.jit`` and ``jax.vmap`` (one job at a
    time, no batch axis). ``ep`` is the dict of one episode's randomisation
    (``sample_episode``), to which the rollout adds ``ep["skill_frames"]``: the
    episode's own int32 ``[S]`` control frames per skill (see :attr:`Task.skill_frame_range`),
    which ``plan`` passes to :func:`~ivadjax.sim._kit.chain_skills`. ``an`` is the dict of
    its anomaly parameters (``sample_anomaly``, with an int ``"onset"``: the first
    anomalous frame, -1 for none). ``sample_anomaly`` draws the onset on the task's
    nominal timeline (``task.skill_frames``, as :func:`~ivadjax.sim._kit.frame_in_skill`
    gives it); before ``plan`` sees it, the rollout moves it onto the episode's own
    timeline (the same skill, the same fraction of it). ``kind`` is the
    traced index into ``anomaly_names``; ``sig`` holds the recorded
    :class:`~ivadjax.sim._model.Signals` of the job. See ``ivadjax/sim/_box_grasp.py``
    for a complete example and ``ivadjax/sim/_kit.py`` for the shared building blocks.

    The fields come in groups, each behaviour beside the data it goes with.

    Attributes:
        skill_names: ``[S]`` names of the skills, in execution order.
        skill_durations: ``[S]`` default nominal seconds per skill (each episode scales
            them, see :attr:`Task.duration_jitter`).
        demos: ``(task) -> list`` of one ``[T_k + 1, D]`` demonstration per skill.
        sample_episode: ``(task, key) -> dict`` of the episode's randomisation.
        anomaly_names: ``[A]`` anomaly kinds; the first must be ``"none"``.
        anomaly_taxonomy: ``[A]`` one :data:`TAXONOMY` class per kind (``"none"`` first).
        persistent: ``[A]`` per kind, whether labels stay on to the end of the episode.
        sample_anomaly: ``(task, key, kind) -> dict`` of anomaly parameters.
        plan: ``(task, dmps, ep, an, kind, active) -> Plan``; ``active`` False gives the
            nominal twin (same episode, no anomaly).
        feature_names: ``[F]`` names of the observed features.
        noise_std: ``[F]`` sensor-noise standard deviation per feature, at
            ``task.sensor_noise = 1``.
        observe: ``(task, ep, sig) -> [T, F]`` noise-free features.
        truth_names: ``[C]`` names of the ground-truth channels (world frame, noise free).
        truth_tol: ``[C]`` label tolerance per channel, in the channel's unit.
        truth: ``(task, ep, sig) -> [T, C]`` ground-truth channels.
        segmentation_classes: class names, index = class id; 0 = background.
        geom_classes: ``(model) -> [ngeom]`` int segmentation class per geom.
        xml: MJCF file, a name in ``ivadjax/sim/assets/`` or a path to a file.
        force_body: body that the plan's external force acts on.
        max_chunk: at most this many MJX jobs per compiled call on an accelerator.
        duration_jitter: default :attr:`Task.duration_jitter` of the task (0: every
            episode runs the nominal durations).
    """

    # skills
    skill_names: tuple
    skill_durations: tuple
    demos: Callable
    # randomisation and anomalies
    sample_episode: Callable
    anomaly_names: tuple
    anomaly_taxonomy: tuple
    persistent: tuple
    sample_anomaly: Callable
    plan: Callable
    # observation
    feature_names: tuple
    noise_std: tuple
    observe: Callable
    # ground truth
    truth_names: tuple
    truth_tol: tuple
    truth: Callable
    # camera segmentation
    segmentation_classes: tuple
    geom_classes: Callable
    # model and physics
    xml: str
    force_body: str
    max_chunk: int = 4096
    # timing
    duration_jitter: float = 0.0


@dataclasses.dataclass(frozen=True)
class Task:
    """Static settings of a simulated task (hashable; use :func:`~ivadjax.sim.make_task`).

    Attributes:
        name: registered task name (e.g. ``"box_grasp"`` or ``"pour"``).
        spec: the task's :class:`TaskSpec` (as registered when the task was made).
        skill_durations: nominal seconds per skill, in ``skill_names`` order.
        duration_jitter: per episode, each skill lasts its nominal duration times an
            independent factor ``1 + duration_jitter * randomize * U(-1, 1)`` (rounded to
            control frames); 0 (or ``randomize = 0``) gives the nominal durations in
            every episode. ``duration_jitter * randomize`` is at most 0.5. The default
            is the spec's (0.2 for ``box_grasp`` and ``pour``).
        control_dt: seconds between control frames (the episode's ``dt``).
        substeps: physics steps per control frame (``control_dt / substeps`` must
            equal the MJCF timestep, 4 ms).
        normal_fraction: share of normal episodes in the default anomaly mix.
        randomize: scale of every domain-randomisation range (0 = nominal only).
        sensor_noise: scale of the sensor-noise standard deviations (0 = none).
        anomaly_scale: scale of the injected anomaly magnitudes (displacements,
            forces); below about 0.5 some anomalies no longer show.
        label_tolerance: scale of the ground-truth tolerances (see ``truth_tol``).
        image_size: side of the square camera frames in pixels.
        frame_every: control frames per camera frame.
        camera: MJCF camera name.
    """

    name: str
    spec: TaskSpec = dataclasses.field(repr=False)
    skill_durations: tuple = ()
    duration_jitter: float = 0.0
    control_dt: float = 0.02
    substeps: int = 5
    normal_fraction: float = 0.5
    randomize: float = 1.0
    sensor_noise: float = 1.0
    anomaly_scale: float = 1.0
    label_tolerance: float = 1.0
    image_size: int = 64
    frame_every: int = 5
    camera: str = "side"

    # ---- static views of the spec --------------------------------------------------
    @property
    def skill_names(self) -> tuple[str, ...]:
        return self.spec.skill_names

    @property
    def anomaly_names(self) -> tuple[str, ...]:
        return self.spec.anomaly_names

    @property
    def anomaly_taxonomy(self) -> types.MappingProxyType:
        """Read-only mapping ``anomaly name -> taxonomy class`` (``TAXONOMY``; ``none`` -> ``"none"``)."""
        return types.MappingProxyType(dict(zip(self.spec.anomaly_names, self.spec.anomaly_taxonomy)))

    @property
    def feature_names(self) -> tuple[str, ...]:
        return self.spec.feature_names

    @property
    def segmentation_classes(self) -> tuple[str, ...]:
        return self.spec.segmentation_classes

    @property
    def skill_frames(self) -> tuple[int, ...]:
        """Nominal control frames per skill (the durations of ``skill_durations``)."""
        return tuple(int(round(d / self.control_dt)) for d in self.skill_durations)

    @property
    def timing_jitter(self) -> float:
        """Half width ``j`` of the per-episode duration factors ``U(1 - j, 1 + j)``."""
        return float(self.duration_jitter) * float(self.randomize)

    @property
    def skill_frame_range(self) -> tuple[tuple[int, int], ...]:
        """``(shortest, longest)`` control frames per skill over all episodes.

        ``round((1 -+ j) * d / control_dt)`` for nominal duration ``d`` and
        ``j = timing_jitter``; both equal ``skill_frames`` when ``j = 0``.
        """
        j = self.timing_jitter
        return tuple(
            (int(round((1.0 - j) * d / self.control_dt)), int(round((1.0 + j) * d / self.control_dt)))
            for d in self.skill_durations
        )

    @property
    def num_frames(self) -> int:
        """Control frames ``T`` per episode: the longest possible execution.

        The sum of the longest skill durations (``skill_frame_range``); an episode
        whose skills end earlier holds still at the end of its last skill (phase 1,
        the last skill) until frame ``T - 1``. With ``timing_jitter = 0`` this is
        ``sum(skill_frames)``.
        """
        return sum(hi for _, hi in self.skill_frame_range)

    @property
    def physics_dt(self) -> float:
        return self.control_dt / self.substeps


def episode_names(task: "Task", *, segmentation: bool) -> dict:
    """The static fields of a task's ``Episodes``: feature, skill, anomaly, taxonomy and
    (with ``segmentation``) segmentation class names, and ``dt``."""
    spec = task.spec
    return dict(feature_names=tuple(spec.feature_names), skill_names=tuple(spec.skill_names),
                anomaly_names=tuple(spec.anomaly_names),
                anomaly_taxonomy=tuple(spec.anomaly_taxonomy),
                segmentation_names=tuple(spec.segmentation_classes) if segmentation else (),
                dt=float(task.control_dt))

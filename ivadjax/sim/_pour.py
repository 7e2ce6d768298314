"""``pour``: pour liquid from a container into a cup (seed 002, section IV, household task).

Model (``assets/pour.xml``): the gripper (``x``, ``y``, ``z`` slides and a ``pitch``
hinge, position actuators) holds an open container with a wrist force sensor (site
``wrist``, it feels the weight of the liquid); 27 spheres of 8 mm radius and 10 g are the
liquid (they collide with the container, the cup and the table, not with each other);
the cup is a static (mocap) body. Skills, each a DMP in the cup frame:

1. ``approach``: carry the upright container next to the cup,
2. ``tilt``: tilt it to about 110 degrees over the cup's near half,
3. ``pour``: tilt further and hold while the liquid runs out,
4. ``retract``: turn upright and move back.

Anomalies: ``spill_overshoot`` (from a moment 0-50 % into ``tilt`` on, the goals lie
10-16 cm beyond the cup, so the liquid lands outside it), ``spill_push`` (a 50-70 N push
away from the cup for 0.6-0.9 s, starting 5-40 % into ``pour``), ``empty`` (the
container holds no liquid; the spheres lie outside the scene). Onsets are fractions of
the episode's own skills, whose durations vary per episode (``duration_jitter``).

The module defines the task's :class:`~ivadjax.sim.TaskSpec` as ``SPEC``, built from the
task kit (``_kit.py``); ``_registry.py`` registers it. It imports only the spec and the kit.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax.sim import _kit as kit
from ivadjax.sim._spec import TaskSpec

XML = "pour.xml"
SKILLS = ("approach", "tilt", "pour", "retract")
NUM_DROPS = 27
DROPS = tuple(f"drop{i}" for i in range(NUM_DROPS))  # the liquid's bodies
CUP_XY = (0.45, 0.0)
CUP_HALF = 0.05  # inner half width of the cup (m)
CUP_RIM = 0.08  # rim height (m)
HAND0 = np.array([0.15, 0.0, 0.25], np.float32)  # container centre the drops are placed around
RESERVOIR = np.array([-0.9, 0.0, 0.008], np.float32)  # where the drops lie when ``empty``
# Hand waypoints (x, y, z, pitch) in the cup frame: start, then each skill's goal.
WAYPOINTS = np.array(
    [
        [-0.30, 0.0, 0.25, 0.0],
        [-0.13, 0.0, 0.22, 0.0],
        [-0.10, 0.0, 0.21, 1.55],
        [-0.085, 0.0, 0.205, 2.3],
        [-0.20, 0.0, 0.27, 0.0],
    ],
    np.float32,
)
BUMPS = np.array(
    [[0.0, 0.0, 0.03, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.02, 0.0]],
    np.float32,
)
EPISODE_RANGES = {
    **kit.placement_ranges(CUP_XY, start=(0.02, 0.02, 0.02, 0.03), goal=(0.004, 0.004, 0.003, 0.05),
                           num_skills=len(SKILLS)),
    "friction": kit.FRICTION,  # table and cup
    "mass": kit.MASSES,  # hand, container
    "drop_mass": kit.Uniform((), 0.2, 1.0),  # the liquid, +-20 %
    "kp": kit.GAINS,
    "jitter": kit.Uniform((NUM_DROPS, 3), 0.001),  # initial drop positions, +-1 mm
}
SEGMENTATION = kit.SEGMENTATION_CLASSES + ("liquid",)


def _drop_offsets() -> np.ndarray:
    """Initial drop centres relative to the container centre, ``[NUM_DROPS, 3]``."""
    q = np.asarray(kit.load_model(XML).qpos0[4:], np.float32).reshape(NUM_DROPS, 7)
    return q[:, :3] - HAND0


def sample_anomaly(task, key, kind) -> dict:
    """Anomaly parameters; ``kind`` is a traced index into the anomaly names."""
    s = task.anomaly_scale
    u = kit.uniform_draws(key, 6)
    push_onset = kit.frame_in_skill(task, 2, 0.05, 0.4, u[0])
    overshoot_onset = kit.frame_in_skill(task, 1, 0.0, 0.5, u[0])  # u[0]: one kind at a time
    side = jnp.where(u[1] < 0.5, -1.0, 1.0)
    push_dir = kit.unit(jnp.array([-1.0, side * (0.3 + 0.5 * u[2]), 0.0]))
    mag = s * (50.0 + 20.0 * u[3])
    return dict(
        onset=kit.onset_by_kind(kind, [overshoot_onset, push_onset, 0]),
        force=jnp.where(kind == 2, mag * push_dir, 0.0),
        length=jnp.where(kind == 2, kit.seconds_to_frames(task, 0.6 + 0.3 * u[4]), 0),
        overshoot=jnp.where(kind == 1, s * (0.10 + 0.06 * u[5]), 0.0),
    )


def plan(task, dmps, ep: dict, an: dict, kind, active) -> kit.Plan:
    """Open-loop plan of one job; ``active`` False gives the nominal twin."""
    on = kit.injected(active, an)
    offset = kit.object_offset(ep["object_xy"])
    start, goals = kit.start_and_goals(WAYPOINTS, ep)
    # spill_overshoot: from the onset on, every goal lies beyond the cup.
    T = task.num_frames
    late = on & (kind == 1) & (jnp.arange(T) >= an["onset"])
    shift = jnp.zeros((T, 4)).at[:, 0].set(jnp.where(late, an["overshoot"], 0.0))
    ctrl = kit.chain_skills(task, dmps, start, goals, ep["skill_frames"], goal_shift=shift) + offset
    force = kit.force_window(task.num_frames, on & (kind == 2), an)
    start = start + offset
    # Drops fill the container around its start pose, or lie in a far reservoir (empty).
    drops_in = start[:3] + jnp.asarray(_drop_offsets()) + ep["jitter"]
    drops_out = jnp.asarray(RESERVOIR) + 0.02 * jnp.stack(
        [jnp.arange(NUM_DROPS) % 9, jnp.arange(NUM_DROPS) // 9, jnp.zeros(NUM_DROPS)], axis=-1
    )
    drops = jnp.where(on & (kind == 3), drops_out, drops_in)
    quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (NUM_DROPS, 1))
    qpos0 = jnp.concatenate([start, jnp.concatenate([drops, quat], axis=-1).reshape(-1)])
    fields = kit.randomised_fields(
        XML,
        friction=ep["friction"],
        friction_geoms=("floor", "cup_bottom", "cup_px", "cup_nx", "cup_py", "cup_ny"),
        masses=(("hand", ep["mass"][0]), ("bottle", ep["mass"][1]), (DROPS, ep["drop_mass"])),
        kp=ep["kp"],
    )
    return kit.make_plan(qpos0, ctrl, force, kit.object_mocap(ep["object_xy"], 0.0), fields)


def _drops(sig: kit.Signals) -> jax.Array:
    """Drop centres ``[T, NUM_DROPS, 3]``."""
    q = sig.qpos[:, 4:].reshape(sig.qpos.shape[0], NUM_DROPS, 7)
    return q[..., :3]


def observe(task, ep: dict, sig: kit.Signals) -> jax.Array:
    """Noise-free features ``[T, 9]`` (``SPEC.feature_names``) of one job."""
    pose, force = kit.pose_and_force(ep, sig)
    mouth = sig.sensordata[:, 3:6]
    dist = jnp.linalg.norm(mouth[:, :2] - ep["object_xy"], axis=-1, keepdims=True)
    height = mouth[:, 2:3] - CUP_RIM
    return jnp.concatenate([pose, force, dist, height], axis=-1)


def liquid_counts(ep: dict, sig: kit.Signals) -> jax.Array:
    """``[T, 2]``: drops inside the cup, and drops spilled (below the rim, outside the cup)."""
    p = _drops(sig)  # [T, N, 3]
    rel = p[..., :2] - ep["object_xy"]
    inside = jnp.all(jnp.abs(rel) < CUP_HALF + 0.002, axis=-1) & (p[..., 2] < CUP_RIM)
    far = jnp.linalg.norm(p[..., :2] - RESERVOIR[:2], axis=-1) < 0.4  # the reservoir of ``empty``
    spilled = (p[..., 2] < CUP_RIM) & ~inside & ~far
    return jnp.stack([inside.sum(-1), spilled.sum(-1)], axis=-1).astype(jnp.float32)


def truth(task, ep: dict, sig: kit.Signals) -> jax.Array:
    """World-frame ground-truth channels ``[T, 9]`` (``SPEC.truth_names``)."""
    return jnp.concatenate([sig.qpos[:, :4], sig.sensordata[:, 0:3], liquid_counts(ep, sig)], axis=-1)


SPEC = TaskSpec(
    skill_names=SKILLS,
    skill_durations=(1.2, 1.2, 1.4, 1.2),
    demos=functools.partial(kit.waypoint_demos, waypoints=WAYPOINTS, bumps=BUMPS),
    sample_episode=kit.episode_sampler(EPISODE_RANGES, num_keys=9),
    anomaly_names=("none", "spill_overshoot", "spill_push", "empty"),
    anomaly_taxonomy=("none", "temporal_kinematic", "semantic", "logical"),
    persistent=(False, True, False, True),  # spill_push: labelled while the liquid counts differ
    sample_anomaly=sample_anomaly,
    plan=plan,
    feature_names=(
        "ee_x", "ee_y", "ee_z", "ee_pitch",  # container pose in the cup frame (m, rad)
        "force_x", "force_y", "force_z",  # wrist force sensor, sensor frame (N)
        "dist_mouth",  # horizontal distance of the container's mouth from the cup's axis (m)
        "mouth_height",  # height of the mouth above the cup's rim (m)
    ),
    noise_std=(5e-4, 5e-4, 5e-4, 2e-3, 0.05, 0.05, 0.05, 5e-4, 5e-4),
    observe=observe,
    truth_names=(
        "hand_x", "hand_y", "hand_z", "hand_pitch", "force_x", "force_y", "force_z", "in_cup", "spilled",
    ),
    truth_tol=(0.004, 0.004, 0.004, 0.03, 0.5, 0.5, 0.5, 1.5, 1.5),
    truth=truth,
    segmentation_classes=SEGMENTATION,
    geom_classes=functools.partial(
        kit.geom_classes, classes=SEGMENTATION, object_body="cup", prefixes=(("drop", "liquid"),)
    ),
    xml=XML,
    force_body="bottle",
    max_chunk=4096,
    duration_jitter=0.2,  # skill durations vary +-20 % per episode (no timing prior)
)

"""``box_grasp``: grasp and lock a box (seed 002, section IV, industrial task).

Model (``assets/box_grasp.xml``): a gripper body moved by four position actuators
(``x``, ``y``, ``z`` slides and a ``pitch`` hinge), carrying a wrist force sensor
(site ``ft``), a locking pin and a spring-loaded finger (passive slide ``slide``,
600 N/m) with a pad at its tip. The box is a static (mocap) body with a ledge along
its ``-x`` side. Skills, each a DMP in the object frame (the box pose the motion is
planned for):

1. ``approach``: from a tilted start pose to 2.5 cm above the ledge,
2. ``push_down``: press the pad down on the ledge, tensioning the finger spring
   (sustained contact force),
3. ``lock``: move closer so the pad locks against the box wall,
4. ``rotate``: rotate the gripper upright; the pin comes to rest on the box top.

Anomalies: ``missed_box`` (the box stands 10-15 cm further away than planned, so the
pad never touches it), ``locked_slide`` (the ``z`` actuator freezes at its current
target 10-50 % into ``push_down``), ``push_free`` (a 20-35 N push on the gripper for
0.3-0.6 s, starting 10-65 % into ``approach``), ``pull_contact`` (a 20-35 N pull away
from the ledge for 0.3-0.5 s, starting between 55 % into ``push_down`` and 50 % into
``lock``, while the pad is in contact). Onsets are fractions of the episode's own
skills, whose durations vary per episode (``duration_jitter``; docs/sim.md, "Timing").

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

XML = "box_grasp.xml"
SKILLS = ("approach", "push_down", "lock", "rotate")
BOX_XY = (0.45, 0.0)  # nominal box position (m)
BOX_Z = 0.06
CONTACT_POINT = (-0.095, 0.0, 0.117)  # pad centre resting on the ledge, object frame
# Hand waypoints (x, y, z, pitch) in the object frame: start, then each skill's goal.
WAYPOINTS = np.array(
    [
        [-0.32, 0.0, 0.34, -0.30],
        [-0.1325, 0.0, 0.2566, -0.30],
        [-0.1325, 0.0, 0.190, -0.30],
        [-0.118, 0.0, 0.190, -0.30],
        [-0.090, 0.0, 0.200, 0.0],
    ],
    np.float32,
)
# Via-point bumps added to the minimum-jerk demonstrations (shape of the motion).
BUMPS = np.array(
    [
        [0.0, 0.0, 0.04, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.01, 0.0],
    ],
    np.float32,
)
EPISODE_RANGES = {
    **kit.placement_ranges(BOX_XY, start=(0.02, 0.02, 0.02, 0.05), goal=(0.003, 0.003, 0.002, 0.02),
                           num_skills=len(SKILLS)),
    "friction": kit.FRICTION,  # pad, pin, box and ledge
    "mass": kit.MASSES,  # hand, finger
    "kp": kit.GAINS,
    "stiffness": kit.Uniform((), 0.1, 1.0),  # finger spring, +-10 %
}


def sample_anomaly(task, key, kind) -> dict:
    """Anomaly parameters; ``kind`` is a traced index into the anomaly names."""
    s = task.anomaly_scale
    u = kit.uniform_draws(key, 8)
    lock_onset = kit.frame_in_skill(task, 1, 0.1, 0.5, u[0])
    push_onset = kit.frame_in_skill(task, 0, 0.1, 0.65, u[1])
    pull_onset = kit.frame_in_window(task, (1, 0.55), (2, 0.5), u[2])  # in contact
    phi = 2 * jnp.pi * u[3]
    push_dir = kit.unit(jnp.array([jnp.cos(phi), jnp.sin(phi), 0.5 * (2 * u[4] - 1)]))
    pull_dir = kit.unit(jnp.array([-0.3 * u[5], 0.0, 1.0]))
    mag = s * (20.0 + 15.0 * u[6])
    push_len = kit.seconds_to_frames(task, 0.3 + 0.3 * u[7])
    pull_len = kit.seconds_to_frames(task, 0.3 + 0.2 * u[7])
    force = jnp.where(kind == 3, mag * push_dir, jnp.where(kind == 4, mag * pull_dir, 0.0))
    length = jnp.where(kind == 3, push_len, jnp.where(kind == 4, pull_len, 0))
    shift = jnp.where(kind == 1, s * (0.10 + 0.05 * u[5]), 0.0)
    onset = kit.onset_by_kind(kind, [0, lock_onset, push_onset, pull_onset])
    return dict(onset=onset, force=force, length=length, box_shift=jnp.array([shift, 0.0]))


def plan(task, dmps, ep: dict, an: dict, kind, active) -> kit.Plan:
    """Open-loop plan of one job; ``active`` False gives the nominal twin."""
    T = task.num_frames
    offset = kit.object_offset(ep["object_xy"])
    start, goals = kit.start_and_goals(WAYPOINTS, ep)
    ctrl = kit.chain_skills(task, dmps, start, goals, ep["skill_frames"]) + offset  # [T, 4] world
    on = kit.injected(active, an)
    # locked_slide: the z actuator keeps the target it had at the onset.
    frozen = ctrl[jnp.clip(an["onset"], 0, T - 1), 2]
    lock = on & (kind == 2) & (jnp.arange(T) >= an["onset"])
    ctrl = ctrl.at[:, 2].set(jnp.where(lock, frozen, ctrl[:, 2]))
    # push_free / pull_contact: external force on the sensor body (measured by the sensor).
    force = kit.force_window(T, on, an)
    box = ep["object_xy"] + jnp.where(on, an["box_shift"], 0.0)
    qpos0 = jnp.concatenate([start + offset, jnp.zeros(1)])  # the finger slide at rest
    fields = kit.randomised_fields(
        XML,
        friction=ep["friction"],
        friction_geoms=("pad", "pin", "box", "ledge"),
        masses=(("hand", ep["mass"][0]), ("finger", ep["mass"][1])),
        kp=ep["kp"],
        stiffness=ep["stiffness"],
    )
    return kit.make_plan(qpos0, ctrl, force, kit.object_mocap(box, BOX_Z), fields)


def observe(task, ep: dict, sig: kit.Signals) -> jax.Array:
    """Noise-free features ``[T, 9]`` (``SPEC.feature_names``) of one job."""
    pose, force = kit.pose_and_force(ep, sig)
    pad = sig.sensordata[:, 3:6] - kit.object_offset(ep["object_xy"], 3)
    dist = jnp.linalg.norm(pad - jnp.asarray(CONTACT_POINT), axis=-1, keepdims=True)
    slide = sig.qpos[:, 4:5]
    return jnp.concatenate([pose, force, dist, slide], axis=-1)


def truth(task, ep: dict, sig: kit.Signals) -> jax.Array:
    """World-frame ground-truth channels ``[T, 8]`` (``SPEC.truth_names``)."""
    return jnp.concatenate([sig.qpos[:, :5], sig.sensordata[:, 0:3]], axis=-1)


SPEC = TaskSpec(
    skill_names=SKILLS,
    skill_durations=(1.4, 1.2, 0.8, 1.2),
    demos=functools.partial(kit.waypoint_demos, waypoints=WAYPOINTS, bumps=BUMPS),
    sample_episode=kit.episode_sampler(EPISODE_RANGES, num_keys=8),
    anomaly_names=("none", "missed_box", "locked_slide", "push_free", "pull_contact"),
    anomaly_taxonomy=("none", "logical", "temporal_kinematic", "semantic", "semantic"),
    persistent=(False, True, True, False, False),
    sample_anomaly=sample_anomaly,
    plan=plan,
    feature_names=(
        "ee_x", "ee_y", "ee_z", "ee_pitch",  # gripper pose in the planned object frame (m, rad)
        "force_x", "force_y", "force_z",  # wrist force sensor, sensor frame (N)
        "dist_contact",  # pad to the planned contact point on the ledge (m)
        "slide",  # finger spring compression (m)
    ),
    noise_std=(5e-4, 5e-4, 5e-4, 2e-3, 0.3, 0.3, 0.3, 5e-4, 3e-4),
    observe=observe,
    truth_names=("hand_x", "hand_y", "hand_z", "hand_pitch", "slide", "force_x", "force_y", "force_z"),
    truth_tol=(0.004, 0.004, 0.004, 0.03, 0.003, 1.5, 1.5, 1.5),
    truth=truth,
    segmentation_classes=kit.SEGMENTATION_CLASSES,
    geom_classes=functools.partial(kit.geom_classes, classes=kit.SEGMENTATION_CLASSES, object_body="box"),
    xml=XML,
    force_body="ft",
    max_chunk=32768,
    duration_jitter=0.2,  # skill durations vary +-20 % per episode (no timing prior)
)

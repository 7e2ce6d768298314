"""Task kit: the building blocks that the task modules share.

A task module (``_box_grasp.py``, ``_pour.py``, or a user's own) defines a
:class:`~ivadjax.sim.TaskSpec` from these pieces plus what makes the task itself
(its waypoints, anomalies, features and ground truth). Everything here is a pure
function of arrays or of the model file; the pieces follow the order of a job:

* **demonstrations**: :func:`waypoint_demos` (minimum-jerk motion through waypoints);
* **randomisation**: :class:`Uniform` ranges drawn by :func:`sample_uniform` (a
  spec's ``sample_episode`` from :func:`episode_sampler`), the
  ranges every gripper task has (:func:`placement_ranges`, :data:`FRICTION`,
  :data:`MASSES`, :data:`GAINS`), and :func:`randomised_fields` to apply them to the
  model;
* **anomaly parameters**: :func:`uniform_draws`, :func:`frame_in_skill`,
  :func:`frame_in_window`, :func:`seconds_to_frames`, :func:`unit`, :func:`onset_by_kind`, :func:`injected`;
* **plan**: :func:`start_and_goals` and :func:`chain_skills` (the DMP skill loop),
  :func:`object_offset`, :func:`object_mocap`, :func:`force_window`, :func:`make_plan`;
* **observation**: :func:`pose_and_force`;
* **model look-ups**: :func:`body_ids`, :func:`geom_ids`, :func:`geom_classes`.

The kit's tasks share one gripper layout: the first four joints are the ``x``, ``y``,
``z`` slides and the ``pitch`` hinge of the gripper, driven by four position actuators,
and the first sensor (three values) is the wrist force. The object's position in the
episode dict is ``ep["object_xy"]``. Imports only ``_dmp`` and ``_model``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ivadjax.sim._dmp import integrate_skills
from ivadjax.sim._model import Plan, Signals, load_model, model_defaults

__all__ = [
    "Plan",
    "Signals",
    "load_model",
    "SEGMENTATION_CLASSES",
    "min_jerk",
    "waypoint_demos",
    "Uniform",
    "sample_uniform",
    "episode_sampler",
    "placement_ranges",
    "FRICTION",
    "MASSES",
    "GAINS",
    "randomised_fields",
    "uniform_draws",
    "frame_in_skill",
    "frame_in_window",
    "seconds_to_frames",
    "unit",
    "onset_by_kind",
    "injected",
    "start_and_goals",
    "chain_skills",
    "object_offset",
    "object_mocap",
    "force_window",
    "make_plan",
    "pose_and_force",
    "body_ids",
    "geom_ids",
    "geom_classes",
]

#: Segmentation classes of every kit task (index = class id); a task may append more.
SEGMENTATION_CLASSES = ("background", "table", "object", "robot")


# ---- demonstrations ---------------------------------------------------------------------


def min_jerk(n: int) -> np.ndarray:
    """Minimum-jerk profile ``10 u^3 - 15 u^4 + 6 u^5`` at ``n`` points ``u`` in [0, 1]."""
    u = np.linspace(0.0, 1.0, n)
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def waypoint_demos(task, waypoints: np.ndarray, bumps: np.ndarray) -> list:
    """One nominal demonstration per skill, through the task's waypoints.

    Skill ``k`` moves from ``waypoints[k]`` to ``waypoints[k + 1]`` on a minimum-jerk
    profile, plus a via-point bump ``bumps[k] * sin(pi u)^2`` that shapes the motion.

    Args:
        task: the :class:`~ivadjax.sim.Task` (its ``skill_frames``).
        waypoints: ``[S + 1, D]`` start, then each skill's goal, in the object frame.
        bumps: ``[S, D]`` bump amplitude per skill.

    Returns:
        A list of ``S`` float32 arrays ``[T_k + 1, D]``.
    """
    out = []
    for k, n in enumerate(task.skill_frames):
        u = np.linspace(0.0, 1.0, n + 1)
        a, b = waypoints[k], waypoints[k + 1]
        y = a + (b - a) * min_jerk(n + 1)[:, None] + bumps[k] * np.sin(np.pi * u)[:, None] ** 2
        out.append(y.astype(np.float32))
    return out


# ---- domain randomisation -------------------------------------------------------------------


class Uniform(NamedTuple):
    """A randomised value ``center + randomize * U(-1, 1) * half_width``.

    Attributes:
        shape: shape of the value.
        half_width: a number, or a tuple (one per entry of the last axis).
        center: nominal value (a number or a tuple); None for a pure offset around 0.
    """

    shape: tuple
    half_width: Any
    center: Any = None


def sample_uniform(key: jax.Array, ranges: dict, randomize: float, *, num_keys: int) -> dict:
    """Draw every :class:`Uniform` of ``ranges``, each from its own subkey.

    Args:
        key: a ``jax.random`` key.
        ranges: ``{name: Uniform}``; entry ``i`` uses subkey ``i``.
        randomize: scale of every range (``task.randomize``; 0 gives the centres).
        num_keys: number of subkeys the key is split into (at least ``len(ranges)``);
            it fixes the random stream, so keep it when a task gains a range.

    Returns:
        ``{name: float32 array of the range's shape}``.
    """
    ks = jax.random.split(key, num_keys)
    out = {}
    for k, (name, r) in zip(ks, ranges.items()):
        half = jnp.array(list(r.half_width)) if isinstance(r.half_width, tuple) else r.half_width
        value = randomize * jax.random.uniform(k, r.shape, jnp.float32, -1.0, 1.0) * half
        if r.center is not None:
            center = jnp.asarray(r.center, jnp.float32) if isinstance(r.center, tuple) else r.center
            value = center + value
        out[name] = value
    return out


def episode_sampler(ranges: dict, *, num_keys: int):
    """A spec's ``sample_episode``: ``(task, key) -> dict`` drawing ``ranges``.

    The ranges are scaled by ``task.randomize``; see :func:`sample_uniform`.
    """

    def sample_episode(task, key: jax.Array) -> dict:
        return sample_uniform(key, ranges, task.randomize, num_keys=num_keys)

    return sample_episode


def placement_ranges(object_xy: tuple, *, start: tuple, goal: tuple, num_skills: int) -> dict:
    """The placement ranges of a gripper task (the first three entries of its episode).

    Args:
        object_xy: nominal object position (m); randomised by +-3 cm.
        start: half widths of the start-pose offset ``(x, y, z, pitch)``.
        goal: half widths of every skill's goal offset ``(x, y, z, pitch)``.
        num_skills: number of skills.

    Returns:
        ``{"object_xy": [2], "start": [4], "goal_off": [num_skills, 4]}`` ranges.
    """
    return {
        "object_xy": Uniform((2,), 0.03, tuple(object_xy)),
        "start": Uniform((4,), tuple(start)),
        "goal_off": Uniform((num_skills, 4), tuple(goal)),
    }


#: Contact friction, +-30 % (a factor).
FRICTION = Uniform((), 0.3, 1.0)
#: Gripper and tool masses, +-20 % (two factors).
MASSES = Uniform((2,), 0.2, 1.0)
#: Actuator gains of the four gripper actuators, +-15 % (factors).
GAINS = Uniform((4,), 0.15, 1.0)


def randomised_fields(
    xml: str,
    *,
    friction: jax.Array,
    friction_geoms: Sequence[str],
    masses: Sequence[tuple],
    kp: jax.Array,
    stiffness: jax.Array | None = None,
) -> dict:
    """The model fields of a :class:`~ivadjax.sim._model.Plan`, randomised.

    Args:
        xml: the task's MJCF file.
        friction: factor on the sliding friction of ``friction_geoms``.
        friction_geoms: names of the geoms whose friction varies.
        masses: ``(body name or tuple of names, factor)`` pairs, applied in order.
        kp: ``[nu]`` factors on the actuator gains.
        stiffness: factor on every joint spring, or None to keep them nominal.

    Returns:
        ``dict(friction [ngeom, 3], mass [nbody], kp [nu], stiffness [njnt])``.
    """
    defaults = model_defaults(load_model(xml))
    fric = jnp.asarray(defaults["friction"])
    fric = fric.at[geom_ids(xml, friction_geoms), 0].multiply(friction)
    mass = jnp.asarray(defaults["mass"])
    for bodies, factor in masses:
        mass = mass.at[body_ids(xml, bodies)].multiply(factor)
    spring = jnp.asarray(defaults["stiffness"])
    if stiffness is not None:
        spring = spring * stiffness
    return dict(friction=fric, mass=mass, kp=jnp.asarray(defaults["kp"]) * kp, stiffness=spring)


# ---- anomaly parameters -------------------------------------------------------------------


def uniform_draws(key: jax.Array, n: int) -> list:
    """``n`` scalar float32 draws from ``U(0, 1)``, one per subkey of ``key``."""
    return [jax.random.uniform(k, (), jnp.float32) for k in jax.random.split(key, n)]


def frame_in_skill(task, skill: int, lo: float, hi: float, u: jax.Array) -> jax.Array:
    """The int32 frame at fraction ``lo + (hi - lo) u`` of skill ``skill``.

    A frame of the task's nominal timeline (``task.skill_frames``); the rollout moves
    an anomaly's onset onto the episode's own timeline (same skill, same fraction).
    """
    starts = np.concatenate([[0], np.cumsum(task.skill_frames)])
    n = task.skill_frames[skill]
    return (starts[skill] + jnp.floor((lo + (hi - lo) * u) * n)).astype(jnp.int32)


def frame_in_window(task, first: tuple, last: tuple, u: jax.Array) -> jax.Array:
    """The int32 frame at fraction ``u`` of a window that may span several skills.

    The window runs from ``first = (skill, fraction)`` to ``last = (skill, fraction)``
    on the task's nominal timeline, e.g. ``((1, 0.55), (2, 0.6))``: from 55 % into
    skill 1 to 60 % into skill 2. Like :func:`frame_in_skill`, the rollout moves the
    frame onto the episode's own timeline.
    """
    starts = np.concatenate([[0], np.cumsum(task.skill_frames)])
    a = starts[first[0]] + first[1] * task.skill_frames[first[0]]
    b = starts[last[0]] + last[1] * task.skill_frames[last[0]]
    if not b >= a:
        raise ValueError(f"last {last} must not come before first {first}")
    return jnp.floor(a + (b - a) * u).astype(jnp.int32)


def seconds_to_frames(task, seconds: jax.Array) -> jax.Array:
    """A duration in seconds as an int32 number of control frames (rounded)."""
    return jnp.round(seconds * (1.0 / task.control_dt)).astype(jnp.int32)


def unit(v: jax.Array) -> jax.Array:
    """``v / |v|``."""
    return v / jnp.linalg.norm(v)


def onset_by_kind(kind: jax.Array, onsets: Sequence) -> jax.Array:
    """The int32 onset of anomaly kind ``kind``: ``onsets[kind - 1]``, -1 for ``"none"``."""
    cases = [kind == k for k in range(1, len(onsets) + 1)]
    return jnp.select(cases, [jnp.asarray(o, jnp.int32) for o in onsets], jnp.int32(-1))


def injected(active: jax.Array, an: dict) -> jax.Array:
    """Whether the job carries its anomaly: not a nominal twin, and some anomaly drawn."""
    return active & (an["onset"] >= 0)


# ---- plan ---------------------------------------------------------------------------------


def start_and_goals(waypoints: np.ndarray, ep: dict) -> tuple[jax.Array, jax.Array]:
    """The episode's start ``[D]`` and skill goals ``[S, D]`` in the object frame.

    ``waypoints[0] + ep["start"]`` and ``waypoints[1:] + ep["goal_off"]``.
    """
    return jnp.asarray(waypoints[0]) + ep["start"], jnp.asarray(waypoints[1:]) + ep["goal_off"]


def chain_skills(task, dmps: Sequence, start: jax.Array, goals: jax.Array, frames: jax.Array, *,
                 goal_shift: jax.Array | None = None) -> jax.Array:
    """Integrate the skills' DMPs one after the other (seed 002, eqs. 6-8).

    Each skill starts where the previous one ended and runs for the episode's own
    number of frames (``ep["skill_frames"]``, its duration the DMP's ``tau``); after
    the last skill the targets hold its end until frame ``task.num_frames - 1``.

    Args:
        task: the :class:`~ivadjax.sim.Task`.
        dmps: one fitted :class:`~ivadjax.sim.DMP` per skill.
        start: ``[D]`` start of the first skill.
        goals: ``[S, D]`` goal of each skill.
        frames: ``[S]`` int32 control frames per skill of this episode.
        goal_shift: optional ``[T, D]`` offset added to the active skill's goal per frame.

    Returns:
        ``[T, D]`` targets, frame ``t`` holding the target after ``t + 1`` control periods.
    """
    return integrate_skills(dmps, start, goals, frames, task.num_frames, task.control_dt,
                            goal_shift=goal_shift)


def object_offset(xy: jax.Array, size: int = 4) -> jax.Array:
    """``[x, y, 0, ...]`` of length ``size``: object frame -> world (4: a pose, 3: a point)."""
    return jnp.array([xy[0], xy[1]] + [0.0] * (size - 2))


def object_mocap(xy: jax.Array, z: float) -> jax.Array:
    """``[1, 3]`` float32 position of the task's one mocap object."""
    return jnp.array([[xy[0], xy[1], z]], jnp.float32)


def force_window(num_frames: int, on: jax.Array, an: dict) -> jax.Array:
    """``[T, 3]`` external force: ``an["force"]`` for ``an["length"]`` frames from the onset.

    Zero everywhere where ``on`` is False (no anomaly, another kind, or the twin).
    """
    t = jnp.arange(num_frames)
    window = on & (t >= an["onset"]) & (t < an["onset"] + an["length"])
    return jnp.where(window[:, None], an["force"], 0.0).astype(jnp.float32)


def make_plan(qpos0: jax.Array, ctrl: jax.Array, force: jax.Array, mocap_pos: jax.Array,
              fields: dict) -> Plan:
    """A float32 :class:`~ivadjax.sim._model.Plan`; ``fields`` from :func:`randomised_fields`."""
    f32 = lambda a: jnp.asarray(a).astype(jnp.float32)
    return Plan(
        qpos0=f32(qpos0), ctrl=f32(ctrl), force=f32(force), mocap_pos=f32(mocap_pos),
        **{k: f32(v) for k, v in fields.items()},
    )


# ---- observation ----------------------------------------------------------------------------


def pose_and_force(ep: dict, sig: Signals) -> tuple[jax.Array, jax.Array]:
    """Gripper pose in the planned object frame ``[T, 4]`` and wrist force ``[T, 3]``."""
    return sig.qpos[:, :4] - object_offset(ep["object_xy"]), sig.sensordata[:, 0:3]


# ---- model look-ups -------------------------------------------------------------------------


def _ids(xml: str, kind: mujoco.mjtObj, names):
    model = load_model(xml)
    single = isinstance(names, str)
    ids = [int(mujoco.mj_name2id(model, kind, n)) for n in ([names] if single else names)]
    missing = [n for n, i in zip([names] if single else names, ids) if i < 0]
    if missing:
        raise ValueError(f"{xml} has no {kind.name[6:].lower()} named {missing}")
    return ids[0] if single else np.array(ids)


def body_ids(xml: str, names):
    """Id of a body (``names`` a string) or ``[n]`` ids of bodies; unknown names raise."""
    return _ids(xml, mujoco.mjtObj.mjOBJ_BODY, names)


def geom_ids(xml: str, names):
    """Id of a geom (``names`` a string) or ``[n]`` ids of geoms; unknown names raise."""
    return _ids(xml, mujoco.mjtObj.mjOBJ_GEOM, names)


def geom_classes(model: mujoco.MjModel, classes: Sequence[str], object_body: str,
                 prefixes: Sequence[tuple] = ()) -> np.ndarray:
    """Segmentation class per geom, ``[ngeom]`` int32 indices into ``classes``.

    The geom ``floor`` is ``"table"``, the geoms of ``object_body`` are ``"object"``,
    a geom whose name starts with a prefix of ``prefixes`` (``(prefix, class)`` pairs)
    gets that class, and every other geom is ``"robot"``.
    """
    out = np.zeros(model.ngeom, np.int32)
    obj = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, object_body)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name == "floor":
            cls = "table"
        elif model.geom_bodyid[g] == obj:
            cls = "object"
        else:
            cls = next((c for p, c in prefixes if name.startswith(p)), "robot")
        out[g] = classes.index(cls)
    return out

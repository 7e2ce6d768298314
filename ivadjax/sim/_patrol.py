"""``patrol``: a camera on a mobile base patrols a building; hazards appear (seed 001).

Model (``assets/patrol.xml``): a corridor along ``x`` (12 m x 2.5 m) with a room on
each side (A north, through a door at ``x`` = 3.4-4.6 m; B south, door at 8.4-9.6 m),
furniture (benches, cabinets, shelves with books, tables, chairs, a sofa, plants),
textured floors (tiles, parquet, carpet) and walls, four ceiling lights and a sun.
The base is a mocap body ``robot`` with a forward camera ``robot`` (1 m high, tilted
12 degrees down); nothing is simulated, each frame sets its pose.

A patrol follows one of three routes (:data:`ROUTES`: the corridor, the corridor and
room A, the corridor and room B) with a random lateral offset, start, speed and a small
yaw wobble. A hazard episode places one hazard (bodies ``hz_*``) on the route ahead,
with randomised pose, size and colour: ``cables`` (a 10-segment chain lying on the
floor in a random wave), ``trash_bin``, ``box``, ``trolley`` (a cart with wheels,
handle and a load), ``liquid`` (a thin, glossy, translucent puddle), ``person`` (an
articulated figure walking across the path, legs and arms swinging), ``shards``
(14 small glass pieces scattered on the floor) and ``fire`` (a charred block under
emissive flames that flicker frame by frame).

Conditions (the tests of seed 001's section 4): ``patrol`` is the building of the
memory bank; ``patrol_shifted`` is the same building under other lighting (dimmer,
warmer corridor lights, one room light off, a low sun from another side) with six
pieces of furniture moved (:data:`SHIFT_FURNITURE`). Routes, hazards and the per
episode randomisation are drawn identically in both: with the same key an episode
differs only in its lights and the moved furniture. :func:`patrol_task` makes either.

Taxonomy (seed 000, 2.1): ``cables``, ``liquid``, ``shards`` are structural (a local
change of appearance of the floor); ``trash_bin``, ``box``, ``trolley`` logical (ordinary
objects, in the wrong place: blocking the path); ``fire`` semantic (the scene breaks a
safety rule); ``person`` temporal-kinematic (motion that should not be there).

The task has no arm skills: :func:`~ivadjax.sim.patrol_rollout` (``_patrol_rollout.py``)
renders its episodes into the same :class:`~ivadjax._types.Episodes` as
:func:`~ivadjax.sim.rollout`. The spec's ``sample_episode`` and ``sample_anomaly`` are
pure jax functions (vmapped there); its arm callables (``demos``, ``plan``, ``observe``,
``truth``) raise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ivadjax.sim._spec import TaskSpec

__all__ = [
    "XML", "HAZARDS", "TAXONOMY_OF", "SEGMENTATION_CLASSES", "ROUTES", "FURNITURE", "LIGHTS",
    "SHIFT_FURNITURE", "CONDITIONS", "SPEC", "SHIFTED_SPEC", "sample_scene", "sample_hazard",
    "geom_classes", "spec_for",
]

XML = "patrol.xml"
#: Hazard classes of seed 001 (Table 1), in its order.
HAZARDS = ("cables", "trash_bin", "box", "trolley", "liquid", "person", "shards", "fire")
TAXONOMY_OF = {
    "cables": "structural", "trash_bin": "logical", "box": "logical", "trolley": "logical",
    "liquid": "structural", "person": "temporal_kinematic", "shards": "structural",
    "fire": "semantic",
}
#: Segmentation classes (index = class id): the scene's, then one per hazard.
SEGMENTATION_CLASSES = ("background", "floor", "wall", "furniture") + HAZARDS
#: First hazard class id: a pixel is a hazard pixel when ``seg >= HAZARD_CLASS0``.
HAZARD_CLASS0 = SEGMENTATION_CLASSES.index(HAZARDS[0])
CONDITIONS = ("same", "shifted")

#: Patrol routes: ``(x, y)`` waypoints in metres.
ROUTES = (
    np.array([[0.6, 0.0], [11.2, 0.0]], np.float32),  # the corridor
    np.array([[0.6, 0.0], [4.0, 0.0], [4.0, 2.7], [2.8, 2.7]], np.float32),  # corridor, room A
    np.array([[0.6, 0.0], [9.0, 0.0], [9.0, -2.5], [10.0, -2.5]], np.float32),  # corridor, room B
)
#: Furniture bodies whose pose the randomisation and the shifted condition change.
FURNITURE = (
    "furn_bench", "furn_cabinet0", "furn_plant0", "furn_shelf0", "furn_bin_fixed",
    "furn_table_a", "furn_chair_a", "furn_sofa_a", "furn_shelf_a", "furn_plant_a",
    "furn_desk_b", "furn_chair_b", "furn_cabinet_b", "furn_shelf_b", "furn_plant_b",
    "furn_boxes_b",
)
#: Lights, in the model's order (their diffuse colour is scaled per episode).
LIGHTS = ("light_corr0", "light_corr1", "light_a", "light_b", "light_sun")
#: The shifted condition's moved furniture: ``name -> (dx, dy, dyaw)`` (m, m, rad);
#: each stays against its wall, off the routes.
SHIFT_FURNITURE = {
    "furn_bench": (1.6, 0.0, 0.0),
    "furn_cabinet0": (-2.2, 0.0, 0.0),
    "furn_plant0": (-1.2, 0.0, 0.0),
    "furn_table_a": (0.4, 0.3, 0.5),
    "furn_chair_a": (-1.7, -0.3, 1.2),
    "furn_desk_b": (0.8, -0.2, 0.0),
}
# Light scale ``[5]`` and colour tint ``[3]`` of the shifted condition (the same
# building in the evening: corridor lights dimmer and warmer, room B's light off, a
# low sun from the west).
_SHIFT_LIGHT_SCALE = (0.55, 0.7, 1.3, 0.0, 1.6)
_SHIFT_TINT = (1.0, 0.82, 0.6)
_SHIFT_SUN_DIR = (0.8, -0.4, -0.45)
_SUN_DIR = (0.2, 0.3, -1.0)

_TAU = 2.0 * np.pi


def _u(key, shape=(), lo=-1.0, hi=1.0):
    return jax.random.uniform(key, shape, jnp.float32, lo, hi)


def sample_scene(task, key: jax.Array, condition: str = "same") -> dict:
    """One patrol's route and scene randomisation (pure jax; a spec's ``sample_episode``).

    Ranges scale with ``task.randomize``; the condition moves their centres only.

    Args:
        task: the :class:`~ivadjax.sim.Task`.
        key: a ``jax.random`` key.
        condition: ``"same"`` (the bank's building) or ``"shifted"``.

    Returns:
        dict of float32 arrays: ``route`` (int32 index into :data:`ROUTES`),
        ``start``, ``end`` (fractions of the route's length), ``lateral`` (m),
        ``wobble`` ``[2]`` (yaw amplitude in rad, phase), ``height`` (m),
        ``light_scale`` ``[5]``, ``tint`` ``[3]``, ``sun_dir`` ``[3]``,
        ``furniture`` ``[F, 3]`` (dx, dy, dyaw per :data:`FURNITURE` body).
    """
    r = task.randomize
    k = jax.random.split(key, 10)
    shift = condition == "shifted"
    scale0 = jnp.asarray(_SHIFT_LIGHT_SCALE if shift else (1.0,) * len(LIGHTS), jnp.float32)
    tint0 = jnp.asarray(_SHIFT_TINT if shift else (1.0, 1.0, 1.0), jnp.float32)
    moved = np.zeros((len(FURNITURE), 3), np.float32)
    if shift:
        for name, d in SHIFT_FURNITURE.items():
            moved[FURNITURE.index(name)] = d
    jitter = r * _u(k[7], (len(FURNITURE), 3)) * jnp.asarray([0.03, 0.03, 0.04], jnp.float32)
    return dict(
        route=jax.random.randint(k[0], (), 0, len(ROUTES)),
        start=jnp.clip(0.02 + r * 0.02 * _u(k[1]), 0.0, 0.1),
        end=jnp.clip(0.93 + r * 0.04 * _u(k[2]), 0.8, 1.0),
        lateral=r * 0.2 * _u(k[3]),
        wobble=jnp.stack([r * 0.05 * _u(k[4], lo=0.0), _TAU * _u(k[5], lo=0.0)]),
        height=r * 0.04 * _u(k[6]),
        light_scale=scale0 * (1.0 + r * 0.08 * _u(k[8], (len(LIGHTS),))),
        tint=tint0 * (1.0 + r * 0.03 * _u(k[9], (3,))),
        sun_dir=jnp.asarray(_SHIFT_SUN_DIR if shift else _SUN_DIR, jnp.float32),
        furniture=jnp.asarray(moved) + jitter,
    )


# Colour palettes per hazard (RGB), one drawn per episode plus a small jitter.
_PALETTES = {
    "cables": ((0.06, 0.06, 0.06), (0.9, 0.45, 0.05), (0.1, 0.25, 0.8), (0.85, 0.85, 0.8)),
    "trash_bin": ((0.25, 0.55, 0.25), (0.2, 0.3, 0.75), (0.7, 0.7, 0.72), (0.15, 0.15, 0.15)),
    "box": ((0.72, 0.55, 0.33), (0.6, 0.45, 0.28), (0.85, 0.8, 0.7), (0.55, 0.3, 0.2)),
    "trolley": ((0.2, 0.35, 0.7), (0.7, 0.7, 0.72), (0.75, 0.2, 0.15), (0.2, 0.2, 0.2)),
    "liquid": ((0.35, 0.45, 0.6), (0.45, 0.3, 0.15), (0.6, 0.6, 0.25), (0.25, 0.35, 0.3)),
    "person": ((0.8, 0.3, 0.2), (0.2, 0.4, 0.75), (0.9, 0.85, 0.3), (0.2, 0.55, 0.3)),
    "shards": ((0.75, 0.88, 0.92), (0.55, 0.75, 0.55), (0.9, 0.9, 0.9), (0.5, 0.35, 0.2)),
    "fire": ((1.0, 0.45, 0.05), (1.0, 0.6, 0.1), (0.95, 0.35, 0.05), (1.0, 0.5, 0.15)),
}
_PALETTE = np.asarray([_PALETTES[h] for h in HAZARDS], np.float32)  # [8, 4, 3]
NUM_SHARDS = 14
NUM_CABLE_JOINTS = 9


def sample_hazard(task, key: jax.Array, kind: jax.Array) -> dict:
    """One patrol's hazard parameters (pure jax; the spec's ``sample_anomaly``).

    Args:
        task: the :class:`~ivadjax.sim.Task` (``anomaly_scale`` scales the sizes).
        key: a ``jax.random`` key.
        kind: int index into ``("none",) + HAZARDS``.

    Returns:
        dict: ``onset`` (int32, 0 for a hazard, -1 for none; the rollout replaces it
        by the first frame the hazard is seen), ``along`` (fraction of the route where
        it stands), ``lateral`` (m), ``yaw``, ``scale`` (size factor), ``rgb`` ``[3]``,
        ``joints`` ``[9]`` (cable bends, or the person's gait: phase, rate, stride),
        ``shards`` ``[14, 3]`` (x, y, yaw of each piece), ``flicker`` ``[2]``.
    """
    k = jax.random.split(key, 9)
    s = task.anomaly_scale
    h = jnp.clip(kind - 1, 0, len(HAZARDS) - 1)
    pal = jnp.asarray(_PALETTE)[h, jax.random.randint(k[0], (), 0, _PALETTE.shape[1])]
    rgb = jnp.clip(pal + 0.06 * _u(k[1], (3,)), 0.0, 1.0)
    radius = 0.35 * jnp.sqrt(_u(k[7], (NUM_SHARDS,), 0.0, 1.0))
    angle = _TAU * _u(k[8], (NUM_SHARDS,), 0.0, 1.0)
    shards = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle), angle * 1.7], axis=-1)
    return dict(
        onset=jnp.where(kind > 0, 0, -1).astype(jnp.int32),
        along=_u(k[2], lo=0.45, hi=0.85),
        lateral=0.45 * _u(k[3]),
        yaw=np.pi * _u(k[4]),
        scale=s * _u(k[5], lo=0.8, hi=1.25),
        rgb=rgb,
        joints=0.6 * _u(k[6], (NUM_CABLE_JOINTS,)),
        shards=shards,
        flicker=_u(jax.random.fold_in(key, 99), (2,), 0.0, 1.0),
    )


def geom_classes(model: mujoco.MjModel) -> np.ndarray:
    """Segmentation class per geom ``[ngeom]`` (ids into :data:`SEGMENTATION_CLASSES`).

    ``floor*`` and the ceiling are floor (scene surfaces), ``w_*`` walls, geoms of the
    ``furn_*`` bodies furniture, geoms of a ``hz_<class>`` body (and its children) that
    hazard's class.
    """
    out = np.zeros(model.ngeom, np.int32)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        body = model.body(model.body_rootid[model.geom_bodyid[g]]).name
        if name.startswith("floor") or name == "ceiling":
            cls = "floor"
        elif name.startswith("w_"):
            cls = "wall"
        elif body.startswith("furn_"):
            cls = "furniture"
        elif body.startswith("hz_"):
            cls = body[3:]
        else:
            cls = "background"
        out[g] = SEGMENTATION_CLASSES.index(cls)
    return out


def _no_arm(*_args, **_kwargs):
    raise ValueError("the patrol task has no arm skills: simulate it with "
                     "ivadjax.sim.patrol_rollout(task, key, num_episodes)")


def spec_for(condition: str) -> TaskSpec:
    """The patrol :class:`~ivadjax.sim.TaskSpec` of one condition (``"same"`` or ``"shifted"``)."""
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {list(CONDITIONS)}, got {condition!r}")

    def sample_episode(task, key):
        return sample_scene(task, key, condition)

    return TaskSpec(
        skill_names=("patrol",),
        skill_durations=(16.0,),
        demos=_no_arm,
        sample_episode=sample_episode,
        anomaly_names=("none",) + HAZARDS,
        anomaly_taxonomy=("none",) + tuple(TAXONOMY_OF[h] for h in HAZARDS),
        persistent=(False,) * (1 + len(HAZARDS)),
        sample_anomaly=sample_hazard,
        plan=_no_arm,
        feature_names=("x", "y", "yaw"),
        noise_std=(0.01, 0.01, 0.005),
        observe=_no_arm,
        truth_names=(),
        truth_tol=(),
        truth=_no_arm,
        segmentation_classes=SEGMENTATION_CLASSES,
        geom_classes=geom_classes,
        xml=XML,
        force_body="robot",
    )


SPEC = spec_for("same")
SHIFTED_SPEC = spec_for("shifted")

"""The MuJoCo side shared by planners, backends and the renderer.

Holds the packaged MJCF models (:func:`load_model`, :func:`model_path`), their
nominal values (:func:`model_defaults`), and the two pytrees that pass between a
task's planner and a physics backend. A *job* is one simulated execution: an
episode, or the nominal twin of an anomalous episode. A planner turns the episode's
randomisation and anomaly into a :class:`Plan` (everything a backend needs, open
loop); a backend turns plans into :class:`Signals` recorded once per control frame.
Imports nothing from ``ivadjax``.
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import jax
import mujoco
import numpy as np

_ASSETS = os.path.join(os.path.dirname(__file__), "assets")


class Plan(NamedTuple):
    """Open-loop inputs of one job (``T`` control frames); all float32.

    Attributes:
        qpos0: ``[nq]`` initial joint positions (velocities start at zero).
        ctrl: ``[T, nu]`` actuator targets, held for the frame's physics substeps.
        force: ``[T, 3]`` external force on the task's ``force_body`` (world frame, at
            its centre of mass; a push or pull), held like ``ctrl``.
        mocap_pos: ``[nmocap, 3]`` true positions of the static objects.
        friction: ``[ngeom, 3]`` geom friction (sliding, torsional, rolling).
        mass: ``[nbody]`` body masses in kg.
        kp: ``[nu]`` position-actuator gains (``gain = kp``, ``bias = -kp q - kv q'``).
        stiffness: ``[njnt]`` joint spring stiffness.
    """

    qpos0: jax.Array  # [nq]
    ctrl: jax.Array  # [T, nu]
    force: jax.Array  # [T, 3]
    mocap_pos: jax.Array  # [nmocap, 3]
    friction: jax.Array  # [ngeom, 3]
    mass: jax.Array  # [nbody]
    kp: jax.Array  # [nu]
    stiffness: jax.Array  # [njnt]


class Signals(NamedTuple):
    """What a backend records at the end of every control frame.

    Attributes:
        qpos: ``[T, nq]`` joint positions.
        qvel: ``[T, nv]`` joint velocities.
        sensordata: ``[T, nsensordata]`` MuJoCo sensor readings (noise free).
    """

    qpos: jax.Array  # [T, nq]
    qvel: jax.Array  # [T, nv]
    sensordata: jax.Array  # [T, nsensordata]


def model_path(xml: str) -> str:
    """Path of an MJCF file: a name in ``ivadjax/sim/assets/``, or a path (kept as is)."""
    return os.path.join(_ASSETS, xml)


@functools.lru_cache(maxsize=None)
def load_model(xml: str) -> mujoco.MjModel:
    """The compiled MjModel of an MJCF file (see :func:`model_path`; cached, read-only)."""
    return mujoco.MjModel.from_xml_path(model_path(xml))


def model_defaults(model: mujoco.MjModel) -> dict:
    """Nominal values of the randomised model fields, as numpy float32 arrays."""
    return dict(
        friction=np.asarray(model.geom_friction, np.float32).copy(),
        mass=np.asarray(model.body_mass, np.float32).copy(),
        kp=np.asarray(model.actuator_gainprm[:, 0], np.float32).copy(),
        stiffness=np.asarray(model.jnt_stiffness, np.float32).copy(),
        qpos0=np.asarray(model.qpos0, np.float32).copy(),
    )


def body_id(model: mujoco.MjModel, name: str) -> int:
    """Id of the body ``name`` (-1 if the model has none)."""
    return int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name))


def apply_plan_to_model(model: mujoco.MjModel, plan_np: dict, i: int) -> None:
    """Write job ``i``'s randomised fields of a numpy plan batch into ``model`` in place."""
    model.geom_friction[:] = plan_np["friction"][i]
    model.body_mass[:] = plan_np["mass"][i]
    kp = plan_np["kp"][i]
    model.actuator_gainprm[:, 0] = kp
    model.actuator_biasprm[:, 1] = -kp
    model.jnt_stiffness[:] = plan_np["stiffness"][i]

"""MJX backend: ``jax.vmap`` of the open-loop rollout over jobs, compiled once per task.

One job is a ``lax.scan`` over control frames; each frame writes the plan's actuator
targets and external body forces into ``mjx.Data`` and takes ``task.substeps``
``mjx.step`` calls. The randomised model fields are replaced per job inside the vmap
(``Model.tree_replace``), so one compiled function serves every episode.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from mujoco import mjx

from ivadjax.sim._model import Plan, Signals, body_id, load_model


@functools.lru_cache(maxsize=None)
def _put(xml: str):
    return mjx.put_model(load_model(xml))


def _simulate_one(mx, substeps: int, body: int, plan: Plan) -> Signals:
    # Full float32 matmuls: on GPUs the default may be TF32, too coarse for the contact
    # solver; the matrices here are tiny, so precision costs no speed.
    with jax.default_matmul_precision("float32"):
        return _simulate_one_impl(mx, substeps, body, plan)


def _simulate_one_impl(mx, substeps: int, body: int, plan: Plan) -> Signals:
    gain = jnp.asarray(mx.actuator_gainprm).at[:, 0].set(plan.kp)
    bias = jnp.asarray(mx.actuator_biasprm).at[:, 1].set(-plan.kp)
    m = mx.tree_replace(
        {
            "geom_friction": plan.friction,
            "body_mass": plan.mass,
            "actuator_gainprm": gain,
            "actuator_biasprm": bias,
            "jnt_stiffness": plan.stiffness,
        }
    )
    d = mjx.make_data(m)
    d = d.replace(qpos=plan.qpos0, mocap_pos=plan.mocap_pos)

    def frame(d, inputs):
        ctrl, force = inputs
        d = d.replace(ctrl=ctrl, xfrc_applied=d.xfrc_applied.at[body, :3].set(force))
        d = jax.lax.fori_loop(0, substeps, lambda _, d: mjx.step(m, d), d)
        return d, Signals(d.qpos, d.qvel, d.sensordata)

    _, sig = jax.lax.scan(frame, d, (plan.ctrl, plan.force))
    return sig


@functools.lru_cache(maxsize=None)
def simulate_fn(task):
    """Jitted ``Plan[J] -> Signals[J]`` for ``task`` (the task is hashable; cached)."""
    mx = _put(task.spec.xml)
    body = body_id(load_model(task.spec.xml), task.spec.force_body)
    return jax.jit(jax.vmap(functools.partial(_simulate_one, mx, task.substeps, body)))


def simulate(task, plans: Plan) -> Signals:
    """Simulate a batch of plans (jax arrays ``[J, ...]``); returns device arrays."""
    return simulate_fn(task)(plans)

"""MJX backend: ``jax.vmap`` of the open-loop rollout over jobs, compiled once per physics.

One job is a ``lax.scan`` over control frames; each frame writes the plan's actuator
targets and external body forces into ``mjx.Data`` and takes ``task.substeps``
``mjx.step`` calls. The randomised model fields are replaced per job inside the vmap
(``Model.tree_replace``), so one compiled function serves every episode.

The compiled simulator is cached on what the physics reads, ``(MJCF model,
substeps, force body)`` (:func:`physics_key`), not on the whole task: tasks that
differ only in labels, noise, randomisation ranges or cameras share it. XLA compiles
it once per chunk shape (jobs ``J``, control frames ``T``); ``rollout`` pads every
chunk to one size per task, so batches of any size reuse one executable.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from mujoco import mjx

from ivadjax.sim._model import Plan, Signals, body_id, load_model


@functools.lru_cache(maxsize=None)
def _put(xml: str):
    # this process's first device: MJX's default, jax.devices()[0], belongs to the
    # first process when a mesh spans several (jax.distributed)
    return mjx.put_model(load_model(xml), device=jax.local_devices()[0])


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


def physics_key(task) -> tuple:
    """``(xml, substeps, force_body)``: every task field the MJX simulator reads."""
    return (task.spec.xml, int(task.substeps), task.spec.force_body)


@functools.lru_cache(maxsize=None)
def _simulator(xml: str, substeps: int, force_body: str):
    mx = _put(xml)
    body = body_id(load_model(xml), force_body)
    return jax.jit(jax.vmap(functools.partial(_simulate_one, mx, substeps, body)))


def simulate_fn(task):
    """Jitted ``Plan[J] -> Signals[J]`` for ``task``, shared by every task with the same
    :func:`physics_key` (cached)."""
    return _simulator(*physics_key(task))


def simulate(task, plans: Plan, mesh=None) -> Signals:
    """Simulate a batch of plans (jax arrays ``[J, ...]``); returns device arrays.

    With a ``mesh`` (``ivadjax.parallel.make_mesh``; J a multiple of its devices)
    the jobs are split over its devices: the vmapped simulator then runs as one SPMD
    program, each device stepping its share of the jobs. On a mesh that spans several
    processes (hosts), every process gets all the jobs' signals back (``to_local``
    in ``ivadjax/_mesh.py``).
    """
    if mesh is None:
        return simulate_fn(task)(plans)
    from ivadjax._mesh import shard_rows, to_local

    return to_local(simulate_fn(task)(shard_rows(plans, mesh)))

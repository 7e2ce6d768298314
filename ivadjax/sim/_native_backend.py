"""Native MuJoCo backend: ``mujoco.rollout`` over per-job models, on CPU threads.

The same open-loop :class:`~ivadjax.sim._model.Plan` as the MJX backend drives the
C simulator: actuator targets, external body forces and mocap positions are passed as
the rollout's per-step "control" (``mjSTATE_CTRL | mjSTATE_XFRC_APPLIED |
mjSTATE_MOCAP_POS``), the randomised model fields are written into one ``MjModel``
copy per job. Simulation is in float64; the recorded signals are cast to float32.
"""

from __future__ import annotations

import copy
import os

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from ivadjax.sim._model import Signals, apply_plan_to_model, body_id, load_model

_SPEC = (
    mujoco.mjtState.mjSTATE_CTRL.value
    | mujoco.mjtState.mjSTATE_XFRC_APPLIED.value
    | mujoco.mjtState.mjSTATE_MOCAP_POS.value
)
_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value

#: Bytes of rollout buffers (states, controls, sensors) per native call.
MEMORY_BUDGET = 128 * 2**20


def default_threads() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def chunk_size(task, nthread: int) -> int:
    """Jobs per native call so that its buffers stay within ``MEMORY_BUDGET``."""
    m = load_model(task.spec.xml)
    nstep = task.num_frames * task.substeps
    per_job = nstep * (
        mujoco.mj_stateSize(m, _FULL) + mujoco.mj_stateSize(m, _SPEC) + m.nsensordata
    ) * 8
    n = max(1, MEMORY_BUDGET // per_job)
    return int(max(nthread, min(512, n)))


def simulate(task, plans: dict, *, nthread: int | None = None) -> Signals:
    """Simulate a batch of plans (numpy arrays with leading job axis ``J``).

    Args:
        task: the :class:`~ivadjax.sim.Task`.
        plans: dict of the :class:`Plan` fields, each ``[J, ...]`` numpy.
        nthread: CPU threads for ``mujoco.rollout`` (default: all available cores).

    Returns:
        :class:`Signals` of numpy float32 arrays ``[J, T, ...]``.
    """
    base = load_model(task.spec.xml)
    nthread = default_threads() if nthread is None else nthread
    J = plans["ctrl"].shape[0]
    T, S = task.num_frames, task.substeps
    nq, nv = base.nq, base.nv
    models = []
    for i in range(J):
        mi = copy.copy(base)
        apply_plan_to_model(mi, plans, i)
        models.append(mi)
    data = [mujoco.MjData(base) for _ in range(max(1, nthread))]
    d = data[0]
    init = np.empty((J, mujoco.mj_stateSize(base, _FULL)))
    for i in range(J):
        mujoco.mj_resetData(base, d)
        d.qpos[:] = plans["qpos0"][i]
        mujoco.mj_getState(base, d, init[i], _FULL)
    ctrl = np.repeat(plans["ctrl"].astype(np.float64), S, axis=1)  # [J, T*S, nu]
    xfrc = np.zeros((J, T * S, base.nbody, 6))
    xfrc[:, :, body_id(base, task.spec.force_body), :3] = np.repeat(plans["force"], S, axis=1)
    xfrc = xfrc.reshape(J, T * S, -1)
    mocap = np.broadcast_to(
        plans["mocap_pos"].reshape(J, 1, -1).astype(np.float64), (J, T * S, 3 * base.nmocap)
    )
    control = np.ascontiguousarray(np.concatenate([ctrl, xfrc, mocap], axis=-1))
    state, sensordata = mj_rollout.rollout(
        models, data if nthread > 1 else data[0], init, control, control_spec=_SPEC
    )
    idx = np.arange(S - 1, T * S, S)
    state = state[:, idx]
    return Signals(
        qpos=state[..., 1 : 1 + nq].astype(np.float32),
        qvel=state[..., 1 + nq : 1 + nq + nv].astype(np.float32),
        sensordata=sensordata[:, idx].astype(np.float32),
    )

"""One process of a multi-process JAX program on this machine, as on several hosts.

``tests/test_parallel.py`` starts ``NPROC`` of these, each with 4 host CPU devices,
joined by ``ivadjax.parallel.join_processes`` (each checks in with process 0, then
``jax.distributed.initialize``; CPU collectives over gloo), so that
``make_mesh()`` spans the devices of every process. Each process runs the same
sharded calls (EM, k-NN, data-parallel gate training, MJX rollouts) and writes what it got to
``OUT_DIR/process_<id>.npz`` for the test to compare with the single-device results.

Usage: ``python multihost_worker.py PROCESS_ID NPROC PORT OUT_DIR``
"""

import os
import sys

pid, nproc, port, out_dir = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402

from ivadjax.parallel import join_processes  # noqa: E402

assert join_processes(f"localhost:{port}", nproc, pid, timeout=120) == pid

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from multihost import (EM_KW, GATE, GATE_KW, KNN_BANK, KNN_K, KNN_QUERIES,  # noqa: E402
                            ROLLOUT_KW, X)

from ivadjax import moe, parallel as par, sim  # noqa: E402

mesh = par.make_mesh()
assert par.mesh_size(mesh) == 4 * nproc and jax.process_count() == nproc
assert len(jax.local_devices()) == 4

gmm = par.fit_gmm_sharded(X, 3, key=jax.random.key(0), mesh=mesh, **EM_KW)
sims, idx = par.knn_sharded(KNN_QUERIES, KNN_BANK, KNN_K, mesh=mesh)
gate, hist = moe.train_gate(*GATE, key=jax.random.key(1), mesh=mesh, **GATE_KW)
task = sim.make_task("box_grasp")  # MJX rollouts: split over the mesh; and on one device,
roll = {"rollout": sim.rollout(task, jax.random.key(3), 4, mesh=mesh, **ROLLOUT_KW)}
if pid == 0:  # in the first process only (the reference; no collective)
    roll["rollout_one_device"] = sim.rollout(task, jax.random.key(3), 4, **ROLLOUT_KW)
out = {"devices": np.int64(par.mesh_size(mesh)), "processes": np.int64(jax.process_count()),
       "em_n_iter": np.asarray(gmm.n_iter), "em_log_likelihood": np.asarray(gmm.log_likelihood),
       "em_means": np.asarray(gmm.means), "em_covariances": np.asarray(gmm.covariances),
       "em_weights": np.asarray(gmm.weights), "knn_sims": np.asarray(sims),
       "knn_idx": np.asarray(idx), "gate_val_loss": np.asarray(hist["val_loss"]),
       "gate_best_epoch": np.int64(hist["best_epoch"])}
for name, r in roll.items():
    for field in ("features", "label", "anomaly"):
        out[f"{name}_{field}"] = np.asarray(getattr(r, field))
for i, leaf in enumerate(jax.tree.leaves(gate.params)):
    out[f"gate_param_{i}"] = np.asarray(leaf)
tmp = os.path.join(out_dir, f".process_{pid}.npz")
np.savez(tmp, **out)
os.replace(tmp, os.path.join(out_dir, f"process_{pid}.npz"))
jax.distributed.shutdown()

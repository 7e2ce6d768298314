"""Scaling over the devices of a host, or of several hosts, with JAX's own sharding.

Every path here gives the single-device result (to float32 reduction order) on a
``jax.sharding.Mesh`` of N devices; ``tests/multidevice/`` checks that on 8 host CPU
devices (``XLA_FLAGS=--xla_force_host_platform_device_count=8``). After
:func:`join_processes` (``jax.distributed.initialize``, one process per host),
:func:`make_mesh` spans the devices of every process and the same calls run
unchanged, every process calling them; ``tests/test_parallel.py`` checks that with
two processes of 4 host devices.

- :func:`join_processes`: every process checks in with process 0 over TCP (one-line
  errors for an unreachable coordinator, a missing process, a count that differs),
  then ``jax.distributed.initialize``.
- :func:`make_mesh`: a one-axis mesh (axis ``"data"``) over the first N devices.
- :func:`fit_gmm_sharded`: EM with the samples sharded over the mesh; XLA's SPMD
  partitioner turns the E-step's sums (the sufficient statistics) into all-reduces,
  and the M-step runs replicated.
- :func:`knn_sharded`: exact cosine k-NN with the bank sharded over the mesh: each
  device searches its rows, and a global top-k merges the per-device candidates.
- Rollouts: ``ivadjax.sim.rollout(..., backend="mjx", mesh=)`` splits every chunk's
  jobs over the mesh.
- Data-parallel training: ``ivadjax._trainer.fit(..., mesh=)`` (and
  ``ivadjax.moe.train_gate(..., mesh=)``) splits every minibatch over the mesh with
  the parameters and data replicated, so each device computes the loss and gradient
  of its share and the gradients are summed across devices.
"""

from ivadjax._mesh import AXIS, make_mesh, mesh_size, pad_rows, replicate, shard_rows, to_local
from ivadjax.parallel._em import fit_gmm_sharded
from ivadjax.parallel._join import join_processes
from ivadjax.parallel._knn import knn_sharded

__all__ = ["AXIS", "make_mesh", "mesh_size", "pad_rows", "shard_rows", "replicate",
           "to_local", "join_processes", "fit_gmm_sharded", "knn_sharded"]

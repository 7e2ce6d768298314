"""A one-axis device mesh and row sharding helpers (a leaf: the trainer and
``ivadjax.parallel`` use it)."""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

__all__ = ["AXIS", "make_mesh", "mesh_size", "pad_rows", "shard_rows", "replicate",
           "to_local"]

#: The name of the mesh axis that examples (samples, bank rows, minibatch rows) split over.
AXIS = "data"


def make_mesh(devices: Optional[int] = None) -> Mesh:
    """A mesh with one axis, ``"data"``, over the first ``devices`` devices.

    Args:
        devices: how many devices (``None``: all of ``jax.devices()``).

    Raises:
        ValueError: ``devices`` is not a positive integer or exceeds the devices there
            are.
    """
    avail = jax.devices()
    if devices is None:
        devices = len(avail)
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 1:
        raise ValueError(f"devices must be a positive integer, got {devices!r}")
    if devices > len(avail):
        raise ValueError(f"devices is {devices}, but only {len(avail)} "
                         f"{avail[0].platform} device(s) are available")
    return Mesh(np.asarray(avail[:int(devices)]), (AXIS,))


def mesh_size(mesh: Mesh) -> int:
    """Number of devices along the mesh's ``"data"`` axis."""
    if not isinstance(mesh, Mesh) or AXIS not in mesh.axis_names:
        raise ValueError(f"mesh must be a jax.sharding.Mesh with an axis {AXIS!r} "
                         f"(ivadjax.parallel.make_mesh), got {mesh!r}")
    return int(mesh.shape[AXIS])


def pad_rows(x, multiple: int, value=0.0):
    """``(x padded along axis 0 to a multiple of ``multiple``, number of pad rows)``.

    A numpy array stays on the host (so that :func:`shard_rows` then sends each device
    only its block); a jax array is padded where it is.
    """
    xp = np if isinstance(x, np.ndarray) else jnp
    x = xp.asarray(x)
    pad = (-x.shape[0]) % int(multiple)
    if pad:
        x = xp.concatenate([x, xp.full((pad,) + x.shape[1:], value, x.dtype)])
    return x, pad


def shard_rows(tree, mesh: Mesh):
    """Every array of ``tree`` placed on the mesh, split along axis 0 (each length a
    multiple of the mesh size; see :func:`pad_rows`)."""
    n = mesh_size(mesh)
    for x in jax.tree.leaves(tree):
        if x.shape[0] % n:
            raise ValueError(f"an array has {x.shape[0]} rows, not a multiple of the {n} "
                             f"devices; pad it first (pad_rows)")
    return jax.device_put(tree, NamedSharding(mesh, P(AXIS)))


def replicate(tree, mesh: Mesh):
    """Every array of ``tree`` copied to every device of the mesh."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def to_local(tree):
    """``tree`` with every array that spans other processes' devices gathered here.

    On a mesh over several processes (``jax.distributed``; one per host) a sharded
    result has rows on devices this process cannot read. Each such array becomes the
    whole array on this process's default device (``process_allgather``, run by every
    process); arrays this process holds entirely are returned as they are.
    """
    from jax.experimental import multihost_utils

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return jnp.asarray(multihost_utils.process_allgather(x, tiled=True))
        return x

    return jax.tree.map(one, tree)

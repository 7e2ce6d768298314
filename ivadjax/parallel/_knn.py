"""Exact cosine k-NN with the memory bank sharded over a device mesh."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, PartitionSpec as P

from ivadjax._checks import check_array, check_int, check_positive_int
from ivadjax._mesh import AXIS, mesh_size, pad_rows, replicate, shard_rows

__all__ = ["knn_sharded"]


@functools.partial(jax.jit, static_argnames=("mesh", "k", "local_k", "num_keys", "chunk_size",
                                             "query_chunk"))
def _search(queries, keys, *, mesh, k, local_k, num_keys, chunk_size, query_chunk):
    from ivadjax.knn._search import knn_core

    rows = keys.shape[0] // mesh_size(mesh)

    def local(q, x):  # q [Q, C] replicated, x [rows, C]: this device's block of the bank
        s, i = knn_core(q, x, local_k, chunk_size=min(chunk_size, rows),
                        query_chunk=min(query_chunk, q.shape[0]))
        gi = i + lax.axis_index(AXIS) * rows  # global row numbers
        s = jnp.where(gi < num_keys, s, -jnp.inf)  # padding rows never win
        s_all = lax.all_gather(s, AXIS, axis=1, tiled=True)  # [Q, devices * local_k]
        i_all = lax.all_gather(gi, AXIS, axis=1, tiled=True)
        v, p = lax.top_k(s_all, k)
        return v, jnp.take_along_axis(i_all, p, axis=1)

    sims, idx = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(AXIS, None)),
                              out_specs=(P(), P()), check_vma=False)(queries, keys)
    # one flag, checked on the host (as ``ivadjax.knn.knn``): no copy of the bank
    finite = jnp.all(jnp.isfinite(queries)) & jnp.all(jnp.isfinite(keys))
    return sims, idx, finite


def knn_sharded(queries, keys, k: int, *, mesh: Mesh, chunk_size: int = 16384,
                query_chunk: int = 1024):
    """Exact cosine k-nearest neighbours with the bank split over the mesh's devices.

    The bank ``[M, C]`` is padded with zero rows to a multiple of the mesh size and
    split into one block per device; the queries are copied to every device. Each
    device runs the chunked search of :func:`ivadjax.knn.knn` over its block (memory
    bounded by one tile) and keeps its ``k + pad`` best rows, so that padding rows,
    which it then drops, cannot push out a real neighbour. An all-gather of those
    ``devices x (k + pad)`` candidates per query and one ``top_k`` give the global
    result, the same rows as the single-device search.

    Args:
        queries: ``[Q, C]`` float array.
        keys: ``[M, C]`` float array, ``M >= k``.
        k: number of neighbours.
        mesh: from :func:`ivadjax.parallel.make_mesh`.
        chunk_size, query_chunk: tile sizes of each device's search.

    Returns:
        ``(similarities [Q, k], indices [Q, k] int32)`` into the unpadded bank,
        similarities descending.

    Raises:
        ValueError: as :func:`ivadjax.knn.knn` (shapes, ``k``, non-finite values).
    """
    n = mesh_size(mesh)
    queries = queries if hasattr(queries, "ndim") else np.asarray(queries, np.float32)
    keys = keys if hasattr(keys, "ndim") else np.asarray(keys, np.float32)
    check_array("queries", queries, rank=2, dims="[Q, C]", floating=True)
    check_array("keys", keys, rank=2, dims="[M, C]", floating=True)
    if queries.shape[1] != keys.shape[1]:
        raise ValueError(f"queries and keys must have the same number of channels, got "
                         f"queries {queries.shape} and keys {keys.shape}")
    num_m = keys.shape[0]
    k = check_int("k", k)
    if not 1 <= k <= num_m:
        raise ValueError(f"k must be in [1, M={num_m}] (the bank size), got k={k}")
    chunk_size = check_positive_int("chunk_size", chunk_size)
    query_chunk = check_positive_int("query_chunk", query_chunk)
    if queries.shape[0] == 0:
        return jnp.zeros((0, k), jnp.float32), jnp.zeros((0, k), jnp.int32)
    # a host bank is padded on the host, and each device receives only its block
    kp, pad = pad_rows(keys.astype(np.float32) if isinstance(keys, np.ndarray)
                       else jnp.asarray(keys, jnp.float32), n)
    rows = kp.shape[0] // n
    sims, idx, finite = _search(replicate(queries.astype(jnp.float32), mesh),
                                shard_rows(kp, mesh), mesh=mesh, k=k,
                                local_k=min(k + pad, rows), num_keys=num_m,
                                chunk_size=chunk_size, query_chunk=query_chunk)
    if not bool(finite):
        raise ValueError("queries or keys contain NaN or inf values")
    return sims, idx

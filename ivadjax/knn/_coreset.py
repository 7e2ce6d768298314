"""Greedy k-center coreset (PatchCore) with a random projection."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from ivadjax._checks import check_array, check_int, check_key, check_positive_int

__all__ = ["greedy_coreset", "random_projection"]


def random_projection(key: jax.Array, dim_in: int, dim_out: int) -> jax.Array:
    """Gaussian Johnson-Lindenstrauss projection matrix ``[dim_in, dim_out]``.

    Entries are ``N(0, 1 / dim_out)`` so that squared distances are preserved in
    expectation.
    """
    check_key("key", key)
    dim_in = check_positive_int("dim_in", dim_in)
    dim_out = check_positive_int("dim_out", dim_out)
    return jax.random.normal(key, (dim_in, dim_out), jnp.float32) / jnp.sqrt(float(dim_out))


@functools.partial(jax.jit, static_argnames=("num_select",))
def _greedy_k_center(points: jax.Array, start: jax.Array, *, num_select: int) -> jax.Array:
    """Greedy farthest-point selection in the given (projected) space.

    Args:
        points: ``[M, D]``.
        start: scalar int32, the first selected index.
        num_select: static number of indices to select.

    Returns:
        ``[num_select]`` int32 indices, in selection order.
    """
    sq = jnp.sum(points * points, axis=1)  # [M]

    def dist2(i):
        # ||x - p_i||^2 by the expanded form; one mat-vec per step. Clamp at 0: the
        # expansion can go slightly negative by rounding.
        p = points[i]
        return jnp.maximum(sq - 2.0 * jnp.dot(points, p, precision=lax.Precision.HIGHEST) + sq[i], 0.0)

    sel0 = jnp.zeros((num_select,), jnp.int32).at[0].set(start)
    # Chosen points get -1 so that they are never chosen again, even among duplicates.
    mind0 = dist2(start).at[start].set(-1.0)

    def body(j, carry):
        sel, mind = carry
        nxt = jnp.argmax(mind).astype(jnp.int32)
        sel = sel.at[j].set(nxt)
        mind = jnp.minimum(mind, dist2(nxt)).at[nxt].set(-1.0)
        return sel, mind

    sel, _ = lax.fori_loop(1, num_select, body, (sel0, mind0))
    return sel


def greedy_coreset(
    features: jax.Array,
    num_select: int,
    *,
    key: jax.Array,
    projection_dim: int | None = 128,
) -> jax.Array:
    """Indices of a greedy k-center coreset of ``features`` (PatchCore, Roth et al. 2022).

    Starting from a random point (drawn with ``key``), each step adds the point
    farthest from the points chosen so far. Distances are Euclidean, computed
    after a random Gaussian projection to ``projection_dim`` dimensions (as in
    PatchCore) to make each step cheap; ``projection_dim=None`` or ``>= C`` uses
    the features as they are. Greedy k-center covers the set within twice the
    optimal radius.

    Args:
        features: ``[M, C]``.
        num_select: static number of points to keep, ``1 <= num_select <= M``.
        key: PRNG key for the projection and the starting point.
        projection_dim: dimension of the random projection.

    Returns:
        ``[num_select]`` int32 distinct indices into ``features``, in selection order.
    """
    check_array("features", features, rank=2, dims="[M, C]")
    check_key("key", key)
    m, c = features.shape
    num_select = check_int("num_select", num_select)
    if not 1 <= num_select <= m:
        raise ValueError(f"num_select must be in [1, M={m}], got {num_select}")
    if projection_dim is not None:
        projection_dim = check_positive_int("projection_dim", projection_dim)
    k_proj, k_start = jax.random.split(key)
    x = features.astype(jnp.float32)
    if projection_dim is not None and projection_dim < c:
        x = jnp.dot(x, random_projection(k_proj, c, int(projection_dim)), precision=lax.Precision.HIGHEST)
    start = jax.random.randint(k_start, (), 0, m, dtype=jnp.int32)
    return _greedy_k_center(x, start, num_select=num_select)

"""Exact cosine k-nearest-neighbour search, chunked over the bank.

The full ``[Q, M]`` similarity matrix is never built: queries are processed in
blocks of ``query_chunk`` rows and the bank in chunks of ``chunk_size`` rows, so
the largest live temporary is one ``[query_chunk, chunk_size]`` tile.

Per tile the top-k is found in two levels, which is exact:

1. the tile is cut into blocks of ``bs`` columns and the maximum of every block is
   taken (one cheap, memory-bound pass);
2. the ``k`` blocks with the largest maxima are gathered and the top-k is taken
   among their ``k * bs`` values.

Every element of the true top-k lies in one of those ``k`` blocks: a block whose
maximum is not among the ``k`` largest maxima is beaten by ``k`` other blocks,
each holding an element at least as large as all of its own. ``lax.top_k`` then
runs on ``M / bs + k * bs`` values per row instead of ``M`` (on CPU it is slow,
about 2.5 ns per element and row, plus ~2 us per row and call; the GEMM stays the
dominant cost). The tiles' results are concatenated and reduced by one final top-k.

On CPU a tile's GEMM runs in column slices of about 2048 keys: each slice's block
maxima are taken while it is still in cache, then the slice is stored for the
gather (``_tile_search_sliced``); this keeps the whole search within ~10% of the
bare GEMM.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ivadjax._checks import check_array, check_int, check_positive_int, is_concrete

__all__ = ["knn"]

# Norms below this are treated as zero vectors (cosine similarity 0 with everything).
_EPS = 1e-12

# Full float32 products: on GPUs the default precision may round inputs to TF32 (10-bit
# mantissa), which would reorder near neighbours. On CPU it changes nothing.
EXACT = lax.Precision.HIGHEST


def _inv_norm(x: jax.Array) -> jax.Array:
    """``1 / ||x||`` over the last axis, in the input's dtype; 0 for zero rows.

    The squares are summed in at least float32: in float16 a row of 768 values of
    about 10 already overflows (65504), which would make it a zero vector. A float32
    row of finite values above about 1e19 overflows too; its norm is taken as
    ``m ||x / m||`` with ``m = max |x_i|`` instead (every other row keeps the direct
    sum, to the last bit).
    """
    acc = jnp.promote_types(x.dtype, jnp.float32)
    xa = x.astype(acc)
    sq = jnp.sum(xa * xa, axis=-1)
    inv = jnp.where(sq > _EPS * _EPS, lax.rsqrt(jnp.maximum(sq, _EPS * _EPS)), 0.0)
    m = jnp.max(jnp.abs(xa), axis=-1)
    big = jnp.isinf(sq) & jnp.isfinite(m)  # finite values whose squares overflow
    m_safe = jnp.where(big, m, 1.0)
    y = xa * (1.0 / m_safe)[..., None]
    inv_big = 1.0 / (m_safe * jnp.sqrt(jnp.sum(y * y, axis=-1)))
    return jnp.where(big, inv_big, inv).astype(x.dtype)


def l2_normalize(x: jax.Array) -> jax.Array:
    """Rows of ``x`` scaled to unit L2 norm (zero rows stay zero)."""
    return x * _inv_norm(x)[..., None]


def _block_size(width: int, k: int) -> int:
    # Balances the two top-k passes: width / bs block maxima against k * bs candidates.
    target = int(min(256, max(8, round(math.sqrt(width / k)))))
    # Prefer a size that divides the width: a ragged last block makes XLA copy the tile.
    for d in range(0, target // 2):
        for bs in (target - d, target + d):
            if 8 <= bs and width % bs == 0:
                return bs
    return target


#: How a tile's top-k is selected: ``"blocks"`` through the block maxima (two small
#: ``lax.top_k`` calls), ``"plain"`` with one ``lax.top_k`` over the whole row.
SELECT_METHODS = ("blocks", "plain")


def default_select() -> str:
    """The default top-k selection: the block maxima, on every platform.

    Both were timed on the 2-core CPU and on one H200 (docs/performance.md), and the
    block maxima were faster there; ``benchmarks/knn.py --search-breakdown`` and
    ``--torch-sweep --selects blocks,plain`` time them on another machine."""
    return "blocks"


def tile_top_k(s: jax.Array, k: int, col_scale: jax.Array | None = None, *,
               select: str = "blocks"):
    """Exact top-k along the last axis of one tile, by block maxima.

    Args:
        s: ``[R, W]`` similarities of R rows against W columns.
        k: number of neighbours, ``k <= W``.
        col_scale: optional ``[W]`` factor per column applied before ranking (the
            inverse key norms, so that keys need not be normalised in memory).
        select: static, one of ``SELECT_METHODS``; ``"plain"`` skips the block maxima.

    Returns:
        values ``[R, k]`` in descending order and column indices ``[R, k]`` int32.
    """
    if select not in SELECT_METHODS:
        raise ValueError(f"select must be one of {SELECT_METHODS}, got {select!r}")
    rows, width = s.shape
    bs = _block_size(width, k)
    nb_full, rem = divmod(width, bs)
    num_blocks = nb_full + (1 if rem else 0)
    if select == "plain" or num_blocks < 2 * k or width <= 4 * k * bs:
        # Small tile: the plain top-k is as cheap as the two-level one.
        if col_scale is not None:
            s = s * col_scale[None, :]
        vals, cols = lax.top_k(s, k)
        return vals, cols.astype(jnp.int32)

    scaled = s if col_scale is None else s * col_scale[None, :]
    bmax = scaled[:, : nb_full * bs].reshape(rows, nb_full, bs).max(axis=2)
    if rem:
        bmax = jnp.concatenate([bmax, scaled[:, nb_full * bs :].max(axis=1, keepdims=True)], axis=1)
    _, bid = lax.top_k(bmax, k)  # [R, k] the k blocks holding the top-k
    cols = bid[:, :, None] * bs + jnp.arange(bs, dtype=bid.dtype)[None, None, :]  # [R, k, bs]
    cols = cols.reshape(rows, k * bs)
    valid = cols < width
    cols_c = jnp.minimum(cols, width - 1)
    cand = jnp.take_along_axis(s, cols_c, axis=1)
    if col_scale is not None:
        cand = cand * col_scale[cols_c]
    cand = jnp.where(valid, cand, -jnp.inf)
    vals, pos = lax.top_k(cand, k)
    return vals, jnp.take_along_axis(cols_c, pos, axis=1).astype(jnp.int32)


def _sub_chunk_plan(width: int, k: int, target: int):
    """``(sub_width, bs)`` to compute a tile in column slices, or None.

    ``bs`` divides ``sub_width`` and ``sub_width`` divides ``width``; ``sub_width`` is
    the largest such multiple of ``bs`` up to ``target`` (at least ``target / 4``).
    """
    if target <= 0 or width < 2 * target:
        return None
    bs = _block_size(width, k)
    if width % bs:
        return None
    nb = width // bs
    best = None
    for g in range(1, nb + 1):
        sw = g * bs
        if sw > target:
            break
        if nb % g == 0 and sw >= target // 4:
            best = sw
    if best is None or width // best < 2 or nb < 2 * k:
        return None
    return best, bs


def _tile_search_sliced(qb, keys, inv_k, start, width, k, sub_width, bs):
    """Top-k of ``qb`` against ``keys[start:start + width]``, GEMM in column slices.

    Same result as ``tile_top_k`` on the whole tile. Each ``[R, sub_width]`` slice of
    similarities is reduced to its block maxima while it is still in cache and
    then stored; the candidates of the k best blocks are gathered from the store.
    On CPU this is cheaper than one wide GEMM followed by a separate pass over a
    tile that no longer fits in cache.
    """
    rows = qb.shape[0]
    nsub = width // sub_width

    def body(_, j):
        st = start + j * sub_width
        kc = lax.dynamic_slice_in_dim(keys, st, sub_width, axis=0)
        if inv_k is not None:  # normalise the slice of keys: R times fewer products than scaling s
            kc = kc * lax.dynamic_slice_in_dim(inv_k, st, sub_width)[:, None]
        s = lax.dot_general(qb, kc, (((1,), (1,)), ((), ())), precision=EXACT)  # [R, sub_width]
        return None, (s, s.reshape(rows, sub_width // bs, bs).max(axis=2))

    _, (ss, bms) = lax.scan(body, None, jnp.arange(nsub, dtype=jnp.int32))
    # ss [nsub, R, sub_width]; bms [nsub, R, sub_width / bs] -> block b covers columns b*bs ...
    bmax = jnp.moveaxis(bms, 0, 1).reshape(rows, width // bs)
    _, bid = lax.top_k(bmax, k)  # [R, k]
    cols = (bid[:, :, None] * bs + jnp.arange(bs, dtype=bid.dtype)[None, None, :]).reshape(rows, k * bs)
    cand = ss[cols // sub_width, jnp.arange(rows)[:, None], cols % sub_width]  # [R, k * bs]
    vals, pos = lax.top_k(cand, k)
    return vals, jnp.take_along_axis(cols, pos, axis=1).astype(jnp.int32) + start


def default_chunks(num_queries: int, num_keys: int, dim: int, platform: str | None = None):
    """Default ``(query_chunk, chunk_size)`` for a search of the given sizes.

    On CPU the tile ``[query_chunk, chunk_size]`` is kept near 128 MB of float32, with
    up to 1024 query rows so that the GEMM stays efficient (the tile is computed in
    cache-sized column slices, see ``sub_chunk``); accelerators get larger tiles
    (fewer, larger kernels). ``platform`` defaults to JAX's default backend.
    """
    platform = platform or jax.default_backend()
    if platform == "cpu":
        budget = 32 * 2**20  # float32 elements per tile (128 MB)
        qc_max = 1024
    else:
        budget = 256 * 2**20  # 1 GB per tile
        qc_max = 8192
    qc = max(1, min(num_queries, qc_max))
    if num_queries > qc:
        # Equal blocks, so that padding wastes at most a few rows.
        nq = -(-num_queries // qc)
        qc = -(-num_queries // nq)
    mc = max(1, min(num_keys, budget // qc))
    if num_keys > mc:
        if platform == "cpu":
            # Multiples of 1024 split into cache-sized column slices; the rest is one tail tile.
            mc = max(1024, mc // 1024 * 1024)
        else:
            nm = -(-num_keys // mc)
            mc = -(-num_keys // nm)
    return int(qc), int(mc)


def knn_core(
    queries: jax.Array,
    keys: jax.Array,
    k: int,
    *,
    chunk_size: int,
    query_chunk: int,
    normalized: bool = False,
    sub_chunk: int | None = None,
    select: str | None = None,
):
    """Traceable exact cosine k-NN (no argument checks); see :func:`knn`.

    Args:
        queries: ``[Q, C]``.
        keys: ``[M, C]``.
        k: static number of neighbours, ``k <= M``.
        chunk_size: static bank rows per tile.
        query_chunk: static query rows per tile.
        normalized: static; if True both inputs are taken as unit-norm already.
        sub_chunk: static column-slice width of a tile's GEMM (0 = one GEMM per
            tile); default 2048 on CPU, 0 elsewhere.
        select: static top-k selection of each tile (``SELECT_METHODS``); default
            :func:`default_select`. ``"plain"`` computes every tile in one GEMM.

    Returns:
        ``(similarities [Q, k], indices [Q, k] int32)``, similarities descending.
    """
    if sub_chunk is None:
        sub_chunk = 2048 if jax.default_backend() == "cpu" else 0
    select = default_select() if select is None else select
    if select == "plain":
        sub_chunk = 0  # the column slices exist for the block maxima
    num_q, dim = queries.shape
    num_m = keys.shape[0]
    dtype = jnp.result_type(queries.dtype, keys.dtype)
    queries = queries.astype(dtype)
    keys = keys.astype(dtype)
    if normalized:
        qn = queries
        inv_k = None
    else:
        qn = l2_normalize(queries)
        inv_k = _inv_norm(keys)  # [M]; applied to the tile's columns, keys stay as they are
    mc = min(chunk_size, num_m)
    qc = min(query_chunk, num_q)
    n_full, tail = divmod(num_m, mc)

    def search_block(qb):  # qb [qc, C] -> [qc, k], [qc, k]
        def tile(start, width):
            plan = _sub_chunk_plan(width, min(k, width), sub_chunk)
            if plan is not None:
                return _tile_search_sliced(qb, keys, inv_k, start, width, k, *plan)
            kc = lax.dynamic_slice_in_dim(keys, start, width, axis=0)
            s = lax.dot_general(qb, kc, (((1,), (1,)), ((), ())), precision=EXACT)  # [qc, width]
            scale = None if inv_k is None else lax.dynamic_slice_in_dim(inv_k, start, width)
            v, c = tile_top_k(s, min(k, width), scale, select=select)
            return v, c + start

        parts_v, parts_i = [], []
        if n_full == 1:
            v, i = tile(0, mc)
            parts_v.append(v)
            parts_i.append(i)
        elif n_full > 1:
            def body(_, j):
                return None, tile(j * mc, mc)

            _, (vs, is_) = lax.scan(body, None, jnp.arange(n_full, dtype=jnp.int32))
            # [n_full, qc, k] -> [qc, n_full * k]
            parts_v.append(jnp.moveaxis(vs, 0, 1).reshape(qb.shape[0], -1))
            parts_i.append(jnp.moveaxis(is_, 0, 1).reshape(qb.shape[0], -1))
        if tail:
            v, i = tile(n_full * mc, tail)
            parts_v.append(v)
            parts_i.append(i)
        if len(parts_v) == 1 and parts_v[0].shape[1] == k:
            return parts_v[0], parts_i[0]
        allv = jnp.concatenate(parts_v, axis=1)
        alli = jnp.concatenate(parts_i, axis=1)
        v, p = lax.top_k(allv, k)
        return v, jnp.take_along_axis(alli, p, axis=1)

    if qc >= num_q:
        return search_block(qn)
    nq = -(-num_q // qc)
    pad = nq * qc - num_q
    qp = jnp.pad(qn, ((0, pad), (0, 0))) if pad else qn
    v, i = lax.map(search_block, qp.reshape(nq, qc, dim))
    return v.reshape(nq * qc, k)[:num_q], i.reshape(nq * qc, k)[:num_q]


@functools.partial(jax.jit, static_argnames=("k", "chunk_size", "query_chunk", "select"))
def _knn_jit(queries, keys, *, k, chunk_size, query_chunk, select=None):
    return knn_core(queries, keys, k, chunk_size=chunk_size, query_chunk=query_chunk, select=select)


@jax.jit
def _finite_flag(queries, keys):
    # Element-wise: a sum of squares would overflow for large finite values, in
    # float16 already at ordinary feature sizes.
    return jnp.all(jnp.isfinite(queries)) & jnp.all(jnp.isfinite(keys))


def knn(queries, keys, k: int, *, chunk_size: int | None = None, query_chunk: int | None = None,
        check_finite: bool = True):
    """Exact cosine k-nearest neighbours of each query among the keys.

    ``sim(q, x) = q . x / (||q|| ||x||)``; zero vectors have similarity 0 to
    everything. The bank is processed in chunks of ``chunk_size`` rows and the
    queries in blocks of ``query_chunk`` rows with a running top-k, so memory is
    bounded by one ``[query_chunk, chunk_size]`` tile whatever ``M`` is (a 1M-key
    bank with 16k queries would need 61 GB as one dense matrix). The result is
    the exact float32 top-k; ties between equal similarities are broken
    arbitrarily.

    Args:
        queries: ``[Q, C]`` float array.
        keys: ``[M, C]`` float array, ``M >= k``.
        k: number of neighbours (static).
        chunk_size: bank rows per tile (static); default from the sizes and the
            backend, see :func:`default_chunks`.
        query_chunk: query rows per tile (static); default likewise.
        check_finite: check both inputs for NaN and inf (the default). The check
            reads both inputs once more and one flag back to the host (a small
            program of its own, copied while the search runs; what it costs on a
            GPU: docs/performance.md). Pass False to skip it, as ``scipy.linalg``
            allows; non-finite inputs then give unspecified results.

    Returns:
        ``(similarities [Q, k], indices [Q, k] int32)``, similarities in
        descending order per row.

    Raises:
        ValueError: on non-2-D inputs, mismatched channels, an empty bank,
            ``k < 1`` or ``k > M``, a ``check_finite`` that is not a bool, or
            NaN/inf in either input (checked when ``check_finite`` is True and
            the call is not itself being traced).

    Example:
        >>> import jax.numpy as jnp
        >>> sims, idx = knn(jnp.eye(3), jnp.eye(3) * 2.0, 1)
        >>> idx[:, 0].tolist()
        [0, 1, 2]
    """
    queries = queries if hasattr(queries, "ndim") else np.asarray(queries, np.float32)
    keys = keys if hasattr(keys, "ndim") else np.asarray(keys, np.float32)
    check_array("queries", queries, rank=2, dims="[Q, C]", floating=True)
    check_array("keys", keys, rank=2, dims="[M, C]", floating=True)
    if queries.shape[1] != keys.shape[1]:
        raise ValueError(
            f"queries and keys must have the same number of channels, got queries {queries.shape} "
            f"and keys {keys.shape}"
        )
    num_m = keys.shape[0]
    if num_m == 0:
        raise ValueError(f"keys is an empty bank (shape {keys.shape})")
    k = check_int("k", k)
    if k < 1 or k > num_m:
        raise ValueError(f"k must be in [1, M={num_m}] (the bank size), got k={k}")
    num_q = queries.shape[0]
    if num_q == 0:
        return jnp.zeros((0, k), keys.dtype), jnp.zeros((0, k), jnp.int32)
    qc_d, mc_d = default_chunks(num_q, num_m, keys.shape[1])
    mc = check_positive_int("chunk_size", chunk_size) if chunk_size is not None else mc_d
    qc = check_positive_int("query_chunk", query_chunk) if query_chunk is not None else qc_d
    if not isinstance(check_finite, (bool, np.bool_)):
        raise ValueError(f"check_finite must be True or False, got {check_finite!r}")
    finite = None
    if check_finite and is_concrete(queries, keys):
        # The flag is its own small program, dispatched first and copied to the host
        # while the search runs: reading it then does not wait for the search.
        queries, keys = jnp.asarray(queries), jnp.asarray(keys)  # one transfer for both programs
        finite = _finite_flag(queries, keys)
        finite.copy_to_host_async()
    sims, idx = _knn_jit(queries, keys, k=k, chunk_size=min(mc, num_m), query_chunk=min(qc, num_q))
    if finite is not None and not bool(finite):
        raise ValueError("queries or keys contain NaN or inf values")
    return sims, idx


def knn_numpy(queries: np.ndarray, keys: np.ndarray, k: int):
    """Brute-force float64 reference (used by tests and benchmarks)."""
    q = np.asarray(queries, np.float64)
    x = np.asarray(keys, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), _EPS)
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), _EPS)
    s = q @ x.T
    idx = np.argsort(-s, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(s, idx, axis=1), idx

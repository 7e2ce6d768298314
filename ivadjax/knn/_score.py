"""Two-stage k-NN anomaly maps (seed 001, eq. 1) and the PatchCore baseline."""

from __future__ import annotations

import functools
import math
from typing import Optional, Tuple

import jax
import jax.numpy as jnp
from jax import lax

from ivadjax._checks import check_array, check_choice, check_int, check_positive_int
from ivadjax.knn._bank import Bank, flatten_patches
from ivadjax.knn._search import (EXACT, default_chunks, default_select, knn_core, l2_normalize,
                                 tile_top_k)

__all__ = ["score", "box_filter", "MODES"]

MODES = ("two_stage", "patchcore")


def box_filter(maps: jax.Array, size: int) -> jax.Array:
    """Mean over a ``size x size`` window, borders reflected (OpenCV ``cv2.blur``).

    Args:
        maps: ``[..., h, w]``.
        size: static window size; ``size <= 1`` returns the maps unchanged.

    Returns:
        ``[..., h, w]``; the window of an even ``size`` spans ``size // 2`` cells
        before and ``size - 1 - size // 2`` after, as OpenCV's default anchor.
    """
    if size <= 1:
        return maps
    h, w = maps.shape[-2:]
    before, after = size // 2, size - 1 - size // 2
    if before >= h or before >= w or after >= h or after >= w:
        raise ValueError(f"refine={size} is too large for a {h}x{w} map")
    lead = [(0, 0)] * (maps.ndim - 2)
    # mode="reflect" mirrors without repeating the edge cell: OpenCV's BORDER_REFLECT_101.
    x = jnp.pad(maps, lead + [(before, after), (before, after)], mode="reflect")
    win = (1,) * (maps.ndim - 2) + (size, size)
    s = lax.reduce_window(x, 0.0, lax.add, win, (1,) * maps.ndim, "VALID")
    return s / float(size * size)


def _two_stage_single(bank_patches, bank_globals, q, g, *, k: int, top_images: int,
                      select: Optional[str] = None):
    """Patch scores of one query image, eq. 1 over the patches of its nearest images.

    Args:
        bank_patches: ``[N, P, C]`` unit-norm.
        bank_globals: ``[N, G]`` unit-norm.
        q: ``[Pq, C]`` query patches.
        g: ``[G]`` query global descriptor.
        select: static top-k selection of both stages (``SELECT_METHODS`` of
            ``ivadjax/knn/_search.py``); default ``default_select()``.

    Returns:
        ``[Pq]`` scores ``s_i = 1 - mean_{j in N_k(i)} cos(f_i, f_j)``.
    """
    select = default_select() if select is None else select
    s = _candidate_similarities(bank_patches, _nearest_images(bank_globals, g, top_images, select), q)
    sims, _ = tile_top_k(s, k, select=select)
    return 1.0 - jnp.mean(sims, axis=-1)


def _nearest_images(bank_globals, g, top_images: int, select: Optional[str] = None):
    """Stage 1: ``[T]`` indices of the bank images whose unit-norm ``[N, G]`` global
    descriptors are most cosine-similar to the query's ``g [G]``.

    The top-T goes through the block maxima of ``tile_top_k`` (exact, as in stage 2):
    a plain ``lax.top_k`` over all N similarities was the slow part of stage 1 at large
    banks (``benchmarks/knn.py --breakdown``; docs/performance.md)."""
    select = default_select() if select is None else select
    gs = jnp.dot(bank_globals, l2_normalize(g), precision=EXACT)  # [N]
    return tile_top_k(gs[None, :], top_images, select=select)[1][0]


def _candidate_similarities(bank_patches, img, q):
    """Stage 2's ``[Pq, T * P]`` cosine similarities of the query patches ``q [Pq, C]``
    to the patches of the bank images ``img [T]`` (gathered, not the whole bank)."""
    cand = bank_patches[img].reshape(-1, bank_patches.shape[-1])  # [T * P, C]
    return jnp.dot(l2_normalize(q), cand.T, precision=EXACT)


def _finish(patch_scores, grid, refine, image_size):
    b = patch_scores.shape[0]
    maps = patch_scores.reshape(b, *grid)
    maps = box_filter(maps, refine)
    image_scores = jnp.max(maps.reshape(b, -1), axis=1)
    if image_size is not None:
        maps = jax.image.resize(maps, (b, *image_size), method="bilinear")
    return maps, image_scores


@functools.partial(
    jax.jit,
    static_argnames=("k", "top_images", "refine", "grid", "mode", "image_size", "batch_size"),
)
def _score_jit(bank, patches, global_features, *, k, top_images, refine, grid, mode, image_size, batch_size):
    b, p, c = patches.shape
    if mode == "two_stage":
        single = functools.partial(_two_stage_single, k=k, top_images=top_images)
        batched = jax.vmap(single, in_axes=(None, None, 0, 0))  # vmap once, at the edge
        if batch_size >= b:
            ps = batched(bank.patches, bank.global_features, patches, global_features)
        else:
            nb = -(-b // batch_size)
            pad = nb * batch_size - b
            qp = jnp.pad(patches, ((0, pad), (0, 0), (0, 0)))
            gp = jnp.pad(global_features, ((0, pad), (0, 0)))
            ps = lax.map(
                lambda xs: batched(bank.patches, bank.global_features, *xs),
                (qp.reshape(nb, batch_size, p, c), gp.reshape(nb, batch_size, -1)),
            ).reshape(nb * batch_size, p)[:b]
    else:  # patchcore: every query patch against the whole (coreset) bank
        keys = bank.patchcore_keys()
        flat = l2_normalize(patches.reshape(b * p, c))
        qc, mc = default_chunks(b * p, keys.shape[0], c)
        sims, _ = knn_core(flat, keys, k, chunk_size=mc, query_chunk=qc, normalized=True)
        ps = (1.0 - jnp.mean(sims, axis=-1)).reshape(b, p)
    return _finish(ps, grid, refine, image_size)


def _infer_grid(p: int, grid, bank_grid) -> Tuple[int, int]:
    if grid is not None:
        return grid
    if bank_grid is not None and bank_grid[0] * bank_grid[1] == p:
        return bank_grid
    side = math.isqrt(p)
    if side * side != p:
        raise ValueError(f"cannot infer a square grid for P={p} patches; pass grid=(h, w)")
    return (side, side)


def check_score_args(bank: Bank, patches, global_features, *, k, top_images, refine, grid, mode):
    """Validates :func:`score`'s arguments; returns (patches [B, P, C], grid, k, top_images)."""
    if not isinstance(bank, Bank):
        raise ValueError(f"bank must be an ivadjax.knn.Bank (from build_bank), got {type(bank).__name__}")
    check_choice("mode", mode, MODES)
    flat, grid = flatten_patches("patches", patches, grid)
    b, p, c = flat.shape
    grid = _infer_grid(p, grid, bank.grid)
    if c != bank.channels:
        raise ValueError(f"patches have C={c} channels but the bank has C={bank.channels} (shape {patches.shape})")
    check_array("global_features", global_features, rank=2, dims=f"[B={b}, G]")
    if global_features.shape[0] != b:
        raise ValueError(f"global_features must be [B={b}, G], got shape {global_features.shape}")
    gdim = bank.global_features.shape[1]
    if global_features.shape[1] != gdim:
        raise ValueError(
            f"global_features have G={global_features.shape[1]} channels but the bank has G={gdim}"
        )
    k = check_int("k", k)
    refine = check_int("refine", refine, minimum=0)
    if mode == "two_stage":
        n = bank.num_images
        top_images = check_int("top_images", top_images)
        if not 1 <= top_images <= n:
            raise ValueError(f"top_images must be in [1, N={n}] (bank images), got {top_images}")
        avail = top_images * bank.patches_per_image
        if not 1 <= k <= avail:
            raise ValueError(
                f"k must be in [1, top_images * P = {avail}] (patches of the selected images), got k={k}"
            )
    else:
        top_images = 0
        m = bank.patchcore_keys().shape[0]
        if not 1 <= k <= m:
            raise ValueError(f"k must be in [1, M={m}] (the bank size), got k={k}")
    return flat, grid, k, top_images


def score(
    bank: Bank,
    patches,
    global_features,
    *,
    k: int = 10,
    top_images: int = 10,
    refine: int = 3,
    grid: Optional[Tuple[int, int]] = None,
    mode: str = "two_stage",
    image_size: Optional[Tuple[int, int]] = None,
    batch_size: Optional[int] = None,
):
    """Anomaly maps and image scores of query images against a memory bank.

    Two-stage mode (seed 001, section 3.3): stage 1 picks the ``top_images`` bank
    images whose global descriptors are most cosine-similar to the query's;
    stage 2 scores every query patch ``f_i`` against the ``T * P`` patches of
    those images only (gathered, so the cost is ``T * P`` per query patch, not
    the whole bank), eq. 1:

        s_i = 1 - (1/k) sum_{j in N_k(i)} cos(f_i, f_j).

    The ``[h, w]`` map of ``s_i`` is smoothed by a ``refine x refine`` box filter
    (map refinement, 0 or 1 = off), the image score is the map's maximum, and the
    maps are upsampled bilinearly to ``image_size`` if given.

    PatchCore mode (``mode="patchcore"``, the baseline): no global stage; every
    query patch is scored by the same eq. 1 over the whole bank, or over its
    coreset if ``build_bank`` made one (chunked exact search, bounded memory).

    Args:
        bank: from :func:`build_bank`.
        patches: ``[B, P, C]`` or ``[B, h, w, C]`` query patch features.
        global_features: ``[B, G]`` query global descriptors.
        k: neighbours per patch.
        top_images: bank images kept by stage 1 (two-stage mode).
        refine: box-filter size for map refinement; 0 = off.
        grid: ``(h, w)`` with ``h * w = P``; inferred from 4-D patches, the bank,
            or a square ``P``.
        mode: ``"two_stage"`` or ``"patchcore"``.
        image_size: ``(H, W)`` to upsample the maps to, or ``None``.
        batch_size: query images per vectorised step in two-stage mode (memory:
            ``batch_size * T * P * C`` floats); default keeps it near 256 MB.

    Returns:
        ``(maps [B, h, w] or [B, H, W], image_scores [B])``.

    Raises:
        ValueError: mismatched channels or grid, ``k`` larger than the searched
            bank, ``top_images`` larger than the bank, NaN/inf features (checked
            when not traced), unknown ``mode``.
    """
    flat, grid, k, top_images = check_score_args(
        bank, patches, global_features, k=k, top_images=top_images, refine=refine, grid=grid, mode=mode
    )
    check_array("patches", flat, floating=True, finite=True)
    check_array("global_features", global_features, floating=True, finite=True)
    b = flat.shape[0]
    if batch_size is not None:
        batch_size = check_positive_int("batch_size", batch_size)
    if batch_size is None:
        per_image = max(1, top_images) * bank.patches_per_image * bank.channels * 4
        batch_size = max(1, min(b, (256 * 2**20) // per_image))
    if image_size is not None:
        image_size = (int(image_size[0]), int(image_size[1]))
    return _score_jit(
        bank,
        jnp.asarray(flat, jnp.float32),
        jnp.asarray(global_features, jnp.float32),
        k=k,
        top_images=top_images,
        refine=int(refine),
        grid=tuple(grid),
        mode=mode,
        image_size=image_size,
        batch_size=int(max(1, batch_size)),
    )

"""Patch memory bank of normal images (seed 001, section 3.2)."""

from __future__ import annotations

import math
from typing import Optional, Tuple

import flax.struct
import jax
import jax.numpy as jnp

from ivadjax.knn._coreset import greedy_coreset
from ivadjax._checks import check_array, check_key, check_positive_int, check_range
from ivadjax.knn._search import l2_normalize

__all__ = ["Bank", "build_bank", "flatten_patches"]


@flax.struct.dataclass
class Bank:
    """Memory bank of normal images.

    Attributes:
        patches: ``[N, P, C]`` unit-norm patch features, image by image.
        global_features: ``[N, G]`` unit-norm global descriptors, one per image.
        coreset_patches: ``[Mc, C]`` unit-norm coreset patches (PatchCore), or
            ``None`` when no coreset was built.
        coreset_index: ``[Mc]`` int32 flat index into ``patches.reshape(N * P, C)``,
            or ``None``.
        grid: static ``(h, w)`` patch grid of the bank images, or ``None`` if the
            patches were given flat.
    """

    patches: jax.Array  # [N, P, C]
    global_features: jax.Array  # [N, G]
    coreset_patches: Optional[jax.Array] = None  # [Mc, C]
    coreset_index: Optional[jax.Array] = None  # [Mc]
    grid: Optional[Tuple[int, int]] = flax.struct.field(pytree_node=False, default=None)

    @property
    def num_images(self) -> int:
        return int(self.patches.shape[0])

    @property
    def patches_per_image(self) -> int:
        return int(self.patches.shape[1])

    @property
    def channels(self) -> int:
        return int(self.patches.shape[2])

    def patchcore_keys(self) -> jax.Array:
        """``[M, C]`` the bank searched in PatchCore mode: the coreset, else every patch."""
        if self.coreset_patches is not None:
            return self.coreset_patches
        return self.patches.reshape(-1, self.channels)


def flatten_patches(name: str, patches, grid=None):
    """``[B, h, w, C]`` or ``[B, P, C]`` -> (``[B, P, C]``, grid or None), checked."""
    ndim = getattr(patches, "ndim", None)
    if ndim == 4:
        b, h, w, c = patches.shape
        if grid is not None and tuple(grid) != (h, w):
            raise ValueError(f"grid={tuple(grid)} does not match {name} of shape {patches.shape}")
        return patches.reshape(b, h * w, c), (int(h), int(w))
    if ndim == 3:
        if grid is not None:
            grid = (int(grid[0]), int(grid[1]))
            if grid[0] * grid[1] != patches.shape[1]:
                raise ValueError(
                    f"grid={grid} has {grid[0] * grid[1]} cells but {name} has P={patches.shape[1]} "
                    f"patches (shape {patches.shape})"
                )
        return patches, grid
    raise ValueError(f"{name} must be [B, P, C] or [B, h, w, C], got shape {getattr(patches, 'shape', None)}")


def build_bank(
    patches,
    global_features,
    *,
    coreset_ratio: float | None = None,
    key: jax.Array | None = None,
    projection_dim: int | None = 128,
) -> Bank:
    """Memory bank from the features of ``N`` normal images.

    Patch and global features are L2-normalised and stored image by image, so the
    two-stage search (:func:`ivadjax.knn.score`) can gather the patches of the
    images picked by the global stage. With ``coreset_ratio``, a greedy k-center
    coreset of ``ceil(ratio * N * P)`` patches is also kept for PatchCore mode.

    Args:
        patches: ``[N, P, C]`` or ``[N, h, w, C]`` patch features.
        global_features: ``[N, G]`` one global descriptor per image.
        coreset_ratio: fraction of patches kept in the coreset, in ``(0, 1]``;
            ``None`` for no coreset.
        key: PRNG key, required with ``coreset_ratio`` (projection, first point).
        projection_dim: random projection dimension for the coreset distances.

    Returns:
        A :class:`Bank`.

    Raises:
        ValueError: empty bank, mismatched image counts, bad shapes, NaN/inf
            features, a ratio outside ``(0, 1]`` or a missing ``key``.
    """
    flat, grid = flatten_patches("patches", patches)
    n, p, c = flat.shape
    if n == 0 or p == 0 or c == 0:
        raise ValueError(f"patches is an empty bank (shape {patches.shape})")
    check_array("global_features", global_features, rank=2, dims=f"[N={n}, G]")
    if global_features.shape[0] != n:
        raise ValueError(f"global_features must be [N={n}, G], got shape {global_features.shape}")
    if global_features.shape[1] == 0:
        raise ValueError("global_features has G=0 channels")
    check_array("patches", flat, floating=True, finite=True)
    check_array("global_features", global_features, floating=True, finite=True)
    if projection_dim is not None:
        projection_dim = check_positive_int("projection_dim", projection_dim)
    flat = l2_normalize(jnp.asarray(flat, jnp.float32))
    glob = l2_normalize(jnp.asarray(global_features, jnp.float32))
    core_p = core_i = None
    if coreset_ratio is not None:
        ratio = check_range("coreset_ratio", coreset_ratio, low=0.0, high=1.0, low_open=True)
        if key is None:
            raise ValueError("build_bank needs key= when coreset_ratio is given")
        check_key("key", key)
        num = max(1, math.ceil(ratio * n * p))
        allp = flat.reshape(n * p, c)
        core_i = greedy_coreset(allp, num, key=key, projection_dim=projection_dim)
        core_p = allp[core_i]
    return Bank(patches=flat, global_features=glob, coreset_patches=core_p, coreset_index=core_i, grid=grid)

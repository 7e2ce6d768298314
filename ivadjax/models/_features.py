"""Turning backbone activations into patch and global descriptors (seed 001, §3.1).

CNNs (MobileNetV2, EfficientNet-Lite0, ResNets): every stage map is projected
to ``dim`` channels by a fixed random matrix, L2-normalised per position,
bilinearly resized to the patch grid, and the stages are concatenated.
ViTs (DINOv2): the final-norm patch tokens are the patches; the global
descriptor is the L2-normalised concatenation of their mean, their max and the
token that deviates most from the mean.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import check_array

__all__ = [
    "IMAGENET_MEAN", "IMAGENET_STD", "l2_normalize", "make_projections",
    "preprocess", "multi_stage_patches", "token_global", "check_images",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def l2_normalize(x: jax.Array, axis: int = -1, eps: float = 1e-12) -> jax.Array:
    """``x / max(||x||, eps)`` along ``axis``; zero vectors stay zero."""
    sq = jnp.sum(jnp.square(x), axis=axis, keepdims=True)
    return x * jax.lax.rsqrt(jnp.maximum(sq, eps * eps))


def make_projections(channels: Sequence[int], dim: int = 128, seed: int = 0) -> Tuple[np.ndarray, ...]:
    """Fixed random projections ``[C_i, dim]``, one per stage.

    Drawn with numpy's PCG64 generator and orthonormalised by QR in float64, so
    the matrices are bit-identical on every machine and jax version (a memory
    bank built on one machine stays valid for queries on another). When
    ``C_i <= dim`` the rows are orthonormal, so the projection preserves inner
    products exactly; otherwise the columns are orthonormal (a random subspace).

    Args:
        channels: input channels per stage.
        dim: output channels per stage.
        seed: the fixed seed; change it only together with every stored bank.

    Returns:
        Tuple of float32 arrays ``[C_i, dim]``.
    """
    rng = np.random.Generator(np.random.PCG64(seed))
    out = []
    for c in channels:
        a = rng.standard_normal((max(c, dim), min(c, dim)))
        q, r = np.linalg.qr(a)
        q = q * np.sign(np.diag(r))[None, :]  # unique QR: positive diagonal of R
        out.append((q.T if c < dim else q).astype(np.float32))
    return tuple(out)


def check_images(images, arg: str = "images_uint8") -> np.ndarray | jax.Array:
    """Validate ``[B, H, W, 3]`` uint8 images; ``ValueError`` naming ``arg`` otherwise."""
    if not hasattr(images, "shape") or not hasattr(images, "dtype"):
        images = np.asarray(images)
    check_array(arg, images)
    if images.ndim != 4:
        raise ValueError(f"{arg} must have shape [B, H, W, 3], got shape {tuple(images.shape)}")
    if images.shape[-1] != 3:
        raise ValueError(f"{arg} must have 3 (RGB) channels last, got shape {tuple(images.shape)}")
    if images.dtype != np.uint8:
        raise ValueError(f"{arg} must be uint8, got dtype {images.dtype}")
    if images.shape[0] == 0 or images.shape[1] == 0 or images.shape[2] == 0:
        raise ValueError(f"{arg} must be non-empty, got shape {tuple(images.shape)}")
    return images


def preprocess(images_uint8: jax.Array, size: int, mean: Sequence[float], std: Sequence[float]) -> jax.Array:
    """uint8 ``[B, H, W, 3]`` -> float32 ``[B, size, size, 3]``: resize, then normalise.

    The resize is bilinear with antialiasing when shrinking (``jax.image.resize``),
    applied to the whole image (no crop), as the seed resizes every frame to 224x224.
    """
    x = images_uint8.astype(jnp.float32) / 255.0
    b, h, w, _ = x.shape
    if (h, w) != (size, size):
        x = jax.image.resize(x, (b, size, size, 3), "bilinear")
    return (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


def multi_stage_patches(stages: Sequence[jax.Array], projections: Sequence[jax.Array],
                        grid: Tuple[int, int]) -> jax.Array:
    """Project, normalise, resize and concatenate stage maps.

    Args:
        stages: maps ``[B, h_i, w_i, C_i]``.
        projections: matrices ``[C_i, D]``.
        grid: output patch grid ``(h, w)``.

    Returns:
        ``[B, h, w, len(stages) * D]``, unit L2 norm per patch. Each stage is
        re-normalised after resizing (interpolation shrinks norms) and the
        concatenation is divided by ``sqrt(#stages)``, so every stage weighs the
        same in a cosine similarity and a patch's norm is exactly 1.
    """
    if len(stages) != len(projections):
        raise ValueError(f"{len(stages)} stages but {len(projections)} projections")
    outs = []
    for f, p in zip(stages, projections):
        if f.shape[-1] != p.shape[0]:
            raise ValueError(f"stage with {f.shape[-1]} channels but projection of shape {p.shape}")
        z = l2_normalize(f @ p)
        if z.shape[1:3] != tuple(grid):
            z = jax.image.resize(z, (z.shape[0], *grid, z.shape[-1]), "bilinear")
            z = l2_normalize(z)
        outs.append(z)
    return jnp.concatenate(outs, axis=-1) / np.sqrt(len(outs)).astype(np.float32)


def token_global(tokens: jax.Array) -> jax.Array:
    """DINOv2 global descriptor: ``normalize([mean, max, most-deviating token])``.

    Args:
        tokens: ``[B, P, C]`` final-norm patch tokens.

    Returns:
        ``[B, 3C]`` unit-norm descriptors. The most-deviating token is the one
        with the largest Euclidean distance to the mean token.
    """
    mean = tokens.mean(axis=1)  # [B, C]
    mx = tokens.max(axis=1)  # [B, C]
    dev = jnp.sum(jnp.square(tokens - mean[:, None, :]), axis=-1)  # [B, P]
    far = jnp.take_along_axis(tokens, jnp.argmax(dev, axis=1)[:, None, None], axis=1)[:, 0]
    return l2_normalize(jnp.concatenate([mean, mx, far], axis=-1))

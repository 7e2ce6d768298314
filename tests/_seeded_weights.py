"""Seeded, order-independent weights and images for the backbone reference fixtures.

This module is the one place that draws them. ``tools/make_backbone_fixtures.py``
imports it (in an environment with torch) to fill the reference models, and
``tests/test_backbone_reference.py`` imports it (without torch) to rebuild the very
same state dict from a fixture's key list and shapes. It needs numpy only.

Every tensor comes from its own generator, seeded by ``(seed, crc32(name))``, so a
tensor depends on its name, its shape and the seed, never on the order or the
number of the other keys.

How a tensor is drawn follows from its name and shape alone. ``leaf`` is the part
of the name after the last dot; fan-in is ``prod(shape[1:])`` (torch layout:
``[out, in, kh, kw]`` for a convolution, ``[out, in]`` for a linear layer).

===========================  ===============================  ============================
name                         shape                            values
===========================  ===============================  ============================
``*num_batches_tracked``     any (``()`` in torch)            int64 zeros, as a freshly
                                                              built torch model has them
``*.running_mean``           any                              N(0, 0.1^2)
``*.running_var``            any                              U(0.5, 1.5)
``*.weight``                 rank 1 (BatchNorm, LayerNorm)    U(0.5, 1.5)
``*.weight``                 rank >= 2 (conv, linear)         N(0, 1 / fan_in)
``*.bias``                   any                              N(0, 0.05^2)
``*.gamma`` (layer scale)    any                              U(0.1, 0.3)
``mask_token``               any                              zeros (torch's init; unused
                                                              at inference)
``cls_token``, ``pos_embed``,
``register_tokens``          any                              N(0, 0.1^2)
anything else                                                 ``ValueError``
===========================  ===============================  ============================

The scales keep activations O(1) through deep networks (batch norm in inference
mode does not renormalise, so the weights must not blow up the signal). Two choices
differ from the references' own initialisation on purpose: layer-scale gammas are
0.1-0.3 instead of DINOv2's 1e-5, and position/class tokens have std 0.1 instead of
0.02; with the reference values every block's and every position's contribution
would sit below float32 comparison tolerances and a wrong block or a wrong
position-embedding resampling could not be seen.

Example:
    >>> sd = seeded_state_dict({"fc.weight": (4, 3), "fc.bias": (4,)}, seed=0)
    >>> sd["fc.weight"].dtype, sd["fc.weight"].shape
    (dtype('float32'), (4, 3))
"""

from __future__ import annotations

import zlib
from typing import Dict, Mapping, Sequence, Tuple

import numpy as np

__all__ = ["seeded_state_dict", "seeded_tensor", "seeded_images", "tensor_kind"]

_TOKENS = ("cls_token", "pos_embed", "register_tokens")


def _generator(seed: int, name: str) -> np.random.Generator:
    """A generator that depends on ``seed`` and ``name`` only (crc32 is stable across runs)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        [int(seed), zlib.crc32(name.encode("utf-8"))])))


def _check_shape(name: str, shape) -> Tuple[int, ...]:
    try:
        out = tuple(int(s) for s in shape)
    except TypeError:
        raise ValueError(f"shapes[{name!r}] must be a sequence of ints, got {shape!r}") from None
    if any(s < 0 for s in out):
        raise ValueError(f"shapes[{name!r}] must be non-negative, got {out}")
    return out


def tensor_kind(name: str, shape: Sequence[int]) -> str:
    """Which rule of the module table draws tensor ``name`` of ``shape``.

    Args:
        name: state-dict key, e.g. ``"layer1.0.bn1.running_var"``.
        shape: its torch shape.

    Returns:
        One of ``"count"``, ``"running_mean"``, ``"running_var"``, ``"norm_weight"``,
        ``"weight"``, ``"bias"``, ``"layer_scale"``, ``"zeros"``, ``"token"``.

    Raises:
        ValueError: ``name`` matches no rule, or is not a non-empty string.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    leaf = name.rsplit(".", 1)[-1]
    if leaf == "num_batches_tracked":
        return "count"
    if leaf in ("running_mean", "running_var", "bias"):
        return leaf
    if leaf == "weight":
        return "norm_weight" if len(shape) == 1 else "weight"
    if leaf == "gamma":
        return "layer_scale"
    if leaf == "mask_token":
        return "zeros"
    if leaf in _TOKENS:
        return "token"
    raise ValueError(f"name {name!r} matches no seeded-weight rule (see tests/_seeded_weights.py)")


def seeded_tensor(name: str, shape: Sequence[int], seed: int) -> np.ndarray:
    """Draw one tensor by the rules of the module table.

    Args:
        name: state-dict key.
        shape: torch shape of the tensor.
        seed: the fixture's seed.

    Returns:
        float32 array of ``shape`` (int64 for ``num_batches_tracked``).

    Raises:
        ValueError: unknown ``name`` or a bad ``shape``.
    """
    shape = _check_shape(name, shape)
    kind = tensor_kind(name, shape)
    if kind == "count":
        return np.zeros(shape, np.int64)
    if kind == "zeros":
        return np.zeros(shape, np.float32)
    rng = _generator(seed, name)
    if kind == "running_var" or kind == "norm_weight":
        v = rng.uniform(0.5, 1.5, shape)
    elif kind == "running_mean" or kind == "token":
        v = 0.1 * rng.standard_normal(shape)
    elif kind == "bias":
        v = 0.05 * rng.standard_normal(shape)
    elif kind == "layer_scale":
        v = rng.uniform(0.1, 0.3, shape)
    else:  # conv / linear weight, torch layout [out, in, ...]
        fan_in = int(np.prod(shape[1:]))
        if fan_in <= 0:
            raise ValueError(f"shapes[{name!r}] = {shape} has no inputs (fan-in 0)")
        v = rng.standard_normal(shape) / np.sqrt(fan_in)
    return v.astype(np.float32)


def seeded_state_dict(shapes: Mapping[str, Sequence[int]], seed: int) -> Dict[str, np.ndarray]:
    """A full state dict drawn from ``seed`` by name and shape.

    Args:
        shapes: ``{state-dict key: torch shape}``.
        seed: integer seed; the same ``(seed, name, shape)`` always gives the same tensor.

    Returns:
        ``{key: array}`` with the keys of ``shapes`` (float32, int64 for counters).

    Raises:
        ValueError: ``shapes`` is not a mapping, ``seed`` is not an int, or a key
            matches no rule.
    """
    if not isinstance(shapes, Mapping):
        raise ValueError(f"shapes must be a mapping of name -> shape, got {type(shapes).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    return {k: seeded_tensor(k, s, int(seed)) for k, s in shapes.items()}


def seeded_images(seed: int, batch: int, size: int) -> np.ndarray:
    """Deterministic uint8 RGB images ``[batch, size, size, 3]`` (NHWC).

    Smooth random blobs plus pixel noise, so that the images have both low- and
    high-frequency content (pure noise would make every patch look alike).

    Raises:
        ValueError: ``batch`` or ``size`` not a positive int.
    """
    for arg, v in (("batch", batch), ("size", size)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{arg} must be a positive int, got {v!r}")
    rng = _generator(seed, "images")
    coarse = rng.uniform(0.0, 1.0, (batch, 4, 4, 3))
    # Bilinear upsampling of the coarse grid, written out so that it is numpy-only.
    t = (np.arange(size) + 0.5) / size * 3.0
    i0 = np.clip(np.floor(t).astype(int), 0, 2)
    f = t - i0  # [size]
    fy, fx = f[None, :, None, None], f[None, None, :, None]
    rows = coarse[:, i0] * (1 - fy) + coarse[:, i0 + 1] * fy  # [B, size, 4, 3]
    img = rows[:, :, i0] * (1 - fx) + rows[:, :, i0 + 1] * fx  # [B, size, size, 3]
    img = img + 0.15 * rng.standard_normal(img.shape)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)

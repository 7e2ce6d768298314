"""Flax layers whose parameter names and semantics follow ``torch.nn``.

Each layer names its parameters as torch does (``weight``, ``bias``,
``running_mean``, ``running_var``), and the backbones name their sub-modules
with torch's dotted prefixes (``features.3.conv.0.0``), so that the flattened
flax path of every leaf *is* its torch state-dict key. Only the layout differs:
convolution kernels are stored HWIO (torch: OIHW) and linear weights
``[in, out]`` (torch: ``[out, in]``); :func:`torch_to_flax` converts.

Images are NHWC throughout. Batch norm is in inference mode (running
statistics), the only mode a frozen feature extractor needs.
"""

from __future__ import annotations

from typing import Tuple, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Conv2d", "BatchNorm2d", "Linear", "LayerNorm", "conv_bn", "conv2d",
    "torch_to_flax", "flax_to_torch", "flatten_names", "unflatten_names",
    "conv_bn_pairs", "fold_batch_norm",
]

Padding = Union[int, str]


class Conv2d(nn.Module):
    """2-D convolution with torch's padding and grouping.

    Attributes:
        features: output channels O.
        kernel_size: square kernel size k.
        stride: stride.
        padding: symmetric zero padding per side (torch semantics), or ``"SAME"``
            for TensorFlow's asymmetric same padding (EfficientNet-Lite weights
            were trained with it).
        groups: ``feature_group_count``; equal to the input channels for a
            depthwise convolution.
        use_bias: whether a ``bias`` parameter exists.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: Padding = 0
    groups: int = 1
    use_bias: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: ``[B, H, W, I]`` -> ``[B, H', W', O]``."""
        in_features = x.shape[-1]
        if in_features % self.groups:
            raise ValueError(f"input channels {in_features} not divisible by groups={self.groups}")
        k = self.kernel_size
        # He initialisation over fan-out, as torchvision initialises its CNNs.
        init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
        w = self.param("weight", init, (k, k, in_features // self.groups, self.features))  # HWIO
        y = conv2d(x, w.astype(x.dtype), self.stride, self.padding, self.groups)
        # A batch norm folded into this convolution (``fold_batch_norm``) leaves a bias
        # in the parameters even where the architecture has none.
        if self.use_bias or (not self.is_initializing() and self.has_variable("params", "bias")):
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(x.dtype)
        return y


def _pad_pairs(padding: Padding, size: Tuple[int, int], k: int, stride: int):
    """Per-side padding ``((top, bottom), (left, right))``; "SAME" as TensorFlow pads."""
    if isinstance(padding, str):
        if padding.upper() != "SAME":
            raise ValueError(f"padding must be an int or 'SAME', got {padding!r}")
        pairs = []
        for n in size:
            out = -(-n // stride)
            total = max((out - 1) * stride + k - n, 0)
            pairs.append((total // 2, total - total // 2))
        return tuple(pairs)
    return ((padding, padding), (padding, padding))


def _taps(xp: jax.Array, i: int, j: int, h_out: int, w_out: int, stride: int) -> jax.Array:
    """The input pixels that kernel tap ``(i, j)`` sees, ``[B, h_out, w_out, C]``."""
    return jax.lax.slice(
        xp, (0, i, j, 0),
        (xp.shape[0], i + (h_out - 1) * stride + 1, j + (w_out - 1) * stride + 1, xp.shape[3]),
        (1, stride, stride, 1),
    )


def conv2d(x: jax.Array, w: jax.Array, stride: int, padding: Padding, groups: int) -> jax.Array:
    """NHWC convolution with an HWIO kernel, dispatched to the fastest XLA form.

    Depthwise convolutions are written as ``k*k`` shifted multiply-adds, which
    XLA fuses into one memory-bound loop; XLA:CPU's grouped convolution is 10-25x
    slower at MobileNet sizes (measured on a 2-core CPU). Pointwise (1x1, stride 1)
    convolutions are plain matrix products.
    """
    k = w.shape[0]
    pad = _pad_pairs(padding, x.shape[1:3], k, stride)
    c_in = x.shape[-1]
    if groups == c_in and w.shape[2] == 1 and w.shape[3] == c_in and groups > 1:
        xp = jnp.pad(x, ((0, 0), pad[0], pad[1], (0, 0)))
        h_out = (xp.shape[1] - k) // stride + 1
        w_out = (xp.shape[2] - k) // stride + 1
        acc = None
        for i in range(k):
            for j in range(k):
                tap = _taps(xp, i, j, h_out, w_out, stride) * w[i, j, 0]
                acc = tap if acc is None else acc + tap
        return acc
    if k == 1 and stride == 1 and groups == 1 and pad == ((0, 0), (0, 0)):
        return x @ w[0, 0]
    h_in, w_in = x.shape[1:3]
    if (groups == 1 and k > 1 and stride == k and pad == ((0, 0), (0, 0))
            and h_in % k == 0 and w_in % k == 0):
        # Non-overlapping patches (ViT patch embedding): a reshape and one GEMM.
        b = x.shape[0]
        patches = x.reshape(b, h_in // k, k, w_in // k, k, c_in).transpose(0, 1, 3, 2, 4, 5)
        return patches.reshape(b, h_in // k, w_in // k, k * k * c_in) @ w.reshape(k * k * c_in, -1)
    if groups == 1 and k > 1 and jax.default_backend() == "cpu":
        xp = jnp.pad(x, ((0, 0), pad[0], pad[1], (0, 0)))
        h_out = (xp.shape[1] - k) // stride + 1
        w_out = (xp.shape[2] - k) // stride + 1
        if h_out * w_out <= 256:
            # im2col + one GEMM: XLA:CPU's convolution is up to 30x slower on small
            # maps with many channels (a 3x3, 1024-channel conv on a 2x2 map: 357 ms
            # vs 12 ms measured); on larger maps the convolution wins.
            cols = [_taps(xp, i, j, h_out, w_out, stride) for i in range(k) for j in range(k)]
            return jnp.concatenate(cols, axis=-1) @ w.reshape(k * k * c_in, w.shape[-1])
    return jax.lax.conv_general_dilated(
        x, w, (stride, stride), pad,
        dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=groups,
    )


class BatchNorm2d(nn.Module):
    """Batch norm in inference mode: ``(x - running_mean) / sqrt(running_var + eps) * weight + bias``.

    Attributes:
        eps: variance epsilon (torchvision 1e-5; TF-trained EfficientNet 1e-3).
    """

    eps: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: ``[..., C]`` -> same shape."""
        if not self.is_initializing() and not self.has_variable("params", "running_var"):
            return x  # folded into the preceding convolution (``fold_batch_norm``)
        c = x.shape[-1]
        weight = self.param("weight", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        mean = self.param("running_mean", nn.initializers.zeros, (c,))
        var = self.param("running_var", nn.initializers.ones, (c,))
        scale = weight * jax.lax.rsqrt(var + self.eps)
        return x * scale.astype(x.dtype) + (bias - mean * scale).astype(x.dtype)


class Linear(nn.Module):
    """Affine map ``x @ weight + bias`` with ``weight`` stored ``[in, out]``."""

    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: ``[..., I]`` -> ``[..., O]``."""
        w = self.param("weight", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        y = x @ w.astype(x.dtype)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,)).astype(x.dtype)
        return y


class LayerNorm(nn.Module):
    """Layer norm over the last axis with torch's parameter names."""

    eps: float = 1e-6

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: ``[..., C]`` -> same shape."""
        c = x.shape[-1]
        weight = self.param("weight", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        # Statistics in float32 even for low-precision activations.
        xf = x.astype(jnp.float32)
        mean = xf.mean(-1, keepdims=True)
        var = jnp.square(xf - mean).mean(-1, keepdims=True)
        y = (xf - mean) * jax.lax.rsqrt(var + self.eps)
        return (y * weight + bias).astype(x.dtype)


def conv_bn(x: jax.Array, prefix: str, features: int, kernel_size: int, *, stride: int = 1,
            groups: int = 1, padding: Padding | None = None, conv: str = "0", bn: str = "1",
            eps: float = 1e-5) -> jax.Array:
    """Convolution (no bias) then batch norm, named ``{prefix}.{conv}`` and ``{prefix}.{bn}``.

    Call inside a compact module. ``padding`` defaults to torch's ``(k - 1) // 2``.
    """
    pad = (kernel_size - 1) // 2 if padding is None else padding
    x = Conv2d(features, kernel_size, stride, pad, groups, name=_join(prefix, conv))(x)
    return BatchNorm2d(eps, name=_join(prefix, bn))(x)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def torch_to_flax(name: str, value: np.ndarray, target_ndim: int) -> np.ndarray:
    """Convert one torch state-dict tensor to the layout of its flax leaf.

    Args:
        name: the torch key, e.g. ``"features.0.0.weight"``.
        value: the torch tensor as numpy.
        target_ndim: rank of the flax leaf.

    Returns:
        Conv kernels OIHW -> HWIO, linear weights ``[out, in]`` -> ``[in, out]``,
        everything else unchanged.
    """
    if name.endswith("weight") and value.ndim == 4 and target_ndim == 4:
        return np.transpose(value, (2, 3, 1, 0))
    if name.endswith("weight") and value.ndim == 2 and target_ndim == 2:
        return value.T
    return value


def flax_to_torch(name: str, value: np.ndarray) -> np.ndarray:
    """Inverse of :func:`torch_to_flax` (used to write torch-layout files)."""
    value = np.asarray(value)
    if name.endswith("weight") and value.ndim == 4:
        return np.ascontiguousarray(np.transpose(value, (3, 2, 0, 1)))
    if name.endswith("weight") and value.ndim == 2:
        return np.ascontiguousarray(value.T)
    return value


def flatten_names(params) -> dict:
    """``{"a.b.weight": leaf}`` for a nested params dict (the torch key of every leaf)."""
    out = {}

    def walk(prefix: Tuple[str, ...], node):
        if isinstance(node, dict) or hasattr(node, "items"):
            for k, v in node.items():
                walk(prefix + (str(k),), v)
        else:
            out[".".join(prefix)] = node

    walk((), params)
    return out


def unflatten_names(flat: dict, like) -> dict:
    """Rebuild the nested structure of ``like`` from ``{"a.b.weight": leaf}``."""

    def walk(prefix: Tuple[str, ...], node):
        if isinstance(node, dict) or hasattr(node, "items"):
            return {k: walk(prefix + (str(k),), v) for k, v in node.items()}
        return flat[".".join(prefix)]

    return walk((), like)


# ----------------------------------------------------------------------------- batch-norm folding


def conv_bn_pairs(module: nn.Module, x_shape: Tuple[int, ...], **call_kwargs):
    """The ``(conv path, batch-norm path, eps)`` of every ``BatchNorm2d`` of ``module``
    that reads exactly the output of a ``Conv2d``.

    Found by tracing ``module.init`` abstractly (nothing runs) with the two layers'
    calls intercepted: a batch norm pairs with the convolution whose output array it
    receives. Paths are tuples of parameter-tree keys (``("features.0.0",)``).

    Args:
        module: a flax module built from :class:`Conv2d` and :class:`BatchNorm2d`.
        x_shape: input shape for the trace, e.g. ``(1, 224, 224, 3)``.
        **call_kwargs: extra keyword arguments of the module's call.

    Returns:
        Tuple of ``(conv_path, bn_path, eps)``.
    """
    pairs, convs = [], []

    def interceptor(next_fun, args, kwargs, context):
        out = next_fun(*args, **kwargs)
        if context.method_name != "__call__":
            return out
        mod = context.module
        if isinstance(mod, Conv2d):
            convs.append((out, tuple(mod.path)))
        elif isinstance(mod, BatchNorm2d) and args:
            for y, path in reversed(convs):
                if y is args[0]:
                    pairs.append((path, tuple(mod.path), float(mod.eps)))
                    break
        return out

    x = jax.ShapeDtypeStruct(tuple(x_shape), jnp.float32)
    with nn.intercept_methods(interceptor):
        jax.eval_shape(lambda k, x: module.init(k, x, **call_kwargs), jax.random.PRNGKey(0), x)
    return tuple(pairs)


def fold_batch_norm(params, pairs):
    """Fold inference-mode batch norms into the convolutions before them.

    ``bn(conv(x, w) + b) = conv(x, w * s) + (b - mean) * s + beta`` with
    ``s = gamma / sqrt(var + eps)`` per output channel, computed in float64 on the
    host and rounded once to the kernel's dtype, so the folded network equals the
    original up to float32 rounding. The batch-norm leaves are dropped: on a folded
    parameter tree :class:`BatchNorm2d` is the identity and :class:`Conv2d` adds its
    ``bias``. This saves one pass over the activations per convolution (on GPUs the
    bias and the activation fuse into the convolution's or GEMM's epilogue).

    Args:
        params: nested network parameters (concrete arrays), conv kernels HWIO
            ``[k, k, I, O]``.
        pairs: ``(conv_path, bn_path, eps)`` from :func:`conv_bn_pairs`.

    Returns:
        A new nested dict of jax arrays (the input is not modified).
    """
    def copy(node):
        return {k: copy(v) for k, v in node.items()} if hasattr(node, "items") else node

    out = copy(params)

    def node(path):
        n = out
        for p in path:
            n = n[p]
        return n

    for conv_path, bn_path, eps in pairs:
        conv, bn = node(conv_path), node(bn_path)
        dtype = np.asarray(conv["weight"]).dtype
        w = np.asarray(conv["weight"], np.float64)  # [k, k, I, O]
        s = np.asarray(bn["weight"], np.float64) / np.sqrt(np.asarray(bn["running_var"], np.float64) + eps)  # [O]
        b = np.asarray(conv["bias"], np.float64) if "bias" in conv else 0.0
        shift = (b - np.asarray(bn["running_mean"], np.float64)) * s + np.asarray(bn["bias"], np.float64)
        conv["weight"] = jnp.asarray((w * s).astype(dtype))
        conv["bias"] = jnp.asarray(shift.astype(dtype))
        parent = node(bn_path[:-1])
        del parent[bn_path[-1]]
    return out

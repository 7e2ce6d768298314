"""The loaded feature extractor (:class:`Backbone`), its compiled functions, and
:func:`get_backbone`.

Example:
    >>> from ivadjax.models import get_backbone
    >>> bb = get_backbone("mobilenet_v2", weights="imagenet")      # doctest: +SKIP
    >>> patches, global_features = bb.extract(frames_uint8)          # doctest: +SKIP
    >>> patches.shape, global_features.shape                          # doctest: +SKIP
    ((B, 14, 14, 512), (B, 1280))
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable, Dict, Optional, Tuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import check_choice, check_file, check_int, check_key, is_concrete

from . import _features as F
from ._layers import conv_bn_pairs, fold_batch_norm
from ._registry import BACKBONES, BackboneSpec, spec_of
from ._weights import bundled_weights_path, load_state_dict, load_torch_weights, random_params

__all__ = ["Backbone", "get_backbone", "COMPUTE_DTYPES"]

COMPUTE_DTYPES = ("float32", "bfloat16")


@flax.struct.dataclass
class Backbone:
    """A frozen feature extractor: parameters plus pure functions.

    Attributes:
        params: ``{"net": network parameters (torch key = dotted path),
            "projection": tuple of [C_i, 128] fixed projections (CNN only)}``.
        spec: the registry entry (static).
        input_size: square input size S (static).
        module_kwargs: keyword arguments the network module was built with (static).
        compute_dtype: ``"float32"`` (default) or ``"bfloat16"`` (opt-in): the dtype of
            the network's activations and weights inside :meth:`extract` and
            :meth:`logits`; descriptors are float32 either way (static).
    """

    params: Any
    spec: BackboneSpec = flax.struct.field(pytree_node=False)
    input_size: int = flax.struct.field(pytree_node=False)
    module_kwargs: Tuple[Tuple[str, Any], ...] = flax.struct.field(pytree_node=False, default=())
    compute_dtype: str = flax.struct.field(pytree_node=False, default="float32")

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def grid(self) -> Tuple[int, int]:
        """Patch grid ``(h, w)`` of :meth:`extract`."""
        g = self.input_size // self.spec.patch_stride
        return (g, g)

    @property
    def patch_dim(self) -> int:
        return self.spec.patch_dim

    @property
    def global_dim(self) -> int:
        return self.spec.global_dim

    @property
    def apply(self) -> Callable[[Any, jax.Array], Tuple[jax.Array, jax.Array]]:
        """Pure ``apply(params, images_f32[B, S, S, 3]) -> (patches[B, h, w, C], global[B, G])``.

        ``images_f32`` are already resized to S and normalised with ``spec.mean``/``spec.std``.
        """
        return _apply_fn(self.spec.name, self.input_size, self.module_kwargs)

    @property
    def apply_logits(self) -> Callable[[Any, jax.Array], jax.Array]:
        """Pure ``apply_logits(params, images_f32[B, S, S, 3]) -> logits[B, 1000]``."""
        if not self.spec.has_head:
            raise ValueError(f"backbone {self.name!r} has no classifier head")
        return _logits_fn(self.spec.name, self.module_kwargs)

    def preprocess(self, images_uint8) -> jax.Array:
        """uint8 ``[B, H, W, 3]`` -> normalised float32 ``[B, S, S, 3]``."""
        images_uint8 = F.check_images(images_uint8)
        return _preprocess_fn(self.spec.name, self.input_size)(jnp.asarray(images_uint8))

    def extract(self, images_uint8) -> Tuple[jax.Array, jax.Array]:
        """Patch and global descriptors of uint8 RGB images.

        Args:
            images_uint8: ``[B, H, W, 3]`` uint8 RGB, any H, W (resized to S inside).

        Returns:
            ``patches``: ``[B, h, w, C]`` float32, unit L2 norm per patch;
            ``global_features``: ``[B, G]`` float32, unit L2 norm.

        Raises:
            ValueError: wrong rank, channel count or dtype.
        """
        images_uint8 = F.check_images(images_uint8)
        fn = _extract_fn(self.spec.name, self.input_size, self.module_kwargs, self.compute_dtype)
        return fn(self.inference_params, jnp.asarray(images_uint8))

    def logits(self, images_uint8) -> jax.Array:
        """ImageNet logits ``[B, 1000]`` of uint8 ``[B, H, W, 3]`` images (CNNs with a head)."""
        images_uint8 = F.check_images(images_uint8)
        if not self.spec.has_head:
            raise ValueError(f"backbone {self.name!r} has no classifier head")
        fn = _logits_extract_fn(self.spec.name, self.input_size, self.module_kwargs, self.compute_dtype)
        return fn(self.inference_params, jnp.asarray(images_uint8))

    @property
    def inference_params(self) -> Any:
        """``params`` with every batch norm folded into its convolution, cast to
        ``compute_dtype`` (what :meth:`extract` and :meth:`logits` run on).

        Computed on first use from ``params`` (float64 on the host, then rounded
        once) and kept with this instance; ``Backbone`` is immutable, so a backbone
        with other parameters (``replace(params=...)``) computes its own. Under a
        transformation (``params`` traced) the unfolded parameters are returned.
        ``apply(inference_params, x)`` equals ``apply(params, x)`` up to float32
        rounding.
        """
        cached = self.__dict__.get("_inference_params")
        if cached is not None:
            return cached
        if not is_concrete(*jax.tree_util.tree_leaves(self.params)):
            return self.params
        pairs = _bn_pairs(self.spec.name, self.input_size, self.module_kwargs)
        # concrete parameters, but maybe inside a trace (jax.jit(backbone.extract)):
        # fold eagerly, or the cache would keep that trace's values
        with jax.ensure_compile_time_eval():
            net = fold_batch_norm(self.params["net"], pairs) if pairs else self.params["net"]
            if self.compute_dtype != "float32":
                dtype = jnp.dtype(self.compute_dtype)
                net = jax.tree_util.tree_map(lambda a: jnp.asarray(a).astype(dtype), net)
        out = {**self.params, "net": net}
        object.__setattr__(self, "_inference_params", out)  # a cache, not state: same values
        return out


# ----------------------------------------------------------------------------- pure functions
# Cached per (name, size, module kwargs): every Backbone of one architecture shares
# one compiled function, and a new Backbone does not retrace.


def _module(name: str, module_kwargs: Tuple[Tuple[str, Any], ...]) -> nn.Module:
    return BACKBONES[name].make_module(**dict(module_kwargs))


@functools.lru_cache(maxsize=None)
def _apply_fn(name: str, size: int, module_kwargs=()):
    spec = BACKBONES[name]
    module = _module(name, module_kwargs)
    g = size // spec.patch_stride

    def apply(params, images_f32):
        return _descriptors(spec, module.apply({"params": params["net"]}, images_f32),
                            params, g)

    return apply


def _descriptors(spec, out, params, g: int):
    """The network's outputs -> ``(patches, global)`` descriptors (both l2-normalised)."""
    if spec.kind == "vit":
        tokens = out["tokens"]  # [B, h, w, C]
        b, h, w, c = tokens.shape
        return F.l2_normalize(tokens), F.token_global(tokens.reshape(b, h * w, c))
    patches = F.multi_stage_patches(out["stages"], params["projection"], (g, g))
    return patches, F.l2_normalize(out["pooled"])


@functools.lru_cache(maxsize=None)
def _logits_fn(name: str, module_kwargs=()):
    module = _module(name, module_kwargs)

    def apply_logits(params, images_f32):
        return module.apply({"params": params["net"]}, images_f32, head=True)["logits"]

    return apply_logits


@functools.lru_cache(maxsize=None)
def _preprocess_fn(name: str, size: int):
    spec = BACKBONES[name]
    return jax.jit(lambda x: F.preprocess(x, size, spec.mean, spec.std))


def _in_dtype(fn, dtype: str):
    """``fn(params, x_f32)`` run with ``x`` cast to ``dtype``; every output leaf back to float32."""
    if dtype == "float32":
        return fn
    dt = jnp.dtype(dtype)

    def run(params, x):
        out = fn(params, x.astype(dt))
        return jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), out)

    return run


def _extract_fn(name: str, size: int, module_kwargs=(), dtype: str = "float32"):
    """Jitted ``(params, uint8 [B, H, W, 3]) -> (patches, global)`` (see ``_extract_jit``)."""
    return _extract_jit(name, size, module_kwargs, dtype)


@functools.lru_cache(maxsize=None)
def _extract_jit(name: str, size: int, module_kwargs, dtype: str):
    """Jitted ``(params, uint8 [B, H, W, 3]) -> (patches, global)``: one XLA program
    from the uint8 frames to the descriptors (resize, normalisation, network, heads).

    Compiled once per input shape and parameter-tree structure; every Backbone of
    one architecture and size shares it.
    """
    spec = BACKBONES[name]
    module = _module(name, module_kwargs)
    g = size // spec.patch_stride
    net = _in_dtype(lambda p, x: module.apply({"params": p}, x), dtype)

    def extract(params, images_uint8):
        x = F.preprocess(images_uint8, size, spec.mean, spec.std)  # [B, S, S, 3] float32
        return _descriptors(spec, net(params["net"], x), params, g)

    return jax.jit(extract)


def _logits_extract_fn(name: str, size: int, module_kwargs=(), dtype: str = "float32"):
    return _logits_extract_jit(name, size, module_kwargs, dtype)


@functools.lru_cache(maxsize=None)
def _logits_extract_jit(name: str, size: int, module_kwargs, dtype: str):
    spec = BACKBONES[name]
    apply = _in_dtype(_logits_fn(name, module_kwargs), dtype)
    return jax.jit(lambda params, x: apply(params, F.preprocess(x, size, spec.mean, spec.std)))


@functools.lru_cache(maxsize=None)
def _bn_pairs(name: str, size: int, module_kwargs=()):
    """``(conv, batch norm, eps)`` paths of the network that fold (traced, never run)."""
    spec = BACKBONES[name]
    if spec.kind != "cnn":
        return ()
    return conv_bn_pairs(_module(name, module_kwargs), (1, size, size, 3), head=spec.has_head)


@functools.lru_cache(maxsize=None)
def _param_shapes(name: str, size: int, module_kwargs=()):
    """Structure and shapes of the network parameters (traced, never run)."""
    spec = BACKBONES[name]
    module = _module(name, module_kwargs)
    x = jax.ShapeDtypeStruct((1, size, size, 3), jnp.float32)
    return jax.eval_shape(lambda k, x: module.init(k, x, head=spec.has_head)["params"],
                          jax.random.PRNGKey(0), x)



def get_backbone(name: str, *, weights: Optional[str | os.PathLike] = None,
                 input_size: Optional[int] = None, key: Optional[jax.Array] = None,
                 projection_seed: int = 0, compute_dtype: str = "float32") -> Backbone:
    """Build a feature extractor.

    Args:
        name: one of :func:`backbone_names` (``mobilenet_v2``, ``efficientnet_lite0``,
            ``resnet18``, ``wide_resnet50_2``, ``dinov2_vits14``).
        weights: ``None`` (random initialisation from ``key``), ``"imagenet"``
            (the weights bundled in a PyPI package: MobileNetV2, EfficientNet-Lite0),
            or the path of a torch (``.pth``, zip or legacy) or ``.safetensors``
            state dict in the original model's naming.
        input_size: square input size S (default 224). Must be a multiple of the
            patch stride (32 for CNNs, 14 for DINOv2).
        key: PRNG key for ``weights=None``; defaults to ``jax.random.PRNGKey(0)``.
        projection_seed: seed of the fixed channel projections (CNNs). Features
            from backbones with different seeds are not comparable.
        compute_dtype: ``"float32"`` (default) or ``"bfloat16"``, an opt-in for
            accelerators: the network runs in bfloat16 (about 3 significant
            digits), the descriptors are computed and returned in float32.

    Returns:
        A :class:`Backbone`.

    Raises:
        ValueError: unknown ``name``, bad ``input_size``, missing weights file or
            package, or weights that do not fit the architecture.
    """
    spec = spec_of(name)
    size = spec.input_size if input_size is None else input_size
    stride = 32 if spec.kind == "cnn" else spec.patch_stride
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size <= 0 or size % stride:
        raise ValueError(f"input_size must be a positive multiple of {stride} for {name!r}, got {size!r}")
    size = int(size)
    if key is not None:
        check_key("key", key)
    projection_seed = check_int("projection_seed", projection_seed, minimum=0)
    check_choice("compute_dtype", compute_dtype, COMPUTE_DTYPES)

    state_dict, source = None, None
    if weights is None:
        pass
    elif isinstance(weights, str) and weights == "imagenet":
        source = bundled_weights_path(name)
    elif isinstance(weights, (str, os.PathLike)):
        source = check_file("weights file", weights)
    else:
        raise ValueError(f"weights must be None, 'imagenet' or a file path, got {weights!r}")
    if source is not None:
        state_dict = load_state_dict(source)

    module_kwargs: Dict[str, Any] = {}
    if state_dict is not None and spec.module_kwargs_from_state is not None:
        module_kwargs = spec.module_kwargs_from_state(state_dict)
    mk = tuple(sorted(module_kwargs.items()))

    template = _param_shapes(name, size, mk)
    if state_dict is not None:
        net = load_torch_weights(spec, template, state_dict, source=os.path.basename(source))
    else:
        net = random_params(template, jax.random.PRNGKey(0) if key is None else key)
    params: Dict[str, Any] = {"net": net}
    if spec.kind == "cnn":
        params["projection"] = tuple(jnp.asarray(p) for p in
                                     F.make_projections(spec.stage_channels, 128, projection_seed))
    return Backbone(params=params, spec=spec, input_size=size, module_kwargs=mk,
                    compute_dtype=compute_dtype)

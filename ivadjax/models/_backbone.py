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

from ivadjax._checks import check_int, check_key

from . import _features as F
from ._registry import BACKBONES, BackboneSpec, spec_of
from ._weights import bundled_weights_path, load_state_dict, load_torch_weights, random_params

__all__ = ["Backbone", "get_backbone"]


@flax.struct.dataclass
class Backbone:
    """A frozen feature extractor: parameters plus pure functions.

    Attributes:
        params: ``{"net": network parameters (torch key = dotted path),
            "projection": tuple of [C_i, 128] fixed projections (CNN only)}``.
        spec: the registry entry (static).
        input_size: square input size S (static).
        module_kwargs: keyword arguments the network module was built with (static).
    """

    params: Any
    spec: BackboneSpec = flax.struct.field(pytree_node=False)
    input_size: int = flax.struct.field(pytree_node=False)
    module_kwargs: Tuple[Tuple[str, Any], ...] = flax.struct.field(pytree_node=False, default=())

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
        fn = _extract_fn(self.spec.name, self.input_size, self.module_kwargs)
        return fn(self.params, jnp.asarray(images_uint8))

    def logits(self, images_uint8) -> jax.Array:
        """ImageNet logits ``[B, 1000]`` of uint8 ``[B, H, W, 3]`` images (CNNs with a head)."""
        images_uint8 = F.check_images(images_uint8)
        if not self.spec.has_head:
            raise ValueError(f"backbone {self.name!r} has no classifier head")
        fn = _logits_extract_fn(self.spec.name, self.input_size, self.module_kwargs)
        return fn(self.params, jnp.asarray(images_uint8))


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
        out = module.apply({"params": params["net"]}, images_f32)
        if spec.kind == "vit":
            tokens = out["tokens"]  # [B, h, w, C]
            b, h, w, c = tokens.shape
            return F.l2_normalize(tokens), F.token_global(tokens.reshape(b, h * w, c))
        patches = F.multi_stage_patches(out["stages"], params["projection"], (g, g))
        return patches, F.l2_normalize(out["pooled"])

    return apply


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


@functools.lru_cache(maxsize=None)
def _extract_fn(name: str, size: int, module_kwargs=()):
    spec = BACKBONES[name]
    apply = _apply_fn(name, size, module_kwargs)
    return jax.jit(lambda params, x: apply(params, F.preprocess(x, size, spec.mean, spec.std)))


@functools.lru_cache(maxsize=None)
def _logits_extract_fn(name: str, size: int, module_kwargs=()):
    spec = BACKBONES[name]
    apply = _logits_fn(name, module_kwargs)
    return jax.jit(lambda params, x: apply(params, F.preprocess(x, size, spec.mean, spec.std)))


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
                 projection_seed: int = 0) -> Backbone:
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

    state_dict, source = None, None
    if weights is None:
        pass
    elif isinstance(weights, str) and weights == "imagenet":
        source = bundled_weights_path(name)
    elif isinstance(weights, (str, os.PathLike)):
        source = os.fspath(weights)
        if not os.path.isfile(source):
            raise ValueError(f"weights file {source!r} does not exist")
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
    return Backbone(params=params, spec=spec, input_size=size, module_kwargs=mk)

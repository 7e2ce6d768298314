"""Flax feature extractors (backbones) and weight import, nothing else.

Backbones (one registry, :func:`backbone_names`): ``mobilenet_v2``,
``efficientnet_lite0``, ``resnet18``, ``wide_resnet50_2``, ``dinov2_vits14``.

Weight import reads torch files (zip and legacy layouts, through a restricted
unpickler that only rebuilds tensors) and ``.safetensors`` files, without torch.

Modules: ``_registry`` (backbone specs and names), ``_backbone`` (the loaded
:class:`Backbone`, its compiled functions, :func:`get_backbone`), ``_weights``
(state dicts, bundled weights, torch-to-flax name mapping), ``_unpickler``,
``_torch_file`` and ``_safetensors`` (file formats), ``_features`` (descriptors),
and one module per architecture.

Example:
    >>> from ivadjax.models import get_backbone
    >>> bb = get_backbone("mobilenet_v2", weights="imagenet")      # doctest: +SKIP
    >>> patches, global_features = bb.extract(images_uint8)          # doctest: +SKIP
"""

from ._backbone import Backbone, get_backbone
from ._registry import BACKBONES, BackboneSpec, backbone_names
from ._safetensors import load_safetensors
from ._torch_file import load_torch
from ._unpickler import RestrictedUnpickler, UnsafePickleError
from ._weights import bundled_weights_path, load_state_dict, load_torch_weights

__all__ = [
    "BACKBONES",
    "Backbone",
    "BackboneSpec",
    "backbone_names",
    "bundled_weights_path",
    "get_backbone",
    "load_torch_weights",
    "RestrictedUnpickler",
    "UnsafePickleError",
    "load_safetensors",
    "load_state_dict",
    "load_torch",
]

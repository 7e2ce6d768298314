"""The restricted unpickler: rebuilds tensors from a torch pickle, runs nothing else.

Why: PyTorch checkpoints are pickles, and unpickling an untrusted pickle can run
any code (a ``__reduce__`` that returns ``os.system`` is enough). Weight files come
from users and from third-party packages, so this module never lets ``pickle``
resolve a global by itself.

What it allows, all of it listed in ``_WHITELIST`` below:

* ``collections.OrderedDict`` (the container of a state dict);
* ``torch.Tensor`` and ``torch.nn.parameter.Parameter``, as inert type markers;
* torch's tensor-rebuild functions (``torch._utils._rebuild_tensor``, ``_v2``,
  ``_v3``, ``_rebuild_parameter``, ``_rebuild_parameter_with_state`` and
  ``torch._tensor._rebuild_from_type_v2``), each replaced by a local function that
  builds a numpy view of a storage after checking that it fits the storage;
* the storage types (``torch.FloatStorage`` ... ``torch.storage.UntypedStorage``)
  and dtypes (``torch.float32`` ...), as inert descriptions of an element type.

Every other global raises :class:`UnsafePickleError` in ``find_class``, before
anything is called. Each reference gets a fresh stand-in that has no ``__dict__``
and refuses attribute writes, so a pickle's BUILD opcode cannot alter it and
nothing one file does can leak into the next. Storages (persistent references)
are resolved only through the ``load_storage`` callback that the file reader
passes in (``ivadjax/models/_torch_file.py``), from the raw bytes of the file.

This module imports nothing from ivadjax and nothing from torch.
"""

from __future__ import annotations

import collections
import pickle
from typing import Any, Callable, Dict

import ml_dtypes
import numpy as np

__all__ = ["UnsafePickleError", "RestrictedUnpickler"]


class UnsafePickleError(ValueError):
    """A pickle asked for a global outside the whitelist (nothing was executed)."""


# --------------------------------------------------------------------------- storages

# torch storage class name -> numpy dtype of one element.
_STORAGE_DTYPES: Dict[str, np.dtype] = {
    "DoubleStorage": np.dtype("<f8"),
    "FloatStorage": np.dtype("<f4"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": np.dtype(ml_dtypes.bfloat16),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
    "UntypedStorage": np.dtype("u1"),
}

# torch dtype name (as in torch.float32) -> numpy dtype; used by UntypedStorage
# tensors whose dtype is carried separately and by safetensors.
_TORCH_DTYPES: Dict[str, np.dtype] = {
    "float64": np.dtype("<f8"),
    "float32": np.dtype("<f4"),
    "float16": np.dtype("<f2"),
    "bfloat16": np.dtype(ml_dtypes.bfloat16),
    "int64": np.dtype("<i8"),
    "int32": np.dtype("<i4"),
    "int16": np.dtype("<i2"),
    "int8": np.dtype("i1"),
    "uint8": np.dtype("u1"),
    "bool": np.dtype("?"),
}


class _Frozen:
    """Base of the stand-ins: no ``__dict__`` and no attribute writes, so a pickle's
    BUILD opcode cannot alter them (it fails instead)."""

    __slots__ = ()

    def __setattr__(self, name, value):
        raise UnsafePickleError(f"weight file tries to set attribute {name!r} on {self!r}")

    def __reduce__(self):  # never pickled back out
        raise TypeError(f"{type(self).__name__} cannot be pickled")


class _StorageType(_Frozen):
    """Stand-in for a torch storage class such as ``torch.FloatStorage``."""

    __slots__ = ("name", "dtype")

    def __init__(self, name: str):
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "dtype", _STORAGE_DTYPES[name])

    def __repr__(self) -> str:
        return f"torch.{self.name}"


class _TorchDtype(_Frozen):
    """Stand-in for a ``torch.dtype`` object such as ``torch.float32``."""

    __slots__ = ("name", "dtype")

    def __init__(self, name: str):
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "dtype", _TORCH_DTYPES[name])

    def __repr__(self) -> str:
        return f"torch.{self.name}"


class _Function(_Frozen):
    """A whitelisted rebuild function, wrapped so that a pickle cannot modify it."""

    __slots__ = ("fn",)

    def __init__(self, fn):
        object.__setattr__(self, "fn", fn)

    def __call__(self, *args):
        return self.fn(*args)

    def __repr__(self) -> str:
        return f"<rebuild {self.fn.__name__}>"


class _Storage(_Frozen):
    """A flat storage: a 1-D numpy array of its element type."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray):
        object.__setattr__(self, "array", array)  # [numel]

    def __repr__(self) -> str:
        return f"<storage of {self.array.size} {self.array.dtype}>"


def _rebuild_tensor(storage: _Storage, storage_offset: int, size, stride) -> np.ndarray:
    if not isinstance(storage, _Storage):
        raise UnsafePickleError(f"tensor rebuild got {type(storage).__name__}, not a storage")
    size = tuple(int(s) for s in size)
    stride = tuple(int(s) for s in stride)
    flat = storage.array
    itemsize = flat.dtype.itemsize
    if len(size) == 0:
        if not 0 <= storage_offset < flat.size:
            raise ValueError(f"scalar tensor at offset {storage_offset} outside its storage")
        return flat[storage_offset:storage_offset + 1].reshape(())  # a view, see below
    # Bounds check before as_strided, which would otherwise read outside the buffer.
    last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride) if n > 0)
    if any(n == 0 for n in size):
        return np.zeros(size, flat.dtype)
    if storage_offset < 0 or min(stride) < 0 or last >= flat.size or int(np.prod(size)) > flat.size:
        # (the last test refuses overlapping views larger than their storage, which a
        # state dict never holds and which could request unbounded memory on copy)
        raise ValueError(
            f"tensor of size {size}, stride {stride}, offset {storage_offset} does not fit "
            f"its storage of {flat.size} elements"
        )
    # A view: legacy files fill the storages after the object pickle is read;
    # load_torch copies every tensor out once loading is complete.
    return np.lib.stride_tricks.as_strided(
        flat[storage_offset:], shape=size, strides=tuple(s * itemsize for s in stride)
    )


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False,
                       backward_hooks=None, metadata=None):
    del requires_grad, backward_hooks, metadata
    return _rebuild_tensor(storage, storage_offset, size, stride)


def _rebuild_tensor_v3(storage, storage_offset, size, stride, requires_grad, backward_hooks,
                       dtype, metadata=None):
    # v3 (newer torch) carries the dtype separately; the storage is then untyped bytes.
    del requires_grad, backward_hooks, metadata
    if isinstance(dtype, _TorchDtype) and storage.array.dtype != dtype.dtype:
        storage = _Storage(storage.array.view(dtype.dtype))
    return _rebuild_tensor(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *args):
    del requires_grad, backward_hooks, args
    if not isinstance(data, np.ndarray):
        raise UnsafePickleError(f"parameter rebuild got {type(data).__name__}, not a tensor")
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    # torch wraps tensor subclasses (e.g. Parameter) this way; func is itself a
    # whitelisted rebuild function (resolved through find_class), new_type a marker.
    del new_type, state
    if not (isinstance(func, _Function)
            and func.fn in (_rebuild_tensor_v2, _rebuild_tensor_v3, _rebuild_parameter)):
        raise UnsafePickleError("_rebuild_from_type_v2 with a non-tensor function")
    if not isinstance(args, tuple):
        raise UnsafePickleError("_rebuild_from_type_v2 with non-tuple arguments")
    return func(*args)


class _TensorType(_Frozen):
    """Stand-in for ``torch.Tensor`` / ``torch.nn.Parameter`` used as type markers."""

    __slots__ = ("name",)

    def __init__(self, name: str):
        object.__setattr__(self, "name", name)

    def __repr__(self) -> str:
        return f"torch.{self.name}"


# (module, name) -> factory of a fresh local stand-in. Everything not here is refused.
_WHITELIST: Dict[tuple, Callable[[], Any]] = {
    ("collections", "OrderedDict"): lambda: collections.OrderedDict,
    ("torch", "Tensor"): lambda: _TensorType("Tensor"),
    ("torch.nn.parameter", "Parameter"): lambda: _TensorType("Parameter"),
    ("torch.storage", "UntypedStorage"): lambda: _StorageType("UntypedStorage"),
}
for _name, _fn in [("_rebuild_tensor", _rebuild_tensor), ("_rebuild_tensor_v2", _rebuild_tensor_v2),
                   ("_rebuild_tensor_v3", _rebuild_tensor_v3), ("_rebuild_parameter", _rebuild_parameter),
                   ("_rebuild_parameter_with_state", _rebuild_parameter)]:
    _WHITELIST[("torch._utils", _name)] = (lambda f: lambda: _Function(f))(_fn)
_WHITELIST[("torch._tensor", "_rebuild_from_type_v2")] = lambda: _Function(_rebuild_from_type_v2)
for _name in _STORAGE_DTYPES:
    _WHITELIST[("torch", _name)] = (lambda n: lambda: _StorageType(n))(_name)
for _name in _TORCH_DTYPES:
    _WHITELIST[("torch", _name)] = (lambda n: lambda: _TorchDtype(n))(_name)


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that only rebuilds tensors and containers.

    ``find_class`` maps the whitelisted torch globals to local numpy stand-ins
    and raises :class:`UnsafePickleError` for anything else, so a pickle that
    names ``os.system``, ``builtins.eval``, ``subprocess.Popen``... fails before
    any call is made. ``persistent_load`` turns torch's storage references into
    numpy arrays through ``load_storage``.

    Args:
        file: binary file object positioned at the pickle.
        load_storage: ``(storage_type, key, numel, location) -> np.ndarray[numel]``;
            ``None`` refuses persistent references.
    """

    def __init__(self, file, load_storage: Callable[..., np.ndarray] | None = None):
        super().__init__(file)
        self._load_storage = load_storage
        self._storages: Dict[str, _Storage] = {}

    def find_class(self, module: str, name: str):  # noqa: D102
        try:
            # A fresh stand-in per reference: nothing one file does can leak into the next.
            return _WHITELIST[(module, name)]()
        except KeyError:
            raise UnsafePickleError(
                f"weight file refers to {module}.{name}, which is not a tensor or container "
                "type; refusing to load it (nothing was executed)"
            ) from None

    def persistent_load(self, pid):  # noqa: D102
        if self._load_storage is None:
            raise UnsafePickleError("unexpected persistent reference in weight file")
        if not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage":
            raise UnsafePickleError(f"unsupported persistent reference {str(pid)[:80]!r}")
        storage_type, key, location, numel = pid[1], str(pid[2]), pid[3], pid[4]
        view_metadata = pid[5] if len(pid) > 5 else None
        if isinstance(storage_type, _TorchDtype):  # newer torch pickles the dtype here
            storage_type = _StorageType(
                next(n for n, d in _STORAGE_DTYPES.items() if d == storage_type.dtype)
            )
        if not isinstance(storage_type, _StorageType):
            raise UnsafePickleError(f"storage of unknown type {storage_type!r}")
        if key not in self._storages:
            self._storages[key] = _Storage(self._load_storage(storage_type, key, int(numel), location))
        storage = self._storages[key]
        if view_metadata is not None:  # legacy storage views: (view_key, offset, size)
            _, offset, size = view_metadata
            storage = _Storage(storage.array[int(offset):int(offset) + int(size)])
        return storage

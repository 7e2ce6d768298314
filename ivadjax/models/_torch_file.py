"""Reading ``torch.save`` files (zip and legacy layouts) into numpy, without torch.

Every pickle in the file goes through :class:`~ivadjax.models._unpickler.RestrictedUnpickler`;
this module only locates the pickles and the storage bytes:

* the zip layout (``torch.save`` since 1.6): ``<root>/data.pkl`` plus one member
  ``<root>/data/<key>`` per storage;
* the legacy layout (before 1.6): pickled magic number, protocol version and
  system info, then the object pickle, then the pickled list of storage keys,
  then for each storage an int64 element count followed by its raw bytes.

Example:
    >>> state = load_torch("resnet18.pth")              # doctest: +SKIP
    >>> state["conv1.weight"].shape                    # doctest: +SKIP
    (64, 3, 7, 7)
"""

from __future__ import annotations

import collections
import io
import os
import struct
import zipfile
from typing import Any, Dict

import numpy as np

from ivadjax._checks import check_file

from ._unpickler import RestrictedUnpickler, UnsafePickleError, _StorageType

__all__ = ["load_torch"]

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001


def _load_torch_zip(path: str) -> Any:
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise ValueError(f"weights file {path!r}: zip archive without exactly one data.pkl")
        root = pkl[0][: -len("data.pkl")]
        byteorder = root + "byteorder"
        if byteorder in names and zf.read(byteorder).strip() not in (b"little", b""):
            raise ValueError(f"weights file {path!r}: big-endian tensors are not supported")

        def load_storage(storage_type: _StorageType, key: str, numel: int, location) -> np.ndarray:
            del location
            member = f"{root}data/{key}"
            if member not in names:
                raise ValueError(f"weights file {path!r}: missing storage {member!r}")
            raw = zf.read(member)
            dtype = storage_type.dtype
            if storage_type.name == "UntypedStorage":
                return np.frombuffer(raw, dtype)
            if len(raw) < numel * dtype.itemsize:
                raise ValueError(f"weights file {path!r}: storage {key} is truncated")
            return np.frombuffer(raw, dtype, count=numel)

        with zf.open(pkl[0]) as f:
            return RestrictedUnpickler(io.BytesIO(f.read()), load_storage).load()


def _load_torch_legacy(path: str) -> Any:
    with open(path, "rb") as fh:
        data = fh.read()
    f = io.BytesIO(data)
    try:
        magic = RestrictedUnpickler(f).load()
        protocol = RestrictedUnpickler(f).load()
        sys_info = RestrictedUnpickler(f).load()
    except UnsafePickleError:
        raise
    except Exception as e:  # not a pickle at all
        raise ValueError(f"weights file {path!r} is not a torch checkpoint: {e}") from None
    if magic != _LEGACY_MAGIC:
        raise ValueError(f"weights file {path!r} is not a torch checkpoint (bad magic number)")
    if protocol != _LEGACY_PROTOCOL:
        raise ValueError(f"weights file {path!r}: unsupported legacy protocol {protocol!r}")
    if isinstance(sys_info, dict) and not sys_info.get("little_endian", True):
        raise ValueError(f"weights file {path!r}: big-endian tensors are not supported")

    # Storages come after the object pickle: hand out empty buffers (tensors are
    # views of them) and fill them in place from the bytes that follow.
    pending: Dict[str, tuple] = {}

    def load_storage(storage_type: _StorageType, key: str, numel: int, location) -> np.ndarray:
        del location
        if not 0 <= numel * storage_type.dtype.itemsize <= len(data):
            raise ValueError(f"weights file {path!r}: storage {key} of {numel} elements "
                             "is larger than the file")
        buf = np.zeros(numel, storage_type.dtype)
        pending[key] = (storage_type, numel, buf)
        return buf

    obj = RestrictedUnpickler(f, load_storage).load()
    keys = RestrictedUnpickler(f).load()
    if not isinstance(keys, list):
        raise ValueError(f"weights file {path!r}: malformed storage key list")
    for key in keys:
        key = str(key)
        if key not in pending:
            raise ValueError(f"weights file {path!r}: storage {key} is not referenced")
        storage_type, numel, buf = pending[key]
        header = f.read(8)
        if len(header) != 8:
            raise ValueError(f"weights file {path!r} is truncated")
        (count,) = struct.unpack("<q", header)
        if count != numel:
            raise ValueError(
                f"weights file {path!r}: storage {key} has {count} elements, expected {numel}"
            )
        nbytes = numel * storage_type.dtype.itemsize
        raw = f.read(nbytes)
        if len(raw) != nbytes:
            raise ValueError(f"weights file {path!r} is truncated")
        buf[:] = np.frombuffer(raw, storage_type.dtype)
    return obj


def _copy_arrays(obj: Any) -> Any:
    """Replace every array view in a loaded tree by an owned, contiguous copy."""
    if isinstance(obj, np.ndarray):
        return np.array(obj, copy=True, order="C")
    if isinstance(obj, collections.OrderedDict):
        return collections.OrderedDict((k, _copy_arrays(v)) for k, v in obj.items())
    if isinstance(obj, dict):
        return {k: _copy_arrays(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_copy_arrays(v) for v in obj)
    return obj


def load_torch(path: str | os.PathLike) -> Any:
    """Load a ``torch.save`` file (zip or legacy layout) as numpy arrays.

    Args:
        path: path to a ``.pth`` / ``.pt`` / ``.bin`` file.

    Returns:
        The saved object with every tensor replaced by a ``np.ndarray``
        (usually an ``OrderedDict`` state dict).

    Raises:
        ValueError: the file is missing or malformed.
        UnsafePickleError: the pickle names a global outside the whitelist.
    """
    path = check_file("weights file", path)
    try:
        obj = _load_torch_zip(path) if zipfile.is_zipfile(path) else _load_torch_legacy(path)
    except (UnsafePickleError, ValueError):
        raise
    except Exception as e:  # truncated or garbled pickle: EOFError, UnpicklingError, ...
        raise ValueError(f"weights file {path!r} is malformed: {type(e).__name__}: {e}") from None
    return _copy_arrays(obj)

"""Fitted state to files and back, without pickle.

A fitted part of ivadjax is a pytree of flax ``struct`` dataclasses, NamedTuples,
dicts, lists and arrays. :func:`encode` turns one into a JSON-able description
(types by import path, static fields and scalars inline) plus a flat dict of numpy
arrays; :func:`decode` rebuilds it. Only classes defined in ivadjax modules are
rebuilt, so a run folder can never make the loader import or run anything else.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import zipfile
from typing import Any, Mapping

import numpy as np

from ivadjax.deploy._format import _atomic_write

__all__ = ["encode", "decode", "save_tree", "load_tree", "atomic_write_bytes"]


def _type_path(obj) -> str:
    cls = type(obj)
    return f"{cls.__module__}:{cls.__qualname__}"


def _resolve(path: str):
    module, _, name = path.partition(":")
    if not (module == "ivadjax" or module.startswith("ivadjax.")):
        raise ValueError(f"refusing to rebuild type {path!r}: only ivadjax types are allowed")
    obj = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _is_array(x) -> bool:
    return hasattr(x, "shape") and hasattr(x, "dtype") and not isinstance(x, (str, bytes))


def encode(obj, arrays: dict, prefix: str = "a"):
    """Description of ``obj`` (JSON-able); its arrays go into ``arrays`` by key."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return {"v": obj}
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return {"v": obj.item()}
    if _is_array(obj):
        key = f"{prefix}"
        arr = np.asarray(obj)
        if arr.dtype == object:
            raise ValueError(f"cannot save an object array at {prefix}")
        if arr.dtype.kind == "V" or str(arr.dtype).startswith("key<"):
            raise ValueError(f"cannot save a PRNG key array at {prefix}; save key_data instead")
        arrays[key] = arr
        return {"array": key}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {f.name: encode(getattr(obj, f.name), arrays, f"{prefix}.{f.name}")
                  for f in dataclasses.fields(obj)}
        return {"type": _type_path(obj), "fields": fields}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        fields = {n: encode(getattr(obj, n), arrays, f"{prefix}.{n}") for n in obj._fields}
        return {"type": _type_path(obj), "fields": fields}
    if isinstance(obj, Mapping):
        if not all(isinstance(k, str) for k in obj):
            raise ValueError(f"only string keys can be saved, at {prefix}")
        return {"dict": {k: encode(v, arrays, f"{prefix}.{k}") for k, v in obj.items()}}
    if isinstance(obj, (list, tuple)):
        kind = "tuple" if isinstance(obj, tuple) else "list"
        return {kind: [encode(v, arrays, f"{prefix}.{i}") for i, v in enumerate(obj)]}
    raise ValueError(f"cannot save a {type(obj).__name__} at {prefix}")


def decode(desc, arrays: Mapping[str, np.ndarray], *, as_jax: bool = True):
    """Inverse of :func:`encode`; arrays become jax arrays unless ``as_jax=False``."""
    if "v" in desc:
        return desc["v"]
    if "array" in desc:
        key = desc["array"]
        if key not in arrays:
            raise ValueError(f"saved state is missing array {key!r}")
        arr = arrays[key]
        if as_jax:
            import jax.numpy as jnp
            return jnp.asarray(arr)
        return np.asarray(arr)
    if "dict" in desc:
        return {k: decode(v, arrays, as_jax=as_jax) for k, v in desc["dict"].items()}
    if "list" in desc:
        return [decode(v, arrays, as_jax=as_jax) for v in desc["list"]]
    if "tuple" in desc:
        return tuple(decode(v, arrays, as_jax=as_jax) for v in desc["tuple"])
    if "type" in desc:
        cls = _resolve(desc["type"])
        fields = {k: decode(v, arrays, as_jax=as_jax) for k, v in desc["fields"].items()}
        if dataclasses.is_dataclass(cls):
            static = {f.name for f in dataclasses.fields(cls)
                      if not f.metadata.get("pytree_node", True)}
            # static fields were tuples when saved; JSON made them lists
            fields = {k: _tuplify(v) if k in static else v for k, v in fields.items()}
        return cls(**fields)
    raise ValueError(f"unreadable saved description: {sorted(desc)}")


def _tuplify(v):
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Writes ``data`` to ``path`` through a temporary file in the same folder (the
    export's writer, ``ivadjax/deploy/_format.py``), replacing an older file."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    _atomic_write(path, data, overwrite=True)


def save_tree(path: str, obj) -> None:
    """Saves a fitted pytree as ``path`` (``.npz`` with its description inside).

    Stored uncompressed: the large leaves (memory banks of float features) shrink by
    a few percent under zlib, at twenty times the writing time.
    """
    import io

    arrays: dict = {}
    desc = encode(obj, arrays)
    buf = io.BytesIO()
    np.savez(buf, __desc__=np.asarray(json.dumps(desc)), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_tree(path: str, *, as_jax: bool = True) -> Any:
    """Loads what :func:`save_tree` wrote (no pickle: ``allow_pickle=False``)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:  # cut short, empty
        raise ValueError(f"cannot read saved state {path!r}: {err}") from None
    if "__desc__" not in arrays:
        raise ValueError(f"{path!r} is not an ivadjax saved state (no description)")
    return decode(json.loads(str(arrays.pop("__desc__"))), arrays, as_jax=as_jax)

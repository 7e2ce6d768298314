"""Test helper: writers of weight files in torch's zip layout and in safetensors.

Not part of ivadjax: the library only reads weight files. The tests write small
state dicts with these (no torch needed) and read them back through the library.
The low-level pickle opcode helpers (``_op_*``) let tests craft malformed pickles.
"""

from __future__ import annotations

import json
import os
import struct
import zipfile
from typing import Any, Dict, Mapping

import numpy as np

from ivadjax.models._safetensors import _ST_DTYPES
from ivadjax.models._unpickler import _STORAGE_DTYPES

__all__ = ["save_safetensors", "save_torch_zip"]


def save_safetensors(path: str | os.PathLike, tensors: Mapping[str, np.ndarray]) -> None:
    """Write ``{name: array}`` as a ``.safetensors`` file (C-order, little-endian)."""
    inverse = {v: k for k, v in _ST_DTYPES.items()}
    header: Dict[str, Any] = {}
    chunks = []
    offset = 0
    for name, arr in tensors.items():
        arr = np.asarray(arr, order="C")  # (ascontiguousarray would make 0-d arrays 1-d)
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if dtype not in inverse:
            raise ValueError(f"tensors[{name!r}] has unsupported dtype {arr.dtype}")
        raw = arr.astype(dtype).tobytes()
        header[name] = {"dtype": inverse[dtype],
                        "shape": list(arr.shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    blob = json.dumps(header).encode()
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<Q", len(blob)))
        fh.write(blob)
        for c in chunks:
            fh.write(c)



def _op_str(s: str) -> bytes:
    raw = s.encode("utf-8")
    return b"X" + struct.pack("<I", len(raw)) + raw  # BINUNICODE


def _op_int(i: int) -> bytes:
    if -(2**31) <= i < 2**31:
        return b"J" + struct.pack("<i", i)  # BININT
    raw = int(i).to_bytes((int(i).bit_length() + 8) // 8, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw  # LONG1


def _op_tuple(items) -> bytes:
    return b"(" + b"".join(items) + b"t"  # MARK ... TUPLE


def _op_global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"  # GLOBAL


_OD = _op_global("collections", "OrderedDict") + b")R"  # OrderedDict()


def _torch_pickle(state_dict: Mapping[str, np.ndarray]):
    """Protocol-2 pickle of ``state_dict`` in torch's zip-layout form, and its storages."""
    storage_names = {v: k for k, v in _STORAGE_DTYPES.items() if k != "UntypedStorage"}
    out = [b"\x80\x02", _OD]
    storages: Dict[str, bytes] = {}
    for name, arr in state_dict.items():
        arr = np.asarray(arr, order="C")  # (ascontiguousarray would make 0-d arrays 1-d)
        if arr.dtype not in storage_names:
            raise ValueError(f"state_dict[{name!r}] has unsupported dtype {arr.dtype}")
        key = str(len(storages))
        storages[key] = arr.astype(arr.dtype.newbyteorder("<")).tobytes()
        pid = _op_tuple([_op_str("storage"), _op_global("torch", storage_names[arr.dtype]),
                         _op_str(key), _op_str("cpu"), _op_int(arr.size)])
        stride = [int(np.prod(arr.shape[i + 1:], dtype=np.int64)) for i in range(arr.ndim)]
        args = _op_tuple([pid + b"Q", _op_int(0), _op_tuple([_op_int(n) for n in arr.shape]),
                          _op_tuple([_op_int(n) for n in stride]), b"\x89", _OD])  # Q=BINPERSID, \x89=NEWFALSE
        out.append(_op_str(name) + _op_global("torch._utils", "_rebuild_tensor_v2") + args + b"R" + b"s")
    out.append(b".")
    return b"".join(out), storages


def save_torch_zip(path: str | os.PathLike, state_dict: Mapping[str, np.ndarray]) -> None:
    """Write ``{name: array}`` in torch's zip layout (what ``torch.save`` writes).

    No torch needed; the tests write checkpoints with it.
    """
    pkl, storages = _torch_pickle(state_dict)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("archive/data.pkl", pkl)
        zf.writestr("archive/byteorder", b"little")
        zf.writestr("archive/version", b"3\n")
        for key, raw in storages.items():
            zf.writestr("archive/data/" + key, raw)

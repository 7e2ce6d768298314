"""Reading ``.safetensors`` files into numpy (no extra package).

The format: an 8-byte little-endian header length, a JSON header naming dtype,
shape and byte range per tensor (and an optional ``__metadata__`` entry), then the
buffer. Nothing in the file is executed; every byte range is checked against the
buffer and the tensor's size before it is read.
"""

from __future__ import annotations

import json
import os
import struct
from typing import Dict

import ml_dtypes
import numpy as np

from ivadjax._checks import check_file

__all__ = ["load_safetensors"]

_ST_DTYPES: Dict[str, np.dtype] = {
    "F64": np.dtype("<f8"), "F32": np.dtype("<f4"), "F16": np.dtype("<f2"),
    "BF16": np.dtype(ml_dtypes.bfloat16), "I64": np.dtype("<i8"), "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"), "I8": np.dtype("i1"), "U8": np.dtype("u1"), "BOOL": np.dtype("?"),
}


def load_safetensors(path: str | os.PathLike) -> Dict[str, np.ndarray]:
    """Load a ``.safetensors`` file as a dict of numpy arrays (no extra package).

    Args:
        path: path to the file.

    Returns:
        ``{name: array}`` in file order.

    Raises:
        ValueError: the file is missing or malformed.
    """
    path = check_file("weights file", path)
    with open(path, "rb") as fh:
        data = fh.read()
    if len(data) < 8:
        raise ValueError(f"weights file {path!r} is not a safetensors file (too short)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise ValueError(f"weights file {path!r} is not a safetensors file (bad header length)")
    try:
        header = json.loads(data[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"weights file {path!r}: unreadable safetensors header: {e}") from None
    buffer = memoryview(data)[8 + n :]
    out: Dict[str, np.ndarray] = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype = _ST_DTYPES.get(info.get("dtype"))
        if dtype is None:
            raise ValueError(f"weights file {path!r}: tensor {name!r} has unsupported dtype {info.get('dtype')!r}")
        shape = tuple(int(s) for s in info["shape"])
        start, end = (int(o) for o in info["data_offsets"])
        if not 0 <= start <= end <= len(buffer) or end - start != int(np.prod(shape)) * dtype.itemsize:
            raise ValueError(f"weights file {path!r}: tensor {name!r} has an inconsistent byte range")
        out[name] = np.frombuffer(buffer[start:end], dtype).reshape(shape).copy()
    return out

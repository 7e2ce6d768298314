"""Message decoding: ROS 2 CDR, protobuf (Foxglove schemas), JSON; fields, stamps, images.

Decoders come from ``mcap-ros2-support`` (``cdr`` with ``ros2msg``/``ros2idl`` schemas)
and ``mcap-protobuf-support`` (``protobuf``); ``json`` messages are parsed with the
standard library. An encoding or schema none of them takes raises
:class:`~ivadjax.io.MCAPError` naming the topic.
"""

from __future__ import annotations

import json
import re
from typing import Any, Callable, Optional

import numpy as np

from ivadjax.io._mcap_scan import MCAPError

__all__ = ["make_decoder", "resolve", "header_stamp", "decode_image", "message_text"]

_TOKEN = re.compile(r"([^.\[\]]+)|\[(\*|\d+)\]")


def make_decoder(schema, channel, path) -> Callable[[bytes], Any]:
    """A function ``bytes -> message`` for one channel; ``MCAPError`` if none exists."""
    enc = channel.message_encoding
    where = f"{path}: topic {channel.topic!r}"
    if enc == "json":
        def dec(data):
            try:
                return json.loads(bytes(data))
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise MCAPError(f"{where}: a message is not valid JSON: {err}") from None
        return dec
    if schema is None:
        raise MCAPError(f"{where} has message encoding {enc!r} but no schema to decode it")
    factories = []
    if enc == "cdr":
        from mcap_ros2.decoder import DecoderFactory
        factories.append(DecoderFactory())
    elif enc == "protobuf":
        from mcap_protobuf.decoder import DecoderFactory
        factories.append(DecoderFactory())
    else:
        raise MCAPError(f"{where} uses message encoding {enc!r}, which cannot be decoded "
                        "(known: cdr, protobuf, json)")
    try:
        fn = factories[0].decoder_for(enc, schema)
    except Exception as err:  # a malformed message definition or descriptor set
        raise MCAPError(f"{where}: its schema {schema.name!r} ({schema.encoding}) cannot be "
                        f"read: {type(err).__name__} {err}") from None
    if fn is None:
        raise MCAPError(f"{where}: unknown schema encoding {schema.encoding!r} for message "
                        f"encoding {enc!r} (schema {schema.name!r})")

    def dec(data):
        try:
            return fn(bytes(data))
        except Exception as err:
            raise MCAPError(f"{where}: a message does not decode with schema "
                            f"{schema.name!r}: {type(err).__name__} {err}") from None
    return dec


def _get(obj, key):
    if isinstance(obj, dict):
        return obj[key]
    return getattr(obj, key)


def resolve(msg, path: str):
    """The value at ``path`` (``a.b[2]``, ``joints[*].position``) in a decoded message."""
    vals = [msg]
    for m in _TOKEN.finditer(path):
        key, idx = m.groups()
        nxt = []
        for v in vals:
            if key is not None:
                nxt.append(_get(v, key))
            elif idx == "*":
                nxt.extend(list(v))
            else:
                nxt.append(list(v)[int(idx)] if not isinstance(v, (bytes, str)) else v[int(idx)])
        vals = nxt
    star = "[*]" in path
    return vals if star else vals[0]


def values_of(msg, fields) -> np.ndarray:
    """Flat float64 vector of the fields' values (sequences expanded)."""
    out = []
    for f in fields:
        v = resolve(msg, f)
        if isinstance(v, (list, tuple, np.ndarray)) or hasattr(v, "__len__") and \
                not isinstance(v, (str, bytes, dict)):
            out.extend(float(x) for x in v)
        else:
            out.append(float(v))
    return np.asarray(out, np.float64)


def column_names(msg, fields) -> list[str]:
    names = []
    for f in fields:
        v = resolve(msg, f)
        if hasattr(v, "__len__") and not isinstance(v, (str, bytes, dict)):
            names.extend(f"{f}[{i}]" for i in range(len(v)))
        else:
            names.append(f)
    return names


def header_stamp(msg) -> Optional[int]:
    """Nanoseconds of the message's own stamp (ROS ``header.stamp``, Foxglove or JSON
    ``timestamp``), or None."""
    try:
        if isinstance(msg, dict):
            st = msg.get("header", {}).get("stamp") if isinstance(msg.get("header"), dict) \
                else msg.get("timestamp")
            if not isinstance(st, dict):
                return None
            sec = st.get("sec", st.get("seconds"))
            nsec = st.get("nanosec", st.get("nsec", st.get("nanos", 0)))
            return None if sec is None else int(sec) * 1_000_000_000 + int(nsec)
        header = getattr(msg, "header", None)
        if header is not None and hasattr(header, "stamp"):
            return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        ts = getattr(msg, "timestamp", None)
        if ts is not None and hasattr(ts, "seconds"):
            if hasattr(msg, "HasField") and not msg.HasField("timestamp"):
                return None
            return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
    except (AttributeError, TypeError, ValueError):
        return None
    return None


def message_text(msg) -> str:
    """A marker message's text: ``event`` of a JSON message, ``data`` of a string one."""
    if isinstance(msg, dict):
        return str(msg.get("event", msg.get("data", "")))
    if isinstance(msg, str):
        return msg
    return str(getattr(msg, "data", getattr(msg, "message", "")))


def message_dict(msg) -> dict:
    """An annotation as a dict: a JSON message, or JSON text in a string's ``data``."""
    if isinstance(msg, dict):
        return msg
    text = getattr(msg, "data", None)
    if isinstance(text, str):
        try:
            d = json.loads(text)
        except json.JSONDecodeError:
            return {"skill": text}
        return d if isinstance(d, dict) else {"skill": str(d)}
    raise ValueError(f"annotation messages must be JSON or strings, got {type(msg).__name__}")


_RAW = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True),
        "mono8": (1, False), "8uc1": (1, False), "8uc3": (3, True)}


def decode_image(msg, where: str) -> np.ndarray:
    """RGB uint8 ``[H, W, 3]`` from a compressed or raw image message (ROS or Foxglove)."""
    import cv2

    fmt = getattr(msg, "format", None)
    if fmt is not None and not hasattr(msg, "encoding"):  # CompressedImage
        buf = np.frombuffer(bytes(msg.data), np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if img is None:
            raise ValueError(f"{where}: a CompressedImage ({fmt!r}) does not decode")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    enc = str(getattr(msg, "encoding", "")).lower()
    if enc not in _RAW:
        raise ValueError(f"{where}: raw image encoding {enc!r} is not supported "
                         f"(supported: {sorted(_RAW)})")
    ch, bgr = _RAW[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * ch or data.size < h * step:
        raise ValueError(f"{where}: raw image of {h}x{w} {enc} with step {step} has only "
                         f"{data.size} bytes")
    img = data[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if ch == 1:
        return np.repeat(img, 3, axis=2)
    img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if bgr else img)

"""Bounded, validating walk over the records of an MCAP file; topic listing.

Every record's length is checked against the bytes that remain (of the file, or of
the decompressed chunk it sits in) before anything is read, a chunk's declared
uncompressed size is capped, and decompression stops at that size: a corrupt length
can neither allocate unboundedly nor make a loop spin (each step consumes at least the
9-byte record header). Every malformed-file failure raises :class:`MCAPError`, a
``ValueError`` that names the file, the byte offset and what is wrong.

The record bodies are parsed with the ``mcap`` package's record classes, from the
exact bytes of one record, so a corrupt field cannot read past its record.
"""

from __future__ import annotations

import io
import os
import struct
import warnings
import zlib
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Optional

__all__ = ["MCAPError", "TopicInfo", "mcap_topics", "recording_files", "bag_metadata_counts"]

MAGIC = b"\x89MCAP0\r\n"
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_STATISTICS, _METADATA, _DATA_END = 0x0B, 0x0C, 0x0F
_FOOTER_LEN = 20  # summary_start u64, summary_offset_start u64, summary_crc u32
_TAIL = 9 + _FOOTER_LEN + len(MAGIC)
#: Largest decompressed chunk accepted (bytes); writers use ~1 MiB by default.
MAX_CHUNK_BYTES = 1 << 30
_READ_PIECE = 1 << 20


class MCAPError(ValueError):
    """A malformed or undecodable MCAP file (bad magic, truncation, corrupt lengths,
    a chunk that does not close, an unknown encoding or schema)."""


class _Truncated(MCAPError):
    """The file ends (or its framing breaks) inside a record at byte ``intact``."""

    def __init__(self, msg: str, intact: int, size: int):
        super().__init__(msg)
        self.intact = intact
        self.size = size


class TopicInfo(NamedTuple):
    """One topic of a recording.

    Attributes:
        schema_name: the schema's name (e.g. ``sensor_msgs/msg/JointState``), ``""`` if none.
        message_encoding: the channel's message encoding (``cdr``, ``json``, ``protobuf``...).
        message_count: number of messages on the topic.
    """

    schema_name: str
    message_encoding: str
    message_count: int


# ---- files of a recording -------------------------------------------------------------------


def recording_files(path) -> list[Path]:
    """The ``.mcap`` files of a recording: the file itself, or a rosbag2 folder's files.

    A folder's ``metadata.yaml`` given as the path stands for its folder.

    A folder's files are those listed by its ``metadata.yaml`` (``relative_file_paths``)
    when present, else every ``*.mcap`` in it, in name order.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such file or folder: {str(p)!r}")
    if p.is_file() and p.name == "metadata.yaml":
        p = p.parent  # a rosbag2 folder named by its metadata file
    elif p.is_file():
        return [p]
    meta = p / "metadata.yaml"
    files: list[Path] = []
    if meta.is_file():
        info = _bag_info(meta)
        listed = info.get("relative_file_paths") or []
        if not isinstance(listed, list) or not all(isinstance(f, str) and f for f in listed):
            raise MCAPError(f"{meta}: 'relative_file_paths' must be a list of file names, "
                            f"got {listed!r}")
        files = [p / f for f in listed]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise MCAPError(f"{meta}: lists file(s) that do not exist: {missing}")
    if not files:
        files = sorted(p.glob("*.mcap"))
    if not files:
        raise MCAPError(f"{str(p)!r} is a folder without .mcap files")
    return files


def _bag_info(meta: Path) -> dict:
    import yaml

    try:
        doc = yaml.safe_load(meta.read_text())
    except yaml.YAMLError as err:
        raise MCAPError(f"{meta}: not valid YAML: {err}") from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise MCAPError(f"{meta}: no 'rosbag2_bagfile_information' mapping")
    return info


def bag_metadata_counts(folder) -> Optional[dict[str, int]]:
    """Per-topic message counts from a rosbag2 folder's ``metadata.yaml`` (None if absent)."""
    meta = Path(folder) / "metadata.yaml"
    if not meta.is_file():
        return None
    counts = {}
    for entry in _bag_info(meta).get("topics_with_message_count") or []:
        counts[str(entry["topic_metadata"]["name"])] = int(entry["message_count"])
    return counts


# ---- framing --------------------------------------------------------------------------------


def _open(path: Path):
    try:
        f = open(path, "rb")
    except IsADirectoryError:
        raise MCAPError(f"{str(path)!r} is a folder, not an MCAP file") from None
    size = os.fstat(f.fileno()).st_size
    head = f.read(len(MAGIC))
    if head != MAGIC:
        f.close()
        what = "empty file" if not head else f"starts with {head!r}"
        raise MCAPError(f"{path}: bad magic: not an MCAP file ({what})")
    return f, size


def _records(f, path, start: int, stop: int) -> Iterator[tuple[int, int, int]]:
    """Yields ``(opcode, body_offset, length)`` of the records in ``[start, stop)``."""
    pos = start
    while pos < stop:
        if stop - pos < 9:
            raise _Truncated(f"{path}: truncated: {stop - pos} byte(s) at byte {pos} are too "
                             "few for a record header", pos, stop)
        f.seek(pos)
        opcode, length = struct.unpack("<BQ", f.read(9))
        body = pos + 9
        if length > stop - body:
            raise _Truncated(
                f"{path}: record (opcode 0x{opcode:02x}) at byte {pos} declares {length} "
                f"bytes but only {stop - body} remain (truncated file or corrupt record "
                "length)", pos, stop)
        if opcode == 0:
            raise MCAPError(f"{path}: invalid record opcode 0x00 at byte {pos} (corrupt file)")
        yield opcode, body, length
        pos = body + length


def _inner_records(data: bytes, path, chunk_at: int) -> Iterator[tuple[int, memoryview]]:
    view, pos, n = memoryview(data), 0, len(data)
    while pos < n:
        if n - pos < 9:
            raise MCAPError(f"{path}: the chunk at byte {chunk_at} does not close: "
                            f"{n - pos} stray byte(s) at its end")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if length > n - pos - 9:
            raise MCAPError(
                f"{path}: the chunk at byte {chunk_at} does not close: its record at offset "
                f"{pos} (opcode 0x{opcode:02x}) declares {length} bytes but the chunk has "
                f"{n - pos - 9} left")
        yield opcode, view[pos + 9: pos + 9 + length]
        pos += 9 + length


def _chunk_header(head: bytes, size: int, path, at: int, max_chunk_bytes: int):
    """Checks a chunk's header (``head``: its first bytes, of ``size``).

    Returns ``(compression, uncompressed_size, uncompressed_crc, records_offset)``.
    """
    if size < 40 or len(head) < 40:
        raise MCAPError(f"{path}: chunk at byte {at} is {size} bytes, too short")
    usize, ucrc, clen = struct.unpack_from("<QII", head, 16)
    if 32 + clen + 8 > min(size, len(head)):
        raise MCAPError(f"{path}: chunk at byte {at} has a corrupt compression-name length")
    try:
        compression = bytes(head[32:32 + clen]).decode()
    except UnicodeDecodeError:
        raise MCAPError(f"{path}: chunk at byte {at} has a corrupt compression name") from None
    (rlen,) = struct.unpack_from("<Q", head, 32 + clen)
    start = 40 + clen
    if rlen != size - start:
        raise MCAPError(f"{path}: the chunk at byte {at} does not close: it declares {rlen} "
                        f"bytes of records but its record holds {size - start}")
    if usize > max_chunk_bytes:
        raise MCAPError(f"{path}: chunk at byte {at} declares {usize} uncompressed bytes, "
                        f"more than the limit of {max_chunk_bytes}")
    if compression not in ("", "zstd", "lz4"):
        raise MCAPError(f"{path}: chunk at byte {at} uses unknown compression {compression!r}")
    if compression == "" and usize != rlen:
        raise MCAPError(f"{path}: uncompressed chunk at byte {at} holds {rlen} bytes of "
                        f"records, its header says {usize} (corrupt chunk)")
    return compression, usize, ucrc, start


def _chunk_records(body: bytes, path, at: int, max_chunk_bytes: int) -> bytes:
    """The decompressed records of the chunk whose body (at byte ``at``) is ``body``."""
    compression, usize, ucrc, start = _chunk_header(body, len(body), path, at, max_chunk_bytes)
    raw = bytes(body[start:])
    if compression == "":
        data = raw
    elif compression == "zstd":
        data = _bounded(_zstd_reader(raw), usize, path, at)
    else:
        data = _lz4(raw, usize, path, at)
    if len(data) != usize:
        raise MCAPError(f"{path}: chunk at byte {at} holds {len(data)} bytes of records, its "
                        f"header says {usize} (corrupt chunk)")
    if ucrc and zlib.crc32(data) != ucrc:
        raise MCAPError(f"{path}: chunk at byte {at} fails its CRC check (corrupt data)")
    return data


def _zstd_reader(raw: bytes):
    import zstandard

    return zstandard.ZstdDecompressor().stream_reader(io.BytesIO(raw), read_across_frames=True)


def _bounded(reader, usize: int, path, at: int) -> bytes:
    # Read in pieces up to one byte past the declared size: memory stays bounded by what
    # really decompresses, however large a corrupt header claims the chunk to be.
    out = bytearray()
    try:
        while len(out) <= usize:
            piece = reader.read(min(_READ_PIECE, usize + 1 - len(out)))
            if not piece:
                break
            out += piece
    except Exception as err:  # zstandard.ZstdError and friends
        raise MCAPError(f"{path}: chunk at byte {at} does not decompress: {err}") from None
    return bytes(out)


def _lz4(raw: bytes, usize: int, path, at: int) -> bytes:
    import lz4.frame

    d = lz4.frame.LZ4FrameDecompressor()
    try:
        data = d.decompress(raw, max_length=usize + 1)
    except Exception as err:
        raise MCAPError(f"{path}: chunk at byte {at} does not decompress: {err}") from None
    return data


def _parse(cls, body, path, at, *args):
    from mcap.data_stream import ReadDataStream

    try:
        return cls.read(ReadDataStream(io.BytesIO(bytes(body))), *args)
    except Exception as err:  # EndOfFile, struct.error, UnicodeDecodeError
        raise MCAPError(f"{path}: corrupt {cls.__name__} record at byte {at}: "
                        f"{type(err).__name__} {err}") from None


# ---- walks ----------------------------------------------------------------------------------


class Walked(NamedTuple):
    """One record of interest from :func:`walk` (``kind`` in schema/channel/message/metadata)."""

    kind: str
    record: object  # mcap.records.Schema | Channel | Metadata, or (channel_id, body) for messages
    offset: int  # byte offset in the file (of the chunk, for records inside one)


def walk(path, *, messages: bool = True, allow_truncated: bool = False,
         max_chunk_bytes: int = MAX_CHUNK_BYTES,
         progress: Optional[Callable[[int], None]] = None) -> Iterator[Walked]:
    """Yields the schema, channel, metadata and message records of one MCAP file in order.

    Messages come as ``(channel_id, body)`` with the raw record body (parse it with
    :func:`parse_message`); with ``messages=False`` chunks are not even decompressed.
    The walk checks the leading magic, that the first record is a Header, every length,
    every chunk (size, compression, CRC, that its records close) and the Footer with the
    trailing magic at the exact end of the file.

    Args:
        path: an ``.mcap`` file.
        messages: yield messages (else skip chunks entirely).
        allow_truncated: on a truncated file, stop at the last intact record with a
            ``UserWarning`` saying how many bytes were lost, instead of raising.
        max_chunk_bytes: cap on one chunk's declared uncompressed size.
        progress: called with the number of bytes advanced after each record.

    Raises:
        MCAPError: any malformed structure.
    """
    path = Path(path)
    f, size = _open(path)
    pos = len(MAGIC)
    seen_header = False
    try:
        for opcode, body, length in _records(f, path, pos, size):
            if progress is not None:
                progress(body + length - pos)
            pos = body + length
            if not seen_header:
                if opcode != _HEADER:
                    raise MCAPError(f"{path}: the first record is opcode 0x{opcode:02x}, "
                                    "not a Header (corrupt file)")
                seen_header = True
                continue
            if opcode == _FOOTER:
                if length != _FOOTER_LEN or size - pos != len(MAGIC):
                    raise MCAPError(f"{path}: corrupt footer at byte {body - 9}")
                f.seek(pos)
                if f.read(len(MAGIC)) != MAGIC:
                    raise MCAPError(f"{path}: bad magic at the end of the file")
                return
            if opcode == _CHUNK and not messages:  # framing only: check the chunk's header
                f.seek(body)
                _chunk_header(f.read(min(length, 4096)), length, path, body - 9,
                              max_chunk_bytes)
                continue
            if opcode in (_SCHEMA, _CHANNEL, _METADATA, _MESSAGE, _CHUNK):
                f.seek(body)
                data = f.read(length)
            else:
                continue
            if opcode == _CHUNK:
                recs = _chunk_records(data, path, body - 9, max_chunk_bytes)
                for op, rec in _inner_records(recs, path, body - 9):
                    yield from _one(op, rec, path, body - 9)
            else:
                yield from _one(opcode, data, path, body - 9)
        raise _Truncated(f"{path}: truncated: the file ends at byte {size} without a footer",
                         pos, size)
    except _Truncated as err:
        if not allow_truncated:
            raise MCAPError(str(err)) from None
        lost = err.size - err.intact
        warnings.warn(f"{path}: truncated: read the intact records up to byte {err.intact}; "
                      f"{lost} byte(s) ({100.0 * lost / max(err.size, 1):.1f}% of the file) "
                      "after it are lost", UserWarning, stacklevel=2)
    finally:
        f.close()


def _one(opcode, body, path, at) -> Iterator[Walked]:
    from mcap.records import Channel, Metadata, Schema

    if opcode == _MESSAGE:
        if len(body) < 22:
            raise MCAPError(f"{path}: corrupt Message record near byte {at} "
                            f"({len(body)} bytes, fewer than its 22-byte header)")
        yield Walked("message", (struct.unpack_from("<H", body, 0)[0], body), at)
    elif opcode == _SCHEMA:
        yield Walked("schema", _parse(Schema, body, path, at), at)
    elif opcode == _CHANNEL:
        yield Walked("channel", _parse(Channel, body, path, at), at)
    elif opcode == _METADATA:
        yield Walked("metadata", _parse(Metadata, body, path, at), at)


def parse_message(body, path, at):
    """An ``mcap.records.Message`` from a message body yielded by :func:`walk`."""
    from mcap.records import Message

    return _parse(Message, body, path, at, len(body))


def _summary(path: Path):
    """``(schemas, channels, statistics)`` from the summary section, or None if absent."""
    from mcap.records import Channel, Schema, Statistics

    f, size = _open(path)
    try:
        if size < len(MAGIC) + _TAIL:
            raise MCAPError(f"{path}: truncated: {size} bytes is too short for an MCAP file")
        f.seek(size - _TAIL)
        tail = f.read(_TAIL)
        opcode, length, summary_start, _, _ = struct.unpack_from("<BQQQI", tail, 0)
        if tail[-len(MAGIC):] != MAGIC or opcode != _FOOTER or length != _FOOTER_LEN:
            raise MCAPError(f"{path}: truncated or corrupt: no footer and closing magic at the "
                            "end of the file")
        if summary_start == 0:
            return None
        footer_at = size - _TAIL
        if not len(MAGIC) <= summary_start <= footer_at:
            raise MCAPError(f"{path}: footer points to a summary at byte {summary_start}, "
                            f"outside the file's {size} bytes")
        schemas, channels, stats = {}, {}, None
        for op, body, n in _records(f, path, summary_start, footer_at):
            if op not in (_SCHEMA, _CHANNEL, _STATISTICS):
                continue
            f.seek(body)
            data = f.read(n)
            if op == _SCHEMA:
                s = _parse(Schema, data, path, body - 9)
                schemas[s.id] = s
            elif op == _CHANNEL:
                c = _parse(Channel, data, path, body - 9)
                channels[c.id] = c
            else:
                stats = _parse(Statistics, data, path, body - 9)
        return schemas, channels, stats
    except _Truncated as err:
        raise MCAPError(str(err)) from None
    finally:
        f.close()


def _file_topics(path: Path) -> dict[str, TopicInfo]:
    summary = _summary(path)
    if summary is not None and summary[2] is not None and summary[1]:
        schemas, channels, stats = summary
        for _ in walk(path, messages=False):  # framing check only: chunks are not opened
            pass
        counts = {c.id: int(stats.channel_message_counts.get(c.id, 0))
                  for c in channels.values()}
    else:  # no summary (or no statistics in it): a bounded scan of the data section
        schemas, channels, counts = {}, {}, {}
        for item in walk(path):
            if item.kind == "schema":
                schemas[item.record.id] = item.record
            elif item.kind == "channel":
                channels[item.record.id] = item.record
            elif item.kind == "message":
                cid = item.record[0]
                counts[cid] = counts.get(cid, 0) + 1
        unknown = sorted(set(counts) - set(channels))
        if unknown:
            raise MCAPError(f"{path}: messages on channel id(s) {unknown} that no Channel "
                            "record defines")
    out: dict[str, TopicInfo] = {}
    for cid, c in sorted(channels.items()):
        schema = schemas.get(c.schema_id)
        name = schema.name if schema is not None else ""
        prev = out.get(c.topic)
        n = counts.get(cid, 0) + (prev.message_count if prev else 0)
        out[c.topic] = TopicInfo(name, c.message_encoding, n)
    return out


def mcap_topics(path) -> dict[str, TopicInfo]:
    """Topics of a recording with their schema, encoding and message count.

    Counts come from the summary section's Statistics record when the file has one,
    otherwise from a bounded scan of the data section. A rosbag2 folder (several
    ``.mcap`` files and a ``metadata.yaml``) counts as one recording: its files' counts
    are added up.

    Args:
        path: an ``.mcap`` file or a rosbag2 folder.

    Returns:
        ``{topic: TopicInfo(schema_name, message_encoding, message_count)}``, topics in
        the order of their channel ids.

    Raises:
        MCAPError: a malformed file.
        FileNotFoundError: ``path`` does not exist.
    """
    out: dict[str, TopicInfo] = {}
    for f in recording_files(path):
        for topic, info in _file_topics(f).items():
            prev = out.get(topic)
            out[topic] = info if prev is None else prev._replace(
                message_count=prev.message_count + info.message_count)
    return out

"""``read_mcap``: a recording's topics -> resampled, cut :class:`~ivadjax._types.Episodes`.

The rule (see ``docs/recordings.md``):

* **Clock.** Each message's time is its header stamp (``spec.clock == "header"``, the
  default, when the message has one) or its log time.
* **Grid.** Within an episode window the grid runs at ``spec.rate`` from the first time
  at which *every* signal topic (and the annotation topic, when the recording has one)
  has a sample, to the last time at which all still have one: nothing is extrapolated
  and no frame is emitted before a topic's first message.
* **Signals** are linearly interpolated between their two neighbouring samples.
* **Gaps.** A pause longer than ``spec.max_gap`` between two samples of a signal topic is
  never interpolated across: the episode is split there (``on_gap="split"``), or a
  ``ValueError`` names the topic and the gap (``on_gap="raise"``). No NaN is produced.
* **Annotations** (skill, phase, label, anomaly) and **camera frames** are held: each
  grid time takes the latest message at or before it (causal, never a future one).
"""

from __future__ import annotations

import os
import warnings
from typing import Mapping, Optional

import numpy as np

from ivadjax._types import Episodes
from ivadjax.io import _decode as D
from ivadjax.io import _resample as R
from ivadjax.io._mcap_scan import (MAX_CHUNK_BYTES, MCAPError, parse_message, recording_files,
                                   walk)
from ivadjax.io._spec import DEFAULT_FIELDS, RecordingSpec, load_spec, spec_from_dict

__all__ = ["read_mcap"]

_PROGRESS_BYTES = 64 << 20  # show a progress bar from this many bytes on (progress=None)


class _Topic:
    """Samples collected for one topic (times in ns, in arrival order until sorted)."""

    def __init__(self, role: str):
        self.role = role  # signal | image | marker | annotation
        self.t: list[int] = []
        self.v: list = []
        self.seen = False  # a channel with this topic exists


def _as_spec(spec) -> RecordingSpec:
    if isinstance(spec, RecordingSpec):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        return load_spec(spec)
    if isinstance(spec, Mapping):
        return spec_from_dict(spec)
    raise ValueError(f"spec must be a RecordingSpec, a mapping or a spec file path, got "
                     f"{type(spec).__name__}")


def _roles(spec: RecordingSpec) -> dict[str, str]:
    roles = {s.topic: "signal" for s in spec.signals}
    for topic, role in ((spec.image_topic, "image"), (spec.marker_topic, "marker"),
                        (spec.annotation_topic, "annotation")):
        if topic is None:
            continue
        if topic in roles:
            raise ValueError(f"topic {topic!r} is given two roles in the spec "
                             f"({roles[topic]} and {role})")
        roles[topic] = role
    return roles


def _collect(files, spec: RecordingSpec, *, allow_truncated, progress, max_chunk_bytes):
    roles = _roles(spec)
    sigs = {s.topic: s for s in spec.signals}
    topics = {t: _Topic(r) for t, r in roles.items()}
    names: dict[str, list[str]] = {}
    all_topics: set[str] = set()
    bar = _progress_bar(files, progress)
    try:
        for path in files:
            schemas, channels, decoders = {}, {}, {}
            tick = bar.update if bar is not None else None
            for item in walk(path, allow_truncated=allow_truncated, progress=tick,
                             max_chunk_bytes=max_chunk_bytes):
                if item.kind == "schema":
                    schemas[item.record.id] = item.record
                elif item.kind == "channel":
                    ch = item.record
                    channels[ch.id] = ch
                    all_topics.add(ch.topic)
                    if ch.topic in topics:
                        topics[ch.topic].seen = True
                        if ch.schema_id != 0 and ch.schema_id not in schemas:
                            raise MCAPError(f"{path}: topic {ch.topic!r} refers to schema id "
                                            f"{ch.schema_id}, which the file does not define")
                        decoders[ch.id] = D.make_decoder(schemas.get(ch.schema_id), ch, path)
                elif item.kind == "message":
                    cid, body = item.record
                    if cid not in decoders:
                        if cid not in channels:
                            raise MCAPError(f"{path}: a message near byte {item.offset} is on "
                                            f"channel id {cid}, which no Channel record defines")
                        continue
                    ch = channels[cid]
                    rec = parse_message(body, path, item.offset)
                    msg = decoders[cid](rec.data)
                    stamp = D.header_stamp(msg) if spec.clock == "header" else None
                    top = topics[ch.topic]
                    top.t.append(int(rec.log_time if stamp is None else stamp))
                    if top.role == "signal":
                        top.v.append(_signal_values(msg, sigs[ch.topic], names, path))
                    elif top.role == "image":
                        top.v.append(msg)
                    elif top.role == "marker":
                        top.v.append((D.message_text(msg),
                                      msg if isinstance(msg, dict) else {}))
                    else:
                        top.v.append(D.message_dict(msg))
    finally:
        if bar is not None:
            bar.close()
    for topic, top in topics.items():
        if not top.seen:
            raise ValueError(f"topic {topic!r} of the spec is not in the recording; it has "
                             f"{sorted(all_topics)}")
        if top.role == "signal" and not top.t:
            raise ValueError(f"signal topic {topic!r} has no messages")
    return topics, names


def _signal_values(msg, sig, names, path) -> np.ndarray:
    fields = sig.fields
    if not fields:
        schema = type(msg).__name__
        fields = next((f for k, f in DEFAULT_FIELDS.items()
                       if k.split("/")[-1].split(".")[-1] == schema), None)
        if fields is None:
            raise ValueError(f"signal {sig.topic!r} names no fields and its message type "
                             f"{schema!r} has no default; known defaults: "
                             f"{sorted(DEFAULT_FIELDS)}")
    try:
        v = D.values_of(msg, fields)
    except (AttributeError, KeyError, IndexError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: signal {sig.topic!r}: field(s) {list(fields)} not readable "
                         f"from a {type(msg).__name__} message: {type(err).__name__} {err}"
                         ) from None
    if sig.topic not in names:
        cols = list(sig.names) if sig.names else D.column_names(msg, fields)
        if len(cols) != len(v):
            raise ValueError(f"signal {sig.topic!r}: {len(sig.names)} names for the {len(v)} "
                             f"values of fields {list(fields)}")
        names[sig.topic] = cols
    elif len(v) != len(names[sig.topic]):
        raise ValueError(f"{path}: signal {sig.topic!r}: a message has {len(v)} values, the "
                         f"first had {len(names[sig.topic])}")
    return v


def _progress_bar(files, progress):
    total = sum(os.path.getsize(f) for f in files)
    if progress is None:
        progress = total >= _PROGRESS_BYTES
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="B", unit_scale=True, desc="reading MCAP", leave=False)


# ---- episode windows ------------------------------------------------------------------------


def _windows(topics, spec: RecordingSpec) -> list[tuple[int, int, Optional[str]]]:
    stamps = [t for top in topics.values() for t in (min(top.t), max(top.t)) if top.t]
    start, end = min(stamps), max(stamps)
    if spec.marker_topic is not None:
        m = topics[spec.marker_topic]
        order = np.argsort(np.asarray(m.t, np.int64), kind="stable")
        out, open_at, meta = [], None, None
        for i in order:
            text, extra = m.v[i]
            word = text.strip().lower()
            if word.startswith("start"):
                if open_at is not None:
                    out.append((open_at, m.t[i], meta))
                open_at, meta = m.t[i], extra.get("anomaly")
            elif word.startswith(("end", "stop")) and open_at is not None:
                out.append((open_at, m.t[i], meta))
                open_at = None
        if open_at is not None:
            out.append((open_at, end, meta))
        if not out:
            raise ValueError(f"marker topic {spec.marker_topic!r} has no 'start' marker")
        return out
    if spec.time_ranges:
        return [(start + int(a * 1e9), start + int(b * 1e9), None) for a, b in spec.time_ranges]
    return [(start, end, None)]


def _within(top, s, e):
    t = np.asarray(top.t, np.int64)
    keep = (t >= s) & (t <= e)
    return t[keep], [v for v, k in zip(top.v, keep) if k]


def _pieces(topics, spec, window) -> list[tuple[int, int]]:
    s, e, _ = window
    max_gap = int(round(spec.max_gap * 1e9))
    cuts = []
    for topic, top in topics.items():
        if top.role != "signal":
            continue
        t, _ = _within(top, s, e)
        for a, b in R.gaps(np.unique(t), max_gap):
            if spec.on_gap == "raise":
                raise ValueError(f"signal topic {topic!r} has a gap of {(b - a) / 1e9:.3f} s "
                                 f"at {(a - s) / 1e9:.3f} s into the episode (max_gap "
                                 f"{spec.max_gap} s)")
            cuts.append((a, b))
    return R.split_window((s, e), cuts)


def _episode(topics, spec, names, piece, skills: list, anomalies: list, marker_anomaly):
    s, e = piece
    step = int(round(1e9 / spec.rate))
    series = []
    for sig in spec.signals:
        t, v = _within(topics[sig.topic], s, e)
        if len(t) == 0:
            return None
        t, v = R.sorted_samples(t, np.stack(v))
        series.append((t, v))
    t0 = max(t[0] for t, _ in series)
    t1 = min(t[-1] for t, _ in series)
    ann = topics.get(spec.annotation_topic) if spec.annotation_topic else None
    if ann is not None and ann.t:
        ann_t, ann_v = R.sorted_samples(ann.t, np.arange(len(ann.t)))
        t0 = max(t0, int(ann_t[0]))
    grid = R.uniform_grid(t0, t1, step)
    if len(grid) < spec.min_frames:
        return None
    feats = np.concatenate([R.interp_linear(t, v, grid) for t, v in series], axis=1)
    T = len(grid)
    if ann is not None and ann.t:
        idx = R.latest_at_or_before(ann_t, grid)
        recs = [ann.v[int(ann_v[i])] for i in idx]
        skill = np.array([_index(r.get("skill", skills[0] if skills else "task"), skills)
                          for r in recs], np.int32)
        label = np.array([bool(r.get("label", False)) for r in recs], bool)
        if all("phase" in r for r in recs):
            phase = np.array([float(r["phase"]) for r in recs], np.float32)
        else:
            phase = _run_phase(skill)
        kinds = [r.get("anomaly") for r in recs if r.get("anomaly") not in (None, "none")]
        kind = marker_anomaly or (kinds[0] if kinds else None)
    else:
        if not skills:
            skills.append("task")
        skill = np.zeros(T, np.int32)
        label = np.zeros(T, bool)
        phase = _run_phase(skill)
        kind = marker_anomaly
    if kind is None and label.any():
        kind = "unknown"
    anomaly = _index(kind or "none", anomalies)
    return dict(grid=grid, features=feats, skill=skill, label=label, phase=phase,
                anomaly=anomaly)


def _index(name, names: list) -> int:
    if isinstance(name, (int, np.integer)) and not isinstance(name, bool):
        if not 0 <= int(name) < len(names):
            raise ValueError(f"annotation index {name} is out of range for the names {names}")
        return int(name)
    name = str(name)
    if name not in names:
        names.append(name)
    return names.index(name)


def _run_phase(skill: np.ndarray) -> np.ndarray:
    """0 -> 1 linearly within each contiguous run of one skill."""
    phase = np.zeros(len(skill), np.float32)
    edges = np.concatenate([[0], np.flatnonzero(np.diff(skill)) + 1, [len(skill)]])
    for a, b in zip(edges[:-1], edges[1:]):
        phase[a:b] = np.linspace(0.0, 1.0, b - a) if b - a > 1 else 0.0
    return phase


# ---- frames and stacking --------------------------------------------------------------------


def _frames(topics, spec, grids, T):
    import cv2

    top = topics[spec.image_topic]
    if not top.t:
        raise ValueError(f"image topic {spec.image_topic!r} has no messages")
    order = np.argsort(np.asarray(top.t, np.int64), kind="stable")
    t = np.asarray(top.t, np.int64)[order]
    fi = np.arange(spec.frame_every - 1, T, spec.frame_every)
    idx = np.stack([R.latest_at_or_before(t, g[np.minimum(fi, len(g) - 1)]) for g in grids])
    ok = (idx >= 0).all(axis=0)
    fi, idx = fi[ok], idx[:, ok]
    if len(fi) == 0:
        raise ValueError(f"image topic {spec.image_topic!r} has no frame at or before any "
                         "camera frame time of the episodes")
    cache: dict[int, np.ndarray] = {}
    out = []
    for row in idx:
        frames = []
        for i in row:
            i = int(order[i])
            if i not in cache:
                img = D.decode_image(top.v[i], f"image topic {spec.image_topic!r}")
                if spec.image_size is not None:
                    h, w = spec.image_size
                    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                cache[i] = img
            frames.append(cache[i])
        shapes = {f.shape for f in frames}
        if len(shapes) > 1 or (out and out[0][0].shape != frames[0].shape):
            raise ValueError(f"image topic {spec.image_topic!r} has frames of different sizes "
                             f"{sorted(shapes)}; set image_size in the spec")
        out.append(frames)
    return np.asarray(out, np.uint8), fi.astype(np.int32)


def _fit(x: np.ndarray, T: int) -> np.ndarray:
    if len(x) >= T:
        return x[:T]
    return np.concatenate([x, np.repeat(x[-1:], T - len(x), axis=0)])


def read_mcap(path, spec, *, allow_truncated: bool = False, progress: Optional[bool] = None,
              max_chunk_bytes: int = MAX_CHUNK_BYTES) -> Episodes:
    """Reads a recording into :class:`~ivadjax._types.Episodes`.

    Args:
        path: an ``.mcap`` file or a rosbag2 folder (its files are read as one timeline).
        spec: a :class:`~ivadjax.io.RecordingSpec`, a mapping, or a YAML/JSON/gin file.
        allow_truncated: read what is intact of a truncated file (with a warning saying
            how many bytes were lost) instead of raising.
        progress: show a progress bar (default: for recordings of 64 MiB or more).
        max_chunk_bytes: largest decompressed chunk accepted.

    Returns:
        ``Episodes`` with ``features [B, T, F]`` (float32, the spec's signals in order),
        ``phase``, ``skill``, ``label [B, T]``, ``anomaly [B]``, ``onset [B]`` (first
        labelled frame, -1 if none), ``dt = 1 / spec.rate`` and, with an image topic,
        ``frames [B, Tf, H, W, 3]`` and ``frame_index [Tf]``.

    Raises:
        MCAPError: a malformed file, an undecodable encoding or schema.
        ValueError: the spec does not match the recording (missing topic, unreadable
            field, a gap with ``on_gap="raise"``, no episode long enough).
    """
    spec = _as_spec(spec)
    files = recording_files(path)
    topics, names = _collect(files, spec, allow_truncated=allow_truncated, progress=progress,
                             max_chunk_bytes=max_chunk_bytes)
    skills, anomalies = list(spec.skill_names), list(spec.anomaly_names)
    ann = topics.get(spec.annotation_topic) if spec.annotation_topic else None
    if ann is not None and ann.t:  # skill names in order of appearance
        for i in np.argsort(np.asarray(ann.t, np.int64), kind="stable"):
            if "skill" in ann.v[i]:
                _index(ann.v[i]["skill"], skills)
    eps, dropped = [], 0
    for window in _windows(topics, spec):
        for piece in _pieces(topics, spec, window):
            ep = _episode(topics, spec, names, piece, skills, anomalies, window[2])
            if ep is None:
                dropped += 1
            else:
                eps.append(ep)
    if dropped:
        warnings.warn(f"{path}: {dropped} episode piece(s) shorter than min_frames="
                      f"{spec.min_frames} (or without samples of every signal) were dropped",
                      UserWarning, stacklevel=2)
    if not eps:
        raise ValueError(f"{path}: no episode of at least {spec.min_frames} frames in which "
                         "every signal topic has samples")
    lengths = [len(ep["grid"]) for ep in eps]
    T = min(lengths) if spec.align == "truncate" else max(lengths)
    if len(set(lengths)) > 1 and spec.align == "truncate":
        warnings.warn(f"{path}: episodes of {min(lengths)}..{max(lengths)} frames truncated "
                      f"to {T} (align='truncate')", UserWarning, stacklevel=2)
    stack = lambda k: np.stack([_fit(ep[k], T) for ep in eps])  # noqa: E731
    label = stack("label")
    onset = np.where(label.any(axis=1), label.argmax(axis=1), -1).astype(np.int32)
    frames = frame_index = None
    if spec.image_topic is not None:
        grids = [ep["grid"][:T] for ep in eps]
        frames, frame_index = _frames(topics, spec, grids, T)
    feature_names = tuple(n for s in spec.signals for n in names[s.topic])
    if len(set(feature_names)) != len(feature_names):
        raise ValueError(f"feature names repeat: {list(feature_names)}; give Signal.names")
    return Episodes(features=stack("features").astype(np.float32),
                    phase=stack("phase").astype(np.float32),
                    skill=stack("skill").astype(np.int32), label=label,
                    anomaly=np.array([ep["anomaly"] for ep in eps], np.int32),
                    frames=frames, frame_index=frame_index, feature_names=feature_names,
                    skill_names=tuple(skills), anomaly_names=tuple(anomalies),
                    dt=1.0 / spec.rate, onset=onset)

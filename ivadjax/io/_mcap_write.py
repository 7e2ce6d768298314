"""``write_mcap``: episodes and expert results -> an MCAP file Foxglove opens as is.

Written with the Foxglove SDK (``foxglove-sdk``): its ``MCAPWriter`` and well-known
schemas (protobuf) for images, annotations, joints, transforms and logs, and JSON
channels (with a JSON schema) for features, annotations and scores, so that Foxglove's
Plot panel finds every number by path (``/ivadjax/expert/gmr.conf``). Episodes follow
one another on one timeline, ``gap`` seconds apart, between ``start``/``end`` markers;
:func:`written_spec` gives the :class:`~ivadjax.io.RecordingSpec` that reads them back.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np

from ivadjax._checks import check_episodes, check_range
from ivadjax._types import ExpertOutput
from ivadjax.io._spec import RecordingSpec, Signal

__all__ = ["write_mcap", "written_spec", "TOPICS"]

#: Topics written by :func:`write_mcap`.
TOPICS = {
    "markers": "/ivadjax/episode",
    "features": "/ivadjax/features",
    "annotation": "/ivadjax/annotation",
    "joints": "/robot/joint_states",
    "tf": "/tf",
    "camera": "/camera/image",
    "overlay": "/camera/annotations",
    "masks": "/camera/masks",
    "expert": "/ivadjax/expert/",  # + expert name
    "alarms": "/ivadjax/alarms",
}
_EPOCH_NS = 1_700_000_000 * 1_000_000_000  # a fixed start so files are reproducible
_NUM = {"type": "number"}


def _schema(name: str, properties: dict):
    import foxglove

    doc = {"type": "object", "title": name, "properties": properties}
    return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(doc).encode())


def _ts(ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=int(ns // 1_000_000_000), nsec=int(ns % 1_000_000_000))


def _stamp(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def _as_outputs(outputs) -> dict:
    if outputs is None:
        return {}
    if isinstance(outputs, ExpertOutput):
        return {"fused": outputs}
    if not isinstance(outputs, Mapping):
        raise ValueError(f"outputs must map expert names to ExpertOutput, got "
                         f"{type(outputs).__name__}")
    return dict(outputs)


def _check_outputs(outs: dict, b: int, t: int) -> dict:
    clean = {}
    for name, o in outs.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise ValueError(f"outputs keys must be names without '/', got {name!r}")
        fields = {}
        for f in ("score", "eps", "pred", "conf"):
            a = np.asarray(getattr(o, f, None))
            if a.shape != (b, t):
                raise ValueError(f"outputs[{name!r}].{f} must have shape [B, T] = {(b, t)}, "
                                 f"got {a.shape}")
            fields[f] = a
        clean[name] = fields
    return clean


def _finite(x) -> Optional[float]:
    x = float(x)
    return x if math.isfinite(x) else None


def _encode_frame(img: np.ndarray, fmt: str) -> bytes:
    import cv2

    ok, buf = cv2.imencode("." + fmt, cv2.cvtColor(np.asarray(img, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"could not encode a frame as {fmt}")
    return buf.tobytes()


def _ee_transform(names, row, ns):
    """world -> end_effector from ee_x/ee_y/ee_z (and ee_pitch about y), or None."""
    from foxglove.messages import FrameTransform, Quaternion, Vector3

    idx = {n: i for i, n in enumerate(names)}
    if not all(k in idx for k in ("ee_x", "ee_y", "ee_z")):
        return None
    pitch = float(row[idx["ee_pitch"]]) if "ee_pitch" in idx else 0.0
    return FrameTransform(timestamp=_ts(ns), parent_frame_id="world",
                          child_frame_id="end_effector",
                          translation=Vector3(x=float(row[idx["ee_x"]]),
                                              y=float(row[idx["ee_y"]]),
                                              z=float(row[idx["ee_z"]])),
                          rotation=Quaternion(x=0.0, y=math.sin(pitch / 2), z=0.0,
                                              w=math.cos(pitch / 2)))


def write_mcap(path, episodes, outputs=None, *, joint_features: Optional[Sequence[str]] = None,
               alarm_expert: Optional[str] = None, gap: float = 1.0,
               image_format: str = "png", start_time_ns: int = _EPOCH_NS,
               overwrite: bool = False, compression: Optional[str] = "zstd") -> Path:
    """Writes episodes (and per-frame expert results) to an MCAP file for Foxglove.

    Channels (topic: schema, content; times are ``start + frame * dt``):

    * ``/ivadjax/episode``: JSON ``{"event": "start"|"end", "episode", "anomaly"}``;
    * ``/ivadjax/features``: JSON, one number per feature name, every frame;
    * ``/ivadjax/annotation``: JSON ``{"skill", "phase", "label", "anomaly"}``, every frame;
    * ``/robot/joint_states``: ``foxglove.JointStates`` of ``joint_features``;
    * ``/tf``: ``foxglove.FrameTransforms`` world -> end_effector (from ``ee_x/y/z``,
      ``ee_pitch``), when those features exist;
    * ``/camera/image``: ``foxglove.CompressedImage`` of every camera frame;
    * ``/camera/annotations``: ``foxglove.ImageAnnotations`` on each frame: the alarm
      expert's confidence as text, and a red outline of the image when it alarms;
    * ``/camera/masks``: ``foxglove.ImageAnnotations`` outlining each segmentation class
      of the frame (the hazard or object masks), when the episodes have segmentation;
    * ``/ivadjax/expert/<name>``: JSON ``{"score", "eps", "pred", "conf"}`` per frame,
      for every entry of ``outputs`` (``"fused"`` for the fused result);
    * ``/ivadjax/alarms``: ``foxglove.Log`` (level WARNING) at each alarm (a frame whose
      ``pred`` turns on).

    Args:
        path: the ``.mcap`` file to write.
        episodes: :class:`~ivadjax._types.Episodes`.
        outputs: ``{name: ExpertOutput [B, T]}`` (a single ExpertOutput is ``"fused"``).
        joint_features: feature names written as joints (default: names starting
            with ``joint``, and ``slide``).
        alarm_expert: whose ``pred`` raises alarms (default ``"fused"`` if present,
            else every expert).
        gap: seconds between consecutive episodes on the timeline.
        image_format: ``"png"`` (lossless) or ``"jpg"``.
        start_time_ns: time of the first frame.
        overwrite: replace an existing file.
        compression: ``"zstd"``, ``"lz4"`` or None.

    Returns:
        The path written.
    """
    import foxglove
    from foxglove import channels as C
    from foxglove import messages as M
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ep = check_episodes(episodes)
    gap = check_range("gap", gap, low=0)
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    comp = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, None: None}
    if compression not in comp:
        raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
    path = Path(path)
    if path.exists() and not overwrite:
        raise ValueError(f"path {str(path)!r} exists; pass overwrite=True to replace it")
    B, T, F = ep.features.shape
    feats = np.asarray(ep.features, np.float64)
    names = tuple(ep.feature_names)
    skill, phase = np.asarray(ep.skill), np.asarray(ep.phase)
    label, anomaly = np.asarray(ep.label, bool), np.asarray(ep.anomaly)
    outs = _check_outputs(_as_outputs(outputs), B, T)
    if alarm_expert is not None and alarm_expert not in outs:
        raise ValueError(f"alarm_expert {alarm_expert!r} is not one of {sorted(outs)}")
    alarm_from = [alarm_expert] if alarm_expert else (["fused"] if "fused" in outs
                                                      else sorted(outs))
    if joint_features is None:
        joint_features = [n for n in names if n.startswith("joint") or n == "slide"]
    jidx = [ep.feature_index(n) for n in joint_features]
    frames = None if ep.frames is None else np.asarray(ep.frames)
    fidx = None if ep.frame_index is None else np.asarray(ep.frame_index)
    dt_ns = int(round(ep.dt * 1e9))
    ep_ns = (T - 1) * dt_ns + int(round(gap * 1e9))

    ctx = foxglove.Context()
    opts = MCAPWriteOptions(compression=comp[compression], profile="",
                            compression_threads=0)
    writer = foxglove.open_mcap(str(path), allow_overwrite=overwrite, context=ctx,
                                writer_options=opts)
    try:
        ch_mark = foxglove.Channel(TOPICS["markers"], context=ctx,
                                   message_encoding="json", schema=_schema(
            "ivadjax.EpisodeMarker", {"event": {"type": "string"}, "episode": _NUM,
                                      "anomaly": {"type": "string"}}))
        ch_feat = foxglove.Channel(TOPICS["features"], context=ctx,
                                   message_encoding="json", schema=_schema(
            "ivadjax.Features", {"timestamp": {"type": "object"},
                                 **{n: _NUM for n in names}}))
        ch_ann = foxglove.Channel(TOPICS["annotation"], context=ctx,
                                   message_encoding="json", schema=_schema(
            "ivadjax.Annotation", {"skill": {"type": "string"}, "skill_index": _NUM,
                                   "phase": _NUM, "label": {"type": "boolean"},
                                   "anomaly": {"type": "string"}}))
        ch_exp = {n: foxglove.Channel(TOPICS["expert"] + n, context=ctx,
                                   message_encoding="json", schema=_schema(
            "ivadjax.ExpertOutput", {"score": _NUM, "eps": _NUM, "pred": {"type": "boolean"},
                                     "conf": _NUM})) for n in outs}
        ch_joint = C.JointStatesChannel(TOPICS["joints"], context=ctx) if jidx else None
        has_tf = all(k in names for k in ("ee_x", "ee_y", "ee_z"))
        ch_tf = C.FrameTransformsChannel(TOPICS["tf"], context=ctx) if has_tf else None
        ch_img = C.CompressedImageChannel(TOPICS["camera"], context=ctx) \
            if frames is not None else None
        ch_over = C.ImageAnnotationsChannel(TOPICS["overlay"], context=ctx) \
            if frames is not None and outs else None
        ch_log = C.LogChannel(TOPICS["alarms"], context=ctx) if outs else None
        seg = None if frames is None or ep.segmentation is None else np.asarray(ep.segmentation)
        ch_mask = C.ImageAnnotationsChannel(TOPICS["masks"], context=ctx) \
            if seg is not None else None
        writer.write_metadata("ivadjax", {
            "feature_names": json.dumps(list(names)), "skill_names": json.dumps(
                list(ep.skill_names)), "anomaly_names": json.dumps(list(ep.anomaly_names)),
            "dt": repr(float(ep.dt)), "num_episodes": str(B),
            "experts": json.dumps(sorted(outs)), "has_frames": str(frames is not None),
            "frame_every": str(int(np.diff(fidx)[0]) if fidx is not None and len(fidx) > 1
                               else 1)})
        skill_names, anomaly_names = tuple(ep.skill_names), tuple(ep.anomaly_names)
        for b in range(B):
            base = int(start_time_ns) + b * ep_ns
            kind = anomaly_names[int(anomaly[b])] if int(anomaly[b]) < len(anomaly_names) \
                else str(int(anomaly[b]))
            ch_mark.log({"event": "start", "episode": b, "anomaly": kind}, log_time=base)
            frame_at = {} if fidx is None else {int(j): i for i, j in enumerate(fidx)}
            for k in range(T):
                ns = base + k * dt_ns
                row = feats[b, k]
                ch_feat.log({"timestamp": _stamp(ns),
                             **{n: _finite(x) for n, x in zip(names, row)}}, log_time=ns)
                s = int(skill[b, k])
                ch_ann.log({"skill": skill_names[s] if s < len(skill_names) else str(s),
                            "skill_index": s, "phase": float(phase[b, k]),
                            "label": bool(label[b, k]), "anomaly": kind}, log_time=ns)
                for n, o in outs.items():
                    ch_exp[n].log({f: (bool(o[f][b, k]) if f == "pred" else
                                       _finite(o[f][b, k])) for f in o}, log_time=ns)
                if ch_joint is not None:
                    ch_joint.log(M.JointStates(timestamp=_ts(ns), joints=[
                        M.JointState(name=joint_features[i], position=float(row[j]))
                        for i, j in enumerate(jidx)]), log_time=ns)
                if ch_tf is not None:
                    ch_tf.log(M.FrameTransforms(transforms=[_ee_transform(names, row, ns)]),
                              log_time=ns)
                for n in alarm_from:
                    p = outs[n]["pred"][b]
                    if p[k] and (k == 0 or not p[k - 1]):
                        ch_log.log(M.Log(timestamp=_ts(ns), level=M.LogLevel.Warning,
                                         name=f"ivadjax/{n}",
                                         message=f"alarm: {n} flags episode {b} at "
                                         f"{k * ep.dt:.2f} s (frame {k}, conf "
                                         f"{float(outs[n]['conf'][b, k]):.2f})"), log_time=ns)
                if k in frame_at:
                    i = frame_at[k]
                    img = frames[b, i]
                    ch_img.log(M.CompressedImage(timestamp=_ts(ns), frame_id="camera",
                                                 data=_encode_frame(img, image_format),
                                                 format=image_format), log_time=ns)
                    if ch_over is not None:
                        ch_over.log(_overlay(M, outs[alarm_from[0]], b, k, img.shape, ns),
                                    log_time=ns)
                    if ch_mask is not None:
                        ch_mask.log(_mask_outlines(M, seg[b, i], ep.segmentation_names, ns),
                                    log_time=ns)
            ch_mark.log({"event": "end", "episode": b, "anomaly": kind},
                        log_time=base + (T - 1) * dt_ns)
    finally:
        writer.close()
    return path


def _overlay(M, out, b, k, shape, ns):
    h, w = shape[:2]
    alarm = bool(out["pred"][b, k])
    red = M.Color(r=1.0, g=0.1, b=0.1, a=1.0)
    green = M.Color(r=0.1, g=0.8, b=0.2, a=1.0)
    texts = [M.TextAnnotation(timestamp=_ts(ns), position=M.Point2(x=2.0, y=2.0),
                              text=f"conf {float(out['conf'][b, k]):.2f}"
                              + (" ALARM" if alarm else ""),
                              font_size=max(8.0, h / 10), text_color=red if alarm else green,
                              background_color=M.Color(r=0, g=0, b=0, a=0.5))]
    points = []
    if alarm:
        corners = [(0.5, 0.5), (w - 0.5, 0.5), (w - 0.5, h - 0.5), (0.5, h - 0.5)]
        points.append(M.PointsAnnotation(timestamp=_ts(ns), type=M.PointsAnnotationType.LineLoop,
                                         points=[M.Point2(x=x, y=y) for x, y in corners],
                                         outline_color=red, thickness=2.0))
    return M.ImageAnnotations(texts=texts, points=points)


def _mask_outlines(M, seg, names, ns):
    """``foxglove.ImageAnnotations`` outlining each segmentation class of one frame
    (class 0, the background, left out), labelled by its name."""
    import cv2

    palette = ((1.0, 0.6, 0.0), (0.0, 0.7, 1.0), (0.9, 0.2, 0.9), (1.0, 1.0, 0.2),
               (0.2, 1.0, 0.4), (1.0, 0.3, 0.3))
    points, texts = [], []
    for c in np.unique(seg):
        if c == 0:
            continue
        r, g, b_ = palette[(int(c) - 1) % len(palette)]
        color = M.Color(r=r, g=g, b=b_, a=1.0)
        contours, _ = cv2.findContours((seg == c).astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        for cnt in contours:
            pts = cnt[:, 0, :].astype(float)
            if len(pts) < 2:
                continue
            points.append(M.PointsAnnotation(
                timestamp=_ts(ns), type=M.PointsAnnotationType.LineLoop,
                points=[M.Point2(x=float(x), y=float(y)) for x, y in pts],
                outline_color=color, thickness=1.0))
        y, x = np.argwhere(seg == c)[0]
        name = names[int(c)] if int(c) < len(names) else str(int(c))
        texts.append(M.TextAnnotation(timestamp=_ts(ns), position=M.Point2(x=float(x), y=float(y)),
                                      text=name, font_size=8.0, text_color=color))
    return M.ImageAnnotations(texts=texts, points=points)


def written_spec(path_or_episodes, **overrides) -> RecordingSpec:
    """The :class:`RecordingSpec` that reads a :func:`write_mcap` file back.

    Args:
        path_or_episodes: a file written by :func:`write_mcap` (its ``ivadjax``
            metadata record names the features), or the Episodes that were written.
        **overrides: further :class:`RecordingSpec` fields (e.g. ``rate``).
    """
    from ivadjax._types import Episodes

    if isinstance(path_or_episodes, Episodes):
        ep = path_or_episodes
        names, skills, kinds, dt = (tuple(ep.feature_names), tuple(ep.skill_names),
                                    tuple(ep.anomaly_names), float(ep.dt))
        frames = ep.frames is not None
        every = int(np.diff(np.asarray(ep.frame_index))[0]) if frames and \
            len(ep.frame_index) > 1 else 1
    else:
        meta = _metadata(path_or_episodes)
        names = tuple(json.loads(meta["feature_names"]))
        skills = tuple(json.loads(meta["skill_names"]))
        kinds = tuple(json.loads(meta["anomaly_names"]))
        dt = float(meta["dt"])
        frames, every = meta.get("has_frames") == "True", int(meta.get("frame_every", 1))
    kw = dict(signals=(Signal(TOPICS["features"], fields=names, names=names),),
              rate=1.0 / dt, clock="header", max_gap=max(2.5 * dt, 0.05),
              marker_topic=TOPICS["markers"], annotation_topic=TOPICS["annotation"],
              skill_names=skills, anomaly_names=kinds,
              image_topic=TOPICS["camera"] if frames else None, frame_every=every)
    kw.update(overrides)
    return RecordingSpec(**kw)


def _metadata(path) -> dict:
    from ivadjax.io._mcap_scan import walk

    for item in walk(path, messages=False):
        if item.kind == "metadata" and item.record.name == "ivadjax":
            return dict(item.record.metadata)
    raise ValueError(f"{path} has no 'ivadjax' metadata record (not written by write_mcap)")

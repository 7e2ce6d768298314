"""What to read from a recording: topics and fields -> features, clock, rate, cutting.

A :class:`RecordingSpec` is plain data (frozen dataclasses), built in Python, from a
mapping (:func:`spec_from_dict`) or from a YAML, JSON or gin file (:func:`load_spec`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Mapping, Optional

from ivadjax._checks import check_choice, check_positive_int, check_range

__all__ = ["Signal", "RecordingSpec", "spec_from_dict", "load_spec", "DEFAULT_FIELDS"]

#: Fields read when a :class:`Signal` names none, per schema (ROS 2 and Foxglove names).
DEFAULT_FIELDS = {
    "sensor_msgs/msg/JointState": ("position",),
    "geometry_msgs/msg/WrenchStamped": ("wrench.force.x", "wrench.force.y", "wrench.force.z",
                                        "wrench.torque.x", "wrench.torque.y",
                                        "wrench.torque.z"),
    "geometry_msgs/msg/PoseStamped": ("pose.position.x", "pose.position.y", "pose.position.z",
                                      "pose.orientation.x", "pose.orientation.y",
                                      "pose.orientation.z", "pose.orientation.w"),
    "foxglove.JointStates": ("joints[*].position",),
}


@dataclasses.dataclass(frozen=True)
class Signal:
    """One topic's fields that become feature columns.

    Attributes:
        topic: the topic, e.g. ``/joint_states``.
        fields: field paths into the decoded message: dotted attributes or keys with
            ``[i]`` indices (``wrench.force.x``, ``position[2]``); a path that resolves to
            a sequence (``position``) gives one column per element, and ``[*]`` maps over
            a sequence (``joints[*].position``). Empty: the schema's
            :data:`DEFAULT_FIELDS`.
        names: feature names, one per column (default: the field paths, with ``[i]``
            appended for sequence elements).
        units: optional unit per column (documentation only, e.g. ``"N"``, ``"rad"``).
    """

    topic: str
    fields: tuple = ()
    names: tuple = ()
    units: tuple = ()

    def __post_init__(self):
        if not isinstance(self.topic, str) or not self.topic:
            raise ValueError(f"Signal.topic must be a non-empty string, got {self.topic!r}")
        for name in ("fields", "names", "units"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = (value,)
            value = tuple(value)
            if not all(isinstance(v, str) and v for v in value):
                raise ValueError(f"Signal.{name} of {self.topic!r} must be non-empty strings, "
                                 f"got {value!r}")
            object.__setattr__(self, name, value)
        if self.units and self.names and len(self.units) != len(self.names):
            raise ValueError(f"Signal.units of {self.topic!r} has {len(self.units)} entries "
                             f"for {len(self.names)} names")


@dataclasses.dataclass(frozen=True)
class RecordingSpec:
    """How a recording becomes :class:`~ivadjax._types.Episodes`.

    Attributes:
        signals: the :class:`Signal` topics that make the feature columns, in order.
        rate: grid rate in Hz; every signal is resampled onto ``t0 + k / rate``.
        clock: ``"header"`` (a message's header stamp when it has one, else its log
            time) or ``"log"`` (always the log time).
        max_gap: seconds; a longer pause between two samples of one signal topic is a
            gap (no interpolation across it).
        on_gap: ``"split"`` (the episode is split at the gap, the pieces kept if they
            have at least ``min_frames``) or ``"raise"`` (``ValueError`` naming the topic
            and the gap).
        min_frames: shortest episode kept (in grid frames).
        image_topic: optional ``sensor_msgs/msg/Image``, ``CompressedImage`` or Foxglove
            ``CompressedImage``/``RawImage`` topic giving ``frames``.
        frame_every: grid frames per camera frame: camera frames are taken at grid
            frames ``frame_every - 1, 2 * frame_every - 1, ...`` (as in ``ivadjax.sim``).
        image_size: optional ``(height, width)`` to resize frames to; otherwise every
            frame must have the size of the first.
        marker_topic: optional topic whose messages cut episodes: a message whose text
            (a string message's ``data``, or the ``event`` key of a JSON message) starts
            with ``start`` opens an episode, one starting with ``end`` or ``stop`` closes
            it (a new start also closes the open one).
        time_ranges: optional ``((start, end), ...)`` in seconds from the recording's
            first message, each one episode (used when there is no ``marker_topic``).
        annotation_topic: optional topic of JSON (or JSON-in-string) messages with
            ``skill`` (name or index) and optionally ``phase``, ``label`` and
            ``anomaly``; held from each message to the next.
        skill_names: skills in index order (default: in order of appearance; one
            ``"task"`` skill without annotations).
        anomaly_names: anomaly kinds, ``"none"`` first (extended by names found in the
            annotations or markers).
        align: episodes of different lengths are ``"truncate"``-d to the shortest or
            ``"pad"``-ded (last value repeated) to the longest.
    """

    signals: tuple
    rate: float = 50.0
    clock: str = "header"
    max_gap: float = 0.25
    on_gap: str = "split"
    min_frames: int = 2
    image_topic: Optional[str] = None
    frame_every: int = 1
    image_size: Optional[tuple] = None
    marker_topic: Optional[str] = None
    time_ranges: tuple = ()
    annotation_topic: Optional[str] = None
    skill_names: tuple = ()
    anomaly_names: tuple = ("none",)
    align: str = "truncate"

    def __post_init__(self):
        sigs = self.signals
        if isinstance(sigs, (Signal, Mapping)):
            sigs = (sigs,)
        sigs = tuple(s if isinstance(s, Signal) else Signal(**dict(s)) for s in sigs)
        if not sigs:
            raise ValueError("RecordingSpec.signals must name at least one Signal")
        topics = [s.topic for s in sigs]
        if len(set(topics)) != len(topics):
            raise ValueError(f"RecordingSpec.signals names a topic twice: {topics}")
        object.__setattr__(self, "signals", sigs)
        object.__setattr__(self, "rate", check_range("rate", self.rate, low=0, low_open=True))
        object.__setattr__(self, "max_gap", check_range("max_gap", self.max_gap, low=0,
                                                        low_open=True))
        check_choice("clock", self.clock, ("header", "log"))
        check_choice("on_gap", self.on_gap, ("split", "raise"))
        check_choice("align", self.align, ("truncate", "pad"))
        check_positive_int("frame_every", self.frame_every)
        check_positive_int("min_frames", self.min_frames, minimum=2)
        if self.image_size is not None:
            size = tuple(self.image_size)
            if len(size) != 2:
                raise ValueError(f"image_size must be (height, width), got {self.image_size!r}")
            object.__setattr__(self, "image_size",
                               tuple(check_positive_int("image_size", int(v)) for v in size))
        ranges = []
        for r in self.time_ranges:
            r = tuple(float(v) for v in r)
            if len(r) != 2 or not r[0] < r[1]:
                raise ValueError(f"time_ranges entries must be (start, end) with start < end, "
                                 f"got {r!r}")
            ranges.append(r)
        object.__setattr__(self, "time_ranges", tuple(ranges))
        object.__setattr__(self, "skill_names", tuple(self.skill_names))
        names = tuple(self.anomaly_names)
        if not names or names[0] != "none":
            raise ValueError(f"anomaly_names must start with 'none', got {names!r}")
        object.__setattr__(self, "anomaly_names", names)


def spec_from_dict(d: Mapping[str, Any]) -> RecordingSpec:
    """A :class:`RecordingSpec` from a mapping (e.g. parsed YAML); unknown keys raise."""
    if not isinstance(d, Mapping):
        raise ValueError(f"a recording spec must be a mapping, got {type(d).__name__}")
    known = {f.name for f in dataclasses.fields(RecordingSpec)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown recording spec key(s) {unknown}; known: {sorted(known)}")
    if "signals" not in d:
        raise ValueError("a recording spec needs 'signals'")
    sig_known = {f.name for f in dataclasses.fields(Signal)}
    for s in d["signals"] if isinstance(d["signals"], (list, tuple)) else [d["signals"]]:
        if isinstance(s, Mapping) and set(s) - sig_known:
            raise ValueError(f"unknown signal key(s) {sorted(set(s) - sig_known)}; known: "
                             f"{sorted(sig_known)}")
    return RecordingSpec(**dict(d))


def load_spec(path) -> RecordingSpec:
    """Loads a :class:`RecordingSpec` from a ``.yaml``/``.yml``, ``.json`` or ``.gin`` file.

    A gin file binds the fields of ``RecordingSpec`` (``RecordingSpec.rate = 50``,
    ``RecordingSpec.signals = [{'topic': '/joint_states', 'fields': ['position']}]``);
    it is parsed without registering anything with gin.
    """
    p = Path(path)
    text = p.read_text()
    if p.suffix in (".yaml", ".yml"):
        import yaml

        return spec_from_dict(yaml.safe_load(text))
    if p.suffix == ".json":
        return spec_from_dict(json.loads(text))
    if p.suffix == ".gin":
        return spec_from_dict(_gin_bindings(text, p))
    raise ValueError(f"path must end in .yaml, .yml, .json or .gin, got {str(p)!r}")


def _gin_bindings(text: str, p: Path) -> dict:
    from gin import config_parser

    class _Delegate(config_parser.ParserDelegate):
        def configurable_reference(self, scoped_name, evaluate):
            raise ValueError(f"{p}: references (@{scoped_name}) are not supported in a "
                             "recording spec")

        def macro(self, macro_name):
            raise ValueError(f"{p}: macros (%{macro_name}) are not supported in a "
                             "recording spec")

    out = {}
    for st in config_parser.ConfigParser(text, _Delegate()):
        if not isinstance(st, config_parser.BindingStatement):
            raise ValueError(f"{p}: only bindings 'RecordingSpec.<field> = value' are allowed")
        if st.selector != "RecordingSpec" or st.scope:
            raise ValueError(f"{p}: binding {st.selector}.{st.arg_name}: only unscoped "
                             "RecordingSpec.<field> bindings are allowed")
        out[st.arg_name] = st.value
    return out

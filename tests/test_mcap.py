"""Tests of ivadjax.io's MCAP support: topics, reading, malformed files, writing, inspect.

References: the shared rosbag2 folders' ``metadata.yaml`` counts, the ``mcap`` package's
own reader and writer (files are written here with it, CDR-encoded by mcap-ros2-support),
and closed-form signals (linear in time, so linear interpolation must be exact).
"""

from __future__ import annotations

import contextlib
import json
import signal
import struct
from pathlib import Path

import numpy as np
import pytest

import yaml
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer
from mcap_ros2._dynamic import serialize_dynamic

from ivadjax import io
from ivadjax.cli import main as cli_main

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
BAGS = DATA / "mcap"
BAG_NAMES = ("cdr_test", "talker", "wrong_rmw_test")

_TIME = "builtin_interfaces/Time"
_SEP = "\n" + "=" * 80 + "\n"
_HEADER = (f"MSG: std_msgs/Header\n{_TIME} stamp\nstring frame_id{_SEP}MSG: {_TIME}\n"
           "int32 sec\nuint32 nanosec")
MSGDEFS = {
    "sensor_msgs/msg/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                                  "float64[] velocity\nfloat64[] effort" + _SEP + _HEADER,
    "geometry_msgs/msg/WrenchStamped": "std_msgs/Header header\ngeometry_msgs/Wrench wrench" + _SEP
    + "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque"
    + _SEP + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z" + _SEP + _HEADER,
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose" + _SEP
    + "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion "
    "orientation" + _SEP + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z" + _SEP
    + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w" + _SEP
    + _HEADER,
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data"
                                       + _SEP + _HEADER,
    "sensor_msgs/msg/Image": "std_msgs/Header header\nuint32 height\nuint32 width\nstring "
                             "encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data" + _SEP
                             + _HEADER,
    "std_msgs/msg/String": "string data",
}
T0 = 1_600_000_000 * 10**9  # recording start (ns)
LAG = 3_000_000  # log time = header stamp + 3 ms


@pytest.fixture(autouse=True)
def hang_guard():
    """Every test here must finish within seconds: a hang fails instead of blocking."""
    def boom(*_):
        raise TimeoutError("test exceeded its hang guard")
    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def fast(seconds=5):
    """Hang guard for one malformed-file read: it must fail within ``seconds``."""
    def boom(*_):
        raise TimeoutError(f"did not finish within {seconds} s")
    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(60)
        signal.signal(signal.SIGALRM, old)


def _stamp(ns):
    return {"sec": ns // 10**9, "nanosec": ns % 10**9}


def jpos(t):  # joint positions, linear in t (seconds)
    return np.array([0.5 + 2.0 * t, -1.0 + 0.25 * t])


def force(t):
    return np.array([1.0 + 3.0 * t, -2.0 * t, 9.81])


class Rec:
    """A small ROS 2 recording written with the mcap package's own writer."""

    def __init__(self, path, *, compression=CompressionType.ZSTD, summary=True, chunk_size=2048,
                 crcs=True):
        self.f = open(path, "wb")
        kw = {} if summary else dict(index_types=IndexType.NONE, repeat_channels=False,
                                     repeat_schemas=False, use_statistics=False,
                                     use_summary_offsets=False)
        self.w = Writer(self.f, chunk_size=chunk_size, compression=compression,
                        enable_crcs=crcs, **kw)
        self.w.start(profile="ros2", library="test")
        self.schemas, self.channels, self.enc, self.counts = {}, {}, {}, {}

    def channel(self, topic, type_name, encoding="cdr", schema_encoding="ros2msg", data=None):
        if type_name not in self.schemas:
            text = MSGDEFS.get(type_name, "") if data is None else data
            self.schemas[type_name] = self.w.register_schema(type_name, schema_encoding,
                                                             text.encode())
            if type_name in MSGDEFS and data is None:
                self.enc[type_name] = serialize_dynamic(type_name, text)[type_name]
        self.channels[topic] = (self.w.register_channel(topic, encoding,
                                                        self.schemas[type_name]), type_name)

    def log(self, topic, msg, stamp_ns, raw=None, lag=LAG):
        cid, type_name = self.channels[topic]
        data = raw if raw is not None else self.enc[type_name](msg)
        self.w.add_message(cid, log_time=stamp_ns + lag, data=data, publish_time=stamp_ns + lag)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self):
        self.w.finish()
        self.f.close()
        return self.counts


def write_robot(path, *, duration=1.0, gap=None, episodes=((0.0, 1.0),), **kw):
    """JointState 100 Hz, Wrench 50 Hz, Pose 30 Hz, CompressedImage 10 Hz, markers, skills."""
    import cv2

    r = Rec(path, **kw)
    for topic, tn in (("/joint_states", "sensor_msgs/msg/JointState"),
                      ("/wrench", "geometry_msgs/msg/WrenchStamped"),
                      ("/pose", "geometry_msgs/msg/PoseStamped"),
                      ("/camera/compressed", "sensor_msgs/msg/CompressedImage"),
                      ("/markers", "std_msgs/msg/String"), ("/skill", "std_msgs/msg/String")):
        r.channel(topic, tn)

    def skip(t):
        return gap is not None and gap[0] < t < gap[1]

    hdr = lambda ns: {"stamp": _stamp(ns), "frame_id": "base"}  # noqa: E731
    for k in range(int(duration * 100) + 1):
        t = k / 100
        ns = T0 + k * 10_000_000
        if not skip(t):
            r.log("/joint_states", {"header": hdr(ns), "name": ["a", "b"],
                                    "position": list(jpos(t)), "velocity": [], "effort": []}, ns)
        if k % 2 == 0 and not skip(t):
            fx, fy, fz = force(t)
            r.log("/wrench", {"header": hdr(ns), "wrench": {
                "force": {"x": fx, "y": fy, "z": fz}, "torque": {"x": 0.0, "y": 0.0, "z": t}}}, ns)
        if k % 10 == 0:
            img = np.full((8, 12, 3), (k * 2) % 256, np.uint8)
            img[0, 0] = (255, 0, 0)  # red, in RGB
            ok, buf = cv2.imencode(".png", img[..., ::-1])
            r.log("/camera/compressed", {"header": hdr(ns), "format": "png",
                                         "data": buf.tobytes()}, ns)
    for k in range(int(duration * 30) + 1):
        ns = T0 + int(round(k * 1e9 / 30))
        t = (ns - T0) / 1e9
        r.log("/pose", {"header": hdr(ns), "pose": {"position": {"x": t, "y": 2 * t, "z": 0.5},
                                                    "orientation": {"x": 0.0, "y": 0.0,
                                                                    "z": 0.0, "w": 1.0}}}, ns)
    for a, b in episodes:  # strings have no header: logged without lag, on the stamp clock
        r.log("/markers", {"data": "start"}, T0 + int(a * 1e9), lag=0)
        r.log("/markers", {"data": "end"}, T0 + int(b * 1e9), lag=0)
        r.log("/skill", {"data": json.dumps({"skill": "reach"})}, T0 + int(a * 1e9), lag=0)
        r.log("/skill", {"data": json.dumps({"skill": "grasp", "label": True, "anomaly": "slip"})},
              T0 + int(round((a + b) / 2 * 1e9)), lag=0)
    return r.close()


ROBOT_SPEC = dict(
    signals=[{"topic": "/joint_states", "names": ["q_a", "q_b"], "units": ["rad", "rad"]},
             {"topic": "/wrench", "fields": ["wrench.force.x", "wrench.force.y",
                                             "wrench.force.z"],
              "names": ["fx", "fy", "fz"]}],
    rate=50.0, clock="header", max_gap=0.1)


# ---- shared rosbag2 folders -----------------------------------------------------------------


def _bag(name):
    if not (BAGS / name / "metadata.yaml").is_file():
        pytest.skip(f"shared rosbag2 folder {name!r} not found beside the repository")
    return BAGS / name


@pytest.mark.parametrize("name", BAG_NAMES)
def test_topic_counts_equal_metadata_yaml(name):
    folder = _bag(name)
    meta = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    want = {e["topic_metadata"]["name"]: (e["topic_metadata"]["type"],
                                          e["topic_metadata"]["serialization_format"],
                                          e["message_count"])
            for e in meta["topics_with_message_count"]}
    topics = io.mcap_topics(folder)
    assert {t: tuple(i) for t, i in topics.items()} == want
    assert sum(i.message_count for i in topics.values()) == meta["message_count"]
    # the mcap package's reader agrees file by file
    (f,) = meta["relative_file_paths"]
    with open(folder / f, "rb") as fh:
        summary = make_reader(fh).get_summary()
    ref = {c.topic: summary.statistics.channel_message_counts.get(c.id, 0)
           for c in summary.channels.values()}
    assert {t: i.message_count for t, i in io.mcap_topics(folder / f).items()} == ref


def test_a_bag_named_by_its_metadata_file_and_a_malformed_file_list(tmp_path):
    folder = _bag("cdr_test")
    by_folder = io.mcap_topics(folder)
    assert io.mcap_topics(folder / "metadata.yaml") == by_folder
    bad = tmp_path / "bag"
    bad.mkdir()
    (bad / "cdr_test_0.mcap").write_bytes((folder / "cdr_test_0.mcap").read_bytes())
    text = (folder / "metadata.yaml").read_text()
    assert "    - cdr_test_0.mcap\n" in text
    (bad / "metadata.yaml").write_text(text.replace("    - cdr_test_0.mcap\n", "    - 42\n"))
    with pytest.raises(io.MCAPError, match="'relative_file_paths' must be a list of file names"):
        io.mcap_topics(bad)


def test_read_shared_cdr_bag_against_mcap_ros2_reader():
    from mcap_ros2.reader import read_ros2_messages

    folder = _bag("cdr_test")
    (f,) = folder.glob("*.mcap")
    ref = [(m.log_time_ns, m.ros_msg.int32_value)
           for m in read_ros2_messages(str(f), topics=["/test_topic"])]
    assert len(ref) == 3
    spec = io.RecordingSpec(signals=[io.Signal("/test_topic", fields=("int32_value",
                                                                      "float64_value"))],
                            rate=20.0, max_gap=1.0)
    ep = io.read_mcap(folder, spec)  # BasicTypes has no header: log times are the clock
    assert ep.feature_names == ("int32_value", "float64_value")
    n = (ref[-1][0] - ref[0][0]) // 50_000_000 + 1
    assert ep.features.shape == (1, n, 2)
    np.testing.assert_array_equal(np.asarray(ep.features[0, :, 0]), ref[0][1])


def test_undecodable_encoding_of_shared_bag_raises():
    folder = _bag("wrong_rmw_test")
    spec = io.RecordingSpec(signals=[io.Signal("/test_topic", fields=("int32_value",))])
    with fast(), pytest.raises(io.MCAPError, match="wrong_format"):
        io.read_mcap(folder, spec)


def test_inspect_cli_table_and_errors(capsys, tmp_path):
    folder = _bag("talker")
    assert cli_main(["inspect", str(folder)]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln.split() for ln in out.splitlines() if ln.startswith("/")}
    assert lines["/topic"][1:] == ["std_msgs/msg/String", "cdr", "10", "10", "yes"]
    assert lines["/parameter_events"][3:] == ["0", "0", "yes"]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert cli_main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ivadjax: error:") and "bad magic" in err[0]
    assert cli_main(["inspect", str(tmp_path / "missing.mcap")]) == 2


# ---- files written with the mcap package ----------------------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
@pytest.mark.parametrize("summary", [True, False])
def test_topics_of_mcap_package_files(tmp_path, compression, summary):
    path = tmp_path / "rec.mcap"
    counts = write_robot(path, compression=compression, summary=summary)
    with open(path, "rb") as fh:
        s = make_reader(fh).get_summary()
    assert (s is not None and s.statistics is not None) == summary  # both code paths
    topics = io.mcap_topics(path)
    assert {t: i.message_count for t, i in topics.items()} == counts
    assert topics["/wrench"].schema_name == "geometry_msgs/msg/WrenchStamped"
    assert topics["/wrench"].message_encoding == "cdr"


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_read_resamples_onto_one_clock(tmp_path, compression):
    path = tmp_path / "rec.mcap"
    write_robot(path, compression=compression)
    ep = io.read_mcap(path, io.spec_from_dict(ROBOT_SPEC))
    assert ep.feature_names == ("q_a", "q_b", "fx", "fy", "fz")
    assert ep.features.shape == (1, 51, 5) and ep.dt == pytest.approx(0.02)
    t = np.arange(51) * 0.02  # header stamps: the grid starts at the first sample, t=0
    ref = np.concatenate([np.stack([jpos(x) for x in t]), np.stack([force(x) for x in t])], 1)
    np.testing.assert_allclose(np.asarray(ep.features[0]), ref, atol=1e-5)
    # log-time clock: every message 3 ms later, the same grid shifted, same values
    ep_log = io.read_mcap(path, io.spec_from_dict({**ROBOT_SPEC, "clock": "log"}))
    np.testing.assert_allclose(np.asarray(ep_log.features), np.asarray(ep.features), atol=1e-5)


def test_interpolation_between_unaligned_rates(tmp_path):
    path = tmp_path / "rec.mcap"
    write_robot(path)
    spec = io.RecordingSpec(signals=[io.Signal("/pose", fields=("pose.position.x",
                                                                "pose.position.y"))],
                            rate=100.0, max_gap=0.1)
    ep = io.read_mcap(path, spec)  # 30 Hz samples onto a 100 Hz grid
    t = np.arange(ep.num_steps) * 0.01
    np.testing.assert_allclose(np.asarray(ep.features[0]), np.stack([t, 2 * t], 1), atol=1e-6)
    assert ep.feature_names == ("pose.position.x", "pose.position.y")


def test_markers_annotations_and_images(tmp_path):
    path = tmp_path / "rec.mcap"
    write_robot(path, duration=2.0, episodes=((0.0, 0.8), (1.0, 1.9)))
    spec = io.spec_from_dict({**ROBOT_SPEC, "marker_topic": "/markers",
                              "annotation_topic": "/skill", "image_topic": "/camera/compressed",
                              "frame_every": 5, "anomaly_names": ["none"]})
    with pytest.warns(UserWarning, match="truncated to 41"):
        ep = io.read_mcap(path, spec)
    assert ep.num_episodes == 2
    assert ep.num_steps == 41  # episode 1: 0.0 .. 0.8 s; episode 2 (1.0 .. 1.9 s) truncated
    assert ep.skill_names == ("reach", "grasp") and ep.anomaly_names == ("none", "slip")
    skill = np.asarray(ep.skill)
    np.testing.assert_array_equal(skill[0], (np.arange(41) >= 20).astype(int))
    np.testing.assert_array_equal(np.asarray(ep.label), skill == 1)
    np.testing.assert_array_equal(np.asarray(ep.anomaly), [1, 1])
    np.testing.assert_array_equal(np.asarray(ep.onset), [20, 23])  # grasp at 0.4 s, 1.45 s
    assert float(ep.phase[0, 0]) == 0.0 and float(ep.phase[0, 19]) == 1.0
    t1 = 1.0 + np.arange(41) * 0.02
    np.testing.assert_allclose(np.asarray(ep.features[1, :, :2]),
                               np.stack([jpos(x) for x in t1]), atol=1e-5)
    # frames: the latest image at or before each camera frame (10 Hz images, 50 Hz grid)
    np.testing.assert_array_equal(np.asarray(ep.frame_index), np.arange(4, 41, 5))
    fr = np.asarray(ep.frames)
    assert fr.shape == (2, 8, 8, 12, 3) and fr.dtype == np.uint8
    assert tuple(fr[0, 0, 0, 0]) == (255, 0, 0)  # decoded as RGB
    for j, fi in enumerate(np.asarray(ep.frame_index)):
        k_img = (int(fi * 2) // 10) * 10  # grid time fi*20 ms -> last 100 ms image, as k
        assert fr[0, j, 1, 1, 0] == (k_img * 2) % 256
        k1 = ((100 + int(fi * 2)) // 10) * 10
        assert fr[1, j, 1, 1, 0] == (k1 * 2) % 256


def test_time_ranges_and_raw_images(tmp_path):
    path = tmp_path / "rec.mcap"
    r = Rec(path)
    r.channel("/js", "sensor_msgs/msg/JointState")
    r.channel("/image", "sensor_msgs/msg/Image")
    r.channel("/mono", "sensor_msgs/msg/Image")
    for k in range(101):
        ns = T0 + k * 10_000_000
        hdr = {"stamp": _stamp(ns), "frame_id": ""}
        r.log("/js", {"header": hdr, "name": ["a"], "position": [k / 100], "velocity": [],
                      "effort": []}, ns)
        if k % 20 == 0:
            rgb = np.zeros((4, 6, 3), np.uint8)
            rgb[..., 2] = k
            r.log("/image", {"header": hdr, "height": 4, "width": 6, "encoding": "bgr8",
                             "is_bigendian": 0, "step": 18, "data": rgb.tobytes()}, ns)
            r.log("/mono", {"header": hdr, "height": 4, "width": 6, "encoding": "mono16",
                            "is_bigendian": 0, "step": 12, "data": bytes(48)}, ns)
    r.close()
    spec = io.RecordingSpec(signals=[io.Signal("/js", names=("q",))], rate=100.0,
                            time_ranges=((0.1, 0.3), (0.5, 0.7)), image_topic="/image",
                            frame_every=10)
    ep = io.read_mcap(path, spec)
    assert ep.features.shape == (2, 21, 1)
    np.testing.assert_allclose(np.asarray(ep.features[:, 0, 0]), [0.1, 0.5], atol=1e-6)
    # frames at 0.19, 0.29, 0.59, 0.69 s hold the images of 0.0, 0.2, 0.4, 0.6 s; bgr8 -> RGB:
    # the blue channel written (index 2) becomes red (index 0)
    np.testing.assert_array_equal(np.asarray(ep.frames[:, :, 0, 0, 0]), [[0, 20], [40, 60]])
    spec = io.RecordingSpec(signals=[io.Signal("/js", names=("q",))], image_topic="/mono")
    with pytest.raises(ValueError, match="mono16"):
        io.read_mcap(path, spec)


def test_gaps_split_or_raise(tmp_path):
    path = tmp_path / "rec.mcap"
    write_robot(path, duration=2.0, gap=(0.9, 1.3))
    with pytest.raises(ValueError, match=r"'/joint_states' has a gap of 0\.4"):
        io.read_mcap(path, io.spec_from_dict({**ROBOT_SPEC, "on_gap": "raise"}))
    ep = io.read_mcap(path, io.spec_from_dict({**ROBOT_SPEC, "align": "pad"}))
    assert ep.num_episodes == 2 and np.isfinite(np.asarray(ep.features)).all()
    # the second piece starts at the first sample after the gap, 1.3 s
    np.testing.assert_allclose(np.asarray(ep.features[1, 0, :2]), jpos(1.3), atol=1e-5)
    np.testing.assert_allclose(np.asarray(ep.features[0, :45, :2]),
                               np.stack([jpos(x) for x in np.arange(45) * 0.02]), atol=1e-5)


def test_spec_files_and_errors(tmp_path):
    path = tmp_path / "rec.mcap"
    write_robot(path)
    y = tmp_path / "spec.yaml"
    y.write_text(yaml.safe_dump(ROBOT_SPEC))
    g = tmp_path / "spec.gin"
    g.write_text("RecordingSpec.signals = [{'topic': '/wrench'}]\nRecordingSpec.rate = 25.0\n")
    assert io.load_spec(y) == io.spec_from_dict(ROBOT_SPEC)
    ep = io.read_mcap(path, str(g))  # default WrenchStamped fields
    assert ep.features.shape == (1, 26, 6) and ep.feature_names[0] == "wrench.force.x"
    with pytest.raises(ValueError, match="not in the recording"):
        io.read_mcap(path, {"signals": [{"topic": "/nope"}]})
    with pytest.raises(ValueError, match="unknown recording spec key"):
        io.spec_from_dict({**ROBOT_SPEC, "rat": 5})
    with pytest.raises(ValueError, match="clock must be one of"):
        io.spec_from_dict({**ROBOT_SPEC, "clock": "wall"})
    with pytest.raises(ValueError, match="not readable"):
        io.read_mcap(path, {"signals": [{"topic": "/wrench", "fields": ["wrench.nope"]}]})


# ---- malformed files ------------------------------------------------------------------------


def _top_records(data: bytes):
    """(opcode, offset) of the top-level records, walked by hand from the spec's framing."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, n = struct.unpack_from("<BQ", data, pos)
        out.append((op, pos))
        if op == 0x02:
            break
        pos += 9 + n
    return out


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    d = tmp_path_factory.mktemp("good")
    files = {}
    for name, comp in (("zstd", CompressionType.ZSTD), ("lz4", CompressionType.LZ4),
                       ("none", CompressionType.NONE)):
        write_robot(d / f"{name}.mcap", compression=comp, chunk_size=1024, crcs=False)
        files[name] = (d / f"{name}.mcap").read_bytes()
    return files


def _fails(tmp_path, data, match, topics=True):
    """read_mcap (and, unless the damage is inside a chunk's records, which a summary-based
    listing does not open, mcap_topics) raise MCAPError within seconds."""
    path = tmp_path / "bad.mcap"
    path.write_bytes(data)
    with fast():
        with pytest.raises(io.MCAPError, match=match):
            io.read_mcap(path, io.spec_from_dict(ROBOT_SPEC))
        if topics:
            with pytest.raises(io.MCAPError):
                io.mcap_topics(path)


def test_bad_magic(tmp_path, good):
    data = bytearray(good["zstd"])
    data[1:5] = b"XXXX"
    _fails(tmp_path, bytes(data), "bad magic")
    data = bytearray(good["zstd"])
    data[-3] ^= 0xFF  # closing magic
    _fails(tmp_path, bytes(data), "magic|footer")
    _fails(tmp_path, b"", "bad magic")


@pytest.mark.parametrize("kind", ["zstd", "lz4"])
@pytest.mark.parametrize("frac", [0.0, 0.001, 0.3, 0.5, 0.9, 0.999])
def test_truncated(tmp_path, good, kind, frac):
    data = good[kind]
    n = max(9, int(len(data) * frac))
    _fails(tmp_path, data[:n], "truncated|bad magic|too short")


def test_truncated_yields_intact_part_with_warning(tmp_path, good):
    data = good["zstd"]
    chunks = [off for op, off in _top_records(data) if op == 0x06]
    assert len(chunks) >= 4
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: chunks[3] + 20])  # cut inside the 4th chunk
    with fast(), pytest.warns(UserWarning, match=r"truncated.*byte\(s\).*lost"):
        ep = io.read_mcap(path, io.spec_from_dict(ROBOT_SPEC), allow_truncated=True)
    full = io.read_mcap(_write(tmp_path, data), io.spec_from_dict(ROBOT_SPEC))
    assert 2 <= ep.num_steps < full.num_steps
    np.testing.assert_allclose(np.asarray(ep.features[0]),
                               np.asarray(full.features[0, : ep.num_steps]), atol=1e-6)


def _write(tmp_path, data):
    p = tmp_path / "full.mcap"
    p.write_bytes(data)
    return p


@pytest.mark.parametrize("value", [2**63, 2**40, "past_end", "short"])
def test_corrupt_record_length(tmp_path, good, value):
    data = bytearray(good["zstd"])
    op, off = [r for r in _top_records(bytes(data)) if r[0] == 0x06][1]
    (n,) = struct.unpack_from("<Q", data, off + 1)
    new = {"past_end": len(data) - off, "short": n - 7}.get(value, value)
    struct.pack_into("<Q", data, off + 1, new)
    _fails(tmp_path, bytes(data), "declares|does not close|corrupt|opcode|truncated")


def test_chunk_that_does_not_close(tmp_path, good):
    data = bytearray(good["none"])
    op, off = [r for r in _top_records(bytes(data)) if r[0] == 0x06][0]
    clen = struct.unpack_from("<I", data, off + 9 + 28)[0]
    inner = off + 9 + 40 + clen  # the first record inside the (uncompressed) chunk
    struct.pack_into("<Q", data, inner + 1, 10**6)
    _fails(tmp_path, bytes(data), "does not close", topics=False)
    data = bytearray(good["none"])  # the chunk's records length disagrees with its record
    struct.pack_into("<Q", data, off + 9 + 32 + clen, 10**9)
    _fails(tmp_path, bytes(data), "does not close")
    data = bytearray(good["zstd"])  # an absurd uncompressed size is refused, not allocated
    op, off = [r for r in _top_records(bytes(data)) if r[0] == 0x06][0]
    struct.pack_into("<Q", data, off + 9 + 16, 2**62)
    _fails(tmp_path, bytes(data), "uncompressed bytes")


def test_unknown_encoding_and_schema(tmp_path):
    path = tmp_path / "enc.mcap"
    r = Rec(path)
    r.channel("/weird", "x/msg/Thing", encoding="msgpack", data="float64 v")
    r.log("/weird", None, T0, raw=b"\x00" * 8)
    r.channel("/bad_schema", "x/msg/Broken", data="this is not ! a msgdef ###")
    r.log("/bad_schema", None, T0, raw=b"\x00" * 8)
    r.channel("/odd_schema", "x/msg/Odd", schema_encoding="capnp", data="struct {}")
    r.log("/odd_schema", None, T0, raw=b"\x00" * 8)
    r.close()
    assert io.mcap_topics(path)["/weird"].message_encoding == "msgpack"  # listing still works
    for topic, match in (("/weird", "msgpack"), ("/bad_schema", "schema"),
                         ("/odd_schema", "capnp")):
        with fast(), pytest.raises(io.MCAPError, match=match):
            io.read_mcap(path, {"signals": [{"topic": topic, "fields": ["v"]}]})


# ---- writing --------------------------------------------------------------------------------


def _episodes():
    from ivadjax._types import Episodes

    rng = np.random.default_rng(0)
    b, t = 2, 40
    x = np.tile(np.linspace(0, 1, t), (b, 1)) + rng.normal(size=(b, t)) * 0.01
    skill = np.tile((np.arange(t) >= t // 2).astype(np.int32), (b, 1))
    f = np.where(skill == 0, 2 * x, 10 - 5 * x) + rng.normal(size=(b, t)) * 0.05
    return Episodes(features=np.stack([x, 0.3 * x, 0.2 + 0 * x, f, x], -1).astype(np.float32),
                    phase=np.tile(np.linspace(0, 1, t), (b, 1)).astype(np.float32),
                    skill=skill, label=np.zeros((b, t), bool), anomaly=np.array([0, 1]),
                    frames=rng.integers(0, 255, (b, 4, 8, 8, 3), dtype=np.uint8),
                    frame_index=np.arange(9, t, 10).astype(np.int32),
                    feature_names=("ee_x", "ee_y", "ee_z", "force_z", "joint_1"),
                    skill_names=("a", "b"), anomaly_names=("none", "push"), dt=0.02)


def test_write_mcap_channels_for_foxglove(tmp_path):
    from mcap_protobuf.decoder import DecoderFactory
    from ivadjax._types import ExpertOutput

    ep = _episodes()
    pred = np.zeros((2, 40), bool)
    pred[1, 25:30] = True
    pred[1, 33:] = True
    out = ExpertOutput(score=pred * 2.0, eps=pred * 1.5, pred=pred, conf=0.5 + 0.4 * pred)
    path = io.write_mcap(tmp_path / "run.mcap", ep, {"fused": out, "gmr": out})
    with pytest.raises(ValueError, match="exists"):
        io.write_mcap(path, ep)
    topics = io.mcap_topics(path)
    schemas = {t: i.schema_name for t, i in topics.items()}
    assert schemas["/camera/image"] == "foxglove.CompressedImage"
    assert schemas["/camera/annotations"] == "foxglove.ImageAnnotations"
    assert schemas["/robot/joint_states"] == "foxglove.JointStates"
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/ivadjax/alarms"] == "foxglove.Log"
    assert topics["/ivadjax/expert/gmr"].message_encoding == "json"
    assert topics["/ivadjax/features"].message_count == 80
    assert topics["/camera/image"].message_count == 8
    assert topics["/ivadjax/alarms"].message_count == 2  # two rising edges of "fused"
    # the mcap package (with its protobuf decoder) reads the same file
    with open(path, "rb") as fh:
        rd = make_reader(fh, decoder_factories=[DecoderFactory()])
        logs = [m for _, ch, _, m in rd.iter_decoded_messages(topics=["/ivadjax/alarms"])]
    assert "episode 1" in logs[0].message and logs[0].level == 3  # WARNING


def test_write_mcap_outlines_segmentation_masks(tmp_path):
    from mcap_protobuf.decoder import DecoderFactory

    ep = _episodes()
    seg = np.zeros(ep.frames.shape[:4], np.uint8)
    seg[1, 2, 2:5, 3:7] = 2  # a 3 x 4 block of class 2 in episode 1's third frame
    ep = ep.replace(segmentation=seg, segmentation_names=("background", "table", "hazard"))
    path = io.write_mcap(tmp_path / "seg.mcap", ep)
    topics = io.mcap_topics(path)
    assert topics["/camera/masks"].schema_name == "foxglove.ImageAnnotations"
    assert topics["/camera/masks"].message_count == 8  # one per camera frame
    with open(path, "rb") as fh:
        rd = make_reader(fh, decoder_factories=[DecoderFactory()])
        msgs = [m for _, _, _, m in rd.iter_decoded_messages(topics=["/camera/masks"])]
    drawn = [m for m in msgs if len(m.points)]
    assert len(drawn) == 1 and [t.text for t in drawn[0].texts] == ["hazard"]
    xs = sorted({p.x for p in drawn[0].points[0].points})
    ys = sorted({p.y for p in drawn[0].points[0].points})
    assert (xs[0], xs[-1], ys[0], ys[-1]) == (3.0, 6.0, 2.0, 4.0)  # the block's corners


def test_round_trip_features_frames_and_decisions(tmp_path):
    import jax

    from ivadjax import gmm as G

    ep = _episodes()
    model = G.fit_skill_gmr(ep, inputs=["ee_x"], modalities={"force": ["force_z"]},
                            num_components=2, key=jax.random.key(0), normal_only=False)
    out = G.skill_gmr_detect(model, ep)
    path = io.write_mcap(tmp_path / "rt.mcap", ep, {"gmr": out})
    back = io.read_mcap(path, io.written_spec(path))
    assert io.written_spec(path) == io.written_spec(ep)
    assert back.features.shape == ep.features.shape
    np.testing.assert_allclose(np.asarray(back.features), np.asarray(ep.features), atol=1e-6)
    for f in ("skill", "label", "anomaly", "frames", "frame_index"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(ep, f)))
    np.testing.assert_allclose(np.asarray(back.phase), np.asarray(ep.phase), atol=1e-6)
    assert (back.skill_names, back.anomaly_names) == (ep.skill_names, ep.anomaly_names)
    again = G.skill_gmr_detect(model, back)
    np.testing.assert_array_equal(np.asarray(again.pred), np.asarray(out.pred))
    # the written decisions read back as signals, too
    dec = io.read_mcap(path, io.written_spec(path, signals=[io.Signal(
        "/ivadjax/expert/gmr", fields=("pred", "conf"))], image_topic=None))
    np.testing.assert_array_equal(np.asarray(dec.features[..., 0]) > 0.5, np.asarray(out.pred))
    np.testing.assert_allclose(np.asarray(dec.features[..., 1]), np.asarray(out.conf), atol=1e-6)


@pytest.mark.slow
def test_round_trip_of_simulated_episodes(tmp_path):
    """Simulated box_grasp episodes with camera frames -> write_mcap -> read_mcap (~30 s)."""
    import jax

    pytest.importorskip("mujoco")
    from ivadjax import gmm as G
    from ivadjax import sim

    signal.alarm(300)
    task = sim.make_task("box_grasp", image_size=32, frame_every=10)
    ep = sim.rollout(task, jax.random.key(0), 2, anomalies=("none", "missed_box"),
                     backend="native", render=True)
    model = G.fit_skill_gmr(ep, inputs=["ee_x", "ee_z"],
                            modalities={"force": ["force_x", "force_z"]}, num_components=2,
                            key=jax.random.key(0), normal_only=False)
    out = G.skill_gmr_detect(model, ep)
    path = io.write_mcap(tmp_path / "sim.mcap", ep, {"gmr": out, "fused": out})
    assert io.mcap_topics(path)["/tf"].message_count == 2 * ep.num_steps
    back = io.read_mcap(path, io.written_spec(path))
    np.testing.assert_allclose(np.asarray(back.features), np.asarray(ep.features), atol=1e-6)
    for f in ("skill", "label", "anomaly", "frames", "frame_index"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(ep, f)))
    again = G.skill_gmr_detect(model, back)
    np.testing.assert_array_equal(np.asarray(again.pred), np.asarray(out.pred))

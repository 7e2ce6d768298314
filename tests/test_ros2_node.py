"""examples/ros2_node.py: its message handlers, called with message-shaped objects
(no rclpy needed), build the export's feature vectors and decide as the runtime does."""

import importlib.util
import math
import pathlib
import sys
from types import SimpleNamespace as NS

import numpy as np
import pytest

import ivadjax.deploy as deploy
from ivadjax import export, gmm

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def node():
    spec = importlib.util.spec_from_file_location("ros2_node", ROOT / "examples" / "ros2_node.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    # One Gaussian over [ee_x, ee_pitch, force_x, force_z, torque_y]: no EM needed.
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 5))
    cov = a @ a.T + 5 * np.eye(5)
    g = gmm.make_gmm(np.ones(1, np.float32), rng.normal(size=(1, 5)).astype(np.float32),
                     cov[None].astype(np.float32))
    det = gmm.make_gmr_detector(g, num_inputs=2, modalities={"force": [0, 1], "torque": [2]},
                                d_max=[[1.5], [1.2]], alpha=2.0)
    return export.export_detector(
        det, tmp_path_factory.mktemp("node") / "detector.yaml",
        input_names=["ee_x", "ee_pitch"], output_names=["force_x", "force_z", "torque_y"])


def _pose(x, y, z, pitch):
    q = NS(w=math.cos(pitch / 2), x=0.0, y=math.sin(pitch / 2), z=0.0)
    return NS(header=NS(frame_id="box"), pose=NS(position=NS(x=x, y=y, z=z), orientation=q))


def _wrench(fx, fy, fz, tx, ty, tz):
    return NS(header=NS(frame_id="wrist"),
              wrench=NS(force=NS(x=fx, y=fy, z=fz), torque=NS(x=tx, y=ty, z=tz)))


def test_handlers_score_like_the_runtime(node, model_path):
    assert "rclpy" not in sys.modules
    rt = deploy.load(model_path)
    h = node.Handlers(rt)
    assert h.on_wrench(_wrench(0.1, 0, 0.2, 0, 0.3, 0)) is None  # no pose yet
    h.on_pose(_pose(0.4, 0.0, 0.1, 0.25))
    rng = np.random.default_rng(1)
    for _ in range(20):
        fx, fz, ty = rng.normal(0, 3, 3)
        out = h.on_wrench(_wrench(fx, 9.0, fz, 0.0, ty, 0.0))
        ref = rt.score([[0.4, 0.25]], [[fx, fz, ty]])
        assert out["anomaly"] == bool(ref.pred[0])
        assert out["eps"] == pytest.approx(float(ref.eps[0]), rel=1e-12)
        p = float(ref.conf[0]) if ref.pred[0] else 1 - float(ref.conf[0])
        assert out["probability"] == pytest.approx(p, rel=1e-12)
    assert "rclpy" not in sys.modules


def test_pose_and_wrench_features(node):
    f = node.pose_features(_pose(1.0, 2.0, 3.0, 0.3))
    assert (f["ee_x"], f["ee_y"], f["ee_z"]) == (1.0, 2.0, 3.0)
    assert f["ee_pitch"] == pytest.approx(0.3) and f["ee_roll"] == pytest.approx(0.0, abs=1e-12)
    w = node.wrench_features(_wrench(1, 2, 3, 4, 5, 6))
    assert [w[k] for k in ("force_x", "force_z", "torque_x", "torque_z")] == [1, 3, 4, 6]


def test_parameter_changes_reach_the_decision(node, model_path):
    h = node.Handlers(deploy.load(model_path))
    h.on_pose(_pose(0.0, 0.0, 0.0, 0.0))
    base = h.on_wrench(_wrench(2.0, 0, -1.0, 0, 0.5, 0))
    h.on_parameters({"thresholds": [1e-3, 1e-3], "alpha": 5.0, "unrelated": 1})
    assert h.runtime.alpha == 5.0
    out = h.on_wrench(_wrench(2.0, 0, -1.0, 0, 0.5, 0))
    assert out["anomaly"] and out["eps"] > base["eps"]
    with pytest.raises(ValueError, match="thresholds must be positive"):
        h.on_parameters({"thresholds": [-1.0, 1.0]})
    assert h.runtime.alpha == 5.0  # unchanged after a rejected change


def test_unknown_features_are_named(node, tmp_path):
    g = gmm.make_gmm(np.ones(1, np.float32), np.zeros((1, 2), np.float32),
                     np.eye(2, dtype=np.float32)[None])
    det = gmm.make_gmr_detector(g, num_inputs=1, modalities={"d": [0]}, d_max=[[1.0]])
    p = export.export_detector(det, tmp_path / "d.json", input_names=["ee_x"],
                               output_names=["dist_contact"])
    with pytest.raises(ValueError, match="dist_contact"):
        node.Handlers(deploy.load(p))

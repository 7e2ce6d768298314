"""ivadjax.export: every format round-trips, ROS 2 files are flat, writes are atomic and
refuse to overwrite, and the ONNX scoring graph (as jax) matches gmr_detect."""

import os

import jax
import numpy as np
import pytest
import yaml

from ivadjax import calib, export, gmm
from ivadjax.deploy._format import FORMAT_VERSION, read_any
from _synthetic import MODS, gmr_normal  # noqa: E402

IN_NAMES, OUT_NAMES = ["ee_x", "ee_y"], ["force_x", "force_y", "force_z", "dist_contact"]
N = 500


@pytest.fixture(scope="module")
def cal():
    rng = np.random.default_rng(0)
    det = gmm.fit_gmr_detector(*gmr_normal(rng, N), modalities=MODS, num_components=3,
                               key=jax.random.key(0), alpha=2.0)
    return calib.calibrate_gmr(det, *gmr_normal(rng, N), 0.05)


def _export(cal, path, fmt, **kw):
    return export.export_detector(cal.detector, path, format=fmt, calibration=cal,
                                  input_names=IN_NAMES, output_names=OUT_NAMES,
                                  output_units={"force_x": "N", "force_y": "N", "force_z": "N",
                                                "dist_contact": "m"}, **kw)


@pytest.mark.parametrize("fmt, name", [("ros2", "d.yaml"), ("json", "d.json"), ("npz", "d.npz")])
def test_round_trip(cal, tmp_path, fmt, name):
    det = cal.detector
    path = _export(cal, tmp_path / name, fmt)
    doc = read_any(path)
    assert doc["format"] == fmt
    a, m, p = doc["arrays"], doc["manifest"], doc["parameters"]
    # Bit-exact arrays (float32 through float64 text and back).
    np.testing.assert_array_equal(a["gmm_weights"], np.asarray(det.gmm.weights))
    np.testing.assert_array_equal(a["gmm_means"], np.asarray(det.gmm.means))
    np.testing.assert_array_equal(a["gmm_covariances"], np.asarray(det.gmm.covariances))
    np.testing.assert_array_equal(a["table_rates"].astype(np.float64), cal.rates.astype(np.float32))
    np.testing.assert_allclose(a["table_thresholds"], cal.table, rtol=1e-7)
    np.testing.assert_array_equal(np.asarray(p["thresholds"], np.float32).reshape(p["thresholds_shape"]),
                                  np.asarray(det.d_max))
    assert p["alpha"] == pytest.approx(2.0) and p["false_alarm_rate"] == 0.05
    assert m["format_version"] == FORMAT_VERSION and m["kind"] == "gmr"
    assert m["input_names"] == IN_NAMES and m["output_names"] == OUT_NAMES
    assert m["output_units"] == ["N", "N", "N", "m"] and m["input_units"] == ["", ""]
    assert m["modality_names"] == ["force", "distance"] and m["modality_sizes"] == [3, 1]
    assert m["expert_order"] == ["gmr"] and m["calibrated_false_alarm_rate"] == 0.05
    assert m["calibration"]["num_scores"] == N
    assert m["config_hash"].startswith("sha256:") and m["content_hash"].startswith("sha256:")


def test_ros2_file_is_flat_parameters(cal, tmp_path):
    path = _export(cal, tmp_path / "d.yaml", "ros2", node_name="gmr_node")
    doc = yaml.safe_load(open(path))
    assert list(doc) == ["gmr_node"] and list(doc["gmr_node"]) == ["ros__parameters"]
    params = doc["gmr_node"]["ros__parameters"]
    for key, value in params.items():
        assert isinstance(value, (bool, int, float, str, list)), key
        if isinstance(value, list):
            assert value, key
            kinds = {type(v) for v in value}
            assert len(kinds) == 1 and kinds <= {bool, int, float, str}, (key, kinds)
    for name in params["array_names"] + ["thresholds"]:
        shape = params[f"{name}_shape"]
        assert len(params[name]) == int(np.prod(shape)), name
        assert all(isinstance(v, float) for v in params[name]), name  # doubles stay doubles
    assert isinstance(params["alpha"], float) and isinstance(params["false_alarm_rate"], float)


@pytest.mark.parametrize("fmt, name", [("ros2", "d.yaml"), ("json", "d.json"), ("npz", "d.npz")])
def test_refuses_to_overwrite_and_writes_atomically(cal, tmp_path, fmt, name):
    path = tmp_path / name
    _export(cal, path, fmt)
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        _export(cal, path, fmt)
    assert path.read_bytes() == before
    cal2 = calib.calibrate_gmr(cal.detector, *gmr_normal(np.random.default_rng(5), N), 0.1)
    export.export_detector(cal2.detector, path, format=fmt, calibration=cal2, overwrite=True)
    assert read_any(path)["parameters"]["false_alarm_rate"] == 0.1
    assert sorted(os.listdir(tmp_path)) == [name]  # no temporary file left behind
    assert oct(path.stat().st_mode & 0o777) != oct(0o600)


def test_export_rejects_bad_arguments(cal, tmp_path):
    with pytest.raises(ValueError, match="input_names"):
        export.export_detector(cal.detector, tmp_path / "a.json", input_names=["x"])
    with pytest.raises(ValueError, match="format"):
        export.export_detector(cal.detector, tmp_path / "a.json", format="xml")
    with pytest.raises(ValueError, match="cannot tell the format"):
        export.export_detector(cal.detector, tmp_path / "a.txt")
    with pytest.raises(ValueError, match="GMRDetector"):
        export.export_detector(cal.detector.gmm, tmp_path / "a.json")
    with pytest.raises(ValueError, match="calibration"):  # calibration of other thresholds
        export.export_detector(cal.detector.replace(d_max=cal.detector.d_max * 2),
                               tmp_path / "a.json", calibration=cal)
    with pytest.raises(ValueError, match="statistic 'bad'"):
        export.export_detector(cal.detector, tmp_path / "a.json", extra_stats={"bad": {"x": 1}})
    # a NaN parameter would make every score NaN on the robot: refused, nothing written
    det = cal.detector
    nan_gmm = det.gmm.replace(means=det.gmm.means.at[0, 0].set(np.nan))
    for fmt in ("json", "ros2", "npz"):
        with pytest.raises(ValueError, match=r"holds 1 NaN value\(s\); refit it before export"):
            export.export_detector(det.replace(gmm=nan_gmm), tmp_path / f"nan.{fmt}", format=fmt)
    assert not os.listdir(tmp_path)


def test_scoring_graph_matches_gmr_detect(cal):
    """The function that becomes the ONNX graph (thresholds and alpha as inputs), run by jax."""
    det = cal.detector
    rng = np.random.default_rng(3)
    x_in, x_out = gmr_normal(rng, N)
    x_out += rng.normal(0, 0.2, x_out.shape).astype(np.float32)  # some anomalies
    f = jax.jit(export.scoring_function(det))
    ref = gmm.gmr_detect(det, x_in, x_out)
    score, eps, pred, conf = f(x_in, x_out, det.d_max, det.alpha)
    assert 0.05 < np.mean(np.asarray(ref.pred)) < 0.95
    np.testing.assert_array_equal(np.asarray(pred), np.asarray(ref.pred))
    np.testing.assert_allclose(eps, ref.eps, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(score, ref.score, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(conf, ref.conf, atol=5e-4)  # float32 on both sides
    # Thresholds are an input: halving them equals a detector with halved d_max.
    half = gmm.gmr_detect(det.replace(d_max=det.d_max * 0.5), x_in, x_out)
    np.testing.assert_array_equal(np.asarray(f(x_in, x_out, det.d_max * 0.5, det.alpha)[2]),
                                  np.asarray(half.pred))

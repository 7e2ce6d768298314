"""ivadjax.deploy: the numpy and ONNX runtimes decide as gmr_detect does, load without jax,
refuse future-version, truncated and edited files, and follow operator edits."""

import json
import os
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

import ivadjax.deploy as deploy
from ivadjax import calib, export, gmm

from _synthetic import MODS, gmr_normal, two_skill_episodes  # noqa: E402

N = 500
FILES = [("ros2", "d.yaml"), ("json", "d.json"), ("npz", "d.npz")]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    rng = np.random.default_rng(0)
    det = gmm.fit_gmr_detector(*gmr_normal(rng, N), modalities=MODS, num_components=3,
                               key=jax.random.key(0), alpha=2.0)
    cal = calib.calibrate_gmr(det, *gmr_normal(rng, N), 0.05)
    folder = tmp_path_factory.mktemp("exports")
    paths = {fmt: export.export_detector(cal.detector, folder / name, calibration=cal)
             for fmt, name in FILES}
    x_in, x_out = gmr_normal(rng, N)
    x_out += rng.normal(0, 0.15, x_out.shape).astype(np.float32)  # a mix of alarms
    return cal, paths, x_in, x_out


@pytest.fixture(scope="module")
def onnx_path(setup, tmp_path_factory):
    cal = setup[0]
    return export.export_detector(cal.detector, tmp_path_factory.mktemp("onnx") / "det",
                                  format="onnx", calibration=cal)


def _float64_reference(det, x_in, x_out):
    """gmr_detect in float64 on the same (float32) model parameters."""
    with jax.enable_x64(True):
        g = gmm.make_gmm(*(np.asarray(a, np.float64)
                           for a in (det.gmm.weights, det.gmm.means, det.gmm.covariances)))
        d = gmm.make_gmr_detector(g, num_inputs=2, modalities=MODS,
                                  d_max=np.asarray(det.d_max, np.float64), alpha=float(det.alpha))
        out = gmm.gmr_detect(d, x_in.astype(np.float64), x_out.astype(np.float64))
        return jax.tree.map(np.asarray, out)


@pytest.mark.parametrize("fmt", [f for f, _ in FILES])
def test_runtime_matches_gmr_detect(setup, fmt):
    cal, paths, x_in, x_out = setup
    rt = deploy.load(paths[fmt])
    assert isinstance(rt, deploy.GMRRuntime)
    out = rt.score(x_in, x_out)
    ref = gmm.gmr_detect(cal.detector, x_in, x_out)  # the float32 jax path
    assert 0.05 < out.pred.mean() < 0.95
    np.testing.assert_array_equal(out.pred, np.asarray(ref.pred))  # 100 % agreement
    np.testing.assert_allclose(out.eps, ref.eps, rtol=5e-4)  # float32 rounding of the jax path
    np.testing.assert_allclose(out.conf, ref.conf, atol=5e-4)
    # Against the same computation in float64: eps relative error far below 1e-4.
    ref64 = _float64_reference(cal.detector, x_in, x_out)
    np.testing.assert_array_equal(out.pred, ref64.pred)
    np.testing.assert_allclose(out.eps, ref64.eps, rtol=1e-4)
    np.testing.assert_allclose(out.score, ref64.score, rtol=1e-4)
    np.testing.assert_allclose(out.conf, ref64.conf, rtol=1e-6)
    per = rt.score_modalities(x_in, x_out)
    ref_per = gmm.gmr_detect_modalities(cal.detector, x_in, x_out)
    for name in MODS:
        np.testing.assert_array_equal(per[name].pred, np.asarray(ref_per[name].pred))


def test_load_imports_no_jax(setup, onnx_path):
    _, paths, x_in, x_out = setup
    code = (
        "import sys, numpy as np\n"
        "import ivadjax.deploy as d\n"
        f"paths = {[str(p) for p in paths.values()] + [str(onnx_path)]!r}\n"
        "x_in, x_out = np.zeros((3, 2)), np.ones((3, 4))\n"
        "res = [d.load(p).score(x_in, x_out).eps.tolist() for p in paths]\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax'))\n"
        "assert not bad, bad\n"
        "print(res)\n")
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(deploy.__file__)))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    res = np.asarray(eval(proc.stdout.strip()))
    assert res.shape == (4, 3)
    np.testing.assert_allclose(res, res[:1].repeat(4, 0), rtol=1e-4)  # every format agrees


def test_future_version_is_refused(setup, tmp_path):
    _, paths, _, _ = setup
    doc = json.load(open(paths["json"]))
    doc["manifest"]["format_version"] = deploy.FORMAT_VERSION + 1
    path = tmp_path / "future.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(deploy.FormatError, match=rf"version {deploy.FORMAT_VERSION + 1}, newer "
                                                 rf"than the {deploy.FORMAT_VERSION}"):
        deploy.load(path)
    text = open(paths["ros2"]).read().replace("format_version: 1", "format_version: 7")
    (tmp_path / "future.yaml").write_text(text)
    with pytest.raises(deploy.FormatError, match="version 7"):
        deploy.load(tmp_path / "future.yaml")


@pytest.mark.parametrize("fmt", [f for f, _ in FILES])
def test_truncated_file_is_refused(setup, tmp_path, fmt):
    _, paths, _, _ = setup
    data = open(paths[fmt], "rb").read()
    path = tmp_path / os.path.basename(paths[fmt])
    for cut in (len(data) // 2, len(data) - 40):
        path.write_bytes(data[:cut])
        with pytest.raises(deploy.FormatError):
            deploy.load(path)


def test_edited_array_is_refused(setup, tmp_path):
    _, paths, _, _ = setup
    doc = json.load(open(paths["json"]))
    doc["arrays"]["gmm_means"]["data"][0] += 1e-3
    (tmp_path / "e.json").write_text(json.dumps(doc))
    with pytest.raises(deploy.FormatError, match="content hash mismatch"):
        deploy.load(tmp_path / "e.json")
    text = open(paths["ros2"]).read()
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("gmm_covariances:"))
    first = re.search(r"\[([^,]+),", line).group(1)
    edited = line.replace(f"[{first},", f"[{float(first) * 1.01!r},", 1)
    (tmp_path / "e.yaml").write_text(text.replace(line, edited))
    with pytest.raises(deploy.FormatError, match="content hash mismatch"):
        deploy.load(tmp_path / "e.yaml")
    with np.load(paths["npz"], allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["gmm_weights"] = arrays["gmm_weights"][::-1].copy()
    np.savez(tmp_path / "e.npz", **arrays)
    with pytest.raises(deploy.FormatError, match="content hash mismatch"):
        deploy.load(tmp_path / "e.npz")
    # A shape that disagrees with the manifest names the array.
    doc = json.load(open(paths["json"]))
    doc["arrays"]["gmm_weights"]["data"].pop()
    (tmp_path / "s.json").write_text(json.dumps(doc))
    with pytest.raises(deploy.FormatError, match="gmm_weights"):
        deploy.load(tmp_path / "s.json")
    with pytest.raises(FileNotFoundError):
        deploy.load(tmp_path / "missing.json")


def _set_param(text, key, value):
    pat = re.compile(rf"^(    {key}: ).*$", re.M)
    assert pat.search(text), key
    return pat.sub(lambda m: m.group(1) + value, text, count=1)


def _assert_decisions(out, det, thresholds, x_in, x_out):
    """The runtime's decisions are those of the detector with ``thresholds``: exactly
    those of the float64 computation, and of the float32 jax path wherever a score is
    not within float32 rounding of its threshold (|eps - 1| >= 1e-5)."""
    ref64 = _float64_reference(det.replace(d_max=np.asarray(thresholds, np.float64)), x_in, x_out)
    np.testing.assert_array_equal(out.pred, ref64.pred)
    ref32 = gmm.gmr_detect(det.replace(d_max=np.asarray(thresholds, np.float32)), x_in, x_out)
    clear = np.abs(ref64.eps - 1.0) >= 1e-5
    assert clear.mean() > 0.95
    np.testing.assert_array_equal(out.pred[clear], np.asarray(ref32.pred)[clear])


def test_operator_edits_in_yaml_change_decisions(setup, tmp_path):
    cal, paths, x_in, x_out = setup
    det = cal.detector
    text = open(paths["ros2"]).read()
    # 1. Thresholds scaled by 1.3: fewer alarms, exactly those of the detector with them.
    thr = np.asarray(det.d_max, np.float64) * 1.3
    edited = _set_param(text, "thresholds", "[" + ", ".join(repr(float(v)) for v in thr.ravel()) + "]")
    (tmp_path / "t.yaml").write_text(edited)
    rt = deploy.load(tmp_path / "t.yaml")  # the content hash does not cover thresholds
    out = rt.score(x_in, x_out)
    _assert_decisions(out, det, thr, x_in, x_out)
    assert out.pred.sum() < deploy.load(paths["ros2"]).score(x_in, x_out).pred.sum()
    # 2. The false-alarm target raised to 0.1: thresholds come from the calibration table.
    (tmp_path / "a.yaml").write_text(_set_param(text, "false_alarm_rate", "0.1"))
    rt = deploy.load(tmp_path / "a.yaml")
    table = cal.table[list(cal.rates).index(0.1)]
    np.testing.assert_allclose(rt.thresholds, table, rtol=1e-6)
    _assert_decisions(rt.score(x_in, x_out), det, rt.thresholds, x_in, x_out)
    # A rate between table entries takes the largest tabulated rate below it.
    rt = deploy.load(paths["ros2"], false_alarm_rate=0.07)
    np.testing.assert_allclose(rt.thresholds, cal.table[list(cal.rates).index(0.05)], rtol=1e-6)
    with pytest.raises(ValueError, match="below the smallest calibrated rate"):
        deploy.load(paths["ros2"], false_alarm_rate=1e-4)
    # 3. alpha changes the confidence, not the decisions.
    (tmp_path / "c.yaml").write_text(_set_param(text, "alpha", "0.5"))
    out2 = deploy.load(tmp_path / "c.yaml").score(x_in, x_out)
    np.testing.assert_array_equal(out2.pred, deploy.load(paths["ros2"]).score(x_in, x_out).pred)
    for o in deploy.load(tmp_path / "c.yaml").score_modalities(x_in, x_out).values():
        np.testing.assert_allclose(o.conf, 1 / (1 + np.exp(-0.5 * np.abs(o.eps - 1))), rtol=1e-12)
    # A malformed operator edit is named.
    (tmp_path / "b.yaml").write_text(_set_param(text, "thresholds", "[1.0, 2.0]"))
    with pytest.raises(deploy.FormatError, match="thresholds"):
        deploy.load(tmp_path / "b.yaml")


def test_runtime_rejects_bad_input(setup):
    _, paths, _, _ = setup
    rt = deploy.load(paths["npz"])
    with pytest.raises(ValueError, match="x_in"):
        rt.score(np.zeros((3, 3)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="same number of rows"):
        rt.score(np.zeros((3, 2)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="finite"):
        rt.score(np.full((1, 2), np.nan), np.zeros((1, 4)))
    with pytest.raises(ValueError, match="only thresholds"):
        rt.with_parameters(gmm_means=1)


def test_onnx_runtime_matches_jax(setup, onnx_path):
    cal, _, x_in, x_out = setup
    assert sorted(os.listdir(onnx_path)) == ["detector.json", "model.onnx"]
    rt = deploy.load(onnx_path)
    assert isinstance(rt, deploy.OnnxGMRRuntime)
    inputs = [i.name for i in rt._session.get_inputs()]
    assert inputs == ["x_in", "x_out", "thresholds", "alpha"]  # thresholds are not baked in
    ref = gmm.gmr_detect(cal.detector, x_in, x_out)
    out = rt.score(x_in, x_out)
    # Stated tolerance: float32 graph vs float32 jax, eps within 1e-3 relative.
    np.testing.assert_array_equal(out.pred, np.asarray(ref.pred))
    np.testing.assert_allclose(out.eps, ref.eps, rtol=1e-3)
    np.testing.assert_allclose(out.conf, ref.conf, atol=5e-4)
    num = deploy.load(onnx_path, backend="numpy").score(x_in, x_out)
    np.testing.assert_array_equal(out.pred, num.pred)
    # Thresholds fed at run time.
    thr = np.asarray(cal.detector.d_max) * 0.8
    ref = gmm.gmr_detect(cal.detector.replace(d_max=thr), x_in, x_out)
    np.testing.assert_array_equal(rt.with_parameters(thresholds=thr).score(x_in, x_out).pred,
                                  np.asarray(ref.pred))
    with pytest.raises(FileExistsError):
        export.export_detector(cal.detector, onnx_path, format="onnx")


def test_onnx_edited_graph_is_refused(setup, onnx_path, tmp_path):
    import shutil
    copy = tmp_path / "det"
    shutil.copytree(onnx_path, copy)
    with open(copy / "model.onnx", "r+b") as f:
        f.truncate(os.path.getsize(copy / "model.onnx") - 10)
    with pytest.raises(deploy.FormatError, match="ONNX graph hash mismatch"):
        deploy.load(copy)


def test_skill_gmr_round_trip(tmp_path):
    def episodes(rng, b):
        return two_skill_episodes(rng, b, force_noise=0.1)

    rng = np.random.default_rng(3)
    model = gmm.fit_skill_gmr(episodes(rng, 10), inputs=["pose"], modalities={"force": ["force"]},
                              num_components=2, key=jax.random.key(0))
    model, stats = calib.calibrate_skill_gmr(model, episodes(rng, 15), 0.05)
    test = episodes(rng, 12)
    test = test.replace(features=test.features + rng.normal(0, 0.1, test.features.shape)
                        .astype(np.float32))
    ref = gmm.skill_gmr_detect(model, test)
    x = np.asarray(test.features).reshape(-1, 2)
    for name in ("s.yaml", "s.json", "s.npz"):
        path = export.export_detector(model, tmp_path / name, calibration=stats)
        rt = deploy.load(path)
        assert isinstance(rt, deploy.SkillGMRRuntime) and rt.skill_names == ["a", "b"]
        assert rt.input_names == ["pose"] and rt.output_names == ["force"]
        out = rt.score(x[:, :1], x[:, 1:], np.asarray(test.skill).ravel())
        assert 0.05 < out.pred.mean() < 0.95
        np.testing.assert_array_equal(out.pred, np.asarray(ref.pred).ravel())
        # float32 rounding of the jax path (moment-matched covariance), not of the runtime
        np.testing.assert_allclose(out.eps, np.asarray(ref.eps).ravel(), rtol=2e-3)
    assert rt.thresholds.shape == (2, 1, 2)
    with pytest.raises(ValueError, match="no threshold table"):
        deploy.load(path, false_alarm_rate=0.1)
    with pytest.raises(ValueError, match="onnx"):
        export.export_detector(model, tmp_path / "o", format="onnx")

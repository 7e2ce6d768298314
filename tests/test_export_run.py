"""The fused export of a run: its numpy kernels against the jax ones, round trips of every
format, refusal to overwrite, corrupted and future-version files (synthetic data, no
simulation)."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax import export, knn, moe
from ivadjax import pipeline as P
from ivadjax.deploy import FormatError, load
from ivadjax.deploy._fused import causal_gate_logits, stage_logits, two_stage_score, unflatten
from ivadjax.export._fused import _flatten

from test_pipeline import CTX, _synthetic


@pytest.fixture(scope="module")
def synthetic_run():
    """A GMR-only run fitted on synthetic episodes, gate written back (no simulation)."""
    splits = {"demos": _synthetic(0, anomalous=0.0), "gate_train": _synthetic(1, b=16)}
    fitted = P.fit_experts(splits, ["gmr"], key=jax.random.key(0), context=CTX,
                           params={"gmr": {"num_components": 2}})
    scores = P.score_experts(fitted, splits["gate_train"], CTX)
    gate, _ = P.fit_fusion(scores, splits["gate_train"], key=jax.random.key(1), epochs=5)
    from ivadjax.pipeline._fuse import write_back

    calibrated, gate_wb = write_back(fitted, gate)
    run = P.Run(path="", manifest={"task": "synthetic", "window": 4, "experts": ["gmr"]},
                experts=calibrated, gate=gate_wb, context=CTX, handset=fitted)
    return run, _synthetic(7, b=4)


def test_numpy_two_stage_search_matches_knn_score():
    rng = np.random.default_rng(0)
    bank = knn.build_bank(rng.normal(size=(12, 16, 8)).astype(np.float32),
                          rng.normal(size=(12, 5)).astype(np.float32))
    q = rng.normal(size=(3, 16, 8)).astype(np.float32)
    g = rng.normal(size=(3, 5)).astype(np.float32)
    for k, top, refine in ((1, 1, 0), (5, 3, 3), (10, 4, 2)):
        maps, s = knn.score(bank, q, g, k=k, top_images=top, refine=refine, grid=(4, 4))
        for b in range(3):
            m, sb = two_stage_score(np.asarray(bank.patches, np.float64),
                                    np.asarray(bank.global_features, np.float64), q[b], g[b],
                                    k=k, top_images=top, refine=refine, grid=(4, 4))
            np.testing.assert_allclose(m, np.asarray(maps[b]), atol=2e-6)
            assert sb == pytest.approx(float(s[b]), abs=2e-6)


def test_numpy_gate_network_matches_causal_gate_net():
    net = moe.CausalGateNet(num_experts=3, hidden=5, kernel=3, layers=2)
    x = np.random.default_rng(1).normal(size=(1, 9, 11)).astype(np.float32)
    params = net.init(jax.random.key(0), jnp.asarray(x))
    params = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.key(2), a.shape),
                          params)  # non-zero logits layer
    valid = np.array([False, False] + [True] * 7)
    want = np.asarray(net.apply(params, jnp.asarray(x), jnp.asarray(valid)[None]))[0]
    got = causal_gate_logits(unflatten(_flatten(params, "g"), "g")["params"], x[0], valid,
                             kernel=3, layers=2)
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_numpy_stage_cnn_matches_flax():
    from ivadjax.moe._stage import stage_classifier_apply, stage_classifier_init

    model = stage_classifier_init(jax.random.key(0), num_skills=3, image_size=32,
                                  widths=(4, 8), embed_dim=4, hidden=8)
    frames = np.random.default_rng(2).random((2, 32, 32, 3)).astype(np.float32)
    skill = np.array([0, 2], np.int32)
    want = np.asarray(stage_classifier_apply(model, jnp.asarray(frames), jnp.asarray(skill)))
    p = unflatten(_flatten(model.params, "s"), "s")
    for b in range(2):
        np.testing.assert_allclose(stage_logits(p, frames[b], int(skill[b]), num_convs=2),
                                   want[b], atol=1e-4)


def test_numpy_stage_head_matches_flax():
    from ivadjax.deploy._fused import StageHeadNP
    from ivadjax.moe._stage import stage_classifier_apply, stage_head_init

    model = stage_head_init(jax.random.key(0), num_skills=3, feature_dim=6, embed_dim=4,
                            hidden=8)
    g = np.random.default_rng(2).normal(size=(4, 6)).astype(np.float32)
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    skill = np.array([0, 2, 1, 2], np.int32)
    want = np.asarray(stage_classifier_apply(model, jnp.asarray(g), jnp.asarray(skill)))
    head = StageHeadNP(unflatten(_flatten(model.params, "s"), "s"))
    for b in range(4):
        np.testing.assert_allclose(head(g[b], int(skill[b])), want[b], atol=1e-5)
    # the input scaling: features * sqrt(G), then the dense layers in float64
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), model.params)
    x = np.concatenate([g[1] * np.sqrt(6.0), p["skill_embed"]["embedding"][2]])
    h = x @ p["fc1"]["kernel"] + p["fc1"]["bias"]
    h = 0.5 * h * (1 + np.tanh(np.sqrt(2 / np.pi) * (h + 0.044715 * h ** 3)))
    h = h * (1 + p["skill_embed"]["embedding"][2] @ p["skill_gate"]["kernel"]
             + p["skill_gate"]["bias"])
    np.testing.assert_allclose(h @ p["fc2"]["kernel"] + p["fc2"]["bias"], want[1], atol=1e-5)


def _steps(rt, ep):
    return [rt.score_episode(np.asarray(ep.features[b]), np.asarray(ep.skill[b]),
                             np.asarray(ep.phase[b])) for b in range(ep.num_episodes)]


def test_fused_export_matches_the_jax_path(synthetic_run, tmp_path):
    from ivadjax.eval import majority_filter
    from ivadjax.pipeline._fuse import score_experts

    run, ep = synthetic_run
    rt = load(export.export_detector(run, tmp_path / "f.npz"))
    scores = score_experts(run.experts, ep, run.context)
    res = P.fuse(scores, ep, run.gate)
    raw = np.asarray(res["preds"]["gate"])
    filt = np.asarray(majority_filter(raw, 4, causal=True))
    for b, o in enumerate(_steps(rt, ep)):
        np.testing.assert_allclose(o["prob"], np.asarray(res["gate"].prob[b]), atol=1e-3)
        np.testing.assert_allclose(o["weights"], np.asarray(res["gate"].weights[b]), atol=1e-4)
        near = np.abs(np.asarray(res["gate"].prob[b]) - 0.5) < 1e-4
        assert np.array_equal(o["raw"][~near], raw[b][~near])
        assert np.array_equal(o["decision"], filt[b]) or near.any()
        g = scores["gmr"].output
        np.testing.assert_allclose(o["experts"]["gmr"]["eps"], np.asarray(g.eps[b]), rtol=5e-3,
                                   atol=1e-4)
    assert raw.any() and not raw.all()  # the comparison covers both decisions


@pytest.mark.parametrize("fmt,name", [("ros2", "f.yaml"), ("json", "f.json"), ("npz", "f.npz")])
def test_round_trip_of_every_format(synthetic_run, tmp_path, fmt, name):
    run, ep = synthetic_run
    ref = _steps(load(export.export_detector(run, tmp_path / "ref.npz")), ep)
    path = export.export_detector(run, tmp_path / name, format=fmt)
    rt = load(path)
    assert rt.manifest["kind"] == "fused" and rt.window == 4
    for a, b in zip(_steps(rt, ep), ref):
        np.testing.assert_array_equal(a["decision"], b["decision"])
        np.testing.assert_allclose(a["prob"], b["prob"], atol=1e-12)
    with pytest.raises(FileExistsError, match="overwrite"):
        export.export_detector(run, path, format=fmt)
    export.export_detector(run, path, format=fmt, overwrite=True)


def test_operator_parameters(synthetic_run, tmp_path):
    run, ep = synthetic_run
    rt = load(export.export_detector(run, tmp_path / "f.json"))
    base = _steps(rt, ep)
    probs = np.concatenate([s["prob"] for s in base])
    thr = float(np.median(probs[probs > 0.5]))
    strict = _steps(rt.with_parameters(decision_threshold=thr), ep)
    for s, b in zip(strict, base):
        np.testing.assert_array_equal(s["raw"], b["prob"] > thr)
    assert sum(s["raw"].sum() for s in strict) < sum(s["raw"].sum() for s in base)
    # larger GMR thresholds lower every GMR eps
    loose = rt.with_parameters(gmr_thresholds=rt.gmr_thresholds * 2)
    o = _steps(loose, ep)[0]
    np.testing.assert_allclose(o["experts"]["gmr"]["eps"], base[0]["experts"]["gmr"]["eps"] / 2,
                               rtol=1e-9)
    one = rt.with_parameters(window=1)
    o = _steps(one, ep)[0]
    np.testing.assert_array_equal(o["decision"], o["raw"])
    with pytest.raises(ValueError, match="may change"):
        rt.with_parameters(gate=1)
    # parameters are not covered by the content hash: an edited file loads
    with open(tmp_path / "f.json") as f:
        doc = json.load(f)
    doc["parameters"]["decision_threshold"] = 0.9
    with open(tmp_path / "g.json", "w") as f:
        json.dump(doc, f)
    assert load(tmp_path / "g.json").decision_threshold == 0.9


def test_corrupted_and_future_files(synthetic_run, tmp_path):
    run, _ = synthetic_run
    path = export.export_detector(run, tmp_path / "f.json")
    with open(path) as f:
        doc = json.load(f)
    doc["arrays"]["gate.log_alpha"]["data"][0] += 1.0
    with open(tmp_path / "edited.json", "w") as f:
        json.dump(doc, f)
    with pytest.raises(FormatError, match="content hash mismatch"):
        load(tmp_path / "edited.json")
    doc = json.load(open(path))
    doc["manifest"]["fused"]["window"] = 3  # the configuration is hashed too
    json.dump(doc, open(tmp_path / "cfg.json", "w"))
    with pytest.raises(FormatError, match="content hash mismatch"):
        load(tmp_path / "cfg.json")
    doc = json.load(open(path))
    doc["manifest"]["format_version"] = 99
    json.dump(doc, open(tmp_path / "future.json", "w"))
    with pytest.raises(FormatError, match="format version 99, newer than the 1"):
        load(tmp_path / "future.json")
    npz = export.export_detector(run, tmp_path / "f.npz")
    data = open(npz, "rb").read()
    open(tmp_path / "cut.npz", "wb").write(data[:len(data) // 2])
    with pytest.raises(FormatError, match="truncated"):
        load(tmp_path / "cut.npz")
    yaml_path = export.export_detector(run, tmp_path / "f.yaml")
    text = open(yaml_path).read()
    open(tmp_path / "cut.yaml", "w").write(text[:len(text) // 2])
    with pytest.raises(FormatError):
        load(tmp_path / "cut.yaml")


def test_export_refuses_bad_runs(synthetic_run, tmp_path):
    run, _ = synthetic_run
    with pytest.raises(ValueError, match="no learned gate"):
        export.export_detector(run._replace(gate=None), tmp_path / "f.npz")
    with pytest.raises(ValueError, match="coreset_ratio needs"):
        export.export_detector(run, tmp_path / "f.npz", coreset_ratio=0.5)
    assert not os.path.exists(tmp_path / "f.npz")


def test_fused_runtime_checks_its_inputs(synthetic_run, tmp_path):
    run, ep = synthetic_run
    rt = load(export.export_detector(run, tmp_path / "f.npz"))
    with pytest.raises(ValueError, match="features_t must have shape"):
        rt.step(np.zeros(5), skill_t=0, phase_t=0.0)
    with pytest.raises(ValueError, match="skill_t"):
        rt.step(np.zeros(2), skill_t=7, phase_t=0.0)

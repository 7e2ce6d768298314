"""The fused runtime of a saved run against ``score_run`` (the jax path), frame by frame on
simulated episodes: numpy for a GMR-only run; ONNX Runtime for the backbone of a run
with the visual experts (slow)."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from ivadjax import export
from ivadjax import pipeline as P
from ivadjax import sim
from ivadjax.deploy import load
from ivadjax.eval import majority_filter


def quick_run(out, experts=("gmr",), sizes=None, **fit_params):
    """A run folder from the pipeline's stages on a few simulated box-grasp episodes."""
    from ivadjax import models
    from ivadjax.pipeline._fuse import write_back

    frames = any(P.get_expert(n).needs_frames for n in experts)
    sizes = sizes or {"demos": 4, "calibration": 2, "gate_train": 6}
    splits = P.simulate_splits(sim.make_task("box_grasp"), jax.random.key(0), sizes,
                               render=frames, progress=False)
    bb = None
    if "visual_knn" in experts:
        bb = models.get_backbone("mobilenet_v2", weights=None, input_size=64)
    ctx = P.Context(task="box_grasp", features=P.DEFAULT_FEATURES["box_grasp"], backbone=bb)
    params = {"gmr": {"num_components": 2}, "stage_classifier": {"epochs": 1}, **fit_params}
    fitted = P.fit_experts(splits, experts, key=jax.random.key(1), context=ctx,
                           params={n: params[n] for n in experts if n in params})
    scores = P.score_experts(fitted, splits["gate_train"], ctx)
    gate, _ = P.fit_fusion(scores, splits["gate_train"], key=jax.random.key(2), epochs=3)
    calibrated, gate_wb = write_back(fitted, gate)
    os.makedirs(out)
    P.save_run(out, task="box_grasp", experts=calibrated, handset=fitted, gate=gate_wb,
               context=ctx, window=4, gate_inputs=P.gate_inputs(scores),
               backbone=None if bb is None else {"name": "mobilenet_v2", "weights": None,
                                                 "input_size": 64})
    return out


def _episodes(run, n, seed=5):
    frames = any(P.get_expert(e).needs_frames for e in run.experts)
    return P.simulate_splits(sim.make_task("box_grasp"), jax.random.key(seed), {"x": n},
                             render=frames, progress=False)["x"]


def _compare(rt, run, ep):
    """Frame-by-frame comparison; returns the number of frames compared."""
    res = P.score_run(run, ep)
    gate = res["gate"]
    raw = np.asarray(res["preds"]["gate"])
    filt = np.asarray(majority_filter(raw, run.manifest["window"], causal=True))
    for b in range(ep.num_episodes):
        kw = {}
        if ep.frames is not None:
            kw = dict(images=np.asarray(ep.frames[b]), frame_index=np.asarray(ep.frame_index))
        o = rt.score_episode(np.asarray(ep.features[b]), np.asarray(ep.skill[b]),
                             np.asarray(ep.phase[b]), **kw)
        near = np.abs(np.asarray(gate.prob[b]) - 0.5) < 1e-4
        assert np.array_equal(o["raw"][~near], raw[b][~near])
        if not near.any():
            assert np.array_equal(o["decision"], filt[b])  # causal filter included
        np.testing.assert_allclose(o["prob"], np.asarray(gate.prob[b]), atol=2e-3)
        np.testing.assert_allclose(o["weights"], np.asarray(gate.weights[b]), atol=1e-4)
        for n in run.experts:
            s = res["scores"][n].output
            ref = np.asarray(s.eps[b])
            np.testing.assert_allclose(o["experts"][n]["eps"], ref, rtol=5e-3, atol=2e-4,
                                       err_msg=n)
            close = np.abs(ref - 1.0) < 5e-3 * np.maximum(np.abs(ref), 1.0)
            assert np.array_equal(o["experts"][n]["pred"][~close], np.asarray(s.pred[b])[~close])
    return ep.num_episodes * ep.num_steps


@pytest.fixture(scope="module")
def gmr_run(tmp_path_factory):
    return quick_run(str(tmp_path_factory.mktemp("runs") / "gmr"))


def test_numpy_runtime_matches_score_run_frame_by_frame(gmr_run, tmp_path):
    run = P.load_run(gmr_run)
    rt = load(export.export_detector(run, tmp_path / "fused.npz"))
    assert rt.gate_inputs == ["gmr_force", "gmr_distance"]
    assert _compare(rt, run, _episodes(run, 3)) > 100


def test_the_runtime_never_imports_jax(gmr_run, tmp_path):
    path = export.export_detector(P.load_run(gmr_run), tmp_path / "fused.yaml")
    code = ("import sys, numpy as np, ivadjax.deploy as d\n"
            f"rt = d.load({str(path)!r})\n"
            "rt.reset()\n"
            "s = rt.step(np.zeros(len(rt.feature_names)), skill_t=0, phase_t=0.1)\n"
            "assert 0.0 <= s.prob <= 1.0 and set(s.weights) == set(rt.gate_inputs)\n"
            "assert 'jax' not in sys.modules and 'flax' not in sys.modules, 'jax imported'\n"
            "print('ok')\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


#: The three-expert run the slow tests export (``benchmarks/deploy.py --fused tiny`` too).
VISUAL_RUN = dict(experts=("gmr", "visual_knn", "stage_classifier"),
                  sizes={"demos": 3, "calibration": 2, "stage_train": 4, "gate_train": 4})


@pytest.fixture(scope="module")
def visual_run(tmp_path_factory):
    return quick_run(str(tmp_path_factory.mktemp("runs") / "vis"), **VISUAL_RUN)


@pytest.mark.slow
def test_onnx_backbone_runtime_matches_score_run(visual_run, tmp_path):
    run = P.load_run(visual_run)
    with pytest.raises(ValueError, match="use format='onnx'"):
        export.export_detector(run, tmp_path / "f.npz")
    path = export.export_detector(run, tmp_path / "fused", format="onnx")
    assert sorted(os.listdir(path)) == ["backbone.onnx", "detector.npz", "step.onnx"]
    rt = load(path)
    ep = _episodes(run, 2)
    _compare(rt, run, ep)
    # the ONNX backbone against the flax one on a camera frame
    img = np.asarray(ep.frames[0, 0])
    p, g = rt.backbone_features(img)
    pj, gj = run.context.backbone.extract(img[None])
    np.testing.assert_allclose(p, np.asarray(pj).reshape(p.shape), atol=1e-5)
    np.testing.assert_allclose(g, np.asarray(gj)[0], atol=1e-5)
    # before the first camera frame the visual experts abstain
    rt.reset()
    s = rt.step(np.asarray(ep.features[0, 0]), None, int(ep.skill[0, 0]), float(ep.phase[0, 0]))
    assert s.experts["visual_knn"].conf == 0.0 and not s.experts["stage_classifier"].pred
    # the fused ONNX runtime imports onnxruntime, never jax
    code = ("import sys, numpy as np, ivadjax.deploy as d\n"
            f"rt = d.load({str(path)!r}); rt.reset()\n"
            "s = rt.step(np.zeros(len(rt.feature_names)), np.zeros((64, 64, 3), np.uint8), 0, 0.0)\n"
            "assert 'onnxruntime' in sys.modules and 'jax' not in sys.modules\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert out.returncode == 0, out.stderr


@pytest.mark.slow
def test_coreset_bounds_the_bank_and_scores_as_knn_score(visual_run, tmp_path):
    from ivadjax import knn

    run = P.load_run(visual_run)
    path = export.export_detector(run, tmp_path / "small", format="onnx", coreset_ratio=0.5)
    rt = load(path)
    v = rt.config["visual_knn"]
    assert v["kept_images"] == int(np.ceil(0.5 * v["bank_images"])) < v["bank_images"]
    idx = export.coreset_images(np.asarray(run.experts["visual_knn"].bank.global_features),
                                0.5, key=jax.random.key(0))
    model = run.experts["visual_knn"]
    sub = knn.build_bank(np.asarray(model.bank.patches)[idx],
                         np.asarray(model.bank.global_features)[idx])
    ep = _episodes(run, 1)
    img = np.asarray(ep.frames[0, 3])
    patches, glob = run.context.backbone.extract(img[None])
    _, want = knn.score(sub, patches, glob, k=model.k, top_images=v["top_images"],
                        refine=model.refine)
    rt.reset()
    s = rt.step(np.asarray(ep.features[0, 0]), img, 0, 0.0)
    assert s.experts["visual_knn"].score == pytest.approx(float(want[0]), abs=1e-4)

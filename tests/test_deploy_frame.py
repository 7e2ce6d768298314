"""The fused per-frame scoring as one jax function and as an ONNX graph: the jitted function,
the numpy runtime and ONNX Runtime frame by frame on small runs (a GMR-only run fitted on
synthetic episodes; a run with GMR, visual k-NN and stage classifier built from synthetic
parts, with stand-in backbone features), and the operator parameters as graph inputs."""

import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import onnxruntime as ort
import pytest

from ivadjax import export, knn, moe
from ivadjax import pipeline as P
from ivadjax.deploy import FusedRuntime, load
from ivadjax.deploy._fused import TwoStageSearch, box_filter, box_filter_matrix, two_stage_score
from ivadjax.export import FrameInput, frame_onnx_bytes, frame_params, make_frame_step
from ivadjax.export._fused import fused_payload

from test_export_run import synthetic_run  # noqa: F401  (a module fixture)
from test_pipeline import CTX, _synthetic


def _jax_episode(fs, params, features, skill, phase, images=None, feats=None):
    """The jitted per-frame function over one execution: per-frame outputs and the states."""
    step = jax.jit(fs.step)
    state, outs, states = fs.init(), [], []
    for t in range(len(features)):
        has = images is not None and images[t] is not None
        kw = {}
        if "patches" in fs.input_names:
            p, g = feats[t] if has else feats["blank"]
            kw.update(patches=p, global_features=g)
        if "image" in fs.input_names:
            img = images[t] if has else np.zeros_like(feats["blank_image"])
            kw["image"] = np.asarray(img, np.float32) / np.float32(255.0)
        state, out = step(state, params, FrameInput(
            features=jnp.asarray(features[t]), skill=jnp.int32(skill[t]),
            phase=jnp.float32(phase[t]), has_image=jnp.asarray(has), **kw))
        outs.append(jax.tree.map(np.asarray, out))
        states.append(jax.tree.map(np.asarray, state))
    return outs, states


def _agree(ref, got, *, prob_atol, near, weights_atol=1e-4):
    """``got`` (a runtime's score_episode) against the jax function's outputs ``ref``."""
    prob = np.array([o.prob for o in ref])
    np.testing.assert_allclose(got["prob"], prob, atol=prob_atol)
    far = np.abs(prob - 0.5) >= near
    assert np.array_equal(got["raw"][far], np.array([bool(o.raw) for o in ref])[far])
    if far.all():
        assert np.array_equal(got["decision"], np.array([bool(o.decision) for o in ref]))
    np.testing.assert_allclose(got["weights"], np.array([o.weights for o in ref]),
                               atol=weights_atol)


# ----------------------------------------------------------------------------- GMR-only run


@pytest.fixture(scope="module")
def gmr_export(synthetic_run, tmp_path_factory):  # noqa: F811
    run, ep = synthetic_run
    path = export.export_detector(run, tmp_path_factory.mktemp("frame") / "fused",
                                  format="onnx")
    return run, ep, path


def test_the_frame_graph_has_the_operator_parameters_as_inputs(gmr_export):
    _, _, path = gmr_export
    model = onnx.load(os.path.join(path, "step.onnx"))
    inputs = [i.name for i in model.graph.input]
    consts = {i.name for i in model.graph.initializer}
    for name in ("gmr_thresholds", "gmr_alpha", "decision_threshold", "window",
                 "conformal_gmr_thresholds", "state_gate_eps", "features", "skill", "phase"):
        assert name in inputs and name not in consts, name
    assert [o.name for o in model.graph.output][-9:] == list(export.FrameOutput._fields)
    rt = load(path)
    assert rt.backend == "onnx" and load(path, backend="numpy").backend == "numpy"


def test_jax_numpy_and_onnx_runtime_agree_frame_by_frame(gmr_export):
    run, ep, path = gmr_export
    rt_np, rt_ort = load(path, backend="numpy"), load(path)
    fs = make_frame_step(rt_np.manifest, rt_np._arrays)
    params = frame_params(rt_np.manifest, rt_np.parameters)
    raws = []
    for b in range(ep.num_episodes):
        x, s, ph = (np.asarray(a[b]) for a in (ep.features, ep.skill, ep.phase))
        ref, states = _jax_episode(fs, params, x, s, ph)
        a, o = rt_np.score_episode(x, s, ph), rt_ort.score_episode(x, s, ph)
        _agree(ref, a, prob_atol=1e-3, near=1e-4)
        _agree(ref, o, prob_atol=1e-3, near=1e-4)
        # ONNX Runtime and the numpy runtime: the same decisions, float32 against float64
        near = np.abs(a["prob"] - 0.5) < 1e-4
        assert np.array_equal(o["raw"][~near], a["raw"][~near])
        np.testing.assert_allclose(o["experts"]["gmr"]["eps"], a["experts"]["gmr"]["eps"],
                                   rtol=2e-3, atol=1e-4)
        np.testing.assert_allclose(o["experts"]["gmr"]["eps"],
                                   [r.experts[0, 1] for r in ref], rtol=2e-3, atol=1e-4)
        # the state the graph hands back equals the jax function's
        np.testing.assert_allclose(rt_ort._ostate["state_gate_eps"], states[-1].gate_eps,
                                   rtol=2e-3, atol=1e-4)
        assert np.array_equal(rt_ort._ostate["state_raw"], states[-1].raw)
        assert np.array_equal(rt_ort._ostate["state_gate_group"], states[-1].gate_group)
        raws.append(a["raw"])
    assert np.concatenate(raws).any() and not np.concatenate(raws).all()


def test_operator_parameters_change_the_graph_as_the_numpy_runtime(gmr_export):
    run, ep, path = gmr_export
    rt_np, rt_ort = load(path, backend="numpy"), load(path)
    x, s, ph = (np.asarray(a[0]) for a in (ep.features, ep.skill, ep.phase))
    base = rt_ort.score_episode(x, s, ph)
    change = dict(decision_threshold=0.7, window=1, gmr_thresholds=rt_np.gmr_thresholds * 1.5,
                  conformal_gmr_thresholds=rt_np.gmr_thresholds * 0.5)
    a = rt_np.with_parameters(**change).score_episode(x, s, ph)
    o = rt_ort.with_parameters(**change).score_episode(x, s, ph)
    assert not np.allclose(o["prob"], base["prob"])  # the graph read the new values
    np.testing.assert_allclose(o["prob"], a["prob"], atol=1e-3)
    np.testing.assert_array_equal(o["decision"], o["raw"])  # window 1
    np.testing.assert_array_equal(o["raw"], o["prob"] > 0.7)
    np.testing.assert_allclose(o["experts"]["gmr"]["eps"], base["experts"]["gmr"]["eps"] / 1.5,
                               rtol=1e-4)
    rt2 = rt_ort.with_parameters(conformal_gmr_thresholds=rt_np.gmr_thresholds * 0.5)
    rt3 = rt_np.with_parameters(conformal_gmr_thresholds=rt_np.gmr_thresholds * 0.5)
    rt2.reset(), rt3.reset()
    for t in range(len(x)):
        got, want = rt2.step(x[t], None, s[t], ph[t]), rt3.step(x[t], None, s[t], ph[t])
        eps = want.experts["gmr"].eps  # half the thresholds: the alarm is eps > 0.5
        if abs(eps - 0.5) > 1e-3:
            assert got.alarms["gmr"] == want.alarms["gmr"] == (eps > 0.5)
    with pytest.raises(ValueError, match="window must be <= 64"):
        rt_ort.with_parameters(window=65)


# ----------------------------------------------------------------------------- a visual run


class _Features:
    """Stand-in backbone (an ONNX Runtime session's ``run``): a fixed random projection of
    the image's 2x2 block means -> patches [1, 2, 2, 8], global descriptor [1, 5]."""

    def __init__(self, seed=0):
        rng = np.random.default_rng(seed)
        self.wp = rng.normal(size=(3, 8)).astype(np.float32)
        self.wg = rng.normal(size=(3, 5)).astype(np.float32)

    def __call__(self, x):  # x [S, S, 3]
        s = x.shape[0] // 2
        blocks = x.reshape(2, s, 2, s, 3).mean(axis=(1, 3))
        return (np.tanh(blocks @ self.wp).reshape(4, 8).astype(np.float32),
                np.tanh(x.mean(axis=(0, 1)) @ self.wg).astype(np.float32))

    def run(self, _, feed):
        p, g = self(feed["images"][0])
        return [p.reshape(1, 2, 2, 8), g[None]]


@pytest.fixture(scope="module", params=["cnn", "backbone"])
def visual_parts(synthetic_run, request):  # noqa: F811
    """A run with GMR, visual k-NN and stage classifier (its CNN, or its head over the
    backbone's global descriptor) from synthetic parts (no simulation, no backbone):
    its payload, the stand-in backbone, and one execution with camera frames every 3
    steps from step 2."""
    from ivadjax.moe._stage import stage_classifier_init, stage_head_init

    rng = np.random.default_rng(0)
    feats = _Features()
    bank_images = (rng.random((12, 16, 16, 3)) * 255).astype(np.uint8)
    bp, bg = zip(*(feats(im.astype(np.float32) / 255.0) for im in bank_images))
    bank = knn.build_bank(np.stack(bp), np.stack(bg))
    vis = moe.VisualKNN(bank=bank, threshold=jnp.float32(0.05), alpha=jnp.float32(2.0), k=3,
                        top_images=4, refine=2)
    if request.param == "cnn":
        stage = moe.StageExpert(model=stage_classifier_init(jax.random.key(1), 2, image_size=16,
                                                            widths=(4, 8), embed_dim=4,
                                                            hidden=8), image_size=16)
    else:
        head = stage_head_init(jax.random.key(1), 2, 5, embed_dim=4, hidden=8)
        head = head.replace(params=jax.tree.map(  # larger weights: the stages differ
            lambda a: 3.0 * a + 0.5 * jax.random.normal(jax.random.key(4), a.shape),
            head.params))
        stage = moe.StageExpert(model=head, backbone=("stand_in", 16))
    # a gate with random (not trained) parameters: non-uniform weights, a threshold scale
    # per GMR group, a slope per expert
    names = ("gmr_force", "visual_knn", "stage_classifier")
    net = moe.CausalGateNet(num_experts=3, hidden=8, kernel=3, layers=2)
    params = net.init(jax.random.key(2), jnp.zeros((1, 4, 3 * 3 + 1 + 2)))
    params = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.key(3), a.shape),
                          params)
    gate = moe.Gate(params={"net": params,
                            "log_scale": jnp.asarray(rng.normal(size=(3, 4)) * 0.2, jnp.float32),
                            "log_alpha": jnp.log(jnp.asarray([2.0, 3.0, 1.5]))},
                    expert_names=names, num_skills=2, hidden=8, kernel=3, layers=2,
                    num_groups=(4, 1, 1), alpha_index=(0, 1, 2))
    backbone = types.SimpleNamespace(name="stand_in", input_size=16, grid=(2, 2),
                                     spec=types.SimpleNamespace(mean=(0.0,) * 3, std=(1.0,) * 3),
                                     extract=feats)  # the export never runs it
    run = P.Run(path="", manifest={"task": "synthetic", "window": 3,
                                   "experts": ["gmr", "visual_knn", "stage_classifier"]},
                experts={"gmr": synthetic_run[0].experts["gmr"], "visual_knn": vis,
                         "stage_classifier": stage},
                gate=gate, context=CTX._replace(backbone=backbone), handset=None)
    manifest, params, arrays, _ = fused_payload(
        run, require_onnx=False,
        calibration={"conformal_visual_knn_threshold": 0.06, "false_alarm_rate": 0.1})
    t = 30
    ep = _synthetic(7, b=1, t=t)
    images = [None] * t
    for i in range(2, t, 3):
        images[i] = (rng.random((16, 16, 3)) * 255).astype(np.uint8)
    return manifest, params, arrays, feats, ep, images, run


def test_visual_run_jax_numpy_onnx_agree_frame_by_frame(visual_parts):
    manifest, params, arrays, feats, ep, images, _ = visual_parts
    assert params["conformal_visual_knn_threshold"] == 0.06  # from the calibration
    fs = make_frame_step(manifest, arrays)
    # the head reads the k-NN expert's global descriptor: no image input of its own
    head = manifest["fused"]["stage_classifier"]["encoder"] == "backbone"
    assert ("image" in fs.input_names) != head and "global_features" in fs.input_names
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    graph = ort.InferenceSession(frame_onnx_bytes(manifest, arrays), opts,
                                 providers=["CPUExecutionProvider"])
    rt_np = FusedRuntime(manifest, params, arrays, sessions={"backbone": feats})
    rt_ort = FusedRuntime(manifest, params, arrays, sessions={"backbone": feats, "step": graph},
                          backend="onnx")
    x, s, ph = (np.asarray(a[0]) for a in (ep.features, ep.skill, ep.phase))
    fx = {t: feats(im.astype(np.float32) / np.float32(255.0))
          for t, im in enumerate(images) if im is not None}
    fx["blank"] = (np.zeros((4, 8), np.float32), np.zeros(5, np.float32))
    fx["blank_image"] = np.zeros((16, 16, 3), np.float32)
    ref, _ = _jax_episode(fs, frame_params(manifest, params), x, s, ph, images, fx)
    idx = [t for t, im in enumerate(images) if im is not None]
    kw = dict(images=np.stack([images[t] for t in idx]), frame_index=np.array(idx))
    a, o = rt_np.score_episode(x, s, ph, **kw), rt_ort.score_episode(x, s, ph, **kw)
    for got in (a, o):
        # weights within 1e-3: the randomly perturbed gate network amplifies float32 rounding
        _agree(ref, got, prob_atol=1e-3, near=1e-4, weights_atol=1e-3)
        for j, n in enumerate(fs.experts):
            want = np.array([r.experts[j] for r in ref])  # (score, eps, pred, conf)
            np.testing.assert_allclose(got["experts"][n]["eps"], want[:, 1], rtol=2e-3,
                                       atol=2e-5, err_msg=n)
            np.testing.assert_allclose(got["experts"][n]["conf"], want[:, 3], atol=1e-3,
                                       err_msg=n)
            close = np.abs(want[:, 1] - 1.0) < 2e-3
            assert np.array_equal(got["experts"][n]["pred"][~close], want[~close, 2] > 0.5), n
    # before the first camera frame the visual experts abstain; then they hold
    assert (a["experts"]["visual_knn"]["eps"][:2] == 0).all()
    assert (a["experts"]["visual_knn"]["eps"][2:] > 0).all()
    assert a["experts"]["visual_knn"]["eps"][3] == a["experts"]["visual_knn"]["eps"][2]
    # the visual alarm at the conformal threshold
    rt_ort.reset(), rt_np.reset()
    for t in range(len(x)):
        got = rt_ort.step(x[t], images[t], s[t], ph[t])
        want = rt_np.step(x[t], images[t], s[t], ph[t])
        assert got.alarms == want.alarms
        assert want.alarms["visual_knn"] == (t >= 2 and want.experts["visual_knn"].score > 0.06)


def test_stage_head_exports_only_with_its_backbone_and_the_visual_expert(visual_parts):
    run = visual_parts[-1]
    if run.experts["stage_classifier"].model.encoder != "backbone":
        pytest.skip("the CNN reads the frame itself: no backbone to match")
    no_knn = run._replace(experts={n: m for n, m in run.experts.items() if n != "visual_knn"})
    with pytest.raises(ValueError, match="exports with the visual k-NN expert"):
        fused_payload(no_knn, require_onnx=False)
    other = run.context.backbone.__dict__ | {"input_size": 32}
    moved = run._replace(context=run.context._replace(backbone=types.SimpleNamespace(**other)))
    with pytest.raises(ValueError, match="backbone must be the one"):
        fused_payload(moved, require_onnx=False)


def test_two_stage_search_matches_the_reference():
    rng = np.random.default_rng(4)
    bank = knn.build_bank(rng.normal(size=(9, 12, 6)).astype(np.float32),
                          rng.normal(size=(9, 5)).astype(np.float32))
    bp = np.asarray(bank.patches, np.float64)
    bg = np.asarray(bank.global_features, np.float64)
    for k, top, refine, grid in ((1, 1, 0, (3, 4)), (4, 3, 3, (3, 4)), (7, 5, 2, (4, 3))):
        search = TwoStageSearch(bank.patches, bank.global_features, k=k, top_images=top,
                                refine=refine, grid=grid)
        for _ in range(3):
            q, g = rng.normal(size=(12, 6)), rng.normal(size=5)
            _, want = two_stage_score(bp, bg, q, g, k=k, top_images=top, refine=refine,
                                      grid=grid)
            assert search.score(q, g) == pytest.approx(want, abs=1e-5)
        m = rng.normal(size=grid)
        np.testing.assert_allclose(box_filter_matrix(grid[0], refine) @ m
                                   @ box_filter_matrix(grid[1], refine).T,
                                   box_filter(m, refine), atol=1e-12)

"""The pipeline's stages on tiny episodes, and one tiny experiment end to end with its
run folder loaded back."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax import pipeline as P
from ivadjax import sim
from ivadjax._types import Episodes, ExpertOutput

SIZES = dict(demos=6, calibration=2, stage_train=0, gate_train=16, validation=8, test=12)


def _synthetic(seed, b=8, t=40, anomalous=0.5):
    """Two skills; force follows pose differently in each; pushes in some episodes."""
    rng = np.random.default_rng(seed)
    pose = np.tile(np.linspace(0, 1, t), (b, 1)) + rng.normal(size=(b, t)) * 0.01
    skill = np.tile((np.arange(t) >= t // 2).astype(np.int32), (b, 1))
    force = np.where(skill == 0, 2.0 * pose, 10.0 - 5.0 * pose) + rng.normal(size=(b, t)) * 0.05
    label = np.zeros((b, t), bool)
    anomaly = (rng.random(b) < anomalous).astype(np.int32)
    for i in np.flatnonzero(anomaly):
        on = rng.integers(5, t - 10)
        force[i, on:on + 8] += 2.0
        label[i, on:on + 8] = True
    phase = np.tile(np.r_[np.linspace(0, 1, t // 2), np.linspace(0, 1, t - t // 2)], (b, 1))
    return Episodes(features=np.stack([pose, force], -1).astype(np.float32),
                    phase=phase.astype(np.float32), skill=skill, label=label, anomaly=anomaly,
                    feature_names=("pose", "force"), skill_names=("a", "b"),
                    anomaly_names=("none", "push"), dt=0.1)


CTX = P.Context(task="synthetic", features={"inputs": ("pose",),
                                            "modalities": {"force": ("force",)}})


@pytest.fixture(scope="module")
def synthetic_fit():
    splits = {"demos": _synthetic(0, anomalous=0.0), "gate_train": _synthetic(1, b=24),
              "validation": _synthetic(2), "test": _synthetic(3, b=12)}
    fitted = P.fit_experts(splits, ["gmr"], key=jax.random.key(0), context=CTX,
                           params={"gmr": {"num_components": 2}})
    scores = {s: P.score_experts(fitted, splits[s], CTX) for s in ("gate_train", "test")}
    gate, _ = P.fit_fusion(scores["gate_train"], splits["gate_train"], key=jax.random.key(1),
                           epochs=30)
    return splits, fitted, scores, gate


def test_split_keys_depend_on_the_name_only():
    k = jax.random.key(0)
    a = P.split_key(k, "test")
    assert np.array_equal(jax.random.key_data(a), jax.random.key_data(P.split_key(k, "test")))
    assert not np.array_equal(jax.random.key_data(a),
                              jax.random.key_data(P.split_key(k, "validation")))
    task = sim.make_task("box_grasp")
    one = P.simulate_splits(task, k, {"test": 2}, render=False, progress=False)
    two = P.simulate_splits(task, k, {"demos": 3, "test": 2}, render=False, progress=False)
    np.testing.assert_array_equal(np.asarray(one["test"].features),
                                  np.asarray(two["test"].features))
    assert np.all(np.asarray(two["demos"].anomaly) == 0)  # normal-only split


def test_take_and_without_kind():
    ep = _synthetic(0)
    sub = P.without_kind(ep, "push")
    assert np.all(np.asarray(sub.anomaly) == 0)
    assert sub.num_episodes == int(np.sum(np.asarray(ep.anomaly) == 0))
    np.testing.assert_array_equal(P.take_episodes(ep, [2, 0]).features,
                                  np.asarray(ep.features)[[2, 0]])
    with pytest.raises(ValueError, match="kind must be one of"):
        P.without_kind(ep, "spill")
    np.testing.assert_array_equal(ep.take(slice(1, 3)).anomaly, np.asarray(ep.anomaly)[1:3])
    with pytest.raises(ValueError, match="index mask must have shape"):
        P.take_episodes(ep, np.ones(ep.num_episodes + 1, bool))
    with pytest.raises(ValueError, match="1-D integer array"):
        P.take_episodes(ep, [[0, 1]])


def test_expert_registry_order_and_errors():
    assert P.expert_names()[:3] == ("gmr", "visual_knn", "stage_classifier")
    from ivadjax.pipeline._experts import check_experts
    assert check_experts(["stage_classifier", "gmr"]) == ("gmr", "stage_classifier")
    with pytest.raises(ValueError, match="expert must be one of"):
        check_experts(["gmr", "lidar"])
    with pytest.raises(ValueError, match="registered already"):
        P.register_expert(P.get_expert("gmr"))


def test_user_expert_joins_the_gate_and_the_tables(synthetic_fit):
    splits, fitted, scores, _ = synthetic_fit

    def fit(splits, *, key, context, level=3.0):
        return level

    def score(level, episodes, *, context):
        f = np.asarray(episodes.features)[..., 1]
        eps = np.abs(f - np.median(f)) / level
        out = ExpertOutput(score=eps, eps=eps, pred=eps > 1, conf=np.full_like(eps, 0.6))
        return P.ExpertScores(output=out, parts={"force_level": out})

    P.register_expert(P.ExpertSpec("force_level", fit, score, splits=("demos",)))
    try:
        models = P.fit_experts(splits, ["force_level", "gmr"], key=jax.random.key(0),
                               context=CTX, params={"gmr": {"num_components": 2}})
        assert list(models) == ["gmr", "force_level"]
        s = P.score_experts(models, splits["test"], CTX)
        assert P.gate_inputs(s) == ("gmr_force", "force_level")
        res = P.fuse(s, splits["test"])
        assert list(res["preds"]) == ["wta", "gmr", "force_level"]
    finally:
        from ivadjax.pipeline import _experts
        _experts._REGISTRY.pop("force_level")


def test_fuse_gives_wta_and_single_experts(synthetic_fit):
    from ivadjax import moe

    splits, fitted, scores, gate = synthetic_fit
    res = P.fuse(scores["test"], splits["test"], gate)
    assert list(res["preds"]) == ["gate", "wta", "gmr"]
    # with one expert, winner-takes-all is that expert
    np.testing.assert_array_equal(res["preds"]["wta"], res["preds"]["gmr"])
    from ivadjax.pipeline._fuse import gate_features

    direct = moe.gate_predict(gate, gate_features(scores["test"], gate.expert_names),
                              splits["test"].phase, splits["test"].skill)
    np.testing.assert_array_equal(res["preds"]["gate"], np.asarray(direct.pred))


def test_evaluate_uses_the_causal_filter(synthetic_fit):
    from ivadjax import eval as ev

    splits, _, scores, gate = synthetic_fit
    test = splits["test"]
    preds = P.fuse(scores["test"], test, gate)["preds"]
    res = P.evaluate(preds, test, window=4)
    causal = np.asarray(ev.majority_filter(preds["gmr"], 4, causal=True))
    ref = ev.frame_metrics(causal, test.label, dt=float(test.dt))
    assert res["gmr"]["f1"] == ref["f1"] and res["gmr"]["event_delay"] == ref["event_delay"]
    offline = ev.frame_metrics(np.asarray(ev.majority_filter(preds["gmr"], 4, causal=False)),
                               test.label, dt=float(test.dt))
    assert res["gmr"]["offline"]["f1"] == offline["f1"]
    assert set(res["gmr"]["per_anomaly"]) == {"none", "push"}


def test_tradeoff_curve_moves_with_the_threshold(synthetic_fit):
    splits, _, scores, _ = synthetic_fit
    eps = np.asarray(scores["test"]["gmr"].output.eps)
    curve = P.tradeoff_curve(lambda s: eps > s, [0.5, 1.0, 4.0], splits["test"], window=1)
    fa = curve["false_alarms_per_normal"]
    assert fa[0] >= fa[1] >= fa[2]
    assert curve["recall"][0] >= curve["recall"][2]


def test_curve_below_reads_step_functions_and_unreached_levels():
    from ivadjax.pipeline._evaluate import curve_below

    grid = [0.0, 0.1, 0.2]
    a = {"event_delay": [0.3, 0.1], "false_alarms_per_normal": [0.0, 0.2]}
    b = {"event_delay": [0.2], "false_alarms_per_normal": [0.1]}
    # level 0.0: only a has a point (a wins); 0.1: a 0.3 vs b 0.2 (b); 0.2: a 0.1 vs 0.2 (a)
    assert curve_below(a, b, grid=grid) == pytest.approx(2 / 3)
    assert curve_below(b, a, grid=grid) == pytest.approx(1 / 3)
    none = {"event_delay": [0.1], "false_alarms_per_normal": [0.9]}
    assert np.isnan(curve_below(none, none, grid=grid))
    # a NaN delay (nothing detected) is not an operating point
    c = {"event_delay": [float("nan")], "false_alarms_per_normal": [0.0]}
    assert curve_below(a, c, grid=grid) == 1.0


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("runs") / "box")
    metrics = P.run_experiment(out, task="box_grasp", sizes=SIZES, experts=("gmr",),
                               expert_params={"gmr": {"num_components": 2}},
                               gate_params={"epochs": 4},
                               gate_candidates={"early_weight": [1.0, 3.0]},
                               window_candidates=[1, 4], log=lambda m: None)
    return out, metrics


def test_experiment_writes_a_complete_run(tiny_run):
    out, metrics = tiny_run
    for f in ("run.json", "metrics.json", "table.md", "models/gmr.npz", "models/gate.npz",
              "models/handset/gmr.npz", "expert_outputs/test.npz", "plots/tradeoff.png"):
        assert os.path.isfile(os.path.join(out, f)), f
    assert metrics["methods"] == ["gate", "wta", "wta_calibrated", "gmr", "gmr_calibrated"]
    # the learned calibration, moved into the experts, decides as the trained gate did
    assert metrics["gate"]["write_back_agreement"] > 0.999
    scales = metrics["gate"]["calibration"]["gmr_force"]["threshold_scale"]
    assert len(scales) == 4 * 2  # one per skill and component (box_grasp: 4 skills, K = 2)
    with open(os.path.join(out, "metrics.json")) as f:
        saved = json.load(f)
    assert saved["gate"]["f1"] == pytest.approx(metrics["gate"]["f1"])
    sel = saved["gate"]["selection"]
    # two trained gates, each tried at both windows
    assert len(sel["candidates"]) == 4 and sel["chosen"]["early_weight"] in (1.0, 3.0)
    assert saved["generalisation"]["held_out"] == "missed_box"
    # every method at its own window, chosen on validation; the run's is the gate's
    windows = {m: saved[m]["window"] for m in metrics["methods"]}
    assert set(windows) == set(metrics["methods"]) and set(windows.values()) <= {1, 4}
    with open(os.path.join(out, "run.json")) as f:
        manifest = json.load(f)
    assert windows["gate"] == sel["chosen"]["window"] == manifest["window"]
    assert manifest["windows"] == windows
    for m, ws in saved["window_selection"].items():
        best = max(c["criterion"] for c in ws["candidates"])
        chosen = next(c for c in ws["candidates"] if c["params"]["window"] == windows[m])
        assert chosen["criterion"] >= best - 0.01, m
    gen = saved["generalisation"]
    assert gen["gate_without_kind"]["window"] == gen["selection"]["window"]
    # each expert's fit and scoring apart (the tiny run's one expert: GMR)
    assert list(saved["profile_seconds"])[:3] == ["simulation", "fit gmr", "score gmr"]
    assert set(saved["profile_seconds"]) >= {"gate training", "evaluation", "writing"}
    for k in ("profile_compile_seconds", "profile_compilations", "profile_cache_loads",
              "profile_render_seconds"):
        assert set(saved[k]) == set(saved["profile_seconds"]), k
    assert all(0 <= saved["profile_compile_seconds"][k] <= v
               for k, v in saved["profile_seconds"].items())


def test_clock_counts_the_programs_compiled_in_each_stage():
    from ivadjax._profile import RENDER_EVENT, Clock

    x = jnp.ones(7)
    f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)  # a new function: always compiled
    clock, lines = Clock(), []
    f(x).block_until_ready()
    clock.lap("first", lines.append)
    f(x).block_until_ready()  # cached: nothing compiled
    jax.monitoring.record_event_duration_secs(RENDER_EVENT, 0.25)  # as rollout does
    clock.lap("second", lines.append)
    assert clock.compilations == {"first": 1, "second": 0}
    assert clock.cache_loads == {"first": 0, "second": 0}
    assert 0 < clock.compile_seconds["first"] <= clock.seconds["first"]
    assert clock.compile_seconds["second"] == 0.0
    assert clock.render_seconds == {"first": 0.0, "second": 0.25}
    assert "1 programs" in lines[0] and "rendering 0.2 s" in lines[1]
    assert clock.metrics()["profile_render_seconds"] == clock.render_seconds


def test_run_folder_is_not_overwritten(tiny_run):
    out, _ = tiny_run
    with pytest.raises(ValueError, match="exists and is not empty"):
        P.run_experiment(out, task="box_grasp", sizes=SIZES, experts=("gmr",))
    # a file in the way is named as a file, before any episode is simulated
    with pytest.raises(ValueError, match="is a file, not a folder"):
        P.run_experiment(os.path.join(out, "run.json"), task="box_grasp", sizes=SIZES,
                         experts=("gmr",), overwrite=True)


def test_loaded_run_scores_new_episodes_identically(tiny_run):
    out, metrics = tiny_run
    run = P.load_run(out)
    assert list(run.experts) == ["gmr"] and run.gate is not None
    # the test split again, from its name: the same episodes
    task = sim.make_task("box_grasp")
    test = P.simulate_splits(task, jax.random.key(0), {"test": SIZES["test"]}, render=False,
                             progress=False)["test"]
    res = P.score_run(run, test)
    saved = P.load_expert_outputs(os.path.join(out, "expert_outputs", "test.npz"))
    np.testing.assert_array_equal(np.asarray(res["scores"]["gmr"].parts["gmr_force"].score),
                                  saved["part.gmr_force.score"])
    again = P.evaluate(res["preds"], test, window=run.manifest["windows"])
    assert list(again) == metrics["methods"]
    for m in metrics["methods"]:
        assert again[m]["f1"] == metrics[m]["f1"], m
        assert again[m]["f1_at_50"] == metrics[m]["f1_at_50"], m


def test_rescored_calibration_equals_scoring_again(synthetic_fit):
    """Thresholds written back into the GMR expert, applied to saved raw scores, give
    what the calibrated expert gives when it scores the episodes again."""
    from ivadjax.pipeline._fuse import rescore_experts, write_back

    splits, fitted, scores, gate = synthetic_fit
    cal, gate_wb = write_back(fitted, gate)
    assert not np.allclose(np.asarray(cal["gmr"].detectors.d_max),
                           np.asarray(fitted["gmr"].detectors.d_max))
    assert float(np.abs(np.asarray(gate_wb.params["log_scale"])).max()) == 0.0
    fast = rescore_experts(cal, scores["test"], splits["test"])["gmr"]
    slow = P.score_experts(cal, splits["test"], CTX)["gmr"]
    for a, b in zip(fast.output, slow.output):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    for p in slow.parts:
        np.testing.assert_array_equal(np.asarray(fast.parts[p].pred),
                                      np.asarray(slow.parts[p].pred))


@pytest.mark.parametrize("kw, match", [
    (dict(task="boxgrasp"), "task must be one of"),
    (dict(sizes={"train": 3}), "unknown split"),
    (dict(holdout="spill"), "holdout must be one of"),
    (dict(experts=("gmr", "lidar")), "expert must be one of"),
    (dict(seed=1.5), "seed must be an integer"),
    (dict(window_candidates=[4, 0]), "window_candidates must be >= 1"),
    (dict(gate_tradeoff_thresholds=[0.5, 1.0]), "gate_tradeoff_thresholds must be"),
])
def test_experiment_bad_arguments(tmp_path, kw, match):
    args = dict(task="box_grasp", sizes=SIZES, experts=("gmr",))
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        P.run_experiment(str(tmp_path / "x"), **args)


def test_selection_rule_prefers_accuracy_then_earliness():
    from ivadjax.pipeline._experiment import _choose

    def row(c, d, e=0):
        return {"criterion": c, "validation_event_delay": d,
                "validation_early_false_alarms": e}

    # the earliest among the equally accurate (within 0.01), not the most accurate
    assert _choose([row(0.90, 0.30), row(0.895, 0.10), row(0.80, 0.0)]) == 1
    # a less accurate but earlier setting is not chosen
    assert _choose([row(0.90, 0.30), row(0.85, 0.0)]) == 0
    # equal delay: fewer early false alarms
    assert _choose([row(0.90, 0.1, 3), row(0.90, 0.1, 1)]) == 1
    # no detection at all (NaN delay) counts as latest
    assert _choose([row(0.90, float("nan")), row(0.899, 0.5)]) == 1
    # a wider tolerance lets the earlier setting win
    assert _choose([row(0.90, 0.30), row(0.885, 0.10)]) == 0
    assert _choose([row(0.90, 0.30), row(0.885, 0.10)], 0.02) == 1


def test_selection_tolerance_is_one_validation_episode_of_the_criterion():
    from ivadjax.eval import frame_metrics
    from ivadjax.pipeline._experiment import CRITERION_TOLERANCE, criterion_tolerance

    # n anomalous episodes, all detected, and normal ones; one lone false frame in a
    # normal episode: the criterion (mean of F1 and F1@50) drops by about the tolerance
    n, t = 15, 40
    label = np.zeros((n + 5, t), bool)
    label[:n, 20:] = True
    one_spurious = label.copy()
    one_spurious[n, 5] = True
    crit = [0.5 * (m["f1"] + m["f1_at_50"])
            for m in (frame_metrics(p, label, dt=0.1) for p in (label, one_spurious))]
    step = crit[0] - crit[1]
    tol = criterion_tolerance(n)
    assert 0.8 * step < tol < 1.2 * step
    # large splits keep the floor; no anomalous episode: the floor
    assert criterion_tolerance(1000) == CRITERION_TOLERANCE
    assert criterion_tolerance(0) == CRITERION_TOLERANCE


def test_each_method_gets_the_window_its_validation_decisions_favour():
    from ivadjax.pipeline._experiment import select_windows

    val = _synthetic(5, b=16)
    label = np.asarray(val.label)
    normal = ~label.any(axis=1)
    flicker = label.copy()
    flicker[np.ix_(normal, np.arange(3, 40, 6))] = True  # lone false frames, normal episodes
    res = select_windows({"clean": label, "flicker": flicker}, val, [1, 3])
    # exact decisions: the shortest filter adds no delay; lone false frames: a filter
    # of 3 removes them, so it is more accurate
    assert res["clean"]["chosen"] == 1 and res["flicker"]["chosen"] == 3
    assert [c["params"]["window"] for c in res["flicker"]["candidates"]] == [1, 3]
    f1 = {c["params"]["window"]: c["validation_f1"] for c in res["flicker"]["candidates"]}
    assert f1[3] > f1[1]
    with pytest.raises(ValueError, match="window_candidates"):
        select_windows({"clean": label}, val, [0, 2])
    with pytest.raises(ValueError, match="window names no window"):
        P.evaluate({"clean": label, "flicker": flicker}, val, window={"clean": 1})


def test_decision_threshold_is_chosen_on_validation(synthetic_fit):
    from ivadjax.pipeline._experiment import select_gate

    splits, fitted, scores, _ = synthetic_fit
    val = P.score_experts(fitted, splits["validation"], CTX)
    gate, _, sel = select_gate(scores["gate_train"], splits["gate_train"], val,
                               splits["validation"], key=jax.random.key(1), windows=[4],
                               gate_params={"epochs": 10},
                               candidates={"decision_threshold": [0.3, 0.5]})
    assert [c["params"]["decision_threshold"] for c in sel["candidates"]] == [0.3, 0.5]
    assert gate.decision_threshold == sel["chosen"]["decision_threshold"]
    prob = np.asarray(P.fuse(scores["test"], splits["test"], gate)["gate"].prob)
    np.testing.assert_array_equal(P.fuse(scores["test"], splits["test"], gate)["preds"]["gate"],
                                  prob > gate.decision_threshold)
    with pytest.raises(ValueError, match="decision_threshold"):
        select_gate(scores["gate_train"], splits["gate_train"], val, splits["validation"],
                    key=jax.random.key(1), windows=[4], gate_params={"epochs": 1},
                    candidates={"decision_threshold": [1.5]})


def _tiny_framed_episodes():
    """Four episodes of 6 frames with random 8x8 camera frames at frames 0, 2 and 4, one
    skill; the even episodes anomalous from frame 3."""
    b, t = 4, 6
    rng = np.random.default_rng(0)
    label = np.zeros((b, t), bool)
    label[::2, 3:] = True
    return Episodes(features=np.zeros((b, t, 2), np.float32),
                    phase=np.tile(np.linspace(0, 1, t, dtype=np.float32), (b, 1)),
                    skill=np.zeros((b, t), np.int32), label=label,
                    anomaly=np.zeros(b, np.int32),
                    frames=rng.integers(0, 256, (b, 3, 8, 8, 3), dtype=np.uint8),
                    frame_index=np.array([0, 2, 4], np.int32), feature_names=("x", "y"),
                    skill_names=("s",))


def test_stage_classifier_trains_over_the_context_mesh():
    """The registered stage classifier trains over ``Context.mesh`` (what
    ``run_experiment(devices=N)`` sets): its parameters come back placed on that
    mesh, equal to those trained without one (the 8-device runs are in
    ``tests/multidevice/``)."""
    from jax.sharding import NamedSharding

    from ivadjax._mesh import make_mesh

    ep = _tiny_framed_episodes()
    fit = P.get_expert("stage_classifier").fit
    kw = dict(key=jax.random.key(0), image_size=8, epochs=2, batch_size=4, progress=None)
    mesh = make_mesh(1)
    over = fit({"stage_train": ep}, context=CTX._replace(mesh=mesh), **kw)
    plain = fit({"stage_train": ep}, context=CTX, **kw)
    for a, c in zip(jax.tree.leaves(over.model.params), jax.tree.leaves(plain.model.params)):
        assert isinstance(a.sharding, NamedSharding) and a.sharding.mesh == mesh
        assert not isinstance(c.sharding, NamedSharding)
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-5, atol=1e-6)


def test_registered_stage_classifier_reads_the_context_backbone():
    """With ``encoder='backbone'`` the registry's stage classifier fits its head on the
    context's backbone and scores through it; without that backbone it says so."""
    import types

    ep = _tiny_framed_episodes()
    calls = []

    def extract(x):
        calls.append(len(x))
        g = np.asarray(x, np.float32).mean(axis=(1, 2)) + 1.0
        return None, g / np.linalg.norm(g, axis=-1, keepdims=True)

    bb = types.SimpleNamespace(name="colour", input_size=8, extract=extract)
    spec = P.get_expert("stage_classifier")
    ctx = CTX._replace(backbone=bb)
    model = spec.fit({"stage_train": ep}, key=jax.random.key(0), context=ctx,
                     encoder="backbone", epochs=2, batch_size=4, progress=None)
    assert model.backbone == ("colour", 8) and model.model.encoder == "backbone"
    assert len(calls) == 1 and calls[0] >= 4 * 3  # one batch of every camera frame
    out = spec.score(model, ep, context=ctx).output
    assert np.asarray(out.pred).shape == (4, 6) and len(calls) == 1  # reused, not rerun
    with pytest.raises(ValueError, match="backbone is needed"):
        spec.score(model, ep, context=CTX)
    # the run loads a backbone for the head, not for the CNN
    from ivadjax.pipeline._experts import needs_backbone
    assert needs_backbone("stage_classifier", {"encoder": "backbone"})
    assert not needs_backbone("stage_classifier", {}) and not needs_backbone("gmr")
    assert needs_backbone("visual_knn")


# ---- a run that stops leaves nothing behind -----------------------------------------


def test_staged_run_dir_removes_the_temporary_run_folder(tmp_path):
    from ivadjax.pipeline import _runs

    with pytest.raises(KeyboardInterrupt):
        with _runs.staged_run_dir(str(tmp_path / "run")) as tmp:
            assert os.path.dirname(tmp) == str(tmp_path)  # beside the run, on its disk
            open(os.path.join(tmp, "half.json"), "w").close()
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == []
    with _runs.staged_run_dir(str(tmp_path / "run")) as tmp:  # success: moved, nothing left
        open(os.path.join(tmp, "metrics.json"), "w").close()
        _runs.finish_run_dir(tmp, str(tmp_path / "run"))
    assert os.listdir(tmp_path) == ["run"] and os.listdir(tmp_path / "run") == ["metrics.json"]
    with pytest.raises(ValueError, match="not empty"):  # checked before the block runs
        with _runs.staged_run_dir(str(tmp_path / "run")):
            pytest.fail("the block ran")
    assert os.listdir(tmp_path) == ["run"]


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_stopped_experiment_leaves_no_temporary_folder(tmp_path, monkeypatch, error):
    """``run_experiment`` stopped in its first stage (an interrupt or an error): no run
    folder and no temporary folder beside it."""
    from ivadjax.pipeline import _experiment

    def stop(*args, **kwargs):
        raise error("stopped")

    monkeypatch.setattr(_experiment, "_prepare", stop)
    with pytest.raises(error):
        P.run_experiment(str(tmp_path / "run"), task="box_grasp")
    assert os.listdir(tmp_path) == []


def test_replacing_a_run_interrupted_between_the_moves_keeps_the_old_run(tmp_path, monkeypatch):
    """``finish_run_dir`` with an old run: when moving the new run into place fails (or
    is interrupted), the old run is put back and, inside ``staged_run_dir``, the new
    temporary folder removed: ``DIR`` holds the old run, nothing else is left."""
    from ivadjax.pipeline import _runs

    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text("old")
    real, calls = os.rename, []

    def rename(src, dst):
        calls.append(src)
        if len(calls) == 2:  # the new run's move into place
            raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(_runs.os, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        with _runs.staged_run_dir(str(out), overwrite=True) as tmp:
            open(os.path.join(tmp, "metrics.json"), "w").write("new")
            _runs.finish_run_dir(tmp, str(out))
    assert os.listdir(tmp_path) == ["run"]
    assert (out / "metrics.json").read_text() == "old"

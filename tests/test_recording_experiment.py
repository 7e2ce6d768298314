"""The recording experiment (``train.experiment = 'recording'``) and ``--mcap N``.

A tiny recording is written here (simulated box_grasp episodes -> ``write_mcap``) and
run through ``ivadjax train`` with a recording config: the GMR expert fits on
successful runs only, the rest are scored, the run folder loads back and scores the
test episodes identically, and the chosen episodes come out as MCAP files with every
method's channel.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from ivadjax import io
from ivadjax import pipeline as P
from ivadjax._types import Episodes
from ivadjax.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
VORAUS = DATA / "voraus" / "test.parquet"


def _episodes(anomaly, labelled=()):
    b, t = len(anomaly), 6
    label = np.zeros((b, t), bool)
    for i in labelled:
        label[i, 2:] = True
    return Episodes(features=np.zeros((b, t, 1), np.float32), phase=np.zeros((b, t), np.float32),
                    skill=np.zeros((b, t), np.int32), label=label,
                    anomaly=np.asarray(anomaly, np.int32), feature_names=("x",),
                    skill_names=("a",), anomaly_names=("none", "push"), dt=0.1)


def test_splits_fit_on_successes_only():
    ep = _episodes([0, 1, 0, 0, 1, 0, 0, 0, 0, 0], labelled=(1, 4, 9))  # 9: labelled, kind 0
    splits, index = P.recording_splits(ep, key=jax.random.key(0), demo_fraction=0.5,
                                       calibration_fraction=0.2)
    ok = {0, 2, 3, 5, 6, 7, 8}
    assert set(index["demos"]) | set(index["calibration"]) <= ok
    assert len(index["demos"]) == 4 and len(index["calibration"]) == 1
    assert {1, 4, 9} <= set(index["test"])  # every anomalous run is scored
    every = np.concatenate([index[s] for s in ("demos", "calibration", "test")])
    assert sorted(every) == list(range(10))  # disjoint and complete
    assert splits["test"].num_episodes == len(index["test"])
    again = P.recording_splits(ep, key=jax.random.key(0))[1]
    np.testing.assert_array_equal(again["demos"],
                                  P.recording_splits(ep, key=jax.random.key(0))[1]["demos"])
    assert "calibration" not in again


@pytest.mark.parametrize("kinds, kw, match", [
    ([0, 0, 1], dict(demo_fraction=0.0), "demo_fraction"),
    ([0, 0, 1], dict(calibration_fraction=1.0), "calibration_fraction"),
    ([0, 0], dict(demo_fraction=1.0), "no test episode"),
    ([0, 0, 1], dict(demo_fraction=0.9, calibration_fraction=0.5), "successful runs"),
    ([1, 1], {}, "no successful run"),
])
def test_split_errors(kinds, kw, match):
    with pytest.raises(ValueError, match=match):
        P.recording_splits(_episodes(kinds), key=jax.random.key(0), **kw)


def test_mcap_selection_round_robin_over_kinds():
    kinds = [0, 0, 2, 1, 0, 2, 1]
    assert list(P.mcap_selection(kinds, 3)) == [0, 2, 3]
    assert list(P.mcap_selection(kinds, 4)) == [0, 1, 2, 3]
    assert list(P.mcap_selection(kinds, 100)) == list(range(7))
    assert list(P.mcap_selection(kinds, 0)) == []


@pytest.mark.parametrize("kw, match", [
    (dict(experts=("gmr", "stage_classifier")), "labelled runs"),
    (dict(source="csv"), "source must be one of"),
    (dict(spec=None), "spec is needed"),
    (dict(experts=("gmr", "visual_knn")), "no camera frames"),
    (dict(demo_fraction=2.0), "demo_fraction"),
    (dict(task=None), "no default GMR features for task 'recording'"),
])
def test_experiment_bad_arguments(recording, tmp_path, kw, match):
    path, _ = recording
    args = dict(recording=str(path), spec="written", task="box_grasp", experts=("gmr",),
                expert_params={"gmr": {"num_components": 2}}, log=lambda m: None)
    args.update(kw)
    out = tmp_path / "x"
    with pytest.raises(ValueError, match=match):
        P.run_recording_experiment(str(out), **args)
    assert not any(p.name.startswith(".x.tmp") for p in tmp_path.iterdir())  # cleaned up


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """8 simulated box_grasp episodes (half normal) in one MCAP file."""
    pytest.importorskip("mujoco")
    from ivadjax import sim

    folder = tmp_path_factory.mktemp("rec")
    task = sim.make_task("box_grasp")
    ep = sim.rollout(task, jax.random.key(3), 8, anomalies=("none", "missed_box"),
                     backend="native", render=False)
    return io.write_mcap(folder / "box.mcap", ep), ep


@pytest.fixture(scope="module")
def trained(recording, tmp_path_factory):
    """``ivadjax train`` of a recording config on the tiny recording, with ``--mcap 2``."""
    path, _ = recording
    folder = tmp_path_factory.mktemp("run")
    cfg = folder / "rec.gin"
    cfg.write_text("train.experiment = 'recording'\n"
                   f"run_recording_experiment.recording = '{path}'\n"
                   "run_recording_experiment.spec = 'written'\n"
                   "run_recording_experiment.task = 'box_grasp'  # its GMR features\n"
                   "run_recording_experiment.experts = ['gmr']\n"
                   "run_recording_experiment.demo_fraction = 0.5\n"
                   "gmr.num_components = 2\n")
    out = folder / "out"
    assert cli_main(["train", str(cfg), "--out", str(out), "--mcap", "2"]) == 0
    with open(out / "metrics.json") as f:
        return out, json.load(f)


def test_recording_run_folder(trained, recording):
    out, metrics = trained
    _, ep = recording
    for f in ("run.json", "metrics.json", "table.md", "models/gmr.npz", "expert_outputs/test.npz",
              "plots/tradeoff.png", "plots/none.png", "plots/missed_box.png",
              "operative_config.gin", "log.txt"):
        assert (out / f).is_file(), f
    assert metrics["methods"] == ["wta", "gmr"]
    splits = metrics["recording"]["splits"]
    anomaly = np.asarray(ep.anomaly)
    assert len(splits["demos"]) == 2 and (anomaly[splits["demos"]] == 0).all()
    assert set(np.flatnonzero(anomaly > 0)) <= set(splits["test"])
    assert metrics["recording"]["test_per_kind"] == {"none": 2, "missed_box": 4}
    for m in ("wta", "gmr"):  # headline metrics per anomaly kind, causal filter, offline beside
        assert set(metrics[m]["per_anomaly"]) == {"none", "missed_box"}
        assert "offline" in metrics[m]
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["experiment"] == "recording" and manifest["has_gate"] is False
    assert "| box_grasp | gmr |" in (out / "table.md").read_text()


def test_loaded_recording_run_scores_identically(trained, recording):
    out, metrics = trained
    path, _ = recording
    run = P.load_run(str(out))
    back = io.read_mcap(path, io.written_spec(path))
    test = P.take_episodes(back, np.asarray(metrics["recording"]["splits"]["test"]))
    res = P.score_run(run, test)
    saved = P.load_expert_outputs(str(out / "expert_outputs" / "test.npz"))
    np.testing.assert_array_equal(np.asarray(res["scores"]["gmr"].output.pred), saved["gmr.pred"])
    again = P.evaluate({m: res["preds"][m] for m in ("wta", "gmr")}, test,
                       window=run.manifest["window"])
    for m in ("wta", "gmr"):
        assert again[m]["f1"] == pytest.approx(metrics[m]["f1"])


def test_mcap_of_scored_episodes(trained, recording):
    out, metrics = trained
    path, _ = recording
    files = sorted((out / "mcap").glob("episode_*.mcap"))
    assert [f"mcap/{f.name}" for f in files] == metrics["mcap"] and len(files) == 2
    topics = io.mcap_topics(files[0])
    for t in ("/ivadjax/expert/fused", "/ivadjax/expert/wta", "/ivadjax/expert/gmr",
              "/ivadjax/features", "/ivadjax/annotation", "/ivadjax/episode"):
        assert t in topics, t
    # one episode per file: the test episode's features, and the expert's decisions
    test_idx = metrics["recording"]["splits"]["test"]
    i = int(files[0].stem.split("_")[1])
    one = io.read_mcap(files[0], io.written_spec(files[0]))
    full = io.read_mcap(path, io.written_spec(path))
    assert one.num_episodes == 1
    np.testing.assert_allclose(np.asarray(one.features[0]),
                               np.asarray(full.features[test_idx[i]]), atol=1e-6)
    dec = io.read_mcap(files[0], io.written_spec(files[0], signals=[io.Signal(
        "/ivadjax/expert/gmr", fields=("pred",))]))
    saved = P.load_expert_outputs(str(out / "expert_outputs" / "test.npz"))
    np.testing.assert_array_equal(np.asarray(dec.features[0, :, 0]) > 0.5, saved["gmr.pred"][i])


def test_spec_yaml_matches_the_written_spec(recording):
    path, _ = recording
    yaml_spec = io.load_spec(ROOT / "experiments" / "recordings" / "sim_box_spec.yaml")
    assert yaml_spec == io.written_spec(path)


def test_mcap_flag_errors(tmp_path, capsys):
    assert cli_main(["train", str(ROOT / "experiments" / "patrol" / "quick.gin"), "--out",
                     str(tmp_path / "p"), "--mcap", "1"]) == 2
    assert "--mcap applies to the experiment kinds" in capsys.readouterr().err
    assert cli_main(["train", str(ROOT / "experiments" / "recordings" / "sim_box.gin"),
                     "--out", str(tmp_path / "s"), "--mcap", "-1"]) == 2
    assert "--mcap must be >= 0" in capsys.readouterr().err


@pytest.mark.skipif(not VORAUS.is_file(), reason="the shared voraus-AD extract is not present")
def test_voraus_config(tmp_path):
    out = tmp_path / "v"
    assert cli_main(["train", str(ROOT / "experiments" / "recordings" / "voraus.gin"), "--out",
                     str(out), "--gin-param",
                     f"run_recording_experiment.recording = '{VORAUS}'"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["recording"]["source"] == "voraus"
    assert metrics["recording"]["test_per_kind"] == {"none": 1, "axis_friction": 1}
    assert set(metrics["gmr"]["per_anomaly"]) == {"none", "axis_friction"}


@pytest.mark.slow
def test_moe_run_and_eval_write_mcap(tmp_path):
    """``run_experiment(mcap_episodes=...)`` and ``ivadjax eval --mcap`` (~1 min)."""
    pytest.importorskip("mujoco")
    out = tmp_path / "moe"
    P.run_experiment(str(out), task="box_grasp", experts=("gmr",), holdout=None,
                     sizes=dict(demos=4, calibration=1, stage_train=0, gate_train=8,
                                validation=4, test=4),
                     expert_params={"gmr": {"num_components": 2}}, gate_params={"epochs": 2},
                     mcap_episodes=2, log=lambda m: None)
    files = sorted((out / "mcap").glob("episode_*.mcap"))
    assert len(files) == 2
    topics = io.mcap_topics(files[0])
    for t in ("fused", "gate", "wta", "wta_calibrated", "gmr", "gmr_calibrated"):
        assert f"/ivadjax/expert/{t}" in topics, t
    ev = tmp_path / "ev"
    assert cli_main(["eval", str(out), "--episodes", "3", "--out", str(ev), "--mcap", "1"]) == 0
    files = list((ev / "mcap").glob("episode_*.mcap"))
    assert len(files) == 1 and "/ivadjax/expert/gate" in io.mcap_topics(files[0])

"""``ivadjax calibrate RUN`` and ``ivadjax export RUN`` on a small run folder."""

import json
import os

import numpy as np
import pytest

from ivadjax import cli
from ivadjax import pipeline as P
from ivadjax.deploy import FusedRuntime, SkillGMRRuntime, load

from test_deploy_fused import quick_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return quick_run(str(tmp_path_factory.mktemp("runs") / "gmr"))


def _err(capsys):
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after any progress bars
    assert err.startswith("ivadjax: error: ") and "\n" not in err, err
    return err


def test_calibrate_writes_the_calibrated_detector_into_the_run(run_dir, capsys):
    rc = cli.main(["calibrate", run_dir, "--false-alarm-rate", "0.25", "--per", "episode",
                   "--episodes", "4", "--check-episodes", "4"])
    assert rc == 0
    folder = os.path.join(run_dir, "calibrated")
    assert sorted(os.listdir(folder)) == ["calibration.json", "gmr.npz"]
    stats = json.load(open(os.path.join(folder, "calibration.json")))
    assert stats["false_alarm_rate"] == 0.25 and stats["level"] == "episode"
    assert stats["calibration_episodes"] == 4 and stats["achieved_trials"] == 4
    lo, hi = stats["achieved_interval_95"]
    assert lo <= stats["achieved_false_alarm_rate"] <= hi
    model, saved = P.load_calibrated(run_dir)
    run = P.load_run(run_dir)
    # one episode-level factor on every threshold: the ratio is constant
    ratio = np.asarray(model.detectors.d_max) / np.asarray(run.experts["gmr"].detectors.d_max)
    np.testing.assert_allclose(ratio, ratio.flat[0], rtol=1e-5)
    assert saved == stats
    capsys.readouterr()
    # never overwritten silently
    assert cli.main(["calibrate", run_dir, "--false-alarm-rate", "0.25"]) == 2
    assert "exists" in _err(capsys)
    # too few episodes for the rate: a one-line error saying how many are needed
    assert cli.main(["calibrate", run_dir, "--false-alarm-rate", "0.01", "--episodes", "3",
                     "--check-episodes", "0", "--overwrite"]) == 2
    assert "99" in _err(capsys)
    assert cli.main(["calibrate", run_dir, "--false-alarm-rate", "1.5"]) == 2
    assert "false_alarm_rate" in _err(capsys)
    # a rate that would need more episodes than a calibration simulates: refused at once
    assert cli.main(["calibrate", run_dir, "--false-alarm-rate", "1e-300", "--overwrite"]) == 2
    assert "needs 1e+300 calibration episodes, more than the 100000" in _err(capsys)


@pytest.mark.parametrize("key,value,says", [
    ("window", 0, "'window' must be an integer >= 1"),
    ("window", "4", "'window' must be an integer >= 1"),
    ("experts", "gmr", "'experts' must be a non-empty list"),
    ("handset", ["gmm"], "'handset' must be a list of names among the experts ['gmr']"),
    ("has_gate", "yes", "'has_gate' must be true or false"),
    ("features", {"inputs": 3}, "'features' must be"),
    ("windows", {"gate": -2}, "'windows' must be a mapping of method names to integers"),
    ("gate_inputs", ["gmr_distance", "gmr_force"], "differ from the saved gate's inputs "
     "['gmr_force', 'gmr_distance']"),
])
def test_a_malformed_manifest_is_refused_by_eval_and_export(run_dir, tmp_path, capsys, key,
                                                             value, says):
    """Both commands read the run through ``load_run``: an export no longer writes a
    detector that its runtime then refuses to load."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(run_dir, bad)
    manifest = json.loads((bad / "run.json").read_text())
    manifest[key] = value
    (bad / "run.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    for argv in (["eval", str(bad), "--episodes", "1"],
                 ["export", str(bad), "--format", "json", "--out", str(tmp_path / "d.json")]):
        assert cli.main(argv) == 2
        assert says in _err(capsys)
    assert not (tmp_path / "d.json").exists()


def test_eval_of_a_run_refuses_an_extra_folder_and_a_task_it_cannot_simulate(run_dir, tmp_path,
                                                                             capsys):
    import shutil

    capsys.readouterr()
    assert cli.main(["eval", run_dir, str(tmp_path)]) == 2
    assert "eval RUN takes one folder" in _err(capsys)
    rec = tmp_path / "recorded"
    shutil.copytree(run_dir, rec)
    manifest = json.loads((rec / "run.json").read_text())
    manifest["task"] = "voraus"  # a run fitted on recordings names its source
    (rec / "run.json").write_text(json.dumps(manifest))
    assert cli.main(["eval", str(rec), "--episodes", "1"]) == 2
    assert "the run's task 'voraus' is not a simulated task" in _err(capsys)
    # the export of that run needs no simulator
    assert cli.main(["export", str(rec), "--format", "json", "--out",
                     str(tmp_path / "d.json")]) == 0


@pytest.mark.parametrize("fmt,name", [("ros2", "f.yaml"), ("json", "f.json"), ("npz", "f.npz")])
def test_export_writes_every_format(run_dir, tmp_path, capsys, fmt, name):
    out = str(tmp_path / name)
    assert cli.main(["export", run_dir, "--format", fmt, "--out", out]) == 0
    rt = load(out)
    assert isinstance(rt, FusedRuntime) and rt.gate_inputs == ["gmr_force", "gmr_distance"]
    capsys.readouterr()
    assert cli.main(["export", run_dir, "--format", fmt, "--out", out]) == 2
    assert "exists" in _err(capsys)
    assert cli.main(["export", run_dir, "--format", fmt, "--out", out, "--overwrite"]) == 0


def test_export_of_the_calibrated_gmr_expert(run_dir, tmp_path, capsys):
    if P.load_calibrated(run_dir) is None:
        cli.main(["calibrate", run_dir, "--false-alarm-rate", "0.25", "--episodes", "4",
                  "--check-episodes", "0"])
    model, stats = P.load_calibrated(run_dir)
    out = str(tmp_path / "gmr.yaml")
    assert cli.main(["export", run_dir, "--format", "ros2", "--detector", "gmr",
                     "--out", out]) == 0
    rt = load(out)
    assert isinstance(rt, SkillGMRRuntime)
    assert rt.false_alarm_rate == pytest.approx(stats["false_alarm_rate"])
    np.testing.assert_allclose(rt.thresholds, np.asarray(model.detectors.d_max), rtol=1e-6)
    capsys.readouterr()
    assert cli.main(["export", run_dir, "--format", "npz", "--out", str(tmp_path / "c.npz"),
                     "--coreset-ratio", "2"]) == 2
    assert "--coreset-ratio" in _err(capsys)
    assert cli.main(["export", str(tmp_path), "--format", "npz",
                     "--out", str(tmp_path / "x.npz")]) == 2
    assert "not a run folder" in _err(capsys)

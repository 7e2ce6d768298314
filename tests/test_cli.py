"""The command line: the demo end to end (tiny settings) and clean errors."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ivadjax.cli import main


def test_demo_writes_results(tmp_path):
    out = tmp_path / "demo"
    tiny = {"tasks": "('box_grasp',)", "num_train": 4, "num_calib": 2,
            "quick_num_stage_train": 6, "quick_num_gate_train": 8, "quick_num_test": 6,
            "backbone_weights": None, "quick_backbone_input_size": 64, "stage_epochs": 1,
            "gate_epochs": 3}
    params = [a for k, v in tiny.items() for a in ("--gin-param", f"run_demo.{k} = {v}")]
    rc = main(["demo", "--quick", "--seed", "3", "--out", str(out), *params])
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for method in ("gate", "wta", "gmr", "visual_knn", "stage_classifier"):
        m = metrics["box_grasp"][method]
        for name in ("accuracy", "precision", "recall", "f1", "f1_at_50", "delay",
                     "event_delay"):
            assert name in m
        assert 0.0 <= m["f1"] <= 1.0
    assert metrics["box_grasp"]["generalisation"]["held_out"] == "missed_box"
    operative = (out / "operative_config.gin").read_text()
    assert "run_demo.num_train = 4" in operative
    assert "run_demo.seed = 3" in operative and "run_demo.quick = True" in operative
    table = (out / "table.md").read_text()
    assert "| box_grasp | gate |" in table and "| box_grasp | wta |" in table
    assert any(p.endswith(".png") for p in os.listdir(out / "plots"))
    saved = np.load(out / "expert_outputs" / "box_grasp.npz")
    assert saved["eps_train"].shape == (8, saved["label_train"].shape[1], 4)
    assert list(saved["expert_names"]) == list(metrics["box_grasp"]["gate"]["calibration"])
    assert (out / "detector" / "box_grasp.msgpack").stat().st_size > 0
    assert json.loads((out / "detector" / "box_grasp.json").read_text())["experts"]


@pytest.mark.parametrize("args,message", [
    (["demo", "--gin-param", "run_demo.tasks = ('juggle',)"], "not simulated tasks"),
    (["demo", "--gin-param", "run_demo.no_such_arg = 1"], "bad gin configuration"),
    (["demo", "--gin", "missing.gin"], "does not exist"),
    (["bench", "nope"], "unknown benchmark"),
])
def test_cli_errors_are_one_line_without_traceback(args, message, tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-m", "ivadjax.cli", *args, "--out", str(tmp_path)]
                       if args[0] == "demo" else [sys.executable, "-m", "ivadjax.cli", *args],
                       capture_output=True, text=True, env=env, cwd=os.path.dirname(
                           os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr

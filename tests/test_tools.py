"""The maintenance scripts of ``tools/`` that regenerate figures quoted in ``docs/``."""

import importlib.util
import json
import os

import numpy as np
import pytest

TOOLS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tools")


def _tool(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(TOOLS, f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _outputs():
    """Three episodes of 20 frames: one of kind 1 where expert ``b`` alarms (and wins on
    confidence) from frame 3 and the label starts at 6, one of kind 2 detected after
    its onset, one normal."""
    b, t = 3, 20
    label = np.zeros((b, t), bool); label[0, 6:12] = True; label[1, 10:15] = True
    pred_a = np.zeros((b, t), bool); pred_a[1, 12:15] = True
    pred_b = np.zeros((b, t), bool); pred_b[0, 3:12] = True
    conf_a = np.full((b, t), 0.6, np.float32)
    conf_b = np.full((b, t), 0.5, np.float32); conf_b[0, 3:12] = 0.9
    o = {"expert_names": np.asarray(["a", "b"]),
         "anomaly_names": np.asarray(["none", "k1", "k2"]),
         "label": label, "anomaly": np.asarray([1, 2, 0]), "dt": np.asarray(0.1)}
    for n, p, c in (("a", pred_a, conf_a), ("b", pred_b, conf_b)):
        o.update({f"{n}.pred": p, f"{n}.conf": c, f"{n}.score": c, f"{n}.eps": c})
    return o


def test_alarm_runs_finds_the_runs_that_begin_before_the_onset(tmp_path, capsys):
    tool = _tool("alarm_runs")
    windows = {"wta": 1, "a": 1, "b": 1}
    res = tool.early_runs(_outputs(), windows)
    # winner-takes-all: b wins frames 3-11 of episode 0 and alarms from frame 3
    assert res["wta"] == [{"episode": 0, "kind": "k1", "onset": 6,
                           "lead_s": pytest.approx(0.3), "raw_alarms": {"a": 0, "b": 3}}]
    assert res["b"] == [{"episode": 0, "kind": "k1", "onset": 6,
                         "lead_s": pytest.approx(0.3), "raw_alarms": {"b": 3}}]
    assert res["a"] == []  # detects episode 1 two frames after its onset
    assert tool.early_runs(_outputs(), windows, kind="k2")["wta"] == []
    with pytest.raises(ValueError, match="kind must be one of"):
        tool.early_runs(_outputs(), windows, kind="none")
    # the command line: a run folder with its expert outputs, and a clear error without
    run = tmp_path / "run"
    (run / "expert_outputs").mkdir(parents=True)
    np.savez(run / "expert_outputs" / "test.npz", **_outputs())
    (run / "run.json").write_text(json.dumps({"windows": windows}))
    assert tool.main([str(run)]) == 0
    assert "episode   0 k1" in capsys.readouterr().out
    assert tool.main([str(tmp_path / "missing")]) == 2
    assert "not found" in capsys.readouterr().err


def test_stage_encoders_names_a_bad_task(capsys):
    tool = _tool("stage_encoders")
    assert tool.main(["no_such_task"]) == 2
    assert "no_such_task" in capsys.readouterr().err


def test_replot_tradeoff_draws_the_saved_curves_and_keeps_an_existing_file(tmp_path, capsys):
    tool = _tool("replot_tradeoff")
    run = tmp_path / "pour"
    run.mkdir()
    assert tool.main([str(run), "--out", str(tmp_path / "a.png")]) == 2
    assert "metrics.json not found" in capsys.readouterr().err
    (run / "metrics.json").write_text(json.dumps({"gate": {}}))
    assert tool.main([str(run), "--out", str(tmp_path / "a.png")]) == 2
    assert "no 'tradeoff' curves" in capsys.readouterr().err
    curve = {"threshold": [0.3, 0.5], "event_delay": [0.1, None],
             "false_alarms_per_normal": [0.2, 0.0]}
    (run / "metrics.json").write_text(json.dumps({"tradeoff": {"gate": curve, "wta": curve}}))
    out = tmp_path / "a.png"
    assert tool.main([str(run), "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    assert tool.main([str(run), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err and out.read_bytes() == data
    assert tool.main([str(run), "--out", str(out), "--overwrite"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "pour"]  # no temporary left

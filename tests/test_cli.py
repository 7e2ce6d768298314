"""The command line: the demo end to end (tiny settings) and clean errors."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ivadjax.cli import main


TINY = ["run_experiment.sizes = {'demos': 4, 'calibration': 2, 'stage_train': 6, "
        "'gate_train': 8, 'validation': 6, 'test': 6}",
        "run_experiment.backbone_weights = None", "run_experiment.backbone_input_size = 64",
        "run_experiment.gate_candidates = {}", "stage_classifier.epochs = 1",
        "train_gate.epochs = 3"]


def _gin(params):
    return [a for p in params for a in ("--gin-param", p)]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "demo"
    rc = main(["demo", "--quick", "--seed", "3", "--tasks", "box_grasp", "--out", str(out),
               *_gin(TINY)])
    assert rc == 0
    return out


def test_demo_writes_results(demo_dir):
    out = demo_dir
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["box_grasp"]["methods"] == [
        "gate", "wta", "wta_calibrated", "gmr", "gmr_calibrated", "visual_knn",
        "visual_knn_calibrated", "stage_classifier"]
    for method in metrics["box_grasp"]["methods"]:
        m = metrics["box_grasp"][method]
        for name in ("accuracy", "precision", "recall", "f1", "f1_at_50", "delay",
                     "event_delay", "early_false_alarms", "offline"):
            assert name in m
    assert metrics["box_grasp"]["generalisation"]["held_out"] == "missed_box"
    assert metrics["box_grasp"]["generalisation"]["refitted"] == ["stage_classifier"]
    run = out / "box_grasp"
    operative = (run / "operative_config.gin").read_text()
    assert "run_experiment.seed = 3" in operative
    assert "run_experiment.task = 'box_grasp'" in operative
    assert "box_grasp/gmr.num_components = 2" in operative or "num_components = 2" in operative
    assert "train_gate.epochs = 3" in operative
    table = (out / "table.md").read_text()
    assert "| box_grasp | gate |" in table and "| box_grasp | wta |" in table
    assert any(p.endswith(".png") for p in os.listdir(run / "plots"))
    saved = np.load(run / "expert_outputs" / "gate_train.npz")
    assert list(saved["part_names"]) == json.loads((run / "run.json").read_text())["gate_inputs"]
    assert (run / "log.txt").read_text().count("seconds per stage") == 1


def _without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.startswith("profile")}


def test_demo_jobs_runs_tasks_in_processes_with_the_same_results(demo_dir, tmp_path):
    """``--jobs 2`` runs each task as ``ivadjax train`` in a process of its own: the
    same results as in this process, the task's output in OUT/TASK.log, and a second
    run into the same folder refused before any process starts."""
    out = tmp_path / "demo"
    args = ["demo", "--quick", "--seed", "3", "--tasks", "box_grasp", "--jobs", "2",
            "--out", str(out), *_gin(TINY)]
    assert main(args) == 0
    here = json.loads((demo_dir / "metrics.json").read_text())["box_grasp"]
    there = json.loads((out / "metrics.json").read_text())["box_grasp"]
    assert _without_timing(there) == _without_timing(here)
    assert set(there) - set(_without_timing(there))  # the profile is there, not compared
    assert (out / "table.md").read_text() == (demo_dir / "table.md").read_text()
    assert "seconds per stage" in (out / "box_grasp.log").read_text()
    log = (out / "box_grasp.log").read_text()
    assert main(args) == 2
    assert (out / "box_grasp.log").read_text() == log  # nothing lost


def test_demo_jobs_checks_bindings_before_any_process(tmp_path, capsys):
    """A bad binding with ``--jobs`` stops the demo in this process: no task process
    starts (no log, no relayed failure)."""
    out = tmp_path / "demo"
    assert main(["demo", "--jobs", "2", "--out", str(out), "--gin-param",
                 "train_gate.hiden = 3"]) == 2
    err = capsys.readouterr().err
    assert "bad gin configuration" in err and "failed (exit status" not in err
    assert not out.exists() or not any(p.suffix == ".log" for p in out.iterdir())


def test_demo_refuses_to_overwrite(demo_dir):
    assert main(["demo", "--quick", "--tasks", "box_grasp", "--out", str(demo_dir),
                 *_gin(TINY)]) == 2


def test_eval_rescores_a_saved_run(demo_dir, tmp_path):
    out = tmp_path / "eval"
    assert main(["eval", str(demo_dir / "box_grasp"), "--episodes", "4", "--seed", "5",
                 "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"gate", "wta", "gmr", "visual_knn", "stage_classifier"}
    assert metrics["gate"]["episodes"] == 4


def test_train_runs_a_config(tmp_path, capsys):
    cfg = tmp_path / "gmr_only.gin"
    cfg.write_text("include 'moe/base.gin'\n"
                   "run_experiment.experts = ('gmr',)\n"
                   "run_experiment.holdout = None\n")
    out = tmp_path / "run"
    assert main(["train", str(cfg), "--out", str(out), *_gin(TINY)]) == 0
    manifest = json.loads((out / "run.json").read_text())
    assert manifest["experts"] == ["gmr"] and manifest["gate_inputs"] == ["gmr_force",
                                                                          "gmr_distance"]
    # the closing line names what the folder holds, no more
    last = capsys.readouterr().out.strip().splitlines()[-1]
    listed = last[last.index("(") + 1:last.rindex(")")].split(", ")
    assert sorted(n.rstrip("/") for n in listed) == sorted(os.listdir(out))


@pytest.mark.parametrize("args,message", [
    (["demo", "--tasks", "juggle"], "task must be one of"),
    (["demo", "--gin-param", "run_experiment.no_such_arg = 1"], "bad gin configuration"),
    (["demo", "--gin-param", "gmr.num_componets = 3"], "gmr has no parameter(s) ['num_componets']"),
    (["demo", "--gin-param", "train_gate.hiden = 3"], "bad gin configuration"),
    (["demo", "--gin-param", "train_gate.hidden = "], "bad gin configuration"),
    (["demo", "--gin", "missing.gin"], "does not exist"),
    (["train", "missing.gin"], "does not exist"),
    (["eval", "no_such_run"], "is not a run folder"),
    (["bench", "nope"], "unknown benchmark"),
    (["inspect", ""], "path must not be empty"),
    (["train", "experiments/moe/quick.gin", "--gin-param", "run_experiment.seed = [[["],
     "bad gin configuration"),
    (["train", "experiments"], "gin config file 'experiments' is a folder, not a file"),
    (["train", "experiments/moe/quick.gin", "--gin-param", "run_experiment.task = 'juggle'"],
     "task must be one of"),
    (["train", "experiments/moe/quick.gin", "--gin-param",
      "run_experiment.gate_candidates = {'decision_threshold': [0.5, 1.5]}"],
     "gate_candidates['decision_threshold'] values must be in (0, 1), got 1.5"),
    (["train", "experiments/moe/quick.gin", "--gin-param", "run_experiment.sizes = 'abc'"],
     "sizes must map split names to episode counts, got 'abc'"),
    (["demo", "--seed", "99999999999999999999"], "--seed: must be in [0, 2**32)"),
    (["demo", "--compile-cache", "README.md"],
     "--compile-cache must be a folder, got the file 'README.md'"),
    (["demo", "--devices", "0"], "--devices must be >= 1, got 0"),
    (["demo", "--jobs", "0"], "--jobs must be >= 1, got 0"),
    (["demo", "--tasks", "pour", "pour"], "tasks names ['pour'] more than once"),
    (["demo", "--jobs", "2", "--gin-param", "train_gate.hiden = 3"], "bad gin configuration"),
    (["demo", "--jobs", "2", "--tasks", "juggle"], "task juggle failed (exit status 2): "),
    (["demo", "--jobs", "2", "--coordinator", "localhost:1", "--num-processes", "2",
      "--process-id", "1", "--devices", "2"], "--jobs runs the tasks in processes of this host"),
    (["train", "experiments/moe/quick.gin", "--devices", "2"],
     "devices is 2, but only 1 cpu device(s) are available"),
    (["train", "experiments/patrol/base.gin", "--devices", "2"],
     "--devices applies to the 'moe' experiments; the config runs 'patrol'"),
    (["train", "experiments/moe/quick.gin", "--coordinator", "localhost:1"],
     "--coordinator, --num-processes and --process-id go together"),
    (["demo", "--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "2",
      "--devices", "2"], "--process-id must be in [0, 1] (--num-processes 2), got 2"),
    (["train", "experiments/moe/quick.gin", "--coordinator", "localhost:1", "--num-processes",
      "2", "--process-id", "0"], "give --devices N, N counting the devices of all of them"),
    (["demo", "--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "1",
      "--devices", "2", "--join-timeout", "1"],
     "--coordinator localhost:1: no process 0 answered there within the join timeout"),
    (["demo", "--coordinator", "localhost", "--num-processes", "2", "--process-id", "1",
      "--devices", "2"], "--coordinator must be 'HOST:PORT'"),
    (["train", "experiments/moe/quick.gin", "--coordinator", "localhost:1", "--num-processes",
      "2", "--process-id", "1", "--devices", "2", "--join-timeout", "0"],
     "--join-timeout must be > 0 seconds, got 0.0"),
])
def test_cli_errors_are_one_line_without_traceback(args, message, tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = ["--out", str(tmp_path / "out")] if args[0] in ("demo", "train") else []
    r = subprocess.run([sys.executable, "-m", "ivadjax.cli", *args, *out],
                       capture_output=True, text=True, env=env, cwd=os.path.dirname(
                           os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr
    assert "In call to configurable" not in r.stderr  # gin's note on a configured call


def test_bench_imports_the_benchmarks_shared_helpers():
    """``ivadjax bench NAME`` runs the script as ``python benchmarks/NAME.py`` would, so
    that ``benchmarks/_timing.py`` imports."""
    r = subprocess.run([sys.executable, "-m", "ivadjax.cli", "bench", "deploy", "--help"],
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"),
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0, r.stderr
    assert "usage: deploy.py" in r.stdout


def test_broken_run_folders_and_outputs_are_refused(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text("[1, 2]")
    assert main(["eval", str(run)]) == 2
    assert "must hold a JSON object, got list" in capsys.readouterr().err
    (run / "run.json").write_text('{"format": 1}')
    (run / "models").mkdir()
    assert main(["eval", str(run)]) == 2
    assert "'task' must be a non-empty string, got None" in capsys.readouterr().err
    (run / "run.json").write_text('{"experiment": "patrol", "task": "patrol"}')
    assert main(["eval", str(run)]) == 2
    assert "record of a 'patrol' study, which saves no detector" in capsys.readouterr().err
    (run / "run.json").write_text('{"format": 1}')
    # an export never replaces the run it reads, even with --overwrite
    for out in (run, run / "models"):
        assert main(["export", str(run), "--format", "json", "--out", str(out),
                     "--overwrite"]) == 2
        assert "overlaps the run folder" in capsys.readouterr().err
    assert (run / "run.json").is_file()
    # eval folder: a non-empty --out needs --overwrite, a file is refused
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("x")
    assert main(["eval", "folder", str(tmp_path), "--out", str(full)]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    assert main(["eval", "folder", str(tmp_path), "--out", str(full / "keep.txt")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert (full / "keep.txt").read_text() == "x"


_CACHED = """
import sys
from ivadjax.cli import _compile_cache
_compile_cache(sys.argv[1])
import jax, jax.numpy as jnp
from ivadjax._profile import Clock
x = jnp.arange(5.0)
clock = Clock()
y = jax.jit(lambda v: jnp.cumsum(jnp.sin(v) * 7.0))(x).block_until_ready()
clock.lap("f", lambda _: None)
print(clock.compilations["f"], clock.cache_loads["f"], float(y[-1]))
"""


def test_compile_cache_lets_a_second_process_load_instead_of_compiling(tmp_path):
    cache = tmp_path / "xla"
    runs = [subprocess.run([sys.executable, "-c", _CACHED, str(cache)], capture_output=True,
                           text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"))
            for _ in range(2)]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr[-2000:]
    (c1, l1, y1), (c2, l2, y2) = (r.stdout.split() for r in runs)
    assert (int(c1), int(l1)) == (1, 0)
    assert (int(c2), int(l2)) == (0, 1)  # the second process loaded it, compiling nothing
    assert y1 == y2
    assert any(f.name.endswith("-cache") for f in cache.iterdir())


def test_process_zero_stops_before_the_check_in_when_its_out_holds_a_run(tmp_path):
    (tmp_path / "run.json").write_text("{}")
    r = subprocess.run([sys.executable, "-m", "ivadjax.cli", "train", "experiments/moe/quick.gin",
                        "--coordinator", "localhost:1", "--num-processes", "2", "--process-id",
                        "0", "--devices", "2", "--out", str(tmp_path)],
                       capture_output=True, text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"),
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{str(tmp_path)!r} holds an earlier run; choose another --out" in r.stderr
    assert (tmp_path / "run.json").read_text() == "{}"


DISTRIBUTED_GIN = """include 'moe/base.gin'
run_experiment.experts = ('gmr',)
run_experiment.holdout = None
run_experiment.backend = 'native'
run_experiment.sizes = {'demos': 4, 'calibration': 1, 'stage_train': 0, 'gate_train': 16,
                        'validation': 8, 'test': 8}
run_experiment.gate_candidates = {}
run_experiment.window_candidates = [2, 4]
run_experiment.tradeoff_scales = (1.0,)
train_gate.epochs = 3
train_gate.batch_size = 8
"""


def _train_processes(cfg, out, tmp, n, devices_each):
    """``n`` processes of ``ivadjax train`` with ``devices_each`` host devices each."""
    from multihost import free_port, run_together

    port = free_port()
    tmp.mkdir()
    env = dict(os.environ, JAX_PLATFORMS="cpu", TMPDIR=str(tmp),
               XLA_FLAGS=f"--xla_force_host_platform_device_count={devices_each}")
    dist = lambda i: ["--coordinator", f"localhost:{port}", "--num-processes", str(n),  # noqa: E731
                      "--process-id", str(i)] if n > 1 else []
    cmds = [[sys.executable, "-m", "ivadjax.cli", "train", str(cfg), "--devices", "8",
             "--out", str(out), *dist(i)] for i in range(n)]
    return run_together(cmds, [tmp.parent / f"{tmp.name}_{i}.log" for i in range(n)], env=env)


@pytest.mark.slow
def test_train_over_two_processes_writes_one_run(tmp_path):
    """``ivadjax train --devices 8`` over two processes of 4 host devices, joined as
    the hosts of a cluster would be: the gate trains over all 8, process 0 alone
    writes the run, and it equals the run of one process with 8 devices."""
    cfg = tmp_path / "tiny.gin"
    cfg.write_text(DISTRIBUTED_GIN)
    two, one = tmp_path / "two", tmp_path / "one"
    logs = _train_processes(cfg, two, tmp_path / "tmp_two", 2, 4)
    _train_processes(cfg, one, tmp_path / "tmp_one", 1, 8)
    assert "process 1 done; process 0 writes the run to" in logs[1]
    assert not list((tmp_path / "tmp_two").iterdir())  # process 1's folder is gone
    m2, m1 = (json.loads((d / "metrics.json").read_text()) for d in (two, one))
    assert m2["devices"] == m1["devices"] == 8
    for method in ("gate", "wta"):
        for key in ("f1", "f1_at_50", "window"):
            assert m2[method][key] == pytest.approx(m1[method][key], abs=1e-6), (method, key)
    g2, g1 = (np.load(d / "models" / "gate.npz") for d in (two, one))
    assert sorted(g2.files) == sorted(g1.files)
    for name in g1.files:
        if g1[name].dtype.kind == "f":
            np.testing.assert_allclose(g2[name], g1[name], atol=1e-4, err_msg=name)

"""Sweeps: grid parsing, the vmapped gate sweep against sequential training, the
command line's outputs and errors, and the process backends (local pool, Ray)."""

import contextlib
import csv
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from ivadjax import pipeline as P
from ivadjax.cli import main
from ivadjax import sweep as S
from ivadjax.pipeline._serialize import load_tree

SIZES = dict(demos=6, calibration=2, stage_train=0, gate_train=16, validation=8, test=12)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY_GIN = """include 'moe/base.gin'
run_experiment.experts = ('gmr',)
run_experiment.holdout = None
run_experiment.sizes = {'demos': 6, 'calibration': 2, 'stage_train': 0, 'gate_train': 16,
                        'validation': 8, 'test': 12}
run_experiment.gate_candidates = {}
run_experiment.tradeoff_scales = (0.8, 1.0, 1.5)
train_gate.epochs = 4
"""


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep_cfg") / "tiny.gin"
    path.write_text(TINY_GIN)
    return str(path)


def test_parse_grid_reads_python_literals():
    grid = S.parse_grid(["train_gate.learning_rate=[0.01, 3e-2]",
                         "box_grasp/gmr.num_components = [1, 2]",
                         "run_experiment.task=['box_grasp', 'pour']"])
    assert grid == {"train_gate.learning_rate": [0.01, 0.03],
                    "box_grasp/gmr.num_components": [1, 2],
                    "run_experiment.task": ["box_grasp", "pour"]}
    assert S.binding("run_experiment.task", "pour") == "run_experiment.task = 'pour'"


@pytest.mark.parametrize("spec, match", [
    ("train_gate.learning_rate", "must read PARAM="),
    ("learning_rate=[1]", "is not a gin binding name"),
    ("train_gate.learning_rate=0.1", "train_gate.learning_rate: values must be a bracketed"),
    ("train_gate.learning_rate=[0.1, x]", "train_gate.learning_rate: .* is not a list"),
    ("train_gate.learning_rate=[]", "train_gate.learning_rate: the list of values is empty"),
    ("train_gate.learning_rate=[0.1, 0.1]", "lists the value"),
])
def test_parse_grid_errors_name_the_parameter(spec, match):
    with pytest.raises(ValueError, match=match):
        S.parse_grid([spec])


def test_sweep_points_grid_and_random():
    grid = {"a.x": [1, 2, 3], "a.y": [0.1, 0.2]}
    full = S.sweep_points(grid)
    assert len(full) == 6 and full[0] == {"a.x": 1, "a.y": 0.1} and full[-1] == {"a.x": 3,
                                                                                   "a.y": 0.2}
    drawn = S.sweep_points(grid, random=4, seed=3)
    assert len(drawn) == 4 and len({tuple(p.values()) for p in drawn}) == 4
    assert all(p in full for p in drawn)
    assert drawn == S.sweep_points(grid, random=4, seed=3)
    assert S.sweep_points(grid, random=6, seed=0) != S.sweep_points(grid, random=6, seed=1)
    with pytest.raises(ValueError, match="--random 7 asks for more points"):
        S.sweep_points(grid, random=7)
    with pytest.raises(ValueError, match="--random must be a positive integer"):
        S.sweep_points(grid, random=0)


def test_which_parameters_vmap():
    assert S.is_vmapped({"train_gate.learning_rate": [1], "train_gate.seed": [0]})
    assert S.is_vmapped({"train_gate.init_alpha": [1], "train_gate.early_weight": [1]})
    assert not S.is_vmapped({"train_gate.learning_rate": [1], "gmr.num_components": [1]})
    assert not S.is_vmapped({"train_gate.hidden": [8, 16]})  # changes shapes
    assert not S.is_vmapped({"gmr.threshold_quantile": [0.99, 1.0]})  # refits the expert


@pytest.fixture(scope="module")
def prepared():
    return P.prepare_experiment(task="box_grasp", sizes=SIZES, experts=("gmr",),
                                expert_params={"gmr": {"num_components": 2}}, holdout=None,
                                log=lambda m: None)


def test_vmapped_sweep_equals_sequential_fits(prepared):
    points = [{"train_gate.learning_rate": 3e-3, "train_gate.init_alpha": 2.0},
              {"train_gate.learning_rate": 3e-2, "train_gate.init_alpha": 1.0,
               "train_gate.seed": 1},
              {"train_gate.early_weight": 10.0, "train_gate.seed": 2},
              {"train_gate.pos_weight": 2.0, "train_gate.weight_decay": 0.0}]
    gate_params = {"epochs": 5, "patience": 3, "early_weight": 3.0}
    swept = S.sweep_gates(prepared, points, gate_params=gate_params)
    assert len(swept) == len(points)
    gate_key = P.split_key(prepared.key, "gate")
    results = []
    for pt, (gate, hist) in zip(points, swept):
        key = gate_key if "train_gate.seed" not in pt else jax.random.fold_in(
            gate_key, pt["train_gate.seed"])
        kw = {**gate_params, **{p.split(".", 1)[1]: v for p, v in pt.items()
                                if p != "train_gate.seed"}}
        ref, ref_hist = P.fit_fusion(prepared.scores["gate_train"],
                                     prepared.splits["gate_train"], key=key, **kw)
        assert gate.expert_names == ref.expert_names and gate.num_groups == ref.num_groups
        for a, b in zip(jax.tree.leaves(gate.params), jax.tree.leaves(ref.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
        assert hist["best_epoch"] == ref_hist["best_epoch"]
        np.testing.assert_allclose(hist["val_loss"], ref_hist["val_loss"], rtol=1e-5)
        got, want = S.evaluate_gate(prepared, gate), S.evaluate_gate(prepared, ref)
        for m in ("gate", "wta"):
            for k in ("f1", "f1_at_50", "early_false_alarms"):
                assert got["test"][m][k] == pytest.approx(want["test"][m][k], abs=1e-3), (m, k)
        assert got["validation_criterion"] == pytest.approx(want["validation_criterion"],
                                                            abs=1e-3)
        results.append(got)
    # the points differ: the sweep did not train one gate four times
    losses = [h["val_loss"][-1] for _, h in swept]
    assert len({round(v, 6) for v in losses}) > 1


def test_sweep_gates_refuses_shape_parameters(prepared):
    with pytest.raises(ValueError, match="do not sweep in one vmapped program"):
        S.sweep_gates(prepared, [{"train_gate.hidden": 8}], gate_params={})


def test_cli_vmapped_sweep_writes_table_plots_and_points(config, tmp_path, capsys):
    out = tmp_path / "sweep"
    rc = main(["sweep", config, "--grid", "train_gate.learning_rate=[0.003, 0.03]",
               "--grid", "train_gate.seed=[0, 1, 2]", "--random", "3", "--seed", "1",
               "--out", str(out)])
    assert rc == 0
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    assert list(rows[0])[:3] == ["point", "train_gate.learning_rate", "train_gate.seed"]
    for r in rows:
        assert 0.0 <= float(r["gate_f1"]) <= 1.0 and r["wta_f1"] and r["validation_criterion"]
        assert not r["error"]
        folder = out / r["point"]
        assert (folder / "gate.npz").is_file()
        saved = json.loads((folder / "metrics.json").read_text())
        assert saved["params"]["train_gate.seed"] == int(r["train_gate.seed"])
        assert saved["test"]["gate"]["f1"] == pytest.approx(float(r["gate_f1"]))
        gate = load_tree(str(folder / "gate.npz"))
        assert gate.expert_names == ("gmr_force", "gmr_distance")
    # the winner-takes-all baseline has no learned part: the same at every point
    assert len({r["wta_f1"] for r in rows}) == 1
    for p in ("train_gate.learning_rate", "train_gate.seed"):
        assert (out / "plots" / f"{p}.png").stat().st_size > 1000
    md = (out / "results.md").read_text()
    assert md.count("| point_") == 3 and "gate_f1_at_50" in md
    assert json.loads((out / "sweep.json").read_text())["path"] == "vmapped"
    assert "vmapped path" in capsys.readouterr().out
    # an existing sweep folder is kept unless --overwrite
    assert main(["sweep", config, "--grid", "train_gate.seed=[0]", "--out", str(out)]) == 2


def _cli(args, cwd):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", "ivadjax.cli", *args], capture_output=True,
                          text=True, env=env, cwd=cwd)


@pytest.mark.parametrize("args, message", [
    (["sweep", "missing.gin", "--grid", "train_gate.seed=[0]"],
     "gin config file 'missing.gin' does not exist"),
    (["sweep", "CFG", "--grid", "train_gate.learnin_rate=[0.1]"],
     "--grid train_gate.learnin_rate: bad gin configuration"),
    (["sweep", "CFG", "--grid", "gmr.num_componets=[1, 2]"],
     "gmr has no parameter(s) ['num_componets']"),
    (["sweep", "CFG", "--grid", "train_gate.learning_rate=[0.1, oops]"],
     "--grid train_gate.learning_rate: '[0.1, oops]' is not a list of Python literals"),
    (["sweep", "CFG", "--grid", "train_gate.learning_rate=0.1"],
     "values must be a bracketed list"),
    (["sweep", "CFG", "--grid", "train_gate.learning_rate=[-0.1]"],
     "--grid train_gate.learning_rate: learning_rate must be in"),
    (["sweep", "CFG", "--grid", "train_gate.seed=[0, 1]", "--grid", "gmr.num_components=[1]"],
     "--grid train_gate.seed sweeps on the vmapped path only"),
    (["sweep", "CFG", "--grid", "gmr.num_components=[1, 2]"],
     "the config binds box_grasp/gmr.num_components = 2, which wins"),
    (["sweep", "CFG", "--grid", "gmr.num_components=[1]", "--address", "auto"],
     "--address needs --backend ray"),
    (["sweep", "CFG"], "a sweep needs at least one --grid"),
    (["sweep", "CFG", "--grid", "train_gate.seed=[0, 1]", "--backend", "ray", "--address",
      "garbage"], "this grid trains every gate in one vmapped program here"),
    (["sweep", "CFG", "--grid", "train_gate.seed=[0]", "--devices", "0"],
     "--devices must be a positive integer, got 0"),
    (["sweep", "CFG", "--grid", "train_gate.seed=[0]", "--devices", "2"],
     "devices is 2, but only 1 cpu device(s) are available"),
    (["sweep", "CFG", "--grid", "box_grasp/gmr.num_components=[1]", "--devices", "2"],
     "--devices is 2, but JAX sees 1 cpu device(s)"),
    (["sweep", "CFG", "--grid", "box_grasp/gmr.num_components=[1]", "--devices", "1",
      "--backend", "ray"], "--devices spreads the points over this machine's devices"),
    (["sweep", "CFG", "--grid", "box_grasp/gmr.num_components=[1]", "--gpus-per-point", "1"],
     "--gpus-per-point needs --backend ray"),
    (["sweep", "CFG", "--grid", "box_grasp/gmr.num_components=[1]", "--gpus-per-point", "-1",
      "--backend", "ray"], "--gpus-per-point must be 0, a fraction of one GPU"),
    (["sweep", "CFG", "--grid", "box_grasp/gmr.num_components=[1]", "--gpus-per-point", "1.5",
      "--backend", "ray"], "--gpus-per-point must be 0, a fraction of one GPU"),
])
def test_cli_sweep_errors_are_one_line(args, message, config, tmp_path):
    args = [config if a == "CFG" else a for a in args]
    r = _cli([*args, "--out", str(tmp_path / "out")], cwd=str(tmp_path))
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("ivadjax: error: "), r.stderr
    assert message in lines[0]
    assert not (tmp_path / "out").exists()  # nothing ran


def _process_sweep(config, out, *extra):
    return main(["sweep", config, "--grid", "box_grasp/gmr.num_components=[1, 2]",
                 "--out", str(out),
                 "--workers", "2", *extra])


def _check_process_outputs(out):
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["box_grasp/gmr.num_components"] for r in rows] == ["1", "2"]
    for r in rows:
        assert not r["error"] and 0.0 <= float(r["gate_f1"]) <= 1.0
        run = out / r["point"]
        manifest = json.loads((run / "run.json").read_text())
        assert manifest["experts"] == ["gmr"]
        assert f"gmr.num_components = {r['box_grasp/gmr.num_components']}" in (
            run / "operative_config.gin").read_text()
        metrics = json.loads((run / "metrics.json").read_text())
        assert metrics["gate"]["f1"] == pytest.approx(float(r["gate_f1"]))
    # a different number of components: a different expert (its thresholds per component)
    cal = [json.loads((out / r["point"] / "metrics.json").read_text())["gate"]["calibration"]
           for r in rows]
    assert len(cal[0]["gmr_force"]["threshold_scale"]) * 2 == len(
        cal[1]["gmr_force"]["threshold_scale"])
    assert (out / "plots" / "box_grasp_gmr.num_components.png").is_file()
    assert json.loads((out / "sweep.json").read_text())["path"] == "process"


@pytest.mark.slow
def test_process_sweep_local_workers(config, tmp_path):
    out = tmp_path / "local"
    assert _process_sweep(config, out) == 0
    _check_process_outputs(out)


@pytest.mark.slow
def test_process_sweep_pinned_to_a_device(config, tmp_path):
    out = tmp_path / "pinned"
    assert _process_sweep(config, out, "--devices", "1") == 0
    _check_process_outputs(out)
    with open(out / "results.csv") as f:
        assert [r["device"] for r in csv.DictReader(f)] == ["cpu:0", "cpu:0"]
    assert json.loads((out / "sweep.json").read_text())["devices"] == 1


@contextlib.contextmanager
def _ray_head(log_path, timeout_s=120):
    """A one-CPU Ray head node in its own process, started from an environment without
    JAX's compilation-cache variables (as a node of a cluster started elsewhere would
    be); yields its address and stops it afterwards. Its output goes to ``log_path``
    (a pipe nobody reads could fill and stall the node)."""
    import socket
    import time

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {k: v for k, v in os.environ.items()
           if k != "JAX_COMPILATION_CACHE_DIR" and not k.startswith("JAX_PERSISTENT_CACHE_")}
    env["JAX_PLATFORMS"] = "cpu"
    ray_cli = os.path.join(os.path.dirname(sys.executable), "ray")
    with open(log_path, "w") as log:
        head = subprocess.Popen([ray_cli, "start", "--head", "--block", f"--port={port}",
                                 "--node-ip-address=127.0.0.1", "--num-cpus=1",
                                 "--include-dashboard=false"], env=env,
                                stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout_s
        # the head prints this once it accepts drivers
        while "Ray runtime started" not in log_path.read_text():
            if head.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the Ray head did not start:\n" + log_path.read_text()[-2000:])
            time.sleep(0.5)
        yield f"127.0.0.1:{port}"
    finally:
        head.terminate()  # --block: stopping the command stops the node's processes
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait()


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_second_sweep_loads_what_the_first_compiled(config, tmp_path, backend):
    """Two sweeps, each its own worker process, sharing ``--compile-cache``. With Ray
    the points run on a head node started beforehand from an environment without the
    cache's settings (``--address``), so its workers get them only from the sweep's
    runtime environment, as the nodes of a real cluster would."""
    if backend == "ray":
        pytest.importorskip("ray")
    cache, points = tmp_path / "xla", []
    with (_ray_head(tmp_path / "ray_head.log") if backend == "ray"
          else contextlib.nullcontext()) as address:
        for name in ("first", "second"):
            out = tmp_path / name
            extra = ["--address", address] if address else []
            r = _cli(["sweep", config, "--grid", "train_gate.hidden=[8]", "--out", str(out),
                      "--workers", "1", "--backend", backend, "--compile-cache", str(cache),
                      *extra], cwd=str(tmp_path))
            assert r.returncode == 0, r.stderr[-2000:]
            with open(out / "results.csv") as f:
                (row,) = csv.DictReader(f)
            points.append(json.loads((out / row["point"] / "metrics.json").read_text()))
    loads = [sum(m["profile_cache_loads"].values()) for m in points]
    compiled = [sum(m["profile_compilations"].values()) for m in points]
    # the second compiles nothing: it loads every program the first compiled
    assert compiled[0] > 0 and compiled[1] == 0 and loads[1] >= compiled[0], (loads, compiled)
    assert points[0]["gate"] == points[1]["gate"]  # loaded programs compute the same


@pytest.mark.slow
def test_process_sweep_on_a_local_ray_cluster(config, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    assert _process_sweep(config, out, "--backend", "ray") == 0
    _check_process_outputs(out)
    with open(out / "results.csv") as f:  # no GPU here: the tasks asked for none
        assert all(r["device"].endswith(" cpu") for r in csv.DictReader(f))


@pytest.mark.slow
def test_ray_sweep_asking_for_gpus_the_cluster_lacks_is_one_line(config, tmp_path):
    pytest.importorskip("ray")
    r = _cli(["sweep", config, "--grid", "box_grasp/gmr.num_components=[1]", "--backend", "ray",
              "--workers", "1", "--gpus-per-point", "1", "--out", str(tmp_path / "out")],
             cwd=str(tmp_path))
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip().startswith("ivadjax: error")]
    assert lines == ["ivadjax: error: --gpus-per-point is 1, but no node of the Ray cluster "
                     "has that many GPUs (the most on one node: 0)"], r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_ray_sweep_points_take_the_gpus_ray_gives_them(config, tmp_path):
    """A local cluster that declares one GPU (Ray schedules by its resource count;
    JAX on this CPU-only install still runs on the CPU): half a GPU per point puts
    both points on GPU 0, and the device column says so."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, num_gpus=1, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "ray_gpu"
        assert _process_sweep(config, out, "--backend", "ray", "--gpus-per-point", "0.5") == 0
        assert ray.is_initialized()  # the sweep joined this cluster and left it running
    finally:
        ray.shutdown()
    _check_process_outputs(out)
    with open(out / "results.csv") as f:
        devices = [r["device"] for r in csv.DictReader(f)]
    assert len(devices) == 2 and all(d.endswith(" cpu (Ray GPU 0)") for d in devices), devices

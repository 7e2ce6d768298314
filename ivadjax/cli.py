"""The ``ivadjax`` command line: ``demo``, ``train``, ``eval``, ``sweep``, ``calibrate``,
``export``, ``inspect``, ``bench``.

Every run reads its parameters from gin (an experiment config from ``experiments/``,
then the user's ``--gin`` files and ``--gin-param`` bindings) and saves the operative
config and its log beside its results. Errors in arguments or inputs print one line
and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import runpy
import shutil
import sys
import tempfile
import time
from typing import Optional

__all__ = ["main"]

#: How the command line starts its one-line errors (``demo --jobs`` reads a task
#: process's from its log).
_ERROR = "ivadjax: error: "


def _add_compile_cache(p: argparse.ArgumentParser) -> None:
    p.add_argument("--compile-cache", default=os.environ.get("IVADJAX_COMPILE_CACHE") or None,
                   metavar="DIR", help="keep compiled XLA programs in DIR and load them in "
                   "later runs instead of compiling again (JAX's persistent compilation "
                   "cache; default: $IVADJAX_COMPILE_CACHE, else off)")


def _compile_cache(path: Optional[str]) -> None:
    """Turns on JAX's persistent compilation cache in ``path`` for this process and
    the processes it starts (sweep workers read the same environment variables).

    Every program is kept, however quickly it compiled. A cached program is the one
    XLA compiled before, so results do not change; the cache is keyed on the program,
    the JAX and XLA versions and the device. An entry that cannot be read (one cut
    short by an interrupted run, say) is compiled again, with JAX's warning.
    """
    if not path:
        return
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"--compile-cache must be a folder, got the file {path!r}")
    os.makedirs(path, exist_ok=True)
    settings = {"jax_compilation_cache_dir": os.path.abspath(path),
                "jax_persistent_cache_min_compile_time_secs": 0.0,
                "jax_persistent_cache_min_entry_size_bytes": 0}
    for name, value in settings.items():
        os.environ[name.upper()] = str(value)
    if "jax" in sys.modules:  # already imported: its configuration read the old environment
        import jax

        for name, value in settings.items():
            jax.config.update(name, value)


def _add_gin(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gin", action="append", default=[], metavar="FILE",
                   help="gin config file (repeatable), parsed after the shipped default")
    p.add_argument("--gin-param", action="append", default=[], metavar="BINDING",
                   help="gin binding such as 'train_gate.hidden = 32' (repeatable)")


def _add_devices(p: argparse.ArgumentParser) -> None:
    p.add_argument("--devices", type=int, default=None, metavar="N",
                   help="run a 'moe' experiment over the first N devices (default 1): MJX "
                   "rollouts split over them, the stage classifier and the gate train "
                   "data-parallel (docs/performance.md)")


def _add_processes(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("several hosts (jax.distributed; docs/performance.md)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="join a run of one process per host: the first process's address "
                   "and a free port; with --num-processes, --process-id and --devices")
    g.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="how many processes take part (one per host)")
    g.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's number, 0 to N-1; process 0 writes the results")
    g.add_argument("--join-timeout", type=float, default=300.0, metavar="SECONDS",
                   help="how long the processes wait for each other to start (default 300)")


def _join_processes(args, taken: Optional[str] = None) -> Optional[int]:
    """Joins a run of several processes (``ivadjax.parallel.join_processes``: every
    process checks in with process 0, then ``jax.distributed.initialize``) before JAX
    starts, so that ``--devices N`` counts the devices of all of them. Returns this
    process's number, or ``None`` when the run has one process. ``taken``: the
    results folder, when it already holds a run, which stops process 0 (without
    --overwrite) before it keeps the others waiting."""
    given = (args.coordinator, args.num_processes, args.process_id)
    if all(v is None for v in given):
        return None
    if any(v is None for v in given):
        raise ValueError("--coordinator, --num-processes and --process-id go together: "
                         "every process of the run gets all three")
    if args.num_processes < 1:
        raise ValueError(f"--num-processes must be >= 1, got {args.num_processes}")
    if not 0 <= args.process_id < args.num_processes:
        raise ValueError(f"--process-id must be in [0, {args.num_processes - 1}] "
                         f"(--num-processes {args.num_processes}), got {args.process_id}")
    if args.devices is None:
        raise ValueError("--coordinator runs one experiment over the devices of every "
                         "process: give --devices N, N counting the devices of all of them")
    if not args.join_timeout > 0:
        raise ValueError(f"--join-timeout must be > 0 seconds, got {args.join_timeout}")
    if taken and args.process_id == 0 and not args.overwrite:
        raise ValueError(f"{taken!r} holds an earlier run; choose another --out or pass "
                         "--overwrite (the other processes stop at the join timeout)")
    from ivadjax.parallel import join_processes

    try:
        return join_processes(args.coordinator, args.num_processes, args.process_id,
                              timeout=args.join_timeout)
    except ValueError as err:  # the rendezvous's messages start with "coordinator"
        msg = str(err)
        raise ValueError("--" + msg if msg.startswith("coordinator") else msg) from None
    except Exception as err:  # noqa: BLE001 - a failure of JAX's own join, said in one line
        first = (str(err).strip().splitlines() or [""])[0][:200]
        raise ValueError(f"--coordinator {args.coordinator}: could not join the "
                         f"{args.num_processes} processes ({type(err).__name__}: {first})"
                         ) from None


@contextlib.contextmanager
def _results_folder(out: str, process: Optional[int]):
    """``out`` for the process that writes the results (the only one, or process 0);
    for every other process of a distributed run, a temporary folder removed after."""
    if not process:
        yield out
        return
    tmp = tempfile.mkdtemp(prefix=f"ivadjax-process{process}-")
    try:
        yield os.path.join(tmp, "run")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class _Log:
    """Prints progress lines and keeps them for the run's ``log.txt``."""

    def __init__(self):
        self.lines: list = []

    def __call__(self, msg: str) -> None:
        print(msg, flush=True)
        self.lines.append(str(msg))


def _write_beside(run_dir: str, log: _Log) -> None:
    from ivadjax import _config

    with open(os.path.join(run_dir, "operative_config.gin"), "w") as f:
        f.write(_config.operative_config())
    with open(os.path.join(run_dir, "log.txt"), "w") as f:
        f.write("\n".join(log.lines) + "\n")


def _check_mcap(n) -> dict:
    if n < 0:
        raise ValueError(f"--mcap must be >= 0, got {n}")
    return {"mcap_episodes": n} if n else {}


def _check_devices(n) -> dict:
    if n is not None and n < 1:
        raise ValueError(f"--devices must be >= 1, got {n}")
    return {"devices": n} if n is not None else {}


def _run_config(files, params, out: str, overwrite: bool, mcap: int = 0,
                devices=None) -> dict:
    from ivadjax import _config

    extra = {**_check_mcap(mcap), **_check_devices(devices)}
    _config.parse(files, params)
    log = _Log()
    metrics = _config.experiment(out, overwrite=overwrite, log=log, **extra)
    _write_beside(out, log)
    return metrics


def _seed_binding(seed):
    return [f"run_experiment.seed = {seed}"] if seed is not None else []


def _cmd_demo(args) -> int:
    from ivadjax import _config, _demo

    base = os.path.join(_config.experiments_dir(), "moe", "quick.gin" if args.quick else
                        "base.gin")

    def run_task(task, out):
        return _run_config(*_demo_config(args, base, task), out, args.overwrite, args.mcap,
                           args.devices)

    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    if args.jobs > 1 and args.coordinator is not None:
        raise ValueError("--jobs runs the tasks in processes of this host; it does not "
                         "go with --coordinator")
    process = _join_processes(args, args.out if _demo.has_results(args.out) else None)
    t0 = time.perf_counter()
    with _results_folder(args.out, process) as out:
        _demo.run_demo(out, run_task if args.jobs == 1 else _task_in_process(args, base),
                       tasks=args.tasks, overwrite=args.overwrite, jobs=args.jobs)
    print(f"demo: {len(args.tasks)} task(s) in {time.perf_counter() - t0:.1f} s "
          f"(wall, {min(args.jobs, len(args.tasks))} at a time)")
    if process:
        print(f"process {process} done; process 0 writes the results to {args.out}/")
        return 0
    print(f"results written to {args.out}/ (metrics.json, table.md; one run folder per task)")
    return 0


def _demo_config(args, base: str, task: str):
    """The gin files and bindings of one demo task: ``--seed`` and the task are
    bindings, so each run's operative config reproduces it."""
    params = [*args.gin_param, *_seed_binding(args.seed), f"run_experiment.task = '{task}'"]
    return [base, *args.gin], params


def _task_in_process(args, base: str):
    """``run_task`` for ``demo --jobs N``: each task's experiment runs as ``ivadjax
    train`` in a process of its own, its output in ``OUT/TASK.log``. Every process
    sees the same devices (nothing places tasks on separate cards): on one GPU they
    share it, each allowed ``0.9 / min(N, tasks)`` of its memory
    (``XLA_PYTHON_CLIENT_MEM_FRACTION``, unless set). The bindings are checked here
    first, so that a bad one stops the demo before any process starts."""
    import json
    import subprocess

    from ivadjax import _config

    from ivadjax.pipeline._runs import run_dir_taken

    for task in args.tasks:
        _config.parse(*_demo_config(args, base, task))
        where = os.path.join(args.out, task)
        if not args.overwrite and (run_dir_taken(where) or os.path.exists(where + ".log")):
            raise ValueError(f"{where!r} or its log holds an earlier run; choose another "
                             "--out or pass --overwrite")
    env = dict(os.environ)
    at_once = min(args.jobs, len(args.tasks))
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / at_once:.3f}")

    def run_task(task, out):
        files, params = _demo_config(args, base, task)
        cmd = [sys.executable, "-m", "ivadjax.cli", "train", files[0], "--out", out,
               *(a for f in files[1:] for a in ("--gin", f)),
               *(a for p in params for a in ("--gin-param", p))]
        if args.overwrite:
            cmd.append("--overwrite")
        if args.mcap:
            cmd += ["--mcap", str(args.mcap)]
        if args.devices is not None:
            cmd += ["--devices", str(args.devices)]
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        log = out.rstrip(os.sep) + ".log"
        print(f"[{task}] running in a process of its own (its output: {log})", flush=True)
        t0 = time.perf_counter()
        with open(log, "w") as f:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
        if rc != 0:
            with open(log, errors="replace") as f:
                lines = [ln for ln in f.read().splitlines() if ln.strip()]
            said = [ln for ln in lines if ln.startswith(_ERROR)]
            why = said[-1][len(_ERROR):] if said else (lines[-1] if lines else "")
            raise ValueError(f"task {task} failed (exit status {rc}): {why[:500]} (log: {log})")
        print(f"[{task}] done in {time.perf_counter() - t0:.1f} s", flush=True)
        with open(os.path.join(out, "metrics.json")) as f:
            return json.load(f)

    return run_task


def _cmd_train(args) -> int:
    out = args.out or os.path.join("runs", os.path.splitext(os.path.basename(args.config))[0])
    from ivadjax.pipeline._runs import run_dir_taken

    process = _join_processes(args, out if run_dir_taken(out) else None)
    with _results_folder(out, process) as where:
        _run_config([args.config, *args.gin], [*args.gin_param, *_seed_binding(args.seed)],
                    where, args.overwrite, args.mcap, args.devices)
    if process:
        print(f"process {process} done; process 0 writes the run to {out}/")
        return 0
    print(f"run written to {out}/ ({_listing(out)})")
    return 0


def _listing(folder: str) -> str:
    """What a finished run folder holds, folders marked with a slash."""
    names = sorted(os.listdir(folder))
    return ", ".join(n + "/" if os.path.isdir(os.path.join(folder, n)) else n for n in names)


def _check_out_folder(out: str, overwrite: bool) -> None:
    """An output folder that exists must be empty unless ``--overwrite``."""
    from ivadjax.pipeline._runs import check_out_dir

    check_out_dir(out, overwrite, name="--out")


def _cmd_eval(args) -> int:
    if args.target == "folder":
        if args.mcap:
            raise ValueError("--mcap applies to re-scoring a run folder, not to eval folder")
        if not args.root:
            raise ValueError("eval folder needs the folder: ivadjax eval folder ROOT --out DIR")
        return _cmd_eval_folder(args)
    if args.root is not None:
        raise ValueError(f"eval RUN takes one folder; {args.root!r} is extra (a second folder "
                         "goes with 'eval folder ROOT')")
    return _cmd_eval_run(args)


def _cmd_eval_run(args) -> int:
    import jax

    from ivadjax import pipeline, sim
    from ivadjax.pipeline._runs import write_json

    _check_mcap(args.mcap)
    run = pipeline.load_run(args.target)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    out = args.out or os.path.join(args.target, f"eval-seed{args.seed}")
    _check_out_folder(out, args.overwrite)
    if run.manifest["task"] not in sim.task_names():
        raise ValueError(f"eval RUN scores new simulated episodes, and the run's task "
                         f"{run.manifest['task']!r} is not a simulated task "
                         f"({list(sim.task_names())})")
    task = sim.make_task(run.manifest["task"])
    needs_frames = any(pipeline.get_expert(n).needs_frames for n in run.experts)
    episodes = pipeline.simulate_splits(task, jax.random.key(args.seed),
                                        {"eval": args.episodes}, render=needs_frames)["eval"]
    res = pipeline.score_run(run, episodes)
    # each method at the window chosen for it on validation (older runs: one window)
    metrics = pipeline.evaluate(res["preds"], episodes,
                                window=run.manifest.get("windows", run.manifest["window"]))
    os.makedirs(out, exist_ok=True)
    if args.mcap:
        metrics["mcap"] = [os.path.relpath(p, out) for p in pipeline.write_episode_mcaps(
            os.path.join(out, "mcap"), episodes,
            pipeline.method_outputs(res, window=run.manifest["window"]), args.mcap)]
    write_json(os.path.join(out, "metrics.json"), metrics)
    table = pipeline.table_markdown({run.manifest["task"]: {m: metrics[m] for m in res["preds"]}})
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(table)
    print(table)
    print(f"results written to {out}/")
    return 0


def _cmd_eval_folder(args) -> int:
    import json

    from ivadjax.eval import evaluate_image_folder

    if args.out is None:
        raise ValueError("eval folder needs --out DIR")
    _check_out_folder(args.out, args.overwrite)

    weights = None if args.weights in ("none", "random") else args.weights
    metrics = evaluate_image_folder(args.root, args.out, backbone=args.backbone,
                                    weights=weights, k=args.k, top_images=args.top_images,
                                    refine=args.refine, mode=args.mode,
                                    coreset_ratio=args.coreset_ratio, seed=args.seed)
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, (dict, list))},
                     indent=2))
    return 0


def _cmd_sweep(args) -> int:
    from ivadjax import sweep as _sweep

    grid = _sweep.parse_grid(args.grid)
    out = args.out or os.path.join("runs", "sweep-" + os.path.splitext(
        os.path.basename(args.config))[0])
    res = _sweep.run_sweep([args.config, *args.gin], grid, out, bindings=args.gin_param,
                           random=args.random, seed=args.seed, backend=args.backend,
                           workers=args.workers, address=args.address,
                           overwrite=args.overwrite, devices=args.devices,
                           gpus_per_point=args.gpus_per_point)
    with open(os.path.join(res.out_dir, "results.md")) as f:
        print(f.read(), end="")
    failed = [r["point"] for r in res.rows if r["error"]]
    print(f"sweep of {len(res.points)} points ({res.path} path) written to {out}/ "
          "(results.csv, results.md, plots/, point_NNN/)")
    if failed:
        raise ValueError(f"{len(failed)} of {len(res.points)} points failed ({', '.join(failed)}); "
                         f"see {os.path.join(out, 'results.md')}")
    return 0


def _cmd_calibrate(args) -> int:
    from ivadjax.pipeline import calibrate_run

    try:
        stats = calibrate_run(args.run, args.false_alarm_rate, per=args.per,
                              episodes=args.episodes, check_episodes=args.check_episodes,
                              seed=args.seed, overwrite=args.overwrite)
    except FileExistsError as err:
        raise ValueError(str(err)) from None
    print(f"calibrated detector written to {os.path.join(args.run, 'calibrated')}/ "
          f"(gmr.npz, calibration.json; target {stats['false_alarm_rate']:g} per {stats['level']})")
    return 0


def _check_apart(out: str, run: str) -> None:
    """``--out`` may not be the run folder, contain it or name something the run holds:
    replacing it would delete (part of) the run being read."""
    if not os.path.isfile(os.path.join(run, "run.json")):
        return  # not a run folder: loading it says so
    o, r = os.path.realpath(out), os.path.realpath(run)
    if o == r or r.startswith(o + os.sep) or (o.startswith(r + os.sep) and os.path.lexists(o)):
        raise ValueError(f"--out {out!r} overlaps the run folder {run!r}; write the export "
                         f"elsewhere")


def _cmd_export(args) -> int:
    from ivadjax import export
    from ivadjax.pipeline import load_calibrated, load_run

    if args.coreset_ratio is not None and not 0.0 < args.coreset_ratio <= 1.0:
        raise ValueError(f"--coreset-ratio must be in (0, 1], got {args.coreset_ratio}")
    _check_apart(args.out, args.run)
    if os.path.lexists(args.out) and not args.overwrite:
        raise ValueError(f"{args.out!r} exists; pass --overwrite to replace it")
    cal = load_calibrated(args.run)
    if args.detector == "gmr":
        run = load_run(args.run, backbone=False)
        if "gmr" not in run.experts:
            raise ValueError(f"run {args.run!r} has no gmr expert")
        model, stats = cal if cal is not None else (run.experts["gmr"], None)
        export.export_detector(model, args.out, format=args.format, overwrite=args.overwrite,
                               calibration=stats)
    else:
        run = load_run(args.run)
        export.export_detector(run, args.out, format=args.format, overwrite=args.overwrite,
                               coreset_ratio=args.coreset_ratio,
                               calibration=None if cal is None else cal[1])
    print(f"{args.detector} detector of {args.run} written to {args.out} ({args.format})")
    return 0


def _find_benchmarks() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    for cand in (os.path.join(os.getcwd(), "benchmarks"),
                 os.path.join(os.path.dirname(here), "benchmarks")):
        if os.path.isdir(cand):
            return cand
    raise ValueError("benchmarks/ not found: run `ivadjax bench` from a source checkout")


def _cmd_bench(args) -> int:
    folder = _find_benchmarks()
    names = sorted(f[:-3] for f in os.listdir(folder) if f.endswith(".py")
                   and not f.startswith("_"))
    if args.name not in names:
        raise ValueError(f"unknown benchmark {args.name!r}; choose from {names}")
    sys.argv = [os.path.join(folder, f"{args.name}.py"), *args.rest]
    # as `python benchmarks/NAME.py` would: the script's folder first on the path, so
    # that its shared helpers (benchmarks/_timing.py) import
    sys.path.insert(0, folder)
    try:
        runpy.run_path(sys.argv[0], run_name="__main__")
    finally:
        sys.path.remove(folder)
    return 0


def _cmd_inspect(args) -> int:
    from ivadjax.io._inspect import topics_table

    print(topics_table(args.path))
    return 0


def _seed(text: str) -> int:
    """A seed as JAX's PRNG keys take it: an integer in [0, 2**32)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if not 0 <= value < 2 ** 32:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**32), got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ivadjax", description="Anomaly detection for robot "
                                "task executions: experts, fusion, evaluation.")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="the shipped MoE experiment for both simulated tasks")
    d.add_argument("--quick", action="store_true",
                   help="experiments/moe/quick.gin: a few minutes on a CPU")
    d.add_argument("--seed", type=_seed, default=None, help="seed (default: the config's, 0)")
    d.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    d.add_argument("--tasks", nargs="+", default=["box_grasp", "pour"])
    d.add_argument("--overwrite", action="store_true", help="replace earlier results")
    d.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="run the tasks N at a time, each in a process of its own (its "
                   "output in OUT/TASK.log; on one GPU they share the card); default 1: "
                   "in turn, in this process")
    d.add_argument("--mcap", type=int, default=0, metavar="N",
                   help="write N test episodes (round-robin over anomaly kinds) "
                   "with every method's per-frame outputs to RUN/mcap/episode_XXX.mcap")
    _add_devices(d)
    _add_processes(d)
    _add_gin(d)
    _add_compile_cache(d)
    d.set_defaults(func=_cmd_demo)

    t = sub.add_parser("train", help="run an experiment config into a run folder")
    t.add_argument("config", help="a .gin file, e.g. experiments/moe/box_grasp.gin")
    t.add_argument("--out", default=None, help="run folder (default runs/CONFIG_NAME)")
    t.add_argument("--seed", type=_seed, default=None)
    t.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    t.add_argument("--mcap", type=int, default=0, metavar="N",
                   help="write N test episodes (round-robin over anomaly kinds) "
                   "with every method's per-frame outputs to RUN/mcap/episode_XXX.mcap")
    _add_devices(t)
    _add_processes(t)
    _add_gin(t)
    _add_compile_cache(t)
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("eval", help="re-score a saved run on new episodes (ivadjax eval RUN), "
                       "or the visual expert on an image folder (ivadjax eval folder ROOT)")
    e.add_argument("target", help="a run folder, or the word 'folder'")
    e.add_argument("root", nargs="?", default=None, help="with 'folder': an MVTec-AD style "
                   "folder (train/good, test/<defect>, ground_truth/<defect>)")
    e.add_argument("--out", default=None)
    e.add_argument("--episodes", type=int, default=100,
                   help="new simulated episodes of the run's task (default 100)")
    e.add_argument("--seed", type=_seed, default=1, help="seed of the new episodes (default 1)")
    e.add_argument("--mcap", type=int, default=0, metavar="N",
                   help="write N re-scored episodes (round-robin over anomaly kinds) "
                   "with every method's per-frame outputs to OUT/mcap/episode_XXX.mcap")
    e.add_argument("--overwrite", action="store_true")
    e.add_argument("--backbone", default="mobilenet_v2")
    e.add_argument("--weights", default="imagenet",
                   help="'imagenet', a .pth/.safetensors path, or 'none' (random init)")
    e.add_argument("--k", type=int, default=10)
    e.add_argument("--top-images", type=int, default=10)
    e.add_argument("--refine", type=int, default=3)
    e.add_argument("--mode", default="two_stage", choices=["two_stage", "patchcore"])
    e.add_argument("--coreset-ratio", type=float, default=None)
    _add_compile_cache(e)
    e.set_defaults(func=_cmd_eval)

    w = sub.add_parser("sweep", help="run a config over a grid of gin bindings: a results "
                       "table, a plot per parameter, a folder per point (docs/sweeps.md)")
    w.add_argument("config", help="a .gin file, e.g. experiments/moe/quick.gin")
    w.add_argument("--grid", action="append", default=[], metavar="PARAM=[V1, V2]",
                   help="a gin binding and its values, e.g. "
                   "'train_gate.learning_rate=[0.003, 0.01]' (repeatable)")
    w.add_argument("--random", type=int, default=None, metavar="N",
                   help="N distinct points drawn uniformly from the grid (default: all)")
    w.add_argument("--seed", type=_seed, default=0, help="seed of the --random draws")
    w.add_argument("--backend", default="local", choices=["local", "ray"],
                   help="where points that change shapes or data run (default local)")
    w.add_argument("--workers", type=int, default=None,
                   help="concurrent points on the process path (default: CPU count)")
    w.add_argument("--address", default=None,
                   help="with --backend ray: a running Ray cluster to join")
    w.add_argument("--out", default=None, help="sweep folder (default runs/sweep-CONFIG_NAME)")
    w.add_argument("--overwrite", action="store_true", help="replace an existing sweep folder")
    w.add_argument("--devices", type=int, default=None, metavar="N",
                   help="spread the points over N devices: split over a mesh of them in "
                   "the vmapped program, or one device per worker process (default: "
                   "one device; the process path then runs N workers unless --workers)")
    w.add_argument("--gpus-per-point", type=float, default=None, metavar="G",
                   help="with --backend ray: the GPUs each point asks Ray for (0.5 shares "
                   "a GPU between two points; default 1 where the cluster has GPUs, else 0)")
    _add_gin(w)
    _add_compile_cache(w)
    w.set_defaults(func=_cmd_sweep)

    c = sub.add_parser("calibrate", help="conformal thresholds of a run's GMR expert from "
                       "fresh normal episodes, written to RUN/calibrated/ (docs/deploy.md)")
    c.add_argument("run", help="a run folder")
    c.add_argument("--false-alarm-rate", type=float, required=True, metavar="A",
                   help="target false-alarm rate in (0, 1), e.g. 0.01")
    c.add_argument("--per", default="episode", choices=["episode", "frame"],
                   help="the rate per execution (default) or per frame")
    c.add_argument("--episodes", type=int, default=None,
                   help="fresh normal calibration episodes (default ceil(1/A) - 1 per episode, "
                   "20 per frame)")
    c.add_argument("--check-episodes", type=int, default=None,
                   help="further fresh normal episodes to measure the achieved rate "
                   "(default as many; 0 skips)")
    c.add_argument("--seed", type=_seed, default=1, help="seed of the fresh episodes (default 1)")
    c.add_argument("--overwrite", action="store_true", help="replace RUN/calibrated/")
    _add_compile_cache(c)
    c.set_defaults(func=_cmd_calibrate)

    x = sub.add_parser("export", help="a run's fused detector (or its GMR expert) for a robot: "
                       "ROS 2 YAML, JSON, npz or an ONNX folder (docs/deploy.md)")
    x.add_argument("run", help="a run folder")
    x.add_argument("--format", required=True, choices=["ros2", "json", "npz", "onnx"])
    x.add_argument("--out", required=True, help="the file (ros2, json, npz) or folder (onnx)")
    x.add_argument("--detector", default="fused", choices=["fused", "gmr"],
                   help="the whole fused detector (default) or the per-skill GMR expert "
                   "(calibrated by `ivadjax calibrate` if RUN/calibrated/ exists)")
    x.add_argument("--coreset-ratio", type=float, default=None, metavar="R",
                   help="keep this fraction of the visual memory bank's images")
    x.add_argument("--overwrite", action="store_true", help="replace an existing export")
    _add_compile_cache(x)
    x.set_defaults(func=_cmd_export)

    i = sub.add_parser("inspect", help="list the topics of an MCAP file or rosbag2 folder "
                       "(schema, encoding, message count)")
    i.add_argument("path", help="an .mcap file or a rosbag2 folder with metadata.yaml")
    i.set_defaults(func=_cmd_inspect)

    b = sub.add_parser("bench", help="run a benchmark script from benchmarks/")
    b.add_argument("name")
    b.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        for flag in ("out", "path", "run", "root", "target"):
            if getattr(args, flag, None) == "":
                raise ValueError(f"{'--' if flag == 'out' else ''}{flag} must not be empty")
        _compile_cache(getattr(args, "compile_cache", None))
        return args.func(args)
    except (ValueError, OSError) as err:  # OSError: missing, existing or unreadable paths
        # gin appends "In call to configurable ..." lines to errors raised inside a
        # configured call: the first part is the message
        msg = "\n".join(line for line in str(err).splitlines()
                        if not line.lstrip().startswith("In call to configurable"))
        print(f"{_ERROR}{msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

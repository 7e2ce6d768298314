"""Sweeps: one experiment config over a grid of gin bindings.

A grid maps gin binding names to lists of values (``parse_grid``); its points are
every combination, or ``random`` of them drawn uniformly (``sweep_points``). Two
paths run the points:

- **vmapped**: when every grid parameter is a number the gate's compiled training
  reads (``VMAPPED``: ``train_gate.<name>`` for the names in
  ``ivadjax.moe.SWEEPABLE``, and ``train_gate.seed``, which picks the gate's key),
  the experiment is prepared once (splits, expert fits, scores;
  ``prepare_experiment``), every gate trains in one vmapped program
  (``ivadjax.moe.train_gate_sweep``, with the inputs ``fit_fusion`` gives), and
  each point is evaluated on validation and test with the causal filter.
- **process**: any other parameter changes shapes or data (split sizes, expert
  fits, the task, the experiment's seed); each point then runs what
  ``ivadjax train CONFIG --gin-param ... --out DIR/point_NNN`` runs, in a worker
  process (``concurrent.futures`` with the spawn context) or a Ray task.

With ``devices`` (``ivadjax sweep --devices N``) the points spread over N devices:
on the vmapped path the preparation runs over a mesh of them and the gates' points
are split across it in the one program (``ivadjax/_trainer.py``); on the local
process path every point runs in a fresh process that sees one of them, the points
balanced over the devices.

A patrol config (``train.experiment = 'patrol'``) takes the process path with a cache
shared by its points (``DIR/cache``: rendered patrols and backbone features) and the
patrol study's result columns (``ivadjax.pipeline._patrol.SWEEP_COLUMNS``).

Outputs (``write_results``): ``results.csv``, ``results.md``, ``plots/<param>.png``,
``sweep.json`` and one folder per point, ``point_NNN/``.
"""

from __future__ import annotations

import ast
import contextlib
import csv
import itertools
import math
import os
import re
import shutil
from typing import Callable, Mapping, NamedTuple, Optional, Sequence

import numpy as np

__all__ = ["VMAPPED", "GATE_SEED", "RESULT_COLUMNS", "SweepResult", "parse_grid",
           "sweep_points", "binding", "is_vmapped", "sweep_gates", "evaluate_gate",
           "run_sweep", "write_results"]

#: The sweep parameter that seeds the gate alone: point key
#: ``fold_in(split_key(key, "gate"), seed)`` (vmapped path only; ``train_gate`` has no
#: such argument, so ``ivadjax train`` cannot bind it).
GATE_SEED = "train_gate.seed"


def _vmapped_names() -> tuple:
    from ivadjax import moe

    return tuple(f"train_gate.{n}" for n in moe.SWEEPABLE if n != "key") + (GATE_SEED,)


#: Grid parameters that train in one vmapped program.
VMAPPED = _vmapped_names()

#: Columns of the results table after the point's parameters (test split, causal filter).
RESULT_COLUMNS = ("gate_f1", "gate_f1_at_50", "gate_event_delay", "gate_early_false_alarms",
                  "wta_f1", "wta_f1_at_50", "wta_event_delay", "wta_early_false_alarms",
                  "validation_criterion")

_NAME = re.compile(r"^([A-Za-z_][\w.]*/)*[A-Za-z_]\w*(\.[A-Za-z_]\w*)+$")


class SweepResult(NamedTuple):
    """What a sweep did.

    Attributes:
        out_dir: the sweep folder.
        path: ``"vmapped"`` or ``"process"``.
        points: the points, ``{param: value}`` each, in ``point_NNN`` order.
        rows: per point, its parameters, ``point`` and the result ``columns``
            (``error`` set where a point failed).
        columns: the result columns: ``RESULT_COLUMNS`` (the gate's), or those of the
            experiment kind (a patrol config: ``ivadjax.pipeline._patrol.SWEEP_COLUMNS``).
    """

    out_dir: str
    path: str
    points: list
    rows: list
    columns: tuple = RESULT_COLUMNS


def parse_grid(specs: Sequence[str]) -> dict:
    """``{param: [values]}`` from ``'param=[v1, v2, ...]'`` strings.

    Values are Python literals (``ast.literal_eval`` of the bracketed list).

    Raises:
        ValueError: naming the parameter (or the spec) of a malformed entry.
    """
    grid: dict = {}
    for spec in specs:
        name, eq, text = str(spec).partition("=")
        name = name.strip()
        if not eq or not name:
            raise ValueError(f"--grid {spec!r} must read PARAM=[v1, v2, ...], e.g. "
                             "'train_gate.learning_rate=[0.01, 0.03]'")
        if not _NAME.match(name):
            raise ValueError(f"--grid parameter {name!r} is not a gin binding name "
                             "(configurable.parameter, e.g. train_gate.learning_rate)")
        if name in grid:
            raise ValueError(f"--grid parameter {name!r} is given twice")
        text = text.strip()
        if not (text.startswith("[") and text.endswith("]")):
            raise ValueError(f"--grid {name}: values must be a bracketed list such as "
                             f"[0.01, 0.03], got {text!r}")
        try:
            values = ast.literal_eval(text)
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            raise ValueError(f"--grid {name}: {text!r} is not a list of Python literals") \
                from None
        if not values:
            raise ValueError(f"--grid {name}: the list of values is empty")
        seen = [repr(v) for v in values]
        dup = sorted({s for s in seen if seen.count(s) > 1})
        if dup:
            raise ValueError(f"--grid {name}: lists the value(s) {', '.join(dup)} twice")
        grid[name] = list(values)
    if not grid:
        raise ValueError("a sweep needs at least one --grid PARAM=[v1, v2, ...]")
    return grid


def sweep_points(grid: Mapping[str, Sequence], *, random: Optional[int] = None,
                 seed: int = 0) -> list:
    """The points of ``grid``: every combination, or ``random`` distinct ones.

    Args:
        grid: ``{param: [values]}``.
        random: draw this many distinct points, each parameter's value uniformly from
            its list (``None``: the full grid, in ``itertools.product`` order).
        seed: seed of the draws.

    Returns:
        A list of ``{param: value}``.
    """
    names = list(grid)
    if random is None:
        return [dict(zip(names, vals)) for vals in itertools.product(*grid.values())]
    if isinstance(random, bool) or not isinstance(random, int) or random < 1:
        raise ValueError(f"--random must be a positive integer, got {random!r}")
    size = math.prod(len(v) for v in grid.values())
    if random > size:
        raise ValueError(f"--random {random} asks for more points than the grid has ({size})")
    rng = np.random.default_rng(seed)
    picked, out = set(), []
    while len(out) < random:
        idx = tuple(int(rng.integers(len(grid[n]))) for n in names)
        if idx not in picked:
            picked.add(idx)
            out.append({n: grid[n][i] for n, i in zip(names, idx)})
    return out


def binding(param: str, value) -> str:
    """The gin binding line ``param = value``."""
    return f"{param} = {value!r}"


def is_vmapped(grid: Mapping) -> bool:
    """Whether every grid parameter trains in the gate's vmapped program."""
    return all(p in VMAPPED for p in grid)


def _gate_defaults() -> dict:
    """``train_gate``'s defaults of the swept values (what ``_point_values`` checks)."""
    import inspect

    from ivadjax import moe

    params = inspect.signature(moe.train_gate).parameters
    return {n: params[n].default for n in moe.SWEEPABLE if n != "key"}


def _check_vmapped_values(grid: Mapping) -> None:
    from ivadjax.moe._gate import _point_values

    for param, values in grid.items():
        name = param.split(".", 1)[1]
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"--grid {param}: values must be numbers, got {v!r}")
            if param == GATE_SEED:
                if not isinstance(v, int) or v < 0:
                    raise ValueError(f"--grid {param}: seeds must be integers >= 0, got {v!r}")
                continue
            kw = {**_gate_defaults(), name: v}
            try:
                _point_values(**kw)
            except ValueError as err:
                raise ValueError(f"--grid {param}: {err}") from None


def _parse(files, bindings) -> None:
    """``_config.parse``, quiet (gin logs every include search path it tries), with
    its error in one line."""
    import logging

    from ivadjax import _config

    logging.disable(logging.ERROR)
    try:
        _config.parse(list(files), list(bindings))
    except ValueError as err:
        raise ValueError(str(err).splitlines()[0].strip()) from None
    finally:
        logging.disable(logging.NOTSET)


def _check_bindings(files, bindings, grid, points) -> None:
    """Parses the config alone, with each grid value alone (an error names its
    parameter), then with each point's bindings: unknown names fail before any work."""
    _parse(files, bindings)
    for param, values in grid.items():
        if param == GATE_SEED:
            continue
        for v in values:
            try:
                _parse(files, [*bindings, binding(param, v)])
            except ValueError as err:
                raise ValueError(f"--grid {param}: {err}") from None
            _check_not_shadowed(param, v)
    if len(grid) > 1:
        for pt in points:
            _parse(files, [*bindings, *(binding(p, v) for p, v in pt.items()
                                        if p != GATE_SEED)])


def _check_not_shadowed(param: str, value) -> None:
    """An unscoped binding that a binding in the task's scope overrides (the
    experiment runs inside that scope) would sweep nothing: refuse it."""
    from ivadjax import _config

    if "/" in param:
        return
    configurable, name = param.rsplit(".", 1)
    bound = _config.bound_arguments(configurable)
    if name in bound and repr(bound[name]) != repr(value):
        task = _config.bound_task()
        raise ValueError(f"--grid {param}: the config binds {task}/{param} = {bound[name]!r}, "
                         f"which wins inside the task's scope; sweep '{task}/{param}' instead")


def _gate_point(pt: Mapping, gate_key) -> dict:
    import jax

    out = {p.split(".", 1)[1]: float(v) for p, v in pt.items() if p != GATE_SEED}
    if GATE_SEED in pt:
        out["key"] = jax.random.fold_in(gate_key, int(pt[GATE_SEED]))
    return out


def sweep_gates(prepared, points: Sequence[Mapping], *, gate_params: Mapping,
                progress: Optional[str] = None) -> list:
    """Trains the gate of every point in one vmapped program.

    Args:
        prepared: ``prepare_experiment``'s result.
        points: ``{param: value}`` over :data:`VMAPPED` parameters.
        gate_params: the other ``train_gate`` arguments (a point's value wins).
        progress: label of a progress bar over epochs.

    Returns:
        ``[(gate, history)]`` per point; point ``i`` equals ``fit_fusion`` with the
        experiment's gate key (``fold_in`` of it by the point's ``train_gate.seed``)
        and ``{**gate_params, **point}``.
    """
    import functools

    from ivadjax import moe
    from ivadjax.pipeline._fuse import fit_fusion
    from ivadjax.pipeline._splits import split_key

    bad = sorted({p for pt in points for p in pt} - set(VMAPPED))
    if bad:
        raise ValueError(f"points set {bad}, which do not sweep in one vmapped program; "
                         f"those that do: {list(VMAPPED)}")
    from ivadjax.pipeline._experiment import with_mesh

    gate_key = split_key(prepared.key, "gate")
    pts = [_gate_point(pt, gate_key) for pt in points]
    shared = {k: v for k, v in dict(gate_params).items() if k not in ("key", "progress")}
    shared = with_mesh(shared, prepared.context.mesh)  # the points split over its devices
    train = functools.partial(moe.train_gate_sweep, points=pts, progress=progress)
    return fit_fusion(prepared.scores["gate_train"], prepared.splits["gate_train"],
                      key=gate_key, train_gate=train, **shared)


def _summary(res: Mapping) -> dict:
    keys = ("f1", "f1_at_50", "event_delay", "early_false_alarms", "precision", "recall")
    return {k: res.get(k) for k in keys}


def evaluate_gate(prepared, gate) -> dict:
    """One gate on the validation and test splits (causal filter), with
    winner-takes-all beside it on test.

    Returns:
        ``{"validation": {...}, "validation_criterion": mean of F1 and F1@50,
        "test": {"gate": {...}, "wta": {...}}}``.
    """
    from ivadjax.pipeline import _evaluate as E
    from ivadjax.pipeline._experiment import _criterion
    from ivadjax.pipeline._fuse import fuse

    w = prepared.window
    val_ep, test_ep = prepared.splits["validation"], prepared.splits["test"]
    val = E.evaluate({"gate": fuse(prepared.scores["validation"], val_ep, gate)["preds"]["gate"]},
                     val_ep, window=w, offline_column=False)["gate"]
    preds = fuse(prepared.scores["test"], test_ep, gate)["preds"]
    test = E.evaluate({"gate": preds["gate"], "wta": preds["wta"]}, test_ep, window=w,
                      offline_column=False)
    return {"validation": _summary(val), "validation_criterion": _criterion(val),
            "test": {m: _summary(test[m]) for m in ("gate", "wta")}}


def _row(i: int, pt: Mapping, res: Optional[Mapping], error: Optional[str] = None,
         columns: Sequence[str] = RESULT_COLUMNS) -> dict:
    row = {"point": f"point_{i:03d}", **pt}
    for col in columns:
        row[col] = None
    if res is not None and "row" in res:  # an experiment kind with columns of its own
        row.update({c: res["row"].get(c) for c in columns})
    elif res is not None:
        for m in ("gate", "wta"):
            for k in ("f1", "f1_at_50", "event_delay", "early_false_alarms"):
                row[f"{m}_{k}"] = res["test"][m][k]
        row["validation_criterion"] = res["validation_criterion"]
    row["error"] = error
    return row


def _run_vmapped(files, bindings, points, out_dir, log, devices=None) -> list:
    from tqdm.auto import tqdm

    from ivadjax import _config
    from ivadjax.pipeline._runs import write_json
    from ivadjax.pipeline._serialize import save_tree

    _parse(files, bindings)
    with open(os.path.join(out_dir, "config.gin"), "w") as f:
        f.write(_config.config_text())
    prepared, gate_params = _config.prepare_experiment(log=log, devices=devices)
    log(f"training {len(points)} gates in one vmapped program")
    trained = sweep_gates(prepared, points, gate_params=gate_params, progress="gates")
    rows = []
    for i, (pt, (gate, hist)) in enumerate(tqdm(list(zip(points, trained)), desc="points",
                                                 unit="point")):
        res = evaluate_gate(prepared, gate)
        folder = os.path.join(out_dir, f"point_{i:03d}")
        os.makedirs(folder, exist_ok=True)
        save_tree(os.path.join(folder, "gate.npz"), gate)
        write_json(os.path.join(folder, "metrics.json"),
                   {"params": pt, **res, "train_history": {
                       "best_epoch": hist["best_epoch"], "epochs": len(hist["val_loss"])}})
        rows.append(_row(i, pt, res))
    return rows


def _experiment_kind() -> str:
    """``train.experiment`` of the parsed config (``'moe'``, ``'patrol'``...)."""
    from ivadjax import _config

    return _config._train_settings()


def _train_point(files: Sequence[str], bindings: Sequence[str], out_dir: str,
                 cache_dir: Optional[str] = None) -> dict:
    """One process-path point: ``ivadjax train`` semantics into ``out_dir``.

    ``cache_dir`` (patrol configs): where the points share their rendered patrols and
    backbone features (``run_patrol_study(cache_dir=...)``), unless the config binds
    ``run_patrol_study.cache_dir`` itself.

    Returns ``{"result": {...}}`` or ``{"error": "one line"}`` (never raises, so that a
    failing point does not stop the others).
    """
    try:
        import gin

        from ivadjax import _config

        _parse(files, bindings)
        lines: list = []
        kind = _experiment_kind()
        extra = {}
        if kind == "patrol" and cache_dir is not None:
            try:
                gin.query_parameter("run_patrol_study.cache_dir")
            except ValueError:  # not bound: the sweep's cache
                extra["cache_dir"] = cache_dir
        metrics = _config.experiment(out_dir, log=lines.append, **extra)
        with open(os.path.join(out_dir, "operative_config.gin"), "w") as f:
            f.write(_config.operative_config())
        with open(os.path.join(out_dir, "log.txt"), "w") as f:
            f.write("\n".join(str(x) for x in lines) + "\n")
        if kind == "patrol":
            from ivadjax.pipeline._patrol import sweep_row

            return {"result": {"row": sweep_row(metrics)}}
        sel = metrics.get("gate", {}).get("selection", {})
        crit = [c["criterion"] for c in sel.get("candidates", [])
                if c.get("params") == sel.get("chosen")]
        return {"result": {"test": {m: _summary(metrics[m]) for m in ("gate", "wta")},
                           "validation_criterion": crit[0] if crit else None}}
    except Exception as err:  # noqa: BLE001 - reported per point, in one line
        return {"error": f"{type(err).__name__}: {err}".splitlines()[0]}


def _worker_result(fut) -> dict:
    try:
        return fut.result()
    except Exception as err:  # noqa: BLE001 - a worker that died
        return {"error": f"worker failed: {type(err).__name__}: {err}"}


def _local_pool(tasks, workers, devices=None, fn=None):
    """Yields ``(task index, result)`` as the points finish, ``workers`` at a time.

    With ``devices`` (``_probe_devices``), every point runs in a fresh process that
    sees one device (``_pinned``), on the device with the fewest points running.
    """
    import concurrent.futures as cf
    import multiprocessing as mp

    fn = fn or _train_point
    ctx = mp.get_context("spawn")
    if devices is None:
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {pool.submit(fn, *t): i for i, t in enumerate(tasks)}
            for fut in cf.as_completed(futures):
                yield futures[fut], _worker_result(fut)
        return
    platform, ids = devices
    share = -(-workers // len(ids))  # the most points a device runs at once
    load = [0] * len(ids)
    waiting, running = list(enumerate(tasks)), {}
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                max_tasks_per_child=1) as pool:
        while waiting or running:
            while waiting and len(running) < workers:
                i, t = waiting.pop(0)
                slot = load.index(min(load))
                load[slot] += 1
                running[pool.submit(_pinned, fn, t, platform, slot, ids[slot], share)] = (i, slot)
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                i, slot = running.pop(fut)
                load[slot] -= 1
                yield i, _worker_result(fut)


def _pinned(fn, task, platform: str, slot: int, device_id: str, share: int) -> dict:
    """``fn(*task)`` in this (fresh) worker process on one device: a GPU by hiding the
    others before JAX starts (and a share of its memory when ``share`` points run on
    it at once); a CPU host device (``--xla_force_host_platform_device_count``) by
    making it JAX's default device."""
    if platform == "gpu":
        os.environ["CUDA_VISIBLE_DEVICES"] = device_id
        if share > 1:
            os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / share:.2f}")
    import jax

    dev = jax.devices()[slot if platform != "gpu" else 0]
    with jax.default_device(dev):
        out = dict(fn(*task))
    out["device"] = f"{platform}:{device_id}"
    return out


def _probe_devices(devices: int) -> tuple:
    """``(platform, [device id] * devices)`` of the devices a worker process would see,
    asked of a short-lived process (so that this one never takes GPU memory)."""
    import subprocess
    import sys

    code = "import jax; print(jax.default_backend(), jax.device_count())"
    env = {**os.environ, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=600)
    words = r.stdout.split()
    if r.returncode or len(words) < 2:
        raise ValueError(f"--devices: could not ask JAX for its devices "
                         f"({(r.stderr.strip().splitlines() or ['no output'])[-1]})")
    platform, count = words[-2], int(words[-1])
    if devices > count:
        raise ValueError(f"--devices is {devices}, but JAX sees {count} {platform} device(s)")
    ids = [str(i) for i in range(count)]
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if platform == "gpu" and visible:
        ids = [v.strip() for v in visible.split(",") if v.strip()]
    return platform, ids[:devices]


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray: pip install 'ivadjax[ray]'") from None
    return ray


def _check_gpus_per_point(gpus) -> None:
    if gpus is None:
        return
    if (isinstance(gpus, bool) or not isinstance(gpus, (int, float)) or not math.isfinite(gpus)
            or gpus < 0 or (gpus > 1 and gpus != int(gpus))):
        raise ValueError(f"--gpus-per-point must be 0, a fraction of one GPU (0 < G <= 1) "
                         f"or a whole number of GPUs, got {gpus!r}")


@contextlib.contextmanager
def _ray_cluster(workers: int, address: Optional[str], gpus_per_point: Optional[float]):
    """Connects to (or starts) the Ray cluster for the sweep and yields the GPUs each
    point asks for: ``gpus_per_point``, or by default one where the cluster has GPUs
    and none where it has not. Stops a cluster it started."""
    ray = _import_ray()
    started = not ray.is_initialized()
    # JAX's compilation-cache settings (``--compile-cache`` sets them in the environment)
    # reach the workers of every node
    env = {k: v for k, v in os.environ.items()
           if k == "JAX_COMPILATION_CACHE_DIR" or k.startswith("JAX_PERSISTENT_CACHE_")}
    kw = {"runtime_env": {"env_vars": env}} if env else {}
    if started:
        if address:
            ray.init(address=address, log_to_driver=False, **kw)
        else:  # a local cluster of ``workers`` CPUs (and the GPUs Ray finds)
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, **kw)
    try:
        per_node = [float(n.get("Resources", {}).get("GPU", 0.0)) for n in ray.nodes()
                    if n.get("Alive", True)]
        most = max(per_node, default=0.0)
        gpus = (min(1.0, most) if gpus_per_point is None else float(gpus_per_point))
        if gpus > most:
            raise ValueError(f"--gpus-per-point is {gpus:g}, but no node of the Ray cluster "
                             f"has that many GPUs (the most on one node: {most:g})")
        yield gpus
    finally:
        if started:
            ray.shutdown()


def _ray_point(files, bindings, out_dir, cache_dir, gpus: float) -> dict:
    """A Ray task: :func:`_train_point` on the GPUs Ray gave it (Ray sets
    ``CUDA_VISIBLE_DEVICES``; a fraction of a GPU also takes that fraction of its
    memory, ``XLA_PYTHON_CLIENT_MEM_FRACTION`` unless set), with a ``device`` entry
    naming the node, JAX's platform and the Ray GPU ids."""
    import ray

    if 0 < gpus < 1:
        os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 * gpus:.2f}")
    out = dict(_train_point(files, bindings, out_dir, cache_dir))
    import jax

    ids = [str(i) for i in ray.get_gpu_ids()]
    out["device"] = (f"{ray.util.get_node_ip_address()} {jax.default_backend()}"
                     + (f" (Ray GPU {','.join(ids)})" if ids else ""))
    return out


def _ray_pool(tasks, gpus: float):
    ray = _import_ray()
    remote = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=0)(_ray_point)
    refs = {remote.remote(*t, gpus): i for i, t in enumerate(tasks)}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            try:
                yield refs[ref], ray.get(ref)
            except Exception as err:  # noqa: BLE001 - a task that died
                yield refs[ref], {"error": f"ray task failed: {type(err).__name__}"}


def _run_processes(files, bindings, points, out_dir, backend, workers, log,
                   cache_dir=None, columns=RESULT_COLUMNS, devices=None, gpus=0.0) -> list:
    from tqdm.auto import tqdm

    tasks = [(list(files), [*bindings, *(binding(p, v) for p, v in pt.items())],
              os.path.join(out_dir, f"point_{i:03d}"), cache_dir)
             for i, pt in enumerate(points)]
    log(f"running {len(points)} points as separate processes ({backend}, {workers} workers)")
    if devices is not None:  # (platform, ids) from _probe_devices
        log(f"the points spread over {len(devices[1])} {devices[0]} devices")
    if backend == "ray":
        log(f"each point asks Ray for 1 CPU and {gpus:g} GPU")
    pool = (_local_pool(tasks, workers, devices) if backend == "local"
            else _ray_pool(tasks, gpus))
    rows = [None] * len(points)
    with tqdm(total=len(points), desc="points", unit="point") as bar:
        for i, out in pool:
            rows[i] = _row(i, points[i], out.get("result"), out.get("error"), columns)
            if "device" in columns:
                rows[i]["device"] = out.get("device")
            if out.get("error"):
                log(f"point_{i:03d} failed: {out['error']}")
            bar.update(1)
    return rows


def _check_out(out_dir: str, overwrite: bool) -> str:
    from ivadjax.pipeline._runs import check_out_dir

    return check_out_dir(out_dir, overwrite, name="--out")


def _prepare_out(out_dir: str, overwrite: bool) -> str:
    out_dir = _check_out(out_dir, overwrite)
    if os.path.isdir(out_dir) and os.listdir(out_dir):
        shutil.rmtree(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    return out_dir


def run_sweep(files: Sequence[str], grid: Mapping[str, Sequence], out_dir: str, *,
              bindings: Sequence[str] = (), random: Optional[int] = None, seed: int = 0,
              backend: str = "local", workers: Optional[int] = None,
              address: Optional[str] = None, overwrite: bool = False,
              devices: Optional[int] = None, gpus_per_point: Optional[float] = None,
              log: Callable = print) -> SweepResult:
    """Runs the config ``files`` (then ``bindings``) at every point of ``grid``.

    Every point's bindings are parsed before anything runs, so an unknown binding
    fails at once. Grids of :data:`VMAPPED` parameters only take the vmapped path
    (``backend`` and ``workers`` unused, ``address`` and ``gpus_per_point``
    refused); any other grid runs one process per point.

    Args:
        files: gin files (the experiment config first).
        grid: ``{gin binding name: [values]}`` (``parse_grid``).
        out_dir: the sweep folder (must not exist or be empty unless ``overwrite``).
        bindings: further gin bindings, the same for every point.
        random, seed: draw ``random`` points of the grid (``sweep_points``).
        backend: ``"local"`` (worker processes) or ``"ray"``.
        workers: concurrent points on the process path (default: the CPU count).
        address: with ``backend="ray"``, a running cluster to join (default: start
            a local one).
        overwrite: replace an existing sweep folder.
        devices: spread the points over this many devices (``None``: one). The
            vmapped path splits its points over a mesh of them (its preparation runs
            over the mesh too: ``run_experiment``'s ``devices``); the local process
            path runs every point on one of them (a ``device`` column says which).
            Not with ``backend="ray"``, whose cluster places its tasks itself.
        gpus_per_point: with ``backend="ray"``, the GPUs each point's task asks Ray
            for (a fraction shares a GPU; default: 1 where a node of the cluster has
            a GPU, else 0). The results table gets a ``device`` column.
        log: where progress lines go.

    Returns:
        A :class:`SweepResult`; the table and plots are in ``out_dir``.
    """
    from ivadjax import _config

    _config.check_config_files(files)
    files = [os.path.abspath(f) for f in files]
    if backend not in ("local", "ray"):
        raise ValueError(f"--backend must be 'local' or 'ray', got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError("--address needs --backend ray")
    if gpus_per_point is not None and backend != "ray":
        raise ValueError("--gpus-per-point needs --backend ray (with --backend local, "
                         "--devices N pins each point to one device)")
    _check_gpus_per_point(gpus_per_point)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise ValueError(f"--workers must be a positive integer, got {workers!r}")
    if devices is not None and (isinstance(devices, bool) or not isinstance(devices, int)
                                or devices < 1):
        raise ValueError(f"--devices must be a positive integer, got {devices!r}")
    points = sweep_points(grid, random=random, seed=seed)
    vmapped = is_vmapped(grid)
    _check_vmapped_values({p: v for p, v in grid.items() if p in VMAPPED})
    if not vmapped and GATE_SEED in grid:
        raise ValueError(f"--grid {GATE_SEED} sweeps on the vmapped path only (with other "
                         f"gate parameters: {', '.join(VMAPPED[:-1])}); "
                         "use run_experiment.seed beside parameters that change the data")
    _check_bindings(files, bindings, grid, points)
    patrol = _experiment_kind() == "patrol"
    if patrol and vmapped:
        raise ValueError(f"--grid {next(iter(grid))}: the config runs the patrol study "
                         "(train.experiment = 'patrol'), which trains no gate; sweep "
                         "run_patrol_study.* parameters (docs/patrol.md)")
    if vmapped and (address is not None or gpus_per_point is not None):
        raise ValueError("--address and --gpus-per-point place process points on a Ray "
                         "cluster; this grid trains every gate in one vmapped program here "
                         f"({', '.join(grid)})")
    if backend == "ray" and not vmapped:
        if devices is not None:
            raise ValueError("--devices spreads the points over this machine's devices "
                             "(--backend local); a Ray cluster places its tasks itself")
        _import_ray()
    probed = None  # checked before the sweep folder is made
    if devices is not None and vmapped:
        from ivadjax._mesh import make_mesh

        make_mesh(devices)
    elif devices is not None:
        probed = _probe_devices(devices)
    _check_out(out_dir, overwrite)
    workers = min(len(points), workers or devices or os.cpu_count() or 1)
    ray_path = backend == "ray" and not vmapped
    with (_ray_cluster(workers, address, gpus_per_point) if ray_path
          else contextlib.nullcontext(0.0)) as gpus:  # the cluster is checked first
        out_dir = _prepare_out(out_dir, overwrite)
        columns = RESULT_COLUMNS
        if vmapped:
            rows = _run_vmapped(files, bindings, points, out_dir, log, devices)
        else:
            cache_dir = None
            if patrol:  # the points share rendered patrols and backbone features
                from ivadjax.pipeline._patrol import SWEEP_COLUMNS

                cache_dir, columns = os.path.join(out_dir, "cache"), SWEEP_COLUMNS
            if devices is not None or ray_path:
                columns = (*columns, "device")
            rows = _run_processes(files, bindings, points, out_dir, backend, workers, log,
                                  cache_dir=cache_dir, columns=columns, devices=probed,
                                  gpus=gpus)
    result = SweepResult(out_dir=out_dir, path="vmapped" if vmapped else "process",
                         points=points, rows=rows, columns=columns)
    write_results(out_dir, grid, result, files=files, bindings=bindings, devices=devices)
    return result


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.4g}"
    return str(v)


def write_results(out_dir: str, grid: Mapping, result: SweepResult, *,
                  files: Sequence[str] = (), bindings: Sequence[str] = (),
                  devices: Optional[int] = None) -> None:
    """``results.csv``, ``results.md``, ``plots/<param>.png`` and ``sweep.json``."""
    from ivadjax.pipeline._runs import write_json

    params = list(grid)
    cols = ["point", *params, *result.columns, "error"]
    with open(os.path.join(out_dir, "results.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in result.rows:
            w.writerow(["" if r[c] is None else r[c] for c in cols])
    md = ["| " + " | ".join(cols[:-1]) + " |", "|" + "---|" * (len(cols) - 1)]
    for r in result.rows:
        md.append("| " + " | ".join(_fmt(r[c]) for c in cols[:-1]) + " |")
    failed = [r for r in result.rows if r["error"]]
    text = "\n".join(md) + "\n"
    if failed:
        text += "\nFailed points:\n\n" + "".join(f"- {r['point']}: {r['error']}\n"
                                                  for r in failed)
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write(text)
    os.makedirs(os.path.join(out_dir, "plots"), exist_ok=True)
    series = ylabel = None
    if tuple(c for c in result.columns if c != "device") != tuple(RESULT_COLUMNS):  # patrol's
        from ivadjax.pipeline._patrol import SWEEP_PLOT

        series, ylabel = SWEEP_PLOT, "test metric (setting selected on validation)"
    for p in params:
        _plot_param(os.path.join(out_dir, "plots", f"{p.replace('/', '_')}.png"), p,
                    result.rows, series=series, ylabel=ylabel)
    write_json(os.path.join(out_dir, "sweep.json"),
               {"path": result.path, "grid": {k: list(v) for k, v in grid.items()},
                "columns": list(result.columns),
                "points": result.points, "files": [os.path.basename(f) for f in files],
                "bindings": list(bindings), "devices": devices})


def _plot_param(path: str, param: str, rows: Sequence[Mapping], *, series=None,
                ylabel: Optional[str] = None) -> None:
    """Test F1 and F1@50 of the gate (and winner-takes-all's F1) against ``param``,
    or the ``series`` given (``(column, legend, style)`` each); a marker per point, a
    line through the mean per value."""
    from ivadjax.pipeline._report import _figure

    values = list(dict.fromkeys(repr(r[param]) for r in rows))
    numeric = all(isinstance(r[param], (int, float)) and not isinstance(r[param], bool)
                  for r in rows)
    if numeric:
        xs = sorted({float(r[param]) for r in rows})
        pos = {x: x for x in xs}
        key = lambda r: float(r[param])  # noqa: E731
    else:
        xs = values
        pos = {v: i for i, v in enumerate(values)}
        key = lambda r: repr(r[param])  # noqa: E731
    fig = _figure((5.5, 4.0))
    ax = fig.subplots()
    series = series or (("gate_f1", "gate F1", "-o"), ("gate_f1_at_50", "gate F1@50", "-s"),
                        ("wta_f1", "wta F1", "--^"))
    for col, label, style in series:
        pts = [(pos[key(r)], r[col]) for r in rows if r[col] is not None]
        if not pts:
            continue
        px, py = zip(*pts)
        ax.scatter(px, py, s=12, alpha=0.5)
        means = [(pos[x], np.mean([y for a, y in pts if a == pos[x]]))
                 for x in xs if any(a == pos[x] for a, _ in pts)]
        ax.plot(*zip(*means), style, ms=4, label=label)
    if numeric and xs[0] > 0 and xs[-1] / xs[0] >= 20:
        ax.set_xscale("log")
    if not numeric:
        ax.set_xticks(range(len(values)), values, rotation=20, fontsize=8)
    ax.set_xlabel(param)
    ax.set_ylabel(ylabel or "test metric (causal filter)")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=100)

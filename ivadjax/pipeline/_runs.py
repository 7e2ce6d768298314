"""Run folders: everything fitted in an experiment, saved so that it loads back.

A run folder holds::

    run.json               manifest: format version, task, expert order, gate inputs,
                           GMR features, backbone, filter window, results summary
    models/EXPERT.npz      each fitted expert with its learned calibration written
                           back (``ivadjax/pipeline/_serialize.py``)
    models/handset/EXPERT.npz  the same experts with the paper's hand-set thresholds
    models/gate.npz        the learned gate (the calibration the experts took is no
                           longer applied in it)
    expert_outputs/S.npz   every expert's per-frame outputs on split S, with labels
    metrics.json, table.md, plots/, operative_config.gin, log.txt (written by the
                           experiment and the command line)

:func:`load_run` rebuilds the fitted parts; :func:`score_run` scores new episodes
with them exactly as the experiment scored its test split. A run folder is written
under a temporary name and renamed when complete; an existing folder is never
replaced unless ``overwrite=True``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from typing import Any, Mapping, NamedTuple, Optional

import numpy as np

from ivadjax.pipeline._serialize import atomic_write_bytes, load_tree, save_tree

__all__ = ["Run", "save_run", "load_run", "score_run", "RUN_FORMAT", "run_dir_taken",
           "check_out_dir", "staged_run_dir", "finish_run_dir", "save_expert_outputs", "load_expert_outputs", "write_results"]

RUN_FORMAT = 1


class Run(NamedTuple):
    """A loaded run.

    Attributes:
        path: the run folder.
        manifest: the contents of ``run.json``.
        experts: ``{name: fitted model}`` in registry order, calibrated.
        gate: the learned ``ivadjax.moe.Gate`` (or ``None``).
        context: the ``Context`` the experts were fitted with (backbone rebuilt).
        handset: ``{name: model}`` with the hand-set thresholds (or ``None``).
    """

    path: str
    manifest: Mapping[str, Any]
    experts: Mapping[str, Any]
    gate: Any
    context: Any
    handset: Optional[Mapping[str, Any]] = None


def _json_safe(obj):
    import math

    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    return obj


def write_json(path: str, obj) -> None:
    """Writes ``obj`` as JSON (NaN/inf as null), atomically."""
    atomic_write_bytes(path, json.dumps(_json_safe(obj), indent=2).encode())


def run_dir_taken(out_dir: str) -> bool:
    """Whether ``out_dir`` exists and is not empty: writing a run there would replace
    what it holds (``NotADirectoryError`` if it is a file)."""
    return os.path.exists(out_dir) and bool(os.listdir(out_dir))


def check_out_dir(out_dir: str, overwrite: bool, *, name: str = "out_dir") -> str:
    """Returns ``os.path.abspath(out_dir)``; raises if writing there would lose something.

    The one check of every output folder (runs, sweeps, evaluations): ``out_dir`` must not
    be a file, and an existing folder must be empty unless ``overwrite``.

    Raises:
        ValueError: naming ``name`` (e.g. ``--out``) and the folder.
    """
    if not isinstance(out_dir, (str, os.PathLike)) or not os.fspath(out_dir):
        raise ValueError(f"{name} must be a folder path, got {out_dir!r}")
    out_dir = os.path.abspath(out_dir)
    if os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        raise ValueError(f"{name} {out_dir!r} is a file, not a folder")
    if run_dir_taken(out_dir) and not overwrite:
        raise ValueError(f"{name} {out_dir!r} exists and is not empty; choose another folder "
                         "or pass overwrite (--overwrite) to replace it")
    return out_dir


@contextlib.contextmanager
def staged_run_dir(out_dir: str, *, overwrite: bool = False):
    """A fresh temporary folder beside ``out_dir`` (on its disk, so that the final move
    is a rename), for the block to write a run into and to move with
    :func:`finish_run_dir` at its end.

    When the block raises (an interrupt included) the folder is removed and the error
    raised again: a run that stops leaves neither a half-written run nor its
    temporary folder. After :func:`finish_run_dir` there is nothing to remove.

    Raises:
        ValueError: before the block runs, when ``out_dir`` is a file, or exists and
            is not empty and ``overwrite`` is False (:func:`check_out_dir`).
    """
    out_dir = check_out_dir(out_dir, overwrite)
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix=f".{os.path.basename(out_dir)}.tmp-")
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def finish_run_dir(tmp: str, out_dir: str) -> str:
    """Moves a completed temporary run folder to ``out_dir`` (replacing an old one).

    An old run is moved aside first and removed once the new one is in place; if the
    move of the new one fails or is interrupted, the old one is put back, so
    ``out_dir`` holds either the old run or the new one.
    """
    out_dir = os.path.abspath(out_dir)
    if not os.path.exists(out_dir):
        os.rename(tmp, out_dir)
        return out_dir
    old = tempfile.mkdtemp(dir=os.path.dirname(out_dir), prefix=".old-")
    aside = os.path.join(old, "run")
    try:
        os.rename(out_dir, aside)
        os.rename(tmp, out_dir)
    except BaseException:
        if os.path.exists(aside) and not os.path.exists(out_dir):
            os.rename(aside, out_dir)
        shutil.rmtree(old, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return out_dir


def write_results(run_dir: str, task: str, metrics: Mapping[str, Any],
                  methods) -> str:
    """Writes ``metrics.json`` and ``table.md`` (the given methods' rows) into a run
    folder; returns the table."""
    from ivadjax.pipeline._report import table_markdown

    table = table_markdown({task: {m: metrics[m] for m in methods}})
    write_json(os.path.join(run_dir, "metrics.json"), metrics)
    atomic_write_bytes(os.path.join(run_dir, "table.md"), table.encode())
    return table


def save_run(run_dir: str, *, task: str, experts: Mapping[str, Any], gate, context,
             backbone: Optional[Mapping[str, Any]], window: int, gate_inputs,
             handset: Optional[Mapping[str, Any]] = None,
             extra: Optional[Mapping[str, Any]] = None) -> None:
    """Writes the fitted parts and the manifest into ``run_dir`` (an existing folder).

    Args:
        run_dir: the folder (from :func:`staged_run_dir`).
        task: the task's name.
        experts: ``{name: fitted model}`` in registry order (calibrated).
        gate: the learned gate (or ``None``).
        handset: the experts with hand-set thresholds, if they differ.
        context: the experts' ``Context`` (its features are saved; the backbone is
            saved by name in ``backbone``).
        backbone: ``{"name", "weights", "input_size"}`` or ``None``.
        window: the majority-filter window of the decisions.
        gate_inputs: names of the gate's inputs, in order.
        extra: more manifest entries (results summary, selected hyperparameters).
    """
    from ivadjax import __version__

    os.makedirs(os.path.join(run_dir, "models"), exist_ok=True)
    for name, model in experts.items():
        save_tree(os.path.join(run_dir, "models", f"{name}.npz"), model)
    if gate is not None:
        save_tree(os.path.join(run_dir, "models", "gate.npz"), gate)
    for name, model in (handset or {}).items():
        save_tree(os.path.join(run_dir, "models", "handset", f"{name}.npz"), model)
    manifest = {
        "format": RUN_FORMAT, "ivadjax_version": __version__, "task": task,
        "experts": list(experts), "gate_inputs": list(gate_inputs),
        "features": {"inputs": list(context.features["inputs"]),
                     "modalities": {k: list(v) for k, v in context.features["modalities"].items()}},
        "backbone": dict(backbone) if backbone else None, "window": int(window),
        "has_gate": gate is not None, "handset": list(handset or {}), **dict(extra or {}),
    }
    write_json(os.path.join(run_dir, "run.json"), manifest)


def load_run(run_dir: str, *, backbone=None) -> Run:
    """Loads a run folder written by an experiment.

    Args:
        run_dir: the folder.
        backbone: an already built backbone to reuse (default: built from the
            manifest, with the weights named there).

    Raises:
        ValueError: not a run folder, a newer format, a malformed manifest entry
            (named), or a missing part.
    """
    path = os.path.join(run_dir, "run.json")
    if not os.path.isfile(path):
        raise ValueError(f"{run_dir!r} is not a run folder (no run.json)")
    try:
        with open(path) as f:
            manifest = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path!r} is not valid JSON: {err}") from None
    if not isinstance(manifest, dict):
        raise ValueError(f"{path!r} must hold a JSON object, got {type(manifest).__name__}")
    fmt = manifest.get("format")
    if fmt is None and "experiment" in manifest:
        raise ValueError(f"{path!r} is the record of a {manifest['experiment']!r} study, "
                         "which saves no detector to load")
    if not isinstance(fmt, int) or fmt > RUN_FORMAT:
        raise ValueError(f"{path!r} has run format {fmt!r}; this ivadjax reads up to "
                         f"{RUN_FORMAT}")
    _check_manifest(path, manifest)
    return _load_parts(run_dir, manifest, backbone)


def _check_manifest(path: str, m: dict) -> None:
    """Refuses a manifest whose entries would load into a detector that cannot run."""
    def bad(key, want):
        raise ValueError(f"{path!r}: {key!r} must be {want}, got {m.get(key)!r}")

    def names(value):
        return isinstance(value, list) and all(isinstance(v, str) and v for v in value)

    def frames(value):
        return isinstance(value, int) and not isinstance(value, bool) and value >= 1

    if not isinstance(m.get("task"), str) or not m["task"]:
        bad("task", "a non-empty string")
    if not names(m.get("experts")) or not m["experts"]:
        bad("experts", "a non-empty list of expert names")
    if not names(m.get("gate_inputs")):
        bad("gate_inputs", "a list of names")
    if not names(m.get("handset", [])) or not set(m.get("handset", [])) <= set(m["experts"]):
        bad("handset", f"a list of names among the experts {m['experts']}")
    if not frames(m.get("window")):
        bad("window", "an integer >= 1 (frames of the majority filter)")
    windows = m.get("windows", {})
    if not isinstance(windows, dict) or not all(frames(w) for w in windows.values()):
        bad("windows", "a mapping of method names to integers >= 1")
    if not isinstance(m.get("has_gate"), bool):
        bad("has_gate", "true or false")
    feats = m.get("features")
    if (not isinstance(feats, dict) or not names(feats.get("inputs"))
            or not isinstance(feats.get("modalities"), dict)
            or not all(names(v) for v in feats["modalities"].values())):
        bad("features", '{"inputs": [names], "modalities": {name: [names]}}')
    bb = m.get("backbone")
    if bb is not None and (not isinstance(bb, dict)
                           or not {"name", "weights", "input_size"} <= set(bb)):
        bad("backbone", 'null or {"name", "weights", "input_size"}')


def _load_parts(run_dir: str, manifest: dict, backbone) -> Run:
    from ivadjax.pipeline._experts import Context

    experts = {}
    for name in manifest["experts"]:
        p = os.path.join(run_dir, "models", f"{name}.npz")
        if not os.path.isfile(p):
            raise ValueError(f"run {run_dir!r} lacks the fitted expert {name!r} ({p})")
        experts[name] = load_tree(p)
    gate = load_tree(os.path.join(run_dir, "models", "gate.npz")) if manifest["has_gate"] else None
    if gate is not None and list(gate.expert_names) != list(manifest["gate_inputs"]):
        raise ValueError(f"run {run_dir!r}: run.json's gate_inputs {manifest['gate_inputs']} "
                         f"differ from the saved gate's inputs {list(gate.expert_names)}")
    handset = {n: load_tree(os.path.join(run_dir, "models", "handset", f"{n}.npz"))
               for n in manifest.get("handset", [])}
    bb = manifest.get("backbone")
    if backbone is None and bb:
        from ivadjax import models

        backbone = models.get_backbone(bb["name"], weights=bb["weights"],
                                       input_size=bb["input_size"])
    features = {"inputs": tuple(manifest["features"]["inputs"]),
                "modalities": {k: tuple(v) for k, v in manifest["features"]["modalities"].items()}}
    ctx = Context(task=manifest["task"], features=features, backbone=backbone)
    return Run(path=run_dir, manifest=manifest, experts=experts, gate=gate, context=ctx,
               handset=handset or None)


def score_run(run: Run, episodes) -> dict:
    """Scores ``episodes`` with a loaded run, every method as the experiment did.

    The experts run once (calibrated); the hand-set outputs are recomputed from their
    raw scores.

    Returns:
        ``{"scores": {expert: ExpertScores}, "gate": GateOutput or None,
        "outputs": {...}, "preds": {method: [B, T] raw decisions}}`` with the methods
        of ``method_preds`` (``ivadjax/pipeline/_fuse.py``).
    """
    from ivadjax.pipeline._fuse import method_preds, rescore_experts, score_experts

    scores = score_experts(run.experts, episodes, run.context)
    hand = rescore_experts({**run.experts, **(run.handset or {})}, scores, episodes)
    out = method_preds(hand, scores, episodes, run.gate)
    out["scores"] = scores
    return out


def save_expert_outputs(path: str, scores: Mapping[str, Any], episodes) -> None:
    """Every expert's per-frame outputs on ``episodes`` with their labels, as one npz.

    Keys: ``EXPERT.FIELD`` for the experts' own outputs, ``part.NAME.FIELD`` for the
    gate inputs, and ``label``, ``phase``, ``skill``, ``anomaly``, ``dt``, plus the
    names (``expert_names``, ``part_names``, ``anomaly_names``, ``skill_names``).
    """
    import io

    arrays = {"expert_names": np.asarray(list(scores)),
              "anomaly_names": np.asarray(episodes.anomaly_names),
              "skill_names": np.asarray(episodes.skill_names)}
    parts = []
    for name, s in scores.items():
        for field in ("score", "eps", "pred", "conf"):
            arrays[f"{name}.{field}"] = np.asarray(getattr(s.output, field))
        for p, o in s.parts.items():
            parts.append(p)
            for field in ("score", "eps", "pred", "conf"):
                arrays[f"part.{p}.{field}"] = np.asarray(getattr(o, field))
    arrays["part_names"] = np.asarray(parts)
    for field in ("label", "phase", "skill", "anomaly"):
        arrays[field] = np.asarray(getattr(episodes, field))
    arrays["dt"] = np.asarray(float(episodes.dt))
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_expert_outputs(path: str) -> dict:
    """Reads what :func:`save_expert_outputs` wrote (``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}

"""The experiment on a recording: experts fitted on its successful runs, scored on the rest.

A recording (an MCAP file or rosbag2 folder read through a :class:`~ivadjax.io.RecordingSpec`,
or the voraus-AD parquet layout) has no labelled training runs, so nothing is learned
from anomalies: the experts that fit on successful executions only (the GMR expert,
and the visual expert when the recording has camera frames) are fitted, and the
methods are winner-takes-all and each expert alone, evaluated after the causal
filter exactly as on simulated data.

:func:`run_recording_experiment`:

1. reads the episodes (``source="mcap"``: :func:`ivadjax.io.read_mcap` with the spec;
   ``"voraus"``: :func:`ivadjax.io.load_voraus`); with ``simulate``, simulated
   episodes are first written to an MCAP file (:func:`write_sim_recording`) and read
   back with :func:`ivadjax.io.written_spec`, so the example runs anywhere;
2. splits the successful episodes (episode anomaly 0, no labelled frame) at random
   into ``demos`` (the fits) and ``calibration`` (the visual threshold); every other
   episode, the remaining successes and all anomalous ones, is ``test``
   (:func:`recording_splits`);
3. fits and scores the registered experts, fuses them (winner-takes-all), evaluates
   per anomaly kind, and writes a run folder (``metrics.json``, ``table.md``,
   ``plots/``, ``expert_outputs/test.npz``, ``models/``, ``run.json``) that
   ``load_run`` / ``score_run`` read back.

:func:`method_outputs` and :func:`write_episode_mcaps` write chosen episodes with every
method's per-frame outputs to MCAP (``--mcap N`` of ``ivadjax train``, ``demo``, ``eval``).
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable, Mapping, Optional, Sequence, Union

import jax
import numpy as np

from ivadjax._checks import check_int
from ivadjax._types import ExpertOutput

__all__ = ["run_recording_experiment", "load_recording", "recording_splits",
           "write_sim_recording", "method_outputs", "mcap_selection", "write_episode_mcaps",
           "SOURCES"]

#: Where a recording's episodes come from.
SOURCES = ("mcap", "voraus")


# ---- small pure pieces ----------------------------------------------------------------------


def successful(episodes) -> np.ndarray:
    """``[B]`` bool: episodes of anomaly kind 0 with no labelled frame."""
    return (np.asarray(episodes.anomaly) == 0) & ~np.asarray(episodes.label, bool).any(axis=1)


def recording_splits(episodes, *, key, demo_fraction: float = 0.5,
                     calibration_fraction: float = 0.0) -> tuple:
    """Splits a recording's episodes into ``demos``, ``calibration`` and ``test``.

    The successful episodes (:func:`successful`) are permuted with ``key``; the first
    ``round(demo_fraction * S)`` (at least one) are the demonstrations, the next
    ``round(calibration_fraction * S)`` the calibration runs; the test split is
    every other episode (the remaining successes and all anomalous ones), in the
    recording's order.

    Args:
        episodes: the recording's ``Episodes``.
        key: PRNG key of the permutation.
        demo_fraction: share of the successful episodes the experts fit on, in (0, 1].
        calibration_fraction: share kept for the visual threshold, in [0, 1).

    Returns:
        ``(splits, index)``: ``{"demos", "calibration" (when non-empty), "test"}`` of
        ``Episodes`` and ``{split: [episode indices]}`` into the recording.

    Raises:
        ValueError: a fraction out of range, no successful episode, or splits that
            leave no demonstration or no test episode.
    """
    from ivadjax.pipeline._splits import take_episodes

    if not 0.0 < float(demo_fraction) <= 1.0:
        raise ValueError(f"demo_fraction must be in (0, 1], got {demo_fraction!r}")
    if not 0.0 <= float(calibration_fraction) < 1.0:
        raise ValueError(f"calibration_fraction must be in [0, 1), got {calibration_fraction!r}")
    ok = np.flatnonzero(successful(episodes))
    if ok.size == 0:
        raise ValueError("episodes has no successful run (anomaly 0 and no labelled frame) "
                         "to fit the experts on")
    order = ok[np.asarray(jax.random.permutation(key, ok.size))]
    n_demo = max(1, int(round(float(demo_fraction) * ok.size)))
    n_cal = int(round(float(calibration_fraction) * ok.size))
    if n_demo + n_cal > ok.size:
        raise ValueError(f"demo_fraction {demo_fraction} and calibration_fraction "
                         f"{calibration_fraction} need {n_demo + n_cal} successful runs; the "
                         f"recording has {ok.size}")
    index = {"demos": np.sort(order[:n_demo]), "calibration": np.sort(order[n_demo:n_demo + n_cal])}
    used = np.zeros(episodes.num_episodes, bool)
    used[order[:n_demo + n_cal]] = True
    index["test"] = np.flatnonzero(~used)
    if index["test"].size == 0:
        raise ValueError("the splits leave no test episode: lower demo_fraction or "
                         "calibration_fraction")
    if index["calibration"].size == 0:
        del index["calibration"]
    return {s: take_episodes(episodes, i) for s, i in index.items()}, index


def mcap_selection(anomaly, count: int) -> np.ndarray:
    """The episodes written by ``--mcap N``: round-robin over the anomaly kinds.

    The first episode of each kind present (in kind order), then the second of each,
    and so on, until ``count`` episodes (or all) are chosen; returned ascending.
    """
    count = check_int("count", count, minimum=0)
    anomaly = np.asarray(anomaly)
    queues = [list(np.flatnonzero(anomaly == a)) for a in np.unique(anomaly)]
    chosen = []
    while len(chosen) < min(count, anomaly.size):
        for q in queues:
            if q and len(chosen) < count:
                chosen.append(int(q.pop(0)))
    return np.asarray(sorted(chosen), np.int64)


def _winner(outputs: Sequence[ExpertOutput]) -> ExpertOutput:
    """Winner-takes-all with every field of the winning expert (ties to the later one)."""
    conf = np.stack([np.asarray(o.conf, np.float32) for o in outputs], axis=-1)
    e = conf.shape[-1]
    w = e - 1 - np.argmax(conf[..., ::-1], axis=-1)
    take = lambda f: np.take_along_axis(  # noqa: E731
        np.stack([np.asarray(getattr(o, f)) for o in outputs], -1), w[..., None], -1)[..., 0]
    return ExpertOutput(score=take("score").astype(np.float32), eps=take("eps").astype(np.float32),
                        pred=take("pred").astype(bool), conf=take("conf").astype(np.float32))


def method_outputs(result: Mapping, *, window: int) -> dict:
    """Every method's per-frame ``ExpertOutput``, for :func:`ivadjax.io.write_mcap`.

    Args:
        result: ``{"outputs": {expert: ExpertOutput}, "preds": {method: [B, T]},
            "gate": GateOutput or None}`` (from ``fuse``, ``method_preds`` or
            ``score_run``).
        window: the causal majority-filter window of the run.

    Returns:
        ``{"fused": ..., method: ...}``: each method's raw output (the gate's
        probability as score and confidence, ``eps = prob / 0.5``; winner-takes-all
        as the winning expert's fields), and ``fused``, the run's headline method
        (the gate, else winner-takes-all) with its decision after the causal filter,
        as the metrics score it.
    """
    from ivadjax.pipeline._evaluate import filtered

    experts = dict(result["outputs"])
    preds = result["preds"]
    hand = [o for n, o in experts.items() if not n.endswith("_calibrated")]
    base = [n for n in experts if not n.endswith("_calibrated")]
    out = {}
    for m, pred in preds.items():
        if m == "gate":
            p = np.asarray(result["gate"].prob, np.float32)
            out[m] = ExpertOutput(score=p, eps=p / 0.5, pred=np.asarray(pred, bool), conf=p)
        elif m == "wta":
            out[m] = _winner(hand)
        elif m == "wta_calibrated":
            out[m] = _winner([experts.get(f"{n}_calibrated", experts[n]) for n in base])
        else:
            out[m] = experts[m]
    head = out["gate"] if "gate" in out else out["wta"]
    out = {"fused": head._replace(pred=filtered(head.pred, window, causal=True)), **out}
    return out


def write_episode_mcaps(folder: str, episodes, outputs: Mapping[str, ExpertOutput],
                        count: int) -> list:
    """Writes ``count`` episodes (:func:`mcap_selection`), one MCAP file each.

    Args:
        folder: created if missing; files ``episode_XXX.mcap`` (``XXX`` the index
            into ``episodes``).
        episodes: the scored episodes.
        outputs: ``{name: ExpertOutput}`` with fields ``[B, T]`` (:func:`method_outputs`).
        count: episodes to write (0: none).

    Returns:
        The paths written.
    """
    from ivadjax import io
    from ivadjax.pipeline._splits import take_episodes

    chosen = mcap_selection(episodes.anomaly, count)
    if chosen.size:
        os.makedirs(folder, exist_ok=True)
    paths = []
    for i in chosen:
        one = {n: ExpertOutput(*(np.asarray(f)[i:i + 1] for f in o)) for n, o in outputs.items()}
        paths.append(str(io.write_mcap(os.path.join(folder, f"episode_{i:03d}.mcap"),
                                       take_episodes(episodes, np.asarray([i])), one,
                                       overwrite=True)))
    return paths


def _curves(scores, models, episodes, window, scales) -> dict:
    """Delay / false-alarm curves: one common scale on every expert's threshold for
    winner-takes-all, and each calibratable expert alone (no gate on a recording)."""
    from ivadjax import moe
    from ivadjax.pipeline import _evaluate as E
    from ivadjax.pipeline._experts import get_expert
    from ivadjax.pipeline._fuse import rescore_experts, scaled_models

    def rescaled(s):
        return rescore_experts(scaled_models(models, scores, s), scores, episodes)

    curves = {"wta": E.tradeoff_curve(
        lambda s: np.asarray(moe.winner_takes_all([o.output for o in rescaled(s).values()])[0]),
        scales, episodes, window=window)}
    for n in scores:
        if get_expert(n).calibrate is not None:
            curves[n] = E.tradeoff_curve(lambda s, n=n: np.asarray(rescaled(s)[n].output.pred),
                                         scales, episodes, window=window)
    return curves


def _timelines(folder, test, fused, names) -> None:
    """``plots/KIND.png``: the first scored episode of each anomaly kind."""
    from ivadjax.pipeline import _report as R

    anomaly = np.asarray(test.anomaly)
    for a, kind in enumerate(test.anomaly_names):
        idx = np.flatnonzero(anomaly == a)
        if idx.size:
            R.plot_timeline(os.path.join(folder, "plots", f"{kind}.png"), test, int(idx[0]),
                            fused["outputs"], None, names)


# ---- the recording --------------------------------------------------------------------------


def write_sim_recording(path: str, *, key, task: str = "box_grasp", episodes: int = 40,
                        anomalies: Optional[Sequence[str]] = None, render: bool = False,
                        backend: str = "auto", task_overrides: Optional[Mapping] = None) -> str:
    """Simulated episodes of ``task`` written to one MCAP file (a recording to read back).

    Args:
        path: the ``.mcap`` file.
        key: PRNG key of the rollout.
        task: an ``ivadjax.sim`` task.
        episodes: how many (the task's default anomaly mix unless ``anomalies``).
        anomalies, render, backend: as ``ivadjax.sim.rollout``.
        task_overrides: keyword arguments of ``ivadjax.sim.make_task``.

    Returns:
        ``path``.
    """
    from ivadjax import io, sim

    episodes = check_int("episodes", episodes, minimum=2)
    t = sim.make_task(task, **dict(task_overrides or {}))
    ep = sim.rollout(t, key, episodes, anomalies=anomalies, backend=backend, render=render)
    return str(io.write_mcap(path, ep, overwrite=True))


def load_recording(recording: str, *, source: str = "mcap", spec=None,
                   loader_args: Optional[Mapping] = None):
    """A recording's ``Episodes``.

    Args:
        recording: an MCAP file or rosbag2 folder (``source="mcap"``) or a voraus-AD
            parquet file (``"voraus"``).
        source: one of :data:`SOURCES`.
        spec: with ``"mcap"``: a ``RecordingSpec``, a mapping, a YAML / JSON / gin
            file, or ``"written"`` (the spec of a file written by ``write_mcap``).
        loader_args: more keyword arguments of ``read_mcap`` or ``load_voraus``.

    Raises:
        ValueError: an unknown source, or a spec missing (mcap) or given (voraus).
    """
    from ivadjax import io

    if source not in SOURCES:
        raise ValueError(f"source must be one of {list(SOURCES)}, got {source!r}")
    kw = dict(loader_args or {})
    if source == "voraus":
        if spec is not None:
            raise ValueError("spec applies to source='mcap' only; load_voraus maps the "
                             "parquet columns itself")
        return io.load_voraus(recording, **kw)
    if spec is None:
        raise ValueError("spec is needed for source='mcap': a RecordingSpec, a mapping, a "
                         "spec file, or 'written' for a file written by write_mcap")
    if isinstance(spec, str) and spec == "written":
        spec = io.written_spec(recording)
    elif isinstance(spec, Mapping):
        spec = io.spec_from_dict(spec)
    return io.read_mcap(recording, spec, **kw)


def _spec_record(spec):
    if isinstance(spec, (str, os.PathLike)) or spec is None:
        return None if spec is None else str(spec)
    if dataclasses.is_dataclass(spec):
        return dataclasses.asdict(spec)
    return dict(spec)


def run_recording_experiment(
    out_dir: str,
    *,
    recording: Optional[str] = None,
    source: str = "mcap",
    spec: Union[str, Mapping, object, None] = None,
    loader_args: Optional[Mapping] = None,
    simulate: Optional[Mapping] = None,
    task: Optional[str] = None,
    seed: int = 0,
    experts: Sequence[str] = ("gmr",),
    features: Optional[Mapping] = None,
    expert_params: Optional[Mapping[str, Mapping]] = None,
    demo_fraction: float = 0.5,
    calibration_fraction: Optional[float] = None,
    window: int = 8,
    backbone: str = "mobilenet_v2",
    backbone_weights: str = "imagenet",
    backbone_input_size: int = 224,
    tradeoff_scales: Sequence[float] = (0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5, 1.75, 2.0),
    mcap_episodes: int = 0,
    overwrite: bool = False,
    fit_fns: Optional[Mapping[str, Callable]] = None,
    log: Callable = print,
) -> dict:
    """Fits the experts on a recording's successful runs and scores the rest.

    Args:
        out_dir: the run folder (must not exist or be empty unless ``overwrite``).
        recording: the MCAP file / rosbag2 folder or parquet file; with ``simulate``
            it may be left out (the simulated recording is then written into the run
            folder as ``recording.mcap``).
        source: ``"mcap"`` or ``"voraus"`` (:func:`load_recording`).
        spec: the recording spec (``source="mcap"``); ``"written"`` for a file written
            by ``write_mcap``; with ``simulate`` it defaults to ``"written"``.
        loader_args: more keyword arguments of ``read_mcap`` / ``load_voraus``.
        simulate: keyword arguments of :func:`write_sim_recording` (``task``,
            ``episodes``, ``anomalies``, ``render``, ...): the recording is simulated
            first (key ``split_key(seed, "recording")``), written, and read back.
        task: the name in tables and ``run.json``, and the default GMR features'
            task (default: the simulated task, else the source's name).
        seed: seed of the simulated recording, the split and the fits.
        experts: experts fitted on successful runs only: ``"gmr"`` and, for a
            recording with camera frames, ``"visual_knn"``.
        features: GMR features ``{"inputs": [...], "modalities": {name: [...]}}``
            (default: ``DEFAULT_FEATURES[task]``).
        expert_params: per expert, keyword arguments of its ``fit``.
        demo_fraction: share of the successful runs the experts fit on.
        calibration_fraction: share kept for the visual threshold (default 0.25
            with ``visual_knn``, else 0).
        window: causal majority-filter window in frames.
        backbone, backbone_weights, backbone_input_size: the visual features.
        tradeoff_scales: threshold scales of the delay / false-alarm curves.
        mcap_episodes: test episodes written with every method's outputs to
            ``RUN/mcap/`` (:func:`write_episode_mcaps`).
        overwrite: replace an existing run folder.
        fit_fns: replacements of the experts' ``fit`` (the gin-configured ones).
        log: where progress lines go.

    Returns:
        The metrics written to ``metrics.json``.

    Raises:
        ValueError: bad arguments (named), an expert that needs labelled training
            runs, ``visual_knn`` on a recording without frames.
    """
    from ivadjax import models
    from ivadjax.pipeline import _evaluate as E
    from ivadjax.pipeline import _report as R
    from ivadjax.pipeline import _runs
    from ivadjax.pipeline._experts import Context, check_experts, get_expert, task_features
    from ivadjax.pipeline._fuse import fit_experts, fuse, gate_inputs, score_experts
    from ivadjax.pipeline._splits import NORMAL_ONLY, split_key

    # -- checks before any work
    experts = check_experts(experts)
    learned = [n for n in experts if any(s not in NORMAL_ONLY for s in get_expert(n).splits)]
    if learned:
        raise ValueError(f"experts {learned} train on labelled runs, which a recording does "
                         f"not have; use experts fitted on successful runs ({list(NORMAL_ONLY)})")
    seed = check_int("seed", seed)
    window = check_int("window", window, minimum=1)
    mcap_episodes = check_int("mcap_episodes", mcap_episodes, minimum=0)
    if source not in SOURCES:
        raise ValueError(f"source must be one of {list(SOURCES)}, got {source!r}")
    if simulate is not None and not isinstance(simulate, Mapping):
        raise ValueError(f"simulate must be a mapping of write_sim_recording arguments, got "
                         f"{simulate!r}")
    if simulate is not None and source != "mcap":
        raise ValueError("simulate writes an MCAP recording: it needs source='mcap'")
    if recording is None and simulate is None:
        raise ValueError("recording is needed (a file or folder), unless simulate is given")
    if source == "mcap" and spec is None and simulate is None:
        raise ValueError("spec is needed for source='mcap': a RecordingSpec, a mapping, a "
                         "spec file, or 'written' for a file written by write_mcap")
    visual = "visual_knn" in experts
    if calibration_fraction is None:
        calibration_fraction = 0.25 if visual else 0.0
    task = task or (dict(simulate).get("task", "box_grasp") if simulate is not None else
                    "voraus" if source == "voraus" else "recording")
    feats = task_features(task, features)

    key = jax.random.key(seed)
    seconds: dict = {}
    t0 = time.perf_counter()

    def lap(stage):
        nonlocal t0
        now = time.perf_counter()
        seconds[stage] = now - t0
        t0 = now
        log(f"[{task}] {stage}: {seconds[stage]:.1f} s")

    with _runs.staged_run_dir(out_dir, overwrite=overwrite) as tmp:
        # -- 1. the recording
        if simulate is not None:
            if recording is None:
                written = os.path.join(tmp, "recording.mcap")
                recording = os.path.join(out_dir, "recording.mcap")  # as named
            else:
                written = recording
            sim_kw = dict(simulate)
            log(f"[{task}] simulating {sim_kw.get('episodes', 40)} episodes into an MCAP recording")
            write_sim_recording(written, key=split_key(key, "recording"), **sim_kw)
            spec = "written" if spec is None else spec
            read_from = written
            lap("simulated recording")
        else:
            read_from = recording
        episodes = load_recording(read_from, source=source, spec=spec, loader_args=loader_args)
        if visual and episodes.frames is None:
            raise ValueError("experts include 'visual_knn' but the recording has no camera frames "
                             "(no image_topic in the spec)")
        lap("reading")

        # -- 2. splits of the successful runs
        splits, index = recording_splits(episodes, key=split_key(key, "splits"),
                                         demo_fraction=demo_fraction,
                                         calibration_fraction=calibration_fraction)
        if visual and "calibration" not in splits:
            raise ValueError("visual_knn needs calibration runs: calibration_fraction must leave "
                             "at least one successful run")
        test = splits["test"]
        log(f"[{task}] {episodes.num_episodes} episodes: "
            + ", ".join(f"{s} {len(i)}" for s, i in index.items()))

        # -- 3. experts, fusion, evaluation
        bb = None
        if visual:
            bb = models.get_backbone(backbone, weights=backbone_weights,
                                     input_size=backbone_input_size)
        ctx = Context(task=task, features=feats, backbone=bb)
        fitted = fit_experts(splits, experts, key=split_key(key, "experts"), context=ctx,
                             params=expert_params, fit_fns=fit_fns)
        lap("expert fits")
        scores = score_experts(fitted, test, ctx)
        lap("expert scoring")
        fused = fuse(scores, test)
        metrics = E.evaluate(fused["preds"], test, window=window)
        metrics["methods"] = list(fused["preds"])
        curves = _curves(scores, fitted, test, window, tradeoff_scales)
        metrics["tradeoff"] = curves
        kinds = np.asarray(test.anomaly)
        metrics["recording"] = {
            "source": source, "path": str(recording), "episodes": int(episodes.num_episodes),
            "steps": int(episodes.num_steps), "dt": float(episodes.dt),
            "has_frames": episodes.frames is not None,
            "splits": {s: [int(j) for j in i] for s, i in index.items()},
            "test_per_kind": {k: int((kinds == a).sum()) for a, k in enumerate(test.anomaly_names)
                              if (kinds == a).any()},
        }
        lap("evaluation")

        # -- 4. the run folder
        os.makedirs(os.path.join(tmp, "plots"), exist_ok=True)
        os.makedirs(os.path.join(tmp, "expert_outputs"), exist_ok=True)
        _runs.save_expert_outputs(os.path.join(tmp, "expert_outputs", "test.npz"), scores, test)
        _timelines(tmp, test, fused, gate_inputs(scores))
        R.plot_tradeoff(os.path.join(tmp, "plots", "tradeoff.png"), curves, title=task)
        described = None if bb is None else {"name": backbone, "weights": backbone_weights,
                                             "input_size": backbone_input_size}
        _runs.save_run(tmp, task=task, experts=fitted, gate=None, context=ctx, backbone=described,
                       window=window, gate_inputs=gate_inputs(scores),
                       extra={"experiment": "recording", "seed": seed, "source": source,
                              "recording": str(recording), "spec": _spec_record(spec),
                              "simulate": dict(simulate) if simulate is not None else None,
                              "splits": metrics["recording"]["splits"],
                              "demo_fraction": float(demo_fraction),
                              "calibration_fraction": float(calibration_fraction)})
        if mcap_episodes:
            paths = write_episode_mcaps(os.path.join(tmp, "mcap"), test,
                                        method_outputs(fused, window=window), mcap_episodes)
            metrics["mcap"] = [os.path.relpath(p, tmp) for p in paths]
        lap("writing")
        metrics["profile_seconds"] = dict(seconds)
        table = _runs.write_results(tmp, task, metrics, fused["preds"])
        _runs.finish_run_dir(tmp, out_dir)
    log(table)
    return metrics

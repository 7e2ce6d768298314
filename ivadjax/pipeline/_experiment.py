"""One experiment on one simulated task, composed of the pipeline's stages.

``run_experiment`` simulates the named splits, fits the registered experts, trains
the gate (choosing its hyperparameters on the validation split), evaluates every
method on the test split after the causal filter, measures generalisation to an
anomaly kind that no learned part saw, traces the delay / false-alarm trade-off,
and saves the run folder (``ivadjax/pipeline/_runs.py``).
"""

from __future__ import annotations

import itertools
import math
import os
from typing import Callable, Mapping, NamedTuple, Optional, Sequence

import jax
import numpy as np

from ivadjax._checks import check_int
from ivadjax._profile import Clock as _Clock
from ivadjax.pipeline import _evaluate as E
from ivadjax.pipeline import _report as R
from ivadjax.pipeline import _runs
from ivadjax.pipeline._experts import (Context, check_experts, get_expert, needs_backbone,
                                       task_features)
from ivadjax.pipeline._fuse import (fit_experts, fit_fusion, fuse, gate_inputs, method_preds,
                                    rescore_experts, scaled_models, score_experts, write_back)
from ivadjax.pipeline._splits import SPLITS, simulate_splits, split_key, take_episodes

__all__ = ["run_experiment", "prepare_experiment", "Prepared", "DEFAULT_SIZES",
           "select_gate", "select_windows"]

DEFAULT_SIZES = {"demos": 24, "calibration": 12, "stage_train": 1000, "gate_train": 2000,
                 "validation": 200, "test": 400}


def _grid(candidates: Mapping[str, Sequence]) -> list:
    keys = list(candidates)
    return [dict(zip(keys, vals)) for vals in itertools.product(*(candidates[k] for k in keys))]


def _criterion(m: Mapping) -> float:
    """Validation criterion of a gate: mean of F1 and F1@50 (causal filter)."""
    return 0.5 * (m["f1"] + m["f1_at_50"])


#: Validation settings within this much of the best criterion count as equally
#: accurate (at least; see :func:`criterion_tolerance`); among them the earliest
#: (lowest event delay) is chosen.
CRITERION_TOLERANCE = 0.01


def criterion_tolerance(anomalous: int) -> float:
    """The selection rule's tolerance for a validation split of ``anomalous`` anomalous
    episodes: the larger of :data:`CRITERION_TOLERANCE` and one episode's step.

    One episode more or less detected (IoU above 0.5) moves F1@50 by about
    ``1 / (2 n)`` near its top, so the criterion (the mean of F1 and F1@50) by
    ``1 / (4 n)``. Differences below that step are one episode of a small split, not
    accuracy; a smaller tolerance would let a single episode overrule the delay.
    """
    n = int(anomalous)
    return max(CRITERION_TOLERANCE, 1.0 / (4 * n)) if n > 0 else CRITERION_TOLERANCE


def _choose(tried: Sequence[Mapping], tolerance: float = CRITERION_TOLERANCE) -> int:
    """Index of the chosen candidate: accuracy first (mean of F1 and F1@50, within
    ``tolerance`` of the best), then the lowest event delay, then the fewest early
    false alarms."""
    top = max(t["criterion"] for t in tried)
    near = [i for i, t in enumerate(tried) if t["criterion"] >= top - tolerance]
    delay = lambda i: tried[i]["validation_event_delay"]  # noqa: E731
    key = lambda i: (delay(i) if delay(i) is not None and math.isfinite(delay(i)) else math.inf,  # noqa: E731
                     tried[i]["validation_early_false_alarms"], -tried[i]["criterion"])
    return min(near, key=key)


def _rule(tolerance: float) -> str:
    return (f"on the validation split: mean of F1 and F1@50 within {tolerance:.4f} of the "
            f"best (the larger of {CRITERION_TOLERANCE} and 1 / (4 x anomalous validation "
            "episodes)), then the lowest event delay, then the fewest early false alarms")


def _anomalous(episodes) -> int:
    return int(np.sum(np.asarray(episodes.label).any(axis=1)))


def _tried(params: Mapping, res: Mapping) -> dict:
    """One candidate's row of a selection: its settings and validation metrics."""
    return {"params": dict(params), "validation_f1": res["f1"],
            "validation_f1_at_50": res["f1_at_50"],
            "validation_event_delay": res["event_delay"],
            "validation_early_false_alarms": res["early_false_alarms"],
            "criterion": _criterion(res)}


def _check_windows(windows: Sequence[int]) -> tuple:
    windows = tuple(windows)
    if not windows:
        raise ValueError("window_candidates must name at least one window")
    return tuple(check_int("window_candidates", w, minimum=1) for w in windows)


def _decision_thresholds(values: Sequence) -> list:
    """The candidate probability thresholds of the gate's decision, each in (0, 1)."""
    thresholds = [float(t) for t in values]
    for t in thresholds:
        if not 0.0 < t < 1.0:
            raise ValueError(f"gate_candidates['decision_threshold'] values must be in (0, 1), "
                             f"got {t}")
    return thresholds


def select_gate(train_scores, train_ep, val_scores, val_ep, *, key, windows: Sequence[int],
                gate_params: Mapping, candidates: Mapping[str, Sequence],
                train_gate: Optional[Callable] = None):
    """Trains one gate per candidate setting and keeps the best on validation.

    The candidates may include ``decision_threshold`` (the fused probability above
    which the gate alarms); it and the majority-filter window (``windows``) need no
    training: every trained gate is tried at each threshold and window. The rule
    (:func:`_choose`): the most accurate on validation (mean of F1 and F1@50 after
    the causal filter, within :func:`criterion_tolerance` of the validation split),
    then the earliest (event delay), then the fewest early false alarms.

    Args:
        train_scores, train_ep: expert scores on the gate-training episodes.
        val_scores, val_ep: the same on the validation split (never the test split).
        key: PRNG key (the same for every candidate).
        windows: candidate causal majority-filter windows (frames).
        gate_params: fixed keyword arguments of ``train_gate``.
        candidates: ``{parameter: [values]}``; every combination is tried.
        train_gate: replacement for ``ivadjax.moe.train_gate``.

    Returns:
        ``(gate, history, selection)`` where ``selection`` lists each candidate's
        validation metrics and names the chosen one; ``selection["chosen"]`` holds
        the chosen ``decision_threshold`` and ``window`` with the trained settings.
    """
    candidates = dict(candidates)
    thresholds = _decision_thresholds(candidates.pop("decision_threshold", [0.5]))
    windows = _check_windows(windows)
    tried, gates = [], []
    for cand in _grid(candidates) or [{}]:
        gate, hist = fit_fusion(train_scores, train_ep, key=key, train_gate=train_gate,
                                **{**dict(gate_params), **cand})
        prob = np.asarray(fuse(val_scores, val_ep, gate)["gate"].prob)
        for thr, w in itertools.product(thresholds, windows):
            res = E.evaluate({"gate": prob > thr}, val_ep, window=w,
                             offline_column=False)["gate"]
            tried.append(_tried({**cand, "decision_threshold": thr, "window": w}, res))
            gates.append((gate, hist, thr))
    tol = criterion_tolerance(_anomalous(val_ep))
    i = _choose(tried, tol)
    gate, hist, thr = gates[i]
    return gate.replace(decision_threshold=thr), hist, {
        "chosen": tried[i]["params"], "candidates": tried, "criterion": _rule(tol),
        "tolerance": tol}


def select_windows(preds: Mapping[str, np.ndarray], episodes, windows: Sequence[int]) -> dict:
    """The causal majority-filter window of each method, chosen on validation.

    Each method's raw decisions on the validation split pass through the causal
    filter at every candidate window; the window is chosen by the gate's rule
    (:func:`_choose`: accuracy, then event delay, then early false alarms), so that
    winner-takes-all and each expert get the same chance as the gate.

    Args:
        preds: ``{method: [B, T] raw boolean decisions}`` on the validation split.
        episodes: the validation episodes.
        windows: candidate windows in frames.

    Returns:
        ``{method: {"chosen": window, "candidates": [...], "criterion": rule}}``.
    """
    windows = _check_windows(windows)
    tol = criterion_tolerance(_anomalous(episodes))
    out = {}
    for m, pred in preds.items():
        tried = [_tried({"window": w}, E.evaluate({m: pred}, episodes, window=w,
                                                  offline_column=False)[m])
                 for w in windows]
        out[m] = {"chosen": tried[_choose(tried, tol)]["params"]["window"],
                  "candidates": tried, "criterion": _rule(tol), "tolerance": tol}
    return out


#: The gate's probability thresholds on its trade-off curve (its whole range, so that
#: its curve reaches as far toward many and toward no false alarms as the experts').
GATE_TRADEOFF_THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)


def _tradeoffs(scores, models, episodes, gate, windows, scales, gate_thresholds):
    """Trade-off curves on ``episodes``: the gate's probability threshold over
    ``gate_thresholds``, one common scale on every expert's threshold for
    winner-takes-all, and each expert alone (experts whose decision is not a threshold
    keep it); each method after the causal filter at its own window (``windows``)."""
    from ivadjax import moe

    def rescaled(s):
        return rescore_experts(scaled_models(models, scores, s), scores, episodes)

    curves = {}
    if gate is not None:
        prob = np.asarray(fuse(scores, episodes, gate)["gate"].prob)
        curves["gate"] = E.tradeoff_curve(lambda p: prob > p, gate_thresholds,
                                          episodes, window=windows["gate"])
    curves["wta"] = E.tradeoff_curve(
        lambda s: np.asarray(moe.winner_takes_all([o.output for o in rescaled(s).values()])[0]),
        scales, episodes, window=windows["wta"])
    for n in scores:
        if get_expert(n).calibrate is not None:
            curves[n] = E.tradeoff_curve(lambda s, n=n: np.asarray(rescaled(s)[n].output.pred),
                                         scales, episodes, window=windows[n])
    return curves


class Prepared(NamedTuple):
    """An experiment up to the gate: splits simulated, experts fitted and scored.

    Attributes:
        task: the task's name.
        seed: the experiment's seed; key: ``jax.random.key(seed)``.
        sizes: episodes per split (defaults filled in).
        experts: the experts used, in registry order.
        window: majority-filter window in frames.
        held: the anomaly kind held out for the generalisation result (or ``None``).
        splits: ``{split: Episodes}``.
        context: the experts' ``Context``.
        fitted: ``{expert: fitted model}`` (hand-set thresholds).
        scores: ``{split: {expert: ExpertScores}}`` for ``gate_train``, ``validation``
            and ``test``.
        backbone: ``{"name", "weights", "input_size"}`` of the visual features, or
            ``None`` when no expert reads frames through a backbone.
    """

    task: str
    seed: int
    key: jax.Array
    sizes: dict
    experts: tuple
    window: int
    held: Optional[str]
    splits: dict
    context: Context
    fitted: dict
    scores: dict
    backbone: Optional[dict]


class _Plan(NamedTuple):
    """Checked arguments of an experiment (before any work)."""

    task: str
    seed: int
    sizes: dict
    experts: tuple
    window: int
    held: Optional[str]
    sim_task: object
    needs_frames: bool
    mesh: object  # jax.sharding.Mesh over the run's devices, or None (one device)


def _plan(task, seed, sizes, experts, window, holdout, task_overrides, devices=None) -> _Plan:
    from ivadjax import sim

    experts = check_experts(experts)
    if task not in sim.task_names():
        raise ValueError(f"task must be one of {list(sim.task_names())}, got {task!r}")
    seed = check_int("seed", seed)
    window = check_int("window", window, minimum=1)
    mesh = None
    if devices is not None and check_int("devices", devices, minimum=1) > 1:
        from ivadjax._mesh import make_mesh

        mesh = make_mesh(devices)  # before anything runs: a clear error if too many
    if sizes is not None and not isinstance(sizes, Mapping):
        raise ValueError(f"sizes must map split names to episode counts, got {sizes!r}")
    sizes = {**DEFAULT_SIZES, **dict(sizes or {})}
    unknown = sorted(set(sizes) - set(SPLITS))
    if unknown:
        raise ValueError(f"sizes names unknown split(s) {unknown}; splits are {list(SPLITS)}")
    t = sim.make_task(task, **dict(task_overrides or {}))
    kinds = t.anomaly_names[1:]
    held = kinds[0] if holdout == "first" else holdout
    if held is not None and held not in kinds:
        raise ValueError(f"holdout must be one of {list(kinds)}, 'first' or None, got {holdout!r}")
    needs_frames = any(get_expert(n).needs_frames for n in experts)
    return _Plan(task, seed, sizes, experts, window, held, t, needs_frames, mesh)


def _prepare(plan: _Plan, *, features, expert_params, backbone, backbone_weights,
             backbone_input_size, backend, fit_fns, clock, log) -> Prepared:
    from ivadjax import models

    key = jax.random.key(plan.seed)
    tag = lambda msg: log(f"[{plan.task}] {msg}")  # noqa: E731
    mesh = plan.mesh
    if mesh is not None:
        tag(f"running over {mesh.devices.size} {mesh.devices.flat[0].platform} devices")
    splits = simulate_splits(plan.sim_task, key, plan.sizes, backend=backend,
                             render=plan.needs_frames, mesh=mesh)
    clock.lap("simulation", tag)
    bb = None
    if any(needs_backbone(n, (expert_params or {}).get(n)) for n in plan.experts):
        bb = models.get_backbone(backbone, weights=backbone_weights,
                                 input_size=backbone_input_size)
    ctx = Context(task=plan.task, features=task_features(plan.task, features), backbone=bb,
                  mesh=mesh)
    if bb is not None:
        clock.lap("backbone", tag)
    # each expert's fit and its scoring (the backbone's features included) timed apart
    fitted = fit_experts(splits, plan.experts, key=split_key(key, "experts"), context=ctx,
                         params=expert_params, fit_fns=fit_fns,
                         done=lambda name: clock.lap(f"fit {name}", tag))
    scores = {s: {} for s in ("gate_train", "validation", "test")}
    for name, model in fitted.items():
        for s, out in scores.items():
            out.update(score_experts({name: model}, splits[s], ctx))
        clock.lap(f"score {name}", tag)
    described = None if bb is None else {"name": backbone, "weights": backbone_weights,
                                         "input_size": backbone_input_size}
    return Prepared(task=plan.task, seed=plan.seed, key=key, sizes=plan.sizes,
                    experts=plan.experts, window=plan.window, held=plan.held, splits=splits,
                    context=ctx, fitted=fitted, scores=scores, backbone=described)


def prepare_experiment(*, task: str = "box_grasp", seed: int = 0,
                       sizes: Optional[Mapping[str, int]] = None,
                       experts: Sequence[str] = ("gmr", "visual_knn", "stage_classifier"),
                       features: Optional[Mapping] = None,
                       expert_params: Optional[Mapping[str, Mapping]] = None,
                       window: int = 8, holdout: Optional[str] = "first",
                       backbone: str = "mobilenet_v2", backbone_weights: str = "imagenet",
                       backbone_input_size: int = 224, backend: str = "auto",
                       task_overrides: Optional[Mapping] = None,
                       fit_fns: Optional[Mapping[str, Callable]] = None,
                       devices: Optional[int] = None, log: Callable = print) -> Prepared:
    """The first stage of :func:`run_experiment`: everything before the gate.

    Simulates the splits, fits the experts and scores ``gate_train``, ``validation``
    and ``test``, exactly as :func:`run_experiment` does with the same arguments (a
    sweep of the gate's parameters trains every gate on one preparation).

    Args:
        task, seed, sizes, experts, features, expert_params, window, holdout,
        backbone, backbone_weights, backbone_input_size, backend, task_overrides,
        fit_fns, devices, log: as :func:`run_experiment`.

    Returns:
        A :class:`Prepared`.
    """
    plan = _plan(task, seed, sizes, experts, window, holdout, task_overrides, devices)
    return _prepare(plan, features=features, expert_params=expert_params, backbone=backbone,
                    backbone_weights=backbone_weights, backbone_input_size=backbone_input_size,
                    backend=backend, fit_fns=fit_fns, clock=_Clock(), log=log)


def run_experiment(out_dir: str, *, task: str = "box_grasp", seed: int = 0,
                   sizes: Optional[Mapping[str, int]] = None,
                   experts: Sequence[str] = ("gmr", "visual_knn", "stage_classifier"),
                   features: Optional[Mapping] = None,
                   expert_params: Optional[Mapping[str, Mapping]] = None,
                   gate_params: Optional[Mapping] = None,
                   gate_candidates: Optional[Mapping[str, Sequence]] = None,
                   window: int = 8, window_candidates: Optional[Sequence[int]] = None,
                   holdout: Optional[str] = "first",
                   backbone: str = "mobilenet_v2", backbone_weights: str = "imagenet",
                   backbone_input_size: int = 224, backend: str = "auto",
                   task_overrides: Optional[Mapping] = None,
                   tradeoff_scales: Sequence[float] = (0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.25,
                                                       1.5, 1.75, 2.0, 2.5, 3.0, 4.0, 6.0),
                   gate_tradeoff_thresholds: Sequence[float] = GATE_TRADEOFF_THRESHOLDS,
                   overwrite: bool = False, fit_fns: Optional[Mapping[str, Callable]] = None,
                   train_gate: Optional[Callable] = None, mcap_episodes: int = 0,
                   devices: Optional[int] = None, log: Callable = print) -> dict:
    """Runs one experiment and writes its run folder.

    Args:
        out_dir: the run folder (must not exist or be empty unless ``overwrite``).
        task: a registered ``ivadjax.sim`` task.
        seed: seed of everything (splits by name, fits, training).
        sizes: episodes per split (``DEFAULT_SIZES`` for those not given).
        experts: registered experts to use (their order is the registry's).
        features: GMR features (default per task: ``DEFAULT_FEATURES``).
        expert_params: per expert, keyword arguments of its ``fit``.
        gate_params: keyword arguments of ``ivadjax.moe.train_gate``.
        gate_candidates: ``{train_gate parameter: [values]}`` chosen on the
            validation split (e.g. ``{"early_weight": [1.0, 3.0, 10.0]}``).
        window: majority-filter window in frames (causal for every headline metric).
        window_candidates: if given, every method's causal filter window is chosen
            from these on the validation split (the gate's jointly with its decision
            threshold, :func:`select_gate`; the others by :func:`select_windows`)
            instead of ``window``.
        holdout: the anomaly kind left out of every learned part for the
            generalisation result (``"first"``: the task's first kind; ``None``: skip);
            the gate's settings and the windows of that result are chosen again on
            the validation episodes without that kind.
        backbone, backbone_weights, backbone_input_size: the visual features.
        backend: simulation backend.
        task_overrides: keyword arguments of ``ivadjax.sim.make_task``.
        tradeoff_scales: the scales on every expert's threshold along the trade-off
            curves of winner-takes-all and of each expert (the gate's curve moves its
            probability threshold over ``gate_tradeoff_thresholds``).
        gate_tradeoff_thresholds: the gate's probability thresholds along its
            trade-off curve, each in (0, 1).
        overwrite: replace an existing run folder.
        fit_fns, train_gate: replacements of the experts' ``fit`` and of ``train_gate``
            (the command line passes the gin-configured ones).
        mcap_episodes: test episodes written with every method's per-frame outputs to
            ``RUN/mcap/episode_XXX.mcap`` (``ivadjax.pipeline.write_episode_mcaps``).
        devices: run over the first ``devices`` devices of ``jax.devices()``
            (``ivadjax.parallel.make_mesh``; ``None`` or 1: one device). MJX
            rollouts split every chunk of episodes over them, and the stage
            classifier and the gate train data-parallel (their batch sizes must be
            multiples of ``devices``; a batch of every training example is rounded
            down to one). The results otherwise equal the one-device run's up to
            float32 summation order.
        log: where progress lines go.

    Returns:
        The metrics written to ``metrics.json``.
    """
    plan = _plan(task, seed, sizes, experts, window, holdout, task_overrides, devices)
    mcap_episodes = check_int("mcap_episodes", mcap_episodes, minimum=0)
    # one candidate (``window``) when none are given: every choice below then keeps it
    window_candidates = _check_windows((plan.window,) if window_candidates is None
                                       else window_candidates)
    gate_tradeoff_thresholds = tuple(float(t) for t in gate_tradeoff_thresholds)
    if not gate_tradeoff_thresholds or not all(0.0 < t < 1.0 for t in gate_tradeoff_thresholds):
        raise ValueError("gate_tradeoff_thresholds must be one or more values in (0, 1), got "
                         f"{list(gate_tradeoff_thresholds)}")
    _check_gate_candidates(gate_candidates, gate_params, train_gate)
    with _runs.staged_run_dir(out_dir, overwrite=overwrite) as tmp:
        clock = _Clock()
        prep = _prepare(plan, features=features, expert_params=expert_params, backbone=backbone,
                        backbone_weights=backbone_weights, backbone_input_size=backbone_input_size,
                        backend=backend, fit_fns=fit_fns, clock=clock, log=log)
        return _finish(prep, tmp, out_dir, gate_params=gate_params,
                       gate_candidates=gate_candidates, window_candidates=window_candidates,
                       tradeoff_scales=tradeoff_scales,
                       gate_tradeoff_thresholds=gate_tradeoff_thresholds,
                       expert_params=expert_params, fit_fns=fit_fns, train_gate=train_gate,
                       clock=clock, log=log, mcap_episodes=mcap_episodes)


def _check_gate_candidates(candidates: Optional[Mapping], gate_params: Optional[Mapping],
                           train_gate: Optional[Callable]) -> None:
    """Before anything runs: every candidate and fixed gate argument is a parameter of
    ``train_gate`` (``decision_threshold`` aside), each candidate lists values, and the
    decision thresholds lie in (0, 1)."""
    import inspect

    from ivadjax import moe

    params = inspect.signature(train_gate or moe.train_gate).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    for what, names in (("gate_candidates", dict(candidates or {})),
                        ("gate_params", dict(gate_params or {}))):
        unknown = sorted(n for n in names if n not in params and n != "decision_threshold")
        if unknown and not takes_any:
            raise ValueError(f"{what} names {unknown}, which train_gate does not take")
    for name, values in dict(candidates or {}).items():
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
            raise ValueError(f"gate_candidates[{name!r}] must be a non-empty list of values, "
                             f"got {values!r}")
    _decision_thresholds(dict(candidates or {}).get("decision_threshold", ()))


def with_mesh(gate_params: Optional[Mapping], mesh) -> dict:
    """``train_gate`` arguments with ``mesh`` added (unless they set one or it is
    ``None``)."""
    gate_params = dict(gate_params or {})
    if mesh is not None:
        gate_params.setdefault("mesh", mesh)
    return gate_params


def _method_windows(preds, episodes, candidates, gate_window) -> tuple:
    """``({method: window}, {method: selection})``: the gate's window as chosen with
    it, every other method's chosen on ``episodes`` (validation) from ``candidates``."""
    chosen = select_windows({m: p for m, p in preds.items() if m != "gate"}, episodes,
                            candidates)
    windows = {m: gate_window if m == "gate" else chosen[m]["chosen"] for m in preds}
    return windows, chosen


def _finish(prep: Prepared, tmp: str, out_dir: str, *, gate_params, gate_candidates,
            tradeoff_scales, expert_params, fit_fns, train_gate, clock, log,
            window_candidates, gate_tradeoff_thresholds, mcap_episodes: int = 0) -> dict:
    """The rest of :func:`run_experiment` after :func:`prepare_experiment`: the gate,
    evaluation, generalisation, and the run folder."""
    task, seed, sizes, experts, held = prep.task, prep.seed, prep.sizes, prep.experts, prep.held
    key, splits, ctx, fitted, scores = (prep.key, prep.splits, prep.context, prep.fitted,
                                        prep.scores)
    tag = lambda msg: log(f"[{task}] {msg}")  # noqa: E731
    gate_params = with_mesh(gate_params, ctx.mesh)
    gate, hist, selection = select_gate(
        scores["gate_train"], splits["gate_train"], scores["validation"], splits["validation"],
        key=split_key(key, "gate"), windows=window_candidates,
        gate_params=gate_params, candidates=dict(gate_candidates or {}),
        train_gate=train_gate)
    clock.lap("gate training", tag)

    test, val = splits["test"], splits["validation"]
    calibrated, gate_wb = write_back(fitted, gate)
    val_fused = method_preds(scores["validation"],
                             rescore_experts(calibrated, scores["validation"], val), val, gate_wb)
    windows, window_selection = _method_windows(val_fused["preds"], val, window_candidates,
                                                selection["chosen"]["window"])
    test_cal = rescore_experts(calibrated, scores["test"], test)
    fused = method_preds(scores["test"], test_cal, test, gate_wb)
    trained = fuse(scores["test"], test, gate)["preds"]["gate"]
    metrics = E.evaluate(fused["preds"], test, window=windows)
    metrics["methods"] = list(fused["preds"])
    metrics["window_selection"] = window_selection
    metrics["gate"]["selection"] = selection
    metrics["gate"]["train_history"] = {
        "best_epoch": hist["best_epoch"], "epochs": len(hist["val_loss"])}
    # the calibration moved into the experts decides as the trained gate did
    metrics["gate"]["write_back_agreement"] = float(np.mean(trained == fused["preds"]["gate"]))
    from ivadjax import moe

    metrics["gate"]["calibration"] = moe.gate_calibration(gate)
    curves = _tradeoffs(scores["test"], fitted, test, gate, windows, tradeoff_scales,
                        gate_tradeoff_thresholds)
    metrics["tradeoff"] = curves
    metrics["tradeoff_gate_below_wta"] = E.curve_below(curves["gate"], curves["wta"])
    clock.lap("evaluation", tag)

    if held is not None:
        metrics["generalisation"] = _generalisation(
            splits, scores, fitted, experts, held, ctx, key, expert_params, fit_fns,
            gate_params, train_gate, gate_candidates=dict(gate_candidates or {}),
            window_candidates=window_candidates, wta_window=windows["wta"])
        clock.lap("generalisation", tag)

    os.makedirs(os.path.join(tmp, "plots"), exist_ok=True)
    os.makedirs(os.path.join(tmp, "expert_outputs"), exist_ok=True)
    for s in ("gate_train", "test"):
        _runs.save_expert_outputs(os.path.join(tmp, "expert_outputs", f"{s}.npz"), scores[s],
                                  splits[s])
    _plots(tmp, test, fused, gate_inputs(scores["test"]))
    R.plot_tradeoff(os.path.join(tmp, "plots", "tradeoff.png"), curves, title=task)
    names = gate_inputs(scores["test"])
    # the run's window is the deployed detector's: the gate's (export and runtime read it)
    _runs.save_run(tmp, task=task, experts=calibrated, handset=fitted, gate=gate_wb, context=ctx,
                   backbone=prep.backbone, window=windows["gate"], gate_inputs=names,
                   extra={"seed": seed, "sizes": sizes, "holdout": held, "windows": windows,
                          "gate_selection": selection["chosen"]})
    if mcap_episodes:
        from ivadjax.pipeline._recording import method_outputs, write_episode_mcaps

        paths = write_episode_mcaps(os.path.join(tmp, "mcap"), test,
                                    method_outputs(fused, window=windows["gate"]), mcap_episodes)
        metrics["mcap"] = [os.path.relpath(p, tmp) for p in paths]
    clock.lap("writing", tag)
    metrics.update(clock.metrics())
    metrics["devices"] = 1 if ctx.mesh is None else int(ctx.mesh.devices.size)
    table = _runs.write_results(tmp, task, metrics, fused["preds"])
    _runs.finish_run_dir(tmp, out_dir)
    log(table)
    log(clock.summary())
    return metrics


def _plots(folder, test, fused, names):
    from ivadjax import moe

    shown = {k: v for k, v in fused["outputs"].items() if not k.endswith("_calibrated")}
    g = fused["gate"]
    if g is not None:
        shown["gate"] = moe.ExpertOutput(score=g.prob, eps=g.prob / 0.5,
                                         pred=fused["preds"]["gate"], conf=g.prob)
    anomaly = np.asarray(test.anomaly)
    for a, kind in enumerate(test.anomaly_names):
        idx = np.flatnonzero(anomaly == a)
        if idx.size:
            R.plot_timeline(os.path.join(folder, "plots", f"{kind}.png"), test, int(idx[0]),
                            shown, g, names)


def _take_scores(scores, index) -> dict:
    """Expert scores of the episodes at ``index`` (int array over B)."""
    pick = lambda a: None if a is None else np.asarray(a)[index]  # noqa: E731
    out = {}
    for n, s in scores.items():
        out[n] = s._replace(
            output=type(s.output)(*(pick(f) for f in s.output)),
            parts={p: type(o)(*(pick(f) for f in o)) for p, o in s.parts.items()},
            groups=None if s.groups is None else {p: pick(g) for p, g in s.groups.items()})
    return out


def _generalisation(splits, scores, fitted, experts, held, ctx, key, expert_params,
                    fit_fns, gate_params, train_gate, *, gate_candidates, window_candidates,
                    wta_window):
    """Every learned part refitted without the held-out kind; tested on that kind
    plus the normal test episodes. Experts fitted on normal data only are reused, and
    so are their scores. The gate's settings (:func:`select_gate`) and the
    refitted winner-takes-all's window are chosen again on the validation episodes
    without the held-out kind, so that nothing chosen saw it."""
    learned = [n for n in experts
               if any(s not in ("demos", "calibration") for s in get_expert(n).splits)]
    keep = {s: np.flatnonzero(np.asarray(ep.anomaly) != ep.anomaly_names.index(held))
            for s, ep in splits.items() if s not in ("demos", "calibration", "test")}
    sub = {s: take_episodes(ep, keep[s]) if s in keep else ep for s, ep in splits.items()}
    refit = dict(fitted)
    if learned:
        refit.update(fit_experts(sub, learned, key=split_key(key, "experts_holdout"),
                                 context=ctx, params=expert_params, fit_fns=fit_fns))

    def rescore(split, episodes, index):
        reused = _take_scores({n: s for n, s in scores[split].items() if n not in learned},
                              index)
        new = score_experts({n: refit[n] for n in learned}, episodes, ctx)
        return {n: reused[n] if n in reused else new[n] for n in experts}

    tr = rescore("gate_train", sub["gate_train"], keep["gate_train"])
    va = rescore("validation", sub["validation"], keep["validation"])
    gate_h, _, sel_h = select_gate(tr, sub["gate_train"], va, sub["validation"],
                                   key=split_key(key, "gate_holdout"), windows=window_candidates,
                                   gate_params=dict(gate_params or {}),
                                   candidates=gate_candidates, train_gate=train_gate)
    wta_h = select_windows({"wta": fuse(va, sub["validation"], None)["preds"]["wta"]},
                           sub["validation"], window_candidates)["wta"]["chosen"]
    test = splits["test"]
    h = test.anomaly_names.index(held)
    sel = np.flatnonzero(np.isin(np.asarray(test.anomaly), [0, h]))
    test_sel = take_episodes(test, sel)
    unseen = fuse(rescore("test", test_sel, sel), test_sel, gate_h)["preds"]
    seen = {m: p[sel] for m, p in fuse(scores["test"], test, None)["preds"].items()}
    windows = {"gate_without_kind": sel_h["chosen"]["window"], "wta_without_kind": wta_h,
               "wta": wta_window}
    res = E.evaluate({"gate_without_kind": unseen["gate"], "wta_without_kind": unseen["wta"],
                      "wta": seen["wta"]}, test_sel, window=windows, offline_column=False)
    return {"held_out": held, "test_episodes": int(sel.size), "refitted": learned,
            "selection": sel_h["chosen"], **res}

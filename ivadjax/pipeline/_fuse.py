"""Fitting, scoring and fusing the registered experts.

- :func:`fit_experts`: each expert's ``fit`` on the splits it reads.
- :func:`score_experts`: each expert's ``score`` on a set of episodes.
- :func:`fit_fusion`: the learned gate on the gate-training episodes (winner-takes-all
  needs no fitting).
- :func:`fuse`: per-frame decisions of every method: the gate, winner-takes-all over
  the experts' own decisions (seed 002 eq. 11), and each expert alone.
- :func:`write_back`: the gate's learned thresholds and slopes moved into the experts
  (``calibrate``), and the gate left to apply only what an expert could not take.
- :func:`rescore_experts`: the experts' outputs under new thresholds, from their raw
  scores.
"""

from __future__ import annotations

from typing import Callable, Mapping, Optional, Sequence

import jax
import numpy as np

from ivadjax.pipeline._experts import Context, ExpertScores, check_experts, get_expert

__all__ = ["fit_experts", "score_experts", "gate_inputs", "fit_fusion", "fuse",
           "gate_features", "gate_groups", "write_back", "rescore_experts", "scaled_models",
           "method_preds"]


def fit_experts(splits: Mapping, names: Sequence[str], *, key, context: Context,
                params: Optional[Mapping[str, Mapping]] = None,
                fit_fns: Optional[Mapping[str, Callable]] = None,
                done: Optional[Callable[[str], None]] = None) -> dict:
    """Fits the experts ``names`` (registry order) on ``splits``.

    Args:
        splits: ``{split: Episodes}``.
        names: expert names.
        key: PRNG key; expert ``i`` of the registry gets ``fold_in(key, i)``.
        context: the shared ``Context``.
        params: per expert, keyword arguments of its ``fit``.
        fit_fns: per expert, a replacement of its ``fit`` (the command line passes
            the gin-configured ones).
        done: called with each expert's name once it is fitted (a run times its
            stages with it).

    Returns:
        ``{name: model}`` in registry order.
    """
    names = check_experts(names)
    params = dict(params or {})
    fit_fns = dict(fit_fns or {})
    out = {}
    for i, name in enumerate(names):
        spec = get_expert(name)
        missing = [s for s in spec.splits if s not in splits]
        if missing:
            raise ValueError(f"expert {name!r} needs the split(s) {missing}; have {list(splits)}")
        fit = fit_fns.get(name, spec.fit)
        out[name] = fit(splits, key=jax.random.fold_in(key, i), context=context,
                        **dict(params.get(name, {})))
        if done is not None:
            done(name)
    return out


def score_experts(models: Mapping, episodes, context: Context) -> dict:
    """``{name: ExpertScores}`` of every fitted expert on ``episodes``."""
    return {name: get_expert(name).score(m, episodes, context=context)
            for name, m in models.items()}


def gate_inputs(scores: Mapping[str, ExpertScores]) -> tuple:
    """Names of the gate's inputs: every part of every expert, in registry order."""
    return tuple(p for s in scores.values() for p in s.parts)


def gate_features(scores: Mapping[str, ExpertScores], names: Sequence[str]) -> np.ndarray:
    """The gate's input ``eps [B, T, E]`` in the order ``names``."""
    parts = {p: o for s in scores.values() for p, o in s.parts.items()}
    missing = [n for n in names if n not in parts]
    if missing:
        raise ValueError(f"the experts give no gate input(s) {missing}; they give {list(parts)}")
    return np.stack([np.asarray(parts[n].eps, np.float32) for n in names], axis=-1)


def gate_groups(scores: Mapping[str, ExpertScores], names: Sequence[str]):
    """``(groups [B, T, E], num_groups [E], alpha_index [E])`` of the gate's inputs:
    the threshold group of every frame, and one slope per expert."""
    owner = {p: (i, s) for i, s in enumerate(scores.values()) for p in s.parts}
    shape = np.shape(owner[names[0]][1].parts[names[0]].eps)
    groups = np.stack([owner[n][1].group_of(n, shape) for n in names], axis=-1)
    num = tuple(owner[n][1].groups_in(n) for n in names)
    experts = [owner[n][0] for n in names]
    rank = {e: j for j, e in enumerate(dict.fromkeys(experts))}
    return groups, num, tuple(rank[e] for e in experts)


def _accepts(fn, name: str) -> bool:
    import inspect

    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def fit_fusion(scores: Mapping[str, ExpertScores], episodes, *, key,
               train_gate: Optional[Callable] = None, **gate_params):
    """Trains the learned gate on the experts' outputs over ``episodes``.

    Args:
        scores: ``score_experts`` on the gate-training episodes.
        episodes: those episodes (labels, phase, skill).
        key: PRNG key.
        train_gate: replacement for ``ivadjax.moe.train_gate`` (gin-configured).
        **gate_params: keyword arguments of ``train_gate``.

    Returns:
        ``(gate, history)``.
    """
    from ivadjax import moe

    train_gate = train_gate or moe.train_gate
    if "progress" not in gate_params and _accepts(train_gate, "progress"):
        gate_params["progress"] = "gate"
    names = gate_inputs(scores)
    groups, num_groups, alpha_index = gate_groups(scores, names)
    return train_gate(gate_features(scores, names), episodes.label, episodes.phase,
                      episodes.skill, key=key, expert_names=names,
                      num_skills=len(episodes.skill_names), groups=groups,
                      num_groups=num_groups, alpha_index=alpha_index, **gate_params)


def fuse(scores: Mapping[str, ExpertScores], episodes, gate=None,
         names: Optional[Sequence[str]] = None) -> dict:
    """Raw per-frame decisions of every method.

    Returns:
        ``{"outputs": {expert: ExpertOutput}, "parts": {input: ExpertOutput},
        "gate": GateOutput or None, "preds": {method: [B, T] bool}}``; methods in the
        order ``gate`` (if given), ``wta``, then the experts.
    """
    from ivadjax import moe

    outputs = {n: s.output for n, s in scores.items()}
    parts = {p: o for s in scores.values() for p, o in s.parts.items()}
    preds = {}
    g_out = None
    if gate is not None:
        names = tuple(names or gate.expert_names)
        groups, _, _ = gate_groups(scores, names)
        g_out = moe.gate_predict(gate, gate_features(scores, names), episodes.phase,
                                 episodes.skill, groups)
        preds["gate"] = np.asarray(g_out.pred)
    wta, _ = moe.winner_takes_all(list(outputs.values()))
    preds["wta"] = np.asarray(wta)
    preds.update({n: np.asarray(o.pred) for n, o in outputs.items()})
    return {"outputs": outputs, "parts": parts, "gate": g_out, "preds": preds}


def write_back(models: Mapping, gate) -> tuple:
    """Moves the gate's learned calibration into the experts.

    Each expert with a ``calibrate`` takes, for each of its parts, the gate's learned
    threshold scale per group and its learned slope; the returned gate no longer
    scales those parts (its scale there is 1), so that the calibrated experts with
    that gate decide exactly as the hand-set experts with the trained gate. Parts of
    experts without ``calibrate`` (the stage classifier) keep their scale in the gate.

    Returns:
        ``(calibrated models, gate)``.
    """
    import jax.numpy as jnp

    from ivadjax import moe

    cal = moe.gate_calibration(gate)
    names = list(gate.expert_names)
    out = dict(models)
    moved = []
    for name, model in models.items():
        spec = get_expert(name)
        mine = [p for p in names if _owner(p, name)]
        if spec.calibrate is None or not mine:
            continue
        scales = {p: np.asarray(cal[p]["threshold_scale"], np.float32) for p in mine}
        out[name] = spec.calibrate(model, scales, cal[mine[0]]["alpha"])
        moved += mine
    log_scale = gate.params["log_scale"]
    keep = jnp.asarray([n not in moved for n in names])[:, None]
    new_gate = gate.replace(params={**gate.params,
                                    "log_scale": jnp.where(keep, log_scale, 0.0)})
    return out, new_gate


def _owner(part: str, expert: str) -> bool:
    return part == expert or part.startswith(f"{expert}_")


def rescore_experts(models: Mapping, scores: Mapping[str, ExpertScores], episodes) -> dict:
    """``scores`` recomputed under ``models``' thresholds (experts with ``rescore``)."""
    return {n: (get_expert(n).rescore(models[n], s, episodes)
                if get_expert(n).rescore is not None else s) for n, s in scores.items()}


def scaled_models(models: Mapping, scores: Mapping[str, ExpertScores], scale: float) -> dict:
    """Every threshold of every calibratable expert multiplied by ``scale``."""
    out = dict(models)
    for n, s in scores.items():
        spec = get_expert(n)
        if spec.calibrate is not None:
            out[n] = spec.calibrate(models[n], {p: np.full(s.groups_in(p), scale, np.float32)
                                                for p in s.parts}, None)
    return out


def method_preds(hand: Mapping[str, ExpertScores], calibrated: Mapping[str, ExpertScores],
                 episodes, gate=None) -> dict:
    """Every method's decisions, with the paper's hand-set and the learned thresholds.

    Args:
        hand: expert scores under the hand-set thresholds (eqs. 4 and 9-10).
        calibrated: the same under the learned thresholds (:func:`write_back`).
        episodes: the episodes.
        gate: the written-back gate (it reads the calibrated scores).

    Returns:
        ``{"preds": {method: [B, T]}, "gate": GateOutput, "outputs": {...}}`` with
        methods ``gate``, ``wta``, ``wta_calibrated``, then per expert ``NAME`` and,
        for experts with learned thresholds, ``NAME_calibrated``.
    """
    h = fuse(hand, episodes)
    c = fuse(calibrated, episodes, gate)
    preds = {}
    if gate is not None:
        preds["gate"] = c["preds"]["gate"]
    preds["wta"] = h["preds"]["wta"]
    preds["wta_calibrated"] = c["preds"]["wta"]
    outputs = {}
    for n in hand:
        preds[n] = h["preds"][n]
        outputs[n] = h["outputs"][n]
        if get_expert(n).calibrate is not None:
            preds[f"{n}_calibrated"] = c["preds"][n]
            outputs[f"{n}_calibrated"] = c["outputs"][n]
    return {"preds": preds, "gate": c["gate"], "outputs": outputs}

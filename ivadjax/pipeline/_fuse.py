"""Fitting, scoring and fusing the registered experts.

- :func:`fit_experts`: each expert's ``fit`` on the splits it reads.
- :func:`score_experts`: each expert's ``score`` on a set of episodes.
- :func:`fit_fusion`: the learned gate on the gate-training episodes (winner-takes-all
  needs no fitting).
- :func:`fuse`: per-frame decisions of every method: the gate, winner-takes-all over
  the experts' own decisions (seed 002 eq. 11), and each expert alone.
"""

from __future__ import annotations

from typing import Callable, Mapping, Optional, Sequence

import jax
import numpy as np

from ivadjax.pipeline._experts import Context, ExpertScores, check_experts, get_expert

__all__ = ["fit_experts", "score_experts", "gate_inputs", "fit_fusion", "fuse",
           "gate_features"]


def fit_experts(splits: Mapping, names: Sequence[str], *, key, context: Context,
                params: Optional[Mapping[str, Mapping]] = None,
                fit_fns: Optional[Mapping[str, Callable]] = None) -> dict:
    """Fits the experts ``names`` (registry order) on ``splits``.

    Args:
        splits: ``{split: Episodes}``.
        names: expert names.
        key: PRNG key; expert ``i`` of the registry gets ``fold_in(key, i)``.
        context: the shared ``Context``.
        params: per expert, keyword arguments of its ``fit``.
        fit_fns: per expert, a replacement of its ``fit`` (the command line passes
            the gin-configured ones).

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
    names = gate_inputs(scores)
    return train_gate(gate_features(scores, names), episodes.label, episodes.phase,
                      episodes.skill, key=key, expert_names=names,
                      num_skills=len(episodes.skill_names), **gate_params)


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
        g_out = moe.gate_predict(gate, gate_features(scores, names), episodes.phase,
                                 episodes.skill)
        preds["gate"] = np.asarray(g_out.pred)
    wta, _ = moe.winner_takes_all(list(outputs.values()))
    preds["wta"] = np.asarray(wta)
    preds.update({n: np.asarray(o.pred) for n, o in outputs.items()})
    return {"outputs": outputs, "parts": parts, "gate": g_out, "preds": preds}

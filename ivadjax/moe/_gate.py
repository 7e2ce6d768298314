"""The learned gate: a causal mixture of calibrated experts, trained end to end.

Seed 002 fuses experts by winner-takes-all (eq. 11) with hand-set thresholds and
confidence slopes. Here every expert e keeps its own score ``eps_e`` (its distance
relative to its threshold) and gets two learned calibration parameters, a threshold
scale ``s_e`` and a slope ``alpha_e``:

    eps'_e = eps_e / s_e
    p_e    = sigmoid(alpha_e (eps'_e - 1))          calibrated anomaly probability
    c_e    = sigmoid(alpha_e |eps'_e - 1|)          confidence, as eq. 5

A causal temporal network (``CausalGateNet``, ``ivadjax/moe/_gate_net.py``) reads
``[log eps'_e, p_e, c_e]`` of all experts, the phase and the skill, and outputs
mixture weights ``w_e(t)``; the fused anomaly probability is

    p(t) = sum_e w_e(t) p_e(t)

so the weights say which expert drove an alarm. The frame-wise binary cross-entropy
of ``p`` is minimised with optax over vmapped episodes; its gradient reaches the
network and every ``s_e`` and ``alpha_e``, so thresholds are learned, not hand-set.

Online, ``gate_stream_step`` runs the same network frame by frame over a window of
the last ``receptive_field`` frames (state ``GateStream``), with the same outputs.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ivadjax._checks import (as_float_array, check_array, check_key, check_positive_int,
                             check_range, is_concrete)
from ivadjax.moe._gate_net import CausalGateNet

__all__ = ["Gate", "GateOutput", "GateStream", "train_gate", "gate_predict",
           "gate_calibration", "onset_weights", "gate_stream_init", "gate_stream_step"]

_EPS = 1e-6


@flax.struct.dataclass
class Gate:
    """A trained gate (pytree).

    Attributes:
        params: ``{"net": network params, "log_scale": [E], "log_alpha": [E]}``.
        expert_names: static names of the E experts, in input order.
        num_skills: static S (skill one-hot width).
        hidden, kernel, layers: static network sizes.
    """

    params: dict
    expert_names: tuple = flax.struct.field(pytree_node=False, default=())
    num_skills: int = flax.struct.field(pytree_node=False, default=1)
    hidden: int = flax.struct.field(pytree_node=False, default=16)
    kernel: int = flax.struct.field(pytree_node=False, default=4)
    layers: int = flax.struct.field(pytree_node=False, default=2)

    @property
    def net(self) -> CausalGateNet:
        return CausalGateNet(num_experts=len(self.expert_names), hidden=self.hidden,
                             kernel=self.kernel, layers=self.layers)


class GateOutput(NamedTuple):
    """Gate results per frame.

    Attributes:
        prob: ``[B, T]`` fused anomaly probability.
        pred: ``[B, T]`` ``prob > 0.5``.
        weights: ``[B, T, E]`` mixture weights over experts.
        expert_prob: ``[B, T, E]`` calibrated per-expert probabilities ``p_e``.
    """

    prob: jax.Array
    pred: jax.Array
    weights: jax.Array
    expert_prob: jax.Array


def _calibrate(eps, log_scale, log_alpha):
    e = jnp.maximum(eps, 0.0) * jnp.exp(-log_scale)
    alpha = jnp.exp(log_alpha)
    return e, jax.nn.sigmoid(alpha * (e - 1.0)), jax.nn.sigmoid(alpha * jnp.abs(e - 1.0))


def _forward(params, net: CausalGateNet, eps, phase, skill, num_skills: int, valid=None):
    """eps ``[B, T, E]``, phase ``[B, T]``, skill ``[B, T]`` -> (prob, weights, p_e)."""
    e, p, c = _calibrate(eps, params["log_scale"], params["log_alpha"])
    feats = jnp.concatenate([jnp.log(e + 1e-3), p, c, phase[..., None],
                             jax.nn.one_hot(skill, num_skills, dtype=eps.dtype)], axis=-1)
    weights = jax.nn.softmax(net.apply(params["net"], feats, valid), axis=-1)
    return jnp.sum(weights * p, axis=-1), weights, p


def _bce(prob, label, mask, pos_weight):
    prob = jnp.clip(prob, _EPS, 1.0 - _EPS)
    y = label.astype(prob.dtype)
    loss = -(pos_weight * y * jnp.log(prob) + (1.0 - y) * jnp.log1p(-prob))
    return jnp.sum(loss * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def _check_inputs(eps, phase, skill, num_skills, label=None):
    eps = as_float_array("eps", eps, rank=3)
    b, t, _ = eps.shape
    phase = as_float_array("phase", phase, rank=2)
    if phase.shape != (b, t):
        raise ValueError(f"phase must have shape {(b, t)} like eps[:, :, 0], got "
                         f"{tuple(phase.shape)}")
    skill = check_array("skill", jnp.asarray(skill))
    if skill.shape != (b, t) or not jnp.issubdtype(skill.dtype, jnp.integer):
        raise ValueError(f"skill must be an integer array of shape {(b, t)}, got "
                         f"{skill.dtype}{tuple(skill.shape)}")
    if is_concrete(skill) and skill.size:
        lo, hi = int(jnp.min(skill)), int(jnp.max(skill))
        if lo < 0 or hi >= num_skills:
            raise ValueError(f"skill values must be in [0, {num_skills}), got [{lo}, {hi}]")
    if label is not None:
        label = check_array("label", jnp.asarray(label))
        if label.shape != (b, t):
            raise ValueError(f"label must have shape {(b, t)}, got {tuple(label.shape)}")
    return eps, phase, skill.astype(jnp.int32), label


def _gate_loss(params, net, data, idx, num_skills):
    eps, phase, skill, label, frame_weight, pos_weight = data
    prob, _, _ = _forward(params, net, eps[idx], phase[idx], skill[idx], num_skills)
    return _bce(prob, label[idx], frame_weight[idx], pos_weight)


def onset_weights(label, early_frames: int, early_weight: float) -> jax.Array:
    """Frame weights ``[B, T]``: ``early_weight`` on the first ``early_frames`` anomalous
    frames of each episode (from its first ground-truth frame), 1 elsewhere.

    Weighting the frames right after the onset makes a late alarm cost more than the
    same number of missed frames later on, which pushes the gate to detect early.
    """
    label = jnp.asarray(label, bool)
    t = jnp.arange(label.shape[1])[None]
    onset = jnp.where(label.any(axis=1), jnp.argmax(label, axis=1), label.shape[1])[:, None]
    early = (t >= onset) & (t < onset + early_frames)
    return jnp.where(early, early_weight, 1.0).astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("sizes", "num_skills", "n_batches", "batch_size",
                                             "optimiser"))
def _epoch(state, key, data, tr, va, *, sizes, num_skills, n_batches, batch_size, optimiser):
    """One epoch of AdamW over shuffled minibatches of training episodes (one compile
    per configuration, reused across calls), then the validation loss."""
    e, hidden, kernel, layers = sizes
    net = CausalGateNet(num_experts=e, hidden=hidden, kernel=kernel, layers=layers)
    opt = optax.adamw(optimiser[0], weight_decay=optimiser[1])
    loss_fn = lambda p, idx: _gate_loss(p, net, data, idx, num_skills)  # noqa: E731
    perm = jax.random.permutation(key, tr)[: n_batches * batch_size].reshape(n_batches, -1)

    def step(carry, idx):
        p, o = carry
        loss, g = jax.value_and_grad(loss_fn)(p, idx)
        upd, o = opt.update(g, o, p)
        return (optax.apply_updates(p, upd), o), loss

    (p, o), losses = jax.lax.scan(step, state, perm)
    return (p, o), jnp.mean(losses), loss_fn(p, va)


def train_gate(eps, label, phase, skill, *, key, expert_names: Sequence[str],
               num_skills: int, epochs: int = 200, batch_size: int = 64,
               learning_rate: float = 1e-2, val_fraction: float = 0.2, patience: int = 20,
               hidden: int = 16, kernel: int = 4, layers: int = 2, init_alpha: float = 2.0,
               pos_weight: float = 1.0, early_frames: int = 10, early_weight: float = 3.0,
               weight_decay: float = 1e-4):
    """Trains the gate and the experts' calibration on labelled episodes.

    Args:
        eps: ``[B, T, E]`` expert scores relative to their thresholds (``ExpertOutput.eps``
            of each expert, stacked on the last axis).
        label: ``[B, T]`` ground truth per frame.
        phase: ``[B, T]`` motion phase in [0, 1]; skill: ``[B, T]`` skill index.
        key: PRNG key: network init, validation split, minibatch order.
        expert_names: the E names, in the order of ``eps``.
        num_skills: S.
        epochs, batch_size, learning_rate, weight_decay: optimisation (AdamW).
        val_fraction: share of episodes held out for early stopping.
        patience: epochs without a better validation loss before stopping.
        hidden, kernel, layers: network size (see ``CausalGateNet``).
        init_alpha: initial confidence slope of every expert.
        pos_weight: weight of anomalous frames in the loss.
        early_frames, early_weight: the first ``early_frames`` anomalous frames of each
            episode weigh ``early_weight`` in the loss (see ``onset_weights``); 1 = off.

    Returns:
        ``(gate, history)``: the parameters of the best validation epoch, and a dict
        with ``train_loss`` and ``val_loss`` per epoch and ``best_epoch``.
    """
    key = check_key("key", key)
    if isinstance(expert_names, str):
        raise ValueError(f"expert_names must be a sequence of names, got the string {expert_names!r}")
    names = tuple(str(n) for n in expert_names)
    num_skills = check_positive_int("num_skills", num_skills)
    eps, phase, skill, label = _check_inputs(eps, phase, skill, num_skills, label)
    b, t, e = eps.shape
    if len(names) != e:
        raise ValueError(f"expert_names has {len(names)} names for {e} experts in eps")
    val_fraction = check_range("val_fraction", val_fraction, low=0.0, high=1.0,
                               low_open=True, high_open=True)
    n_val = max(1, int(round(b * val_fraction)))
    if b - n_val < 1:
        raise ValueError(f"need at least 2 episodes to train with a validation split, got {b}")
    epochs = check_positive_int("epochs", epochs)
    patience = check_positive_int("patience", patience)
    hidden = check_positive_int("hidden", hidden)
    kernel = check_positive_int("kernel", kernel)
    layers = check_positive_int("layers", layers)
    learning_rate = check_range("learning_rate", learning_rate, low=0.0, low_open=True)
    weight_decay = check_range("weight_decay", weight_decay, low=0.0)
    init_alpha = check_range("init_alpha", init_alpha, low=0.0, low_open=True)
    pos_weight = check_range("pos_weight", pos_weight, low=0.0, low_open=True)
    early_frames = check_positive_int("early_frames", early_frames, minimum=0)
    early_weight = check_range("early_weight", early_weight, low=0.0, low_open=True)
    batch_size = min(check_positive_int("batch_size", batch_size), b - n_val)
    label = label.astype(bool)
    k_init, k_split, k_epochs = jax.random.split(key, 3)
    order = np.asarray(jax.random.permutation(k_split, b))
    val_idx, tr_idx = order[:n_val], order[n_val:]
    net = CausalGateNet(num_experts=e, hidden=hidden, kernel=kernel, layers=layers)
    f_in = 3 * e + 1 + num_skills
    params = {"net": net.init(k_init, jnp.zeros((1, 4, f_in), eps.dtype)),
              "log_scale": jnp.zeros((e,), eps.dtype),
              "log_alpha": jnp.full((e,), math.log(init_alpha), eps.dtype)}
    n_batches = max(1, (b - n_val) // batch_size)
    static = dict(sizes=(e, hidden, kernel, layers), num_skills=num_skills,
                  n_batches=n_batches, batch_size=batch_size,
                  optimiser=(float(learning_rate), float(weight_decay)))
    data = (eps, phase, skill, label, onset_weights(label, early_frames, early_weight),
            jnp.asarray(pos_weight, eps.dtype))
    tr, va = jnp.asarray(tr_idx), jnp.asarray(val_idx)
    opt = optax.adamw(learning_rate, weight_decay=weight_decay)
    state = (params, opt.init(params))
    best, best_val, best_epoch, since = params, np.inf, -1, 0
    hist_tr, hist_val = [], []
    for i, k in enumerate(jax.random.split(k_epochs, epochs)):
        state, tr_loss, val_loss = _epoch(state, k, data, tr, va, **static)
        hist_tr.append(float(tr_loss)); hist_val.append(float(val_loss))
        if not math.isfinite(hist_val[-1]):
            raise ValueError("gate training diverged (non-finite validation loss); "
                             "lower learning_rate")
        if hist_val[-1] < best_val - 1e-6:
            best, best_val, best_epoch, since = state[0], hist_val[-1], i, 0
        else:
            since += 1
            if since >= patience:
                break
    gate = Gate(params=best, expert_names=names, num_skills=num_skills, hidden=hidden,
                kernel=kernel, layers=layers)
    return gate, {"train_loss": hist_tr, "val_loss": hist_val, "best_epoch": best_epoch}


def gate_predict(gate: Gate, eps, phase, skill) -> GateOutput:
    """Fused anomaly probability and expert weights per frame.

    Args:
        gate: a trained ``Gate``.
        eps: ``[B, T, E]`` expert scores in the order of ``gate.expert_names``.
        phase, skill: ``[B, T]``.

    Returns:
        ``GateOutput`` (``prob``, ``pred``, ``weights``, ``expert_prob``).
    """
    if not isinstance(gate, Gate):
        raise ValueError(f"gate must be a Gate (from train_gate), got {type(gate).__name__}")
    eps, phase, skill, _ = _check_inputs(eps, phase, skill, gate.num_skills)
    if eps.shape[-1] != len(gate.expert_names):
        raise ValueError(f"eps has {eps.shape[-1]} experts, the gate was trained on "
                         f"{len(gate.expert_names)}: {list(gate.expert_names)}")
    prob, w, p = _predict(gate, eps, phase, skill)
    return GateOutput(prob=prob, pred=prob > 0.5, weights=w, expert_prob=p)


@jax.jit
def _predict(gate: Gate, eps, phase, skill):
    return _forward(gate.params, gate.net, eps, phase, skill, gate.num_skills)


def gate_calibration(gate: Gate) -> dict:
    """The learned calibration per expert: ``{name: {"threshold_scale", "alpha"}}``."""
    s = np.exp(np.asarray(gate.params["log_scale"]))
    a = np.exp(np.asarray(gate.params["log_alpha"]))
    return {n: {"threshold_scale": float(s[i]), "alpha": float(a[i])}
            for i, n in enumerate(gate.expert_names)}


class GateStream(NamedTuple):
    """State of the online gate: the last R frames (R = the network's receptive field).

    Attributes:
        eps: ``[R, E]`` expert scores, oldest first.
        phase: ``[R]``; skill: ``[R]`` int32.
        valid: ``[R]`` bool, False for slots before the first frame.
    """

    eps: jax.Array
    phase: jax.Array
    skill: jax.Array
    valid: jax.Array


def gate_stream_init(gate: Gate) -> GateStream:
    """The empty state before an execution's first frame."""
    r, e = gate.net.receptive_field, len(gate.expert_names)
    return GateStream(eps=jnp.zeros((r, e), jnp.float32), phase=jnp.zeros((r,), jnp.float32),
                      skill=jnp.zeros((r,), jnp.int32), valid=jnp.zeros((r,), bool))


@jax.jit
def _stream_step(gate: Gate, state: GateStream, eps_t, phase_t, skill_t):
    push = lambda buf, x: jnp.concatenate([buf[1:], jnp.asarray(x, buf.dtype)[None]])  # noqa: E731
    state = GateStream(eps=push(state.eps, eps_t), phase=push(state.phase, phase_t),
                       skill=push(state.skill, skill_t), valid=push(state.valid, True))
    prob, w, p = _forward(gate.params, gate.net, state.eps[None], state.phase[None],
                          state.skill[None], gate.num_skills, state.valid[None])
    return state, prob[0, -1], w[0, -1]


def gate_stream_step(gate: Gate, state: GateStream, eps_t, phase_t, skill_t):
    """One frame of the gate online: the same output as ``gate_predict`` on the whole
    execution so far, from the last ``receptive_field`` frames only, in one compiled
    call with no host synchronisation (for a robot's control loop).

    Args:
        gate: a trained ``Gate``.
        state: from ``gate_stream_init`` or the previous step.
        eps_t: ``[E]`` this frame's expert scores; phase_t: scalar; skill_t: scalar int.
            Host values (Python or numpy) are checked here at no device cost; values
            already on the device are taken as they are (a skill outside
            ``[0, num_skills)`` then reads as no skill).

    Returns:
        ``(state, prob, weights)``: the new state, the fused probability (scalar) and
        the mixture weights ``[E]`` at this frame.
    """
    e = len(gate.expert_names)
    if np.shape(eps_t) != (e,) or not (isinstance(eps_t, jax.Array)
                                       or np.isfinite(np.asarray(eps_t, np.float32)).all()):
        raise ValueError(f"eps_t must be {e} finite expert scores ({list(gate.expert_names)}), "
                         f"got shape {np.shape(eps_t)}")
    if not isinstance(skill_t, jax.Array):
        if not (np.ndim(skill_t) == 0 and float(skill_t).is_integer()
                and 0 <= int(skill_t) < gate.num_skills):
            raise ValueError(f"skill_t must be an integer in [0, {gate.num_skills}), "
                             f"got {skill_t!r}")
    return _stream_step(gate, state, eps_t, phase_t, skill_t)

"""The learned gate: a causal mixture of calibrated experts, trained end to end.

Seed 002 fuses experts by winner-takes-all (eq. 11) with hand-set thresholds and
confidence slopes. Here every gate input e keeps its own score ``eps_e`` (its distance
relative to its threshold) and gets learned calibration parameters at the
granularity its expert thresholds at: a threshold scale ``s_e[g]`` per threshold
group ``g`` (for the GMR expert, one per skill and mixture component: ``g(t)`` is the
frame's skill and active component; one group for a visual threshold) and a slope
``alpha_a`` per expert (inputs of one expert, e.g. the GMR force and distance
modalities, share it, as the expert has one slope):

    eps'_e = eps_e / s_e[g_e(t)]
    p_e    = sigmoid(alpha_e (eps'_e - 1))          calibrated anomaly probability
    c_e    = sigmoid(alpha_e |eps'_e - 1|)          confidence, as eq. 5

A causal temporal network (``CausalGateNet``, ``ivadjax/moe/_gate_net.py``) reads
``[log eps'_e, p_e, c_e]`` of all experts, the phase and the skill, and outputs
mixture weights ``w_e(t)``; the fused anomaly probability is

    p(t) = sum_e w_e(t) p_e(t)

so the weights say which expert drove an alarm. The frame-wise binary cross-entropy
of ``p`` is minimised with the shared trainer (``ivadjax/_trainer.py``: AdamW, early
stopping, resumable checkpoints); its gradient reaches the network and every scale
and slope, so thresholds are learned, not hand-set. Weight decay applies to the
network only, never to the calibration. ``gate_calibration`` gives the learned
values, to be written back into the experts. ``train_gate_sweep`` trains several
settings (learning rate, initial slope, onset weight, seed) in one vmapped program.

Online, ``gate_stream_step`` runs the same network frame by frame over a window of
the last ``receptive_field`` frames (state ``GateStream``), with the same outputs.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import (as_float_array, check_array, check_int, check_key,
                             check_positive_int, check_range, is_concrete, value_range)
from ivadjax._trainer import TrainConfig, fit, init_state
from ivadjax.moe._gate_net import CausalGateNet

__all__ = ["Gate", "GateOutput", "GateStream", "train_gate", "train_gate_sweep", "SWEEPABLE",
           "gate_predict", "gate_calibration", "onset_weights", "flicker", "gate_stream_init",
           "gate_stream_step"]

_EPS = 1e-6


@flax.struct.dataclass
class Gate:
    """A trained gate (pytree).

    Attributes:
        params: ``{"net": network params, "log_scale": [E, G], "log_alpha": [A]}``.
        expert_names: static names of the E gate inputs, in input order.
        num_skills: static S (skill one-hot width).
        hidden, kernel, layers: static network sizes.
        num_groups: static threshold groups per input (``G = max(num_groups)``).
        alpha_index: static, per input the index of its slope in ``log_alpha``.
        decision_threshold: static, an alarm when the fused probability exceeds it
            (0.5 after training; a validation split may choose another).
    """

    params: dict
    expert_names: tuple = flax.struct.field(pytree_node=False, default=())
    num_skills: int = flax.struct.field(pytree_node=False, default=1)
    hidden: int = flax.struct.field(pytree_node=False, default=16)
    kernel: int = flax.struct.field(pytree_node=False, default=4)
    layers: int = flax.struct.field(pytree_node=False, default=2)
    num_groups: tuple = flax.struct.field(pytree_node=False, default=())
    alpha_index: tuple = flax.struct.field(pytree_node=False, default=())
    decision_threshold: float = flax.struct.field(pytree_node=False, default=0.5)

    @property
    def net(self) -> CausalGateNet:
        return CausalGateNet(num_experts=len(self.expert_names), hidden=self.hidden,
                             kernel=self.kernel, layers=self.layers)


class GateOutput(NamedTuple):
    """Gate results per frame.

    Attributes:
        prob: ``[B, T]`` fused anomaly probability.
        pred: ``[B, T]`` ``prob > gate.decision_threshold``.
        weights: ``[B, T, E]`` mixture weights over experts.
        expert_prob: ``[B, T, E]`` calibrated per-expert probabilities ``p_e``.
    """

    prob: jax.Array
    pred: jax.Array
    weights: jax.Array
    expert_prob: jax.Array


def _calibrate(eps, group, log_scale, log_alpha, alpha_index):
    """eps, group ``[..., E]`` -> calibrated eps', p_e, c_e ``[..., E]``."""
    # Selections as masked sums, not as indexing (log_scale[arange(E), group]): the
    # gradient of an indexing is a scatter-add of every frame of the batch into the
    # few E x G cells, which XLA:GPU runs as contended atomic updates (2 s per epoch
    # of the full run's gate on an H100); a masked sum's gradient is a reduction.
    cells = group[..., None] == jnp.arange(log_scale.shape[-1])  # [..., E, G]
    ls = jnp.sum(jnp.where(cells, log_scale, 0.0), axis=-1)  # [..., E]
    x = jnp.maximum(eps, 0.0) * jnp.exp(-ls)
    pick = np.arange(log_alpha.shape[0])[:, None] == np.asarray(alpha_index)  # [A, E]
    alpha = jnp.exp(jnp.sum(jnp.where(pick, log_alpha[:, None], 0.0), axis=0))  # [E]
    return x, jax.nn.sigmoid(alpha * (x - 1.0)), jax.nn.sigmoid(alpha * jnp.abs(x - 1.0))


def _forward(params, net: CausalGateNet, eps, group, phase, skill, num_skills: int,
             alpha_index, valid=None):
    """eps, group ``[B, T, E]``, phase, skill ``[B, T]`` -> (prob, weights, p_e)."""
    e, p, c = _calibrate(eps, group, params["log_scale"], params["log_alpha"], alpha_index)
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
        lo, hi = (int(v) for v in value_range(skill))
        if lo < 0 or hi >= num_skills:
            raise ValueError(f"skill values must be in [0, {num_skills}), got [{lo}, {hi}]")
    if label is not None:
        label = check_array("label", jnp.asarray(label))
        if label.shape != (b, t):
            raise ValueError(f"label must have shape {(b, t)}, got {tuple(label.shape)}")
    return eps, phase, skill.astype(jnp.int32), label


def _check_groups(groups, num_groups, shape):
    """Threshold groups ``[B, T, E]`` int and their counts per input (default: 1 each)."""
    e = shape[-1]
    if groups is None:
        if num_groups is not None:
            raise ValueError("num_groups needs groups (the group of every frame and input)")
        return jnp.zeros(shape, jnp.int32), (1,) * e
    groups = check_array("groups", jnp.asarray(groups))
    if tuple(groups.shape) != tuple(shape) or not jnp.issubdtype(groups.dtype, jnp.integer):
        raise ValueError(f"groups must be an integer array of shape {tuple(shape)} like eps, "
                         f"got {groups.dtype}{tuple(groups.shape)}")
    if num_groups is None or len(num_groups) != e:
        raise ValueError(f"num_groups must give the number of groups of each of the {e} "
                         f"inputs, got {num_groups!r}")
    num_groups = tuple(check_positive_int(f"num_groups[{i}]", g) for i, g in enumerate(num_groups))
    if is_concrete(groups) and groups.size:
        lo, hi = value_range(groups, axis=(0, 1))
        bad = [i for i in range(e) if lo[i] < 0 or hi[i] >= num_groups[i]]
        if bad:
            raise ValueError(f"groups of input(s) {bad} are outside [0, num_groups)")
    return groups.astype(jnp.int32), num_groups


def _check_alpha_index(alpha_index, e):
    if alpha_index is None:
        return tuple(range(e))
    idx = tuple(check_int(f"alpha_index[{i}]", a, minimum=0) for i, a in enumerate(alpha_index))
    if len(idx) != e:
        raise ValueError(f"alpha_index must give one slope index per input ({e}), got {idx}")
    if sorted(set(idx)) != list(range(len(set(idx)))):
        raise ValueError(f"alpha_index must number the slopes 0, 1, ... without gaps, got {idx}")
    return idx


def onset_weights(label, early_frames: int, early_weight, pre_onset_weight=1.0) -> jax.Array:
    """Frame weights ``[B, T]`` of the gate's loss.

    ``early_weight`` on the first ``early_frames`` anomalous frames of each episode
    (from its first ground-truth frame), ``pre_onset_weight`` on the frames before
    the onset of an episode that has one, 1 elsewhere (every frame of a normal
    episode, and the anomaly after its first ``early_frames`` frames).

    Weighting the frames right after the onset makes a late alarm cost more than the
    same number of missed frames later on, which pushes the gate to detect early.
    """
    label = jnp.asarray(label, bool)
    return _frame_weights(_onset_mask(label, early_frames), _pre_onset_mask(label),
                          early_weight, pre_onset_weight)


def _frame_weights(early, pre, early_weight, pre_onset_weight):
    return jnp.where(early, early_weight,
                     jnp.where(pre, pre_onset_weight, 1.0)).astype(jnp.float32)


def _onset_mask(label, early_frames: int):
    label = jnp.asarray(label, bool)
    t = jnp.arange(label.shape[1])[None]
    onset = jnp.where(label.any(axis=1), jnp.argmax(label, axis=1), label.shape[1])[:, None]
    return (t >= onset) & (t < onset + early_frames)


def _pre_onset_mask(label):
    """``[B, T]``: the frames before the onset of an episode that has an anomaly."""
    label = jnp.asarray(label, bool)
    t = jnp.arange(label.shape[1])[None]
    onset = jnp.where(label.any(axis=1), jnp.argmax(label, axis=1), 0)[:, None]
    return t < onset


def flicker(prob) -> jax.Array:
    """Mean squared change of the fused probability from one frame to the next.

    ``mean_t (p(t) - p(t-1))^2`` over the frames ``t >= 1`` of ``prob [B, T]``. A gate
    whose decision flips inside an anomaly needs a long majority filter to hold its
    alarm, and a long filter delays the alarm; penalising the flicker in training lets
    a shorter filter suffice. One clean rise at an onset costs at most 1 per episode.
    """
    prob = jnp.asarray(prob)
    if prob.shape[-1] < 2:
        return jnp.zeros((), prob.dtype)
    return jnp.mean(jnp.square(jnp.diff(prob, axis=-1)))


def _gate_loss(params, data, idx, static, hyper):
    """Weighted frame-wise BCE of the fused probability over episodes ``idx``, plus
    ``smooth_weight`` times its :func:`flicker`."""
    eps, group, phase, skill, label, early, pre = data
    e, hidden, kernel, layers, num_skills, alpha_index = static
    net = CausalGateNet(num_experts=e, hidden=hidden, kernel=kernel, layers=layers)
    prob, _, _ = _forward(params, net, eps[idx], group[idx], phase[idx], skill[idx], num_skills,
                          alpha_index)
    weight = _frame_weights(early[idx], pre[idx], hyper["early_weight"],
                            hyper["pre_onset_weight"])
    return (_bce(prob, label[idx], weight, hyper["pos_weight"])
            + hyper["smooth_weight"] * flicker(prob))


def _decay_mask(params):
    """Weight decay on the network only, never on the calibration."""
    return {"net": jax.tree.map(lambda _: True, params["net"]),
            "log_scale": False, "log_alpha": False}


# compiled as one program: eagerly, each initialiser's random draw compiles alone
@functools.partial(jax.jit, static_argnames=("net", "e", "g", "a", "num_skills", "dtype"))
def _init_params(key, net, e, g, a, num_skills, init_alpha, dtype=jnp.float32):
    f_in = 3 * e + 1 + num_skills
    return {"net": net.init(key, jnp.zeros((1, 4, f_in), dtype)),
            "log_scale": jnp.zeros((e, g), dtype),
            "log_alpha": jnp.full((a,), jnp.log(init_alpha), dtype)}


class _Setup(NamedTuple):
    names: tuple
    num_skills: int
    num_groups: tuple
    alpha_index: tuple
    net: CausalGateNet
    static: tuple
    data: tuple
    train_idx: np.ndarray
    val_idx: np.ndarray
    config: TrainConfig


def _setup(eps, label, phase, skill, groups, num_groups, alpha_index, *, expert_names,
           num_skills, epochs, batch_size, val_fraction, patience, hidden, kernel, layers,
           early_frames) -> _Setup:
    if isinstance(expert_names, str):
        raise ValueError(f"expert_names must be a sequence of names, got the string {expert_names!r}")
    names = tuple(str(n) for n in expert_names)
    num_skills = check_positive_int("num_skills", num_skills)
    eps, phase, skill, label = _check_inputs(eps, phase, skill, num_skills, label)
    b, t, e = eps.shape
    if len(names) != e:
        raise ValueError(f"expert_names has {len(names)} names for {e} experts in eps")
    groups, num_groups = _check_groups(groups, num_groups, eps.shape)
    alpha_index = _check_alpha_index(alpha_index, e)
    val_fraction = check_range("val_fraction", val_fraction, low=0.0, high=1.0,
                               low_open=True, high_open=True)
    n_val = max(1, int(round(b * val_fraction)))
    if b - n_val < 1:
        raise ValueError(f"need at least 2 episodes to train with a validation split, got {b}")
    hidden = check_positive_int("hidden", hidden)
    kernel = check_positive_int("kernel", kernel)
    layers = check_positive_int("layers", layers)
    early_frames = check_positive_int("early_frames", early_frames, minimum=0)
    # Validation episodes evenly spaced over the batch (simulated batches come in
    # random order): the same split for every seed of a sweep.
    val_idx = np.unique(np.round(np.linspace(0, b - 1, n_val)).astype(np.int64))
    train_idx = np.setdiff1d(np.arange(b), val_idx)
    config = TrainConfig(epochs=check_positive_int("epochs", epochs),
                         batch_size=min(check_positive_int("batch_size", batch_size),
                                        train_idx.size),
                         patience=check_positive_int("patience", patience))
    net = CausalGateNet(num_experts=e, hidden=hidden, kernel=kernel, layers=layers)
    static = (e, hidden, kernel, layers, num_skills, alpha_index)
    data = (eps, groups, phase, skill, label.astype(bool), _onset_mask(label, early_frames),
            _pre_onset_mask(label))
    return _Setup(names, num_skills, num_groups, alpha_index, net, static, data, train_idx,
                  val_idx, config)


def _point(su: _Setup, key, learning_rate, weight_decay, init_alpha, early_weight, pos_weight,
           pre_onset_weight, smooth_weight):
    """Trainer state and epoch key of one training run (vmappable over its values)."""
    k_init, k_epochs = jax.random.split(key)
    params = _init_params(k_init, su.net, len(su.names), max(su.num_groups),
                          len(set(su.alpha_index)), su.num_skills, init_alpha)
    hyper = {"early_weight": jnp.asarray(early_weight, jnp.float32),
             "pos_weight": jnp.asarray(pos_weight, jnp.float32),
             "pre_onset_weight": jnp.asarray(pre_onset_weight, jnp.float32),
             "smooth_weight": jnp.asarray(smooth_weight, jnp.float32)}
    return init_state(params, learning_rate, weight_decay, _decay_mask, hyper), k_epochs


def _gate_of(su: _Setup, params) -> "Gate":
    return Gate(params=params, expert_names=su.names, num_skills=su.num_skills,
                hidden=su.net.hidden, kernel=su.net.kernel, layers=su.net.layers,
                num_groups=su.num_groups, alpha_index=su.alpha_index)


def _history(state, hist, i=None):
    pick = (lambda a: a) if i is None else (lambda a: a[i])  # noqa: E731
    tr, va = np.asarray(pick(hist["train_loss"])), np.asarray(pick(hist["val_loss"]))
    ran = np.isfinite(va)
    return {"train_loss": tr[ran].tolist(), "val_loss": va[ran].tolist(),
            "best_epoch": int(np.asarray(pick(state.best_epoch)))}


def train_gate(eps, label, phase, skill, *, key, expert_names: Sequence[str],
               num_skills: int, groups=None, num_groups: Sequence[int] = None,
               alpha_index: Sequence[int] = None, epochs: int = 200, batch_size: int = 64,
               learning_rate: float = 1e-2, val_fraction: float = 0.2, patience: int = 20,
               hidden: int = 16, kernel: int = 4, layers: int = 2, init_alpha: float = 2.0,
               pos_weight: float = 1.0, early_frames: int = 10, early_weight: float = 3.0,
               pre_onset_weight: float = 1.0, smooth_weight: float = 0.0,
               weight_decay: float = 1e-4,
               checkpoint_dir: str = None, progress: str = None, mesh=None):
    """Trains the gate and the experts' calibration on labelled episodes.

    Args:
        eps: ``[B, T, E]`` expert scores relative to their thresholds (``ExpertOutput.eps``
            of each gate input, stacked on the last axis).
        label: ``[B, T]`` ground truth per frame.
        phase: ``[B, T]`` motion phase in [0, 1]; skill: ``[B, T]`` skill index.
        key: PRNG key: network init and minibatch order.
        expert_names: the E input names, in the order of ``eps``.
        num_skills: S.
        groups: ``[B, T, E]`` int threshold group of each frame and input (e.g. skill
            and active GMM component); ``None``: one group per input.
        num_groups: with ``groups``, the number of groups of each input.
        alpha_index: per input, which learned slope it uses (inputs of one expert
            share one); default: a slope per input.
        epochs, batch_size, learning_rate, weight_decay: optimisation (AdamW; no
            weight decay on the calibration).
        val_fraction: share of episodes (evenly spaced) held out for early stopping.
        patience: epochs without a better validation loss before stopping.
        hidden, kernel, layers: network size (see ``CausalGateNet``).
        init_alpha: initial confidence slope of every expert.
        pos_weight: weight of anomalous frames in the loss.
        early_frames, early_weight: the first ``early_frames`` anomalous frames of each
            episode weigh ``early_weight`` in the loss (see ``onset_weights``); 1 = off.
        pre_onset_weight: weight of the normal-labelled frames before the onset of an
            episode that turns anomalous (1 = as any normal frame). Below 1 the gate
            is not taught to stay silent where an expert already sees the cause of a
            coming failure (a box that is out of place before the grasp misses it);
            an alarm that starts there and lasts into the anomaly is an early
            detection, one that ends before it an early false alarm.
        smooth_weight: weight of the fused probability's :func:`flicker` in the loss
            (0 = off). Above 0 the gate learns decisions that hold from frame to
            frame, so that a shorter majority filter, and an earlier alarm, suffice.
        checkpoint_dir: write resumable checkpoints there (and resume from them).
        progress: label of a progress bar over epochs.
        mesh: train data-parallel over this mesh's devices
            (``ivadjax.parallel.make_mesh``; the batch size must be a multiple of
            their number), the same result up to float32 summation order.

    Returns:
        ``(gate, history)``: the parameters of the best validation epoch, and a dict
        with ``train_loss`` and ``val_loss`` per epoch run and ``best_epoch``.
    """
    key = check_key("key", key)
    su = _setup(eps, label, phase, skill, groups, num_groups, alpha_index,
                expert_names=expert_names, num_skills=num_skills, epochs=epochs,
                batch_size=batch_size, val_fraction=val_fraction, patience=patience,
                hidden=hidden, kernel=kernel, layers=layers, early_frames=early_frames)
    vals = _point_values(learning_rate, weight_decay, init_alpha, early_weight, pos_weight,
                         pre_onset_weight, smooth_weight)
    state, k_epochs = _point(su, key, *vals)
    state, hist = fit(_gate_loss, state, su.data, key=k_epochs, train_idx=su.train_idx,
                      val_idx=su.val_idx, config=su.config, static=su.static,
                      decay_mask=_decay_mask, checkpoint_dir=checkpoint_dir, progress=progress,
                      mesh=mesh)
    return _gate_of(su, state.best_params), _history(state, hist)


def _point_values(learning_rate, weight_decay, init_alpha, early_weight, pos_weight,
                  pre_onset_weight, smooth_weight):
    return (check_range("learning_rate", learning_rate, low=0.0, low_open=True),
            check_range("weight_decay", weight_decay, low=0.0),
            check_range("init_alpha", init_alpha, low=0.0, low_open=True),
            check_range("early_weight", early_weight, low=0.0, low_open=True),
            check_range("pos_weight", pos_weight, low=0.0, low_open=True),
            check_range("pre_onset_weight", pre_onset_weight, low=0.0),
            check_range("smooth_weight", smooth_weight, low=0.0))


#: ``train_gate`` arguments that ``train_gate_sweep`` takes one value per point of.
SWEEPABLE = ("key", "learning_rate", "weight_decay", "init_alpha", "early_weight", "pos_weight",
             "pre_onset_weight", "smooth_weight")


def train_gate_sweep(eps, label, phase, skill, *, points: Sequence[dict], **kwargs):
    """Trains one gate per point in one vmapped program.

    Args:
        eps, label, phase, skill: as :func:`train_gate` (shared by every point).
        points: per point, values of the :data:`SWEEPABLE` arguments (``key`` a PRNG
            key; the others numbers); arguments a point leaves out take ``kwargs``'s
            value or ``train_gate``'s default.
        **kwargs: the other ``train_gate`` arguments, the same for every point; with
            ``mesh``, the points are split over its devices (each trains its share on
            whole minibatches; ``ivadjax/_trainer.py``).

    Returns:
        A list of ``(gate, history)``, one per point; each equals what
        :func:`train_gate` returns for that point's arguments.
    """
    import inspect

    if not points:
        raise ValueError("points must hold at least one sweep point")
    defaults = {k: v.default for k, v in inspect.signature(train_gate).parameters.items()
                if v.default is not inspect.Parameter.empty}
    for i, pt in enumerate(points):
        unknown = sorted(set(pt) - set(SWEEPABLE))
        if unknown:
            raise ValueError(f"points[{i}] sets {unknown}, which change the program; only "
                             f"{list(SWEEPABLE)} sweep in one vmapped program")
    bad = sorted(set(kwargs) & set(SWEEPABLE) - {"key"})
    shared = {k: kwargs.pop(k) for k in bad}
    base_key = kwargs.pop("key", None)
    su = _setup(eps, label, phase, skill, kwargs.pop("groups", None),
                kwargs.pop("num_groups", None), kwargs.pop("alpha_index", None),
                **{k: kwargs.pop(k, defaults[k]) for k in (
                    "epochs", "batch_size", "val_fraction", "patience", "hidden", "kernel",
                    "layers", "early_frames")}, expert_names=kwargs.pop("expert_names"),
                num_skills=kwargs.pop("num_skills"))
    checkpoint_dir = kwargs.pop("checkpoint_dir", None)
    progress = kwargs.pop("progress", None)
    mesh = kwargs.pop("mesh", None)
    if kwargs:
        raise ValueError(f"unknown train_gate arguments {sorted(kwargs)}")
    keys, vals = [], []
    for i, pt in enumerate(points):
        get = lambda k: pt.get(k, shared.get(k, defaults[k]))  # noqa: E731
        k = pt.get("key", base_key)
        if k is None:
            raise ValueError(f"points[{i}] needs a key (or pass key=...)")
        keys.append(check_key(f"points[{i}].key", k))
        vals.append(_point_values(get("learning_rate"), get("weight_decay"), get("init_alpha"),
                                  get("early_weight"), get("pos_weight"),
                                  get("pre_onset_weight"), get("smooth_weight")))
    cols = [jnp.asarray(c, jnp.float32) for c in zip(*vals)]
    states, k_epochs = jax.vmap(lambda k, *v: _point(su, k, *v))(jnp.stack(keys), *cols)
    states, hist = fit(_gate_loss, states, su.data, key=k_epochs, train_idx=su.train_idx,
                       val_idx=su.val_idx, config=su.config, static=su.static,
                       decay_mask=_decay_mask, checkpoint_dir=checkpoint_dir, progress=progress,
                       mesh=mesh)
    out = []
    for i in range(len(points)):
        params = jax.tree.map(lambda a: a[i], states.best_params)
        out.append((_gate_of(su, params), _history(states, hist, i)))
    return out


def gate_predict(gate: Gate, eps, phase, skill, groups=None) -> GateOutput:
    """Fused anomaly probability and expert weights per frame.

    Args:
        gate: a trained ``Gate``.
        eps: ``[B, T, E]`` expert scores in the order of ``gate.expert_names``.
        phase, skill: ``[B, T]``.
        groups: ``[B, T, E]`` threshold groups, as in training (``None``: group 0).

    Returns:
        ``GateOutput`` (``prob``, ``pred``, ``weights``, ``expert_prob``).
    """
    if not isinstance(gate, Gate):
        raise ValueError(f"gate must be a Gate (from train_gate), got {type(gate).__name__}")
    eps, phase, skill, _ = _check_inputs(eps, phase, skill, gate.num_skills)
    if eps.shape[-1] != len(gate.expert_names):
        raise ValueError(f"eps has {eps.shape[-1]} experts, the gate was trained on "
                         f"{len(gate.expert_names)}: {list(gate.expert_names)}")
    if groups is None:
        groups = jnp.zeros(eps.shape, jnp.int32)
    else:
        groups, _ = _check_groups(groups, _num_groups(gate), eps.shape)
    prob, w, p = _predict(gate, eps, groups, phase, skill)
    return GateOutput(prob=prob, pred=prob > gate.decision_threshold, weights=w, expert_prob=p)


def _num_groups(gate: Gate) -> tuple:
    return gate.num_groups or (1,) * len(gate.expert_names)


def _alpha_index(gate: Gate) -> tuple:
    return gate.alpha_index or tuple(range(len(gate.expert_names)))


@jax.jit
def _predict(gate: Gate, eps, groups, phase, skill):
    return _forward(gate.params, gate.net, eps, groups, phase, skill, gate.num_skills,
                    _alpha_index(gate))


def gate_calibration(gate: Gate) -> dict:
    """The learned calibration per input:
    ``{name: {"threshold_scale": [G_e] per group, "alpha": slope}}``."""
    s = np.exp(np.asarray(gate.params["log_scale"]))
    a = np.exp(np.asarray(gate.params["log_alpha"]))
    idx = _alpha_index(gate)
    return {n: {"threshold_scale": s[i, :g].tolist(), "alpha": float(a[idx[i]])}
            for i, (n, g) in enumerate(zip(gate.expert_names, _num_groups(gate)))}


class GateStream(NamedTuple):
    """State of the online gate: the last R frames (R = the network's receptive field).

    Attributes:
        eps: ``[R, E]`` expert scores, oldest first.
        group: ``[R, E]`` int32 threshold groups.
        phase: ``[R]``; skill: ``[R]`` int32.
        valid: ``[R]`` bool, False for slots before the first frame.
    """

    eps: jax.Array
    group: jax.Array
    phase: jax.Array
    skill: jax.Array
    valid: jax.Array


def gate_stream_init(gate: Gate) -> GateStream:
    """The empty state before an execution's first frame."""
    r, e = gate.net.receptive_field, len(gate.expert_names)
    return GateStream(eps=jnp.zeros((r, e), jnp.float32), group=jnp.zeros((r, e), jnp.int32),
                      phase=jnp.zeros((r,), jnp.float32), skill=jnp.zeros((r,), jnp.int32),
                      valid=jnp.zeros((r,), bool))


@jax.jit
def _stream_step(gate: Gate, state: GateStream, eps_t, group_t, phase_t, skill_t):
    push = lambda buf, x: jnp.concatenate([buf[1:], jnp.asarray(x, buf.dtype)[None]])  # noqa: E731
    state = GateStream(eps=push(state.eps, eps_t), group=push(state.group, group_t),
                       phase=push(state.phase, phase_t), skill=push(state.skill, skill_t),
                       valid=push(state.valid, True))
    prob, w, p = _forward(gate.params, gate.net, state.eps[None], state.group[None],
                          state.phase[None], state.skill[None], gate.num_skills,
                          _alpha_index(gate), state.valid[None])
    return state, prob[0, -1], w[0, -1]


def gate_stream_step(gate: Gate, state: GateStream, eps_t, phase_t, skill_t, group_t=None):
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
        group_t: ``[E]`` int threshold groups of this frame (``None``: group 0).

    Returns:
        ``(state, prob, weights)``: the new state, the fused probability (scalar) and
        the mixture weights ``[E]`` at this frame.
    """
    e = len(gate.expert_names)
    if np.shape(eps_t) != (e,) or not (isinstance(eps_t, jax.Array)
                                       or np.isfinite(np.asarray(eps_t, np.float32)).all()):
        raise ValueError(f"eps_t must be {e} finite expert scores ({list(gate.expert_names)}), "
                         f"got shape {np.shape(eps_t)}")
    if not isinstance(phase_t, jax.Array):  # a host value, checked here (a device one is not)
        if not (np.ndim(phase_t) == 0 and np.isfinite(np.asarray(phase_t, np.float64))):
            raise ValueError(f"phase_t must be one finite number, got {phase_t!r}")
    if not isinstance(skill_t, jax.Array):
        if not (np.ndim(skill_t) == 0 and float(skill_t).is_integer()
                and 0 <= int(skill_t) < gate.num_skills):
            raise ValueError(f"skill_t must be an integer in [0, {gate.num_skills}), "
                             f"got {skill_t!r}")
    if group_t is None:
        group_t = np.zeros((e,), np.int32)
    elif not isinstance(group_t, jax.Array):
        g = np.asarray(group_t)
        if g.shape != (e,) or not np.all((g >= 0) & (g < np.asarray(_num_groups(gate)))):
            raise ValueError(f"group_t must be {e} group indices within num_groups "
                             f"{list(_num_groups(gate))}, got {group_t!r}")
    return _stream_step(gate, state, eps_t, group_t, phase_t, skill_t)

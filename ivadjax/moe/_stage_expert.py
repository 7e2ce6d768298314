"""The stage-classifier expert over episodes (seed 002 §III-C, the ConditionNet role).

A network (``ivadjax/moe/_stage.py``) maps frame + skill to {pre, effect,
unsatisfied}: a small CNN trained from scratch, or a head over a frozen pretrained
backbone's global descriptor of the frame (``encoder="backbone"``). The expected
stages ``g(s)`` follow the motion phase, and eqs. 9-10 give the prediction and
confidence. Results per camera frame are held per physics frame (``hold_frames``).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ivadjax._checks import check_episodes, check_key, check_positive_int, check_range
from ivadjax._types import Episodes, ExpertOutput
from ivadjax.moe._frames import (abstain_before_first_frame, batched, episode_frames,
                                 frame_globals, hold_frames)
from ivadjax.moe._stage import (ENCODERS, StageModel, stage_classifier_apply,
                                stage_classifier_init, stage_head_init, stage_preprocess)

__all__ = ["StageExpert", "stage_targets", "expected_stages", "fit_stage_expert",
           "stage_expert_detect", "stage_output", "check_stage_backbone"]

PRE, EFFECT, UNSATISFIED = 0, 1, 2


def expected_stages(phase, *, pre_until: float = 0.35, effect_from: float = 0.65) -> np.ndarray:
    """``g(s)`` as a mask ``[..., 3]`` over (pre, effect, unsatisfied).

    Early in a skill only ``pre`` is expected, late only ``effect``, and both in the
    transition between; ``unsatisfied`` is never expected. (Seed 002 sets this map by
    hand per skill; this is the same map for every skill, on the normalised phase.)
    """
    phase = np.asarray(phase)
    pre = phase < effect_from
    eff = phase >= pre_until
    return np.stack([pre, eff, np.zeros_like(pre)], axis=-1)


def stage_targets(phase, label, *, split: float = 0.5) -> np.ndarray:
    """Training classes per frame: ``unsatisfied`` where the ground truth is anomalous,
    else ``pre`` before ``split`` of the skill's phase and ``effect`` after."""
    phase, label = np.asarray(phase), np.asarray(label, bool)
    return np.where(label, UNSATISFIED, np.where(phase < split, PRE, EFFECT)).astype(np.int32)


@flax.struct.dataclass
class StageExpert:
    """A trained stage classifier with its input (pytree).

    Attributes:
        model: the network (``model.encoder`` says which input it reads).
        image_size: side of the CNN's input frames.
        backbone: ``(name, input_size)`` of the backbone whose global descriptors a
            ``"backbone"`` head reads; empty for the CNN.
    """

    model: StageModel
    image_size: int = flax.struct.field(pytree_node=False, default=64)
    backbone: tuple = flax.struct.field(pytree_node=False, default=())


def stage_output(probs, expected) -> ExpertOutput:
    """Eqs. 9-10 from class probabilities ``[..., 3]`` and the expected mask ``g(s)``.

    If the most probable stage is expected: no anomaly, confidence
    ``max_x O(x) / |g(s)|`` (eq. 9); otherwise anomaly, confidence the probability
    mass outside ``g(s)`` (eq. 10). ``score`` is that mass and ``eps = score / 0.5``.
    """
    return _stage_output(jnp.asarray(probs), jnp.asarray(expected, bool))


@jax.jit
def _stage_output(probs, expected) -> ExpertOutput:
    # one program per shape instead of one per array operation
    top = jnp.argmax(probs, axis=-1)
    in_set = jnp.take_along_axis(expected, top[..., None], axis=-1)[..., 0]
    outside = jnp.sum(jnp.where(expected, 0.0, probs), axis=-1)
    size = jnp.maximum(jnp.sum(expected, axis=-1), 1)
    conf = jnp.where(in_set, jnp.max(probs, axis=-1) / size, outside)
    return ExpertOutput(score=outside, eps=outside / 0.5, pred=~in_set, conf=conf)


def _backbone_id(backbone) -> tuple:
    if not callable(getattr(backbone, "extract", None)):
        raise ValueError("backbone must be an ivadjax.models.Backbone (with an extract method) "
                         f"for encoder='backbone', got {type(backbone).__name__}")
    return (str(backbone.name), int(backbone.input_size))


def _stage_inputs(episodes: Episodes, image_size: int, num_skills: int, name: str,
                  backbone=None):
    """The network's inputs ``[B * Tf, ...]`` (preprocessed frames ``[S, S, 3]``, or the
    backbone's global descriptors ``[G]`` when ``backbone`` is given), their skills,
    phases and labels ``[B, Tf]``."""
    frames, fidx = episode_frames(episodes, name)
    b, tf = frames.shape[:2]
    if backbone is not None:
        x = frame_globals(backbone, episodes, desc="stage classifier: backbone features")
        x = x.reshape(b * tf, -1)
    else:
        x = batched(lambda f: stage_preprocess(f, image_size),
                    frames.reshape((-1,) + frames.shape[2:]), 512)
    skill = np.asarray(episodes.skill)[:, fidx].reshape(-1).astype(np.int32)
    if skill.size and (skill.min() < 0 or skill.max() >= num_skills):
        raise ValueError(f"{name}.skill must hold indices in [0, {num_skills}) at the camera "
                         f"frames, got range [{skill.min()}, {skill.max()}]")
    phase = np.asarray(episodes.phase)[:, fidx]
    return x, skill, phase, np.asarray(episodes.label)[:, fidx], (b, tf)


def _stage_loss(params, data, idx, static, hyper):
    """Class-balanced cross-entropy of the stage classifier over frames ``idx``."""
    x, skill, y = data
    model = StageModel(params=params, num_skills=static[0], widths=static[1],
                       embed_dim=static[2], hidden=static[3], encoder=static[4])
    logits = stage_classifier_apply(model, x[idx], skill[idx])
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, y[idx])
    w = hyper["class_weight"][y[idx]]
    return jnp.sum(w * ce) / jnp.maximum(jnp.sum(w), 1e-12)


@jax.jit
def _stage_probs(model, xb, sb):
    return jax.nn.softmax(stage_classifier_apply(model, xb, sb))


def fit_stage_expert(episodes: Episodes, *, key, encoder: str = "cnn", backbone=None,
                     image_size: int = 64, epochs: int = 8,
                     batch_size: int = 128, learning_rate: float = 2e-3,
                     weight_decay: float = 1e-4, val_fraction: float = 0.1, patience: int = 8,
                     checkpoint_dir: str = None, progress: str = None,
                     mesh=None) -> StageExpert:
    """Trains the stage classifier on simulated successes and failures.

    With ``encoder="cnn"`` the network is a small CNN over frames resized to
    ``image_size``, trained from scratch; with ``encoder="backbone"`` it is a head
    over ``backbone``'s global descriptors of the frames (the backbone stays frozen,
    so its descriptors are computed once).

    Targets per frame are ``stage_targets(phase, label)``; the loss is class-balanced
    cross-entropy (class weights from the training frames), minimised with AdamW over
    shuffled minibatches of frames by the shared trainer (``ivadjax/_trainer.py``:
    one compiled ``lax.scan`` per epoch, early stopping on the frames of held-out
    episodes, resumable orbax checkpoints).

    Args:
        episodes: labelled episodes with uint8 camera frames and named skills.
        key: PRNG key (initialisation and minibatch order).
        encoder: ``"cnn"`` or ``"backbone"`` (:data:`ivadjax.moe.ENCODERS`).
        backbone: the ``ivadjax.models.Backbone`` of ``encoder="backbone"``;
            scoring needs the same one.
        image_size: side S of the CNN's input frames.
        epochs, batch_size: the most passes over the training frames, and frames
            per step (``>= 1``).
        learning_rate, weight_decay: AdamW settings (``> 0`` and ``>= 0``).
        val_fraction: share of the episodes (evenly spaced) whose frames decide the
            early stopping; the parameters of the best validation epoch are kept.
        patience: epochs without a better validation loss before stopping.
        checkpoint_dir: write resumable checkpoints there (and resume from them).
        progress: label of a progress bar over epochs.
        mesh: train data-parallel over this mesh's devices
            (``ivadjax.parallel.make_mesh``; ``batch_size`` a multiple of their
            number).

    Returns:
        A :class:`StageExpert`.

    Raises:
        ValueError: episodes without uint8 camera frames or skill names, skill
            indices outside ``skill_names``, a bad key, fewer than two episodes, an
            unknown encoder, no backbone for ``encoder="backbone"``, or a setting
            out of range.
    """
    from ivadjax._trainer import TrainConfig, fit, init_state

    check_episodes(episodes, frames=True)
    if not episodes.skill_names:
        raise ValueError("episodes.skill_names is empty: the stage classifier needs the skills")
    key = check_key("key", key)
    if encoder not in ENCODERS:
        raise ValueError(f"encoder must be one of {list(ENCODERS)}, got {encoder!r}")
    head = encoder == "backbone"
    bb_id = _backbone_id(backbone) if head else ()
    image_size = check_positive_int("image_size", image_size)
    config = TrainConfig(epochs=check_positive_int("epochs", epochs),
                         batch_size=check_positive_int("batch_size", batch_size),
                         patience=check_positive_int("patience", patience),
                         # XLA:CPU runs convolution gradients inside a loop far slower
                         host_loop=jax.default_backend() == "cpu" and not head)
    learning_rate = check_range("learning_rate", learning_rate, low=0.0, low_open=True)
    weight_decay = check_range("weight_decay", weight_decay, low=0.0)
    val_fraction = check_range("val_fraction", val_fraction, low=0.0, high=1.0,
                               low_open=True, high_open=True)

    num_skills = len(episodes.skill_names)
    x, skill, phase, label, (b, tf) = _stage_inputs(episodes, image_size, num_skills,
                                                    "episodes", backbone if head else None)
    if b < 2:
        raise ValueError(f"episodes must hold at least 2 episodes (training and early "
                         f"stopping), got {b}")
    y = stage_targets(phase, label).reshape(-1)
    # held-out episodes evenly spaced over the batch; their frames validate
    val_ep = np.unique(np.round(np.linspace(0, b - 1, max(1, int(round(b * val_fraction)))))
                       .astype(np.int64))
    is_val = np.zeros(b, bool)
    is_val[val_ep] = True
    is_val = np.repeat(is_val, tf)
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    counts = np.bincount(y[train_idx], minlength=3).astype(np.float32)
    cw = np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / 3, 0.0).astype(np.float32)
    k_init, k_shuffle = jax.random.split(key)
    if head:
        model = stage_head_init(k_init, num_skills, x.shape[-1])
    else:
        model = stage_classifier_init(k_init, num_skills, image_size=image_size)
    state = init_state(model.params, learning_rate, weight_decay,
                       hyper={"class_weight": jnp.asarray(cw)})
    data = (jnp.asarray(x), jnp.asarray(skill), jnp.asarray(y))
    static = (model.num_skills, model.widths, model.embed_dim, model.hidden, model.encoder)
    state, _ = fit(_stage_loss, state, data, key=k_shuffle, train_idx=train_idx,
                   val_idx=val_idx, config=config, static=static,
                   checkpoint_dir=checkpoint_dir, progress=progress, mesh=mesh)
    return StageExpert(model=model.replace(params=state.best_params), image_size=image_size,
                       backbone=bb_id)


def check_stage_backbone(expert: StageExpert, backbone) -> None:
    """For a ``"backbone"`` head: ``backbone`` is the one it was trained on (same name
    and input size).

    Raises:
        ValueError: ``backbone`` is None, not a backbone, or another one.
    """
    if backbone is None:
        raise ValueError(f"backbone is needed: this stage classifier reads the global "
                         f"descriptors of backbone {tuple(expert.backbone)}")
    if _backbone_id(backbone) != tuple(expert.backbone):
        raise ValueError(f"backbone must be the one the stage classifier was trained on, "
                         f"{tuple(expert.backbone)} (name, input size), got "
                         f"{_backbone_id(backbone)}")


def stage_expert_detect(expert: StageExpert, episodes: Episodes, backbone=None) -> ExpertOutput:
    """Eqs. 9-10 per camera frame, held per physics frame: ``[B, T]``.

    Args:
        expert: from :func:`fit_stage_expert`.
        episodes: episodes with uint8 camera frames.
        backbone: for a ``"backbone"`` head, the backbone it was trained on (same
            name and input size); ignored by the CNN.
    """
    if not isinstance(expert, StageExpert):
        raise ValueError(f"expert must be a StageExpert (from fit_stage_expert), got "
                         f"{type(expert).__name__}")
    if expert.model.encoder == "backbone":
        check_stage_backbone(expert, backbone)
    else:
        backbone = None
    x, skill, phase, _, (b, tf) = _stage_inputs(episodes, expert.image_size,
                                                expert.model.num_skills, "episodes", backbone)
    # not padded: XLA:CPU's convolution rounds differently at another batch size, and
    # the stage probabilities feed every later choice of the run
    probs = batched(lambda xb, sb: _stage_probs(expert.model, xb, sb), (x, skill), 512,
                    pad=False).reshape(b, tf, 3)
    out = stage_output(probs, expected_stages(phase))
    fidx = np.asarray(episodes.frame_index)
    held = ExpertOutput(*(jnp.asarray(hold_frames(np.asarray(f), fidx, episodes.num_steps))
                          for f in out))
    return abstain_before_first_frame(held, fidx, episodes.num_steps)

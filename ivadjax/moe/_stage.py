"""Learned stage classifier network: frame + skill -> {pre, effect, unsatisfied} (seed 002, §III-C).

Two image encoders, one head design. ``encoder="cnn"``: a small CNN, trained with
the head, embeds a low-resolution camera frame (:class:`StageClassifier`).
``encoder="backbone"``: the frame is embedded by a pretrained backbone
(``ivadjax.models``, frozen; the one the visual k-NN expert searches with), and only
the head is trained on its global descriptor (:class:`StageHead`). ConditionNet
(seed 002's [8]) also builds on pretrained encoders; with tens of training
episodes the frozen features generalise where a CNN from scratch does not. Either
way a learned embedding of the skill index is concatenated to the image features,
and an MLP gives logits over the three stages. The expected stage set ``g(s)`` for the motion
phase is applied by the stage expert (``ivadjax/moe/_stage_expert.py``), which
trains this network; this module only classifies.

Example:
    >>> import jax, numpy as np
    >>> model = stage_classifier_init(jax.random.PRNGKey(0), num_skills=4)
    >>> frames = np.zeros((8, 64, 64, 3), np.uint8)
    >>> logits = stage_classifier_apply(model, stage_preprocess(frames), np.zeros(8, np.int32))
    >>> logits.shape
    (8, 3)
"""

from __future__ import annotations

from typing import Any, Sequence, Tuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import check_array, check_key, check_positive_int, is_concrete, value_range
from ivadjax.models._features import check_images

__all__ = ["STAGES", "ENCODERS", "StageClassifier", "StageHead", "StageModel",
           "stage_classifier_init", "stage_head_init", "stage_classifier_apply",
           "stage_preprocess"]

STAGES: Tuple[str, str, str] = ("pre", "effect", "unsatisfied")
ENCODERS: Tuple[str, str] = ("cnn", "backbone")


class StageClassifier(nn.Module):
    """CNN over a frame, conditioned on the skill index.

    Attributes:
        num_skills: number of skills (embedding rows).
        widths: channels of the stride-2 convolution stages.
        embed_dim: size of the skill embedding.
        hidden: width of the MLP head.
        num_stages: number of output classes (3: pre, effect, unsatisfied).
    """

    num_skills: int
    widths: Sequence[int] = (16, 32, 64, 64)
    embed_dim: int = 16
    hidden: int = 64
    num_stages: int = len(STAGES)

    @nn.compact
    def __call__(self, frames: jax.Array, skill: jax.Array) -> jax.Array:
        """Logits of the stage.

        Args:
            frames: ``[B, H, W, 3]`` float32 in [0, 1] (see :func:`stage_preprocess`).
            skill: ``[B]`` int32 skill indices in ``[0, num_skills)``.

        Returns:
            ``[B, num_stages]`` logits.
        """
        x = frames * 2.0 - 1.0
        for i, w in enumerate(self.widths):
            x = nn.Conv(w, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)), name=f"conv{i}")(x)
            # LayerNorm over channels: no batch statistics, so apply stays a pure
            # function of (params, inputs) in training and inference alike.
            x = nn.gelu(nn.LayerNorm(name=f"norm{i}")(x))
        feat = x.mean(axis=(1, 2))  # [B, widths[-1]]
        return _skill_head(self, feat, skill)


def _skill_head(module: nn.Module, feat: jax.Array, skill: jax.Array) -> jax.Array:
    """The MLP both stage networks end in, called inside ``module``'s compact
    ``__call__`` (its submodules ``skill_embed``, ``fc1``, ``skill_gate``, ``fc2``).

    ``h = gelu(W1 [feat, e] + b1) * (1 + Wg e + bg)``, logits ``W2 h + b2``, with
    ``e`` the skill's embedding: the FiLM-style gate lets a frame mean different
    stages per skill. ``feat [B, D]``, ``skill [B]`` -> ``[B, num_stages]``.
    """
    emb = nn.Embed(module.num_skills, module.embed_dim, name="skill_embed")(skill)  # [B, E]
    h = nn.gelu(nn.Dense(module.hidden, name="fc1")(jnp.concatenate([feat, emb], axis=-1)))
    gate = nn.Dense(module.hidden, name="skill_gate")(emb)
    return nn.Dense(module.num_stages, name="fc2")(h * (1.0 + gate))


class StageHead(nn.Module):
    """The stage head over a frozen backbone's global descriptor, conditioned on the skill.

    Attributes:
        num_skills: number of skills (embedding rows).
        embed_dim: size of the skill embedding.
        hidden: width of the MLP head.
        num_stages: number of output classes (3: pre, effect, unsatisfied).
    """

    num_skills: int
    embed_dim: int = 16
    hidden: int = 128
    num_stages: int = len(STAGES)

    @nn.compact
    def __call__(self, features: jax.Array, skill: jax.Array) -> jax.Array:
        """Logits of the stage.

        Args:
            features: ``[B, G]`` float32 global descriptors (unit L2 norm, as
                ``Backbone.extract`` gives them).
            skill: ``[B]`` int32 skill indices in ``[0, num_skills)``.

        Returns:
            ``[B, num_stages]`` logits.
        """
        # unit-norm rows have entries of about 1/sqrt(G): scaled to about unit size
        return _skill_head(self, features * jnp.sqrt(jnp.float32(features.shape[-1])), skill)


def _check(frames, skill, num_skills=None):
    check_array("frames", frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must have shape [B, H, W, 3], got {tuple(frames.shape)}")
    _check_skill(frames, skill, num_skills)


def _check_skill(x, skill, num_skills):
    check_array("skill", skill)
    if skill.ndim != 1 or skill.shape[0] != x.shape[0]:
        raise ValueError(f"skill must have shape [B] = [{x.shape[0]}], got {tuple(skill.shape)}")
    if not jnp.issubdtype(skill.dtype, jnp.integer):
        raise ValueError(f"skill must be integer skill indices, got dtype {skill.dtype}")
    if num_skills is not None and is_concrete(skill) and skill.size:
        lo, hi = (int(v) for v in value_range(skill))
        if lo < 0 or hi >= num_skills:
            raise ValueError(f"skill indices must be in [0, {num_skills}), got range [{lo}, {hi}]")


def stage_preprocess(frames_uint8, size: int = 64) -> jax.Array:
    """uint8 ``[B, H, W, 3]`` -> float32 ``[B, size, size, 3]`` in [0, 1] (bilinear, antialiased)."""
    frames_uint8 = jnp.asarray(check_images(frames_uint8, "frames_uint8"))
    size = check_positive_int("size", size)
    x = frames_uint8.astype(jnp.float32) / 255.0
    if x.shape[1:3] != (size, size):
        x = jax.image.resize(x, (x.shape[0], size, size, 3), "bilinear")
    return x


@flax.struct.dataclass
class StageModel:
    """Parameters and static configuration of a stage network (a pytree).

    ``jax.grad`` of a loss of :func:`stage_classifier_apply` with respect to a
    ``StageModel`` gives a ``StageModel`` of gradients; optimise ``.params``.

    Attributes:
        params: flax parameters (``conv*``, ``norm*`` for the CNN; ``skill_embed``,
            ``fc1``, ``skill_gate``, ``fc2`` for both).
        num_skills, widths, embed_dim, hidden: static module configuration
            (``widths`` empty for the backbone head).
        encoder: ``"cnn"`` (:class:`StageClassifier` over frames) or ``"backbone"``
            (:class:`StageHead` over a backbone's global descriptors).
    """

    params: Any
    num_skills: int = flax.struct.field(pytree_node=False)
    widths: Tuple[int, ...] = flax.struct.field(pytree_node=False, default=(16, 32, 64, 64))
    embed_dim: int = flax.struct.field(pytree_node=False, default=16)
    hidden: int = flax.struct.field(pytree_node=False, default=64)
    encoder: str = flax.struct.field(pytree_node=False, default="cnn")

    @property
    def module(self) -> nn.Module:
        if self.encoder == "backbone":
            return StageHead(self.num_skills, self.embed_dim, self.hidden)
        return StageClassifier(self.num_skills, self.widths, self.embed_dim, self.hidden)


def stage_classifier_init(key: jax.Array, num_skills: int, *, image_size: int = 64,
                          widths: Sequence[int] = (16, 32, 64, 64), embed_dim: int = 16,
                          hidden: int = 64) -> StageModel:
    """Initial :class:`StageModel`.

    Args:
        key: PRNG key.
        num_skills: number of skills.
        image_size: frame size used to build the parameters (any size works at apply time).
        widths, embed_dim, hidden: :class:`StageClassifier` sizes.

    Returns:
        A :class:`StageModel`.
    """
    key = check_key("key", key)
    model = StageModel(params=None, num_skills=check_positive_int("num_skills", num_skills),
                       widths=tuple(check_positive_int(f"widths[{i}]", w) for i, w in enumerate(widths)),
                       embed_dim=check_positive_int("embed_dim", embed_dim),
                       hidden=check_positive_int("hidden", hidden))
    image_size = check_positive_int("image_size", image_size)
    frames = jnp.zeros((1, image_size, image_size, 3), jnp.float32)
    template = jax.eval_shape(model.module.init, key, frames, jnp.zeros((1,), jnp.int32))["params"]
    return model.replace(params=_init_like(template, key))


def stage_head_init(key: jax.Array, num_skills: int, feature_dim: int, *, embed_dim: int = 16,
                    hidden: int = 128) -> StageModel:
    """Initial :class:`StageModel` of the head over backbone descriptors (:class:`StageHead`).

    Args:
        key: PRNG key.
        num_skills: number of skills.
        feature_dim: size G of the backbone's global descriptor.
        embed_dim, hidden: :class:`StageHead` sizes.

    Returns:
        A :class:`StageModel` with ``encoder="backbone"``.
    """
    key = check_key("key", key)
    model = StageModel(params=None, num_skills=check_positive_int("num_skills", num_skills),
                       widths=(), embed_dim=check_positive_int("embed_dim", embed_dim),
                       hidden=check_positive_int("hidden", hidden), encoder="backbone")
    g = check_positive_int("feature_dim", feature_dim)
    template = jax.eval_shape(model.module.init, key, jnp.zeros((1, g), jnp.float32),
                              jnp.zeros((1,), jnp.int32))["params"]
    return model.replace(params=_init_like(template, key))


def _init_like(template, key: jax.Array):
    """Flax's default initialisation (LeCun-normal kernels and embeddings over their
    fan-in, zero biases, unit norm scales) from one normal draw.

    Equivalent in distribution to ``module.init``, which compiles a threefry
    program per parameter and takes 10-20 s on a 2-core CPU; this takes well under one.
    """
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    total = sum(int(np.prod(v.shape)) for _, v in leaves)
    noise = np.asarray(jax.random.normal(key, (max(total, 1),), jnp.float32))
    out, offset = [], 0
    for path, v in leaves:
        name = str(getattr(path[-1], "key", path[-1]))
        n = int(np.prod(v.shape))
        z = noise[offset:offset + n].reshape(v.shape)
        offset += n
        if name == "kernel":
            val = z / np.sqrt(np.prod(v.shape[:-1]))
        elif name == "embedding":
            val = z / np.sqrt(v.shape[-1])
        elif name == "scale":
            val = np.ones(v.shape, np.float32)
        else:  # bias
            val = np.zeros(v.shape, np.float32)
        out.append(jnp.asarray(val, v.dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def stage_classifier_apply(model: StageModel, frames: jax.Array, skill: jax.Array) -> jax.Array:
    """Stage logits of frames (or of their backbone descriptors) for the given skills.

    Args:
        model: a :class:`StageModel`.
        frames: for ``encoder="cnn"``, ``[B, H, W, 3]`` float32 in [0, 1] (see
            :func:`stage_preprocess`); for ``encoder="backbone"``, the frames' global
            descriptors ``[B, G]``.
        skill: ``[B]`` int skill indices.

    Returns:
        ``[B, 3]`` logits over :data:`STAGES`.

    Raises:
        ValueError: wrong shapes or dtype, or (for concrete numpy input) a skill
            index out of range.
    """
    if not isinstance(model, StageModel):
        raise ValueError(f"model must be a StageModel (from stage_classifier_init), got "
                         f"{type(model).__name__}")
    if model.encoder == "backbone":
        check_array("frames", frames)
        if frames.ndim != 2:
            raise ValueError(f"frames must be global descriptors [B, G] for a backbone head, "
                             f"got shape {tuple(frames.shape)}")
        _check_skill(frames, skill, model.num_skills)
    else:
        _check(frames, skill, model.num_skills)
    return model.module.apply({"params": model.params}, frames, skill)

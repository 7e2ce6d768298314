"""The GMR expert over episodes: one detector per skill, picked per frame.

Seed 002 fits one GMM per skill on a few successful executions (2 components per
skill for its box task). Here the S detectors are fitted at once with ``jax.vmap``
over skills, each skill's frames selected by sample weights, and scoring picks the
detector of each frame's skill.
"""

from __future__ import annotations

import functools
from typing import Mapping, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import is_concrete
from ivadjax._types import Episodes, ExpertOutput
from ivadjax.gmm._gmr import _condition
from ivadjax.gmm._detector import (GMRDetector, _detect_modalities, _fuse_modalities,
                                   fit_gmr_detector)

__all__ = ["SkillGMR", "fit_skill_gmr", "skill_gmr_detect", "skill_gmr_detect_modalities",
           "skill_gmr_detect_all", "fuse_modalities"]

#: Fuses per-modality outputs (fields ``[M, ...]``) as seed 002 does: anomaly if any
#: modality says so; confidence the largest among the anomalous modalities, else the
#: largest over all; ``score`` and ``eps`` of the modality furthest past its threshold.
fuse_modalities = _fuse_modalities


@flax.struct.dataclass
class SkillGMR:
    """Per-skill GMR detectors, stacked (pytree).

    Attributes:
        detectors: a ``GMRDetector`` whose leaves have a leading skill axis ``[S, ...]``.
        input_index: static feature columns used as GMR inputs (I).
        output_index: static feature columns used as outputs (O), modality dims index
            into these.
        skill_names: static names of the S skills.
        feature_names: static feature names of the training episodes.
    """

    detectors: GMRDetector  # leaves [S, ...]
    input_index: tuple = flax.struct.field(pytree_node=False, default=())
    output_index: tuple = flax.struct.field(pytree_node=False, default=())
    skill_names: tuple = flax.struct.field(pytree_node=False, default=())
    feature_names: tuple = flax.struct.field(pytree_node=False, default=())


def _columns(episodes: Episodes, names: Sequence[str], what: str) -> list[int]:
    if not names:
        raise ValueError(f"{what} must name at least one feature of {list(episodes.feature_names)}")
    return [episodes.feature_index(n) for n in names]


def fit_skill_gmr(episodes: Episodes, *, inputs: Sequence[str],
                  modalities: Mapping[str, Sequence[str]], num_components: int, key,
                  alpha: float = 1.0, threshold_quantile: float = 1.0,
                  normal_only: bool = True, **fit_kwargs) -> SkillGMR:
    """Fits one GMR detector per skill on the (normal) frames of ``episodes``.

    Args:
        episodes: training episodes ``[B, T]``; with ``normal_only`` only frames of
            episodes whose ``anomaly == 0`` are used (seed 002 trains on successes).
        inputs: feature names used as GMR inputs, e.g. the pose relative to the object.
        modalities: ``{modality: [feature names]}`` of outputs, e.g.
            ``{"force": ["force_x", "force_y", "force_z"], "distance": ["dist_contact"]}``.
        num_components: K per skill.
        key: PRNG key (split over skills).
        alpha, threshold_quantile: see ``fit_gmr_detector``.
        normal_only: train on normal episodes only.
        **fit_kwargs: passed to ``fit_gmr_detector`` (``covariance_type``, ``reg_covar``...).

    Returns:
        ``SkillGMR`` with S = ``len(episodes.skill_names)`` detectors.
    """
    in_idx = _columns(episodes, inputs, "inputs")
    if not isinstance(modalities, Mapping) or not modalities:
        raise ValueError(f"modalities must map names to feature names, got {modalities!r}")
    out_names = [n for names in modalities.values() for n in names]
    if len(set(out_names)) != len(out_names):
        raise ValueError(f"modalities name a feature twice: {out_names}")
    out_idx = _columns(episodes, out_names, "modalities")
    if set(in_idx) & set(out_idx):
        raise ValueError("a feature cannot be both a GMR input and an output")
    mods, start = {}, 0
    for name, names in modalities.items():
        mods[name] = list(range(start, start + len(names)))
        start += len(names)
    feats = np.asarray(episodes.features, np.float32)
    b, t, _ = feats.shape
    flat = feats.reshape(b * t, -1)
    skill = np.asarray(episodes.skill).reshape(-1)
    keep = np.ones(b * t, bool)
    if normal_only:
        keep = np.repeat(np.asarray(episodes.anomaly) == 0, t)
    num_skills = len(episodes.skill_names)
    if num_skills < 1:
        raise ValueError("episodes.skill_names is empty")
    weights = np.stack([(skill == s) & keep for s in range(num_skills)]).astype(np.float32)
    for s, name in enumerate(episodes.skill_names):
        if weights[s].sum() < max(num_components, 2):
            raise ValueError(f"skill {name!r} has {int(weights[s].sum())} training frames, "
                             f"fewer than num_components={num_components}")
    used = flat[:, in_idx + out_idx]
    if not np.isfinite(used[np.any(weights > 0, axis=0)]).all():
        raise ValueError("episodes.features must be finite in the GMR input and output "
                         "columns of the training frames")
    x_in, x_out = jnp.asarray(flat[:, in_idx]), jnp.asarray(flat[:, out_idx])
    # Options are checked inside (they stay concrete under vmap); data were checked above.
    fit = lambda w, k: fit_gmr_detector(  # noqa: E731
        x_in, x_out, modalities=mods, num_components=num_components, key=k, alpha=alpha,
        threshold_quantile=threshold_quantile, weights=w, **fit_kwargs)
    keys = jax.random.split(key, num_skills)
    detectors = jax.vmap(fit)(jnp.asarray(weights), keys)
    return SkillGMR(detectors=detectors, input_index=tuple(in_idx), output_index=tuple(out_idx),
                    skill_names=tuple(episodes.skill_names),
                    feature_names=tuple(episodes.feature_names))


@jax.jit
def _skill_detect_modalities(model: SkillGMR, x_in, x_out, skill):
    """Per-modality outputs ``[M, N]``, each frame scored by its skill's detector."""
    per_skill = jax.vmap(lambda det: _detect_modalities(det, x_in, x_out))(model.detectors)
    pick = lambda a: jnp.take_along_axis(a, skill[None, None], axis=0)[0]  # noqa: E731
    return ExpertOutput(*(pick(f) for f in per_skill))  # [S, M, N] -> [M, N]


def _flat_inputs(model: SkillGMR, episodes: Episodes):
    if tuple(episodes.skill_names) != model.skill_names:
        raise ValueError(f"episodes have skills {list(episodes.skill_names)}, the model "
                         f"{list(model.skill_names)}")
    if tuple(episodes.feature_names) != model.feature_names:
        raise ValueError(f"episodes have features {list(episodes.feature_names)}, the model "
                         f"was fitted on {list(model.feature_names)}")
    feats = jnp.asarray(episodes.features)
    if feats.ndim != 3 or feats.shape[-1] != len(model.feature_names):
        raise ValueError(f"episodes.features must be [B, T, {len(model.feature_names)}], "
                         f"got shape {tuple(feats.shape)}")
    finite, x_in, x_out, skill = _flatten(feats, jnp.asarray(episodes.skill),
                                          tuple(model.input_index), tuple(model.output_index))
    if is_concrete(finite) and not bool(finite):  # a tracer under the caller's jit
        raise ValueError("episodes.features must be finite")
    return x_in, x_out, skill, feats.shape[:2]


@functools.partial(jax.jit, static_argnums=(2, 3))
def _flatten(feats, skill, input_index, output_index):
    """``feats [B, T, F]`` and ``skill [B, T]`` as frames ``[B*T, ...]``, in one program:
    (all finite, x_in, x_out, skill int32)."""
    flat = feats.reshape(-1, feats.shape[-1])
    return (jnp.all(jnp.isfinite(feats)), flat[:, jnp.array(input_index)],
            flat[:, jnp.array(output_index)], skill.reshape(-1).astype(jnp.int32))


def skill_gmr_detect(model: SkillGMR, episodes: Episodes) -> ExpertOutput:
    """Scores every frame with the detector of its skill (modalities fused).

    Args:
        model: fitted ``SkillGMR``.
        episodes: ``[B, T]`` episodes with the same feature names and skills.

    Returns:
        ``ExpertOutput`` with fields ``[B, T]``.
    """
    x_in, x_out, skill, (b, t) = _flat_inputs(model, episodes)
    fused, _ = _fuse_and_shape(_skill_detect_modalities(model, x_in, x_out, skill), b, t)
    return fused


def skill_gmr_detect_modalities(model: SkillGMR, episodes: Episodes) -> dict:
    """Like ``skill_gmr_detect`` per output modality: ``{name: ExpertOutput[B, T]}``."""
    x_in, x_out, skill, (b, t) = _flat_inputs(model, episodes)
    _, each = _fuse_and_shape(_skill_detect_modalities(model, x_in, x_out, skill), b, t)
    return dict(zip(model.detectors.modality_names, each))


@functools.partial(jax.jit, static_argnums=(3, 4))
def _skill_components(model: SkillGMR, x_in, skill, b: int, t: int):
    """The active component ``k = argmax_k P(k | x_in)`` of each frame's skill ``[B, T]``."""
    def one(det):
        i = det.num_inputs
        cond = _condition(det.gmm, x_in, tuple(range(i)), tuple(range(i, i + det.num_outputs)))
        return jnp.argmax(cond.weights, axis=1).astype(jnp.int32)

    per_skill = jax.vmap(one)(model.detectors)  # [S, N]
    return jnp.take_along_axis(per_skill, skill[None], axis=0)[0].reshape(b, t)


def skill_gmr_detect_all(model: SkillGMR, episodes: Episodes):
    """The fused output, the per-modality outputs and the active components at once.

    Returns:
        ``(fused, {modality: ExpertOutput}, component)``, fields ``[B, T]``: ``fused``
        equals :func:`skill_gmr_detect`, the dict :func:`skill_gmr_detect_modalities`,
        and ``component [B, T]`` int32 is the mixture component of the frame's skill
        whose threshold ``D_max^k`` applies (eq. 4).
    """
    x_in, x_out, skill, (b, t) = _flat_inputs(model, episodes)
    fused, each = _fuse_and_shape(_skill_detect_modalities(model, x_in, x_out, skill), b, t)
    comp = _skill_components(model, x_in, skill, b, t)
    return fused, dict(zip(model.detectors.modality_names, each)), comp


@functools.partial(jax.jit, static_argnums=(1, 2))
def _fuse_and_shape(per: ExpertOutput, b: int, t: int):
    """The modalities fused and each modality's output, fields ``[M, N]`` as ``[B, T]``,
    in one program that every detect function shares (the fusion only selects among its
    inputs, so it decides the same in any program)."""
    fused = ExpertOutput(*(x.reshape(b, t) for x in _fuse_modalities(per)))
    each = tuple(ExpertOutput(*(f[m].reshape(b, t) for f in per))
                 for m in range(per.score.shape[0]))
    return fused, each

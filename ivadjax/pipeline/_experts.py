"""The one ordered registry of experts.

Each expert has a ``fit`` and a ``score`` function. Its name and its place in the
registry fix its place everywhere: the gate's inputs, winner-takes-all, the tables and
the plots. ``register_expert`` adds a user's own expert.

``fit(splits, *, key, context, **params) -> model``: ``splits`` maps split names to
``Episodes`` (see ``ivadjax/pipeline/_splits.py``); ``params`` are the expert's
hyperparameters (the command line binds them from gin).

``score(model, episodes, *, context) -> ExpertScores``: the expert's own decision
(its row in the tables, its vote in winner-takes-all) and the parts the gate reads
(for the GMR expert, one per output modality).
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence, Union

import jax.numpy as jnp
import numpy as np

from ivadjax import gmm, moe
from ivadjax._confidence import confidence
from ivadjax._types import ExpertOutput

__all__ = ["ExpertSpec", "ExpertScores", "Context", "register_expert", "expert_names",
           "get_expert", "check_experts", "needs_backbone", "DEFAULT_FEATURES",
           "task_features"]

# GMR inputs (pose of the end effector relative to the object) and output
# modalities per simulated task.
DEFAULT_FEATURES = {
    "box_grasp": {
        "inputs": ("ee_x", "ee_y", "ee_z", "ee_pitch"),
        "modalities": {"force": ("force_x", "force_y", "force_z"),
                       "distance": ("dist_contact",)},
    },
    "pour": {
        "inputs": ("ee_x", "ee_y", "ee_z", "ee_pitch"),
        "modalities": {"force": ("force_x", "force_y", "force_z"),
                       "distance": ("dist_mouth",)},
    },
}


class Context(NamedTuple):
    """What every expert may need besides its own data and parameters.

    Attributes:
        task: the task's name.
        features: ``{"inputs": names, "modalities": {name: names}}`` of the GMR expert.
        backbone: the image backbone (``ivadjax.models.Backbone``) or ``None``.
        mesh: the devices to train over (``ivadjax.parallel.make_mesh``; ``None``:
            one device). The stage classifier trains data-parallel over it.
    """

    task: str
    features: Mapping[str, Any]
    backbone: Any = None
    mesh: Any = None


class ExpertScores(NamedTuple):
    """An expert's outputs on a set of episodes, fields ``[B, T]``.

    Attributes:
        output: the expert's own decision.
        parts: ``{gate input name: ExpertOutput}``; the gate reads each part's ``eps``.
        groups: ``{part: [B, T] int}``: the threshold group of every frame (for the GMR
            expert: skill and active mixture component); ``None``: one group.
        num_groups: ``{part: G}``; ``None``: one group each.
    """

    output: ExpertOutput
    parts: Mapping[str, ExpertOutput]
    groups: Optional[Mapping[str, Any]] = None
    num_groups: Optional[Mapping[str, int]] = None

    def group_of(self, part: str, shape) -> Any:
        if self.groups is None or part not in self.groups:
            return np.zeros(shape, np.int32)
        return np.asarray(self.groups[part], np.int32)

    def groups_in(self, part: str) -> int:
        return 1 if self.num_groups is None else int(self.num_groups.get(part, 1))


class ExpertSpec(NamedTuple):
    """An expert of the registry.

    Attributes:
        name: its name in tables, plots and gate inputs.
        fit: ``(splits, *, key, context, **params) -> model``.
        score: ``(model, episodes, *, context) -> ExpertScores``.
        needs_frames: the expert reads camera frames.
        splits: the splits ``fit`` reads (a held-out anomaly kind is removed from
            those that contain anomalies).
        calibrate: ``(model, scales, alpha) -> model``: the model with each part's
            thresholds multiplied by ``scales[part]`` (``[G]``, one per group) and,
            unless ``alpha`` is None, its confidence slope set to ``alpha``; ``None``
            for an expert whose decision is not a threshold (it keeps its model).
        rescore: ``(model, scores, episodes) -> ExpertScores``: the outputs the model
            gives, recomputed from the raw ``score`` fields of earlier ``scores`` (same
            values as scoring again, without running the expert again).
        accepts: the library functions whose keyword arguments ``fit`` passes on
            (unknown gin bindings are refused before a run starts); empty: anything.
        needs_backbone: the expert reads ``Context.backbone``: a bool, or
            ``(params) -> bool`` of the keyword arguments its ``fit`` is given (the
            run loads the backbone only when some expert needs it).
    """

    name: str
    fit: Callable
    score: Callable
    needs_frames: bool = False
    splits: tuple = ()
    calibrate: Optional[Callable] = None
    rescore: Optional[Callable] = None
    accepts: tuple = ()
    needs_backbone: Union[bool, Callable[[Mapping], bool]] = False


def needs_backbone(name: str, params: Optional[Mapping] = None) -> bool:
    """Whether the registered expert ``name``, fitted with ``params``, reads
    ``Context.backbone`` (:attr:`ExpertSpec.needs_backbone`)."""
    need = get_expert(name).needs_backbone
    return bool(need(dict(params or {})) if callable(need) else need)


def _thresholded(score, threshold, alpha, valid=None) -> ExpertOutput:
    """``eps = score / threshold``, anomaly above 1, eq. 5 confidence (0 where not valid)."""
    eps = jnp.asarray(score) / threshold
    out = ExpertOutput(score=jnp.asarray(score), eps=eps, pred=eps > 1.0,
                       conf=confidence(eps, alpha))
    if valid is None:
        return out
    return ExpertOutput(score=out.score, eps=jnp.where(valid, eps, 0.0), pred=out.pred & valid,
                        conf=jnp.where(valid, out.conf, 0.0))


# --- the built-in experts

def task_features(task: str, features: Optional[Mapping] = None) -> Mapping:
    """The GMR features of ``task``: ``features`` if given, else the default."""
    if features is not None:
        return features
    if task not in DEFAULT_FEATURES:
        raise ValueError(f"no default GMR features for task {task!r}; give features= "
                         f"{{'inputs': [...], 'modalities': {{...}}}}")
    return DEFAULT_FEATURES[task]


def _fit_gmr(splits, *, key, context: Context, **params):
    spec = context.features
    return gmm.fit_skill_gmr(splits["demos"], inputs=spec["inputs"],
                             modalities=spec["modalities"], key=key, **params)


def _gmr_groups(model, episodes, component):
    """Group of a frame: ``skill * K + k`` (its skill and active component)."""
    k = model.detectors.d_max.shape[-1]
    return np.asarray(episodes.skill, np.int32) * k + np.asarray(component, np.int32)


def _score_gmr(model, episodes, *, context: Context) -> ExpertScores:
    fused, per, comp = gmm.skill_gmr_detect_all(model, episodes)
    s, _, k = model.detectors.d_max.shape
    group = _gmr_groups(model, episodes, comp)
    names = [f"gmr_{m}" for m in per]
    return ExpertScores(output=fused, parts=dict(zip(names, per.values())),
                        groups={n: group for n in names}, num_groups={n: s * k for n in names})


def _calibrate_gmr(model, scales, alpha):
    det = model.detectors
    s, m, k = det.d_max.shape
    d_max = jnp.stack([det.d_max[:, i, :] * jnp.asarray(scales[f"gmr_{name}"]).reshape(s, k)
                       for i, name in enumerate(det.modality_names)], axis=1)
    new_alpha = det.alpha if alpha is None else jnp.full_like(det.alpha, alpha)
    return model.replace(detectors=det.replace(d_max=d_max, alpha=new_alpha))


def _rescore_gmr(model, scores: ExpertScores, episodes) -> ExpertScores:
    det = model.detectors
    s, m, k = det.d_max.shape
    alpha = jnp.asarray(det.alpha)[jnp.asarray(episodes.skill)]  # [B, T]
    parts = {}
    for i, name in enumerate(det.modality_names):
        part = f"gmr_{name}"
        thr = det.d_max[:, i, :].reshape(s * k)[scores.group_of(part, alpha.shape)]
        parts[part] = _thresholded(scores.parts[part].score, thr, alpha)
    fused = gmm.fuse_modalities(ExpertOutput(*(jnp.stack(f) for f in zip(*parts.values()))))
    return scores._replace(output=fused, parts=parts)


def _fit_visual_knn(splits, *, key, context: Context, **params):
    del key  # the bank and its threshold are deterministic
    return moe.fit_visual_knn(splits["demos"], splits["calibration"], context.backbone, **params)


def _score_visual_knn(model, episodes, *, context: Context) -> ExpertScores:
    out = moe.visual_knn_detect(model, context.backbone, episodes)
    return ExpertScores(output=out, parts={"visual_knn": out})


def _calibrate_visual_knn(model, scales, alpha):
    return model.replace(threshold=model.threshold * float(np.asarray(scales["visual_knn"])[0]),
                         alpha=model.alpha if alpha is None else jnp.asarray(alpha, jnp.float32))


def _rescore_visual_knn(model, scores: ExpertScores, episodes) -> ExpertScores:
    valid = jnp.asarray(moe.has_frame(episodes.frame_index, episodes.num_steps))[None]
    out = _thresholded(scores.output.score, model.threshold, model.alpha, valid)
    return scores._replace(output=out, parts={"visual_knn": out})


def _fit_stage(splits, *, key, context: Context, **params):
    params.setdefault("progress", f"{context.task} stage classifier")
    if params.get("encoder") == "backbone":
        params.setdefault("backbone", context.backbone)
    if context.mesh is not None:
        params.setdefault("mesh", context.mesh)
    return moe.fit_stage_expert(splits["stage_train"], key=key, **params)


def _score_stage(model, episodes, *, context: Context) -> ExpertScores:
    out = moe.stage_expert_detect(model, episodes, backbone=context.backbone)
    return ExpertScores(output=out, parts={"stage_classifier": out})


_REGISTRY: dict = {}


def register_expert(spec: ExpertSpec, *, overwrite: bool = False) -> None:
    """Adds an expert at the end of the registry (or replaces one, with ``overwrite``).

    Example:
        >>> from ivadjax.pipeline import ExpertScores, ExpertSpec, register_expert
        >>> def fit_force_norm(splits, *, key, context, threshold=5.0):
        ...     return threshold
        >>> def score_force_norm(threshold, episodes, *, context):
        ...     ...  # an ExpertOutput from the force columns
        >>> register_expert(ExpertSpec("force_norm", fit_force_norm, score_force_norm,
        ...                            splits=("demos",)))  # doctest: +SKIP
    """
    if not isinstance(spec, ExpertSpec):
        raise ValueError(f"spec must be an ExpertSpec, got {type(spec).__name__}")
    if not spec.name or not isinstance(spec.name, str):
        raise ValueError(f"spec.name must be a non-empty string, got {spec.name!r}")
    if not (callable(spec.fit) and callable(spec.score)):
        raise ValueError(f"spec.fit and spec.score of {spec.name!r} must be callable")
    if spec.name in _REGISTRY and not overwrite:
        raise ValueError(f"an expert named {spec.name!r} is registered already "
                         "(overwrite=True replaces it)")
    _REGISTRY[spec.name] = spec


def expert_names() -> tuple:
    """Names of the registered experts, in registry order."""
    return tuple(_REGISTRY)


def get_expert(name: str) -> ExpertSpec:
    """The registered expert ``name``."""
    if name not in _REGISTRY:
        raise ValueError(f"expert must be one of {list(_REGISTRY)}, got {name!r}")
    return _REGISTRY[name]


def check_experts(names: Sequence[str]) -> tuple:
    """``names`` as registered experts, in registry order (so the order is one list)."""
    if isinstance(names, str) or not names:
        raise ValueError(f"experts must be a non-empty list of names, got {names!r}")
    for n in names:
        get_expert(n)
    return tuple(n for n in _REGISTRY if n in set(names))


register_expert(ExpertSpec("gmr", _fit_gmr, _score_gmr, splits=("demos",),
                           calibrate=_calibrate_gmr, rescore=_rescore_gmr,
                           accepts=(gmm.fit_skill_gmr, gmm.fit_gmr_detector, gmm.fit_gmm)))
register_expert(ExpertSpec("visual_knn", _fit_visual_knn, _score_visual_knn, needs_frames=True,
                           splits=("demos", "calibration"), calibrate=_calibrate_visual_knn,
                           rescore=_rescore_visual_knn,
                           accepts=(moe.fit_visual_knn,), needs_backbone=True))
register_expert(ExpertSpec("stage_classifier", _fit_stage, _score_stage, needs_frames=True,
                           splits=("stage_train",), accepts=(moe.fit_stage_expert,),
                           needs_backbone=lambda p: p.get("encoder") == "backbone"))

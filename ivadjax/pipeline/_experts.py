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

from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import jax.numpy as jnp

from ivadjax import gmm, moe
from ivadjax._confidence import confidence
from ivadjax._types import ExpertOutput

__all__ = ["ExpertSpec", "ExpertScores", "Context", "register_expert", "expert_names",
           "get_expert", "check_experts", "rescaled_output", "DEFAULT_FEATURES",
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
    """

    task: str
    features: Mapping[str, Any]
    backbone: Any = None


class ExpertScores(NamedTuple):
    """An expert's outputs on a set of episodes, fields ``[B, T]``.

    Attributes:
        output: the expert's own decision.
        parts: ``{gate input name: ExpertOutput}``; the gate reads each part's ``eps``.
    """

    output: ExpertOutput
    parts: Mapping[str, ExpertOutput]


class ExpertSpec(NamedTuple):
    """An expert of the registry.

    Attributes:
        name: its name in tables, plots and gate inputs.
        fit: ``(splits, *, key, context, **params) -> model``.
        score: ``(model, episodes, *, context) -> ExpertScores``.
        needs_frames: the expert reads camera frames.
        splits: the splits ``fit`` reads (a held-out anomaly kind is removed from
            those that contain anomalies).
        rescale: ``(model, scores, episodes, context, scale) -> ExpertOutput``: the
            expert's own output with every threshold multiplied by ``scale`` (for the
            delay / false-alarm trade-off), or ``None`` for an expert whose decision
            is not a threshold on ``eps`` (it then keeps its output).
        accepts: the library functions whose keyword arguments ``fit`` passes on
            (unknown gin bindings are refused before a run starts); empty: anything.
    """

    name: str
    fit: Callable
    score: Callable
    needs_frames: bool = False
    splits: tuple = ()
    rescale: Optional[Callable] = None
    accepts: tuple = ()


def rescaled_output(out: ExpertOutput, alpha, scale: float) -> ExpertOutput:
    """``out`` with its threshold multiplied by ``scale``: ``eps / scale`` against 1,
    and the eq. 5 confidence of slope ``alpha`` (broadcastable to the fields)."""
    eps = jnp.asarray(out.eps) / scale
    return ExpertOutput(score=out.score, eps=eps, pred=eps > 1.0, conf=confidence(eps, alpha))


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


def _score_gmr(model, episodes, *, context: Context) -> ExpertScores:

    fused, per = gmm.skill_gmr_detect_all(model, episodes)
    return ExpertScores(output=fused, parts={f"gmr_{m}": o for m, o in per.items()})


def _rescale_gmr(model, scores: ExpertScores, episodes, context: Context, scale: float):

    alpha = jnp.asarray(model.detectors.alpha)[jnp.asarray(episodes.skill)]  # [B, T]
    parts = [rescaled_output(o, alpha, scale) for o in scores.parts.values()]
    return gmm.fuse_modalities(ExpertOutput(*(jnp.stack(f) for f in zip(*parts))))


def _fit_visual_knn(splits, *, key, context: Context, **params):

    del key  # the bank and its threshold are deterministic
    return moe.fit_visual_knn(splits["demos"], splits["calibration"], context.backbone, **params)


def _score_visual_knn(model, episodes, *, context: Context) -> ExpertScores:

    out = moe.visual_knn_detect(model, context.backbone, episodes)
    return ExpertScores(output=out, parts={"visual_knn": out})


def _rescale_visual_knn(model, scores: ExpertScores, episodes, context: Context, scale: float):
    return rescaled_output(scores.output, model.alpha, scale)


def _fit_stage(splits, *, key, context: Context, **params):

    return moe.fit_stage_expert(splits["stage_train"], key=key, **params)


def _score_stage(model, episodes, *, context: Context) -> ExpertScores:

    out = moe.stage_expert_detect(model, episodes)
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
                           rescale=_rescale_gmr,
                           accepts=(gmm.fit_skill_gmr, gmm.fit_gmr_detector, gmm.fit_gmm)))
register_expert(ExpertSpec("visual_knn", _fit_visual_knn, _score_visual_knn, needs_frames=True,
                           splits=("demos", "calibration"), rescale=_rescale_visual_knn,
                           accepts=(moe.fit_visual_knn,)))
register_expert(ExpertSpec("stage_classifier", _fit_stage, _score_stage, needs_frames=True,
                           splits=("stage_train",), accepts=(moe.fit_stage_expert,)))

"""The visual k-NN expert over episodes (seed 001 on task frames).

A memory bank of frames of successful executions; the global stage retrieves bank
frames of the same moment of the task, so the expert is phase-aware by
construction. ``eps`` is the image score over a threshold calibrated on held-out
normal frames, and the confidence is eq. 5 of seed 002 (``ivadjax/_confidence.py``).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ivadjax import knn
from ivadjax._checks import check_int, check_positive_int, check_range
from ivadjax._confidence import confidence
from ivadjax._types import Episodes, ExpertOutput
from ivadjax.moe._frames import (abstain_before_first_frame, batched, episode_frames, hold_frames,
                                 remember_globals)

__all__ = ["VisualKNN", "fit_visual_knn", "visual_knn_detect"]


@flax.struct.dataclass
class VisualKNN:
    """A calibrated two-stage k-NN expert (pytree).

    Attributes:
        bank: the ``ivadjax.knn.Bank`` of normal frames.
        threshold: ``[]`` image score at ``eps = 1``.
        alpha: ``[]`` confidence slope (as eq. 5).
        k, top_images, refine: static search settings (see ``ivadjax.knn.score``).
    """

    bank: object
    threshold: jax.Array
    alpha: jax.Array
    k: int = flax.struct.field(pytree_node=False, default=10)
    top_images: int = flax.struct.field(pytree_node=False, default=10)
    refine: int = flax.struct.field(pytree_node=False, default=3)


def _check_backbone(backbone) -> None:
    if not callable(getattr(backbone, "extract", None)):
        raise ValueError("backbone must be an ivadjax.models.Backbone (with an extract method), "
                         f"got {type(backbone).__name__}")


def _image_scores(model_bank, backbone, images, *, k, top_images, refine, batch,
                  desc="visual k-NN: scoring"):
    """Image scores ``[N]`` and the global descriptors ``[N, G]`` of ``images``."""
    def one(x):
        patches, glob = backbone.extract(x)
        _, s = knn.score(model_bank, patches, glob, k=k, top_images=top_images, refine=refine)
        return s, glob

    return batched(one, images, batch, desc=desc)


def fit_visual_knn(bank_episodes: Episodes, calib_episodes: Episodes, backbone, *,
                   k: int = 10, top_images: int = 10, refine: int = 3,
                   threshold_quantile: float = 1.0, alpha: float = 2.0,
                   batch_size: int = 32) -> VisualKNN:
    """Builds the bank from normal frames and calibrates the threshold on others.

    Args:
        bank_episodes: normal episodes whose frames form the memory bank.
        calib_episodes: other normal episodes; the threshold is the
            ``threshold_quantile`` of their image scores (1.0 = the maximum).
        backbone: an ``ivadjax.models.Backbone``.
        k, top_images, refine: two-stage search settings (``k, top_images >= 1``,
            ``refine >= 0``).
        threshold_quantile: in [0, 1].
        alpha: confidence slope, ``>= 0``.
        batch_size: images per backbone call.

    Returns:
        A :class:`VisualKNN`.

    Raises:
        ValueError: episodes without uint8 camera frames, a backbone without
            ``extract``, or a setting out of range.
    """
    bframes, _ = episode_frames(bank_episodes, "bank_episodes")
    cframes, _ = episode_frames(calib_episodes, "calib_episodes")
    _check_backbone(backbone)
    k = check_positive_int("k", k)
    top_images = check_positive_int("top_images", top_images)
    refine = check_int("refine", refine, minimum=0)
    threshold_quantile = check_range("threshold_quantile", threshold_quantile, low=0.0, high=1.0)
    alpha = check_range("alpha", alpha, low=0.0)
    batch_size = check_positive_int("batch_size", batch_size)

    images = bframes.reshape((-1,) + bframes.shape[2:])
    patches, glob = batched(lambda x: tuple(backbone.extract(x)), images, batch_size,
                            desc="visual k-NN: bank features")
    bank = knn.build_bank(patches, glob)
    cal, _ = _image_scores(bank, backbone, cframes.reshape((-1,) + cframes.shape[2:]), k=k,
                        top_images=top_images, refine=refine, batch=batch_size,
                        desc="visual k-NN: calibration")
    thr = float(np.quantile(cal, threshold_quantile))
    return VisualKNN(bank=bank, threshold=jnp.asarray(max(thr, 1e-6), jnp.float32),
                     alpha=jnp.asarray(alpha, jnp.float32), k=k, top_images=top_images,
                     refine=refine)


def visual_knn_detect(model: VisualKNN, backbone, episodes: Episodes,
                      batch_size: int = 32) -> ExpertOutput:
    """Scores every camera frame and holds the result per physics frame: ``[B, T]``."""
    if not isinstance(model, VisualKNN):
        raise ValueError(f"model must be a VisualKNN (from fit_visual_knn), got {type(model).__name__}")
    frames, fidx = episode_frames(episodes)
    _check_backbone(backbone)
    batch_size = check_positive_int("batch_size", batch_size)
    b, tf = frames.shape[:2]
    s, glob = _image_scores(model.bank, backbone, frames.reshape((-1,) + frames.shape[2:]),
                            k=model.k, top_images=model.top_images, refine=model.refine,
                            batch=batch_size)
    s = s.reshape(b, tf)
    remember_globals(backbone, episodes, glob.reshape(b, tf, -1))  # for the stage head
    score = jnp.asarray(hold_frames(s, fidx, episodes.num_steps))
    eps = score / model.threshold
    out = ExpertOutput(score=score, eps=eps, pred=eps > 1.0, conf=confidence(eps, model.alpha))
    return abstain_before_first_frame(out, fidx, episodes.num_steps)

"""Frame-by-frame scoring with fixed shapes: compile once, call per frame."""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax.knn._bank import Bank
from ivadjax.knn._score import _finish, _two_stage_single, check_score_args
from ivadjax.knn._search import default_chunks, knn_core, l2_normalize

__all__ = ["StreamScorer", "make_stream_scorer"]


class StreamScorer(NamedTuple):
    """A jitted single-frame scorer bound to a bank.

    Call it as ``scorer(patches, global_feature) -> (map, image_score)`` with
    ``patches`` ``[P, C]`` or ``[h, w, C]`` and ``global_feature`` ``[G]``; the map is
    ``[h, w]`` (or ``image_size``). Shapes are fixed when the scorer is made, so
    the first call compiles and every later call reuses that executable.

    Attributes:
        bank: the bank, passed to the compiled function as an argument (not
            baked in as a constant).
        step: the jitted ``(bank, patches [P, C] or [h, w, C], global [G]) -> (map, score)``.
        num_patches: static ``P``.
        channels: static ``C``.
        global_dim: static ``G``.
    """

    bank: Bank
    step: Callable
    num_patches: int
    channels: int
    global_dim: int

    def __call__(self, patches, global_feature):
        # Shapes are checked on the host and every conversion happens inside the
        # compiled step: no eager device operation per frame.
        shape, gshape = np.shape(patches), np.shape(global_feature)
        if len(shape) < 2 or shape[-1] != self.channels or int(np.prod(shape[:-1])) != self.num_patches:
            raise ValueError(
                f"patches must have {self.num_patches} patches of C={self.channels}, got shape {shape}"
            )
        if gshape != (self.global_dim,):
            raise ValueError(f"global_feature must be [G={self.global_dim}], got shape {gshape}")
        return self.step(self.bank, patches, global_feature)


def make_stream_scorer(
    bank: Bank,
    *,
    k: int = 10,
    top_images: int = 10,
    refine: int = 3,
    grid: Optional[Tuple[int, int]] = None,
    mode: str = "two_stage",
    image_size: Optional[Tuple[int, int]] = None,
) -> StreamScorer:
    """Single-frame form of :func:`ivadjax.knn.score` for a camera stream.

    Same arguments and equation as :func:`~ivadjax.knn.score`, for one frame at a
    time. NaN features are not checked per frame (that would synchronise the
    host): they give a NaN score.

    Returns:
        A :class:`StreamScorer`.

    Example:
        >>> scorer = make_stream_scorer(bank, k=10, top_images=10)   # doctest: +SKIP
        >>> for patches, g in frames:                                   # doctest: +SKIP
        ...     heatmap, s = scorer(patches, g)
    """
    p = bank.patches_per_image
    if grid is None and bank.grid is not None:
        grid = bank.grid
    dummy = jax.ShapeDtypeStruct((1, p, bank.channels), jnp.float32)
    gdum = jax.ShapeDtypeStruct((1, bank.global_features.shape[1]), jnp.float32)
    _, grid, k, top_images = check_score_args(
        bank, dummy, gdum, k=k, top_images=top_images, refine=refine, grid=grid, mode=mode
    )
    if image_size is not None:
        image_size = (int(image_size[0]), int(image_size[1]))
    refine = int(refine)

    def one(bank_, q, g):
        q = jnp.reshape(jnp.asarray(q, jnp.float32), (p, bank.channels))
        g = jnp.asarray(g, jnp.float32)
        if mode == "two_stage":
            ps = _two_stage_single(bank_.patches, bank_.global_features, q, g, k=k, top_images=top_images)
        else:
            keys = bank_.patchcore_keys()
            qc, mc = default_chunks(q.shape[0], keys.shape[0], q.shape[1])
            sims, _ = knn_core(l2_normalize(q), keys, k, chunk_size=mc, query_chunk=qc, normalized=True)
            ps = 1.0 - jnp.mean(sims, axis=-1)
        maps, s = _finish(ps[None], grid, refine, image_size)
        return maps[0], s[0]

    return StreamScorer(
        bank=bank,
        step=jax.jit(one),
        num_patches=p,
        channels=bank.channels,
        global_dim=int(bank.global_features.shape[1]),
    )

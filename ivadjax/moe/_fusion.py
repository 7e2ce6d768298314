"""Fixed fusion rules over expert outputs.

Seed 002 (§III-D, eq. 11) fuses its two experts by winner-takes-all on confidence:

    P = P_GMM  if C_GMM > C_VLM,   P_VLM  if C_VLM >= C_GMM

i.e. ties go to the visual expert. ``winner_takes_all`` generalises this to E experts
in a given order: the most confident expert decides, and ties go to the expert that
comes later in the sequence (so ``[gmr, visual]`` reproduces eq. 11 exactly).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import is_concrete
from ivadjax._types import ExpertOutput

__all__ = ["winner_takes_all", "winner_index", "stack_outputs"]


def stack_outputs(outputs: Sequence[ExpertOutput]) -> ExpertOutput:
    """Stacks E expert outputs with fields ``[...]`` into one with fields ``[..., E]``."""
    outputs = list(outputs)
    if not outputs:
        raise ValueError("outputs must hold at least one ExpertOutput")
    shape = jnp.shape(outputs[0].pred)
    for i, o in enumerate(outputs):
        for name, f in zip(ExpertOutput._fields, o):
            if jnp.shape(f) != shape:
                raise ValueError(f"outputs[{i}].{name} has shape {jnp.shape(f)}, expected "
                                 f"{shape} like outputs[0].pred")
    return ExpertOutput(*(jnp.stack([jnp.asarray(o[i]) for o in outputs], axis=-1)
                          for i in range(4)))


def winner_takes_all(outputs: Sequence[ExpertOutput]):
    """Eq. 11: the prediction of the most confident expert.

    Args:
        outputs: E expert outputs, fields of equal shape ``[B, T]`` (or ``[N]``); ties
            in confidence go to the expert that comes later. Confidences must not be
            NaN: concrete ones are checked; under a caller's jit a NaN confidence never
            wins (a frame where every expert's is NaN keeps NaN).

    Returns:
        ``(pred, conf)``: the winner's prediction and confidence, each ``[B, T]``.

    Raises:
        ValueError: the outputs differ in shape, there are none, or a concrete
            confidence is NaN (``argmax`` would let it win every frame it appears in).

    Example:
        >>> pred, conf = winner_takes_all([gmr_out, visual_out])  # eq. 11
    """
    pred, conf, _ = _checked_winner(outputs)
    return pred, conf


def winner_index(outputs: Sequence[ExpertOutput]) -> jax.Array:
    """Which expert decides each frame under eq. 11: int32 ``[B, T]`` indices into
    ``outputs`` (the same rule, ties and checks as :func:`winner_takes_all`)."""
    return _checked_winner(outputs)[2]


def _checked_winner(outputs):
    s = stack_outputs(outputs)
    pred, conf, winner, nan = _winner(s.pred, s.conf)
    if is_concrete(nan) and bool(nan.any()):
        raise ValueError(f"outputs[{int(np.argmax(np.asarray(nan)))}].conf holds NaN: a NaN "
                         "confidence cannot be ranked against the other experts'")
    return pred, conf, winner


@jax.jit
def _winner(pred: jax.Array, conf: jax.Array):
    """``[..., E]`` stacked fields -> the winner's ``pred`` and ``conf`` ``[...]``, its
    index ``[...]``, and ``[E]`` whether each expert's confidence holds NaN (one
    program per shape)."""
    nan = jnp.isnan(conf)
    # Reversed argmax picks the last of equal maxima: ties to the later expert. NaN
    # ranks below every number (jnp.argmax would pick it first).
    ranked = jnp.where(nan, -jnp.inf, conf)
    winner = conf.shape[-1] - 1 - jnp.argmax(jnp.flip(ranked, axis=-1), axis=-1)
    take = lambda a: jnp.take_along_axis(a, winner[..., None], axis=-1)[..., 0]  # noqa: E731
    return (take(pred).astype(bool), take(conf), winner.astype(jnp.int32),
            nan.reshape(-1, conf.shape[-1]).any(axis=0))

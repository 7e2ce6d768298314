"""Camera frames of episodes, shared by the visual experts.

Camera frames come at a lower rate than physics (``Episodes.frame_index`` says at
which frame each was taken); an expert's per-image result is held until the next
image (:func:`hold_frames`), so the decision at frame t uses no later image.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ivadjax._checks import check_episodes
from ivadjax._types import Episodes

__all__ = ["hold_frames", "episode_frames", "batched"]


def episode_frames(episodes: Episodes, name: str = "episodes"):
    """Checked camera frames of ``episodes``.

    Args:
        episodes: ``Episodes`` with ``frames`` and ``frame_index``.
        name: the argument's name, for messages.

    Returns:
        ``(frames uint8 [B, Tf, H, W, 3], frame_index [Tf])`` as numpy arrays.

    Raises:
        ValueError: not ``Episodes``, inconsistent shapes, no frames (simulate with
            ``rollout(..., render=True)``), or frames that are not uint8.
    """
    check_episodes(episodes, name=name, frames=True)
    frames = np.asarray(episodes.frames)
    if frames.dtype != np.uint8:
        raise ValueError(f"{name}.frames must be uint8 [B, Tf, H, W, 3], got dtype {frames.dtype}")
    return frames, np.asarray(episodes.frame_index)


def hold_frames(values, frame_index, num_steps: int) -> np.ndarray:
    """Per-image values ``[B, Tf, ...]`` to per-step values ``[B, T, ...]``.

    Step t takes the latest image with ``frame_index <= t`` (the first image before
    any was taken), so the result is causal.
    """
    values = np.asarray(values)
    idx = np.searchsorted(np.asarray(frame_index), np.arange(num_steps), side="right") - 1
    return values[:, np.clip(idx, 0, values.shape[1] - 1)]


def batched(fn: Callable, x, batch: int) -> np.ndarray:
    """``fn`` over ``x`` in slices of ``batch`` rows, concatenated on the host."""
    return np.concatenate([np.asarray(fn(x[i:i + batch])) for i in range(0, len(x), batch)])

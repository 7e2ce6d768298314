"""Camera frames of episodes, shared by the visual experts.

Camera frames come at a lower rate than physics (``Episodes.frame_index`` says at
which frame each was taken); an expert's per-image result is held until the next
image (:func:`hold_frames`), so the decision at frame t uses no later image. Before
the first image a visual expert abstains (:func:`abstain_before_first_frame`).

Both visual experts can read one backbone's global descriptors of the same frames
(:func:`frame_globals`); the descriptors that one computes are kept for the other
(a few recent frame arrays, by identity), so the backbone runs once per frame.
"""

from __future__ import annotations

import collections
import weakref
from typing import Callable

import numpy as np

from ivadjax._checks import check_episodes
from ivadjax._types import Episodes

__all__ = ["hold_frames", "has_frame", "abstain_before_first_frame", "episode_frames",
           "batched", "frame_globals", "remember_globals", "carry_globals"]

# id(episodes.frames) -> (weakref to that array, the backbone, globals [B, Tf, G])
_GLOBALS: "collections.OrderedDict" = collections.OrderedDict()
_KEEP = 8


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


def hold_frames(values, frame_index, num_steps: int, fill=0) -> np.ndarray:
    """Per-image values ``[B, Tf, ...]`` to per-step values ``[B, T, ...]``.

    Step t takes the latest image with ``frame_index <= t``; steps before the first
    image get ``fill`` (no image has been taken yet, and a later one must not be
    used), so the result is causal.
    """
    values = np.asarray(values)
    idx = np.searchsorted(np.asarray(frame_index), np.arange(num_steps), side="right") - 1
    out = values[:, np.clip(idx, 0, values.shape[1] - 1)]
    out[:, idx < 0] = fill
    return out


def has_frame(frame_index, num_steps: int) -> np.ndarray:
    """``[T]`` bool: a camera frame has been taken at or before step t."""
    return np.arange(num_steps) >= np.asarray(frame_index)[0]


def abstain_before_first_frame(out, frame_index, num_steps: int):
    """An ``ExpertOutput [B, T]`` that abstains before the first camera frame:
    score and eps 0, no anomaly, confidence 0 (so winner-takes-all follows the others)."""
    import jax.numpy as jnp

    ok = jnp.asarray(has_frame(frame_index, num_steps))[None]
    return type(out)(score=jnp.where(ok, out.score, 0.0), eps=jnp.where(ok, out.eps, 0.0),
                     pred=jnp.asarray(out.pred) & ok, conf=jnp.where(ok, out.conf, 0.0))


def _padded_rows(m: int, n: int, batch: int) -> int:
    """Rows a slice of ``m`` rows (of ``n`` in all) is padded to: ``batch`` when the
    input fills at least one batch, else the next power of two."""
    return batch if n >= batch else min(batch, 1 << max(m - 1, 0).bit_length())


def batched(fn: Callable, x, batch: int, desc: str = None, pad: bool = True) -> np.ndarray:
    """``fn`` over ``x`` in slices of ``batch`` rows, concatenated on the host (a tqdm
    progress bar over the rows when ``desc`` names it).

    ``x`` is an array or a tuple of arrays with the same number of rows (``fn`` then
    takes one slice of each). The last slice is padded, by repeating its last row, to
    ``batch`` rows (to the next power of two when all of ``x`` is shorter than one
    batch) and the padding's outputs are dropped, so a compiled ``fn`` sees one shape
    for every input of at least ``batch`` rows instead of one per remainder. ``fn``
    must treat its rows independently. ``pad=False`` passes the last slice as it is
    (one more shape for ``fn``, but every row computed at the batch it always was).
    When ``fn`` returns a tuple of arrays, each is concatenated and a tuple returned.
    """
    xs = x if isinstance(x, tuple) else (x,)
    n = len(xs[0])
    if any(len(a) != n for a in xs):
        raise ValueError(f"batched: the arrays of x must have the same number of rows, got "
                         f"{[len(a) for a in xs]}")
    starts = range(0, n, batch)
    if desc is not None:
        from tqdm.auto import tqdm
        starts = tqdm(starts, desc=desc, unit="batch", leave=False)
    outs = []
    for i in starts:
        part = [np.asarray(a[i:i + batch]) for a in xs]
        m = len(part[0])
        rows = _padded_rows(m, n, batch) if pad else m
        if rows > m:
            part = [np.concatenate([p, np.repeat(p[-1:], rows - m, axis=0)]) for p in part]
        res = fn(*part)
        outs.append(tuple(np.asarray(r)[:m] for r in res) if isinstance(res, tuple)
                    else np.asarray(res)[:m])
    if outs and isinstance(outs[0], tuple):
        return tuple(np.concatenate(c) for c in zip(*outs))
    return np.concatenate(outs)


def remember_globals(backbone, episodes: Episodes, globals_) -> None:
    """Keeps ``backbone``'s global descriptors ``[B, Tf, G]`` of ``episodes.frames``
    for :func:`frame_globals` (the latest few frame arrays; an entry goes with its
    array)."""
    frames = episodes.frames
    key = id(frames)

    def forget(ref):  # the array is gone: so is its entry (unless a newer one took the id)
        if _GLOBALS.get(key, (None,))[0] is ref:
            del _GLOBALS[key]

    try:
        ref = weakref.ref(frames, forget)
    except TypeError:  # an array type without weak references: not kept
        return
    _GLOBALS[key] = (ref, backbone, np.asarray(globals_, np.float32))
    _GLOBALS.move_to_end(key)
    while len(_GLOBALS) > _KEEP:
        _GLOBALS.popitem(last=False)


def _kept(episodes: Episodes):
    """The ``(weakref, backbone, globals)`` kept for ``episodes.frames``, or None."""
    hit = _GLOBALS.get(id(episodes.frames))
    return hit if hit is not None and hit[0]() is episodes.frames else None


def carry_globals(episodes: Episodes, subset: Episodes, index) -> None:
    """Keeps for ``subset`` (the episodes of ``episodes`` at ``index``, an int array or
    boolean mask over B) the rows of what is kept for ``episodes``, if anything."""
    hit = _kept(episodes)
    if hit is not None:
        remember_globals(hit[1], subset, hit[2][np.asarray(index)])


def frame_globals(backbone, episodes: Episodes, *, batch_size: int = 32,
                  desc: str = None) -> np.ndarray:
    """``backbone``'s global descriptors of every camera frame: float32 ``[B, Tf, G]``.

    Reuses what :func:`remember_globals` kept for the same frame array and the same
    backbone object (the visual k-NN expert's scoring keeps them), else runs
    ``backbone.extract`` over the frames in batches of ``batch_size``.
    """
    frames, _ = episode_frames(episodes)
    hit = _kept(episodes)
    if hit is not None and hit[1] is backbone:
        return hit[2]
    b, tf = frames.shape[:2]
    g = batched(lambda x: backbone.extract(x)[1], frames.reshape((-1,) + frames.shape[2:]),
                batch_size, desc=desc)
    g = g.reshape(b, tf, -1)
    remember_globals(backbone, episodes, g)
    return g

"""Per-episode timing: skill durations, the episode's timeline, and its DMP phase.

No timing prior: each episode scales every skill's nominal duration by an independent
factor ``U(1 - j, 1 + j)`` (``j = task.timing_jitter``, i.e. ``duration_jitter *
randomize``), rounded to control frames, so that the phase and skill of a frame do not
tell when an anomaly starts. Every episode has ``T = task.num_frames`` frames, the
longest possible execution; an episode whose skills end earlier holds still at the end
of its last skill (phase 1, the last skill) until frame ``T - 1``.

Anomaly onsets are drawn on the task's nominal timeline (``task.skill_frames``) and
moved onto the episode's timeline by :func:`to_episode_frame`: the same skill, the same
fraction of it. Imports nothing from the package.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["timing_key", "sample_skill_frames", "to_episode_frame", "phase_and_skill_of"]

# Folded into an episode's key for its timing, so that the draws of ``sample_episode``
# (which splits the same key) keep their streams.
_TIMING_SALT = 0x7117


def timing_key(ep_key: jax.Array) -> jax.Array:
    """The key of an episode's skill durations, derived from the episode's key."""
    return jax.random.fold_in(ep_key, _TIMING_SALT)


def sample_skill_frames(task, key: jax.Array) -> jax.Array:
    """One episode's control frames per skill, ``[S]`` int32.

    ``round(d_k (1 + j u_k) / control_dt)`` with ``u_k ~ U(-1, 1)`` independent per
    skill, kept within ``task.skill_frame_range`` (rounding).
    """
    d = jnp.asarray(task.skill_durations, jnp.float32)
    u = jax.random.uniform(key, d.shape, jnp.float32, -1.0, 1.0)
    n = jnp.round(d * (1.0 + task.timing_jitter * u) / task.control_dt).astype(jnp.int32)
    lo, hi = (jnp.asarray(r, jnp.int32) for r in zip(*task.skill_frame_range))
    return jnp.clip(n, lo, hi)


def to_episode_frame(task, frame: jax.Array, skill_frames: jax.Array) -> jax.Array:
    """Move a frame of the nominal timeline onto an episode's timeline (int32).

    A frame at local fraction ``u = (frame - start_k) / n_k`` of nominal skill ``k``
    becomes ``start'_k + floor(u n'_k)`` with the episode's ``n'`` (``skill_frames``;
    integer arithmetic, so the nominal timing maps each frame onto itself).
    Negative frames (no anomaly) stay as they are.
    """
    nominal = jnp.asarray(task.skill_frames, jnp.int32)
    ends = jnp.cumsum(nominal)
    k = jnp.minimum(jnp.sum(frame >= ends), nominal.shape[0] - 1)
    j = frame - (ends - nominal)[k]
    n = skill_frames.astype(jnp.int32)
    out = (jnp.cumsum(n) - n)[k] + (j * n[k]) // nominal[k]  # integer: exact when n = nominal
    return jnp.where(frame < 0, frame, out).astype(jnp.int32)


def phase_and_skill_of(skill_frames, num_frames: int, a_s) -> tuple[np.ndarray, np.ndarray]:
    """Normalised DMP phase and skill index per frame of episodes with given timing.

    Frame ``j`` of a skill of ``n`` frames holds the target after ``j + 1`` periods:
    ``s = exp(-a_s (j + 1) / n)`` (eq. 8) and ``phase = (1 - s) / (1 - exp(-a_s))``, 0
    at the skill's start, 1 at its last frame; frames after the last skill keep
    phase 1 and the last skill.

    Args:
        skill_frames: ``[..., S]`` int frames per skill (each at least 1).
        num_frames: ``T``, at least the sum over skills.
        a_s: phase decay per skill, a number or ``[S]``.

    Returns:
        float32 phase ``[..., T]`` and int32 skill ``[..., T]`` (numpy).
    """
    n = np.asarray(skill_frames, np.int64)
    S = n.shape[-1]
    a_s = np.broadcast_to(np.asarray(a_s, np.float64), (S,))
    ends = np.cumsum(n, axis=-1)  # [..., S]
    t = np.arange(num_frames)
    skill = (t[..., :] >= ends[..., :, None]).sum(axis=-2)  # [..., T], S after the last skill
    hold = skill >= S
    skill = np.minimum(skill, S - 1)
    start = np.take_along_axis(ends - n, skill, axis=-1)
    length = np.take_along_axis(n, skill, axis=-1)
    a = a_s[skill]
    s = np.exp(-a * (t - start + 1) / length)
    phase = np.where(hold, 1.0, (1.0 - s) / (1.0 - np.exp(-a)))
    return phase.astype(np.float32), skill.astype(np.int32)

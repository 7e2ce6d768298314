"""Discrete Dynamical Movement Primitives in JAX (seed 002, section III-C, eqs. 6-8).

Each skill is a second-order point attractor per degree of freedom, modulated by a
learned forcing term ``f(s)`` of the phase ``s``::

    tau * z' = a_z * (b_z * (g - y) - z) + f(s)        (6)
    tau * y' = z                                        (7)
    tau * s' = -a_s * s                                 (8)

The paper prints eq. 8 without the minus sign; the phase decays from ``s = 1`` at the
skill's start towards 0 (``s(tau) = exp(-a_s)``). The forcing term is a normalised
mixture of Gaussian basis functions in ``s``, gated by ``s`` so that it vanishes at
the goal::

    f(s) = s * sum_i psi_i(s) w_i / sum_i psi_i(s),   psi_i(s) = exp(-h_i (s - c_i)^2)

``fit_dmp`` learns ``w`` from one demonstration by locally weighted regression of the
target forcing term ``f_d = tau^2 y'' - a_z (b_z (g - y) - tau y')``; ``integrate_dmp``
integrates eqs. 6-7 with semi-implicit Euler steps and eq. 8 exactly. ``integrate_skills``
chains several fitted DMPs, each run for a (possibly traced) number of frames: the
duration enters as the temporal scale ``tau`` of eqs. 6-8, so a DMP fitted on a nominal
demonstration replays it faster or slower. All are pure functions of arrays and can be
``jax.vmap``-ed over episodes.
"""

from __future__ import annotations

from typing import NamedTuple

import functools
import math

import flax.struct
import jax
import jax.numpy as jnp

__all__ = ["DMP", "DMPTrajectory", "fit_dmp", "integrate_dmp", "integrate_skills", "dmp_phase"]


@flax.struct.dataclass
class DMP:
    """A fitted discrete DMP for ``D`` degrees of freedom with ``N`` basis functions.

    Attributes:
        weights: ``[N, D]`` forcing-term weights ``w_i``.
        centers: ``[N]`` basis centres ``c_i`` in phase space.
        widths: ``[N]`` basis widths ``h_i``.
        y0: ``[D]`` start of the demonstration.
        goal: ``[D]`` goal of the demonstration.
        tau: duration of the skill in seconds (static).
        a_z, b_z, a_s: gains of eqs. 6-8 (static).
    """

    weights: jax.Array  # [N, D]
    centers: jax.Array  # [N]
    widths: jax.Array  # [N]
    y0: jax.Array  # [D]
    goal: jax.Array  # [D]
    tau: float = flax.struct.field(pytree_node=False, default=1.0)
    a_z: float = flax.struct.field(pytree_node=False, default=25.0)
    b_z: float = flax.struct.field(pytree_node=False, default=6.25)
    a_s: float = flax.struct.field(pytree_node=False, default=4.0)


class DMPTrajectory(NamedTuple):
    """Output of :func:`integrate_dmp` for ``T`` frames and ``D`` dofs."""

    y: jax.Array  # [T, D] position
    yd: jax.Array  # [T, D] velocity
    s: jax.Array  # [T] phase, decaying from 1


def dmp_phase(t: jax.Array, tau: float, a_s: float) -> jax.Array:
    """Closed-form solution of eq. 8: ``s(t) = exp(-a_s t / tau)``; ``t`` any shape."""
    return jnp.exp(-a_s * t / tau)


def _basis(s: jax.Array, centers: jax.Array, widths: jax.Array) -> jax.Array:
    """Normalised basis ``psi_i(s) / sum_j psi_j(s)``; ``s`` ``[...]`` -> ``[..., N]``."""
    # Subtracting the max exponent keeps the normalisation finite for narrow bases.
    logits = -widths * (s[..., None] - centers) ** 2
    return jax.nn.softmax(logits, axis=-1)


def fit_dmp(
    demo: jax.Array,
    dt: float,
    *,
    num_basis: int = 15,
    a_z: float = 25.0,
    b_z: float | None = None,
    a_s: float = 4.0,
    reg: float = 1e-8,
) -> DMP:
    """Fit a DMP to one demonstration (locally weighted regression of eq. 6).

    Args:
        demo: ``[T, D]`` demonstrated positions sampled every ``dt`` seconds, ``T >= 3``.
        dt: sample time of ``demo`` in seconds.
        num_basis: number ``N`` of Gaussian basis functions.
        a_z: spring gain of eq. 6.
        b_z: damper gain of eq. 6; ``a_z / 4`` (critical damping) if None.
        a_s: decay of the phase (eq. 8).
        reg: ridge term of the per-basis regression.

    Returns:
        The fitted :class:`DMP` with ``tau = (T - 1) * dt``.

    Raises:
        ValueError: if ``demo`` is not 2-D with at least 3 samples, or ``dt <= 0``.
    """
    demo = jnp.asarray(demo, jnp.float32)
    if demo.ndim != 2 or demo.shape[0] < 3:
        raise ValueError(f"demo must have shape [T>=3, D], got {demo.shape}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if num_basis < 1:
        raise ValueError(f"num_basis must be >= 1, got {num_basis}")
    b_z = a_z / 4.0 if b_z is None else float(b_z)
    tau = (demo.shape[0] - 1) * dt
    weights, centers, widths = _fit(demo, float(dt), int(num_basis), float(a_z), b_z, float(a_s), float(reg))
    return DMP(weights, centers, widths, demo[0], demo[-1], tau=float(tau), a_z=float(a_z), b_z=b_z, a_s=float(a_s))


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6))
def _fit(demo, dt, num_basis, a_z, b_z, a_s, reg):
    """Jitted core of :func:`fit_dmp`: returns ``(weights, centers, widths)``."""
    T = demo.shape[0]
    tau = (T - 1) * dt
    t = jnp.arange(T) * dt
    s = dmp_phase(t, tau, a_s)  # [T]
    yd = jnp.gradient(demo, dt, axis=0)
    ydd = jnp.gradient(yd, dt, axis=0)
    goal = demo[-1]
    f_target = tau**2 * ydd - a_z * (b_z * (goal - demo) - tau * yd)  # [T, D]
    centers = jnp.exp(-a_s * jnp.linspace(0.0, 1.0, num_basis))
    widths = num_basis**1.5 / centers / a_s
    psi = jnp.exp(-widths * (s[:, None] - centers) ** 2)  # [T, N]
    # Locally weighted regression (Ijspeert et al.): per basis i, minimise
    # sum_t psi_ti (f_t - s_t w_i)^2, i.e. each basis fits f locally as s * w_i.
    num = jnp.einsum("tn,t,td->nd", psi, s, f_target)
    den = jnp.einsum("tn,t->n", psi, s * s) + reg
    return num / den[:, None], centers, widths


def forcing(dmp: DMP, s: jax.Array) -> jax.Array:
    """Forcing term ``f(s)``; ``s`` ``[...]`` -> ``[..., D]``."""
    return s[..., None] * (_basis(s, dmp.centers, dmp.widths) @ dmp.weights)


def integrate_dmp(
    dmp: DMP,
    y0: jax.Array,
    goal: jax.Array,
    num_frames: int,
    dt: float,
    *,
    substeps: int = 10,
) -> DMPTrajectory:
    """Integrate eqs. 6-8 from ``y0`` (at rest) towards ``goal``.

    Args:
        dmp: a fitted DMP for ``D`` dofs.
        y0: ``[D]`` start position.
        goal: ``[D]`` goal ``g``.
        num_frames: number ``T`` of output frames; frame ``k`` is at time ``k * dt``.
        dt: frame period in seconds.
        substeps: Euler steps per frame (the attractor is stiff: ``a_z / tau * dt``
            must stay well below 1).

    Returns:
        :class:`DMPTrajectory` with ``y``, ``yd`` ``[T, D]`` and ``s`` ``[T]``.
    """
    y0 = jnp.asarray(y0, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    if y0.shape != dmp.y0.shape or goal.shape != dmp.y0.shape:
        raise ValueError(
            f"y0 and goal must have shape {dmp.y0.shape}, got {y0.shape} and {goal.shape}"
        )
    h = dt / substeps
    tau = dmp.tau
    # Eq. 8 is linear: its exact one-step map keeps s on the closed form dmp_phase.
    decay = math.exp(-dmp.a_s * h / tau)

    def euler(carry, _):
        y, z, s = carry
        zd = (dmp.a_z * (dmp.b_z * (goal - y) - z) + forcing(dmp, s)) / tau
        z = z + h * zd
        y = y + h * z / tau
        s = s * decay
        return (y, z, s), None

    def frame(carry, _):
        out = (carry[0], carry[1] / tau, carry[2])
        carry, _ = jax.lax.scan(euler, carry, None, length=substeps)
        return carry, out

    init = (y0, jnp.zeros_like(y0), jnp.ones((), jnp.float32))
    _, (y, yd, s) = jax.lax.scan(frame, init, None, length=num_frames)
    return DMPTrajectory(y, yd, s)


def integrate_skills(
    dmps,
    y0: jax.Array,
    goals: jax.Array,
    frames: jax.Array,
    num_frames: int,
    dt: float,
    *,
    substeps: int = 10,
    goal_shift: jax.Array | None = None,
) -> jax.Array:
    """Integrate skills one after the other, each for its own number of frames.

    Skill ``k`` starts at rest (``z = 0``, ``s = 1``) where skill ``k - 1`` ended and
    runs for ``frames[k]`` frames with the temporal scale ``tau_k = frames[k] * dt``
    (eqs. 6-8 with ``tau_k`` in place of the fitted ``tau``: the same path, replayed
    over another duration). Frames after the last skill hold its final position.
    With ``frames[k]`` equal to each DMP's fitted duration this is
    :func:`integrate_dmp` per skill, chained.

    Args:
        dmps: ``S`` fitted :class:`DMP` for the same ``D`` dofs, basis size and gains.
        y0: ``[D]`` start of the first skill.
        goals: ``[S, D]`` goal of each skill.
        frames: ``[S]`` int frames per skill, each at least 1 (may be traced).
        num_frames: number ``T`` of output frames (static), at least ``sum(frames)``.
        dt: frame period in seconds.
        substeps: Euler steps per frame.
        goal_shift: optional ``[T, D]`` offset added to the active skill's goal during
            each frame (a goal that changes mid-skill), None for none.

    Returns:
        ``[T, D]`` positions, frame ``t`` holding the position after ``t + 1`` periods.
    """
    dmps = tuple(dmps)
    S = len(dmps)
    y0 = jnp.asarray(y0, jnp.float32)
    goals = jnp.asarray(goals, jnp.float32)
    if goals.shape != (S,) + y0.shape:
        raise ValueError(f"goals must have shape {(S,) + y0.shape}, got {goals.shape}")
    if jnp.shape(frames) != (S,):
        raise ValueError(f"frames must have shape ({S},), got {jnp.shape(frames)}")
    if goal_shift is None:
        goal_shift = jnp.zeros((num_frames,) + y0.shape, jnp.float32)
    elif goal_shift.shape != (num_frames,) + y0.shape:
        raise ValueError(f"goal_shift must have shape {(num_frames,) + y0.shape}, got {goal_shift.shape}")
    a_z, b_z, a_s = dmps[0].a_z, dmps[0].b_z, dmps[0].a_s
    if any((d.a_z, d.b_z, d.a_s) != (a_z, b_z, a_s) for d in dmps):
        raise ValueError("dmps must share the gains a_z, b_z, a_s")
    weights = jnp.stack([d.weights for d in dmps])  # [S, N, D]
    centers = jnp.stack([d.centers for d in dmps])  # [S, N]
    widths = jnp.stack([d.widths for d in dmps])  # [S, N]
    frames = jnp.asarray(frames, jnp.int32)
    ends = jnp.cumsum(frames)  # [S]
    starts = ends - frames
    h = dt / substeps

    def frame(carry, inputs):
        y, z, s = carry
        t, shift = inputs
        k = jnp.sum(t >= ends)  # active skill; S once every skill has ended
        active = k < S
        k = jnp.minimum(k, S - 1)
        tau = frames[k].astype(jnp.float32) * dt
        fresh = t == starts[k]  # the skill's first frame: it starts at rest
        z = jnp.where(fresh, 0.0, z)
        s = jnp.where(fresh, 1.0, s)
        goal = goals[k] + shift
        w, c, wd = weights[k], centers[k], widths[k]
        decay = jnp.exp(-a_s * h / tau)  # eq. 8, exact over one Euler step

        def euler(state, _):
            yy, zz, ss = state
            f = ss * (_basis(ss, c, wd) @ w)
            zz = zz + h * (a_z * (b_z * (goal - yy) - zz) + f) / tau
            yy = yy + h * zz / tau
            return (yy, zz, ss * decay), None

        (y1, z1, s1), _ = jax.lax.scan(euler, (y, z, s), None, length=substeps)
        y, z, s = (jnp.where(active, new, old) for new, old in ((y1, y), (z1, z), (s1, s)))
        return (y, z, s), y

    init = (y0, jnp.zeros_like(y0), jnp.ones((), jnp.float32))
    _, ys = jax.lax.scan(frame, init, (jnp.arange(num_frames), goal_shift))
    return ys

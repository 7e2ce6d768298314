"""Expectation-maximisation for Gaussian mixtures, in one jitted loop.

One iteration (seed 002 fits its GMM this way on the demonstrations):

    E-step   log r_nk = log pi_k + log N(x_n | mu_k, Sigma_k) - logsumexp_j(...)
    M-step   N_k = sum_n w_n r_nk,     pi_k = N_k / sum_j N_j,
             mu_k = sum_n w_n r_nk x_n / N_k,
             Sigma_k = sum_n w_n r_nk (x_n - mu_k)(x_n - mu_k)^T / N_k + reg_covar I

with optional sample weights ``w_n`` (0 masks a padded sample out).

How it is made fast (N = 100k, D = 9, K = 10 is a typical size; the same kernels
serve the CPU and the GPU). For small D:

- the data are centred once and stored as planes ``[C, D, L]`` (samples minor, in C
  chunks of at most 32768), with fixed moment features ``[x x^T, x, 1]``;
- E-step: the K squared Mahalanobis distances ``||(x - mu_k) U_k||^2`` (``U_k`` the
  precision Cholesky factor) as D(D+1)/2 multiply-adds of length-L planes, fused
  passes that read the data once (one per component on a CPU, one ``[C, K, L]``
  kernel on a GPU); then an elementwise log-sum-exp over K;
- M-step: one full-precision GEMM ``resp[C, K, L] @ feats[C, L, D(D+3)/2 + 1]`` gives
  every component's weighted moments and ``N_k``, and
  ``Sigma_k = E_k[x x^T] - mu_k mu_k^T``; one Cholesky factorisation and one
  triangular solve give ``U_k``;
- no branch inside the loop: the moment form is used optimistically and a flag
  records whether float32 cancellation made some component untrustworthy; only
  then is the fit rerun with that component's covariance recomputed exactly in the
  centred form (also under ``jax.vmap``, where only a batch with such a member pays);
- ``tol = 0`` runs a ``fori_loop`` with a static trip count; otherwise convergence is
  checked once per block of iterations (one host round trip per block on a GPU).

For larger D both steps use batched matrix products instead.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import (all_finite, as_float_array, check_choice, check_positive_int,
                             is_concrete)
from ivadjax.gmm._mixture import COVARIANCE_TYPES, GMM, _log_det_prec_chol

__all__ = ["fit_gmm", "INITS"]

INITS = ("kmeans++", "random")
_ESTEPS = ("rows", "planes", "gemm")

# Added to every N_k so that an empty component gives finite means (as scikit-learn).
_NK_FLOOR = 10.0 * float(np.finfo(np.float32).eps)


def _kmeans_pp_resp(key, x: jax.Array, w: jax.Array, k: int) -> jax.Array:
    """Hard responsibilities ``[N, K]`` from k-means++ seeding (weighted by ``w``).

    The first centre is drawn with probability ``w_n``; each next one with
    probability ``w_n D(x_n)^2`` (distance to the nearest centre so far), falling back
    to ``w_n`` when all remaining distances are zero (identical points).
    """
    n = x.shape[0]
    p_w = w / jnp.sum(w)
    key, sub = jax.random.split(key)
    first = x[jax.random.choice(sub, n, p=p_w)]
    centres = jnp.zeros((k, x.shape[1]), x.dtype).at[0].set(first)
    d2 = jnp.sum((x - first) ** 2, axis=1)

    def body(i, carry):
        centres, d2, key = carry
        key, sub = jax.random.split(key)
        p = d2 * w
        total = jnp.sum(p)
        p = jnp.where(total > 0, p / jnp.where(total > 0, total, 1.0), p_w)
        c = x[jax.random.choice(sub, n, p=p)]
        return centres.at[i].set(c), jnp.minimum(d2, jnp.sum((x - c) ** 2, axis=1)), key

    centres, _, _ = jax.lax.fori_loop(1, k, body, (centres, d2, key))
    dist = jnp.sum(x * x, 1)[:, None] - 2.0 * x @ centres.T + jnp.sum(centres ** 2, 1)[None]
    return jax.nn.one_hot(jnp.argmin(dist, axis=1), k, dtype=x.dtype)



# --- data layout --------------------------------------------------------------------

# Samples are laid out in C chunks of L <= _CHUNK (padded with zero-weight samples):
# the moment GEMM then sums C partial sums of at most _CHUNK terms each instead of
# one float32 sum over all N, which keeps its rounding small at N = 10M (float32
# accumulation over millions of terms loses several digits of N_k).
_CHUNK = 32768
# On an accelerator the chunks are shorter: the C partial sums are C independent
# products, and more of them keep more of the card busy. Measured on an H200 at
# N = 1M (benchmarks/gmm.py --chunks 32768): 1.78 ms per iteration in chunks of 32768
# (31 chunks), 0.32 ms in chunks of 8192 (123 chunks); on an H100 2.21 against 0.38 ms.
_ACCELERATOR_CHUNK = 8192
# ... except where the data fill at most this many chunks of _CHUNK: on an H100 at
# N = 100k an iteration took 0.083-0.085 ms in 4 chunks of 25,088 and 0.34 ms in 13 chunks
# of 7,808 (docs/performance.md).
_ACCELERATOR_FEW_CHUNKS = 4
# Up to this many features the small-D kernels below are used (planes E-step,
# moment-feature M-step, unrolled Cholesky); above it, batched matrix products.
_MAX_SMALL_DIMS = 16


def _chunking(n: int, chunk: int = _CHUNK) -> tuple[int, int]:
    """``(C, L)``: the fewest chunks of at most ``chunk`` samples, L a multiple of 128."""
    c = -(-n // chunk)
    if c == 1:
        return 1, n
    length = -(-n // c)
    return c, -(-length // 128) * 128


def _to_planes(a: jax.Array, c: int, length: int) -> jax.Array:
    """``a[N, ...]`` -> ``[C, ..., L]`` zero-padded, the sample axis minor (contiguous rows)."""
    n = a.shape[0]
    a = jnp.pad(a, [(0, c * length - n)] + [(0, 0)] * (a.ndim - 1))
    a = a.reshape((c, length) + a.shape[1:])
    return jnp.moveaxis(a, 1, -1)


def _moment_features(xt: jax.Array) -> jax.Array:
    """``[C, L, P + D + 1]``: the P = D(D+1)/2 products ``x_i x_j`` (i <= j), ``x`` and 1.

    The column of ones makes the same GEMM return ``N_k = sum_n r_nk``.
    """
    d = xt.shape[1]
    i, j = np.triu_indices(d)
    x = jnp.swapaxes(xt, 1, 2)  # [C, L, D]
    return jnp.concatenate([x[..., i] * x[..., j], x, jnp.ones_like(x[..., :1])], axis=-1)


def _factor(cov: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(L, U)`` for ``cov[K, D, D]``: lower Cholesky factor and ``U = L^{-T}``.

    One factorisation per iteration serves both the positive-definiteness check and
    the precision factor (a triangular solve, never an explicit inverse).
    """
    chol = jnp.linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(cov.shape[-1], dtype=cov.dtype), cov.shape)
    inv_l = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
    return chol, jnp.swapaxes(inv_l, -1, -2)


# --- E-step ---------------------------------------------------------------------------

def _log_norm_consts(gmm: GMM) -> jax.Array:
    """``[K]``: ``log pi_k + log det U_k - D/2 log 2 pi``."""
    d = gmm.means.shape[-1]
    return jnp.log(gmm.weights) + _log_det_prec_chol(gmm.precisions_cholesky) \
        - 0.5 * d * math.log(2.0 * math.pi)


def _log_density_rows(gmm: GMM, xt: jax.Array, unit: jax.Array) -> list:
    """K rows ``[C, L]`` of ``log pi_k + log N(x | mu_k, Sigma_k)`` for ``xt[C, D, L]``.

    ``||(x - mu_k) U_k||^2 = sum_e (sum_{j<=e} (x_j - mu_kj) U_kje)^2`` as D(D+1)/2
    scalar multiply-adds of ``[C, L]`` planes per component: one fused loop per row
    that reads the data once and differences before it multiplies (no
    ``x U - mu U`` cancellation), where a GEMM would write and re-read a
    ``[N, K, D]`` intermediate (K D floats per sample, 10x the data).

    Each row is divided by ``unit`` (a 1 computed at run time): XLA removes
    ``optimization_barrier`` before fusion, and a division is an operation it does
    not duplicate, so each row is computed once and materialised instead of being
    fused into (and recomputed by) each of its K + 2 consumers in the log-sum-exp.
    """
    k, d = gmm.means.shape
    prec = gmm.precisions_cholesky
    const = _log_norm_consts(gmm)
    rows = []
    for c in range(k):
        diff = [xt[:, j] - gmm.means[c, j] for j in range(d)]
        maha = 0.0
        for e in range(d):
            y = diff[0] * prec[c, 0, e]
            for j in range(1, e + 1):
                y = y + diff[j] * prec[c, j, e]
            maha = maha + y * y
        rows.append((const[c] - 0.5 * maha) / unit)
    return rows


def _log_densities_planes(gmm: GMM, xt: jax.Array, unit: jax.Array) -> jax.Array:
    """``[C, K, L]``: the same log-densities as ``_log_density_rows``, vectorised over K.

    One fused elementwise kernel over ``[C, K, L]`` (each output element one sample
    and component); the form for GPUs, where XLA:CPU's loop over the middle K axis
    is about 8x slower than the K separate rows.
    """
    _, d = gmm.means.shape
    prec = gmm.precisions_cholesky
    diff = [xt[:, j, None, :] - gmm.means[None, :, j, None] for j in range(d)]  # [C, K, L]
    maha = 0.0
    for e in range(d):
        y = diff[0] * prec[None, :, 0, e, None]
        for j in range(1, e + 1):
            y = y + diff[j] * prec[None, :, j, e, None]
        maha = maha + y * y
    return (_log_norm_consts(gmm)[None, :, None] - 0.5 * maha) / unit


def _log_densities_gemm(gmm: GMM, xt: jax.Array, unit: jax.Array) -> jax.Array:
    """The same ``[C, K, L]`` log-densities through one GEMM ``[U_1 ... U_K]^T x``.

    ``y_k = U_k^T x - U_k^T mu_k`` (``[C, K, D, L]``), then a fused square-sum over D.
    Used for large D, where the GEMM's efficiency wins over the planes' K D^2 / 2
    scalar operations; it loses some precision for tight clusters far from the data
    mean (``x U`` and ``mu U`` cancel).
    """
    k, d = gmm.means.shape
    prec = gmm.precisions_cholesky
    w_stack = jnp.swapaxes(prec, 1, 2).reshape(k * d, d)  # [K*D, D], row (k, e) = U_k[:, e]
    y = jax.lax.dot_general(w_stack, xt, (((1,), (1,)), ((), ())),
                            precision=jax.lax.Precision.HIGHEST)  # [K*D, C, L]
    b = jnp.einsum("kd,kde->ke", gmm.means, prec, precision=jax.lax.Precision.HIGHEST)
    y = y.reshape(k, d, *y.shape[1:]) - b[:, :, None, None]
    maha = jnp.moveaxis(jnp.sum(y * y, axis=1), 0, 1)  # [C, K, L]
    return (_log_norm_consts(gmm)[None, :, None] - 0.5 * maha) / unit


def _e_step(gmm: GMM, xt: jax.Array, w: jax.Array, estep: str):
    """E-step on ``xt[C, D, L]`` with sample weights ``w[C, L]``.

    ``estep`` picks how the log-densities are computed: ``"rows"`` (K fused rows,
    fastest on a CPU), ``"planes"`` (one ``[C, K, L]`` kernel) or ``"gemm"``.

    Returns:
        (weighted mean log-likelihood ``[]``, weighted responsibilities
        ``w_n r_nk`` as ``[C, K, L]``).
    """
    k = gmm.means.shape[0]
    # A run-time 1 (the weights' sum is >= 0), see _log_density_rows.
    unit = jnp.where(jnp.sum(w) >= 0, 1.0, 2.0).astype(xt.dtype)
    if estep == "rows":
        rows = _log_density_rows(gmm, xt, unit)  # K x [C, L]
    else:
        ld = (_log_densities_planes if estep == "planes" else _log_densities_gemm)(
            gmm, xt, unit)
        rows = [ld[:, c] for c in range(k)]
    # logsumexp over K as elementwise maxima and sums: it fuses into one loop, where
    # XLA's CPU reduction over a short axis is ~10x slower.
    top = functools.reduce(jnp.maximum, rows)
    log_norm = top + jnp.log(functools.reduce(
        jnp.add, [jnp.exp(jnp.maximum(r - top, -80.0)) for r in rows]))  # [C, L]
    # Responsibilities below e^-80 become exact zeros: exp of a clamped argument
    # never yields float32 denormals, which are slow on CPUs.
    resp = jnp.stack([jnp.where(r - log_norm < -80.0, 0.0,
                                jnp.exp(jnp.maximum(r - log_norm, -80.0))) for r in rows],
                     axis=1) * w[:, None]  # [C, K, L]
    # Two-level sum (over L, then over C) for the same accumulation reason as _CHUNK.
    ll = jnp.sum(jnp.sum(w * log_norm, axis=1)) / jnp.sum(w)
    return ll, resp


# --- M-step ---------------------------------------------------------------------------

def _regularise(cov: jax.Array, reg_covar, covariance_type: str) -> jax.Array:
    """``[K, D, D]`` -> diagonal part only for ``"diag"``, plus ``reg_covar I``."""
    eye = jnp.eye(cov.shape[-1], dtype=cov.dtype)
    if covariance_type == "diag":
        cov = cov * eye
    return cov + reg_covar * eye


def _num_dims(num_features: int) -> int:
    """D from the width D(D+3)/2 + 1 of the moment features."""
    d = int(round((math.sqrt(8 * num_features + 1) - 3) / 2))
    assert d * (d + 3) // 2 + 1 == num_features
    return d


def _moments(feats: jax.Array, resp: jax.Array, reg_covar, covariance_type: str):
    """Mixture parameters from one GEMM of the responsibilities with moment features.

    ``sum_c resp[c] @ feats[c]`` (``[C, K, L] x [C, L, P + D + 1]``) gives each
    component's ``sum_n r_nk x_n x_n^T``, ``sum_n r_nk x_n`` and ``N_k``, so
    ``mu_k = s_k / N_k`` and ``Sigma_k = S_k / N_k - mu_k mu_k^T + reg_covar I``.

    Returns:
        (``GMM`` with the new parameters, ``bad[K]``): ``bad`` marks components where
        that subtraction is not to be trusted in float32 -- a variance below
        ``1e-4 E_k[x_d^2]`` (a tight component far from the data mean: rounding of
        ``E_k[x_d^2]`` is about ``eps log2(N)`` of it) or a factor that is not
        positive definite (e.g. a few points in many dims).
    """
    return _moments_from_stats(_moment_stats(feats, resp), reg_covar, covariance_type)


def _moment_stats(feats: jax.Array, resp: jax.Array) -> jax.Array:
    """``[K, F]`` sufficient statistics ``sum_n r_nk [x_n x_n^T (upper), x_n, 1]``: sums
    over samples, so that the statistics of sample blocks add (``ivadjax.parallel``)."""
    # Full float32 products: on GPUs the default precision of a float32 GEMM is TF32
    # (10-bit mantissa), far too coarse for second moments.
    stats = jax.lax.dot_general(resp, feats, (((2,), (1,)), ((0,), (0,))),
                                precision=jax.lax.Precision.HIGHEST)  # [C, K, F]
    return jnp.sum(stats, axis=0)  # [K, F]


def _moments_from_stats(stats: jax.Array, reg_covar, covariance_type: str):
    """:func:`_moments` from the summed statistics ``[K, F]`` of :func:`_moment_stats`."""
    k = stats.shape[0]
    d = _num_dims(stats.shape[-1])
    p = d * (d + 1) // 2
    nk = stats[:, -1] + _NK_FLOOR
    means = stats[:, p:p + d] / nk[:, None]
    i, j = np.triu_indices(d)
    second = jnp.zeros((k, d, d), stats.dtype).at[:, i, j].set(stats[:, :p] / nk[:, None])
    second = second + jnp.swapaxes(jnp.triu(second, 1), 1, 2)
    cov = _regularise(second - means[:, :, None] * means[:, None, :], reg_covar,
                      covariance_type)
    chol, prec = _factor(cov)
    var = jnp.diagonal(cov, axis1=1, axis2=2)
    chol_ok = jnp.all(jnp.isfinite(chol), axis=(1, 2))
    bad = jnp.any(var < 1e-4 * jnp.diagonal(second, axis1=1, axis2=2), axis=1) | ~chol_ok
    return _params(nk, means, cov, prec, covariance_type), bad, nk


def _params(nk, means, cov, prec, covariance_type: str) -> GMM:
    zero = jnp.zeros((), means.dtype)
    return GMM(weights=nk / jnp.sum(nk), means=means, covariances=cov,
               precisions_cholesky=prec, log_likelihood=zero,
               n_iter=jnp.zeros((), jnp.int32), converged=jnp.zeros((), bool),
               covariance_type=covariance_type)


def _centred_covariances(xt: jax.Array, resp: jax.Array, means: jax.Array, nk: jax.Array):
    """``[K, D, D]`` ``sum_n r_nk (x_n - mu_k)(x_n - mu_k)^T / N_k``, exact in float32.

    Materialises ``[C, K, D, L]`` differences, so it is kept for the initialisation
    and for components that ``_moments`` marks as bad.
    """
    diff = xt[:, None, :, :] - means[None, :, :, None]  # [C, K, D, L]
    cov = jnp.einsum("ckdl,ckel->kde", diff * resp[:, :, None, :], diff,
                     precision=jax.lax.Precision.HIGHEST)
    return cov / nk[:, None, None]


def _m_step_centred(xt, resp, reg_covar, covariance_type: str) -> GMM:
    """Parameters from the exact centred form (initialisation and large D)."""
    nk = jnp.sum(jnp.sum(resp, axis=2), axis=0) + _NK_FLOOR  # [K]
    means = jnp.einsum("ckl,cdl->kd", resp, xt, precision=jax.lax.Precision.HIGHEST) \
        / nk[:, None]
    cov = _regularise(_centred_covariances(xt, resp, means, nk), reg_covar, covariance_type)
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))  # keep exactly symmetric
    _, prec = _factor(cov)
    return _params(nk, means, cov, prec, covariance_type)


def _cond_any(pred, true_fun, false_fun, *operands):
    """``lax.cond(pred, true_fun, false_fun, *operands)`` that stays a branch under vmap.

    ``jax.vmap`` turns a ``lax.cond`` with a batched predicate into a ``select``
    that runs both branches for every member. Here a batch runs ``true_fun``
    (for all members, keeping its result only where ``pred`` holds) if any member
    needs it, and skips it otherwise: the rare, expensive branch stays rare.
    """
    @jax.custom_batching.custom_vmap
    def branch(pred, *ops):
        return jax.lax.cond(pred, true_fun, false_fun, *ops)

    @branch.def_vmap
    def _rule(axis_size, in_batched, pred, *ops):
        pred_b, *ops_b = in_batched
        if not pred_b:
            pred = jnp.broadcast_to(pred, (axis_size,))
        ops = [jax.tree_util.tree_map(
            lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)), o, ob)
            for o, ob in zip(ops, ops_b)]

        def run_true(*ops):
            t = jax.vmap(true_fun)(*ops)
            f = jax.vmap(false_fun)(*ops)
            return jax.tree_util.tree_map(
                lambda a, b: jnp.where(pred.reshape((axis_size,) + (1,) * (a.ndim - 1)), a, b),
                t, f)

        out = jax.lax.cond(jnp.any(pred), run_true, jax.vmap(false_fun), *ops)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return branch(pred, *operands)


def _m_step(xt, feats, resp, reg_covar, covariance_type: str, safe: bool):
    """M-step: moments (small D) or centred (large D); with ``safe`` the components
    that ``_moments`` marks bad get their covariance in the exact centred form.

    Returns:
        (``GMM``, ``any_bad[]``: whether the moment form was untrustworthy anywhere).
    """
    if feats is None:
        return _m_step_centred(xt, resp, reg_covar, covariance_type), jnp.zeros((), bool)
    gmm, bad, nk = _moments(feats, resp, reg_covar, covariance_type)
    if not safe:
        return gmm, jnp.any(bad)

    def fix(gmm, bad, nk, xt, resp, reg_covar):
        exact = _regularise(_centred_covariances(xt, resp, gmm.means, nk), reg_covar,
                            covariance_type)
        cov = jnp.where(bad[:, None, None], exact, gmm.covariances)
        cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
        return gmm.replace(covariances=cov, precisions_cholesky=_factor(cov)[1])

    gmm = _cond_any(jnp.any(bad), fix, lambda gmm, *_: gmm, gmm, bad, nk, xt, resp, reg_covar)
    return gmm, jnp.any(bad)


# --- the loop -------------------------------------------------------------------------

def _iterate(step, state, max_iter: int, block: int, fixed: bool):
    """Runs ``step`` on ``state = (gmm, ll_prev, n_iter, converged, flag)``.

    ``fixed`` (``tol == 0``): a ``fori_loop`` with a static trip count, which XLA runs
    without reading a predicate back each iteration. Otherwise a ``while_loop`` over
    blocks of ``block`` iterations: on a GPU each while-loop step copies its
    predicate to the host, so checking convergence every ``block`` iterations saves
    that synchronisation; iterations after convergence inside a block leave the
    state unchanged, so the result is the same as stopping at once.
    """
    if fixed:
        return jax.lax.fori_loop(0, max_iter, lambda _, s: step(s), state)

    def running(s):
        return (s[2] < max_iter) & ~s[3]

    def guarded(_, s):
        new = step(s)
        keep = running(s)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), new, s)

    body = step if block == 1 else (lambda s: jax.lax.fori_loop(0, block, guarded, s))
    return jax.lax.while_loop(running, body, state)


@functools.partial(jax.jit, static_argnames=("k", "covariance_type", "max_iter", "init",
                                             "fixed", "block", "estep", "chunk"))
def _fit(x, w, key, tol, reg_covar, *, k: int, covariance_type: str, max_iter: int,
         init: str, fixed: bool = False, block: int = 1, estep: str = "auto",
         chunk: int = _CHUNK) -> GMM:
    n, d = x.shape
    if estep != "auto" and estep not in _ESTEPS:
        raise ValueError(f"estep must be 'auto' or one of {_ESTEPS}, got {estep!r}")
    # EM runs on data shifted by their weighted mean: a translation leaves the fit
    # unchanged and keeps the float32 moments small.
    shift = jnp.sum(w[:, None] * x, axis=0) / jnp.sum(w)
    xc = x - shift
    small = d <= _MAX_SMALL_DIMS
    if estep == "auto":
        estep = "gemm" if not small else "rows" if block == 1 else "planes"
    c, length = _chunking(n, chunk)
    xt = _to_planes(xc, c, length)  # [C, D, L]
    wt = _to_planes(w, c, length)  # [C, L], zero on the padding
    feats = _moment_features(xt) if small else None  # [C, L, F], fixed for the whole fit
    if init == "kmeans++":
        resp0 = _kmeans_pp_resp(key, xc, w, k)
    else:
        resp0 = jax.random.uniform(key, (n, k), x.dtype)
        resp0 = resp0 / jnp.sum(resp0, axis=1, keepdims=True)
    resp0 = _to_planes(resp0 * w[:, None], c, length)  # [C, K, L]
    gmm0 = _m_step_centred(xt, resp0, reg_covar, covariance_type)

    data = (xt, wt, feats, tol, reg_covar)

    def step(safe, data, state):
        xt, wt, feats, tol, reg_covar = data
        gmm, ll_prev, n_iter, _, flag = state
        ll, resp = _e_step(gmm, xt, wt, estep)
        gmm, any_bad = _m_step(xt, feats, resp, reg_covar, covariance_type, safe)
        # As scikit-learn: stop when the mean log-likelihood changes by less than
        # tol; tol = 0 never stops early, so exactly max_iter iterations run.
        return gmm, ll, n_iter + 1, jnp.abs(ll - ll_prev) < tol, flag | any_bad

    def run(safe, data, state):
        return _iterate(functools.partial(step, safe, data), state, max_iter, block, fixed)

    false = jnp.zeros((), bool)
    state0 = (gmm0, jnp.full((), -jnp.inf, x.dtype), jnp.zeros((), jnp.int32), false, false)
    # Optimistic: iterate with the moment form alone (no branch per iteration, so no
    # host synchronisation on a GPU); if any iteration flagged a component whose
    # moments cannot be trusted, rerun the fit with the exact centred covariance for
    # such components (rare: a component ~100 standard deviations from the data mean).
    state = run(False, data, state0)
    if feats is not None:
        state = _cond_any(state[4], lambda data, s0, s: run(True, data, s0),
                          lambda data, s0, s: s, data, state0, state)
    gmm, _, n_iter, converged, _ = state
    final_ll, _ = _e_step(gmm, xt, wt, estep)
    return gmm.replace(means=gmm.means + shift, log_likelihood=final_ll, n_iter=n_iter,
                       converged=converged)


def fit_gmm(x, num_components: int, *, key, covariance_type: str = "full",
            max_iter: int = 100, tol: float = 1e-3, reg_covar: float = 1e-6,
            init: str = "kmeans++", weights=None) -> GMM:
    """Fits a Gaussian mixture by expectation-maximisation.

    The whole fit (initialisation, iterations, final likelihood) is one jitted
    function, so ``jax.vmap`` fits many mixtures at once: e.g. one per skill, with
    ``weights`` masking each skill's padded samples, or one per ``reg_covar`` of a
    sweep. ``tol`` and ``reg_covar`` may be traced (vmapped); ``num_components``,
    ``covariance_type``, ``max_iter`` and ``init`` fix shapes and are static.

    Args:
        x: ``[N, D]`` samples.
        num_components: K, the number of components (``1 <= K <= N``).
        key: PRNG key for the initialisation.
        covariance_type: ``"full"`` or ``"diag"``.
        max_iter: maximum number of EM iterations (>= 1).
        tol: stop when the mean log-likelihood changes by less than this between
            iterations; ``0`` runs exactly ``max_iter`` iterations.
        reg_covar: added to the diagonal of every covariance (keeps degenerate data,
            e.g. identical points, finite).
        init: ``"kmeans++"`` (hard assignment to k-means++ seeds) or ``"random"``
            (random soft responsibilities).
        weights: optional ``[N]`` non-negative sample weights; a weight of 0 removes
            a sample (padding), integer weights act as repetitions.

    Returns:
        The fitted ``GMM``, with ``log_likelihood`` (weighted mean log-likelihood of
        ``x`` under the returned parameters), ``n_iter`` and ``converged``.

    Raises:
        ValueError: on NaN/inf data, wrong rank, fewer (weighted) samples than
            components, invalid sizes or options.

    Example:
        >>> import jax
        >>> x = jax.random.normal(jax.random.key(0), (500, 2))
        >>> gmm = fit_gmm(x, 2, key=jax.random.key(1))
        >>> gmm.means.shape
        (2, 2)
    """
    x, w, k, max_iter, tol, reg_covar, fixed = _checked(
        x, num_components, key=key, covariance_type=covariance_type, max_iter=max_iter,
        tol=tol, reg_covar=reg_covar, init=init, weights=weights)
    out = _fit(x, w, key, tol, reg_covar, k=k, covariance_type=covariance_type,
               max_iter=max_iter, init=init, fixed=fixed, block=_block_size(x),
               chunk=_chunk_length(x))
    _check_fitted_finite(out, reg_covar)
    return out


def _check_fitted_finite(gmm, reg_covar) -> None:
    """Raises if a concrete fit came out with NaN/inf parameters (no-op on tracers).

    A covariance that is singular in the working precision (columns that are exact
    functions of each other, a column constant with ``reg_covar = 0``) fails its
    Cholesky factorisation and leaves NaN behind, silently, inside the compiled loop.
    """
    leaves = (gmm.means, gmm.covariances, gmm.weights)
    if is_concrete(*leaves) and not all_finite(*leaves):  # concrete: reg_covar is too
        raise ValueError(
            f"x gave a mixture with NaN/inf parameters: a covariance is singular in "
            f"{gmm.means.dtype} (columns that are exact functions of each other, or a "
            f"constant column). Raise reg_covar (now {float(reg_covar):g}) or fit in float64.")


def _checked(x, num_components, *, key, covariance_type, max_iter, tol, reg_covar, init,
             weights):
    """``fit_gmm``'s argument checks: ``(x, w, k, max_iter, tol, reg_covar, fixed)``."""
    k = check_positive_int("num_components", num_components)
    max_iter = check_positive_int("max_iter", max_iter)
    check_choice("covariance_type", covariance_type, COVARIANCE_TYPES)
    check_choice("init", init, INITS)
    if key is None:
        raise ValueError("key must be a PRNG key (jax.random.key(seed)), got None")
    x = as_float_array("x", x, rank=2)
    n, d = x.shape
    if d < 1:
        raise ValueError(f"x must have at least one feature, got shape {tuple(x.shape)}")
    if n < k:
        raise ValueError(f"x has {n} samples, fewer than num_components={k}")
    if weights is None:
        w = jnp.ones((n,), x.dtype)
    else:
        w = as_float_array("weights", weights, rank=1).astype(x.dtype)
        if w.shape != (n,):
            raise ValueError(f"weights must have shape ({n},) to match x {tuple(x.shape)}, "
                             f"got {tuple(w.shape)}")
        if is_concrete(w):
            wn = np.asarray(w)
            if (wn < 0).any():
                raise ValueError("weights must be non-negative")
            if (wn > 0).sum() < k:
                raise ValueError(f"weights select {(wn > 0).sum()} samples, fewer than "
                                 f"num_components={k}")
    for name, value in (("tol", tol), ("reg_covar", reg_covar)):
        if is_concrete(value) and not (np.ndim(value) == 0 and math.isfinite(float(value))
                                       and float(value) >= 0):
            raise ValueError(f"{name} must be a finite scalar >= 0, got {value!r}")
    fixed = is_concrete(tol) and np.ndim(tol) == 0 and float(tol) == 0.0
    return x, w, k, max_iter, jnp.asarray(tol, x.dtype), jnp.asarray(reg_covar, x.dtype), fixed


# Iterations between convergence checks on accelerators (see ``_iterate``); on a CPU
# a check costs nothing, and every extra iteration after convergence would.
_ACCELERATOR_BLOCK = 4


def _platform(x) -> str:
    return (next(iter(x.devices())).platform if is_concrete(x) and hasattr(x, "devices")
            else jax.default_backend())


def _block_size(x) -> int:
    return 1 if _platform(x) == "cpu" else _ACCELERATOR_BLOCK


def _chunk_length(x) -> int:
    """Samples per chunk of the data layout of ``x [N, D]`` on its platform (see
    ``_CHUNK``): ``_CHUNK`` on a CPU and on an accelerator for data that fill at most
    ``_ACCELERATOR_FEW_CHUNKS`` such chunks, ``_ACCELERATOR_CHUNK`` otherwise."""
    if _platform(x) == "cpu" or -(-x.shape[0] // _CHUNK) <= _ACCELERATOR_FEW_CHUNKS:
        return _CHUNK
    return _ACCELERATOR_CHUNK

"""EM with the samples sharded over a device mesh and the sufficient statistics summed.

Every device holds one block of the samples. Per iteration it computes the
responsibilities of its block (E-step) and its block's sufficient statistics

    N_k = sum_n r_nk,   s_k = sum_n r_nk x_n,   S_k = sum_n r_nk x_n x_n^T

(``ivadjax.gmm._em._moment_stats``); a ``psum`` over the mesh adds them, and every
device then runs the same M-step (``mu_k = s_k / N_k``, ``Sigma_k = S_k / N_k -
mu_k mu_k^T``) on the sums. The log-likelihood that decides convergence is summed the
same way, so all devices stop together. The kernels are the single-device ones of
``ivadjax/gmm/_em.py``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ivadjax._mesh import AXIS, mesh_size, pad_rows, shard_rows

__all__ = ["fit_gmm_sharded"]


def _psum(x):
    return lax.psum(x, AXIS)


def _m_step_centred(xt, resp, reg_covar, covariance_type):
    """``ivadjax.gmm._em._m_step_centred`` with its sums over all devices."""
    from ivadjax.gmm import _em as G

    nk = _psum(jnp.sum(jnp.sum(resp, axis=2), axis=0)) + G._NK_FLOOR  # [K]
    means = _psum(jnp.einsum("ckl,cdl->kd", resp, xt,
                             precision=lax.Precision.HIGHEST)) / nk[:, None]
    cov = _centred(xt, resp, means, nk)
    cov = G._regularise(cov, reg_covar, covariance_type)
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    return G._params(nk, means, cov, G._factor(cov)[1], covariance_type)


def _centred(xt, resp, means, nk):
    from ivadjax.gmm import _em as G

    return _psum(G._centred_covariances(xt, resp, means, jnp.ones_like(nk))) / nk[:, None, None]


def _m_step(xt, feats, resp, reg_covar, covariance_type, safe):
    """``ivadjax.gmm._em._m_step`` on the statistics summed over all devices."""
    from ivadjax.gmm import _em as G

    if feats is None:
        return _m_step_centred(xt, resp, reg_covar, covariance_type), jnp.zeros((), bool)
    gmm, bad, nk = G._moments_from_stats(_psum(G._moment_stats(feats, resp)), reg_covar,
                                         covariance_type)
    if not safe:
        return gmm, jnp.any(bad)

    def fix(gmm):
        exact = G._regularise(_centred(xt, resp, gmm.means, nk), reg_covar, covariance_type)
        cov = jnp.where(bad[:, None, None], exact, gmm.covariances)
        cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
        return gmm.replace(covariances=cov, precisions_cholesky=G._factor(cov)[1])

    # ``bad`` comes from the summed statistics: every device takes the same branch
    return lax.cond(jnp.any(bad), fix, lambda g: g, gmm), jnp.any(bad)


def _e_step(gmm, xt, wt, estep):
    """Global weighted mean log-likelihood and this block's responsibilities."""
    from ivadjax.gmm import _em as G

    ll, resp = G._e_step(gmm, xt, wt, estep)
    sw = jnp.sum(wt)
    return _psum(jnp.where(sw > 0, ll * sw, 0.0)) / _psum(sw), resp


@functools.partial(jax.jit, static_argnames=("mesh", "k", "covariance_type", "max_iter",
                                             "init", "fixed", "block", "chunk"))
def _fit(x, w, key, tol, reg_covar, *, mesh, k, covariance_type, max_iter, init, fixed,
         block, chunk):
    from ivadjax.gmm import _em as G

    d = x.shape[1]
    rows = NamedSharding(mesh, P(AXIS, None))
    shift = jnp.sum(w[:, None] * x, axis=0) / jnp.sum(w)  # as the single-device fit
    xc = lax.with_sharding_constraint(x - shift, rows)
    if init == "kmeans++":  # the single-device draw (one SPMD program over the blocks)
        resp0 = G._kmeans_pp_resp(key, xc, w, k)
    else:
        resp0 = jax.random.uniform(key, (x.shape[0], k), x.dtype)
        resp0 = resp0 / jnp.sum(resp0, axis=1, keepdims=True)
    resp0 = lax.with_sharding_constraint(resp0 * w[:, None], rows)
    small = d <= G._MAX_SMALL_DIMS
    estep = "gemm" if not small else "rows" if block == 1 else "planes"

    def local(xc, w, resp0, tol, reg_covar):  # this device's block of samples
        c, length = G._chunking(xc.shape[0], chunk)  # chunk: samples per chunk of the block
        xt = G._to_planes(xc, c, length)
        wt = G._to_planes(w, c, length)
        feats = G._moment_features(xt) if small else None
        gmm0 = _m_step_centred(xt, G._to_planes(resp0, c, length), reg_covar, covariance_type)

        def step(safe, state):
            gmm, ll_prev, n_iter, _, flag = state
            ll, resp = _e_step(gmm, xt, wt, estep)
            gmm, any_bad = _m_step(xt, feats, resp, reg_covar, covariance_type, safe)
            return gmm, ll, n_iter + 1, jnp.abs(ll - ll_prev) < tol, flag | any_bad

        false = jnp.zeros((), bool)
        state0 = (gmm0, jnp.full((), -jnp.inf, xc.dtype), jnp.zeros((), jnp.int32), false,
                  false)
        run = lambda safe, s: G._iterate(functools.partial(step, safe), s, max_iter,  # noqa: E731
                                         block, fixed)
        state = run(False, state0)
        if feats is not None:  # as the single-device fit: rerun safely if any was flagged
            state = lax.cond(state[4], lambda s: run(True, state0), lambda s: s, state)
        gmm, _, n_iter, converged, _ = state
        final_ll, _ = _e_step(gmm, xt, wt, estep)
        return gmm.replace(log_likelihood=final_ll, n_iter=n_iter, converged=converged)

    gmm = jax.shard_map(local, mesh=mesh, in_specs=(P(AXIS, None), P(AXIS), P(AXIS, None),
                                                    P(), P()),
                        out_specs=P(), check_vma=False)(xc, w, resp0, tol, reg_covar)
    return gmm.replace(means=gmm.means + shift)


def fit_gmm_sharded(x, num_components: int, *, key, mesh: Mesh, covariance_type: str = "full",
                    max_iter: int = 100, tol: float = 1e-3, reg_covar: float = 1e-6,
                    init: str = "kmeans++", weights=None):
    """:func:`ivadjax.gmm.fit_gmm` with the samples split over the devices of ``mesh``.

    The samples (and weights) are padded with zero-weight rows to a multiple of the
    mesh size and placed one block per device; each EM iteration sums the blocks'
    sufficient statistics over the mesh (module docstring), so during the iterations
    no device holds more than its block of the samples and of the ``[N, K]``
    responsibilities. The k-means++ initialisation draws the same seeds as the
    single-device fit; it reads every sample, and XLA gathers the samples for it
    (``init="random"`` keeps the whole fit sharded). The argument checks of
    ``fit_gmm`` take ``x`` onto the default device first.

    Args:
        x, num_components, key, covariance_type, max_iter, tol, reg_covar, init,
        weights: as :func:`ivadjax.gmm.fit_gmm`.
        mesh: from :func:`ivadjax.parallel.make_mesh`.

    Returns:
        The fitted ``GMM`` (replicated). With N a multiple of the mesh size and no
        weights it equals ``fit_gmm(x, ...)`` up to float32 summation order;
        otherwise it equals ``fit_gmm`` of the padded samples with zero weights on
        the padding.

    Raises:
        ValueError: as :func:`ivadjax.gmm.fit_gmm`, or a mesh without a ``"data"``
            axis.
    """
    from ivadjax.gmm import _em as G

    n = mesh_size(mesh)
    x, w, k, max_iter, tol, reg_covar, fixed = G._checked(
        x, num_components, key=key, covariance_type=covariance_type, max_iter=max_iter,
        tol=tol, reg_covar=reg_covar, init=init, weights=weights)
    xp, _ = pad_rows(x, n)
    wp, _ = pad_rows(w, n)
    return _fit(shard_rows(xp, mesh), shard_rows(wp, mesh), key, tol, reg_covar, mesh=mesh,
                k=k, covariance_type=covariance_type, max_iter=max_iter, init=init,
                fixed=fixed, block=G._block_size(x), chunk=G._chunk_length(x))

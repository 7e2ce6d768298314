"""Gaussian Mixture Regression: the mixture of the output dims given the input dims.

For a joint mixture over ``xi = [xi^I, xi^O]`` (seed 002 §III-B), conditioning on a
measured input ``x`` gives again a mixture, per component k:

    w_k(x)     = pi_k N(x | mu_k^I, Sigma_k^II) / sum_j pi_j N(x | mu_j^I, Sigma_j^II)
    mu_k^O|I   = mu_k^O + Sigma_k^OI (Sigma_k^II)^{-1} (x - mu_k^I)
    Sigma_k^O|I = Sigma_k^OO - Sigma_k^OI (Sigma_k^II)^{-1} Sigma_k^IO

and its moment-matched single Gaussian (the GMR prediction and its covariance):

    mu^O(x)    = sum_k w_k mu_k^O|I
    Sigma^O(x) = sum_k w_k (Sigma_k^O|I + mu_k^O|I mu_k^O|I^T) - mu^O mu^O^T
               = sum_k w_k (Sigma_k^O|I + (mu_k^O|I - mu^O)(mu_k^O|I - mu^O)^T)

The second, centred form is the one computed (here, in the numpy runtime and in the
exported graphs): it is a sum of positive semi-definite terms, while the first
cancels in float32 when |mu^O|^2 dwarfs the variance.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from ivadjax._checks import as_float_array, check_dims
from ivadjax.gmm._mixture import GMM
from ivadjax.gmm._small_linalg import solve_lower_small

__all__ = ["Conditional", "condition"]


class Conditional(NamedTuple):
    """The conditional mixture ``p(xi^O | xi^I = x_n)`` for N inputs.

    Attributes:
        weights: ``[N, K]`` conditional component weights ``w_k(x_n)``.
        means: ``[N, K, O]`` per-component conditional means.
        covariances: ``[K, O, O]`` per-component conditional covariances (they do
            not depend on the input).
        mean: ``[N, O]`` moment-matched mean (the GMR prediction).
        covariance: ``[N, O, O]`` moment-matched covariance.
    """

    weights: jax.Array  # [N, K]
    means: jax.Array  # [N, K, O]
    covariances: jax.Array  # [K, O, O]
    mean: jax.Array  # [N, O]
    covariance: jax.Array  # [N, O, O]


@functools.partial(jax.jit, static_argnames=("in_dims", "out_dims"))
def _condition(gmm: GMM, x_in: jax.Array, in_dims: tuple, out_dims: tuple) -> Conditional:
    i_idx, o_idx = jnp.array(in_dims), jnp.array(out_dims)
    mu_i, mu_o = gmm.means[:, i_idx], gmm.means[:, o_idx]  # [K, I], [K, O]
    cov = gmm.covariances
    s_ii = cov[:, i_idx][:, :, i_idx]  # [K, I, I]
    s_oi = cov[:, o_idx][:, :, i_idx]  # [K, O, I]
    s_oo = cov[:, o_idx][:, :, o_idx]  # [K, O, O]
    chol = jnp.linalg.cholesky(s_ii)  # [K, I, I] lower
    # Regression gain A_k = Sigma^OI (Sigma^II)^{-1}, from two triangular solves.
    gain = jnp.swapaxes(jax.scipy.linalg.cho_solve((chol, True), jnp.swapaxes(s_oi, 1, 2)),
                        1, 2)  # [K, O, I]
    cond_cov = s_oo - gain @ jnp.swapaxes(s_oi, 1, 2)
    cond_cov = 0.5 * (cond_cov + jnp.swapaxes(cond_cov, 1, 2))
    diff = x_in[:, None, :] - mu_i[None]  # [N, K, I]
    means = mu_o[None] + jnp.einsum("koi,nki->nko", gain, diff)
    # Marginal input densities in log space: Mahalanobis by forward substitution over
    # the N frames (element-wise; a batched LAPACK solve here can deadlock the CPU's
    # thread pool beside the gain's, see _small_linalg).
    z = solve_lower_small(chol[None], diff)  # [N, K, I]
    log_det = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=1, axis2=2)), axis=1)  # [K]
    log_marg = (-0.5 * jnp.sum(z * z, -1) - log_det[None]
                - 0.5 * len(in_dims) * math.log(2.0 * math.pi))
    weights = jax.nn.softmax(jnp.log(gmm.weights)[None] + log_marg, axis=1)  # [N, K]
    mean = jnp.einsum("nk,nko->no", weights, means)
    # centred: sum_k w_k (Sigma_k + (mu_k - mu)(mu_k - mu)^T); the raw second moment
    # minus mu mu^T cancels in float32 when |mu|^2 dwarfs the variance
    dev = means - mean[:, None, :]  # [N, K, O]
    covariance = jnp.einsum("nk,koq->noq", weights, cond_cov) \
        + jnp.einsum("nk,nko,nkq->noq", weights, dev, dev)
    covariance = 0.5 * (covariance + jnp.swapaxes(covariance, 1, 2))
    return Conditional(weights=weights, means=means, covariances=cond_cov, mean=mean,
                       covariance=covariance)


def condition(gmm: GMM, x_in, in_dims: Sequence[int], out_dims: Sequence[int]) -> Conditional:
    """Conditions a mixture on measured input dims (Gaussian Mixture Regression).

    Args:
        gmm: a mixture over D dims.
        x_in: ``[N, I]`` measured inputs, in the order of ``in_dims``.
        in_dims: the I input dims of the mixture.
        out_dims: the O output dims (disjoint from ``in_dims``).

    Returns:
        ``Conditional`` with per-component and moment-matched results.

    Example:
        >>> g = make_gmm([1.0], [[0.0, 0.0]], [[[1.0, 0.5], [0.5, 1.0]]])
        >>> condition(g, [[2.0]], [0], [1]).mean  # 0.5 * 2
        Array([[1.]], dtype=float32)
    """
    d = gmm.num_features
    in_dims = check_dims("in_dims", in_dims, d)
    out_dims = check_dims("out_dims", out_dims, d)
    overlap = sorted(set(in_dims) & set(out_dims))
    if overlap:
        raise ValueError(f"in_dims and out_dims overlap at {overlap}")
    x_in = as_float_array("x_in", x_in, rank=2)
    if x_in.shape[1] != len(in_dims):
        raise ValueError(f"x_in must have {len(in_dims)} columns (one per in_dims), "
                         f"got shape {tuple(x_in.shape)}")
    return _condition(gmm, x_in.astype(gmm.means.dtype), in_dims, out_dims)

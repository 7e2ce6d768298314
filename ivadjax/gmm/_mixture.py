"""The Gaussian mixture state and its densities.

A mixture of K Gaussians in D dimensions (seed 002, eq. 2):

    p(x) = sum_k pi_k N(x | mu_k, Sigma_k)

Densities are evaluated through the Cholesky factor of each precision matrix,
``U_k`` with ``Sigma_k^{-1} = U_k U_k^T``, so that the Mahalanobis term is the squared
norm of ``(x - mu_k) @ U_k`` and ``log det Sigma_k^{-1/2} = sum log diag U_k``: no
matrix is ever inverted explicitly, and the batched form is one matrix product
``x @ [U_1 ... U_K]`` (see ``_mahalanobis_sq``).
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import as_float_array, check_choice, check_finite, is_concrete

__all__ = ["GMM", "make_gmm", "log_prob", "responsibilities", "bic", "COVARIANCE_TYPES"]

COVARIANCE_TYPES = ("full", "diag")


@flax.struct.dataclass
class GMM:
    """A Gaussian mixture model (pytree; fields are leaves unless noted).

    Attributes:
        weights: ``[K]`` mixing coefficients ``pi_k``, summing to one.
        means: ``[K, D]`` component means ``mu_k``.
        covariances: ``[K, D, D]`` component covariances ``Sigma_k`` (diagonal
            matrices when ``covariance_type == "diag"``).
        precisions_cholesky: ``[K, D, D]`` upper-triangular ``U_k`` with
            ``Sigma_k^{-1} = U_k U_k^T``.
        log_likelihood: ``[]`` mean log-likelihood of the training data under these
            parameters (0 for a mixture built by ``make_gmm``).
        n_iter: ``[]`` int32 number of EM iterations run (0 for ``make_gmm``).
        converged: ``[]`` bool, whether EM stopped on ``tol`` before ``max_iter``.
        covariance_type: static, ``"full"`` or ``"diag"``.
    """

    weights: jax.Array  # [K]
    means: jax.Array  # [K, D]
    covariances: jax.Array  # [K, D, D]
    precisions_cholesky: jax.Array  # [K, D, D]
    log_likelihood: jax.Array  # []
    n_iter: jax.Array  # [] int32
    converged: jax.Array  # [] bool
    covariance_type: str = flax.struct.field(pytree_node=False, default="full")

    @property
    def num_components(self) -> int:
        return int(self.means.shape[-2])

    @property
    def num_features(self) -> int:
        return int(self.means.shape[-1])


def precision_cholesky(covariances: jax.Array) -> jax.Array:
    """Upper-triangular ``U`` with ``Sigma^{-1} = U U^T``, for ``[..., D, D]`` covariances.

    With ``Sigma = L L^T`` (lower Cholesky), ``Sigma^{-1} = L^{-T} L^{-1}``, so
    ``U = L^{-T}``; it is obtained by a triangular solve, not by inverting Sigma.
    """
    chol = jnp.linalg.cholesky(covariances)
    eye = jnp.broadcast_to(jnp.eye(covariances.shape[-1], dtype=covariances.dtype),
                           covariances.shape)
    inv_l = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
    return jnp.swapaxes(inv_l, -1, -2)


def _mahalanobis_sq(x: jax.Array, means: jax.Array, prec_chol: jax.Array) -> jax.Array:
    """Squared Mahalanobis distances ``[N, K]`` of ``x[N, D]`` to every component.

    ``||(x - mu_k) U_k||^2`` is computed as ``x @ U_k - mu_k @ U_k``: one GEMM of
    ``x`` with the K factors side by side, which is the bulk of an E-step.
    Both sides are shifted by the centre of the means first, so that the
    difference of the two products loses little precision in float32 when the
    data sit far from the origin.
    """
    k, d, _ = prec_chol.shape
    centre = jax.lax.stop_gradient(jnp.mean(means, axis=0))
    x = x - centre
    means = means - centre
    stacked = jnp.transpose(prec_chol, (1, 0, 2)).reshape(d, k * d)  # [D, K*D]
    y = (x @ stacked).reshape(x.shape[0], k, d)  # [N, K, D]
    y = y - jnp.einsum("kd,kde->ke", means, prec_chol)[None]
    return jnp.sum(y * y, axis=-1)


def _log_det_prec_chol(prec_chol: jax.Array) -> jax.Array:
    """``[K]`` log det of each U, i.e. ``-0.5 log det Sigma_k``."""
    return jnp.sum(jnp.log(jnp.diagonal(prec_chol, axis1=-2, axis2=-1)), axis=-1)


def _weighted_log_densities(gmm: GMM, x: jax.Array) -> jax.Array:
    """``[N, K]`` values of ``log pi_k + log N(x_n | mu_k, Sigma_k)``."""
    d = x.shape[-1]
    maha = _mahalanobis_sq(x, gmm.means, gmm.precisions_cholesky)
    log_gauss = -0.5 * (d * math.log(2.0 * math.pi) + maha) \
        + _log_det_prec_chol(gmm.precisions_cholesky)[None]
    return log_gauss + jnp.log(gmm.weights)[None]


def _check_gmm_input(gmm: GMM, x, name: str = "x") -> jax.Array:
    x = as_float_array(name, x, rank=2)
    if x.shape[1] != gmm.num_features:
        raise ValueError(
            f"{name} must have {gmm.num_features} features (the mixture's dimension), "
            f"got shape {tuple(x.shape)}")
    return x.astype(gmm.means.dtype)


def make_gmm(weights, means, covariances, *, covariance_type: str = "full") -> GMM:
    """Builds a mixture from given parameters.

    Args:
        weights: ``[K]`` non-negative mixing coefficients (normalised here).
        means: ``[K, D]``.
        covariances: ``[K, D, D]`` symmetric positive-definite matrices, or ``[K, D]``
            variances with ``covariance_type="diag"``.
        covariance_type: ``"full"`` or ``"diag"``.

    Returns:
        A ``GMM`` with ``n_iter = 0``.

    Example:
        >>> g = make_gmm([0.5, 0.5], [[0.0], [3.0]], [[[1.0]], [[1.0]]])
        >>> log_prob(g, [[0.0]]).shape
        (1,)
    """
    check_choice("covariance_type", covariance_type, COVARIANCE_TYPES)
    weights = as_float_array("weights", weights, rank=1)
    means = as_float_array("means", means, rank=2)
    covariances = as_float_array("covariances", covariances)
    k, d = means.shape
    if k < 1:
        raise ValueError("means must hold at least one component, got shape (0, D)")
    if weights.shape != (k,):
        raise ValueError(f"weights must have shape ({k},) to match means {tuple(means.shape)}, "
                         f"got {tuple(weights.shape)}")
    if covariance_type == "diag" and covariances.ndim == 2:
        if covariances.shape != (k, d):
            raise ValueError(f"covariances (diag) must have shape ({k}, {d}), "
                             f"got {tuple(covariances.shape)}")
        # eagerly where it can be: a caller's jit that closes over concrete variances
        # would otherwise turn them into a tracer and skip the value checks below
        with jax.ensure_compile_time_eval():
            covariances = jax.vmap(jnp.diag)(covariances)
    if covariances.shape != (k, d, d):
        raise ValueError(f"covariances must have shape ({k}, {d}, {d}), "
                         f"got {tuple(covariances.shape)}")
    if is_concrete(weights, covariances):  # value checks on concrete arrays only
        w = np.asarray(weights)
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"weights must be non-negative with a positive sum, got {w}")
        c = np.asarray(covariances, dtype=np.float64)
        if not np.allclose(c, np.swapaxes(c, -1, -2), rtol=1e-5, atol=1e-8):
            raise ValueError("covariances must be symmetric")
        if covariance_type == "diag":
            off = c - np.einsum("kd,de->kde", np.diagonal(c, axis1=1, axis2=2), np.eye(d))
            if np.abs(off).max() > 0:
                raise ValueError("covariances must be diagonal for covariance_type='diag'")
        if (np.linalg.eigvalsh(c) <= 0).any():
            raise ValueError("covariances must be positive definite")
    dtype = means.dtype
    prec = precision_cholesky(covariances.astype(dtype))
    check_finite("covariances (their Cholesky factors)", prec)
    return GMM(weights=(weights / weights.sum()).astype(dtype), means=means,
               covariances=covariances.astype(dtype), precisions_cholesky=prec,
               log_likelihood=jnp.zeros((), dtype), n_iter=jnp.zeros((), jnp.int32),
               converged=jnp.zeros((), bool), covariance_type=covariance_type)


@jax.jit
def _log_prob(gmm: GMM, x: jax.Array) -> jax.Array:
    return jax.nn.logsumexp(_weighted_log_densities(gmm, x), axis=-1)


@jax.jit
def _responsibilities(gmm: GMM, x: jax.Array) -> jax.Array:
    return jax.nn.softmax(_weighted_log_densities(gmm, x), axis=-1)


def log_prob(gmm: GMM, x) -> jax.Array:
    """Log-density of the mixture, ``log sum_k pi_k N(x | mu_k, Sigma_k)``.

    Args:
        gmm: the mixture.
        x: ``[N, D]`` points.

    Returns:
        ``[N]`` log-densities (computed with ``logsumexp``, so far-away points give
        large negative values, not ``-inf``).
    """
    return _log_prob(gmm, _check_gmm_input(gmm, x))


def responsibilities(gmm: GMM, x) -> jax.Array:
    """Posterior component probabilities ``P(k | x_n)``.

    Args:
        gmm: the mixture.
        x: ``[N, D]`` points.

    Returns:
        ``[N, K]`` rows summing to one (a softmax in log space).
    """
    return _responsibilities(gmm, _check_gmm_input(gmm, x))


def num_parameters(gmm: GMM) -> int:
    """Free parameters: ``K-1`` weights, ``K D`` means and the covariances."""
    k, d = gmm.num_components, gmm.num_features
    cov = k * d * (d + 1) // 2 if gmm.covariance_type == "full" else k * d
    return (k - 1) + k * d + cov


def bic(gmm: GMM, x) -> jax.Array:
    """Bayesian information criterion, ``-2 sum_n log p(x_n) + p log N`` (lower is better).

    Args:
        gmm: the mixture.
        x: ``[N, D]`` points.

    Returns:
        ``[]`` the BIC, with ``p`` the number of free parameters.
    """
    x = _check_gmm_input(gmm, x)
    n = x.shape[0]
    return -2.0 * jnp.sum(_log_prob(gmm, x)) + num_parameters(gmm) * math.log(n)

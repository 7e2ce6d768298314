"""Cholesky factors and triangular solves of small matrices, in plain array operations.

The GMR expert factorises one small covariance per frame (the moment-matched
``Sigma^O(x)`` of every modality, 3x3 for a force) and solves against the input
covariances of every component for every frame. On the CPU, jax lowers
``jnp.linalg.cholesky`` and ``jax.scipy.linalg.solve_triangular`` to LAPACK calls
that split a large batch over XLA's intra-op thread pool and wait for the parts.
When two such calls run side by side in one program (one per modality, or the two
solves of the conditioning) and each holds a thread of the pool, both wait for work
that no free thread can run: with jaxlib 0.10.2 on a 2-core machine the full
experiment's ``score gmr`` stage stopped there and never resumed (two batched solves
of 100k 3x3 systems in one jitted function are enough to reproduce it).

The functions here unroll the textbook algorithms over the matrix side ``m`` (known
when tracing) into element-wise operations on the batch, which XLA fuses; there is
no library call to wait on, and for the small ``m`` of these experts the unrolled
form is also cheaper than a batched LAPACK call per tiny matrix. The factor takes
about ``m^3 / 6`` multiply-adds, each its own operation in the graph, so they suit
blocks of a few dozen dims at most.

Cholesky-Banachiewicz, for ``A = L L^T`` with ``L`` lower triangular:

    L_jj = sqrt(A_jj - sum_{k<j} L_jk^2)
    L_ij = (A_ij - sum_{k<j} L_ik L_jk) / L_jj        (i > j)

Forward substitution, for ``L z = b``:

    z_j = (b_j - sum_{k<j} L_jk z_k) / L_jj

A pivot below zero gives NaN in that column of the factor and in everything computed
from it (jax's LAPACK factor makes the whole matrix NaN instead); a pivot of exactly
zero gives an infinite distance. The covariances here are regularised (EM's
``reg_covar``), so neither arises from a fitted mixture.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["solve_lower_small", "mahalanobis_small"]


def _side(a: jax.Array, name: str) -> int:
    if a.ndim < 2 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"{name} must be [..., m, m] square matrices, got shape {a.shape}")
    return a.shape[-1]


def _factor(a: jax.Array, m: int) -> list:
    """Entries ``low[i][j]`` (``i >= j``, each ``[...]``) of the Cholesky factor of ``a``."""
    low = [[None] * m for _ in range(m)]
    for j in range(m):
        s = a[..., j, j]
        for k in range(j):
            s = s - low[j][k] * low[j][k]
        low[j][j] = jnp.sqrt(s)
        for i in range(j + 1, m):
            s = a[..., i, j]
            for k in range(j):
                s = s - low[i][k] * low[j][k]
            low[i][j] = s / low[j][j]
    return low


def _forward(low: list, b: jax.Array, m: int) -> list:
    """Entries ``z[j]`` of the solution of ``L z = b`` from ``L``'s entries ``low``."""
    z = []
    for j in range(m):
        s = b[..., j]
        for k in range(j):
            s = s - low[j][k] * z[k]
        z.append(s / low[j][j])
    return z


def _check_rhs(b: jax.Array, m: int, name: str):
    if b.shape[-1:] != (m,):
        raise ValueError(f"{name} must end in the matrices' side {m}, got shape {b.shape}")


def solve_lower_small(l: jax.Array, b: jax.Array) -> jax.Array:
    """Solves ``L z = b`` for vectors, by forward substitution.

    Args:
        l: ``[..., m, m]`` lower triangular factors (the upper triangle is not read).
        b: ``[..., m]`` right-hand sides; the batch dims broadcast against ``l``'s.

    Returns:
        ``[..., m]`` solutions ``z``.
    """
    m = _side(l, "l")
    _check_rhs(b, m, "b")
    low = [[l[..., i, j] if j <= i else None for j in range(m)] for i in range(m)]
    return jnp.stack(_forward(low, b, m), axis=-1)


def mahalanobis_small(cov: jax.Array, resid: jax.Array) -> jax.Array:
    """Mahalanobis distances ``sqrt(r^T Sigma^{-1} r)`` of small blocks, element-wise.

    The factor is never assembled as a matrix: its entries go straight into the forward
    substitution, so the computation is multiplies, adds, divides and square roots on
    the batch and a sum (the ONNX export of the detector reuses it as such).

    Args:
        cov: ``[..., m, m]`` covariances (only the lower triangle is read).
        resid: ``[..., m]`` residuals (batch dims broadcast against ``cov``'s).

    Returns:
        ``[...]`` distances ``||L^{-1} r||`` with ``Sigma = L L^T``.

    Raises:
        ValueError: ``cov`` is not a batch of square matrices, or ``resid`` does not
            end in their side.
    """
    cov, resid = jnp.asarray(cov), jnp.asarray(resid)
    m = _side(cov, "cov")
    _check_rhs(resid, m, "resid")
    z = jnp.stack(_forward(_factor(cov, m), resid, m), axis=-1)
    return jnp.sqrt(jnp.sum(z * z, axis=-1))

"""The confidence of a thresholded score, eq. 5 of seed 002 (§III-B), shared by every expert.

A leaf module: it imports nothing from ivadjax, so every expert (``ivadjax.gmm``'s
GMR detector, the visual experts in ``ivadjax.moe``) uses the one definition
without importing another expert's package.

The paper writes eq. 5 as ``sigma(-alpha (eps - 1))`` for ``eps > 1`` and
``sigma(alpha (eps - 1))`` for ``eps <= 1`` with ``sigma(x) = 1 / (1 + e^x)``, i.e. the
usual logistic sigmoid with its sign flipped. In the usual sigmoid both cases are
``sigmoid(alpha |eps - 1|)``: 0.5 at the threshold, rising towards 1 away from it
on either side.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["confidence"]


def confidence(eps: jax.Array, alpha) -> jax.Array:
    """Eq. 5: ``sigmoid(alpha (eps - 1))`` above the threshold, ``sigmoid(-alpha (eps - 1))`` below.

    Args:
        eps: ``[...]`` scores relative to their threshold (``eps > 1`` is an anomaly).
        alpha: slope (>= 0), a scalar or broadcastable to ``eps``. A slope of 0 gives
            0.5 at every ``eps``, and ``eps = 1`` gives 0.5 at every slope, infinite
            ones included (never the NaN of ``0 * inf``).

    Returns:
        ``[...]`` confidences in [0.5, 1].

    Example:
        >>> import jax.numpy as jnp
        >>> [round(float(c), 3) for c in confidence(jnp.array([0.0, 1.0, 2.0]), 2.0)]
        [0.881, 0.5, 0.881]
    """
    d = jnp.abs(eps - 1.0)
    flat = (d == 0) | ((jnp.asarray(alpha) == 0) & jnp.isinf(d))
    # The product is taken only where neither factor is 0 (the inner where keeps the
    # discarded branch, and so the gradient, free of 0 * inf).
    return jax.nn.sigmoid(jnp.where(flat, 0.0, alpha * jnp.where(flat, 1.0, d)))

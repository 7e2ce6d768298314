"""The per-frame GMR scoring as a graph of matmuls and elementwise ops, for ONNX.

``scoring_function(detector)`` returns ``f(x_in[N, I], x_out[N, O], thresholds[M, K],
alpha[]) -> (score, eps, pred, conf)`` (each ``[N]``) computing what
``ivadjax.gmm.gmr_detect`` computes, with the thresholds and the confidence slope as
inputs, not constants. Everything that does not depend on the frame is factored at
export time (the inverse Cholesky factor of each component's input covariance, the
regression gains, the conditional covariances), so the graph needs no Cholesky or
triangular solve: the per-frame ``m x m`` moment-matched covariance of each modality is
factored by an unrolled Cholesky (``ivadjax.gmm.mahalanobis_small``; m is small and
static: 3 for a force, 1 for a distance), which is elementwise ops, stacks and a sum.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax.gmm import GMRDetector, gmr_confidence, mahalanobis_small

__all__ = ["scoring_function", "export_onnx_bytes", "factors"]


def factors(detector: GMRDetector) -> dict:
    """Frame-independent factors of the mixture, in float64 numpy.

    Returns:
        dict with ``linv [K, I, I]`` (inverse lower Cholesky factor of Sigma_k^II),
        ``log_norm [K]`` (log pi_k - log det L_k - I/2 log 2 pi), ``mu_i [K, I]``,
        ``mu_o [K, O]``, ``gain [K, O, I]`` and ``cond_cov [K, O, O]``.
    """
    g = detector.gmm
    w = np.asarray(g.weights, np.float64)
    mu = np.asarray(g.means, np.float64)
    cov = np.asarray(g.covariances, np.float64)
    i = detector.num_inputs
    s_ii, s_oi, s_oo = cov[:, :i, :i], cov[:, i:, :i], cov[:, i:, i:]
    chol = np.linalg.cholesky(s_ii)
    linv = np.linalg.solve(chol, np.broadcast_to(np.eye(i), chol.shape))
    gain = s_oi @ (np.swapaxes(linv, 1, 2) @ linv)
    cc = s_oo - gain @ np.swapaxes(s_oi, 1, 2)
    log_det = np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    return {"linv": linv, "log_norm": np.log(w) - log_det - 0.5 * i * math.log(2 * math.pi),
            "mu_i": mu[:, :i], "mu_o": mu[:, i:], "gain": gain,
            "cond_cov": 0.5 * (cc + np.swapaxes(cc, 1, 2))}


def scoring_function(detector: GMRDetector, dtype=jnp.float32):
    """The detector's per-frame scoring with thresholds and alpha as arguments.

    Args:
        detector: a fitted ``GMRDetector``.
        dtype: the graph's float type.

    Returns:
        ``f(x_in[N, I], x_out[N, O], thresholds[M, K], alpha[]) -> (score, eps, pred, conf)``,
        each ``[N]``, modalities fused as ``gmr_detect`` does.
    """
    c = {k: jnp.asarray(v, dtype) for k, v in factors(detector).items()}
    num_k = int(detector.gmm.num_components)
    mods = [tuple(int(d) for d in dims) for dims in detector.modality_dims]

    def f(x_in, x_out, thresholds, alpha):
        diff = x_in[:, None, :] - c["mu_i"][None]  # [N, K, I]
        z = jnp.einsum("kij,nkj->nki", c["linv"], diff)
        logits = c["log_norm"][None] - 0.5 * jnp.sum(z * z, axis=-1)  # [N, K]
        logits = logits - jnp.max(logits, axis=1, keepdims=True)
        e = jnp.exp(logits)
        w = e / jnp.sum(e, axis=1, keepdims=True)
        k = jnp.argmax(w, axis=1)
        onehot = (k[:, None] == jnp.arange(num_k)[None]).astype(dtype)  # [N, K]
        means = c["mu_o"][None] + jnp.einsum("koi,nki->nko", c["gain"], diff)  # [N, K, O]
        mean = jnp.einsum("nk,nko->no", w, means)
        dev = means - mean[:, None, :]  # centred, as ivadjax/gmm/_gmr.py
        cov = (jnp.einsum("nk,koq->noq", w, c["cond_cov"])
               + jnp.einsum("nk,nko,nkq->noq", w, dev, dev))
        resid = x_out - mean
        dist = []
        for dims in mods:
            sub = jnp.stack([jnp.stack([0.5 * (cov[:, a, b] + cov[:, b, a]) for b in dims], -1)
                             for a in dims], -2)  # [N, m, m]
            dist.append(mahalanobis_small(sub, jnp.stack([resid[:, a] for a in dims], -1)))
        dist = jnp.stack(dist)  # [M, N]
        thr = jnp.einsum("nk,mk->mn", onehot, thresholds)  # [M, N]
        eps = dist / thr
        conf = gmr_confidence(eps, alpha)
        pred_m = eps > 1.0
        pred = jnp.any(pred_m, axis=0)
        conf_anom = jnp.max(jnp.where(pred_m, conf, -jnp.inf), axis=0)
        fused_conf = jnp.where(pred, conf_anom, jnp.max(conf, axis=0))
        top = jnp.argmax(eps, axis=0)
        sel = (top[None] == jnp.arange(len(mods))[:, None]).astype(dtype)  # [M, N]
        return (jnp.sum(sel * dist, axis=0), jnp.sum(sel * eps, axis=0), pred, fused_conf)

    return f


def export_onnx_bytes(detector: GMRDetector, *, opset: int = 17) -> bytes:
    """Converts ``scoring_function(detector)`` with ``jax2onnx``; a dynamic batch axis N.

    Graph inputs: ``x_in`` float32 ``[N, I]``, ``x_out`` float32 ``[N, O]``,
    ``thresholds`` float32 ``[M, K]``, ``alpha`` float32 ``[]``. Outputs: ``score``,
    ``eps``, ``conf`` float32 ``[N]`` and ``pred`` bool ``[N]``.
    """
    try:
        from jax2onnx import to_onnx
    except ImportError:  # pragma: no cover
        raise ImportError("the ONNX export needs jax2onnx (pip install jax2onnx)") from None
    f = scoring_function(detector)
    i, o = detector.num_inputs, detector.num_outputs
    m, k = len(detector.modality_names), int(detector.gmm.num_components)
    model = to_onnx(
        f,
        inputs=[("N", i), ("N", o), jax.ShapeDtypeStruct((m, k), jnp.float32),
                jax.ShapeDtypeStruct((), jnp.float32)],
        model_name="ivadjax_gmr_detector", opset=opset,
        input_names=["x_in", "x_out", "thresholds", "alpha"],
        output_names=["score", "eps", "pred", "conf"])
    return model.SerializeToString()

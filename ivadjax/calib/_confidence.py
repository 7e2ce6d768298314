"""Confidence calibration: the eq. 5 slope by maximum likelihood, ECE, reliability bins.

Eq. 5's confidence in the decision ``pred = eps > 1`` is ``sigmoid(alpha |eps - 1|)``;
read as a probability of anomaly it is

    p(anomaly | eps) = sigmoid(alpha (eps - 1))

(= conf when pred, 1 - conf otherwise). ``fit_confidence_slope`` minimises the negative
log-likelihood of validation labels y under it,

    NLL(alpha) = sum_n softplus(-z_n) y_n + softplus(z_n) (1 - y_n),  z_n = alpha (eps_n - 1),

with ``jaxopt.LBFGS``. It is convex in alpha (a one-parameter logistic regression with a
fixed offset); the slope must be >= 0, so the result is the unconstrained optimum
clipped at 0 (the constrained optimum of a convex function on a half-line).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxopt
import numpy as np

from ivadjax._checks import as_float_array, check_int, check_range
from ivadjax.gmm import GMRDetector, gmr_detect

__all__ = ["confidence_nll", "fit_confidence_slope", "calibrate_confidence",
           "fit_temperature", "reliability_bins", "expected_calibration_error"]


def _labels(name, y, n):
    y = np.asarray(y)
    if y.shape != (n,):
        raise ValueError(f"{name} must have shape [N] = ({n},), got {y.shape}")
    if not np.isin(y, (0, 1)).all():
        raise ValueError(f"{name} must hold 0/1 (or bool) values")
    return y.astype(np.float32)


def confidence_nll(alpha, eps, labels, weights=None):
    """Mean NLL of ``labels`` under ``p = sigmoid(alpha (eps - 1))`` (jax, differentiable).

    Args:
        alpha: ``[]`` slope.
        eps: ``[N]`` distances relative to the threshold.
        labels: ``[N]`` 1 for anomalous frames, 0 for normal.
        weights: optional ``[N]`` sample weights.
    """
    z = alpha * (eps - 1.0)
    per = labels * jax.nn.softplus(-z) + (1.0 - labels) * jax.nn.softplus(z)
    if weights is None:
        return jnp.mean(per)
    return jnp.sum(weights * per) / jnp.sum(weights)


@jax.jit
def _fit_slope(eps, labels, weights, init):
    solver = jaxopt.LBFGS(fun=lambda a: confidence_nll(a, eps, labels, weights),
                          maxiter=200, tol=1e-7)
    res = solver.run(init)
    return res.params, res.state.value


def fit_confidence_slope(eps, labels, *, init: float = 1.0, weights=None) -> float:
    """Fits eq. 5's slope alpha by minimising ``confidence_nll`` with jaxopt L-BFGS.

    Args:
        eps: ``[N]`` the expert's eps on validation frames (normal and anomalous).
        labels: ``[N]`` ground truth, 1/True = anomalous.
        init: starting slope.
        weights: optional ``[N]`` sample weights (e.g. to balance classes).

    Returns:
        The fitted slope, a float >= 0.
    """
    eps = as_float_array("eps", eps, rank=1)
    if eps.shape[0] == 0:
        raise ValueError("eps must hold at least one frame, got none")
    y = jnp.asarray(_labels("labels", labels, eps.shape[0]), eps.dtype)
    w = jnp.ones_like(eps) if weights is None else as_float_array("weights", weights, rank=1)
    if w.shape != eps.shape:
        raise ValueError(f"weights must have shape {tuple(eps.shape)}, got {tuple(w.shape)}")
    wn = np.asarray(w)
    if (wn < 0).any() or not wn.sum() > 0:
        raise ValueError("weights must be non-negative with a positive sum")
    init = check_range("init", init)
    alpha, _ = _fit_slope(eps, y, w.astype(eps.dtype), jnp.asarray(init, eps.dtype))
    return max(float(alpha), 0.0)


def calibrate_confidence(detector: GMRDetector, x_in, x_out, labels, **kwargs) -> GMRDetector:
    """The detector with ``alpha`` fitted on labelled validation frames (decisions unchanged).

    Args:
        detector: a (threshold-calibrated) ``GMRDetector``.
        x_in, x_out: ``[N, I]``, ``[N, O]`` validation frames that no fit used.
        labels: ``[N]`` ground truth per frame.
        **kwargs: passed to ``fit_confidence_slope``.
    """
    eps = gmr_detect(detector, x_in, x_out).eps
    alpha = fit_confidence_slope(eps, labels, **kwargs)
    return detector.replace(alpha=jnp.asarray(alpha, detector.alpha.dtype))


@jax.jit
def _fit_temp(logits, labels, init):
    def nll(log_t):
        lp = jax.nn.log_softmax(logits / jnp.exp(log_t), axis=-1)
        return -jnp.mean(jnp.take_along_axis(lp, labels[:, None], axis=1))
    res = jaxopt.LBFGS(fun=nll, maxiter=200, tol=1e-7).run(jnp.log(init))
    return jnp.exp(res.params)


def fit_temperature(logits, labels, *, init: float = 1.0) -> float:
    """Temperature scaling: ``T`` minimising the NLL of ``softmax(logits / T)`` (L-BFGS
    on log T, so T > 0). For a gate over E experts, ``logits [N, E]`` and ``labels [N]``
    the index of the expert that should win.

    Returns:
        ``T`` as a float.
    """
    logits = as_float_array("logits", logits, rank=2)
    if logits.shape[0] == 0 or logits.shape[1] == 0:
        raise ValueError(f"logits must be [N, E] with N, E >= 1, got shape {tuple(logits.shape)}")
    labels = np.asarray(labels)
    if labels.shape != (logits.shape[0],) or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels must be integers of shape ({logits.shape[0]},), got "
                         f"{labels.dtype} {labels.shape}")
    if labels.min() < 0 or labels.max() >= logits.shape[1]:
        raise ValueError(f"labels must be in [0, {logits.shape[1]})")
    init = check_range("init", init, low=0.0, low_open=True)
    return float(_fit_temp(logits, jnp.asarray(labels, jnp.int32),
                           jnp.asarray(init, logits.dtype)))


def reliability_bins(conf, correct, num_bins: int = 10, *, low: float = 0.0,
                     high: float = 1.0) -> dict:
    """Equal-width confidence bins (numpy): the reliability diagram's data.

    Bin b covers ``[low + b w, low + (b + 1) w)``, the last one closed at ``high``.

    Args:
        conf: ``[N]`` confidence of each decision.
        correct: ``[N]`` whether the decision was right.
        num_bins: number of bins.
        low, high: the confidence range (eq. 5's confidences lie in [0.5, 1]).

    Returns:
        dict of ``[num_bins]`` arrays ``edges`` (``[num_bins + 1]``), ``count``,
        ``confidence`` (mean conf, NaN if empty), ``accuracy`` (NaN if empty).
    """
    conf = np.asarray(conf, np.float64).reshape(-1)
    correct = np.asarray(correct, np.float64).reshape(-1)
    if conf.shape != correct.shape:
        raise ValueError(f"conf and correct must have the same shape, got {conf.shape} and "
                         f"{correct.shape}")
    num_bins = check_int("num_bins", num_bins, minimum=1)
    low, high = check_range("low", low), check_range("high", high)
    if not high > low:
        raise ValueError(f"high must be > low, got low={low}, high={high}")
    if conf.size == 0:
        raise ValueError("conf must hold at least one confidence, got none")
    if not (np.isfinite(conf).all() and conf.min() >= low and conf.max() <= high):
        raise ValueError(f"conf must be finite and within [low, high] = [{low:g}, {high:g}], "
                         f"got min {conf.min()}, max {conf.max()}")
    edges = np.linspace(low, high, num_bins + 1)
    idx = np.clip(((conf - low) / (high - low) * num_bins).astype(int), 0, num_bins - 1)
    count = np.bincount(idx, minlength=num_bins).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.bincount(idx, conf, num_bins) / count
        acc = np.bincount(idx, correct, num_bins) / count
    return {"edges": edges, "count": count, "confidence": mean_conf, "accuracy": acc}


def expected_calibration_error(conf, correct, num_bins: int = 10, *, low: float = 0.0,
                               high: float = 1.0) -> float:
    """ECE = sum_b (n_b / N) |accuracy_b - confidence_b| over equal-width bins.

    Args:
        conf: ``[N]`` confidences of the decisions.
        correct: ``[N]`` whether each decision was right (``pred == label``).
        num_bins, low, high: see ``reliability_bins``.
    """
    b = reliability_bins(conf, correct, num_bins, low=low, high=high)
    ok = b["count"] > 0
    return float(np.sum(b["count"][ok] * np.abs(b["accuracy"][ok] - b["confidence"][ok]))
                 / b["count"].sum())

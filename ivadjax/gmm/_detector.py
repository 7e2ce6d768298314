"""The GMR anomaly detector of seed 002 (§III-B, eqs. 3-5).

At each frame, GMR predicts the expected outputs (e.g. contact force) from the
measured inputs (e.g. end-effector pose relative to the object). Per output modality m
(a named group of output dims):

    D_M      = sqrt((xi^O - mu^O)^T (Sigma^O)^{-1} (xi^O - mu^O))          (eq. 3)
    eps      = D_M / D_max^k,   k = argmax_k P(k | xi^I)                   (eq. 4)
    pred     = eps > 1
    conf     = sigmoid(alpha |eps - 1|)                                     (eq. 5)

``D_max^k`` is the largest distance among the training points assigned to component k
(or a quantile of them, ``threshold_quantile < 1``, so a single outlier among the
demonstrations does not set the threshold). Eq. 5 in the paper writes the logistic
function with flipped signs; both cases say the same thing: the confidence is 0.5 at
the threshold and rises towards 1 away from it, on either side.

Modalities are fused as in the paper: anomaly if any modality says so; the confidence
is the largest among the anomalous modalities, or the largest over all when none is.
"""

from __future__ import annotations

import functools
from typing import Mapping, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ivadjax._checks import all_finite, as_float_array, check_dims, is_concrete
from ivadjax._confidence import confidence  # eq. 5, shared by every expert
from ivadjax._types import ExpertOutput
from ivadjax.gmm._em import fit_gmm
from ivadjax.gmm._gmr import _condition
from ivadjax.gmm._mixture import GMM
from ivadjax.gmm._small_linalg import mahalanobis_small

__all__ = ["GMRDetector", "fit_gmr_detector", "make_gmr_detector", "gmr_detect",
           "gmr_detect_modalities"]


@flax.struct.dataclass
class GMRDetector:
    """A fitted GMR anomaly detector (pytree).

    ``d_max`` and ``alpha`` are leaves, so gradients can reach them when a fusion
    network learns the calibration.

    Attributes:
        gmm: the joint mixture over ``[inputs (I), outputs (O)]`` (D = I + O).
        d_max: ``[M, K]`` threshold ``D_max^k`` per modality and component.
        alpha: ``[]`` confidence slope of eq. 5.
        num_inputs: static I.
        modality_names: static names of the M modalities.
        modality_dims: static, per modality the indices into the O output dims.
    """

    gmm: GMM
    d_max: jax.Array  # [M, K]
    alpha: jax.Array  # []
    num_inputs: int = flax.struct.field(pytree_node=False, default=0)
    modality_names: tuple = flax.struct.field(pytree_node=False, default=())
    modality_dims: tuple = flax.struct.field(pytree_node=False, default=())

    @property
    def num_outputs(self) -> int:
        return self.gmm.num_features - self.num_inputs


def _check_modalities(modalities: Mapping[str, Sequence[int]], num_outputs: int):
    if not isinstance(modalities, Mapping) or not modalities:
        raise ValueError("modalities must be a non-empty mapping {name: [output dims]}, "
                         f"got {modalities!r}")
    names = tuple(str(n) for n in modalities)
    dims = tuple(check_dims(f"modalities[{n!r}]", modalities[n], num_outputs) for n in modalities)
    return names, dims


def _distances(det: GMRDetector, x_in: jax.Array, x_out: jax.Array):
    """Per modality Mahalanobis distances ``[M, N]`` and the active component ``[N]``."""
    i = det.num_inputs
    cond = _condition(det.gmm, x_in, tuple(range(i)), tuple(range(i, i + det.num_outputs)))
    k = jnp.argmax(cond.weights, axis=1)  # [N]
    resid = x_out - cond.mean  # [N, O]
    dists = []
    for dims in det.modality_dims:
        idx = jnp.array(dims)
        cov = cond.covariance[:, idx][:, :, idx]  # [N, m, m]
        dists.append(mahalanobis_small(cov, resid[:, idx]))  # no LAPACK call: _small_linalg
    return jnp.stack(dists), k


_distances_jit = jax.jit(_distances)


@jax.jit
def _detect_modalities(det: GMRDetector, x_in, x_out):
    dist, k = _distances(det, x_in, x_out)  # [M, N], [N]
    thr = det.d_max[:, k]  # [M, N]
    eps = dist / thr
    return ExpertOutput(score=dist, eps=eps, pred=eps > 1.0, conf=confidence(eps, det.alpha))


def _fuse_modalities(per: ExpertOutput) -> ExpertOutput:
    """Fuses per-modality outputs (fields ``[M, N]``) as the paper does: anomaly if any
    modality says so; confidence the largest among the anomalous modalities, else the
    largest over all; ``score`` and ``eps`` of the modality furthest past its threshold."""
    pred = jnp.any(per.pred, axis=0)
    conf_anom = jnp.max(jnp.where(per.pred, per.conf, -jnp.inf), axis=0)
    conf = jnp.where(pred, conf_anom, jnp.max(per.conf, axis=0))
    top = jnp.argmax(per.eps, axis=0)
    take = lambda a: jnp.take_along_axis(a, top[None], axis=0)[0]  # noqa: E731
    return ExpertOutput(score=take(per.score), eps=take(per.eps), pred=pred, conf=conf)


@jax.jit
def _detect(det: GMRDetector, x_in, x_out) -> ExpertOutput:
    return _fuse_modalities(_detect_modalities(det, x_in, x_out))


def _check_io(det: GMRDetector, x_in, x_out):
    x_in = as_float_array("x_in", x_in, rank=2)
    x_out = as_float_array("x_out", x_out, rank=2)
    if x_in.shape[1] != det.num_inputs:
        raise ValueError(f"x_in must have {det.num_inputs} columns, got shape {tuple(x_in.shape)}")
    if x_out.shape[1] != det.num_outputs:
        raise ValueError(f"x_out must have {det.num_outputs} columns, got shape "
                         f"{tuple(x_out.shape)}")
    if x_in.shape[0] != x_out.shape[0]:
        raise ValueError(f"x_in and x_out must have the same number of rows, got "
                         f"{x_in.shape[0]} and {x_out.shape[0]}")
    dtype = det.gmm.means.dtype
    return x_in.astype(dtype), x_out.astype(dtype)


def gmr_detect(detector: GMRDetector, x_in, x_out) -> ExpertOutput:
    """Scores frames with the GMR detector (eqs. 3-5, modalities fused).

    Args:
        detector: a fitted ``GMRDetector``.
        x_in: ``[N, I]`` measured inputs.
        x_out: ``[N, O]`` measured outputs.

    Returns:
        ``ExpertOutput`` with fields ``[N]``: ``score`` the Mahalanobis distance and
        ``eps`` the ratio of the modality furthest past its threshold, ``pred`` anomaly
        if any modality's ``eps > 1``, ``conf`` per the paper's fusion of modalities.
    """
    x_in, x_out = _check_io(detector, x_in, x_out)
    return _detect(detector, x_in, x_out)


def gmr_detect_modalities(detector: GMRDetector, x_in, x_out) -> dict:
    """Like ``gmr_detect`` but per modality: ``{name: ExpertOutput}`` with fields ``[N]``."""
    x_in, x_out = _check_io(detector, x_in, x_out)
    per = _detect_modalities(detector, x_in, x_out)
    return {name: ExpertOutput(*(f[m] for f in per))
            for m, name in enumerate(detector.modality_names)}


def make_gmr_detector(gmm: GMM, *, num_inputs: int, modalities: Mapping[str, Sequence[int]],
                      d_max, alpha: float = 1.0) -> GMRDetector:
    """Builds a detector from a given joint mixture and thresholds.

    Args:
        gmm: mixture over ``[inputs, outputs]``, inputs first.
        num_inputs: I, the number of leading input dims.
        modalities: ``{name: [output dim indices]}`` (indices into the O outputs).
        d_max: ``[M, K]`` thresholds, positive.
        alpha: confidence slope (>= 0).
    """
    o = gmm.num_features - int(num_inputs)
    if not 1 <= int(num_inputs) < gmm.num_features:
        raise ValueError(f"num_inputs must be in [1, {gmm.num_features - 1}], got {num_inputs}")
    names, dims = _check_modalities(modalities, o)
    d_max = as_float_array("d_max", d_max, rank=2)
    if d_max.shape != (len(names), gmm.num_components):
        raise ValueError(f"d_max must have shape ({len(names)}, {gmm.num_components}), "
                         f"got {tuple(d_max.shape)}")
    if is_concrete(d_max) and (np.asarray(d_max) <= 0).any():
        raise ValueError("d_max must be positive")
    if is_concrete(alpha) and not float(alpha) >= 0:
        raise ValueError(f"alpha must be >= 0, got {alpha!r}")
    return GMRDetector(gmm=gmm, d_max=d_max.astype(gmm.means.dtype),
                       alpha=jnp.asarray(alpha, gmm.means.dtype), num_inputs=int(num_inputs),
                       modality_names=names, modality_dims=dims)


@functools.partial(jax.jit, static_argnames=("k",))
def _thresholds(dist, comp, w, quantile, *, k: int):
    """``[M, K]`` weighted ``quantile`` of each modality's training distances per component.

    The quantile is the smallest training distance whose weighted cumulative share
    reaches ``quantile`` (so 1.0 gives the maximum, as in the paper). A component that
    no training point is assigned to falls back to the threshold over all points.
    """

    def one(d, member):  # d [N], member [N] weights of points in the group
        order = jnp.argsort(d)
        ds, ws = d[order], member[order]
        cum = jnp.cumsum(ws)
        total = cum[-1]
        idx = jnp.argmax(cum >= quantile * total - 1e-6 * total)
        return ds[idx], total > 0

    onehot = jax.nn.one_hot(comp, k, dtype=dist.dtype) * w[:, None]  # [N, K]
    per_k, has = jax.vmap(lambda d: jax.vmap(lambda m: one(d, m), in_axes=1)(onehot))(dist)
    overall, _ = jax.vmap(lambda d: one(d, w))(dist)  # [M]
    return jnp.where(has, per_k, overall[:, None])


def fit_gmr_detector(x_in, x_out, *, modalities: Mapping[str, Sequence[int]],
                     num_components: int, key, alpha: float = 1.0,
                     threshold_quantile: float = 1.0, covariance_type: str = "full",
                     max_iter: int = 100, tol: float = 1e-3, reg_covar: float = 1e-6,
                     weights=None, min_threshold: float = 1e-6) -> GMRDetector:
    """Fits the GMR detector on normal (successful) executions.

    A joint mixture over ``[x_in, x_out]`` is fitted by EM; each training point is
    assigned to ``k = argmax P(k | x_in)``, and ``D_max^k`` per modality is the
    largest (or the ``threshold_quantile``-th) Mahalanobis distance among the
    points assigned to k.

    Args:
        x_in: ``[N, I]`` inputs of the demonstrations (e.g. pose relative to the object).
        x_out: ``[N, O]`` outputs (e.g. contact force, distances).
        modalities: ``{name: [indices into the O outputs]}``, e.g.
            ``{"force": [0, 1, 2], "distance": [3]}``.
        num_components: K of the mixture.
        key: PRNG key for EM's initialisation.
        alpha: confidence slope of eq. 5 (>= 0).
        threshold_quantile: in (0, 1]; 1 is the paper's maximum, e.g. 0.99 ignores the
            top 1 % of training distances per component (robust to outliers).
        covariance_type, max_iter, tol, reg_covar: passed to ``fit_gmm``.
        weights: optional ``[N]`` sample weights (0 masks a sample out of both the fit
            and the thresholds).
        min_threshold: lower bound on every ``D_max`` (keeps ``eps`` finite when
            training outputs are noise-free).

    Returns:
        A ``GMRDetector``.
    """
    x_in = as_float_array("x_in", x_in, rank=2)
    x_out = as_float_array("x_out", x_out, rank=2)
    if x_in.shape[0] != x_out.shape[0]:
        raise ValueError(f"x_in and x_out must have the same number of rows, got "
                         f"{x_in.shape[0]} and {x_out.shape[0]}")
    if x_in.shape[1] < 1 or x_out.shape[1] < 1:
        raise ValueError(f"x_in and x_out need at least one column each, got shapes "
                         f"{tuple(x_in.shape)} and {tuple(x_out.shape)}")
    names, dims = _check_modalities(modalities, x_out.shape[1])
    if is_concrete(threshold_quantile) and not 0.0 < float(threshold_quantile) <= 1.0:
        raise ValueError(f"threshold_quantile must be in (0, 1], got {threshold_quantile!r}")
    if is_concrete(alpha) and not float(alpha) >= 0:
        raise ValueError(f"alpha must be >= 0, got {alpha!r}")
    x = jnp.concatenate([x_in, x_out], axis=1)
    gmm = fit_gmm(x, num_components, key=key, covariance_type=covariance_type,
                  max_iter=max_iter, tol=tol, reg_covar=reg_covar, weights=weights)
    w = jnp.ones((x.shape[0],), x.dtype) if weights is None else jnp.asarray(weights, x.dtype)
    i = x_in.shape[1]
    provisional = GMRDetector(gmm=gmm, d_max=jnp.ones((len(names), gmm.num_components), x.dtype),
                              alpha=jnp.asarray(alpha, x.dtype), num_inputs=i,
                              modality_names=names, modality_dims=dims)
    dist, comp = _distances_jit(provisional, x_in, x_out)
    d_max = _thresholds(dist, comp, w, jnp.asarray(threshold_quantile, x.dtype),
                        k=gmm.num_components)
    d_max = jnp.maximum(d_max, min_threshold)
    if is_concrete(d_max) and not all_finite(d_max):
        raise ValueError("x_out gave NaN/inf thresholds: the regression's covariance is "
                         "singular at some training frames; raise reg_covar (now "
                         f"{reg_covar}) or fit in float64")
    return provisional.replace(d_max=d_max)

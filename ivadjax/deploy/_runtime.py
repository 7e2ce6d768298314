"""The GMR detector's scoring in numpy (float64), for robots without jax.

Reimplements ``ivadjax.gmm.gmr_detect`` (seed 002 §III-B, eqs. 3-5) from the exported
mixture. Per frame n, with the joint mixture over ``[x_in (I), x_out (O)]``:

    w_k(x)      = softmax_k(log pi_k + log N(x | mu_k^I, Sigma_k^II))
    k*          = argmax_k w_k(x)
    mu^O(x)     = sum_k w_k (mu_k^O + A_k (x - mu_k^I)),  A_k = Sigma_k^OI (Sigma_k^II)^-1
    Sigma^O(x)  = sum_k w_k (Sigma_k^O|I + mu_k^O|I mu_k^O|I^T) - mu^O mu^O^T
    D_m         = sqrt(r_m^T (Sigma^O_mm)^-1 r_m),  r = x_out - mu^O          (eq. 3)
    eps_m       = D_m / thresholds[m, k*]                                     (eq. 4)
    conf_m      = sigmoid(alpha |eps_m - 1|)                                  (eq. 5)

and the modalities are fused as the jax path does: anomaly if any ``eps_m > 1``; the
confidence is the largest among the anomalous modalities, else the largest over all;
``score`` and ``eps`` are those of the modality with the largest ``eps``.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, NamedTuple

import numpy as np

from ivadjax.deploy._format import FormatError

__all__ = ["RuntimeOutput", "GMRRuntime", "SkillGMRRuntime", "OnnxGMRRuntime",
           "select_thresholds"]


class RuntimeOutput(NamedTuple):
    """Per-frame results, numpy arrays ``[N]`` (fields as ``ivadjax.moe.ExpertOutput``).

    Attributes:
        score: Mahalanobis distance of the modality furthest past its threshold.
        eps: that distance over its threshold; ``eps > 1`` is an anomaly.
        pred: bool, anomaly if any modality's ``eps > 1``.
        conf: confidence in ``pred`` (eq. 5, fused over modalities), in [0.5, 1].
    """

    score: np.ndarray
    eps: np.ndarray
    pred: np.ndarray
    conf: np.ndarray


def _sigmoid(x):
    # Stable for either sign: exp only of non-positive numbers.
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def confidence(eps, alpha):
    """Eq. 5 in numpy: ``sigmoid(alpha |eps - 1|)``."""
    return _sigmoid(float(alpha) * np.abs(np.asarray(eps, np.float64) - 1.0))


def select_thresholds(manifest: Mapping[str, Any], parameters: Mapping[str, Any],
                      arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """The ``[M, K]`` thresholds the runtime decides with.

    ``parameters["thresholds"]`` (with ``thresholds_shape``), unless the export has a
    calibration table and ``parameters["false_alarm_rate"]`` differs from the rate the
    thresholds were calibrated at: then the table's thresholds at the largest tabulated
    rate not above the requested one (so the false-alarm guarantee still holds).
    """
    m, k = len(manifest["modality_names"]), int(manifest["num_components"])
    want = (m, k) if manifest.get("kind") != "skill_gmr" else (len(manifest["skill_names"]), m, k)
    calibrated = manifest.get("calibrated_false_alarm_rate")
    rate = parameters.get("false_alarm_rate")
    if rate is not None and "table_rates" in arrays and calibrated is not None \
            and not math.isclose(float(rate), float(calibrated), rel_tol=1e-9, abs_tol=1e-12):
        rate = float(rate)
        if not 0.0 < rate < 1.0:
            raise ValueError(f"false_alarm_rate must be in (0, 1), got {rate!r}")
        rates = np.asarray(arrays["table_rates"], np.float64)
        ok = np.nonzero(rates <= rate * (1 + 1e-6))[0]  # rates are stored in float32
        if ok.size == 0:
            raise ValueError(f"false_alarm_rate {rate:g} is below the smallest calibrated rate "
                             f"{rates.min():g}; re-calibrate with more normal data to go lower")
        best = ok[np.argmax(rates[ok])]
        return np.asarray(arrays["table_thresholds"], np.float64)[best]
    if rate is not None and calibrated is None:
        raise ValueError("this export was not calibrated: false_alarm_rate cannot be set; "
                         "edit `thresholds` instead")
    if rate is not None and not math.isclose(float(rate), float(calibrated), rel_tol=1e-9,
                                             abs_tol=1e-12):
        raise ValueError(f"this export has no threshold table: false_alarm_rate must stay "
                         f"{calibrated:g} (the calibrated rate); edit `thresholds` instead")
    if "thresholds" not in parameters:
        raise FormatError("operator parameter 'thresholds' is missing")
    try:
        thr = np.asarray(parameters["thresholds"], np.float64).reshape(-1)
        shape = tuple(int(s) for s in parameters.get("thresholds_shape", want))
    except (TypeError, ValueError) as err:
        raise FormatError(f"operator parameters thresholds / thresholds_shape must be numbers: "
                          f"{err}") from None
    size = int(np.prod(want))
    if shape != want or thr.size != size:
        raise FormatError(f"thresholds must have shape {list(want)} ({size} values), got "
                          f"{thr.size} values with thresholds_shape {list(shape)}")
    thr = thr.reshape(want)
    if not (thr > 0).all():
        raise ValueError(f"thresholds must be positive, got {thr.tolist()}")
    return thr


def _check_io(x_in, x_out, num_in, num_out):
    x_in = np.asarray(x_in, np.float64)
    x_out = np.asarray(x_out, np.float64)
    if x_in.ndim != 2 or x_in.shape[1] != num_in:
        raise ValueError(f"x_in must have shape [N, {num_in}], got {x_in.shape}")
    if x_out.ndim != 2 or x_out.shape[1] != num_out:
        raise ValueError(f"x_out must have shape [N, {num_out}], got {x_out.shape}")
    if x_in.shape[0] != x_out.shape[0]:
        raise ValueError(f"x_in and x_out must have the same number of rows, got "
                         f"{x_in.shape[0]} and {x_out.shape[0]}")
    if not (np.isfinite(x_in).all() and np.isfinite(x_out).all()):
        raise ValueError("x_in and x_out must be finite")
    return x_in, x_out


def fuse(dist, eps, conf):
    """Fuses per-modality ``[M, N]`` results into a ``RuntimeOutput`` ``[N]``."""
    pred_m = eps > 1.0
    pred = pred_m.any(axis=0)
    conf_anom = np.where(pred_m, conf, -np.inf).max(axis=0)
    fused_conf = np.where(pred, conf_anom, conf.max(axis=0))
    top = np.argmax(eps, axis=0)[None]
    take = lambda a: np.take_along_axis(a, top, axis=0)[0]  # noqa: E731
    return RuntimeOutput(score=take(dist), eps=take(eps), pred=pred, conf=fused_conf)


class _Base:
    """Shared by the numpy and the ONNX runtime: manifest, parameters, thresholds."""

    def __init__(self, manifest, parameters, arrays, *, node_name=None, source=None):
        self.manifest = dict(manifest)
        self.parameters = dict(parameters)
        self._arrays = dict(arrays)
        self.node_name = node_name
        self.source = source
        self.thresholds = select_thresholds(self.manifest, self.parameters, self._arrays)
        self.alpha = float(self.parameters.get("alpha", 1.0))
        if not self.alpha >= 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha!r}")
        names = self.manifest["modality_names"]
        sizes = self.manifest["modality_sizes"]
        dims = self.manifest["modality_dims"]
        self.modalities = {}
        i = 0
        for n, s in zip(names, sizes):
            self.modalities[n] = [int(d) for d in dims[i:i + s]]
            i += s
        self.num_inputs = int(self.manifest["num_inputs"])
        self.num_outputs = int(self.manifest["num_outputs"])

    @property
    def input_names(self):
        return list(self.manifest["input_names"])

    @property
    def output_names(self):
        return list(self.manifest["output_names"])

    @property
    def false_alarm_rate(self):
        return self.parameters.get("false_alarm_rate")

    def with_parameters(self, **changes):
        """A runtime with some operator parameters changed (``thresholds`` ``[M, K]``,
        ``alpha``, ``false_alarm_rate``); the model arrays are shared.

        Setting ``thresholds`` alone resets ``false_alarm_rate`` to the calibrated rate, so
        that the given thresholds are the ones used (see ``select_thresholds``).
        """
        bad = set(changes) - {"thresholds", "alpha", "false_alarm_rate"}
        if bad:
            raise ValueError(f"only thresholds, alpha and false_alarm_rate may change, got {sorted(bad)}")
        params = dict(self.parameters)
        if "thresholds" in changes:
            thr = np.asarray(changes["thresholds"], np.float64)
            params["thresholds"] = thr.reshape(-1).tolist()
            params["thresholds_shape"] = list(thr.shape)
            if "false_alarm_rate" not in changes and self.manifest.get(
                    "calibrated_false_alarm_rate") is not None:
                params["false_alarm_rate"] = self.manifest["calibrated_false_alarm_rate"]
        for k in ("alpha", "false_alarm_rate"):
            if k in changes:
                params[k] = changes[k]
        return self._rebuild(params)

    def _rebuild(self, params):
        return type(self)(self.manifest, params, self._arrays, node_name=self.node_name,
                          source=self.source)


def _factor(w, mu, cov, i):
    """Frame-independent factors of one mixture (float64): see ``ivadjax.export.factors``."""
    w, mu, cov = (np.asarray(x, np.float64) for x in (w, mu, cov))
    s_ii, s_oi, s_oo = cov[:, :i, :i], cov[:, i:, :i], cov[:, i:, i:]
    try:
        chol = np.linalg.cholesky(s_ii)  # [K, I, I]
    except np.linalg.LinAlgError:
        raise FormatError("a component's input covariance is not positive definite") from None
    linv = np.linalg.solve(chol, np.broadcast_to(np.eye(i), chol.shape))  # [K, I, I]  L^-1
    gain = s_oi @ (np.swapaxes(linv, 1, 2) @ linv)  # [K, O, I]  Sigma^OI (Sigma^II)^-1
    cc = s_oo - gain @ np.swapaxes(s_oi, 1, 2)
    log_det = np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
    with np.errstate(divide="ignore"):
        log_norm = np.log(w) - log_det - 0.5 * i * math.log(2 * math.pi)  # [K]
    return {"linv": linv, "gain": gain, "cond_cov": 0.5 * (cc + np.swapaxes(cc, 1, 2)),
            "log_norm": log_norm, "mu_i": mu[:, :i], "mu_o": mu[:, i:]}


def _score_core(f, x_in, x_out, thresholds, modalities, alpha):
    """Per-modality ``(dist, eps, conf)`` ``[M, N]`` of checked float64 inputs."""
    return _score_core_full(f, x_in, x_out, thresholds, modalities, alpha)[:3]


def _score_core_full(f, x_in, x_out, thresholds, modalities, alpha):
    """``(dist, eps, conf)`` ``[M, N]`` and the active component ``[N]`` of every frame."""
    diff = x_in[:, None, :] - f["mu_i"][None]  # [N, K, I]
    z = np.einsum("kij,nkj->nki", f["linv"], diff)
    logits = f["log_norm"][None] - 0.5 * np.einsum("nki,nki->nk", z, z)
    logits -= logits.max(axis=1, keepdims=True)
    w = np.exp(logits)
    w /= w.sum(axis=1, keepdims=True)  # [N, K]
    k = np.argmax(w, axis=1)
    means = f["mu_o"][None] + np.einsum("koi,nki->nko", f["gain"], diff)  # [N, K, O]
    mean = np.einsum("nk,nko->no", w, means)
    dev = means - mean[:, None, :]  # centred, as ivadjax/gmm/_gmr.py
    cov = np.einsum("nk,koq->noq", w, f["cond_cov"]) + np.einsum("nk,nko,nkq->noq", w, dev, dev)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    resid = x_out - mean
    dists = []
    for dims in modalities:
        idx = np.asarray(dims)
        r = resid[:, idx]
        sol = np.linalg.solve(cov[:, idx][:, :, idx], r[..., None])[..., 0]
        dists.append(np.sqrt(np.maximum(np.einsum("nm,nm->n", r, sol), 0.0)))
    dist = np.stack(dists)  # [M, N]
    eps = dist / thresholds[:, k]
    return dist, eps, confidence(eps, alpha), k


class GMRRuntime(_Base):
    """The exported GMR detector, scored in numpy (float64).

    Made by ``ivadjax.deploy.load``. The mixture is factored once here (Cholesky of each
    component's input block, the regression gains and conditional covariances), so
    ``score`` is a few small matrix products per frame.
    """

    def __init__(self, manifest, parameters, arrays, **kw):
        super().__init__(manifest, parameters, arrays, **kw)
        self._f = _factor(arrays["gmm_weights"], arrays["gmm_means"], arrays["gmm_covariances"],
                          self.num_inputs)

    def _modalities(self, x_in, x_out):
        x_in, x_out = _check_io(x_in, x_out, self.num_inputs, self.num_outputs)
        return _score_core(self._f, x_in, x_out, self.thresholds, self.modalities.values(),
                           self.alpha)

    def score(self, x_in, x_out) -> RuntimeOutput:
        """Scores frames like ``ivadjax.gmm.gmr_detect``.

        Args:
            x_in: ``[N, I]`` inputs, columns as ``input_names``.
            x_out: ``[N, O]`` outputs, columns as ``output_names``.

        Returns:
            ``RuntimeOutput`` of numpy arrays ``[N]``.
        """
        return fuse(*self._modalities(x_in, x_out))

    def score_modalities(self, x_in, x_out) -> dict:
        """Per modality: ``{name: RuntimeOutput}`` with fields ``[N]``."""
        dist, eps, conf = self._modalities(x_in, x_out)
        return {n: RuntimeOutput(dist[m], eps[m], eps[m] > 1.0, conf[m])
                for m, n in enumerate(self.modalities)}


class SkillGMRRuntime(_Base):
    """The exported per-skill GMR expert (``ivadjax.gmm.SkillGMR``), in numpy (float64).

    ``score(x_in, x_out, skill)`` scores each frame with its skill's detector, as
    ``ivadjax.gmm.skill_gmr_detect`` does; thresholds are ``[S, M, K]``.
    """

    def __init__(self, manifest, parameters, arrays, **kw):
        super().__init__(manifest, parameters, arrays, **kw)
        self.skill_names = list(self.manifest["skill_names"])
        self._f = [_factor(arrays["gmm_weights"][s], arrays["gmm_means"][s],
                           arrays["gmm_covariances"][s], self.num_inputs)
                   for s in range(len(self.skill_names))]

    def _modalities(self, x_in, x_out, skill):
        x_in, x_out = _check_io(x_in, x_out, self.num_inputs, self.num_outputs)
        skill = np.asarray(skill)
        if skill.shape != (x_in.shape[0],) or not np.issubdtype(skill.dtype, np.integer):
            raise ValueError(f"skill must be integers of shape [N] = ({x_in.shape[0]},), got "
                             f"{skill.dtype} {skill.shape}")
        if skill.size and (skill.min() < 0 or skill.max() >= len(self.skill_names)):
            raise ValueError(f"skill must index {self.skill_names}")
        m = len(self.modalities)
        dist, eps, conf = (np.zeros((m, x_in.shape[0])) for _ in range(3))
        for s in np.unique(skill):
            rows = skill == s
            d, e, c = _score_core(self._f[s], x_in[rows], x_out[rows], self.thresholds[s],
                                  self.modalities.values(), self.alpha)
            dist[:, rows], eps[:, rows], conf[:, rows] = d, e, c
        return dist, eps, conf

    def score(self, x_in, x_out, skill) -> RuntimeOutput:
        """Scores frames ``[N]`` with the detector of each frame's skill ``skill[N]``."""
        return fuse(*self._modalities(x_in, x_out, skill))


class OnnxGMRRuntime(_Base):
    """The exported ONNX scoring graph run by ONNX Runtime (float32 inside the graph).

    Thresholds and alpha are inputs of the graph, fed from the operator parameters.
    """

    def __init__(self, manifest, parameters, arrays, *, onnx_path=None, session=None, **kw):
        super().__init__(manifest, parameters, arrays, **kw)
        self.onnx_path = onnx_path or getattr(session, "_ivadjax_path", None)
        if session is None:
            try:
                import onnxruntime as ort
            except ImportError:  # pragma: no cover
                raise ImportError("an ONNX export needs onnxruntime (pip install onnxruntime)") from None
            opts = ort.SessionOptions()
            opts.log_severity_level = 3
            session = ort.InferenceSession(self.onnx_path, opts,
                                           providers=["CPUExecutionProvider"])
            session._ivadjax_path = self.onnx_path
        self._session = session
        self._feeds = {"thresholds": self.thresholds.astype(np.float32),
                       "alpha": np.asarray(self.alpha, np.float32)}

    def _rebuild(self, params):
        return OnnxGMRRuntime(self.manifest, params, self._arrays, onnx_path=self.onnx_path,
                              session=self._session, node_name=self.node_name,
                              source=self.source)

    def score(self, x_in, x_out) -> RuntimeOutput:
        """Scores frames with ONNX Runtime; same fields as ``GMRRuntime.score``."""
        x_in, x_out = _check_io(x_in, x_out, self.num_inputs, self.num_outputs)
        feeds = dict(self._feeds, x_in=x_in.astype(np.float32), x_out=x_out.astype(np.float32))
        score, eps, pred, conf = self._session.run(None, feeds)
        return RuntimeOutput(score=score, eps=eps, pred=pred.astype(bool), conf=conf)

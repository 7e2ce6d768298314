"""The fused detector of a run, one frame at a time, in numpy (ONNX Runtime for the backbone).

``FusedRuntime`` (made by ``ivadjax.deploy.load`` for a ``kind: fused`` export) runs per
frame what ``ivadjax.pipeline.score_run`` runs on whole episodes:

1. the GMR expert of the frame's skill on the proprioceptive features (per output
   modality, eq. 4, and fused over the modalities);
2. at a camera frame: the backbone (an ONNX graph), the two-stage k-NN search against
   the exported bank (global descriptors -> ``top_images`` bank images -> patch k-NN ->
   box filter -> maximum), and the stage classifier (its small CNN in numpy, eqs. 9-10);
   between camera frames the last visual results are held, and before the first one the
   visual experts abstain (score, eps and confidence 0, no alarm);
3. the learned gate's causal network over the last ``receptive_field`` frames;
4. the causal majority filter over the last ``window`` raw gate decisions.

Everything is float64 numpy (the jax path is float32): decisions agree except on frames
within float32 rounding of a threshold. This module never imports jax.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Mapping, NamedTuple

import numpy as np

from ivadjax.deploy._format import FormatError
from ivadjax.deploy._runtime import RuntimeOutput, _factor, _score_core_full, confidence, fuse

__all__ = ["FusedRuntime", "FusedStep", "gelu", "causal_gate_logits", "stage_logits",
           "two_stage_score", "box_filter", "box_filter_matrix", "unflatten", "TwoStageSearch",
           "StageCNN", "StageHeadNP", "STEP_GRAPH"]

# The fused export's operator parameters (not covered by the content hash).
FUSED_PARAMETERS = ("decision_threshold", "window", "gmr_thresholds", "gmr_thresholds_shape",
                    "gmr_alpha", "visual_knn_threshold", "visual_knn_alpha",
                    "conformal_gmr_thresholds", "conformal_gmr_thresholds_shape",
                    "conformal_visual_knn_threshold")
#: The per-frame scoring graph of a fused ONNX export (``ivadjax.export.FRAME_GRAPH``).
STEP_GRAPH = "step"


class FusedStep(NamedTuple):
    """The fused detector's result at one frame.

    Attributes:
        decision: the headline decision (raw decisions after the causal majority filter).
        raw: the gate's raw decision, ``prob > decision_threshold``.
        prob: the fused anomaly probability.
        weights: ``{gate input: mixture weight}``.
        expert_prob: ``{gate input: calibrated probability p_e}``.
        experts: ``{expert: RuntimeOutput}`` (scalars), each expert's own output.
        parts: ``{gate input: RuntimeOutput}`` (scalars), what the gate read.
        alarms: ``{expert: bool}``, each expert's own alarm at its conformal threshold
            (``conformal_gmr_thresholds``, ``conformal_visual_knn_threshold``; the run's
            thresholds where the export was not calibrated); the stage classifier's is
            its decision.
    """

    decision: bool
    raw: bool
    prob: float
    weights: Mapping[str, float]
    expert_prob: Mapping[str, float]
    experts: Mapping[str, RuntimeOutput]
    parts: Mapping[str, RuntimeOutput]
    alarms: Mapping[str, bool] = {}


def unflatten(arrays: Mapping[str, np.ndarray], prefix: str) -> dict:
    """``{"prefix.a.b": x}`` -> ``{"a": {"b": x}}`` (the exporter's flattening of params)."""
    out: dict = {}
    for name, a in arrays.items():
        if not name.startswith(prefix + "."):
            continue
        node = out
        parts = name[len(prefix) + 1:].split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = np.asarray(a, np.float64)
    return out


def gelu(x):
    """flax's ``nn.gelu`` (the tanh approximation)."""
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def _softmax(x, axis=-1):
    z = np.exp(x - x.max(axis=axis, keepdims=True))
    return z / z.sum(axis=axis, keepdims=True)


def _sigmoid(x):
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


# ----------------------------------------------------------------------------- gate

def causal_gate_logits(net: Mapping, x, valid, *, kernel: int, layers: int):
    """``CausalGateNet`` in numpy: ``x [R, F]``, ``valid [R]`` -> logits ``[R, E]``.

    Layer i is a causal convolution dilated by ``kernel ** i`` (left padding
    ``(kernel - 1) * d``), inputs zeroed where not ``valid``, then gelu; a dense layer
    gives the logits.
    """
    h = np.asarray(x, np.float64)
    v = np.asarray(valid, np.float64)[:, None]
    for i in range(layers):
        d = kernel ** i
        w, b = net[f"conv{i}"]["kernel"], net[f"conv{i}"]["bias"]  # [k, Fin, H], [H]
        hp = np.pad(h * v, (((kernel - 1) * d, 0), (0, 0)))
        r = h.shape[0]
        h = b + sum(hp[j * d:j * d + r] @ w[j] for j in range(kernel))
        h = gelu(h)
    return h @ net["logits"]["kernel"] + net["logits"]["bias"]


def _gate_row(eps, group, phase, skill, log_scale, alpha, num_skills):
    """One frame's gate input features ``[3E + 1 + S]`` and its ``p_e`` ``[E]``."""
    e = eps.shape[0]
    x = np.maximum(eps, 0.0) * np.exp(-log_scale[np.arange(e), group])
    p = _sigmoid(alpha * (x - 1.0))
    c = _sigmoid(alpha * np.abs(x - 1.0))
    onehot = np.zeros(num_skills)
    onehot[skill] = 1.0
    return np.concatenate([np.log(x + 1e-3), p, c, [phase], onehot]), p


# ----------------------------------------------------------------------------- visual k-NN

def _l2n(x):
    sq = np.sum(x * x, axis=-1, keepdims=True)
    return x / np.sqrt(np.maximum(sq, 1e-24))


def box_filter(m, size: int):
    """Mean over a ``size x size`` window, borders reflected without repeating the edge
    (OpenCV ``BORDER_REFLECT_101``), as ``ivadjax.knn.box_filter``; ``m [h, w]``."""
    if size <= 1:
        return m
    before, after = size // 2, size - 1 - size // 2
    x = np.pad(m, ((before, after), (before, after)), mode="reflect")
    c = np.cumsum(np.cumsum(np.pad(x, ((1, 0), (1, 0))), axis=0), axis=1)
    h, w = m.shape
    s = c[size:size + h, size:size + w] - c[:h, size:size + w] - c[size:size + h, :w] + c[:h, :w]
    return s / float(size * size)


def two_stage_score(bank_patches, bank_globals, patches, glob, *, k, top_images, refine, grid):
    """The image score of one query against a bank, as ``ivadjax.knn.score``.

    Args:
        bank_patches: ``[N, P, C]`` unit-norm; bank_globals: ``[N, G]`` unit-norm.
        patches: ``[P, C]`` query patches; glob: ``[G]`` query global descriptor.
        k, top_images, refine, grid: the search settings.

    Returns:
        ``(map [h, w], score)``.
    """
    gs = bank_globals @ _l2n(glob)
    top = np.argsort(-gs, kind="stable")[:top_images]  # ties: lower index first, as top_k
    cand = bank_patches[top].reshape(-1, bank_patches.shape[-1])  # [T * P, C]
    s = _l2n(patches) @ cand.T  # [P, T * P]
    sims = np.partition(s, s.shape[1] - k, axis=1)[:, -k:]
    m = box_filter((1.0 - sims.mean(axis=1)).reshape(grid), refine)
    return m, float(m.max())


def box_filter_matrix(n: int, size: int) -> np.ndarray:
    """``[n, n]``: :func:`box_filter` along one axis as a matrix (the filter is linear
    and separable: ``box_filter(m, size) == B_h @ m @ B_w.T``)."""
    if size <= 1:
        return np.eye(n)
    before, after = size // 2, size - 1 - size // 2
    padded = np.pad(np.eye(n), ((before, after), (0, 0)), mode="reflect")  # [n + size - 1, n]
    return np.stack([padded[i:i + size].sum(axis=0) for i in range(n)]) / float(size)


class TwoStageSearch:
    """:func:`two_stage_score` against one bank, with everything that does not depend on
    the query prepared once (for a camera stream).

    At construction: the bank in float32, C order, each image's patches transposed
    (``[N, C, P]``, so that the similarities to one bank image are one contiguous matrix
    product), the global descriptors, the box filter as two matrices, and the buffers of
    one query. Per query: the global similarities, the ``top_images`` best bank images
    (stable order: ties to the lower index, as ``lax.top_k``), one matrix product per
    retrieved image into a preallocated ``[P, T * P]`` block, a partial sort for the k
    largest per patch, the filter and the maximum. float32 throughout (the exported bank
    is float32; the scores agree with the float64 reference within 1e-5).
    """

    def __init__(self, bank_patches, bank_globals, *, k: int, top_images: int, refine: int,
                 grid):
        bp = np.asarray(bank_patches, np.float32)
        n, p, c = bp.shape
        self.k, self.top_images, self.grid = int(k), int(top_images), tuple(int(g) for g in grid)
        if self.grid[0] * self.grid[1] != p:
            raise FormatError(f"visual k-NN grid {list(self.grid)} does not hold the bank's {p} "
                              "patches per image")
        self._bank_t = np.ascontiguousarray(bp.transpose(0, 2, 1))  # [N, C, P]
        self._globals = np.ascontiguousarray(np.asarray(bank_globals, np.float32))  # [N, G]
        self._bh = box_filter_matrix(self.grid[0], int(refine)).astype(np.float32)
        self._bw_t = box_filter_matrix(self.grid[1], int(refine)).T.astype(np.float32).copy()
        self._p = p
        self._sims = np.empty((p, self.top_images * p), np.float32)  # [P, T * P]

    def score(self, patches, glob) -> float:
        """The image score of one query: ``patches [P, C]``, ``glob [G]`` (any norm)."""
        q = np.asarray(patches, np.float32)
        q = q / np.sqrt(np.maximum(np.einsum("pc,pc->p", q, q), 1e-24))[:, None]
        g = np.asarray(glob, np.float32)
        gs = self._globals @ (g / np.sqrt(max(float(g @ g), 1e-24)))
        top = np.argsort(-gs, kind="stable")[:self.top_images]
        p, sims = self._p, self._sims
        for j, i in enumerate(top):
            np.matmul(q, self._bank_t[i], out=sims[:, j * p:(j + 1) * p])
        width = sims.shape[1]
        best = np.partition(sims, width - self.k, axis=1)[:, width - self.k:]
        m = self._bh @ (1.0 - best.mean(axis=1, dtype=np.float64)).astype(np.float32).reshape(
            self.grid) @ self._bw_t
        return float(m.max())


# ----------------------------------------------------------------------------- stage classifier

def _conv2d(x, w, b, stride, pad):
    """NHWC convolution of one image ``x [H, W, C]`` with ``w [kh, kw, C, O]`` (im2col)."""
    kh, kw, c, o = w.shape
    xp = np.pad(x, ((pad, pad), (pad, pad), (0, 0)))
    ho = (x.shape[0] + 2 * pad - kh) // stride + 1
    wo = (x.shape[1] + 2 * pad - kw) // stride + 1
    cols = np.concatenate([xp[i:i + stride * ho:stride, j:j + stride * wo:stride]
                           for i in range(kh) for j in range(kw)], axis=-1)  # [ho, wo, kh kw C]
    return cols @ w.reshape(kh * kw * c, o) + b


def _layer_norm(x, scale, bias, eps=1e-6):
    mu = x.mean(axis=-1, keepdims=True)
    var = np.maximum((x * x).mean(axis=-1, keepdims=True) - mu * mu, 0.0)
    return (x - mu) / np.sqrt(var + eps) * scale + bias


def stage_logits(params: Mapping, frame01, skill: int, *, num_convs: int):
    """``StageClassifier`` in numpy: ``frame01 [S, S, 3]`` in [0, 1] -> logits ``[3]``."""
    x = np.asarray(frame01, np.float64) * 2.0 - 1.0
    for i in range(num_convs):
        c, n = params[f"conv{i}"], params[f"norm{i}"]
        x = gelu(_layer_norm(_conv2d(x, c["kernel"], c["bias"], 2, 1), n["scale"], n["bias"]))
    feat = x.mean(axis=(0, 1))
    emb = params["skill_embed"]["embedding"][skill]
    h = gelu(np.concatenate([feat, emb]) @ params["fc1"]["kernel"] + params["fc1"]["bias"])
    h = h * (1.0 + emb @ params["skill_gate"]["kernel"] + params["skill_gate"]["bias"])
    return h @ params["fc2"]["kernel"] + params["fc2"]["bias"]


def _f32(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, np.float32))


class _SkillHead:
    """The skill-conditioned MLP both stage networks end in (``_skill_head`` in
    ``ivadjax/moe/_stage.py``), float32: features ``[D]`` and a skill -> logits ``[3]``."""

    def __init__(self, params: Mapping):
        self._embed = _f32(params["skill_embed"]["embedding"])
        self._fc1 = (_f32(params["fc1"]["kernel"]), _f32(params["fc1"]["bias"]))
        self._gate = (_f32(params["skill_gate"]["kernel"]), _f32(params["skill_gate"]["bias"]))
        self._fc2 = (_f32(params["fc2"]["kernel"]), _f32(params["fc2"]["bias"]))

    def _head(self, feat, skill: int):
        emb = self._embed[skill]
        h = gelu(np.concatenate([feat, emb]) @ self._fc1[0] + self._fc1[1])
        h = h * (1.0 + emb @ self._gate[0] + self._gate[1])
        return (h @ self._fc2[0] + self._fc2[1]).astype(np.float64)


class StageCNN(_SkillHead):
    """:func:`stage_logits` with its parameters prepared once: kernels reshaped for the
    im2col product and everything in float32 (as the flax network computes)."""

    def __init__(self, params: Mapping, *, num_convs: int):
        super().__init__(params)
        f = _f32
        self._convs = []
        for i in range(num_convs):
            c, n = params[f"conv{i}"], params[f"norm{i}"]
            kh, kw, cin, cout = np.shape(c["kernel"])
            self._convs.append((f(np.reshape(c["kernel"], (kh * kw * cin, cout))),
                                f(c["bias"]), f(n["scale"]), f(n["bias"]), kh, kw))

    def __call__(self, image_uint8, skill: int):
        """Logits ``[3]`` of one uint8 frame ``[S, S, 3]`` for ``skill``."""
        x = image_uint8.astype(np.float32) * np.float32(2.0 / 255.0) - np.float32(1.0)
        for w, b, scale, bias, kh, kw in self._convs:
            h, wd, c = x.shape
            xp = np.zeros((h + 2, wd + 2, c), np.float32)
            xp[1:-1, 1:-1] = x
            ho, wo = (h + 2 - kh) // 2 + 1, (wd + 2 - kw) // 2 + 1
            cols = np.empty((ho, wo, kh * kw * c), np.float32)  # im2col, stride 2, pad 1
            for i in range(kh):
                for j in range(kw):
                    cols[..., (i * kw + j) * c:(i * kw + j + 1) * c] = \
                        xp[i:i + 2 * ho:2, j:j + 2 * wo:2]
            x = gelu(_layer_norm(cols @ w + b, scale, bias))
        return self._head(x.mean(axis=(0, 1)), skill)


class StageHeadNP(_SkillHead):
    """``ivadjax.moe.StageHead`` in numpy (float32, as the flax network computes): a
    backbone's global descriptor ``[G]`` and a skill -> logits ``[3]``."""

    def __call__(self, global_features, skill: int):
        g = np.asarray(global_features, np.float32)
        return self._head(g * np.sqrt(np.float32(g.shape[-1])), skill)


def stage_output(probs, phase, *, pre_until, effect_from) -> RuntimeOutput:
    """Eqs. 9-10 for one frame (``ivadjax.moe.stage_output``)."""
    expected = np.array([phase < effect_from, phase >= pre_until, False])
    top = int(np.argmax(probs))
    in_set = bool(expected[top])
    outside = float(np.sum(np.where(expected, 0.0, probs)))
    size = max(int(expected.sum()), 1)
    conf = float(np.max(probs)) / size if in_set else outside
    return RuntimeOutput(score=outside, eps=outside / 0.5, pred=not in_set, conf=conf)


_ABSTAIN = RuntimeOutput(score=0.0, eps=0.0, pred=False, conf=0.0)


# ----------------------------------------------------------------------------- runtime

def _threshold_array(p: Mapping, name: str, shape: tuple) -> np.ndarray:
    """The positive thresholds ``p[name]`` (flat, with ``p[name + "_shape"]`` beside
    them) as an array of ``shape``."""
    thr = np.asarray(p.get(name, []), np.float64).reshape(-1)
    given = tuple(int(v) for v in p.get(f"{name}_shape", shape))
    size = int(np.prod(shape))
    if given != tuple(shape) or thr.size != size:
        raise FormatError(f"{name} must have shape {list(shape)} ({size} values), got "
                          f"{thr.size} values with shape {list(given)}")
    if not (thr > 0).all():
        raise ValueError(f"{name} must be positive")
    return thr.reshape(shape)


class FusedRuntime:
    """A run's fused detector (``kind: fused`` export), one frame at a time.

    Made by ``ivadjax.deploy.load``. ``reset()`` starts an execution; ``step(...)``
    scores its next frame. The operator parameters (``decision_threshold``, ``window``,
    ``gmr_thresholds`` ``[S, M, K]``, ``gmr_alpha`` ``[S]``, ``visual_knn_threshold``,
    ``visual_knn_alpha``) come from the file, changed by ``with_parameters``.
    """

    def __init__(self, manifest, parameters, arrays, *, onnx_paths=None, sessions=None,
                 node_name=None, source=None, backend: str = "numpy", _shared=None):
        self._shared = {} if _shared is None else _shared
        if backend not in ("numpy", "onnx"):
            raise ValueError(f"backend must be 'numpy' or 'onnx', got {backend!r}")
        self.backend = backend
        self.manifest = dict(manifest)
        self.parameters = dict(parameters)
        self._arrays = dict(arrays)
        self.node_name, self.source = node_name, source
        self._onnx_paths = dict(onnx_paths or {})
        cfg = self.manifest["fused"]
        self.config = cfg
        self.experts = list(cfg["experts"])
        self.gate_inputs = list(cfg["gate"]["expert_names"])
        self.skill_names = list(cfg["skill_names"])
        self.feature_names = list(cfg["feature_names"])
        self._read_parameters()
        self._build_gmr(cfg)
        self._build_visual(cfg, sessions)
        g = cfg["gate"]
        self._gate_net = unflatten(arrays, "gate.net")["params"]
        self._log_scale = np.asarray(arrays["gate.log_scale"], np.float64)
        alpha = np.exp(np.asarray(arrays["gate.log_alpha"], np.float64))
        self._gate_alpha = alpha[np.asarray(g["alpha_index"], np.int64)]
        self.receptive_field = int(g["receptive_field"])
        if backend == "onnx":
            self._build_step_graph()
        self.reset()

    # --- parameters

    def _read_parameters(self):
        p = self.parameters
        try:
            self.decision_threshold = float(p.get("decision_threshold", 0.5))
            self.window = int(p.get("window", self.config["window"]))
        except (TypeError, ValueError) as err:
            raise FormatError(f"operator parameters decision_threshold / window: {err}") from None
        if not 0.0 < self.decision_threshold < 1.0:
            raise ValueError(f"decision_threshold must be in (0, 1), got {self.decision_threshold}")
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if "gmr" in self.experts:
            s, m, k = (len(self.skill_names), len(self.config["gmr"]["modality_names"]),
                       int(self.config["gmr"]["num_components"]))
            self.gmr_thresholds = _threshold_array(p, "gmr_thresholds", (s, m, k))
            self.gmr_alpha = np.broadcast_to(np.asarray(p.get("gmr_alpha"), np.float64),
                                              (s,)).copy()
            self.conformal_gmr_thresholds = self.gmr_thresholds.copy()
            if p.get("conformal_gmr_thresholds") is not None:
                self.conformal_gmr_thresholds = _threshold_array(
                    p, "conformal_gmr_thresholds", (s, m, k))
        if "visual_knn" in self.experts:
            self.visual_knn_threshold = float(p["visual_knn_threshold"])
            self.visual_knn_alpha = float(p["visual_knn_alpha"])
            if not self.visual_knn_threshold > 0:
                raise ValueError("visual_knn_threshold must be positive")
            self.conformal_visual_knn_threshold = float(
                p.get("conformal_visual_knn_threshold", self.visual_knn_threshold))
            if not self.conformal_visual_knn_threshold > 0:
                raise ValueError("conformal_visual_knn_threshold must be positive")

    def with_parameters(self, **changes) -> "FusedRuntime":
        """A runtime with some operator parameters changed (the model is shared)."""
        bad = set(changes) - set(FUSED_PARAMETERS)
        if bad:
            raise ValueError(f"only {list(FUSED_PARAMETERS)} may change, got {sorted(bad)}")
        params = dict(self.parameters)
        for key, v in changes.items():
            if key in ("gmr_thresholds", "conformal_gmr_thresholds"):
                v = np.asarray(v, np.float64)
                params[f"{key}_shape"] = list(v.shape)
                v = v.reshape(-1).tolist()
            elif isinstance(v, np.ndarray):
                v = v.tolist()
            params[key] = v
        return FusedRuntime(self.manifest, params, self._arrays, onnx_paths=self._onnx_paths,
                            sessions=self._sessions, node_name=self.node_name,
                            source=self.source, backend=self.backend, _shared=self._shared)

    # --- experts

    def _build_gmr(self, cfg):
        if "gmr" not in self.experts:
            return
        g = cfg["gmr"]
        self._in_idx = np.asarray(g["input_index"], np.int64)
        self._out_idx = np.asarray(g["output_index"], np.int64)
        sizes, dims = g["modality_sizes"], g["modality_dims"]
        self._modalities, i = [], 0
        for s in sizes:
            self._modalities.append([int(d) for d in dims[i:i + s]])
            i += s
        self._gmr_names = [f"gmr_{n}" for n in g["modality_names"]]
        self._k = int(g["num_components"])
        a = self._arrays
        self._gmr_f = [_factor(a["gmr_weights"][s], a["gmr_means"][s], a["gmr_covariances"][s],
                               len(self._in_idx)) for s in range(len(self.skill_names))]

    def _build_visual(self, cfg, sessions):
        self._sessions = dict(sessions or {})
        self.image_size = cfg.get("image_size")
        shared = self._shared
        if "visual_knn" in self.experts:
            v = cfg["visual_knn"]
            if "knn" not in shared:  # made once per export, shared by with_parameters
                shared["knn"] = TwoStageSearch(self._arrays["knn_patches"],
                                               self._arrays["knn_globals"], k=int(v["k"]),
                                               top_images=int(v["top_images"]),
                                               refine=int(v["refine"]), grid=tuple(v["grid"]))
            self._knn_search = shared["knn"]
            b = cfg["backbone"]
            mean = np.asarray(b["mean"], np.float32)
            std = np.asarray(b["std"], np.float32)
            self._bb_scale = (np.float32(1.0 / 255.0) / std).astype(np.float32)
            self._bb_shift = (-mean / std).astype(np.float32)
            self._bb_size = int(b["input_size"])
            if "backbone" not in self._sessions:
                if "backbone" not in self._onnx_paths:
                    raise FormatError("this fused export has a visual k-NN expert but no "
                                      "backbone graph (export it with format='onnx')")
                self._sessions["backbone"] = _session(self._onnx_paths["backbone"])
        if "stage_classifier" in self.experts:
            c = cfg["stage_classifier"]
            self._stage_head = c.get("encoder", "cnn") == "backbone"
            if "stage" not in shared:
                shared["stage"] = (StageHeadNP(unflatten(self._arrays, "stage"))
                                   if self._stage_head else
                                   StageCNN(unflatten(self._arrays, "stage"),
                                            num_convs=len(c["widths"])))
            self._stage_net = shared["stage"]
            self._stage_cfg = c

    def _gmr(self, features, skill):
        x_in = features[self._in_idx][None]
        x_out = features[self._out_idx][None]
        dist, eps, conf, comp = _score_core_full(self._gmr_f[skill], x_in, x_out,
                                                 self.gmr_thresholds[skill], self._modalities,
                                                 self.gmr_alpha[skill])
        parts = {n: RuntimeOutput(float(dist[m, 0]), float(eps[m, 0]), bool(eps[m, 0] > 1.0),
                                  float(conf[m, 0])) for m, n in enumerate(self._gmr_names)}
        f = fuse(dist, eps, conf)
        out = RuntimeOutput(float(f.score[0]), float(f.eps[0]), bool(f.pred[0]), float(f.conf[0]))
        k = int(comp[0])
        alarm = bool(np.max(dist[:, 0] / self.conformal_gmr_thresholds[skill][:, k]) > 1.0)
        return out, parts, skill * self._k + k, alarm

    def _backbone(self, image):
        """float32 ``(patches [P, C], global [G])`` of one checked uint8 frame."""
        x = image.astype(np.float32)
        x *= self._bb_scale  # (x / 255 - mean) / std, folded into one scale and shift
        x += self._bb_shift
        patches, glob = self._sessions["backbone"].run(None, {"images": x[None]})
        return patches[0].reshape(-1, patches.shape[-1]), glob[0]

    def backbone_features(self, image):
        """Backbone patches ``[P, C]`` and global descriptor ``[G]`` of one uint8 frame."""
        p, g = self._backbone(np.asarray(image))
        return p.astype(np.float64), g.astype(np.float64)

    def _check_image(self, image):
        image = np.asarray(image)
        size = self.image_size
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"image_t must be a uint8 [H, W, 3] RGB frame, got "
                             f"{image.dtype} {image.shape}")
        if size is not None and image.shape[:2] != (size, size):
            raise ValueError(f"image_t must be {size}x{size} (the run's camera frames), got "
                             f"{image.shape[:2]}")
        return image

    def _image(self, image, skill, phase):
        """The visual experts' raw results at a camera frame."""
        out = {}
        if "visual_knn" in self.experts:
            patches, glob = self._backbone(image)
            out["visual_knn"] = self._knn_search.score(patches, glob)
        if "stage_classifier" in self.experts:
            c = self._stage_cfg
            # the head reads the descriptor the k-NN search used (an export checks both
            # experts are there)
            logits = self._stage_net(glob if self._stage_head else image, skill)
            out["stage_classifier"] = stage_output(_softmax(logits), phase,
                                                   pre_until=c["pre_until"],
                                                   effect_from=c["effect_from"])
        return out

    def _visual_outputs(self):
        res, alarms = {}, {}
        if "visual_knn" in self.experts:
            s = self._held.get("visual_knn")
            if s is None:
                res["visual_knn"], alarms["visual_knn"] = _ABSTAIN, False
            else:
                eps = s / self.visual_knn_threshold
                res["visual_knn"] = RuntimeOutput(s, eps, bool(eps > 1.0),
                                                  float(confidence(eps, self.visual_knn_alpha)))
                alarms["visual_knn"] = bool(s > self.conformal_visual_knn_threshold)
        if "stage_classifier" in self.experts:
            res["stage_classifier"] = self._held.get("stage_classifier", _ABSTAIN)
            alarms["stage_classifier"] = bool(res["stage_classifier"].pred)
        return res, alarms

    # --- the per-frame ONNX graph

    def _build_step_graph(self):
        if STEP_GRAPH not in self._sessions:
            if STEP_GRAPH not in self._onnx_paths:
                raise FormatError("this fused export has no per-frame graph step.onnx "
                                  "(export it with format='onnx'), use backend='numpy'")
            self._sessions[STEP_GRAPH] = _session(self._onnx_paths[STEP_GRAPH])
        sess = self._sessions[STEP_GRAPH]
        self._step_inputs = {i.name: i for i in sess.get_inputs()}
        self._step_outputs = [o.name for o in sess.get_outputs()]
        self._state_names = [n for n in self._step_inputs if n.startswith("state_")]
        max_window = int(self._step_inputs["state_raw"].shape[0])
        if self.window > max_window:
            raise ValueError(f"window must be <= {max_window} with the per-frame graph, got "
                             f"{self.window}")
        f32 = lambda v: np.asarray(v, np.float32)  # noqa: E731
        knn = "visual_knn" in self.experts
        params = {"gmr_thresholds": f32(self.gmr_thresholds), "gmr_alpha": f32(self.gmr_alpha),
                  "visual_knn_threshold": f32(self.visual_knn_threshold if knn else 1.0),
                  "visual_knn_alpha": f32(self.visual_knn_alpha if knn else 1.0),
                  "decision_threshold": f32(self.decision_threshold),
                  "window": np.asarray(self.window, np.int32),
                  "conformal_gmr_thresholds": f32(self.conformal_gmr_thresholds),
                  "conformal_visual_knn_threshold": f32(
                      self.conformal_visual_knn_threshold if knn else 1.0)}
        self._step_params = {n: params[n] for n in self._step_inputs if n in params}
        self._blank = {}
        if knn:
            p = self._step_inputs["patches"].shape
            self._blank["patches"] = np.zeros(p, np.float32)
            self._blank["global_features"] = np.zeros(
                self._step_inputs["global_features"].shape, np.float32)
        if "image" in self._step_inputs:
            self._blank["image"] = np.zeros(self._step_inputs["image"].shape, np.float32)

    def _step_onnx(self, features, image, skill, phase) -> FusedStep:
        feed = dict(self._ostate)
        feed.update(self._step_params)
        feed.update(features=features.astype(np.float32), skill=np.asarray(skill, np.int32),
                    phase=np.asarray(phase, np.float32),
                    has_image=np.asarray(image is not None))
        feed.update(self._blank)
        if image is not None:
            if "patches" in feed:
                feed["patches"], feed["global_features"] = self._backbone(image)
            if "image" in feed:
                feed["image"] = image.astype(np.float32) * np.float32(1.0 / 255.0)
        res = dict(zip(self._step_outputs, self._sessions[STEP_GRAPH].run(None, feed)))
        self._ostate = {n: res["next_" + n[len("state_"):]] for n in self._state_names}
        row = lambda r: RuntimeOutput(float(r[0]), float(r[1]), bool(r[2] > 0.5),  # noqa: E731
                                      float(r[3]))
        experts = {n: row(r) for n, r in zip(self.experts, res["experts"])}
        parts = {n: row(r) for n, r in zip(self.gate_inputs, res["parts"])}
        return FusedStep(decision=bool(res["decision"]), raw=bool(res["raw"]),
                         prob=float(res["prob"]),
                         weights=dict(zip(self.gate_inputs, res["weights"].tolist())),
                         expert_prob=dict(zip(self.gate_inputs, res["expert_prob"].tolist())),
                         experts=experts, parts=parts,
                         alarms={n: bool(a) for n, a in zip(self.experts, res["alarms"])})

    # --- streaming

    def reset(self) -> None:
        """Starts a new execution: empty gate window, filter and held visual results."""
        r = self.receptive_field
        f = 3 * len(self.gate_inputs) + 1 + int(self.config["gate"]["num_skills"])
        self._feats = np.zeros((r, f))
        self._valid = np.zeros((r,), bool)
        self._raw = deque(maxlen=self.window)
        self._held: dict = {}
        if self.backend == "onnx":
            self._ostate = {n: np.zeros(self._step_inputs[n].shape,
                                        _ORT_TYPES[self._step_inputs[n].type])
                            for n in self._state_names}

    def step(self, features_t, image_t=None, skill_t=0, phase_t=0.0) -> FusedStep:
        """Scores the next frame of the execution.

        Args:
            features_t: ``[F]`` this frame's features, columns as ``feature_names``.
            image_t: the camera frame (uint8 ``[H, W, 3]``) if one was taken at this
                frame, else ``None`` (the last visual results are held).
            skill_t: the skill index (``skill_names``).
            phase_t: the motion phase of the skill, in [0, 1].

        Returns:
            A :class:`FusedStep`.
        """
        features_t = np.asarray(features_t, np.float64)
        if features_t.shape != (len(self.feature_names),):
            raise ValueError(f"features_t must have shape [{len(self.feature_names)}] "
                             f"({self.feature_names}), got {features_t.shape}")
        if not np.isfinite(features_t).all():
            raise ValueError("features_t must be finite")
        if not (float(skill_t).is_integer() and 0 <= int(skill_t) < len(self.skill_names)):
            raise ValueError(f"skill_t must be an index into {self.skill_names}, got {skill_t!r}")
        skill, phase = int(skill_t), float(phase_t)
        if image_t is not None:
            image_t = self._check_image(image_t)
        if self.backend == "onnx":
            return self._step_onnx(features_t, image_t, skill, phase)
        experts, parts, groups, alarms = {}, {}, {}, {}
        if "gmr" in self.experts:
            out, gparts, group, alarms["gmr"] = self._gmr(features_t, skill)
            experts["gmr"] = out
            parts.update(gparts)
            groups.update({n: group for n in gparts})
        if image_t is not None:
            self._held.update(self._image(image_t, skill, phase))
        vis, vis_alarms = self._visual_outputs()
        experts.update(vis)
        parts.update(vis)
        alarms.update(vis_alarms)
        eps = np.array([parts[n].eps for n in self.gate_inputs], np.float64)
        group = np.array([groups.get(n, 0) for n in self.gate_inputs], np.int64)
        row, p = _gate_row(eps, group, phase, skill, self._log_scale, self._gate_alpha,
                           int(self.config["gate"]["num_skills"]))
        self._feats = np.concatenate([self._feats[1:], row[None]])
        self._valid = np.concatenate([self._valid[1:], [True]])
        g = self.config["gate"]
        logits = causal_gate_logits(self._gate_net, self._feats, self._valid,
                                    kernel=int(g["kernel"]), layers=int(g["layers"]))[-1]
        w = _softmax(logits)
        prob = float(np.sum(w * p))
        raw = prob > self.decision_threshold
        self._raw.append(raw)
        decision = 2 * sum(self._raw) > len(self._raw)
        return FusedStep(decision=bool(decision), raw=bool(raw), prob=prob,
                         weights=dict(zip(self.gate_inputs, w.tolist())),
                         expert_prob=dict(zip(self.gate_inputs, p.tolist())),
                         experts=experts, parts=parts, alarms=alarms)

    def score_episode(self, features, skill, phase, images=None, frame_index=None) -> dict:
        """Steps through one execution from its start (``reset`` first).

        Args:
            features: ``[T, F]``; skill, phase: ``[T]``.
            images: ``[Tf, H, W, 3]`` uint8 camera frames taken at steps ``frame_index``
                ``[Tf]`` (needed by the visual experts).

        Returns:
            ``{"decision", "raw", "prob": [T], "weights": [T, E], "experts": {name:
            {field: [T]}}}`` as numpy arrays.
        """
        features = np.asarray(features)
        t = features.shape[0]
        at = {} if frame_index is None else {int(f): i for i, f in enumerate(frame_index)}
        if at and images is None:
            raise ValueError("frame_index needs images")
        self.reset()
        steps = [self.step(features[i], None if i not in at else images[at[i]], skill[i],
                           phase[i]) for i in range(t)]
        experts = {n: {f: np.array([getattr(s.experts[n], f) for s in steps])
                       for f in RuntimeOutput._fields} for n in self.experts}
        parts = {n: {f: np.array([getattr(s.parts[n], f) for s in steps])
                     for f in RuntimeOutput._fields} for n in self.gate_inputs}
        return {"decision": np.array([s.decision for s in steps]),
                "raw": np.array([s.raw for s in steps]),
                "prob": np.array([s.prob for s in steps]),
                "weights": np.array([[s.weights[n] for n in self.gate_inputs] for s in steps]),
                "experts": experts, "parts": parts}


_ORT_TYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64,
              "tensor(int32)": np.int32, "tensor(int64)": np.int64, "tensor(bool)": np.bool_}


def _session(path):
    try:
        import onnxruntime as ort
    except ImportError:  # pragma: no cover
        raise ImportError("a fused export with a backbone needs onnxruntime "
                          "(pip install onnxruntime)") from None
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])

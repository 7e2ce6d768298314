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
from typing import Any, Mapping, NamedTuple, Optional

import numpy as np

from ivadjax.deploy._format import FormatError
from ivadjax.deploy._runtime import RuntimeOutput, _factor, _score_core_full, confidence, fuse

__all__ = ["FusedRuntime", "FusedStep", "gelu", "causal_gate_logits", "stage_logits",
           "two_stage_score", "box_filter", "unflatten"]

# The fused export's operator parameters (not covered by the content hash).
FUSED_PARAMETERS = ("decision_threshold", "window", "gmr_thresholds", "gmr_thresholds_shape",
                    "gmr_alpha", "visual_knn_threshold", "visual_knn_alpha")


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
    """

    decision: bool
    raw: bool
    prob: float
    weights: Mapping[str, float]
    expert_prob: Mapping[str, float]
    experts: Mapping[str, RuntimeOutput]
    parts: Mapping[str, RuntimeOutput]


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

class FusedRuntime:
    """A run's fused detector (``kind: fused`` export), one frame at a time.

    Made by ``ivadjax.deploy.load``. ``reset()`` starts an execution; ``step(...)``
    scores its next frame. The operator parameters (``decision_threshold``, ``window``,
    ``gmr_thresholds`` ``[S, M, K]``, ``gmr_alpha`` ``[S]``, ``visual_knn_threshold``,
    ``visual_knn_alpha``) come from the file, changed by ``with_parameters``.
    """

    def __init__(self, manifest, parameters, arrays, *, onnx_paths=None, sessions=None,
                 node_name=None, source=None):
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
            thr = np.asarray(p.get("gmr_thresholds", []), np.float64).reshape(-1)
            shape = tuple(int(v) for v in p.get("gmr_thresholds_shape", (s, m, k)))
            if shape != (s, m, k) or thr.size != s * m * k:
                raise FormatError(f"gmr_thresholds must have shape {[s, m, k]} ({s * m * k} "
                                  f"values), got {thr.size} values with shape {list(shape)}")
            if not (thr > 0).all():
                raise ValueError("gmr_thresholds must be positive")
            self.gmr_thresholds = thr.reshape(s, m, k)
            self.gmr_alpha = np.broadcast_to(np.asarray(p.get("gmr_alpha"), np.float64),
                                              (s,)).copy()
        if "visual_knn" in self.experts:
            self.visual_knn_threshold = float(p["visual_knn_threshold"])
            self.visual_knn_alpha = float(p["visual_knn_alpha"])
            if not self.visual_knn_threshold > 0:
                raise ValueError("visual_knn_threshold must be positive")

    def with_parameters(self, **changes) -> "FusedRuntime":
        """A runtime with some operator parameters changed (the model is shared)."""
        bad = set(changes) - set(FUSED_PARAMETERS)
        if bad:
            raise ValueError(f"only {list(FUSED_PARAMETERS)} may change, got {sorted(bad)}")
        params = dict(self.parameters)
        for key, v in changes.items():
            if key == "gmr_thresholds":
                v = np.asarray(v, np.float64)
                params["gmr_thresholds_shape"] = list(v.shape)
                v = v.reshape(-1).tolist()
            elif isinstance(v, np.ndarray):
                v = v.tolist()
            params[key] = v
        return FusedRuntime(self.manifest, params, self._arrays, onnx_paths=self._onnx_paths,
                            sessions=self._sessions, node_name=self.node_name,
                            source=self.source)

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
        if "visual_knn" in self.experts:
            v = cfg["visual_knn"]
            self._bank_p = np.asarray(self._arrays["knn_patches"], np.float64)
            self._bank_g = np.asarray(self._arrays["knn_globals"], np.float64)
            self._knn = dict(k=int(v["k"]), top_images=int(v["top_images"]),
                             refine=int(v["refine"]), grid=tuple(v["grid"]))
            b = cfg["backbone"]
            self._bb_mean = np.asarray(b["mean"], np.float32)
            self._bb_std = np.asarray(b["std"], np.float32)
            self._bb_size = int(b["input_size"])
            if "backbone" not in self._sessions:
                if "backbone" not in self._onnx_paths:
                    raise FormatError("this fused export has a visual k-NN expert but no "
                                      "backbone graph (export it with format='onnx')")
                self._sessions["backbone"] = _session(self._onnx_paths["backbone"])
        if "stage_classifier" in self.experts:
            c = cfg["stage_classifier"]
            self._stage = unflatten(self._arrays, "stage")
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
        return out, parts, skill * self._k + int(comp[0])

    def backbone_features(self, image):
        """Backbone patches ``[P, C]`` and global descriptor ``[G]`` of one uint8 frame."""
        x = (image.astype(np.float32) / np.float32(255.0) - self._bb_mean) / self._bb_std
        patches, glob = self._sessions["backbone"].run(None, {"images": x[None]})
        return patches[0].reshape(-1, patches.shape[-1]).astype(np.float64), glob[0].astype(np.float64)

    def _image(self, image, skill, phase):
        """The visual experts' raw results at a camera frame."""
        image = np.asarray(image)
        size = self.image_size
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"image_t must be a uint8 [H, W, 3] RGB frame, got "
                             f"{image.dtype} {image.shape}")
        if size is not None and image.shape[:2] != (size, size):
            raise ValueError(f"image_t must be {size}x{size} (the run's camera frames), got "
                             f"{image.shape[:2]}")
        out = {}
        if "visual_knn" in self.experts:
            patches, glob = self.backbone_features(image)
            _, s = two_stage_score(self._bank_p, self._bank_g, patches, glob, **self._knn)
            out["visual_knn"] = s
        if "stage_classifier" in self.experts:
            c = self._stage_cfg
            logits = stage_logits(self._stage, image.astype(np.float64) / 255.0, skill,
                                  num_convs=len(c["widths"]))
            out["stage_classifier"] = stage_output(_softmax(logits), phase,
                                                   pre_until=c["pre_until"],
                                                   effect_from=c["effect_from"])
        return out

    def _visual_outputs(self):
        res = {}
        if "visual_knn" in self.experts:
            s = self._held.get("visual_knn")
            if s is None:
                res["visual_knn"] = _ABSTAIN
            else:
                eps = s / self.visual_knn_threshold
                res["visual_knn"] = RuntimeOutput(s, eps, bool(eps > 1.0),
                                                  float(confidence(eps, self.visual_knn_alpha)))
        if "stage_classifier" in self.experts:
            res["stage_classifier"] = self._held.get("stage_classifier", _ABSTAIN)
        return res

    # --- streaming

    def reset(self) -> None:
        """Starts a new execution: empty gate window, filter and held visual results."""
        r = self.receptive_field
        f = 3 * len(self.gate_inputs) + 1 + int(self.config["gate"]["num_skills"])
        self._feats = np.zeros((r, f))
        self._valid = np.zeros((r,), bool)
        self._raw = deque(maxlen=self.window)
        self._held: dict = {}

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
        experts, parts, groups = {}, {}, {}
        if "gmr" in self.experts:
            out, gparts, group = self._gmr(features_t, skill)
            experts["gmr"] = out
            parts.update(gparts)
            groups.update({n: group for n in gparts})
        if image_t is not None:
            self._held.update(self._image(image_t, skill, phase))
        vis = self._visual_outputs()
        experts.update(vis)
        parts.update(vis)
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
                         experts=experts, parts=parts)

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


def _session(path):
    try:
        import onnxruntime as ort
    except ImportError:  # pragma: no cover
        raise ImportError("a fused export with a backbone needs onnxruntime "
                          "(pip install onnxruntime)") from None
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])

"""The fused detector's scoring of one frame as one pure jax function (and its ONNX graph).

``make_frame_step(manifest, arrays)`` builds, from a fused export's payload
(``fused_payload``), the pure function

    step(state, params, frame) -> (state, out)

that scores one frame the way ``ivadjax.deploy.FusedRuntime.step`` and
``ivadjax.pipeline.score_run`` do:

1. the GMR expert of the frame's skill on the proprioceptive features (the factors
   that do not depend on the frame are precomputed, so a frame is matmuls, an unrolled
   Cholesky of each modality's small covariance and elementwise ops);
2. at a camera frame (``frame.has_image``): the two-stage k-NN search of the backbone's
   patches against the bank (``lax.top_k`` over the global descriptors, patch k-NN
   among those images, the box filter as two constant matrix products, the maximum)
   and the stage classifier (its CNN, eqs. 9-10); between camera frames the state holds
   the last visual results, and before the first one the visual experts abstain;
3. the learned gate's causal network over the last ``receptive_field`` frames of expert
   scores (``state.gate_*``), the fused probability and the raw decision;
4. the causal majority filter over the last ``params.window`` raw decisions.

The backbone is not part of it (``backbone.onnx`` gives ``frame.patches`` and
``frame.global_features``). Every value an operator may change (thresholds, slopes,
the decision threshold, the filter window, the conformal alarm thresholds) is in
``params``, an argument: ``frame_onnx_bytes`` converts the function with ``jax2onnx``
so that those are graph inputs, not constants. ``benchmarks/fused.py`` times the jitted
function.
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax.deploy._fused import box_filter_matrix, unflatten
from ivadjax.deploy._runtime import _factor
from ivadjax.gmm import mahalanobis_small

__all__ = ["FrameState", "FrameParams", "FrameInput", "FrameOutput", "FrameStep",
           "make_frame_step", "frame_params", "frame_onnx_bytes", "FRAME_GRAPH",
           "MAX_WINDOW", "box_filter_matrix"]

#: Name of the per-frame scoring graph in a fused ONNX export (``step.onnx``).
FRAME_GRAPH = "step"
#: Largest majority-filter window the per-frame graph holds (its raw-decision buffer).
MAX_WINDOW = 64


class FrameState(NamedTuple):
    """What the per-frame function carries from one frame to the next.

    Attributes:
        gate_eps: ``[R, E]`` float32, the gate inputs' scores of the last R frames
            (R = the gate's receptive field), oldest first.
        gate_group: ``[R, E]`` int32, their threshold groups.
        gate_phase: ``[R]`` float32; gate_skill: ``[R]`` int32.
        gate_valid: ``[R]`` bool, False for slots before the execution's first frame.
        raw: ``[W]`` bool, the last W = ``MAX_WINDOW`` raw decisions, oldest first.
        raw_valid: ``[W]`` bool.
        knn_score: ``[]`` float32, the last camera frame's k-NN image score.
        stage: ``[4]`` float32, the last camera frame's stage-classifier output
            (score, eps, pred as 0/1, conf).
        seen_image: ``[]`` bool, a camera frame has been scored in this execution.
    """

    gate_eps: jax.Array
    gate_group: jax.Array
    gate_phase: jax.Array
    gate_skill: jax.Array
    gate_valid: jax.Array
    raw: jax.Array
    raw_valid: jax.Array
    knn_score: jax.Array
    stage: jax.Array
    seen_image: jax.Array


class FrameParams(NamedTuple):
    """The operator parameters, inputs of the per-frame function (and graph).

    Attributes:
        gmr_thresholds: ``[S, M, K]`` float32, GMR ``D_max`` per skill, modality and
            component (``eps = D / threshold``).
        gmr_alpha: ``[S]`` float32, the GMR confidence slope per skill.
        visual_knn_threshold: ``[]`` float32, k-NN image score at ``eps = 1``.
        visual_knn_alpha: ``[]`` float32.
        decision_threshold: ``[]`` float32, ``raw = prob > it``.
        window: ``[]`` int32 in ``[1, MAX_WINDOW]``, the majority filter's length.
        conformal_gmr_thresholds: ``[S, M, K]`` float32, the thresholds of the GMR
            expert's own false-alarm-controlled alarm (``out.alarms``).
        conformal_visual_knn_threshold: ``[]`` float32, the same for the k-NN expert.
    """

    gmr_thresholds: jax.Array
    gmr_alpha: jax.Array
    visual_knn_threshold: jax.Array
    visual_knn_alpha: jax.Array
    decision_threshold: jax.Array
    window: jax.Array
    conformal_gmr_thresholds: jax.Array
    conformal_visual_knn_threshold: jax.Array


class FrameInput(NamedTuple):
    """One frame's inputs.

    Attributes:
        features: ``[F]`` float32, columns as the export's ``feature_names``.
        skill: ``[]`` int32 skill index; phase: ``[]`` float32 motion phase.
        has_image: ``[]`` bool, a camera frame was taken at this frame.
        patches: ``[P, C]`` float32 backbone patches of that frame (any values when
            ``has_image`` is False); ``None`` without a visual k-NN expert.
        global_features: ``[G]`` float32 backbone global descriptor; ``None`` likewise.
        image: ``[S, S, 3]`` float32 camera frame in [0, 1] for the stage classifier;
            ``None`` without one.
    """

    features: jax.Array
    skill: jax.Array
    phase: jax.Array
    has_image: jax.Array
    patches: Optional[jax.Array] = None
    global_features: Optional[jax.Array] = None
    image: Optional[jax.Array] = None


class FrameOutput(NamedTuple):
    """The fused detector's results at one frame.

    Attributes:
        decision: ``[]`` bool, raw decisions after the causal majority filter.
        raw: ``[]`` bool, ``prob > decision_threshold``.
        prob: ``[]`` float32, the fused anomaly probability.
        weights: ``[E]`` float32 mixture weights of the gate inputs.
        expert_prob: ``[E]`` float32 calibrated per-input probabilities ``p_e``.
        parts: ``[E, 4]`` float32, each gate input's (score, eps, pred 0/1, conf).
        experts: ``[X, 4]`` float32, each expert's own (score, eps, pred 0/1, conf), in
            the export's expert order.
        alarms: ``[X]`` bool, each expert's alarm at its conformal threshold (the
            stage classifier's is its own decision).
        group: ``[E]`` int32, the gate inputs' threshold groups at this frame.
    """

    decision: jax.Array
    raw: jax.Array
    prob: jax.Array
    weights: jax.Array
    expert_prob: jax.Array
    parts: jax.Array
    experts: jax.Array
    alarms: jax.Array
    group: jax.Array


class FrameStep(NamedTuple):
    """The per-frame function of one export, with its initial state and sizes.

    Attributes:
        init: ``() -> FrameState``, the state before an execution's first frame.
        step: ``(state, params, frame) -> (state, FrameOutput)``, pure (jit it).
        experts: the experts' names (rows of ``FrameOutput.experts``).
        gate_inputs: the gate inputs' names (rows of ``FrameOutput.parts``).
        input_names: names of the ``FrameInput`` fields this export uses.
    """

    init: Any
    step: Any
    experts: tuple
    gate_inputs: tuple
    input_names: tuple


def _l2n(x):
    return x / jnp.sqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), 1e-24))


def _gmr_constants(cfg, arrays):
    g = cfg["gmr"]
    i = len(g["input_index"])
    fs = [_factor(arrays["gmr_weights"][s], arrays["gmr_means"][s],
                  arrays["gmr_covariances"][s], i)
          for s in range(np.shape(arrays["gmr_weights"])[0])]
    out = {}
    for key in fs[0]:
        v = np.stack([f[key] for f in fs])
        if key == "log_norm":  # a component of weight 0: a large negative, not -inf
            v = np.maximum(v, -1e30)
        out[key] = jnp.asarray(v, jnp.float32)
    sizes, dims = g["modality_sizes"], g["modality_dims"]
    mods, j = [], 0
    for size in sizes:
        mods.append(tuple(int(d) for d in dims[j:j + size]))
        j += size
    return out, mods


def _gmr_frame(c, mods, x_in, x_out, skill, thresholds, alpha, conformal):
    """One frame of the skill's GMR detector.

    Returns ``(dist [M], eps [M], conf [M], comp [], conformal eps [])``.
    """
    pick = {k: v[skill] for k, v in c.items()}  # this skill's factors
    diff = x_in[None, :] - pick["mu_i"]  # [K, I]
    z = jnp.einsum("kij,kj->ki", pick["linv"], diff)
    logits = pick["log_norm"] - 0.5 * jnp.sum(z * z, axis=-1)  # [K]
    e = jnp.exp(logits - jnp.max(logits))
    w = e / jnp.sum(e)
    comp = jnp.argmax(w)
    means = pick["mu_o"] + jnp.einsum("koi,ki->ko", pick["gain"], diff)  # [K, O]
    mean = w @ means
    dev = means - mean[None]  # centred, as ivadjax/gmm/_gmr.py
    cov = jnp.einsum("k,koq->oq", w, pick["cond_cov"]) + jnp.einsum("k,ko,kq->oq", w, dev, dev)
    resid = x_out - mean
    dist = []
    for dims in mods:
        sub = jnp.stack([jnp.stack([0.5 * (cov[a, b] + cov[b, a]) for b in dims], -1)
                         for a in dims], -2)  # [m, m]
        dist.append(mahalanobis_small(sub, jnp.stack([resid[a] for a in dims])))
    dist = jnp.stack(dist)  # [M]
    onehot = (jnp.arange(thresholds.shape[-1]) == comp).astype(dist.dtype)  # [K]
    eps = dist / (thresholds[skill] @ onehot)
    conf = jax.nn.sigmoid(alpha[skill] * jnp.abs(eps - 1.0))
    eps_conformal = jnp.max(dist / (conformal[skill] @ onehot))
    return dist, eps, conf, comp.astype(jnp.int32), eps_conformal


def _fuse(dist, eps, conf):
    """Per-modality ``[M]`` -> the expert's (score, eps, pred, conf), as ``fuse``."""
    pred_m = eps > 1.0
    pred = jnp.any(pred_m)
    conf_anom = jnp.max(jnp.where(pred_m, conf, -jnp.inf))
    top = jnp.argmax(eps)
    onehot = (jnp.arange(eps.shape[0]) == top).astype(eps.dtype)
    return (jnp.sum(onehot * dist), jnp.sum(onehot * eps), pred,
            jnp.where(pred, conf_anom, jnp.max(conf)))


def _stage_row(probs, phase, pre_until, effect_from):
    """Eqs. 9-10 of one frame (``ivadjax.moe.stage_output``) with the expected-stage map
    ``g(s)`` as a float mask (ONNX Runtime has no ``Where`` over bools, which a gather
    of a bool mask becomes): the row (score, eps, pred 0/1, conf)."""
    expected = jnp.stack([phase < effect_from, phase >= pre_until,
                          jnp.zeros((), bool)]).astype(jnp.float32)  # [3]
    top = (jnp.arange(3) == jnp.argmax(probs)).astype(jnp.float32)
    in_set = jnp.sum(top * expected) > 0.5
    outside = jnp.sum((1.0 - expected) * probs)
    size = jnp.maximum(jnp.sum(expected), 1.0)
    conf = jnp.where(in_set, jnp.max(probs) / size, outside)
    return _row(outside, outside / 0.5, ~in_set, conf)


def _row(score, eps, pred, conf):
    return jnp.stack([jnp.asarray(score, jnp.float32), jnp.asarray(eps, jnp.float32),
                      jnp.asarray(pred, jnp.float32), jnp.asarray(conf, jnp.float32)])


def make_frame_step(manifest: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> FrameStep:
    """The per-frame function of a fused export (``kind: fused``).

    Args:
        manifest: the export's manifest (``fused_payload``'s first value, or
            ``FusedRuntime.manifest``).
        arrays: its arrays.

    Returns:
        A :class:`FrameStep`; ``jax.jit(fs.step)`` compiles once per export.

    Raises:
        ValueError: not a fused export.

    Example:
        >>> manifest, params, arrays, _ = fused_payload(run)        # doctest: +SKIP
        >>> fs = make_frame_step(manifest, arrays)                    # doctest: +SKIP
        >>> p, state = frame_params(manifest, params), fs.init()      # doctest: +SKIP
        >>> state, out = jax.jit(fs.step)(state, p, frame)            # doctest: +SKIP
    """
    if manifest.get("kind") != "fused" or "fused" not in manifest:
        raise ValueError(f"manifest must be a fused export's (kind 'fused'), got kind "
                         f"{manifest.get('kind')!r}")
    cfg = manifest["fused"]
    experts = tuple(cfg["experts"])
    g = cfg["gate"]
    names = tuple(g["expert_names"])
    e, num_skills = len(names), int(g["num_skills"])
    r = int(g["receptive_field"])
    from ivadjax.moe import CausalGateNet

    net = CausalGateNet(num_experts=e, hidden=int(g["hidden"]), kernel=int(g["kernel"]),
                        layers=int(g["layers"]))
    f32 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), t)  # noqa: E731
    net_params = f32(unflatten(arrays, "gate.net"))
    log_scale = jnp.asarray(arrays["gate.log_scale"], jnp.float32)  # [E, G]
    gate_alpha = jnp.exp(jnp.asarray(arrays["gate.log_alpha"], jnp.float32))[
        jnp.asarray(g["alpha_index"], jnp.int32)]  # [E]
    if "gmr" not in experts:
        raise ValueError("a fused export needs its GMR expert")
    gmr_c, mods = _gmr_constants(cfg, arrays)
    in_idx = jnp.asarray(cfg["gmr"]["input_index"], jnp.int32)
    out_idx = jnp.asarray(cfg["gmr"]["output_index"], jnp.int32)
    k = int(cfg["gmr"]["num_components"])
    gmr_parts = [f"gmr_{n}" for n in cfg["gmr"]["modality_names"]]
    knn = "visual_knn" in experts
    stage = "stage_classifier" in experts
    if knn:
        v = cfg["visual_knn"]
        bank_p = jnp.asarray(arrays["knn_patches"], jnp.float32)  # [N, P, C] unit norm
        bank_g = jnp.asarray(arrays["knn_globals"], jnp.float32)  # [N, G] unit norm
        top_images, kk = int(v["top_images"]), int(v["k"])
        gh, gw = (int(x) for x in v["grid"])
        bh = jnp.asarray(box_filter_matrix(gh, int(v["refine"])), jnp.float32)
        bw = jnp.asarray(box_filter_matrix(gw, int(v["refine"])), jnp.float32)
    stage_head = stage and cfg["stage_classifier"].get("encoder", "cnn") == "backbone"
    if stage:
        c = cfg["stage_classifier"]
        from ivadjax.moe import StageClassifier, StageHead

        if stage_head:  # over the global descriptor the visual k-NN expert also reads
            stage_net = StageHead(int(c["num_skills"]), int(c["embed_dim"]), int(c["hidden"]))
        else:
            stage_net = StageClassifier(int(c["num_skills"]), tuple(c["widths"]),
                                        int(c["embed_dim"]), int(c["hidden"]))
        stage_params = f32(unflatten(arrays, "stage"))
        pre_until, effect_from = float(c["pre_until"]), float(c["effect_from"])
    input_names = ("features", "skill", "phase", "has_image") + (
        ("patches", "global_features") if knn else ()) + (
        ("image",) if stage and not stage_head else ())

    def init() -> FrameState:
        return FrameState(
            gate_eps=jnp.zeros((r, e), jnp.float32), gate_group=jnp.zeros((r, e), jnp.int32),
            gate_phase=jnp.zeros((r,), jnp.float32), gate_skill=jnp.zeros((r,), jnp.int32),
            gate_valid=jnp.zeros((r,), bool), raw=jnp.zeros((MAX_WINDOW,), bool),
            raw_valid=jnp.zeros((MAX_WINDOW,), bool), knn_score=jnp.zeros((), jnp.float32),
            stage=jnp.zeros((4,), jnp.float32), seen_image=jnp.zeros((), bool))

    def visual(frame: FrameInput):
        """The visual experts' raw results at a camera frame: (knn score, stage row)."""
        score = jnp.zeros((), jnp.float32)
        row = jnp.zeros((4,), jnp.float32)
        if knn:
            gs = bank_g @ _l2n(frame.global_features)  # [N]
            _, top = jax.lax.top_k(gs, top_images)  # ties: lower index first
            cand = bank_p[top].reshape(-1, bank_p.shape[-1])  # [T * P, C]
            sims = _l2n(frame.patches) @ cand.T  # [P, T * P]
            best, _ = jax.lax.top_k(sims, kk)
            m = bh @ (1.0 - jnp.mean(best, axis=-1)).reshape(gh, gw) @ bw.T
            score = jnp.max(m)
        if stage:
            x = frame.global_features if stage_head else frame.image
            logits = stage_net.apply({"params": stage_params}, x[None], frame.skill[None])[0]
            row = _stage_row(jax.nn.softmax(logits), frame.phase, pre_until, effect_from)
        return score, row

    def step(state: FrameState, params: FrameParams, frame: FrameInput):
        skill = jnp.asarray(frame.skill, jnp.int32)
        phase = jnp.asarray(frame.phase, jnp.float32)
        feats = jnp.asarray(frame.features, jnp.float32)
        frame = frame._replace(skill=skill, phase=phase)
        # 1. GMR of the current skill
        dist, eps_m, conf_m, comp, eps_conf = _gmr_frame(
            gmr_c, mods, feats[in_idx], feats[out_idx], skill, params.gmr_thresholds,
            params.gmr_alpha, params.conformal_gmr_thresholds)
        g_score, g_eps, g_pred, g_conf = _fuse(dist, eps_m, conf_m)
        rows = {"gmr": _row(g_score, g_eps, g_pred, g_conf)}
        alarms = {"gmr": eps_conf > 1.0}
        parts = {n: _row(dist[i], eps_m[i], eps_m[i] > 1.0, conf_m[i])
                 for i, n in enumerate(gmr_parts)}
        groups = {n: skill * k + comp for n in gmr_parts}
        # 2. the visual experts at a camera frame, held between camera frames
        seen = state.seen_image
        knn_score, stage_row = state.knn_score, state.stage
        if knn or stage:
            has = jnp.asarray(frame.has_image, bool)
            knn_score, stage_row = jax.lax.cond(has, lambda: visual(frame),
                                                lambda: (state.knn_score, state.stage))
            seen = seen | has
        if knn:
            ke = knn_score / params.visual_knn_threshold
            kc = jax.nn.sigmoid(params.visual_knn_alpha * jnp.abs(ke - 1.0))
            rows["visual_knn"] = jnp.where(seen, _row(knn_score, ke, ke > 1.0, kc), 0.0)
            alarms["visual_knn"] = seen & (knn_score > params.conformal_visual_knn_threshold)
            parts["visual_knn"] = rows["visual_knn"]
        if stage:
            rows["stage_classifier"] = jnp.where(seen, stage_row, 0.0)
            alarms["stage_classifier"] = rows["stage_classifier"][2] > 0.5
            parts["stage_classifier"] = rows["stage_classifier"]
        # 3. the gate over the causal window
        part_rows = jnp.stack([parts[n] for n in names])  # [E, 4]
        group = jnp.stack([jnp.asarray(groups.get(n, 0), jnp.int32) for n in names])  # [E]
        push = lambda buf, x: jnp.concatenate([buf[1:], jnp.asarray(x, buf.dtype)[None]])  # noqa: E731
        g_eps_buf = push(state.gate_eps, part_rows[:, 1])
        g_grp_buf = push(state.gate_group, group)
        g_ph_buf = push(state.gate_phase, phase)
        g_sk_buf = push(state.gate_skill, skill)
        g_valid = push(state.gate_valid, True)
        x = jnp.maximum(g_eps_buf, 0.0) * jnp.exp(
            -log_scale[jnp.arange(e)[None], g_grp_buf])  # [R, E] eps / s_e[g]
        p = jax.nn.sigmoid(gate_alpha * (x - 1.0))
        cc = jax.nn.sigmoid(gate_alpha * jnp.abs(x - 1.0))
        onehot = (g_sk_buf[:, None] == jnp.arange(num_skills)[None]).astype(jnp.float32)
        gate_in = jnp.concatenate([jnp.log(x + 1e-3), p, cc, g_ph_buf[:, None], onehot], -1)
        logits = net.apply(net_params, gate_in[None], g_valid[None])[0, -1]  # [E]
        w = jax.nn.softmax(logits)
        prob = jnp.sum(w * p[-1])
        raw = prob > params.decision_threshold
        # 4. the causal majority filter over the last `window` raw decisions
        raw_buf = push(state.raw, raw)
        raw_valid = push(state.raw_valid, True)
        inside = raw_valid & (jnp.arange(MAX_WINDOW) >= MAX_WINDOW - params.window)
        votes = jnp.sum((raw_buf & inside).astype(jnp.int32))
        decision = 2 * votes > jnp.sum(inside.astype(jnp.int32))
        new = FrameState(gate_eps=g_eps_buf, gate_group=g_grp_buf, gate_phase=g_ph_buf,
                         gate_skill=g_sk_buf, gate_valid=g_valid, raw=raw_buf,
                         raw_valid=raw_valid, knn_score=jnp.asarray(knn_score, jnp.float32),
                         stage=jnp.asarray(stage_row, jnp.float32), seen_image=seen)
        out = FrameOutput(decision=decision, raw=raw, prob=prob, weights=w,
                          expert_prob=p[-1], parts=part_rows,
                          experts=jnp.stack([rows[n] for n in experts]),
                          alarms=jnp.stack([alarms[n] for n in experts]), group=group)
        return new, out

    return FrameStep(init=init, step=step, experts=experts, gate_inputs=names,
                     input_names=input_names)


def frame_params(manifest: Mapping[str, Any], parameters: Mapping[str, Any]) -> FrameParams:
    """The :class:`FrameParams` of an export's operator parameters (float32 / int32).

    Raises:
        ValueError: a parameter of the wrong size, or a window outside
            ``[1, MAX_WINDOW]``.
    """
    cfg = manifest["fused"]
    s = len(cfg["skill_names"])
    m, k = len(cfg["gmr"]["modality_names"]), int(cfg["gmr"]["num_components"])
    p = parameters

    def thr(name, fallback):
        v = np.asarray(p.get(name, p.get(fallback)), np.float32).reshape(-1)
        if v.size != s * m * k:
            raise ValueError(f"{name} must hold S * M * K = {s * m * k} values, got {v.size}")
        return v.reshape(s, m, k)

    window = int(p.get("window", cfg["window"]))
    if not 1 <= window <= MAX_WINDOW:
        raise ValueError(f"window must be in [1, {MAX_WINDOW}] for the per-frame graph, got "
                         f"{window}")
    knn_thr = float(p.get("visual_knn_threshold", 1.0))
    return FrameParams(
        gmr_thresholds=thr("gmr_thresholds", "gmr_thresholds"),
        gmr_alpha=np.broadcast_to(np.asarray(p["gmr_alpha"], np.float32), (s,)).copy(),
        visual_knn_threshold=np.float32(knn_thr),
        visual_knn_alpha=np.float32(p.get("visual_knn_alpha", 1.0)),
        decision_threshold=np.float32(p.get("decision_threshold", 0.5)),
        window=np.int32(window),
        conformal_gmr_thresholds=thr("conformal_gmr_thresholds", "gmr_thresholds"),
        conformal_visual_knn_threshold=np.float32(
            p.get("conformal_visual_knn_threshold", knn_thr)))


def _names(prefix, tup):
    return [f"{prefix}{n}" for n in tup._fields]


def frame_onnx_bytes(manifest: Mapping[str, Any], arrays: Mapping[str, np.ndarray], *,
                     opset: int = 18) -> bytes:
    """The per-frame function of :func:`make_frame_step` as an ONNX graph (``jax2onnx``).

    Graph inputs, in order: the state ``state_<field>`` (:class:`FrameState`), the
    operator parameters ``<field>`` (:class:`FrameParams`), then the frame (the
    :class:`FrameInput` fields this export uses: ``features``, ``skill``, ``phase``,
    ``has_image`` and, with the visual experts, ``patches``, ``global_features``,
    ``image``). Outputs: the new state ``next_<field>``, then the
    :class:`FrameOutput` fields. The bank, the mixture factors and the networks are
    constants of the graph; the thresholds, slopes, decision threshold and window are
    inputs. Feed ``next_*`` back as ``state_*`` at the next frame; the initial state is
    zeros (``False`` for the bools). The visual experts run inside an ``If`` on
    ``has_image``. Opset 18: with 17, jax2onnx 0.17 writes the reductions inside the
    ``If`` branch in the opset-18 form, which ONNX Runtime refuses.
    """
    try:
        from jax2onnx import to_onnx
    except ImportError:  # pragma: no cover
        raise ImportError("the ONNX export needs jax2onnx (pip install jax2onnx)") from None
    fs = make_frame_step(manifest, arrays)
    state = fs.init()
    params = frame_params(manifest, {"gmr_alpha": 1.0, **_dummy_parameters(manifest)})
    example = _example_frame(manifest, fs.input_names)
    ns, npar = len(state), len(params)

    def flat(*args):
        st = FrameState(*args[:ns])
        pa = FrameParams(*args[ns:ns + npar])
        fr = FrameInput(**dict(zip(fs.input_names, args[ns + npar:])))
        new, out = fs.step(st, pa, fr)
        # a state a frame does not change (the held visual results of a run without
        # them) would be one ONNX value named both state_* and next_*: copy it
        return tuple(_copy(a) for a in new) + tuple(out)

    specs = [jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype)
             for a in tuple(state) + tuple(params) + tuple(example)]
    model = to_onnx(flat, inputs=specs, model_name="ivadjax_fused_frame", opset=opset,
                    input_names=_names("state_", FrameState) + list(FrameParams._fields)
                    + list(fs.input_names),
                    output_names=_names("next_", FrameState) + list(FrameOutput._fields))
    return model.SerializeToString()


def _copy(a):
    return a | jnp.zeros_like(a) if a.dtype == jnp.bool_ else a + jnp.zeros_like(a)


def _dummy_parameters(manifest):
    cfg = manifest["fused"]
    s = len(cfg["skill_names"])
    m, k = len(cfg["gmr"]["modality_names"]), int(cfg["gmr"]["num_components"])
    return {"gmr_thresholds": [1.0] * (s * m * k), "window": 1}


def _example_frame(manifest, input_names):
    """Zero inputs of the right shapes and dtypes, in ``input_names`` order."""
    cfg = manifest["fused"]
    shapes = dict(zip(manifest["array_names"], manifest["array_shapes"]))
    out = {"features": np.zeros((len(cfg["feature_names"]),), np.float32),
           "skill": np.int32(0), "phase": np.float32(0), "has_image": np.bool_(False)}
    if "patches" in input_names:
        _, p, c = shapes["knn_patches"]
        out["patches"] = np.zeros((p, c), np.float32)
        out["global_features"] = np.zeros((shapes["knn_globals"][1],), np.float32)
    if "image" in input_names:
        size = int(cfg["stage_classifier"]["image_size"])
        out["image"] = np.zeros((size, size, 3), np.float32)
    return tuple(out[n] for n in input_names)

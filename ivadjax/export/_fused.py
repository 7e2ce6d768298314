"""A run's whole fused detector as one export (``kind: fused``).

``fused_payload(run)`` gathers what ``ivadjax.deploy.FusedRuntime`` needs from a loaded
run (``ivadjax.pipeline.load_run``): the calibrated per-skill GMR expert, the visual
memory bank (optionally bounded by a greedy k-center coreset of its images), the stage
classifier's parameters, the written-back gate, the majority-filter window, and the
backbone as an ONNX graph (``backbone_onnx_bytes``, converted by ``jax2onnx``).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Mapping, Optional

import numpy as np

import ivadjax
from ivadjax.deploy._format import FORMAT_NAME, FORMAT_VERSION, config_hash, content_hash

__all__ = ["fused_payload", "backbone_onnx_bytes", "onnx_apply", "is_run", "coreset_images"]

# the stage classifier's expected-stage map (``ivadjax.moe.expected_stages`` defaults)
_PRE_UNTIL, _EFFECT_FROM = 0.35, 0.65


def is_run(obj) -> bool:
    """Whether ``obj`` is a loaded run (``ivadjax.pipeline.Run``)."""
    return all(hasattr(obj, a) for a in ("manifest", "experts", "gate", "context"))


def _flatten(tree, prefix: str) -> dict:
    """Nested dicts of arrays -> ``{"prefix.a.b": float32 array}``."""
    out = {}
    if isinstance(tree, Mapping):
        for k, v in tree.items():
            if "." in str(k):
                raise ValueError(f"parameter name {k!r} contains a '.'")
            out.update(_flatten(v, f"{prefix}.{k}"))
    else:
        out[prefix] = np.asarray(tree, np.float32)
    return out


def coreset_images(global_features, ratio: float, *, key) -> np.ndarray:
    """Indices of ``ceil(ratio * N)`` bank images chosen by greedy k-center on their
    global descriptors (``ivadjax.knn.greedy_coreset``), in ascending order."""
    from ivadjax.knn import greedy_coreset

    n = int(np.shape(global_features)[0])
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0.0 < ratio <= 1.0:
        raise ValueError(f"coreset_ratio must be in (0, 1], got {ratio!r}")
    num = max(1, math.ceil(ratio * n))
    idx = np.asarray(greedy_coreset(np.asarray(global_features, np.float32), num, key=key,
                                    projection_dim=None))
    return np.sort(idx)


def _resize_matrix(n_in: int, n_out: int):
    """``[n_out, n_in]``: ``jax.image.resize(..., "bilinear")`` along one axis as a matrix
    (the resize is separable and linear, antialiased when shrinking)."""
    import jax
    import jax.numpy as jnp

    return np.asarray(jax.image.resize(jnp.eye(n_in, dtype=jnp.float32), (n_out, n_in),
                                       "bilinear"))


def onnx_apply(backbone):
    """``backbone.apply`` with its stage-map resizes as constant matrix products.

    jax2onnx does not convert an antialiased ``jax.image.resize`` (it raises
    ``NotImplementedError: resize with antialias=True``), which the CNN backbones use
    to bring every stage map to the patch grid. A bilinear resize is linear and
    separable, so each is replaced by ``R_h @ z @ R_w^T`` with the matrices computed
    by ``jax.image.resize`` itself: the same function, in ops that convert.
    """
    import jax.numpy as jnp

    from ivadjax.models import _features as F

    spec = backbone.spec
    if spec.kind != "cnn":
        return backbone.apply
    import jax

    module = spec.make_module(**dict(backbone.module_kwargs))
    grid = tuple(backbone.grid)
    s = backbone.input_size
    # the matrices are made here, before any conversion traces (jax2onnx replaces
    # jax.image.resize while it converts)
    stages = jax.eval_shape(lambda p, x: module.apply({"params": p["net"]}, x)["stages"],
                            backbone.params, jax.ShapeDtypeStruct((1, s, s, 3), jnp.float32))
    mats = [None if tuple(st.shape[1:3]) == grid else
            (_resize_matrix(st.shape[1], grid[0]), _resize_matrix(st.shape[2], grid[1]))
            for st in stages]

    def apply(params, images_f32):
        out = module.apply({"params": params["net"]}, images_f32)
        outs = []
        for f, p, m in zip(out["stages"], params["projection"], mats):
            z = F.l2_normalize(f @ p)
            if m is not None:
                z = F.l2_normalize(jnp.einsum("ih,bhwc,jw->bijc", m[0], z, m[1]))
            outs.append(z)
        patches = jnp.concatenate(outs, axis=-1) / np.sqrt(len(outs)).astype(np.float32)
        return patches, F.l2_normalize(out["pooled"])

    return apply


def _onnx_conv2d(x, w, stride, padding, groups):
    """``ivadjax.models._layers.conv2d`` as one ``lax.conv_general_dilated``, which
    jax2onnx writes as one ONNX ``Conv`` (with ``group``)."""
    import jax

    from ivadjax.models._layers import _pad_pairs

    pad = _pad_pairs(padding, x.shape[1:3], w.shape[0], stride)
    return jax.lax.conv_general_dilated(x, w, (stride, stride), pad,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        feature_group_count=groups)


@contextlib.contextmanager
def _onnx_convolutions():
    """While converting: the backbone's convolutions as plain convolutions.

    ``conv2d`` writes depthwise convolutions as ``k*k`` shifted multiply-adds and small
    dense ones as im2col products, the fast forms on XLA:CPU; converted to ONNX they
    become hundreds of Slice/Mul/Add nodes that ONNX Runtime runs one by one (68 ms for
    MobileNetV2 at 64x64 on the 2-core CPU, most of it in those nodes). The same
    function as ONNX ``Conv`` nodes is what ONNX Runtime is fast at; the values are
    those of ``conv2d`` (the same sums, in another order).
    """
    from ivadjax.models import _layers

    saved = _layers.conv2d
    _layers.conv2d = _onnx_conv2d
    try:
        yield
    finally:
        _layers.conv2d = saved


def backbone_onnx_bytes(backbone, *, opset: int = 17) -> bytes:
    """``backbone.apply(params, images)`` as an ONNX graph for one frame.

    Converted from :func:`onnx_apply` (equal to ``backbone.apply``), its convolutions as
    ONNX ``Conv`` nodes (see ``_onnx_convolutions``). Input ``images`` float32 ``[1, S, S, 3]`` (resized to S and normalised with the
    backbone's mean and std, as ``backbone.preprocess`` does); outputs ``patches``
    ``[1, h, w, C]`` and ``global_features`` ``[1, G]``. The batch is fixed at 1 (the
    robot's case): with a symbolic batch axis the conversion fails on a shape comparison.
    """
    import jax
    import jax.numpy as jnp

    try:
        from jax2onnx import to_onnx
    except ImportError:  # pragma: no cover
        raise ImportError("the ONNX export needs jax2onnx (pip install jax2onnx)") from None
    params, apply, s = backbone.params, onnx_apply(backbone), backbone.input_size
    with _onnx_convolutions():
        model = to_onnx(lambda x: apply(params, x),
                        inputs=[jax.ShapeDtypeStruct((1, s, s, 3), jnp.float32)],
                        model_name=f"ivadjax_backbone_{backbone.name}", opset=opset,
                        input_names=["images"], output_names=["patches", "global_features"])
    return model.SerializeToString()


def _gmr_part(model, cfg, arrays, params):
    det = model.detectors
    g = det.gmm
    if np.asarray(g.covariances).ndim != 4:
        raise ValueError("only full covariances can be exported")
    arrays.update(gmr_weights=np.asarray(g.weights), gmr_means=np.asarray(g.means),
                  gmr_covariances=np.asarray(g.covariances))
    d_max = np.asarray(det.d_max, np.float64)  # [S, M, K]
    cfg["gmr"] = {"input_index": [int(i) for i in model.input_index],
                  "output_index": [int(i) for i in model.output_index],
                  "modality_names": list(det.modality_names),
                  "modality_dims": [int(d) for dims in det.modality_dims for d in dims],
                  "modality_sizes": [len(dims) for dims in det.modality_dims],
                  "num_components": int(d_max.shape[-1])}
    params.update(gmr_thresholds=d_max.reshape(-1).tolist(),
                  gmr_thresholds_shape=list(d_max.shape),
                  gmr_alpha=np.broadcast_to(np.asarray(det.alpha, np.float64),
                                            d_max.shape[:1]).tolist())
    return list(model.feature_names), list(model.skill_names)


def _knn_part(model, backbone, cfg, arrays, params, coreset_ratio, key):
    bank = model.bank
    patches = np.asarray(bank.patches, np.float32)
    glob = np.asarray(bank.global_features, np.float32)
    n_all = patches.shape[0]
    if coreset_ratio is not None:
        import jax

        idx = coreset_images(glob, coreset_ratio, key=jax.random.key(0) if key is None else key)
        patches, glob = patches[idx], glob[idx]
    top = min(int(model.top_images), patches.shape[0])
    if int(model.k) > top * patches.shape[1]:
        raise ValueError(f"coreset_ratio={coreset_ratio} keeps {patches.shape[0]} images, too "
                         f"few for k={model.k}")
    grid = bank.grid or backbone.grid
    arrays.update(knn_patches=patches, knn_globals=glob)
    cfg["visual_knn"] = {"k": int(model.k), "top_images": top, "refine": int(model.refine),
                         "grid": [int(grid[0]), int(grid[1])], "bank_images": int(n_all),
                         "kept_images": int(patches.shape[0]),
                         "coreset_ratio": None if coreset_ratio is None else float(coreset_ratio)}
    cfg["backbone"] = {"name": backbone.name, "input_size": int(backbone.input_size),
                       "mean": [float(v) for v in backbone.spec.mean],
                       "std": [float(v) for v in backbone.spec.std]}
    params.update(visual_knn_threshold=float(np.asarray(model.threshold)),
                  visual_knn_alpha=float(np.asarray(model.alpha)))


def _stage_part(expert, cfg, arrays):
    m = expert.model
    arrays.update(_flatten(m.params, "stage"))
    c = {"encoder": m.encoder, "embed_dim": int(m.embed_dim), "hidden": int(m.hidden),
         "num_skills": int(m.num_skills), "pre_until": _PRE_UNTIL, "effect_from": _EFFECT_FROM}
    if m.encoder == "backbone":  # reads the visual k-NN expert's global descriptors
        c["backbone"] = list(expert.backbone)
    else:
        c.update(image_size=int(expert.image_size), widths=list(m.widths))
    cfg["stage_classifier"] = c


def _gate_part(gate, cfg, arrays):
    arrays.update(_flatten(gate.params["net"], "gate.net"))
    arrays["gate.log_scale"] = np.asarray(gate.params["log_scale"], np.float32)
    arrays["gate.log_alpha"] = np.asarray(gate.params["log_alpha"], np.float32)
    e = len(gate.expert_names)
    cfg["gate"] = {"expert_names": list(gate.expert_names), "num_skills": int(gate.num_skills),
                   "hidden": int(gate.hidden), "kernel": int(gate.kernel),
                   "layers": int(gate.layers),
                   "num_groups": list(gate.num_groups or (1,) * e),
                   "alpha_index": list(gate.alpha_index or range(e)),
                   "receptive_field": int(gate.net.receptive_field)}


def fused_payload(run, *, coreset_ratio: Optional[float] = None, key=None,
                  calibration: Optional[Mapping[str, Any]] = None, onnx: bool = False,
                  require_onnx: bool = True):
    """The ``(manifest, parameters, arrays, graphs)`` of a run's fused export.

    Args:
        run: a loaded run (``ivadjax.pipeline.load_run``) with a learned gate.
        coreset_ratio: keep this fraction of the visual bank's images (greedy k-center
            on their global descriptors); ``None`` keeps them all (then the runtime
            matches ``score_run``).
        key: PRNG key of the coreset's first point (default ``jax.random.key(0)``).
        calibration: statistics to record (e.g. the run's conformal calibration).
        onnx: convert the backbone and the per-frame scoring (``step.onnx``, see
            ``ivadjax.export.frame_onnx_bytes``) to ONNX (needed when the run has a
            visual k-NN expert).
        require_onnx: refuse a visual run without ``onnx`` (``False``: the payload
            without graphs, e.g. for ``make_frame_step``).

    Returns:
        ``(manifest, parameters, arrays, graphs)``; ``graphs`` maps graph names to
        serialised ONNX models.

    Raises:
        ValueError: a run without a gate, an expert this export does not know, or a
            visual expert without ``onnx``.
    """
    if not is_run(run):
        raise ValueError(f"run must be an ivadjax.pipeline.Run, got {type(run).__name__}")
    if run.gate is None:
        raise ValueError("the run has no learned gate; a fused export needs one")
    known = ("gmr", "visual_knn", "stage_classifier")
    unknown = [n for n in run.experts if n not in known]
    if unknown:
        raise ValueError(f"cannot export the expert(s) {unknown}; a fused export knows {list(known)}")
    cfg: dict = {"task": run.manifest.get("task"), "experts": list(run.experts),
                 "window": int(run.manifest["window"])}
    arrays: dict = {}
    params: dict = {"decision_threshold": float(run.gate.decision_threshold) if run.gate is not None
                    else 0.5, "window": int(run.manifest["window"])}
    graphs: dict = {}
    feature_names, skill_names = None, None
    if "gmr" in run.experts:
        feature_names, skill_names = _gmr_part(run.experts["gmr"], cfg, arrays, params)
    if "visual_knn" in run.experts:
        if not onnx and require_onnx:
            raise ValueError("a run with a visual k-NN expert exports its backbone as ONNX: "
                             "use format='onnx'")
        backbone = run.context.backbone
        _knn_part(run.experts["visual_knn"], backbone, cfg, arrays, params, coreset_ratio, key)
        if onnx:
            graphs["backbone"] = backbone_onnx_bytes(backbone)
    elif coreset_ratio is not None:
        raise ValueError("coreset_ratio needs a run with a visual k-NN expert")
    if "stage_classifier" in run.experts:
        stage = run.experts["stage_classifier"]
        if stage.model.encoder == "backbone":
            if "visual_knn" not in run.experts:
                raise ValueError("a stage classifier over backbone descriptors exports with "
                                 "the visual k-NN expert, whose backbone graph it shares; "
                                 "this run has none")
            from ivadjax.moe._stage_expert import check_stage_backbone

            check_stage_backbone(stage, run.context.backbone)
        _stage_part(stage, cfg, arrays)
    _gate_part(run.gate, cfg, arrays)
    if feature_names is None:
        raise ValueError("a fused export needs the run's GMR expert (its feature names)")
    from ivadjax import sim

    try:
        cfg["image_size"] = int(sim.make_task(cfg["task"]).image_size)
    except Exception:  # an unknown task: frames are checked for the backbone size only
        cfg["image_size"] = None
    calibration = dict(calibration or {})
    _conformal_part(cfg, params, calibration)
    cfg.update(feature_names=feature_names, skill_names=skill_names,
               parameter_names=list(params))
    names = list(arrays)
    manifest = {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION,
        "ivadjax_version": ivadjax.__version__, "kind": "fused", "dtype": "float32",
        "input_names": feature_names, "expert_order": list(run.experts),
        "array_names": names, "array_shapes": [list(np.shape(arrays[n])) for n in names],
        "calibrated_false_alarm_rate": calibration.get("false_alarm_rate"),
        "calibration_level": calibration.get("level"),
        "calibration": {k: v for k, v in calibration.items()
                        if isinstance(v, (int, float, str, bool)) or v is None},
        "fused": cfg,
    }
    arrays = {n: np.asarray(a, np.float32) for n, a in arrays.items()}
    manifest["config_hash"] = config_hash(manifest)
    manifest["content_hash"] = content_hash(manifest, arrays)
    if onnx:
        from ivadjax.export._frame import FRAME_GRAPH, frame_onnx_bytes

        graphs[FRAME_GRAPH] = frame_onnx_bytes(manifest, arrays)
    return manifest, params, arrays, graphs


def _conformal_part(cfg, params, calibration):
    """The conformal alarm thresholds (operator parameters): from the calibration
    statistics of ``ivadjax calibrate`` where it set them, else the run's thresholds."""
    thr = np.asarray(params["gmr_thresholds"], np.float64)
    shape = list(params["gmr_thresholds_shape"])
    got = calibration.get("conformal_gmr_thresholds")
    if got is not None:
        got = np.asarray(got, np.float64).reshape(-1)
        if got.size != thr.size:
            raise ValueError(f"calibration's conformal_gmr_thresholds has {got.size} values; "
                             f"the run's GMR has {shape} = {thr.size}")
        thr = got
    params["conformal_gmr_thresholds"] = thr.tolist()
    params["conformal_gmr_thresholds_shape"] = shape
    if "visual_knn" in cfg["experts"]:
        params["conformal_visual_knn_threshold"] = float(calibration.get(
            "conformal_visual_knn_threshold", params["visual_knn_threshold"]))

"""Runtime for exported detectors, without jax: numpy (and onnxruntime for an ONNX export).

``load(path)`` reads a file written by ``ivadjax.export.export_detector`` (ROS 2 YAML,
JSON, npz, or an ONNX folder), checks its format version and content hash, and returns a
runtime whose ``score(x_in[N, I], x_out[N, O])`` gives ``.score``, ``.eps``, ``.pred``,
``.conf`` (numpy ``[N]``) with the same decisions as ``ivadjax.gmm.gmr_detect``.

Example:
    >>> import ivadjax.deploy
    >>> rt = ivadjax.deploy.load("detector.yaml")          # doctest: +SKIP
    >>> out = rt.score(x_in, x_out)                         # doctest: +SKIP
    >>> out.pred, out.conf                                  # doctest: +SKIP

This package must never import jax, flax or a jax-importing ivadjax sub-package.
"""

from __future__ import annotations

import os

from ivadjax.deploy._format import FORMAT_VERSION, FORMATS, FormatError, read_any
from ivadjax.deploy._fused import STEP_GRAPH, FusedRuntime, FusedStep
from ivadjax.deploy._runtime import (GMRRuntime, OnnxGMRRuntime, RuntimeOutput, SkillGMRRuntime,
                                     confidence)

__all__ = ["load", "FusedRuntime", "FusedStep", "GMRRuntime", "SkillGMRRuntime", "OnnxGMRRuntime", "RuntimeOutput", "FormatError",
           "FORMAT_VERSION", "FORMATS", "confidence"]


def load(path, *, format: str | None = None, backend: str = "auto", **overrides):
    """Loads an exported detector.

    Args:
        path: a ``.yaml`` (ROS 2 parameters), ``.json`` or ``.npz`` file, or an ONNX export
            folder (``model.onnx`` + ``detector.json``).
        format: ``"ros2" | "json" | "npz" | "onnx"``; default from the path.
        backend: ``"auto"`` (ONNX Runtime for an ONNX folder, numpy otherwise),
            ``"numpy"`` or ``"onnx"`` (the latter only for an ONNX folder). A fused ONNX
            export runs its per-frame graph ``step.onnx`` in ONNX Runtime (``"auto"``,
            ``"onnx"``) or its scoring in numpy (``"numpy"``; the backbone graph runs in
            ONNX Runtime either way).
        **overrides: operator parameters to set on top of the file's (``thresholds``
            ``[M, K]``, ``alpha``, ``false_alarm_rate``), e.g. from ROS 2 node parameters.

    Returns:
        ``GMRRuntime`` (numpy) or ``OnnxGMRRuntime`` for a GMR detector;
        ``SkillGMRRuntime`` (``score(x_in, x_out, skill)``) for a per-skill one;
        ``FusedRuntime`` (``reset()``, ``step(features_t, image_t, skill_t, phase_t)``)
        for a run's fused detector (``rt.backend`` says which scoring runs).

    Raises:
        FormatError: newer format version, truncated or edited file (content hash
            mismatch), inconsistent shapes. The message names the problem.
        FileNotFoundError: nothing at ``path``.
    """
    if backend not in ("auto", "numpy", "onnx"):
        raise ValueError(f"backend must be 'auto', 'numpy' or 'onnx', got {backend!r}")
    doc = read_any(os.fspath(path), format)
    kind = doc["manifest"].get("kind")
    if kind == "fused":
        graphs = doc["onnx_path"] or {}
        if backend == "onnx" and STEP_GRAPH not in graphs:
            raise ValueError(f"backend='onnx' needs a fused ONNX export with its per-frame "
                             f"graph {STEP_GRAPH}.onnx; {path!r} has none (use backend='numpy')")
        use = "onnx" if backend == "onnx" or (backend == "auto" and STEP_GRAPH in graphs) \
            else "numpy"
        rt = FusedRuntime(doc["manifest"], doc["parameters"], doc["arrays"],
                          onnx_paths=graphs, node_name=doc["node_name"],
                          source=os.fspath(path), backend=use)
        return rt.with_parameters(**overrides) if overrides else rt
    if kind not in ("gmr", "skill_gmr"):
        raise FormatError(f"{path}: unsupported detector kind {kind!r}")
    if kind == "skill_gmr":
        if backend == "onnx":
            raise ValueError("per-skill exports have no ONNX graph; use backend='numpy'")
        rt = SkillGMRRuntime(doc["manifest"], doc["parameters"], doc["arrays"],
                             node_name=doc["node_name"], source=os.fspath(path))
        return rt.with_parameters(**overrides) if overrides else rt
    use_onnx = backend == "onnx" or (backend == "auto" and doc["format"] == "onnx")
    if use_onnx and doc["onnx_path"] is None:
        raise ValueError(f"backend='onnx' needs an ONNX export folder; {path!r} is {doc['format']}")
    kw = dict(node_name=doc["node_name"], source=os.fspath(path))
    if use_onnx:
        rt = OnnxGMRRuntime(doc["manifest"], doc["parameters"], doc["arrays"],
                            onnx_path=doc["onnx_path"], **kw)
    else:
        rt = GMRRuntime(doc["manifest"], doc["parameters"], doc["arrays"], **kw)
    return rt.with_parameters(**overrides) if overrides else rt

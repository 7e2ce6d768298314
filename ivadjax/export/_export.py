"""``export_detector``: a fitted GMR detector to a ROS 2 / JSON / npz / ONNX export."""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import numpy as np

import ivadjax
from ivadjax._checks import check_choice
from ivadjax.deploy._format import (DEFAULT_NODE, FORMAT_NAME, FORMAT_VERSION, FORMATS,
                                    config_hash, content_hash, write_fused_onnx_dir,
                                    write_json, write_npz, write_onnx_dir, write_ros2)
from ivadjax.gmm import GMRDetector, SkillGMR

__all__ = ["export_detector", "detector_payload"]


def _names(name: str, given, count: int, default_prefix: str) -> list[str]:
    if given is None:
        return [f"{default_prefix}{j}" for j in range(count)]
    given = [str(n) for n in given]
    if len(given) != count:
        raise ValueError(f"{name} must name {count} columns, got {len(given)}: {given}")
    if len(set(given)) != count:
        raise ValueError(f"{name} has repeated names: {given}")
    return given


def _units(name: str, given, names: Sequence[str]) -> list[str]:
    if given is None:
        return [""] * len(names)
    if isinstance(given, Mapping):
        unknown = sorted(set(given) - set(names))
        if unknown:
            raise ValueError(f"{name} names unknown columns {unknown}; columns are {list(names)}")
        return [str(given.get(n, "")) for n in names]
    given = [str(u) for u in given]
    if len(given) != len(names):
        raise ValueError(f"{name} must give {len(names)} units, got {len(given)}")
    return given


def _stat(name, value):
    """A statistic as a scalar or a flat list of one scalar type (ROS 2 parameters)."""
    if isinstance(value, np.ndarray):
        value = value.reshape(-1).tolist() if value.ndim else value.item()
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, (list, tuple)):
        value = [v.item() if isinstance(v, np.generic) else v for v in value]
        kinds = {bool if isinstance(v, bool) else (float if isinstance(v, (int, float)) else
                 str if isinstance(v, str) else None) for v in value}
        if None in kinds or len(kinds) > 1:
            raise ValueError(f"statistic {name!r} must be a flat list of one scalar type, "
                             f"got {value!r}")
        return value
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ValueError(f"statistic {name!r} must be a scalar or a flat list, got "
                     f"{type(value).__name__}")


def _calibration_parts(calibration, detector: GMRDetector):
    """Arrays, hashed config fields and descriptive stats from a ``ThresholdCalibration``."""
    if calibration is None:
        return {}, {"calibrated_false_alarm_rate": None, "calibration_level": None}, {}
    m, k = len(detector.modality_names), int(detector.gmm.num_components)
    rates = np.asarray(calibration.rates, np.float64).reshape(-1)
    table = np.asarray(calibration.table, np.float64)
    if table.shape != (rates.size, m, k):
        raise ValueError(f"calibration.table must have shape [L, M, K] = "
                         f"{(rates.size, m, k)}, got {table.shape}")
    if not np.allclose(np.asarray(calibration.detector.d_max), np.asarray(detector.d_max)):
        raise ValueError("calibration was made for other thresholds than the detector's; "
                         "export calibration.detector")
    arrays = {"table_rates": rates, "table_thresholds": table}
    config = {"calibrated_false_alarm_rate": float(calibration.false_alarm_rate),
              "calibration_level": str(calibration.level)}
    stats = {str(a): b for a, b in dict(calibration.stats).items()}
    return arrays, config, stats


def detector_payload(detector: GMRDetector, *, calibration=None, input_names=None,
                     output_names=None, input_units=None, output_units=None,
                     extra_stats: Mapping[str, Any] | None = None):
    """The ``(manifest, parameters, arrays)`` of an export (see ``ivadjax.deploy._format``).

    Args: as ``export_detector``.
    """
    skill = isinstance(detector, SkillGMR)
    if not (skill or isinstance(detector, GMRDetector)):
        raise ValueError(f"detector must be an ivadjax.gmm.GMRDetector or SkillGMR, got "
                         f"{type(detector).__name__}")
    model, detector = (detector, detector.detectors) if skill else (None, detector)
    g = detector.gmm
    i, o = detector.num_inputs, detector.num_outputs
    k = int(np.shape(g.weights)[-1])
    if np.asarray(g.covariances).ndim != 3 + skill:
        raise ValueError("only full covariances (GMM.covariances [K, D, D]) can be exported")
    dtype = np.dtype(np.asarray(g.means).dtype).name
    if skill:
        feats = model.feature_names
        input_names = input_names or [feats[c] for c in model.input_index]
        output_names = output_names or [feats[c] for c in model.output_index]
    in_names = _names("input_names", input_names, i, "in_")
    out_names = _names("output_names", output_names, o, "out_")
    arrays = {"gmm_weights": np.asarray(g.weights), "gmm_means": np.asarray(g.means),
              "gmm_covariances": np.asarray(g.covariances)}
    if skill:
        cal_arrays, stats = {}, dict(calibration or {})
        cal_config = {"calibrated_false_alarm_rate": stats.get("false_alarm_rate"),
                      "calibration_level": stats.get("level")}
        stats.pop("scale", None)  # [S, K], not a flat list
    else:
        cal_arrays, cal_config, stats = _calibration_parts(calibration, detector)
    arrays.update(cal_arrays)
    if extra_stats:
        stats.update({str(a): b for a, b in extra_stats.items()})
    stats = {a: _stat(a, b) for a, b in stats.items()}
    names = list(arrays)
    manifest = {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION,
        "ivadjax_version": ivadjax.__version__, "dtype": dtype,
        "num_inputs": i, "num_outputs": o, "num_components": k,
        "kind": "skill_gmr" if skill else "gmr",
        "input_names": in_names, "output_names": out_names,
        "input_units": _units("input_units", input_units, in_names),
        "output_units": _units("output_units", output_units, out_names),
        "modality_names": list(detector.modality_names),
        "modality_dims": [int(d) for dims in detector.modality_dims for d in dims],
        "modality_sizes": [len(dims) for dims in detector.modality_dims],
        "expert_order": ["gmr"],
        "array_names": names, "array_shapes": [list(np.shape(arrays[n])) for n in names],
        **cal_config,
        "calibration": stats,
    }
    if skill:
        manifest["skill_names"] = list(model.skill_names)
    arrays = {n: np.asarray(a, dtype) for n, a in arrays.items()}
    manifest["config_hash"] = config_hash(manifest)
    manifest["content_hash"] = content_hash(manifest, arrays)
    d_max = np.asarray(detector.d_max, np.float64)
    alpha = np.unique(np.asarray(detector.alpha, np.float64))
    if alpha.size != 1:
        raise ValueError(f"the skills' confidence slopes differ ({alpha.tolist()}); export needs "
                         "one alpha")
    parameters = {"thresholds": d_max.reshape(-1).tolist(), "thresholds_shape": list(d_max.shape),
                  "alpha": float(alpha[0])}
    if manifest["calibrated_false_alarm_rate"] is not None:
        parameters["false_alarm_rate"] = float(manifest["calibrated_false_alarm_rate"])
    return manifest, parameters, arrays


def _format_from_path(path: str) -> str:
    low = path.lower()
    for fmt, suffixes in (("ros2", (".yaml", ".yml")), ("json", (".json",)),
                          ("npz", (".npz",)), ("onnx", (".onnx",))):
        if low.endswith(suffixes):
            return fmt
    raise ValueError(f"cannot tell the format from {path!r}; pass format= one of {list(FORMATS)}")


def export_detector(detector: GMRDetector, path, *, format: str | None = None,
                    overwrite: bool = False, calibration=None, input_names=None,
                    output_names=None, input_units=None, output_units=None,
                    node_name: str = DEFAULT_NODE, extra_stats=None,
                    coreset_ratio: float | None = None, key=None) -> str:
    """Writes a fitted GMR detector, or a run's whole fused detector, for
    ``ivadjax.deploy.load``.

    Formats:

    * ``"ros2"``: a ROS 2 parameter file ``node_name: {ros__parameters: {...}}`` with
      scalars and flat lists only; each flattened array ``<name>`` has ``<name>_shape``.
    * ``"json"``: one JSON file ``{"manifest", "parameters", "arrays"}``.
    * ``"npz"``: arrays in an npz archive, manifest and parameters as JSON strings inside.
    * ``"onnx"``: a folder with ``model.onnx`` (the per-frame scoring, thresholds and
      ``alpha`` as graph inputs) and ``detector.json`` (manifest, parameters, arrays).

    The operator parameters (``thresholds`` ``[M, K]``, ``alpha``, ``false_alarm_rate``)
    are plain values in the file and not covered by the content hash; everything else is.

    Files are written atomically (a temporary file or folder beside ``path``, then a
    rename).

    Args:
        detector: a fitted ``ivadjax.gmm.GMRDetector``, or a ``SkillGMR`` (per-skill
            detectors; not for ``onnx``; loads as ``SkillGMRRuntime``), or a loaded run
            (``ivadjax.pipeline.load_run``): its fused detector (``kind: fused``; loads as
            ``FusedRuntime``; a run with a visual k-NN expert needs ``onnx``, which adds
            the backbone graph ``backbone.onnx`` beside ``detector.npz``).
        path: the file (ros2 ``.yaml``, ``.json``, ``.npz``) or folder (onnx).
        format: ``"ros2" | "json" | "npz" | "onnx"``; default from the suffix of ``path``.
        overwrite: replace an existing export.
        calibration: optional ``ivadjax.calib.ThresholdCalibration`` of this detector:
            stores its threshold table (for operator changes of ``false_alarm_rate``),
            its rate, level and statistics. For a ``SkillGMR``, the stats dict of
            ``ivadjax.calib.calibrate_skill_gmr`` (rate and level; no table).
        input_names, output_names: names of the I input and O output columns.
        input_units, output_units: units per column (list, or ``{name: unit}``).
        node_name: the ROS 2 node the parameter file is for.
        extra_stats: further JSON-serialisable statistics for the manifest (e.g. the
            achieved false-alarm rate on fresh data).
        coreset_ratio: a run's export only: keep this fraction of the visual memory
            bank's images (greedy k-center on their global descriptors).
        key: PRNG key of that coreset (default ``jax.random.key(0)``).

    Returns:
        ``path`` as a string.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is False.
        ValueError: bad arguments (naming the argument).
    """
    path = os.fspath(path)
    fmt = _format_from_path(path) if format is None else check_choice("format", format, FORMATS)
    from ivadjax.export._fused import fused_payload, is_run

    if is_run(detector):
        if os.path.lexists(path) and not overwrite:
            raise FileExistsError(f"{path!r} exists; pass overwrite=True to replace it")
        manifest, parameters, arrays, graphs = fused_payload(
            detector, coreset_ratio=coreset_ratio, key=key, calibration=calibration,
            onnx=fmt == "onnx")
        _write(fmt, path, manifest, parameters, arrays, node_name, overwrite,
               lambda: write_fused_onnx_dir(path, manifest, parameters, arrays, graphs,
                                            overwrite=overwrite))
        return path
    if coreset_ratio is not None:
        raise ValueError("coreset_ratio applies to a run's fused export only")
    manifest, parameters, arrays = detector_payload(
        detector, calibration=calibration, input_names=input_names, output_names=output_names,
        input_units=input_units, output_units=output_units, extra_stats=extra_stats)
    if os.path.lexists(path) and not overwrite:
        raise FileExistsError(f"{path!r} exists; pass overwrite=True to replace it")
    if fmt == "onnx" and isinstance(detector, SkillGMR):
        raise ValueError("format='onnx' supports a GMRDetector only; export a SkillGMR as "
                         "ros2, json or npz")

    def onnx_dir():
        from ivadjax.export._onnx import export_onnx_bytes
        write_onnx_dir(path, manifest, parameters, arrays, export_onnx_bytes(detector),
                       overwrite=overwrite)

    _write(fmt, path, manifest, parameters, arrays, node_name, overwrite, onnx_dir)
    return path


def _check_no_nan(arrays) -> None:
    """A NaN in a fitted parameter would make every score NaN on the robot (an infinite
    threshold is allowed: it never alarms)."""
    for name, a in arrays.items():
        a = np.asarray(a)
        if np.issubdtype(a.dtype, np.floating) and np.isnan(a).any():
            raise ValueError(f"the detector's {name!r} (shape {a.shape}) holds "
                             f"{int(np.isnan(a).sum())} NaN value(s); refit it before export")


def _write(fmt, path, manifest, parameters, arrays, node_name, overwrite, onnx_dir):
    _check_no_nan(arrays)
    if fmt == "ros2":
        if not node_name or not str(node_name).replace("_", "").isalnum():
            raise ValueError(f"node_name must be a ROS 2 name (letters, digits, _), got {node_name!r}")
        write_ros2(path, manifest, parameters, arrays, node_name=node_name, overwrite=overwrite)
    elif fmt == "json":
        write_json(path, manifest, parameters, arrays, overwrite=overwrite)
    elif fmt == "npz":
        write_npz(path, manifest, parameters, arrays, overwrite=overwrite)
    else:
        onnx_dir()

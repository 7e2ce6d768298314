"""The exported detector's file formats: constants, hashing, reading and writing (numpy only).

Shared by ``ivadjax.export`` (writer) and ``ivadjax.deploy`` (reader). This module imports
numpy and the standard library only (PyYAML lazily, for the ROS 2 format), never jax.

Every export holds three parts:

* ``manifest``: format and ivadjax versions, the model's configuration (input and output
  names and units, modalities, expert order), the names and shapes of its arrays, the
  ``config_hash`` and ``content_hash``, and descriptive calibration statistics;
* ``arrays``: the model arrays (mixture parameters, the calibration threshold table);
* ``parameters``: what an operator may change on the robot without re-exporting:
  ``thresholds`` (``[M, K]``), ``alpha`` and ``false_alarm_rate``.

``content_hash`` is the sha256 of the model configuration and of every model array (in
the manifest's dtype, C order, little-endian): an edited or truncated array fails it.
It does not cover ``parameters`` (editable by design) nor the descriptive fields
(versions, calibration statistics).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import zipfile
from typing import Any, Mapping

import numpy as np

__all__ = [
    "FORMAT_NAME", "FORMAT_VERSION", "FORMATS", "FormatError", "SUFFIXES",
    "PARAMETER_KEYS", "config_of", "content_hash", "config_hash",
    "write_json", "write_npz", "write_ros2", "write_onnx_dir", "read_any",
    "ros2_dump", "detect_format", "write_fused_onnx_dir", "FUSED_SIDECAR",
]

FORMAT_NAME = "ivadjax-gmr-detector"
# Increase on any change a reader of the previous version would misread. A reader accepts
# files of its own version and older, and refuses newer ones naming both versions.
FORMAT_VERSION = 1
FORMATS = ("ros2", "json", "npz", "onnx")
SUFFIXES = {"ros2": ".yaml", "json": ".json", "npz": ".npz", "onnx": ""}
ONNX_MODEL = "model.onnx"
ONNX_SIDECAR = "detector.json"
DEFAULT_NODE = "ivadjax_gmr_detector"

# Operator-editable parameters (not covered by the content hash).
PARAMETER_KEYS = ("thresholds", "thresholds_shape", "alpha", "false_alarm_rate")
# Manifest fields that define the model (hashed, with the arrays).
CONFIG_KEYS = ("format", "kind", "dtype", "num_inputs", "num_outputs", "num_components",
               "input_names", "output_names", "input_units", "output_units",
               "modality_names", "modality_dims", "modality_sizes", "expert_order",
               "array_names", "array_shapes", "calibrated_false_alarm_rate",
               "calibration_level", "skill_names")
# Descriptive manifest fields (not hashed).
INFO_KEYS = ("format_version", "ivadjax_version", "config_hash", "content_hash",
             "onnx_sha256", "onnx_graphs")
# A fused export (``kind: fused``) keeps its whole configuration in one nested field,
# hashed with the rest; a ROS 2 file holds it as a JSON string.
FUSED_KEYS = ("fused",)
FUSED_SIDECAR = "detector.npz"


class FormatError(ValueError):
    """An export file that cannot be read: wrong kind, newer format version, truncated,
    edited (content hash mismatch) or inconsistent shapes. The message says which."""


# ----------------------------------------------------------------------------- hashing

def config_of(manifest: Mapping[str, Any]) -> dict:
    """The hashed model configuration: the ``CONFIG_KEYS`` fields of ``manifest`` (and
    ``FUSED_KEYS`` for a fused export)."""
    keys = CONFIG_KEYS + (FUSED_KEYS if manifest.get("kind") == "fused" else ())
    return {k: manifest.get(k) for k in keys}


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True).encode()


def config_hash(manifest: Mapping[str, Any]) -> str:
    """``sha256:<hex>`` of the canonical JSON of the model configuration."""
    return "sha256:" + hashlib.sha256(_canonical(config_of(manifest))).hexdigest()


def content_hash(manifest: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> str:
    """``sha256:<hex>`` of the configuration and of every model array's bytes.

    Arrays are hashed in the order of ``manifest["array_names"]``, each as the manifest's
    dtype in C order, little-endian, after its name and shape.
    """
    h = hashlib.sha256(_canonical(config_of(manifest)))
    dtype = np.dtype(manifest["dtype"]).newbyteorder("<")
    for name in manifest["array_names"]:
        a = np.ascontiguousarray(np.asarray(arrays[name], dtype=dtype))
        h.update(_canonical([name, list(a.shape)]))
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()


# ----------------------------------------------------------------------------- atomic files

def _check_target(path: str, overwrite: bool) -> None:
    if os.path.lexists(path) and not overwrite:
        raise FileExistsError(f"{path!r} exists; pass overwrite=True to replace it")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise FileNotFoundError(f"the folder of {path!r} does not exist")


def _umask() -> int:
    um = os.umask(0o022)
    os.umask(um)
    return um


def _atomic_write(path: str, data: bytes, overwrite: bool) -> None:
    """Writes ``data`` to a temporary file beside ``path``, then renames it into place."""
    _check_target(path, overwrite)
    parent = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix="-" + os.path.basename(path), dir=parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; exports are ordinary files
        if overwrite and os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _atomic_dir(path: str, files: Mapping[str, bytes], overwrite: bool) -> None:
    """Writes ``files`` into a temporary folder beside ``path``, then renames it into place.

    Replacing an existing export (``overwrite``) moves the old one aside first, renames the
    new one in, then deletes the old: a reader sees the old or the new export, never a mix.
    """
    _check_target(path, overwrite)
    parent = os.path.dirname(os.path.abspath(path))
    tmp = tempfile.mkdtemp(prefix=".tmp-", suffix="-" + os.path.basename(path), dir=parent)
    old = None
    try:
        for name, data in files.items():
            with open(os.path.join(tmp, name), "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(os.path.join(tmp, name), 0o666 & ~_umask())
        os.chmod(tmp, 0o777 & ~_umask())
        if os.path.lexists(path):
            old = tempfile.mkdtemp(prefix=".old-", dir=parent)
            os.rmdir(old)
            os.replace(path, old)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not os.path.lexists(path):
            os.replace(old, path)
        raise
    if old is not None:
        if os.path.isdir(old) and not os.path.islink(old):
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.unlink(old)


# ----------------------------------------------------------------------------- writers

def _array_entry(a: np.ndarray) -> dict:
    return {"shape": list(a.shape), "data": [float(v) for v in a.reshape(-1)]}


def _json_payload(manifest, parameters, arrays) -> dict:
    return {"manifest": dict(manifest), "parameters": dict(parameters),
            "arrays": {n: _array_entry(np.asarray(arrays[n])) for n in manifest["array_names"]}}


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1, allow_nan=True) + "\n").encode()


def write_json(path, manifest, parameters, arrays, *, overwrite=False) -> None:
    """One JSON file: ``{"manifest", "parameters", "arrays": {name: {shape, data}}}``."""
    _atomic_write(path, _json_bytes(_json_payload(manifest, parameters, arrays)), overwrite)


def _npz_bytes(manifest, parameters, arrays) -> bytes:
    import io
    buf = io.BytesIO()
    payload = {n: np.asarray(arrays[n]) for n in manifest["array_names"]}
    payload["__manifest__"] = np.array(json.dumps(dict(manifest)))
    payload["__parameters__"] = np.array(json.dumps(_jsonable(parameters)))
    np.savez(buf, **payload)
    return buf.getvalue()


def write_npz(path, manifest, parameters, arrays, *, overwrite=False) -> None:
    """An npz archive: the arrays, plus ``manifest`` and ``parameters`` as JSON strings
    (0-d unicode arrays, readable with ``allow_pickle=False``)."""
    _atomic_write(path, _npz_bytes(manifest, parameters, arrays), overwrite)


def write_fused_onnx_dir(path, manifest, parameters, arrays, graphs: Mapping[str, bytes], *,
                         overwrite=False) -> None:
    """A fused export's folder: ``detector.npz`` (manifest, parameters, arrays) and one
    ``NAME.onnx`` per graph; ``manifest["onnx_graphs"]`` holds each graph's sha256."""
    manifest = dict(manifest)
    manifest["onnx_graphs"] = {n: "sha256:" + hashlib.sha256(b).hexdigest()
                               for n, b in graphs.items()}
    files = {f"{n}.onnx": b for n, b in graphs.items()}
    files[FUSED_SIDECAR] = _npz_bytes(manifest, parameters, arrays)
    _atomic_dir(path, files, overwrite)


def write_onnx_dir(path, manifest, parameters, arrays, onnx_bytes: bytes, *,
                   overwrite=False) -> None:
    """A folder with ``model.onnx`` (the scoring graph) and ``detector.json`` (manifest,
    operator parameters and the arrays, in the JSON layout)."""
    manifest = dict(manifest)
    manifest["onnx_sha256"] = "sha256:" + hashlib.sha256(onnx_bytes).hexdigest()
    sidecar = _json_bytes(_json_payload(manifest, parameters, arrays))
    _atomic_dir(path, {ONNX_MODEL: onnx_bytes, ONNX_SIDECAR: sidecar}, overwrite)


def _jsonable(parameters):
    return {k: (np.asarray(v).reshape(-1).tolist() if isinstance(v, np.ndarray) else v)
            for k, v in parameters.items()}


# ROS 2 parameter file: scalars and flat lists only, each flattened array's shape beside it.

def _yaml_float(x: float) -> str:
    x = float(x)
    if math.isnan(x):
        return ".nan"
    if math.isinf(x):
        return ".inf" if x > 0 else "-.inf"
    r = repr(x)
    # YAML 1.1 (PyYAML) reads "1e-05" as a string; ROS 2 wants doubles to look like doubles.
    if "e" in r:
        mant, exp = r.split("e")
        if "." not in mant:
            mant += ".0"
        if exp[0] not in "+-":
            exp = "+" + exp
        r = f"{mant}e{exp}"
    elif "." not in r:
        r += ".0"
    return r


def _yaml_scalar(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return _yaml_float(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid YAML double-quoted scalar
    raise TypeError(f"cannot write {type(v).__name__} as a ROS 2 parameter")


def _yaml_value(v) -> str:
    if isinstance(v, (list, tuple, np.ndarray)):
        items = list(np.asarray(v).reshape(-1).tolist()) if isinstance(v, np.ndarray) else list(v)
        if not items:
            raise ValueError("ROS 2 parameters cannot be empty lists")
        kinds = {type(i) for i in items}
        if len(kinds) > 1 and not kinds <= {int, float}:
            raise ValueError(f"ROS 2 list parameters must be of one type, got {kinds}")
        if float in kinds:
            items = [float(i) for i in items]
        return "[" + ", ".join(_yaml_scalar(i) for i in items) + "]"
    return _yaml_scalar(v)


def ros2_dump(node_name: str, params: Mapping[str, Any], comments: Mapping[str, str] = {}) -> str:
    """Emits ``node_name: {ros__parameters: {...}}`` with one scalar or flat list per key.

    Empty lists are skipped (ROS 2 cannot type them); ``comments[key]`` goes above a key.
    """
    lines = [f"{node_name}:", "  ros__parameters:"]
    for key, value in params.items():
        if isinstance(value, (list, tuple, np.ndarray)) and len(np.asarray(value).reshape(-1)) == 0:
            continue
        if key in comments:
            lines.append(f"    # {comments[key]}")
        lines.append(f"    {key}: {_yaml_value(value)}")
    return "\n".join(lines) + "\n"


_ROS2_COMMENTS = {
    "thresholds": "OPERATOR: D_max per modality and component, row-major [M, K] "
                  "(shape in thresholds_shape); eps = distance / threshold, eps > 1 is an anomaly",
    "alpha": "OPERATOR: confidence slope of eq. 5, conf = sigmoid(alpha * |eps - 1|)",
    "false_alarm_rate": "OPERATOR: false-alarm target; a value other than "
                        "calibrated_false_alarm_rate takes the thresholds from table_thresholds "
                        "(the largest tabulated rate <= this one), ignoring `thresholds`",
    "format_version": "model (do not edit below: covered by content_hash)",
}


def write_ros2(path, manifest, parameters, arrays, *, node_name=DEFAULT_NODE,
               overwrite=False) -> None:
    """A ROS 2 parameter file; operator parameters first, then the manifest and arrays."""
    flat: dict = {}
    for k in _parameter_keys(manifest):
        if k in parameters and parameters[k] is not None:
            flat[k] = parameters[k]
    for k, v in manifest.items():
        if k == "calibration":
            continue
        if v is None:
            continue
        if k in FUSED_KEYS:  # nested configuration: one JSON string parameter
            v = json.dumps(v, sort_keys=True)
        if k == "array_shapes":  # nested -> flat dims plus one rank per array
            flat["array_ranks"] = [len(sh) for sh in v]
            v = [int(d) for sh in v for d in sh]
        flat[k] = v
    calib = manifest.get("calibration") or {}
    keys = [k for k, v in calib.items() if not (isinstance(v, (list, tuple)) and not v)
            and v is not None]
    if keys:
        flat["calibration_keys"] = keys
        for k in keys:
            flat[f"calibration_{k}"] = calib[k]
    for n in manifest["array_names"]:
        a = np.asarray(arrays[n])
        flat[n] = a.reshape(-1).astype(np.float64)
        flat[f"{n}_shape"] = list(a.shape)
    header = (f"# ivadjax {manifest.get('kind', 'gmr')} detector, format {FORMAT_NAME} v{manifest['format_version']}.\n"
              "# Lines marked OPERATOR may be edited on the robot; the rest is checked "
              "against content_hash.\n")
    text = header + ros2_dump(node_name, flat, _ROS2_COMMENTS)
    _atomic_write(path, text.encode(), overwrite)


def _parameter_keys(manifest) -> tuple:
    """The operator parameters of an export, in file order."""
    if manifest.get("kind") == "fused":
        return tuple((manifest.get("fused") or {}).get("parameter_names", ()))
    return PARAMETER_KEYS


# ----------------------------------------------------------------------------- readers

def detect_format(path: str) -> str:
    """``"onnx"`` for a folder, else from the suffix (``.yaml``/``.yml``, ``.json``, ``.npz``)."""
    if os.path.isdir(path):
        return "onnx"
    low = str(path).lower()
    if low.endswith((".yaml", ".yml")):
        return "ros2"
    if low.endswith(".json"):
        return "json"
    if low.endswith(".npz"):
        return "npz"
    with open(path, "rb") as f:
        head = f.read(4)
    if head.startswith(b"PK"):
        return "npz"
    if head.lstrip().startswith(b"{"):
        return "json"
    return "ros2"


def _check_version(manifest, path):
    if not isinstance(manifest, Mapping) or manifest.get("format") != FORMAT_NAME:
        got = manifest.get("format") if isinstance(manifest, Mapping) else type(manifest).__name__
        raise FormatError(f"{path}: not an ivadjax GMR detector export (format {got!r}, "
                          f"expected {FORMAT_NAME!r})")
    v = manifest.get("format_version")
    if isinstance(v, bool) or not isinstance(v, int):
        raise FormatError(f"{path}: format_version must be an integer, got {v!r}")
    if v > FORMAT_VERSION:
        raise FormatError(f"{path}: written with format version {v}, newer than the {FORMAT_VERSION} "
                          f"this ivadjax reads; upgrade ivadjax on this machine")
    if v < 1:
        raise FormatError(f"{path}: invalid format version {v}")


def _arrays_from_entries(entries, manifest, path) -> dict:
    if not isinstance(entries, Mapping):
        raise FormatError(f"{path}: 'arrays' must be a mapping")
    out = {}
    for name, shape in zip(manifest["array_names"], manifest["array_shapes"]):
        e = entries.get(name)
        if not isinstance(e, Mapping) or "data" not in e or "shape" not in e:
            raise FormatError(f"{path}: array {name!r} is missing (truncated or edited file?)")
        out[name] = _shaped(name, e["data"], e["shape"], shape, manifest, path)
    return out


def _shaped(name, data, stored_shape, shape, manifest, path):
    shape = tuple(int(s) for s in shape)
    if tuple(int(s) for s in np.asarray(stored_shape).reshape(-1)) != shape:
        raise FormatError(f"{path}: array {name!r} has shape {list(stored_shape)}, the manifest "
                          f"says {list(shape)}")
    try:
        a = np.asarray(data, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise FormatError(f"{path}: array {name!r} is not numeric: {err}") from None
    if a.size != int(np.prod(shape)):
        raise FormatError(f"{path}: array {name!r} has {a.size} values, its shape {list(shape)} "
                          f"needs {int(np.prod(shape))} (truncated or edited file?)")
    return a.reshape(shape).astype(manifest["dtype"])


def _read_json_obj(path):
    try:
        with open(path, "rb") as f:
            return json.loads(f.read().decode())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FormatError(f"{path}: not valid JSON (truncated or edited file?): {err}") from None


def _split_json(obj, path):
    if not isinstance(obj, Mapping) or not {"manifest", "parameters", "arrays"} <= set(obj):
        raise FormatError(f"{path}: expected keys 'manifest', 'parameters', 'arrays' "
                          "(truncated or not an ivadjax export?)")
    manifest = obj["manifest"]
    _check_version(manifest, path)
    return manifest, dict(obj["parameters"]), _arrays_from_entries(obj["arrays"], manifest, path)


def _read_npz(path):
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            if "__manifest__" not in files:
                raise FormatError(f"{path}: no manifest inside (not an ivadjax export?)")
            manifest = json.loads(str(z["__manifest__"]))
            _check_version(manifest, path)
            params = json.loads(str(z["__parameters__"])) if "__parameters__" in files else {}
            arrays = {}
            for name, shape in zip(manifest["array_names"], manifest["array_shapes"]):
                if name not in files:
                    raise FormatError(f"{path}: array {name!r} is missing")
                a = z[name]
                arrays[name] = _shaped(name, a, a.shape, shape, manifest, path)
    except (zipfile.BadZipFile, EOFError, OSError, json.JSONDecodeError) as err:
        raise FormatError(f"{path}: unreadable npz (truncated or edited file?): {err}") from None
    except ValueError as err:
        if isinstance(err, FormatError):
            raise
        raise FormatError(f"{path}: unreadable npz (truncated or edited file?): {err}") from None
    return manifest, params, arrays


def _read_ros2(path):
    try:
        import yaml
    except ImportError:  # pragma: no cover
        raise ImportError("reading a ROS 2 parameter file needs PyYAML (pip install pyyaml)") from None
    try:
        with open(path, "rb") as f:
            doc = yaml.safe_load(f.read().decode())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise FormatError(f"{path}: not valid YAML (truncated or edited file?): {err}") from None
    if not isinstance(doc, Mapping) or len(doc) != 1:
        raise FormatError(f"{path}: expected one node `name: {{ros__parameters: ...}}`")
    node_name, body = next(iter(doc.items()))
    if not isinstance(body, Mapping) or not isinstance(body.get("ros__parameters"), Mapping):
        raise FormatError(f"{path}: node {node_name!r} has no ros__parameters mapping")
    flat = dict(body["ros__parameters"])
    manifest = {k: flat[k] for k in CONFIG_KEYS + INFO_KEYS + FUSED_KEYS if k in flat}
    _check_version(manifest, path)
    for k in FUSED_KEYS:
        if isinstance(manifest.get(k), str):
            try:
                manifest[k] = json.loads(manifest[k])
            except json.JSONDecodeError as err:
                raise FormatError(f"{path}: parameter {k!r} is not valid JSON "
                                  f"(truncated or edited file?): {err}") from None
    for k in ("array_names", "array_shapes", "dtype"):
        if k not in manifest:
            raise FormatError(f"{path}: manifest field {k!r} is missing (truncated file?)")
    # array_shapes is stored flat with one rank per array.
    manifest["array_shapes"] = _unflatten_shapes(flat, manifest, path)
    for k in ("calibrated_false_alarm_rate", "calibration_level", "skill_names"):
        manifest.setdefault(k, None)
    calib = {k: flat.get(f"calibration_{k}") for k in flat.get("calibration_keys", [])}
    manifest["calibration"] = calib
    params = {k: flat[k] for k in _parameter_keys(manifest) if k in flat}
    arrays = {}
    for name, shape in zip(manifest["array_names"], manifest["array_shapes"]):
        if name not in flat or f"{name}_shape" not in flat:
            raise FormatError(f"{path}: array {name!r} or {name}_shape is missing "
                              "(truncated or edited file?)")
        arrays[name] = _shaped(name, flat[name], flat[f"{name}_shape"], shape, manifest, path)
    return manifest, params, arrays, str(node_name)


def _unflatten_shapes(flat, manifest, path):
    ranks = flat.get("array_ranks")
    dims = manifest["array_shapes"]
    if ranks is None or sum(ranks) != len(dims) or len(ranks) != len(manifest["array_names"]):
        raise FormatError(f"{path}: array_shapes / array_ranks are inconsistent")
    out, i = [], 0
    for r in ranks:
        out.append([int(d) for d in dims[i:i + r]])
        i += r
    return out


def _verify(manifest, arrays, path):
    want = manifest.get("content_hash")
    got = content_hash(manifest, arrays)
    if want != got:
        raise FormatError(f"{path}: content hash mismatch (the model arrays or configuration were "
                          f"edited or the file is damaged): the file says {want}, its contents "
                          f"hash to {got}")


def read_any(path: str, format: str | None = None) -> dict:
    """Reads and verifies an export.

    Returns:
        ``{"format", "manifest", "parameters", "arrays", "node_name", "onnx_path"}``.

    Raises:
        FormatError: newer format version, truncated or edited file, wrong shapes.
        FileNotFoundError: no such file.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no export at {path!r}")
    fmt = format or detect_format(path)
    node_name, onnx_path = None, None
    if fmt == "json":
        manifest, params, arrays = _split_json(_read_json_obj(path), path)
    elif fmt == "npz":
        manifest, params, arrays = _read_npz(path)
    elif fmt == "ros2":
        manifest, params, arrays, node_name = _read_ros2(path)
    elif fmt == "onnx" and os.path.isfile(os.path.join(path, FUSED_SIDECAR)):
        manifest, params, arrays = _read_npz(os.path.join(path, FUSED_SIDECAR))
        onnx_path = {}
        for name, want in (manifest.get("onnx_graphs") or {}).items():
            p = os.path.join(path, f"{name}.onnx")
            if not os.path.isfile(p):
                raise FormatError(f"{path}: ONNX export lacks {name}.onnx")
            with open(p, "rb") as f:
                got = "sha256:" + hashlib.sha256(f.read()).hexdigest()
            if got != want:
                raise FormatError(f"{p}: ONNX graph hash mismatch (edited or truncated): the "
                                  f"manifest says {want}, the file hashes to {got}")
            onnx_path[name] = p
    elif fmt == "onnx":
        side = os.path.join(path, ONNX_SIDECAR)
        onnx_path = os.path.join(path, ONNX_MODEL)
        for p in (side, onnx_path):
            if not os.path.isfile(p):
                raise FormatError(f"{path}: ONNX export lacks {os.path.basename(p)}")
        manifest, params, arrays = _split_json(_read_json_obj(side), side)
        with open(onnx_path, "rb") as f:
            got = "sha256:" + hashlib.sha256(f.read()).hexdigest()
        if got != manifest.get("onnx_sha256"):
            raise FormatError(f"{onnx_path}: ONNX graph hash mismatch (edited or truncated): "
                              f"the manifest says {manifest.get('onnx_sha256')}, the file hashes "
                              f"to {got}")
    else:
        raise ValueError(f"format must be one of {list(FORMATS)}, got {fmt!r}")
    _verify(manifest, arrays, path)
    return {"format": fmt, "manifest": manifest, "parameters": params, "arrays": arrays,
            "node_name": node_name, "onnx_path": onnx_path}

"""Weight-file readers: restricted unpickler, torch zip / legacy layouts, safetensors."""

import collections
import io
import os
import pickle
import struct
import zipfile

import ml_dtypes
import numpy as np
import pytest

from ivadjax.models import (
    RestrictedUnpickler,
    UnsafePickleError,
    load_safetensors,
    load_state_dict,
    load_torch,
)
from ivadjax.models import _torch_file
import _torch_writers as tio
from _torch_writers import save_safetensors, save_torch_zip


# ----------------------------------------------------------------------------- malicious pickles


class _SystemPayload:
    """Pickles as ``os.system("touch <marker>")``: runs a shell command when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


class _MkdirPayload:
    """Pickles as ``os.mkdir(marker)`` (no shell)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _legacy_file(path, obj_pickle: bytes):
    """A legacy-layout torch file whose object pickle is ``obj_pickle``."""
    with open(path, "wb") as f:
        f.write(pickle.dumps(_torch_file._LEGACY_MAGIC, protocol=2))
        f.write(pickle.dumps(_torch_file._LEGACY_PROTOCOL, protocol=2))
        f.write(pickle.dumps({"protocol_version": 1001, "little_endian": True}, protocol=2))
        f.write(obj_pickle)
        f.write(pickle.dumps([], protocol=2))


def _zip_file(path, obj_pickle: bytes):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", obj_pickle)
        zf.writestr("archive/byteorder", b"little")


def test_payload_is_live_with_plain_pickle(tmp_path):
    # Control: the same bytes given to the ordinary unpickler do run the command,
    # so the refusal tests below test something real.
    marker = tmp_path / "control_marker"
    pickle.loads(pickle.dumps(_SystemPayload(marker)))
    assert marker.exists()


@pytest.mark.parametrize("layout", ["bare", "legacy", "zip"])
@pytest.mark.parametrize("payload", [_SystemPayload, _MkdirPayload])
def test_malicious_pickle_is_refused_and_runs_nothing(tmp_path, layout, payload):
    marker = tmp_path / "marker"
    # A plausible state dict with the payload hidden among real entries.
    obj = collections.OrderedDict(a=1, evil=payload(marker))
    data = pickle.dumps(obj, protocol=2)
    with pytest.raises(UnsafePickleError, match=r"posix\.system|os\.system|posix\.mkdir|os\.mkdir"):
        if layout == "bare":
            RestrictedUnpickler(io.BytesIO(data)).load()
        else:
            path = tmp_path / "evil.pth"
            (_legacy_file if layout == "legacy" else _zip_file)(path, data)
            load_torch(path)
    assert not marker.exists()


@pytest.mark.parametrize("module,name", [("builtins", "eval"), ("builtins", "getattr"),
                                         ("subprocess", "Popen"), ("torch", "load"),
                                         ("torch._utils", "system"), ("collections", "namedtuple")])
def test_every_other_global_is_refused(module, name):
    data = b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n."
    with pytest.raises(UnsafePickleError, match="refusing"):
        RestrictedUnpickler(io.BytesIO(data)).load()


def test_unsafe_error_is_a_value_error():
    assert issubclass(UnsafePickleError, ValueError)


# ----------------------------------------------------------------------------- round trips


def _sample_state():
    rng = np.random.default_rng(0)
    return collections.OrderedDict([
        ("conv.weight", rng.standard_normal((4, 3, 3, 3)).astype(np.float32)),
        ("bn.running_mean", rng.standard_normal(4).astype(np.float32)),
        ("bn.num_batches_tracked", np.array(7, np.int64)),
        ("half", rng.standard_normal((2, 5)).astype(np.float16)),
        ("bf16", rng.standard_normal((3,)).astype(ml_dtypes.bfloat16)),
        ("double", rng.standard_normal((2, 2))),
        ("ints", np.arange(6, dtype=np.int32).reshape(2, 3)),
        ("mask", np.array([True, False, True])),
        ("empty", np.zeros((0, 3), np.float32)),
    ])


@pytest.mark.parametrize("fmt", ["zip", "safetensors"])
def test_round_trip(tmp_path, fmt):
    state = _sample_state()
    path = tmp_path / f"w.{'pth' if fmt == 'zip' else 'safetensors'}"
    (save_torch_zip if fmt == "zip" else save_safetensors)(path, state)
    loaded = load_state_dict(path)
    assert list(loaded) == list(state)
    for k, v in state.items():
        assert loaded[k].dtype == v.dtype, k
        assert loaded[k].shape == v.shape, k
        np.testing.assert_array_equal(loaded[k], v, err_msg=k)


def test_zip_non_contiguous_views_and_shared_storage(tmp_path):
    # Two tensors over one storage: a transposed view with an offset, and the
    # whole buffer; torch writes such views when a state dict holds slices.
    base = np.arange(24, dtype=np.float32)
    pid = tio._op_tuple([tio._op_str("storage"), tio._op_global("torch", "FloatStorage"),
                         tio._op_str("0"), tio._op_str("cpu"), tio._op_int(24)])

    def tensor(offset, size, stride):
        args = tio._op_tuple([pid + b"Q", tio._op_int(offset),
                              tio._op_tuple([tio._op_int(n) for n in size]),
                              tio._op_tuple([tio._op_int(n) for n in stride]), b"\x89", tio._OD])
        return tio._op_global("torch._utils", "_rebuild_tensor_v2") + args + b"R"

    pkl = (b"\x80\x02" + tio._OD
           + tio._op_str("t") + tensor(2, (3, 4), (1, 5)) + b"s"
           + tio._op_str("all") + tensor(0, (24,), (1,)) + b"s" + b".")
    path = tmp_path / "views.pth"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", pkl)
        zf.writestr("archive/data/0", base.tobytes())
    out = load_torch(path)
    expect = np.lib.stride_tricks.as_strided(base[2:], (3, 4), (4, 20))
    np.testing.assert_array_equal(out["t"], expect)
    np.testing.assert_array_equal(out["all"], base)
    assert out["t"].flags["C_CONTIGUOUS"] and out["t"].flags["OWNDATA"]


def test_zip_view_outside_storage_is_refused(tmp_path):
    pid = tio._op_tuple([tio._op_str("storage"), tio._op_global("torch", "FloatStorage"),
                         tio._op_str("0"), tio._op_str("cpu"), tio._op_int(4)])
    args = tio._op_tuple([pid + b"Q", tio._op_int(2), tio._op_tuple([tio._op_int(10)]),
                          tio._op_tuple([tio._op_int(1)]), b"\x89", tio._OD])
    pkl = b"\x80\x02" + tio._op_global("torch._utils", "_rebuild_tensor_v2") + args + b"R."
    path = tmp_path / "oob.pth"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/data.pkl", pkl)
        zf.writestr("archive/data/0", np.zeros(4, np.float32).tobytes())
    with pytest.raises(ValueError, match="does not fit"):
        load_torch(path)


def _legacy_state_file(path, arrays, counts=None, truncate=0):
    """Legacy layout written by hand: object pickle, key list, then per storage
    an int64 element count and the raw bytes."""
    names = {np.dtype("<f4"): "FloatStorage", np.dtype("<i8"): "LongStorage"}
    body = [b"\x80\x02", tio._OD]
    for i, (k, a) in enumerate(arrays.items()):
        pid = tio._op_tuple([tio._op_str("storage"), tio._op_global("torch", names[a.dtype]),
                             tio._op_str(str(i)), tio._op_str("cpu"), tio._op_int(a.size),
                             b"N"])
        stride = [int(np.prod(a.shape[j + 1:])) for j in range(a.ndim)]
        args = tio._op_tuple([pid + b"Q", tio._op_int(0),
                              tio._op_tuple([tio._op_int(n) for n in a.shape]),
                              tio._op_tuple([tio._op_int(n) for n in stride]), b"\x89", tio._OD])
        body.append(tio._op_str(k) + tio._op_global("torch._utils", "_rebuild_tensor_v2") + args + b"Rs")
    body.append(b".")
    raw = pickle.dumps(_torch_file._LEGACY_MAGIC, protocol=2) + pickle.dumps(1001, protocol=2)
    raw += pickle.dumps({"protocol_version": 1001, "little_endian": True}, protocol=2)
    raw += b"".join(body) + pickle.dumps([str(i) for i in range(len(arrays))], protocol=2)
    for i, a in enumerate(arrays.values()):
        raw += struct.pack("<q", a.size if counts is None else counts[i]) + a.tobytes()
    with open(path, "wb") as f:
        f.write(raw[: len(raw) - truncate])


def test_legacy_layout(tmp_path):
    arrays = {"w": np.arange(12, dtype=np.float32).reshape(3, 4), "n": np.array([5], np.int64)}
    _legacy_state_file(tmp_path / "legacy.pth", arrays)
    out = load_state_dict(tmp_path / "legacy.pth")
    for k, v in arrays.items():
        np.testing.assert_array_equal(out[k], v)


def test_legacy_truncated_and_bad_count(tmp_path):
    arrays = {"w": np.arange(12, dtype=np.float32)}
    _legacy_state_file(tmp_path / "t.pth", arrays, truncate=5)
    with pytest.raises(ValueError, match="truncated"):
        load_torch(tmp_path / "t.pth")
    _legacy_state_file(tmp_path / "c.pth", arrays, counts=[11])
    with pytest.raises(ValueError, match="11 elements, expected 12"):
        load_torch(tmp_path / "c.pth")


# ----------------------------------------------------------------------------- bad input


def test_missing_file():
    with pytest.raises(ValueError, match="does not exist"):
        load_state_dict("no/such/weights.pth")
    with pytest.raises(ValueError, match="does not exist"):
        load_safetensors("no/such/weights.safetensors")


def test_a_folder_given_as_the_weights_file(tmp_path):
    from ivadjax import models

    for load in (load_state_dict, load_safetensors, load_torch,
                 lambda p: models.get_backbone("resnet18", weights=p)):
        with pytest.raises(ValueError, match="is a folder, not a file"):
            load(tmp_path)


def test_garbage_file(tmp_path):
    path = tmp_path / "garbage.pth"
    path.write_bytes(b"this is not a checkpoint at all" * 10)
    with pytest.raises(ValueError):
        load_state_dict(path)


def test_safetensors_bad_header(tmp_path):
    path = tmp_path / "bad.safetensors"
    path.write_bytes(struct.pack("<Q", 1000) + b"{}")
    with pytest.raises(ValueError, match="header length"):
        load_safetensors(path)
    header = b'{"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 8]}}'
    path.write_bytes(struct.pack("<Q", len(header)) + header + b"\0" * 8)
    with pytest.raises(ValueError, match="inconsistent byte range"):
        load_safetensors(path)


def test_file_without_tensors(tmp_path):
    path = tmp_path / "empty.pth"
    _zip_file(path, pickle.dumps(collections.OrderedDict(), protocol=2))
    with pytest.raises(ValueError, match="no tensors"):
        load_state_dict(path)


# ----------------------------------------------------------------------------- the bundled files


def _bundled(name):
    from ivadjax.models import bundled_weights_path

    try:
        return bundled_weights_path(name)
    except ValueError as e:
        pytest.skip(str(e))


@pytest.mark.parametrize("name,key,shape,count", [
    ("mobilenet_v2", "features.0.0.weight", (32, 3, 3, 3), 314),
    ("efficientnet_lite0", "_blocks.3._depthwise_conv.weight", (144, 1, 5, 5), 296),
])
def test_bundled_legacy_checkpoints_load(name, key, shape, count):
    state = load_state_dict(_bundled(name))
    assert len(state) == count
    assert state[key].shape == shape and state[key].dtype == np.float32
    assert all(np.isfinite(v).all() for v in state.values() if v.dtype.kind == "f")
    # Trained weights, not zeros: batch-norm variances are positive and varied.
    var = next(v for k, v in state.items() if k.endswith("running_var"))
    assert (var >= 0).all() and var.std() > 0


@pytest.mark.parametrize("payload", [
    # BUILD (setattr) on a whitelisted function: would change its defaults.
    b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\nN}X\x0c\x00\x00\x00__defaults__)s\x86b.",
    # BUILD (__dict__ update) on a storage type: would change its dtype for later files.
    b"\x80\x02ctorch\nFloatStorage\n}X\x05\x00\x00\x00dtypeX\x01\x00\x00\x00Osb.",
])
def test_build_cannot_modify_whitelisted_objects(tmp_path, payload):
    path = tmp_path / "build.pth"
    _zip_file(path, payload)
    with pytest.raises(ValueError):
        load_torch(path)
    # A later, honest file still loads with the right dtype and values.
    state = {"w": np.arange(4, dtype=np.float32)}
    save_torch_zip(tmp_path / "ok.pth", state)
    out = load_torch(tmp_path / "ok.pth")
    assert out["w"].dtype == np.float32
    np.testing.assert_array_equal(out["w"], state["w"])


def test_storage_larger_than_file_is_refused(tmp_path):
    arrays = {"w": np.arange(4, dtype=np.float32)}
    _legacy_state_file(tmp_path / "big.pth", arrays)
    raw = (tmp_path / "big.pth").read_bytes()
    # Patch the declared element count (BININT 4 after 'cpu') to 2**30.
    needle = tio._op_str("cpu") + tio._op_int(4)
    assert raw.count(needle) == 1
    (tmp_path / "big.pth").write_bytes(raw.replace(needle, tio._op_str("cpu") + tio._op_int(2**30)))
    with pytest.raises(ValueError, match="larger than the file"):
        load_torch(tmp_path / "big.pth")

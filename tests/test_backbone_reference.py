"""Backbones against their reference implementations (torchvision, timm), through fixtures.

``tools/make_backbone_fixtures.py`` built each reference model, filled it with weights
drawn by ``tests/_seeded_weights.py`` from a fixed seed, ran a seeded input and saved the
checkpoint key list, the shapes and the features to ``tests/fixtures/backbones/<name>.npz``
(see ``tools/README.md``). Here the same weights are drawn again, written to a
``.safetensors`` file with the ``safetensors`` package (not ivadjax's writer), loaded
with ``get_backbone(name, weights=path)`` and run on the same input.

Checked per backbone: (a) the checkpoint keys and shapes are exactly what ivadjax's
loader consumes, every tensor landing unchanged in its flax leaf; (b) the network's
stage maps / final-norm tokens and pooled features match the reference; (c) ``apply``'s
patch and global descriptors match descriptors computed from the reference features;
(d) ``preprocess`` normalises as the reference's inputs were normalised; (e) a 0.1 %
change of one weight the features depend on is detected, and the tensors listed as
unused by feature extraction (classifier heads, DINOv2's ``mask_token``) are unused.

Tolerance: ``max |ivadjax - reference| <= RTOL * max |reference|`` per compared
quantity, with ``RTOL = 2e-5``. The reference ran in float64; ivadjax runs in float32
with other summation orders (XLA's fused convolutions, im2col GEMMs, shifted
depthwise multiply-adds), so it may differ by float32 rounding accumulated over the
network's depth: torch's own float32 run is ~1e-6 of the scale away from float64
(``meta["torch_float32_rel_err"]``), ivadjax measured up to ~1e-6. Measuring against
the feature's scale rather than element-wise keeps near-zero elements (after ReLU)
from dominating; 2e-5 leaves a margin of about 10x and is 50x tighter than the
0.1 % perturbation the sensitivity test must detect.

The Wide ResNet-50-2 (about 270 MB of weights to draw, write and load, and the longest
compile) is marked ``slow``; run it with ``-m slow`` or ``-m ""``.
"""

from __future__ import annotations

import json
import pathlib
import re
from typing import Dict

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax.models import backbone_names, get_backbone

import _seeded_weights

safetensors_numpy = pytest.importorskip("safetensors.numpy")

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures" / "backbones"
MODELS = ("resnet18", "wide_resnet50_2", "mobilenet_v2", "efficientnet_lite0", "dinov2_vits14")
RTOL = 2e-5

# Checkpoint tensors the loader reads and drops (batch-norm step counters: buffers
# that do not enter inference). Any other key missing from the parameters fails.
DROPPED_BY_LOADER = re.compile(r"(^|\.)num_batches_tracked$")
# Loaded into the parameters but not used by feature extraction: classifier heads
# (``logits`` only) and DINOv2's mask token (training only).
UNUSED_BY_FEATURES = {
    "resnet18": ("fc.weight", "fc.bias"),
    "wide_resnet50_2": ("fc.weight", "fc.bias"),
    "mobilenet_v2": ("classifier.1.weight", "classifier.1.bias"),
    "efficientnet_lite0": ("_fc.weight", "_fc.bias"),
    "dinov2_vits14": ("mask_token",),
}
# A tensor late in the network that every compared feature (after it) depends on.
SENSITIVE_KEY = {
    "resnet18": "layer4.1.bn2.weight",
    "wide_resnet50_2": "layer4.2.bn3.weight",
    "mobilenet_v2": "features.17.conv.3.weight",
    "efficientnet_lite0": "_blocks.15._bn2.weight",
    "dinov2_vits14": "norm.weight",
}
SLOW = {"wide_resnet50_2"}  # ~270 MB of weights and the longest compile


def _params(name):
    marks = [pytest.mark.slow] if name in SLOW else []
    return pytest.param(name, marks=marks, id=name)


# ----------------------------------------------------------------------------- helpers


def _flatten(tree, prefix=()) -> Dict[str, np.ndarray]:
    """``{"a.b.weight": leaf}`` of a nested dict (ivadjax's leaves are named by torch key)."""
    if hasattr(tree, "items"):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, prefix + (str(k),)))
        return out
    return {".".join(prefix): tree}


def _torch_to_nhwc_layout(key: str, value: np.ndarray) -> np.ndarray:
    """Torch layout -> flax layout: conv OIHW -> HWIO, linear ``[out, in]`` -> ``[in, out]``."""
    if key.endswith("weight") and value.ndim == 4:
        return value.transpose(2, 3, 1, 0)
    if key.endswith("weight") and value.ndim == 2:
        return value.T
    return value


def _l2n(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _token_global(tokens: np.ndarray) -> np.ndarray:
    """ivadjax's documented DINOv2 global descriptor from tokens ``[B, P, C]``:
    ``normalize([mean, max, token farthest from the mean])``."""
    mean = tokens.mean(axis=1)
    far = tokens[np.arange(len(tokens)), np.argmax(((tokens - mean[:, None]) ** 2).sum(-1), axis=1)]
    return _l2n(np.concatenate([mean, tokens.max(axis=1), far], axis=-1))


def _err(got, want) -> tuple[float, float]:
    """``(max abs error, max abs error / max |want|)``."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if got.shape != want.shape:
        raise AssertionError(f"shape {got.shape} != reference {want.shape}")
    err = float(np.abs(got - want).max())
    return err, err / max(float(np.abs(want).max()), 1e-30)


class Loaded:
    """One backbone loaded from its fixture, with a jitted forward."""

    def __init__(self, name: str, tmp_dir: pathlib.Path):
        path = FIXTURES / f"{name}.npz"
        if not path.is_file():
            pytest.fail(f"missing fixture {path.name}; see tools/README.md to regenerate it")
        with np.load(path, allow_pickle=False) as z:
            self.fx = {k: z[k] for k in z.files}
        self.name = name
        self.meta = json.loads(str(self.fx["meta"]))
        keys = [str(k) for k in self.fx["keys"]]
        dims = iter(self.fx["shape_dims"].tolist())
        self.shapes = {k: tuple(next(dims) for _ in range(r))
                       for k, r in zip(keys, self.fx["shape_rank"].tolist())}
        self.state = _seeded_weights.seeded_state_dict(self.shapes, self.meta["weight_seed"])
        weights = tmp_dir / f"{name}.safetensors"
        safetensors_numpy.save_file(self.state, str(weights))
        self.bb = get_backbone(name, weights=str(weights), input_size=self.meta["input_size"])
        weights.unlink()  # hundreds of MB for the Wide ResNet
        self.images = _seeded_weights.seeded_images(self.meta["input_seed"], self.meta["batch"],
                                                    self.meta["input_size"])
        x = (self.images / 255.0 - np.asarray(self.meta["mean"])) / np.asarray(self.meta["std"])
        self.x = jnp.asarray(x, jnp.float32)  # NHWC, as the reference's NCHW input transposed
        module = self.bb.spec.make_module(**dict(self.bb.module_kwargs))
        bb_apply = self.bb.apply

        def forward(params, x):
            return module.apply({"params": params["net"]}, x), bb_apply(params, x)

        self.forward = jax.jit(forward)
        self.out, (self.patches, self.global_features) = self.forward(self.bb.params, self.x)

    def network_errors(self, out) -> Dict[str, tuple[float, float]]:
        """Errors of the network outputs ``out`` against every stored reference feature."""
        fx, errs = self.fx, {}
        if self.meta["kind"] == "vit":
            errs["tokens"] = _err(out["tokens"], fx["tokens"])
            errs["cls"] = _err(out["cls"], fx["cls"])
            return errs
        if len(out["stages"]) != len(self.meta["stage_modules"]):
            raise AssertionError(f"{len(out['stages'])} stages, reference has "
                                 f"{self.meta['stage_modules']}")
        for i, stage in enumerate(out["stages"]):
            s = np.asarray(stage)
            errs[f"stage{i}"] = _err(s.reshape(-1)[fx[f"stage{i}_idx"]], fx[f"stage{i}_val"])
            errs[f"stage{i}_chmean"] = _err(s.mean(axis=(1, 2)), fx[f"stage{i}_chmean"])
            if f"stage{i}_full" in fx:
                errs[f"stage{i}_full"] = _err(s, fx[f"stage{i}_full"])
        errs["pooled"] = _err(out["pooled"], fx["pooled"])
        return errs


@pytest.fixture(scope="module", params=[_params(n) for n in MODELS])
def loaded(request, tmp_path_factory) -> Loaded:
    """One backbone per parameter; pytest runs every test of a backbone before the next
    is loaded, so each loads and compiles once and only one is in memory at a time."""
    return Loaded(request.param, tmp_path_factory.mktemp(request.param))


# ----------------------------------------------------------------------------- tests


def test_seeded_weights_depend_on_name_shape_and_seed_only():
    shapes = {"a.conv.weight": (8, 4, 3, 3), "a.bn.running_var": (8,), "a.bn.weight": (8,),
              "a.bn.num_batches_tracked": (), "blocks.0.ls1.gamma": (8,), "pos_embed": (1, 5, 8)}
    one = _seeded_weights.seeded_state_dict(shapes, 3)
    rev = _seeded_weights.seeded_state_dict(dict(reversed(list(shapes.items()))), 3)
    part = _seeded_weights.seeded_state_dict({"a.bn.weight": (8,)}, 3)
    for k in shapes:
        np.testing.assert_array_equal(one[k], rev[k])
    np.testing.assert_array_equal(part["a.bn.weight"], one["a.bn.weight"])
    assert not np.array_equal(_seeded_weights.seeded_state_dict(shapes, 4)["a.conv.weight"],
                              one["a.conv.weight"])
    assert one["a.bn.num_batches_tracked"].dtype == np.int64
    assert one["a.bn.num_batches_tracked"].shape == ()
    assert 0.5 <= one["a.bn.running_var"].min() and one["a.bn.running_var"].max() <= 1.5
    assert 0.1 <= one["blocks.0.ls1.gamma"].min() and one["blocks.0.ls1.gamma"].max() <= 0.3
    big = _seeded_weights.seeded_tensor("w.weight", (256, 64, 3, 3), 0)
    assert abs(big.std() * np.sqrt(64 * 9) - 1.0) < 0.02  # N(0, 1 / fan_in)
    with pytest.raises(ValueError, match="name 'head.kernel'"):
        _seeded_weights.seeded_state_dict({"head.kernel": (2, 2)}, 0)
    with pytest.raises(ValueError, match="seed"):
        _seeded_weights.seeded_state_dict(shapes, -1)


def test_every_backbone_has_a_fixture():
    assert set(MODELS) == set(backbone_names())
    for name in MODELS:
        path = FIXTURES / f"{name}.npz"
        assert path.is_file(), f"{path.name}: run tools/make_backbone_fixtures.py"
    total = sum(p.stat().st_size for p in FIXTURES.rglob("*") if p.is_file())
    assert total < 2 * 2**20, f"fixtures take {total} bytes; keep them under 2 MB"


def test_loader_consumes_exactly_the_checkpoint_keys(loaded):
    m, name = loaded, loaded.name
    params = {k: np.asarray(v) for k, v in _flatten(m.bb.params["net"]).items()}
    dropped = sorted(set(m.shapes) - set(params))
    unexpected_drops = [k for k in dropped if not DROPPED_BY_LOADER.search(k)]
    assert not unexpected_drops, f"checkpoint keys the loader does not use: {unexpected_drops}"
    assert not sorted(set(params) - set(m.shapes)), "parameters without a checkpoint key"
    for k in UNUSED_BY_FEATURES[name]:
        assert k in params, f"{k} listed as unused but not in the checkpoint"
    for k, v in params.items():
        want = _torch_to_nhwc_layout(k, m.state[k])
        assert v.shape == want.shape, f"{k}: flax shape {v.shape}, torch {m.state[k].shape}"
        np.testing.assert_array_equal(v, want, err_msg=k)


def test_network_features_match_the_reference(loaded):
    m, name = loaded, loaded.name
    errs = m.network_errors(m.out)
    print(f"\n{name} network: " + ", ".join(f"{k} {a:.2e}/{r:.2e}" for k, (a, r) in errs.items()))
    bad = {k: e for k, e in errs.items() if not e[1] <= RTOL}
    assert not bad, f"{name}: (max abs, max abs / scale) above {RTOL}: {bad}"


def test_apply_descriptors_match_the_reference(loaded):
    m, name = loaded, loaded.name
    fx = m.fx
    b = m.meta["batch"]
    if m.meta["kind"] == "vit":
        tokens = fx["tokens"].astype(np.float64)
        want_patches = _l2n(tokens)
        want_global = _token_global(tokens.reshape(b, -1, tokens.shape[-1]))
        errs = {"patches": _err(m.patches, want_patches)}
    else:
        # Global: the L2-normalised pooled features. Patches: the block of the stage at
        # the patch-grid resolution is that stage projected by its fixed matrix,
        # normalised and divided by sqrt(#stages) (no resize involved).
        g = m.meta["grid_stage"]
        full = fx[f"stage{g}_full"].astype(np.float64)
        proj = np.asarray(m.bb.params["projection"][g], np.float64)
        n_stages = len(m.bb.params["projection"])
        assert m.patches.shape[1:3] == full.shape[1:3] == m.bb.grid
        d = proj.shape[1]
        want_block = _l2n(full @ proj) / np.sqrt(n_stages)
        want_global = _l2n(fx["pooled"].astype(np.float64))
        errs = {"patches_grid_stage": _err(m.patches[..., g * d:(g + 1) * d], want_block)}
    errs["global"] = _err(m.global_features, want_global)
    print(f"\n{name} apply: " + ", ".join(f"{k} {a:.2e}/{r:.2e}" for k, (a, r) in errs.items()))
    bad = {k: e for k, e in errs.items() if not e[1] <= RTOL}
    assert not bad, f"{name}: (max abs, max abs / scale) above {RTOL}: {bad}"


def test_preprocess_normalises_as_the_reference(loaded):
    m = loaded
    np.testing.assert_allclose(m.bb.spec.mean, m.meta["mean"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(m.bb.spec.std, m.meta["std"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(m.bb.preprocess(m.images)), np.asarray(m.x),
                               rtol=1e-6, atol=1e-6)


def test_comparison_detects_a_small_weight_change(loaded):
    m, name = loaded, loaded.name
    # 0.1 % more on one late weight: the last compared feature moves by about that much.
    params = {**m.bb.params,
              "net": _replace(m.bb.params["net"], SENSITIVE_KEY[name], lambda v: v * 1.001)}
    out, _ = m.forward(params, m.x)
    errs = m.network_errors(out)
    last = "tokens" if m.meta["kind"] == "vit" else "pooled"
    assert errs[last][1] > 10 * RTOL, f"a 0.1 % change of {SENSITIVE_KEY[name]} went unseen: {errs[last]}"
    # Tensors declared unused by feature extraction are indeed unused.
    params = m.bb.params
    for k in UNUSED_BY_FEATURES[name]:
        params = {**params, "net": _replace(params["net"], k, lambda v: v + 1.0)}
    out, (patches, global_features) = m.forward(params, m.x)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(m.out)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(patches, m.patches)
    np.testing.assert_array_equal(global_features, m.global_features)


def _replace(tree, key, fn):
    """Copy of nested dict ``tree`` with the leaf at dotted ``key`` replaced by ``fn(leaf)``."""
    flat = _flatten(tree)
    if key not in flat:
        raise KeyError(key)

    def walk(node, prefix):
        if hasattr(node, "items"):
            return {k: walk(v, prefix + (str(k),)) for k, v in node.items()}
        path = ".".join(prefix)
        return fn(node) if path == key else node

    return walk(tree, ())

"""Backbones: registry smoke test, real ImageNet weights on real photos, weight mapping."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from ivadjax.models import (
    BACKBONES,
    backbone_names,
    bundled_weights_path,
    get_backbone,
)
from _torch_writers import save_safetensors, save_torch_zip
from ivadjax.models._dinov2 import bicubic_matrix
from ivadjax.models._features import make_projections, multi_stage_patches, token_global
from ivadjax.models._layers import conv2d, flatten_names, flax_to_torch
from ivadjax.models._weights import random_params

NAMES = ("mobilenet_v2", "efficientnet_lite0", "resnet18", "wide_resnet50_2", "dinov2_vits14")
# Small inputs keep the suite fast on a CPU; the full 224 size is exercised by the
# ImageNet checks and, for the heavy Wide ResNet, only in the slow test.
SMOKE_SIZE = {"wide_resnet50_2": 64, "resnet18": 128, "dinov2_vits14": 112}


def _images(b=2, h=90, w=120, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (b, h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def random_backbones():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = get_backbone(name, input_size=SMOKE_SIZE.get(name))
        return cache[name]

    return get


def test_registry_has_the_five_backbones():
    assert set(NAMES) <= set(backbone_names())
    assert tuple(BACKBONES) == backbone_names()


@pytest.mark.parametrize("name", NAMES)
def test_smoke_random_init(random_backbones, name):
    bb = random_backbones(name)
    images = _images()
    patches, global_features = bb.extract(images)
    h, w = bb.grid
    assert patches.shape == (2, h, w, bb.patch_dim)
    assert global_features.shape == (2, bb.global_dim)
    assert patches.dtype == jnp.float32 and global_features.dtype == jnp.float32
    assert bool(jnp.isfinite(patches).all()) and bool(jnp.isfinite(global_features).all())
    np.testing.assert_allclose(np.linalg.norm(patches, axis=-1), 1.0, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(global_features, axis=-1), 1.0, atol=1e-4)
    # Different images give different descriptors (the network is not degenerate).
    assert float(jnp.abs(global_features[0] - global_features[1]).max()) > 1e-4


def test_apply_is_the_pure_function_under_extract():
    bb = get_backbone("mobilenet_v2", input_size=64)
    images = _images(b=1)
    x = bb.preprocess(images)
    assert x.shape == (1, 64, 64, 3) and x.dtype == jnp.float32
    patches, g = jax.jit(bb.apply)(bb.params, x)
    p2, g2 = bb.extract(images)
    np.testing.assert_allclose(patches, p2, atol=1e-5)
    np.testing.assert_allclose(g, g2, atol=1e-5)
    # Parameters are an explicit argument: other parameters, other features.
    other = get_backbone("mobilenet_v2", input_size=64, key=jax.random.PRNGKey(7))
    assert float(jnp.abs(jax.jit(bb.apply)(other.params, x)[1] - g).max()) > 1e-4


def test_seed_feature_layout_at_224(random_backbones):
    # Seed 001 §3.1: 224x224 input, 4 stages x 128 channels on a 14x14 grid, 1280-d global.
    bb = get_backbone("mobilenet_v2")
    assert bb.input_size == 224 and bb.grid == (14, 14)
    assert bb.patch_dim == 512 and bb.global_dim == 1280
    dino = BACKBONES["dinov2_vits14"]
    assert dino.patch_dim == 384 and dino.global_dim == 3 * 384


def test_extract_traces_once_per_shape(random_backbones):
    from ivadjax.models._backbone import _extract_fn

    bb = random_backbones("mobilenet_v2")
    fn = _extract_fn(bb.name, bb.input_size, bb.module_kwargs)
    if not hasattr(fn, "_cache_size"):
        pytest.skip("this jax version does not expose the jit cache size")
    bb.extract(_images())
    before = fn._cache_size()
    # extract() ran through this very cached function (a jit rebuilt per call would
    # leave it uncalled, at size 0).
    assert before >= 1
    assert _extract_fn(bb.name, bb.input_size, bb.module_kwargs) is fn
    for seed in range(3):
        bb.extract(_images(seed=seed))
    # A second Backbone of the same architecture reuses the compiled function.
    other = get_backbone("mobilenet_v2", input_size=bb.input_size, key=jax.random.PRNGKey(1))
    other.extract(_images())
    assert fn._cache_size() == before


# ----------------------------------------------------------------------------- bad input


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="name must be one of .*mobilenet_v2.*dinov2_vits14"):
        get_backbone("vgg16")


@pytest.mark.parametrize("images,match", [
    (np.zeros((90, 120, 3), np.uint8), r"must have shape \[B, H, W, 3\], got shape \(90, 120, 3\)"),
    (np.zeros((1, 90, 120, 4), np.uint8), r"must have 3 \(RGB\) channels last"),
    (np.zeros((1, 90, 120, 3), np.float32), "must be uint8, got dtype float32"),
    (np.zeros((0, 90, 120, 3), np.uint8), "must be non-empty"),
])
def test_bad_images(random_backbones, images, match):
    bb = random_backbones("mobilenet_v2")
    with pytest.raises(ValueError, match="images_uint8 " + match):
        bb.extract(images)


def test_bad_weights_arguments(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        get_backbone("resnet18", weights=str(tmp_path / "missing.pth"))
    with pytest.raises(ValueError, match="not available for 'resnet18'.*mobilenet_v2"):
        get_backbone("resnet18", weights="imagenet")
    with pytest.raises(ValueError, match="weights must be None"):
        get_backbone("resnet18", weights=3)
    with pytest.raises(ValueError, match="input_size must be a positive multiple of 32"):
        get_backbone("resnet18", input_size=100)
    with pytest.raises(ValueError, match="no classifier head"):
        get_backbone("dinov2_vits14", input_size=28).logits(_images())


# ----------------------------------------------------------------------------- real weights


def _photos():
    data = pytest.importorskip("skimage.data")
    return {"chelsea": data.chelsea(), "coffee": data.coffee()}


CATS = {281, 282, 285}  # tabby, tiger cat, Egyptian cat
ESPRESSO = 967


@pytest.mark.parametrize("name", ["mobilenet_v2", "efficientnet_lite0"])
def test_imagenet_top1_on_real_photos(name):
    photos = _photos()
    try:
        bundled_weights_path(name)
    except ValueError as e:
        pytest.skip(str(e))
    bb = get_backbone(name, weights="imagenet")
    cat = photos["chelsea"]  # 300 x 451
    # One batch, one compile: the coffee photo (400 x 600) brought to the cat's size
    # first; extract() resizes both to 224 x 224 anyway.
    coffee = np.asarray(jax.image.resize(photos["coffee"].astype(np.float32), cat.shape, "bilinear"))
    coffee = np.clip(np.round(coffee), 0, 255).astype(np.uint8)
    logits = np.asarray(bb.logits(np.stack([cat, coffee])))
    top1 = dict(zip(("chelsea", "coffee"), np.argmax(logits, axis=1).tolist()))
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    assert (p.max(axis=1) > 0.5).all(), top1  # confident, not a lucky argmax
    assert top1["chelsea"] in CATS, top1
    assert top1["coffee"] == ESPRESSO, top1
    # Features of the real network: the cat is closer to itself flipped than to the coffee.
    _, g = bb.extract(np.stack([cat, cat[:, ::-1].copy(), coffee]))
    assert float(g[0] @ g[1]) > float(g[0] @ g[2]) + 0.05


# ----------------------------------------------------------------------------- weight files


def _torch_state(bb, seed=1):
    """A torch-layout state dict (OIHW convs, [out, in] linears) of random values."""
    net = random_params(bb.params["net"], jax.random.PRNGKey(seed))
    state = {k: flax_to_torch(k, np.asarray(v)) for k, v in flatten_names(net).items()}
    for k in list(state):
        if k.endswith("running_var"):
            state[k] = state[k] + np.random.default_rng(0).uniform(0, 1, state[k].shape).astype(np.float32)
            state[k[: -len("running_var")] + "num_batches_tracked"] = np.array(10, np.int64)
    return net, state


@pytest.mark.parametrize("name,fmt", [("resnet18", "zip"), ("dinov2_vits14", "safetensors"),
                                      ("mobilenet_v2", "zip")])
def test_torch_layout_file_loads_by_name(tmp_path, random_backbones, name, fmt):
    bb = random_backbones(name)
    _, state = _torch_state(bb)
    path = tmp_path / ("w.pth" if fmt == "zip" else "w.safetensors")
    (save_torch_zip if fmt == "zip" else save_safetensors)(path, state)
    loaded = get_backbone(name, weights=str(path), input_size=bb.input_size)
    flat = flatten_names(loaded.params["net"])
    assert set(flat) | {k for k in state if k.endswith("num_batches_tracked")} == set(state)
    # Layout conversions, checked on known tensors.
    first_conv = next(k for k in state if state[k].ndim == 4)
    np.testing.assert_array_equal(flat[first_conv], state[first_conv].transpose(2, 3, 1, 0))
    linear = next(k for k in state if state[k].ndim == 2 and k.endswith("weight"))
    np.testing.assert_array_equal(flat[linear], state[linear].T)
    patches, g = loaded.extract(_images())
    assert bool(jnp.isfinite(patches).all()) and bool(jnp.isfinite(g).all())
    # The loaded weights are used: the features differ from the random-init ones.
    assert float(jnp.abs(g - bb.extract(_images())[1]).max()) > 1e-3


def test_weight_errors_name_the_problem(tmp_path, random_backbones):
    bb = random_backbones("resnet18")
    _, state = _torch_state(bb)
    path = tmp_path / "w.safetensors"

    bad = dict(state)
    bad["layer1.0.conv1.weight"] = bad["layer1.0.conv1.weight"][:, :32]
    save_safetensors(path, bad)
    with pytest.raises(ValueError, match=r"wrong shape.*layer1\.0\.conv1\.weight: file \(64, 32, 3, 3\), "
                                         r"expected torch shape \(64, 64, 3, 3\)"):
        get_backbone("resnet18", weights=str(path), input_size=bb.input_size)

    missing = {k: v for k, v in state.items() if k != "fc.bias"}
    save_safetensors(path, missing)
    with pytest.raises(ValueError, match=r"1 missing \(e\.g\. \['fc\.bias'\]\)"):
        get_backbone("resnet18", weights=str(path), input_size=bb.input_size)

    extra = dict(state, **{"layer5.0.conv1.weight": np.zeros((1, 1, 1, 1), np.float32)})
    save_safetensors(path, extra)
    with pytest.raises(ValueError, match=r"1 unknown \(e\.g\. \['layer5\.0\.conv1\.weight'\]\)"):
        get_backbone("resnet18", weights=str(path), input_size=bb.input_size)

    # A file for another architecture.
    save_safetensors(path, state)
    with pytest.raises(ValueError, match="do not match backbone 'wide_resnet50_2'"):
        get_backbone("wide_resnet50_2", weights=str(path), input_size=64)

    # DataParallel's "module." prefix is accepted.
    save_safetensors(path, {"module." + k: v for k, v in state.items()})
    get_backbone("resnet18", weights=str(path), input_size=bb.input_size)


def test_dinov2_position_grid_follows_the_file(tmp_path):
    # A checkpoint trained at 224 (16x16 grid) instead of the released 518 (37x37).
    bb = get_backbone("dinov2_vits14", input_size=224)
    _, state = _torch_state(bb)
    state["pos_embed"] = np.random.default_rng(0).standard_normal((1, 257, 384)).astype(np.float32)
    path = tmp_path / "dino224.safetensors"
    save_safetensors(path, state)
    loaded = get_backbone("dinov2_vits14", weights=str(path))
    assert dict(loaded.module_kwargs)["pos_grid"] == 16
    np.testing.assert_array_equal(loaded.params["net"]["pos_embed"], state["pos_embed"])
    state["pos_embed"] = state["pos_embed"][:, :200]
    save_safetensors(path, state)
    with pytest.raises(ValueError, match="not 1 \\+ n\\*n positions"):
        get_backbone("dinov2_vits14", weights=str(path))


# ----------------------------------------------------------------------------- kernels vs float64 references


def _conv_reference(x, w, stride, pads, groups):
    """torch semantics in float64: NCHW cross-correlation, OIHW weights."""
    x = np.pad(x, ((0, 0), (0, 0), pads[0], pads[1]))
    b, c, h, wd = x.shape
    o, ig, k, _ = w.shape
    ho, wo = (h - k) // stride + 1, (wd - k) // stride + 1
    y = np.zeros((b, o, ho, wo))
    og = o // groups
    for g in range(groups):
        xs = x[:, g * ig:(g + 1) * ig]
        for i in range(k):
            for j in range(k):
                patch = xs[:, :, i:i + stride * ho:stride, j:j + stride * wo:stride]
                y[:, g * og:(g + 1) * og] += np.einsum("bchw,oc->bohw", patch, w[g * og:(g + 1) * og, :, i, j])
    return y


@pytest.mark.parametrize("cin,cout,k,stride,pad,groups,hw", [
    (8, 8, 3, 1, 1, 8, 9),      # depthwise
    (8, 8, 5, 2, 2, 8, 11),     # depthwise 5x5 stride 2
    (6, 10, 3, 1, 1, 1, 7),     # im2col path (small map)
    (4, 6, 3, 2, 1, 1, 40),     # XLA convolution path (large map)
    (3, 5, 7, 2, 3, 1, 30),     # ResNet stem
    (6, 4, 1, 1, 0, 1, 5),      # pointwise
    (3, 4, 14, 14, 0, 1, 28),   # ViT patch embedding
    (6, 6, 3, 2, "SAME", 6, 10),  # TensorFlow SAME padding (EfficientNet)
])
def test_conv2d_matches_torch_semantics(cin, cout, k, stride, pad, groups, hw):
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, cin, hw, hw))
    w = rng.standard_normal((cout, cin // groups, k, k))
    if pad == "SAME":
        out = -(-hw // stride)
        total = max((out - 1) * stride + k - hw, 0)
        pads = ((total // 2, total - total // 2),) * 2
    else:
        pads = ((pad, pad),) * 2
    ref = _conv_reference(x, w, stride, pads, groups)
    with jax.default_matmul_precision("highest"):  # no TF32 on GPUs for this comparison
        got = conv2d(jnp.asarray(x.transpose(0, 2, 3, 1), jnp.float32),
                     jnp.asarray(w.transpose(2, 3, 1, 0), jnp.float32), stride, pad, groups)
    np.testing.assert_allclose(np.asarray(got).transpose(0, 3, 1, 2), ref, rtol=1e-4, atol=1e-4)


# torch.nn.functional.interpolate(impulses, scale_factor=(3.1 / 5, 1), mode="bicubic")
# in float64, printed by torch 2.13: the matrix DINOv2 applies to a 5-long position grid.
_TORCH_BICUBIC_5_TO_3 = np.array([
    [0.7141166795340879, 0.3347330150045317, -0.048849694538619204, 0.0, 0.0],
    [-0.0044843660837159405, 0.06958372495048837, 0.986022414487597, -0.05112177335436874, 0.0],
    [0.0, 0.0, -0.08733656976939308, 0.5510630307811079, 0.5362735389882852],
])


def test_bicubic_matrix_matches_torch():
    np.testing.assert_allclose(bicubic_matrix(5, 3), _TORCH_BICUBIC_5_TO_3, atol=1e-12)
    np.testing.assert_allclose(bicubic_matrix(37, 16).sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(bicubic_matrix(9, 9, offset=0.0), np.eye(9), atol=1e-12)


def test_projections_are_fixed_and_orthonormal():
    a = make_projections((24, 320), 128, seed=0)
    b = make_projections((24, 320), 128, seed=0)
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p, q)
    np.testing.assert_allclose(a[0] @ a[0].T, np.eye(24), atol=1e-5)      # rows orthonormal
    np.testing.assert_allclose(a[1].T @ a[1], np.eye(128), atol=1e-5)     # columns orthonormal
    assert not np.allclose(make_projections((24,), 128, seed=1)[0], a[0])


def test_multi_stage_patches_and_token_global():
    with jax.default_matmul_precision("highest"):  # exact float32 products on GPUs too
        _check_multi_stage_patches_and_token_global()


def _check_multi_stage_patches_and_token_global():
    rng = np.random.default_rng(0)
    stages = [jnp.asarray(rng.standard_normal((2, s, s, c)), jnp.float32) for s, c in ((8, 5), (4, 7))]
    proj = [jnp.asarray(p) for p in make_projections((5, 7), 16)]
    out = multi_stage_patches(stages, proj, (4, 4))
    assert out.shape == (2, 4, 4, 32)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-5)
    # The second stage is already on the grid: its half is the normalised projection / sqrt(2).
    f = np.asarray(stages[1]) @ np.asarray(proj[1])
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    np.testing.assert_allclose(out[..., 16:], f / np.sqrt(2), atol=1e-5)

    tokens = rng.standard_normal((2, 10, 6))
    tokens[1, 3] += 50.0  # patch 3 of image 1 deviates most
    g = np.asarray(token_global(jnp.asarray(tokens, jnp.float32)))
    mean, mx = tokens.mean(1), tokens.max(1)
    far = tokens[np.arange(2), np.argmax(((tokens - mean[:, None]) ** 2).sum(-1), axis=1)]
    ref = np.concatenate([mean, mx, far], -1)
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    np.testing.assert_allclose(g, ref, atol=1e-5)
    np.testing.assert_allclose(g[1, 12:], (tokens[1, 3] / np.linalg.norm(np.concatenate([mean[1], mx[1], tokens[1, 3]]))), atol=1e-5)


@pytest.mark.slow
def test_wide_resnet50_2_full_size():
    bb = get_backbone("wide_resnet50_2")
    patches, g = bb.extract(_images(b=1, h=224, w=224))
    assert patches.shape == (1, 14, 14, 512) and g.shape == (1, 2048)
    assert bool(jnp.isfinite(patches).all()) and bool(jnp.isfinite(g).all())


# ----------------------------------------------------------------------------- stage classifier


def test_stage_classifier_shapes_grad_and_errors():
    import optax

    from ivadjax.moe import STAGES, stage_classifier_apply, stage_classifier_init, stage_preprocess

    model = stage_classifier_init(jax.random.PRNGKey(0), num_skills=4, widths=(8, 16, 16))
    frames = stage_preprocess(_images(b=6, h=48, w=80), size=32)
    assert frames.shape == (6, 32, 32, 3) and float(frames.max()) <= 1.0
    skill = np.array([0, 1, 2, 3, 0, 1], np.int32)
    apply = jax.jit(stage_classifier_apply)
    logits = apply(model, frames, skill)
    assert logits.shape == (6, len(STAGES)) and bool(jnp.isfinite(logits).all())
    # The skill conditions the output: same frame, different skill, different logits.
    per_skill = apply(model, jnp.broadcast_to(frames[:1], frames.shape), skill)
    assert float(jnp.abs(per_skill[0] - per_skill[1]).max()) > 1e-6

    # A few optax steps on a fixed batch reduce the loss (gradients flow end to end).
    labels = jnp.array([0, 1, 2, 0, 1, 2])
    opt = optax.adam(1e-2)

    def loss(params):
        lg = stage_classifier_apply(model.replace(params=params), frames, skill)
        return optax.softmax_cross_entropy_with_integer_labels(lg, labels).mean()

    @jax.jit
    def step(params, opt_state):
        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = opt.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state, value

    params, opt_state = model.params, opt.init(model.params)
    first = None
    for _ in range(25):
        params, opt_state, value = step(params, opt_state)
        first = value if first is None else first
    assert float(value) < 0.5 * float(first)

    with pytest.raises(ValueError, match="frames must have shape"):
        stage_classifier_apply(model, frames[0], skill)
    with pytest.raises(ValueError, match=r"skill must have shape \[B\] = \[6\]"):
        stage_classifier_apply(model, frames, skill[:3])
    with pytest.raises(ValueError, match=r"skill indices must be in \[0, 4\)"):
        stage_classifier_apply(model, frames, skill + 1)
    with pytest.raises(ValueError, match="frames_uint8 must be uint8"):
        stage_preprocess(np.zeros((2, 8, 8, 3), np.float32))


# ----------------------------------------------------------------------------- argument checks


@pytest.mark.parametrize("argname,kwargs", [
    ("name", dict(name=3)),
    ("input_size", dict(name="resnet18", input_size=True)),
    ("input_size", dict(name="resnet18", input_size=64.0)),
    ("key", dict(name="resnet18", input_size=64, key=3)),
    ("projection_seed", dict(name="resnet18", input_size=64, projection_seed=-1)),
    ("projection_seed", dict(name="resnet18", input_size=64, projection_seed=1.5)),
    ("weights", dict(name="resnet18", weights=3)),
])
def test_get_backbone_bad_arguments_name_the_argument(argname, kwargs):
    name = kwargs.pop("name")
    with pytest.raises(ValueError, match=rf"^{argname}(?!\w)"):
        get_backbone(name, **kwargs)


def test_get_backbone_accepts_numpy_integers(random_backbones):
    bb = random_backbones("mobilenet_v2")
    other = get_backbone("mobilenet_v2", input_size=np.int64(bb.input_size),
                         projection_seed=np.int32(0))
    assert type(other.input_size) is int and other.input_size == bb.input_size
    for a, b in zip(other.params["projection"], bb.params["projection"]):
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- batch-norm folding


def _with_batch_norm_statistics(bb, seed=0):
    """``bb`` with random running statistics and affine batch-norm parameters (random
    initialisation leaves them at the identity, where folding would change nothing)."""
    rng = np.random.default_rng(seed)
    flat = flatten_names(bb.params["net"])
    new = {}
    for k, v in flat.items():
        if k.endswith("running_var"):
            v = rng.uniform(0.5, 1.5, v.shape)
        elif k.endswith(("running_mean", "bias")) or (k.endswith("weight") and np.ndim(v) == 1):
            v = (1.0 if k.endswith("weight") else 0.0) + rng.normal(0, 0.2, v.shape)
        new[k] = jnp.asarray(v, jnp.float32)
    from ivadjax.models._layers import unflatten_names

    return bb.replace(params={**bb.params, "net": unflatten_names(new, bb.params["net"])})


@pytest.mark.parametrize("name, pairs", [("mobilenet_v2", 52),
                                         pytest.param("resnet18", 20, marks=pytest.mark.slow)])
def test_folded_batch_norm_equals_the_network_as_loaded(name, pairs):
    from ivadjax.models._backbone import _bn_pairs

    size = 32  # the smallest input: the compile dominates this test
    bb = _with_batch_norm_statistics(get_backbone(name, input_size=size))
    assert len(_bn_pairs(name, size, bb.module_kwargs)) == pairs  # every conv + bn of the network
    folded = bb.inference_params
    assert bb.inference_params is folded  # computed once per backbone
    names = flatten_names(folded["net"])
    assert not any(k.endswith("running_var") for k in names)
    assert len(names) == len(flatten_names(bb.params["net"])) - 3 * pairs  # 4 bn leaves -> 1 conv bias
    images = _images(h=40, w=48)
    x = bb.preprocess(images)
    apply = jax.jit(bb.apply)
    p_ref, g_ref = apply(bb.params, x)
    p, g = apply(folded, x)  # the folded tree through the same function: BN is the identity there
    assert float(jnp.abs(p - p_ref).max()) < 1e-5 and float(jnp.abs(g - g_ref).max()) < 1e-5
    # The statistics matter: the same network without them gives other descriptors.
    p_plain, _ = apply(get_backbone(name, input_size=size).params, x)
    assert float(jnp.abs(p_plain - p_ref).max()) > 1e-3
    # A backbone with other parameters folds its own.
    other = bb.replace(params=get_backbone(name, input_size=size, key=jax.random.PRNGKey(3)).params)
    assert other.inference_params is not folded
    if name == "mobilenet_v2":  # extract and logits run on the folded parameters
        pe, ge = bb.extract(images)
        np.testing.assert_allclose(pe, p_ref, atol=1e-5)
        np.testing.assert_allclose(ge, g_ref, atol=1e-5)
        np.testing.assert_allclose(bb.logits(images), jax.jit(bb.apply_logits)(bb.params, x),
                                   rtol=1e-4, atol=1e-4)


def test_extract_can_be_jitted_by_the_caller():
    # The folded parameters are first computed inside the caller's trace here; they
    # must be concrete values, not that trace's, or the second shape's retrace fails
    # with a leaked tracer.
    bb = _with_batch_norm_statistics(get_backbone("mobilenet_v2", input_size=32))
    assert "_inference_params" not in bb.__dict__
    ext = jax.jit(bb.extract)
    images = _images(h=40, w=48)
    p1, g1 = ext(images[:1])
    p2, g2 = ext(images)  # another batch size: a retrace that reads the cache
    assert not isinstance(jax.tree_util.tree_leaves(bb.inference_params)[0], jax.core.Tracer)
    x = bb.preprocess(images)
    p_ref, g_ref = jax.jit(bb.apply)(bb.params, x)
    np.testing.assert_allclose(p2, p_ref, atol=1e-5)
    np.testing.assert_allclose(g2, g_ref, atol=1e-5)
    np.testing.assert_allclose(p1, p_ref[:1], atol=1e-5)


def test_folded_network_matches_the_torch_reference():
    # The reference fixtures (torchvision outputs for seeded weights, with non-trivial
    # batch-norm statistics) against the folded parameters, at the reference tolerance.
    import pathlib
    import tempfile

    pytest.importorskip("safetensors.numpy")
    from test_backbone_reference import RTOL, Loaded

    with tempfile.TemporaryDirectory() as tmp:
        m = Loaded("mobilenet_v2", pathlib.Path(tmp))
    out, (patches, global_features) = m.forward(m.bb.inference_params, m.x)
    errs = m.network_errors(out)
    bad = {k: e for k, e in errs.items() if not e[1] <= RTOL}
    assert not bad, bad
    np.testing.assert_allclose(patches, m.patches, atol=1e-5)
    np.testing.assert_allclose(global_features, m.global_features, atol=1e-5)


@pytest.mark.slow
def test_bfloat16_is_opt_in_and_close():
    bb = get_backbone("mobilenet_v2", input_size=32)
    assert bb.compute_dtype == "float32"
    half = get_backbone("mobilenet_v2", input_size=32, compute_dtype="bfloat16")
    images = _images(h=40, w=48)
    p, g = bb.extract(images)
    ph, gh = half.extract(images)
    assert ph.dtype == jnp.float32 and gh.dtype == jnp.float32
    assert jax.tree_util.tree_leaves(half.inference_params["net"])[0].dtype == jnp.bfloat16
    # bfloat16 keeps about 3 digits: close, but not equal.
    cos = float(jnp.min(jnp.sum(g * gh, axis=-1)))
    assert cos > 0.98 and float(jnp.abs(g - gh).max()) > 1e-6
    with pytest.raises(ValueError, match="compute_dtype"):
        get_backbone("mobilenet_v2", input_size=32, compute_dtype="float16")

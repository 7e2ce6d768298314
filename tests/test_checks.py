"""The shared argument checks (ivadjax/_checks.py): each bad value raises a ValueError
naming the argument; good values (numpy scalars included) pass through."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax import _checks as C
from ivadjax._types import Episodes


def _episodes(b=2, t=5, f=3, frames=False):
    kw = {}
    if frames:
        kw = dict(frames=np.zeros((b, 2, 4, 4, 3), np.uint8), frame_index=np.array([0, 3]))
    return Episodes(features=np.zeros((b, t, f), np.float32), phase=np.zeros((b, t)),
                    skill=np.zeros((b, t), np.int32), label=np.zeros((b, t), bool),
                    anomaly=np.zeros((b,), np.int32),
                    feature_names=tuple(f"f{i}" for i in range(f)), **kw)


def test_is_concrete_sees_tracers_under_jit_vmap_and_grad():
    seen = []

    def f(x):
        seen.append(C.is_concrete(x))
        return jnp.sum(x)

    x = jnp.ones(3)
    assert C.is_concrete(x, np.ones(2), 1.0)
    jax.jit(f)(x)
    jax.vmap(f)(jnp.ones((2, 3)))
    jax.grad(f)(x)
    assert seen == [False, False, False]


def test_check_finite_names_the_argument_and_the_first_bad_index():
    x = jnp.array([[1.0, 2.0], [np.nan, 3.0]])
    with pytest.raises(ValueError, match=r"weights must be finite.*index \(1, 0\)"):
        C.check_finite("weights", x)
    C.check_finite("weights", jnp.ones(3))
    C.check_finite("labels", jnp.arange(3))  # integer arrays are always finite
    # Under tracing the value check is skipped rather than failing.
    jax.jit(lambda v: C.check_finite("v", v) or v)(x)


@pytest.mark.parametrize("value", [3, np.int64(3), np.int32(3), np.uint8(3)])
def test_integers_accept_python_and_numpy_ints(value):
    assert C.check_int("k", value, minimum=1, maximum=3) == 3
    assert type(C.check_positive_int("k", value)) is int


@pytest.mark.parametrize("value, match", [
    (True, "k must be an integer"), (2.0, "k must be an integer"), ("2", "k must be an integer"),
    (0, "k must be >= 1"), (np.int64(9), "k must be <= 4"),
])
def test_check_int_rejects(value, match):
    with pytest.raises(ValueError, match=match):
        C.check_int("k", value, minimum=1, maximum=4)


def test_check_range_bounds_and_openness():
    assert C.check_range("rate", np.float32(0.25), low=0, high=1) == 0.25
    assert C.check_range("rate", 1, low=0, high=1) == 1.0
    for bad, match in [(0.0, r"rate must be in \(0, 1\)"), (1.0, r"rate must be in \(0, 1\)"),
                       (float("nan"), "rate must be finite"), ("x", "rate must be a number"),
                       (True, "rate must be a number"), (None, "rate must be a number")]:
        with pytest.raises(ValueError, match=match):
            C.check_range("rate", bad, low=0, high=1, low_open=True, high_open=True)
    with pytest.raises(ValueError, match=r"alpha must be in \[0, inf\]"):
        C.check_range("alpha", -1.0, low=0)


def test_check_key_accepts_both_key_kinds_and_rejects_others():
    C.check_key("key", jax.random.key(0))
    C.check_key("key", jax.random.PRNGKey(0))
    for bad, match in [(0, "key must be a jax PRNG key"), (None, "key must be a jax PRNG key"),
                       (jnp.zeros(3, jnp.uint32), "dtype uint32 and shape \\(3,\\)"),
                       (jnp.zeros(2), "key must be a jax PRNG key"),
                       (jax.random.split(jax.random.key(0), 2), "single PRNG key")]:
        with pytest.raises(ValueError, match=match):
            C.check_key("key", bad)


def test_check_array_rank_dtype_and_non_arrays():
    x = np.zeros((3, 4), np.float32)
    assert C.check_array("queries", x, rank=2, dims="[Q, C]", floating=True) is x
    with pytest.raises(ValueError, match=r"queries must have a 2-D array \[Q, C\], got shape \(4,\)"):
        C.check_array("queries", np.zeros(4), rank=2, dims="[Q, C]")
    with pytest.raises(ValueError, match="queries must be floating point"):
        C.check_array("queries", np.zeros((2, 2), np.int32), floating=True)
    with pytest.raises(ValueError, match="queries must be an array, got list"):
        C.check_array("queries", [[1.0]])
    with pytest.raises(ValueError, match="queries must be finite"):
        C.check_array("queries", np.array([[np.inf]]), finite=True)


def test_check_episodes():
    ep = _episodes()
    assert C.check_episodes(ep, features=("f0", "f2")) is ep
    with pytest.raises(ValueError, match="demos must be ivadjax Episodes, got dict"):
        C.check_episodes({}, name="demos")
    with pytest.raises(ValueError, match=r"episodes lacks feature\(s\) \['force'\]"):
        C.check_episodes(ep, features=("force",))
    with pytest.raises(ValueError, match="episodes has no camera frames"):
        C.check_episodes(ep, frames=True)
    C.check_episodes(_episodes(frames=True), frames=True)
    with pytest.raises(ValueError, match=r"episodes lacks field\(s\) \['onset'\]"):
        C.check_episodes(ep, fields=("onset",))
    bad = ep.replace(label=np.zeros((2, 4), bool))
    with pytest.raises(ValueError, match=r"episodes.label must have shape \[B, T\]"):
        C.check_episodes(bad)
    bad = ep.replace(feature_names=("a",))
    with pytest.raises(ValueError, match="1 names for 3 feature columns"):
        C.check_episodes(bad)
    bad = _episodes(frames=True).replace(frame_index=np.array([0]))
    with pytest.raises(ValueError, match=r"frame_index must have shape \[Tf\]"):
        C.check_episodes(bad, frames=True)


def test_value_checks_run_eagerly_on_arrays_a_callers_jit_closes_over():
    # A concrete jax array closed over by the caller's jit passes is_concrete, yet a
    # jax op on it would be staged into that trace: the checks must reduce it eagerly
    # (or on the host), and still refuse a bad value.
    bad = jnp.array([1.0, jnp.nan])
    good = bad[:1]  # sliced here: inside the lambda it would be a tracer, never checked
    with pytest.raises(ValueError, match="x must be finite"):
        jax.jit(lambda s: C.check_finite("x", bad) or s)(1.0)
    assert float(jax.jit(lambda s: (C.check_finite("x", good), s * good[0])[1])(2.0)) == 2.0
    assert C.all_finite(good, jnp.arange(3)) and not C.all_finite(good, bad)
    ints = jnp.array([3, -1, 2])
    lo, hi = jax.jit(lambda s: (C.value_range(ints), s)[0])(0)
    assert (int(lo), int(hi)) == (-1, 3)


def test_numpy_arrays_a_callers_jit_closes_over_are_still_checked():
    # jnp.asarray of a closed-over numpy array would be staged into the caller's trace:
    # the conversion runs eagerly, so the value checks after it still see the values
    from ivadjax import gmm

    with pytest.raises(ValueError, match="x must be finite"):
        jax.jit(lambda: C.as_float_array("x", np.array([1.0, np.nan])))()
    negative = np.array([[1.0, -1.0]], np.float32)  # variances, [K, D]
    with pytest.raises(ValueError, match="positive definite"):
        jax.jit(lambda: gmm.make_gmm([1.0], [[0.0, 0.0]], negative,
                                     covariance_type="diag").means)()
    # traced inputs still pass through (checked by nobody, as before)
    got = jax.jit(lambda v: gmm.make_gmm([1.0], [[0.0, 0.0]], v, covariance_type="diag")
                  .covariances)(np.array([[1.0, 2.0]], np.float32))
    np.testing.assert_allclose(got, [np.diag([1.0, 2.0])])


def test_public_functions_under_a_callers_jit_equal_the_eager_calls():
    from ivadjax import gmm, knn, moe
    from ivadjax.moe._gate import Gate, _init_params
    from ivadjax.moe._gate_net import CausalGateNet

    rng = np.random.default_rng(0)
    key = jax.random.PRNGKey(0)
    x = jnp.asarray(rng.normal(size=(40, 2)), jnp.float32)
    g = gmm.fit_gmm(x, 2, key=key)
    np.testing.assert_allclose(jax.jit(lambda m: gmm.log_prob(m, x))(g), gmm.log_prob(g, x),
                               rtol=1e-5)
    made = jax.jit(lambda mu: gmm.make_gmm(g.weights, mu, g.covariances).means)(g.means)
    np.testing.assert_allclose(made, g.means)
    patches = jnp.asarray(rng.normal(size=(4, 9, 6)), jnp.float32)
    glob = jnp.asarray(rng.normal(size=(4, 5)), jnp.float32)
    bank = knn.build_bank(patches, glob)
    got = jax.jit(lambda b: knn.score(b, patches[:2], glob[:2], k=2, top_images=2)[1])(bank)
    np.testing.assert_allclose(got, knn.score(bank, patches[:2], glob[:2], k=2, top_images=2)[1],
                               rtol=1e-5, atol=1e-6)
    # integer skill arrays checked on the host, not in the trace
    net = CausalGateNet(num_experts=2, hidden=8, kernel=3, layers=2)
    gate = Gate(params=_init_params(key, net, 2, 1, 2, 2, 1.0), expert_names=("a", "b"),
                num_skills=2, hidden=8, kernel=3, layers=2)
    eps = jnp.asarray(rng.uniform(0, 2, (2, 6, 2)), jnp.float32)
    phase = jnp.asarray(rng.uniform(size=(2, 6)), jnp.float32)
    skill = jnp.asarray(rng.integers(0, 2, (2, 6)), jnp.int32)
    np.testing.assert_allclose(jax.jit(lambda q: moe.gate_predict(q, eps, phase, skill).prob)(gate),
                               moe.gate_predict(gate, eps, phase, skill).prob, rtol=1e-5)
    too_high = skill + 1  # concrete, closed over: still checked
    with pytest.raises(ValueError, match=r"skill values must be in \[0, 2\)"):
        jax.jit(lambda q: moe.gate_predict(q, eps, phase, too_high).prob)(gate)
    stage = moe.stage_classifier_init(key, 2, image_size=16, widths=(4, 4), embed_dim=4, hidden=8)
    frames, sk = jnp.zeros((2, 16, 16, 3)), jnp.array([0, 1], jnp.int32)
    loss = lambda m: moe.stage_classifier_apply(m, frames, sk).sum()  # noqa: E731
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6),
                           jax.jit(jax.grad(loss))(stage), jax.grad(loss)(stage))
    # the skill-wise GMR expert over episodes given to (or closed over by) a jit
    t = 12
    ep = Episodes(features=jnp.asarray(rng.normal(size=(2, t, 3)), jnp.float32),
                  phase=jnp.zeros((2, t)), skill=jnp.asarray(np.tile(np.arange(t) >= 6, (2, 1)), jnp.int32),
                  label=jnp.zeros((2, t), bool), anomaly=jnp.zeros((2,), jnp.int32),
                  feature_names=("a", "b", "c"), skill_names=("s0", "s1"))
    sg = gmm.fit_skill_gmr(ep, inputs=["a", "b"], modalities={"f": ["c"]}, num_components=2, key=key)
    ref = gmm.skill_gmr_detect(sg, ep).eps
    np.testing.assert_allclose(jax.jit(lambda e: gmm.skill_gmr_detect(sg, e).eps)(ep), ref, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(lambda m: gmm.skill_gmr_detect(m, ep).eps)(sg), ref, rtol=1e-5)

"""ivadjax.gmm against scipy, scikit-learn and gmr (float64 references)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from ivadjax import gmm as G


def random_spd(rng, k, d, diag=False):
    if diag:
        return np.stack([np.diag(rng.uniform(0.3, 2.0, d)) for _ in range(k)])
    a = rng.normal(size=(k, d, d))
    return a @ np.swapaxes(a, 1, 2) / d + 0.3 * np.eye(d)


def random_params(seed, k, d, diag=False):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.2, 1.0, k)
    return w / w.sum(), rng.normal(size=(k, d)) * 2.0, random_spd(rng, k, d, diag)


def scipy_log_prob(w, mu, cov, x):
    comp = np.stack([multivariate_normal(mu[i], cov[i]).logpdf(x) for i in range(len(w))], -1)
    comp = comp.reshape(len(x), len(w))
    return comp + np.log(w)


def separated_data(seed, n_per, d, k, spread=8.0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, d)) * spread
    x = np.concatenate([c + rng.normal(size=(n_per, d)) * rng.uniform(0.5, 1.5, d)
                        for c in centres])
    return x.astype(np.float32)


SHAPES = [(1, 1), (1, 3), (3, 2), (5, 4)]


@pytest.mark.parametrize("k,d", SHAPES)
@pytest.mark.parametrize("cov_type", ["full", "diag"])
def test_log_prob_and_responsibilities_match_scipy(k, d, cov_type):
    w, mu, cov = random_params(k * 10 + d, k, d, diag=cov_type == "diag")
    x = np.random.default_rng(1).normal(size=(64, d)) * 3
    g = G.make_gmm(w, mu, cov, covariance_type=cov_type)
    ref = scipy_log_prob(w, mu, cov, x)
    np.testing.assert_allclose(G.log_prob(g, x), logsumexp(ref, axis=1), rtol=1e-5, atol=1e-4)
    post = np.exp(ref - logsumexp(ref, axis=1, keepdims=True))
    np.testing.assert_allclose(G.responsibilities(g, x), post, atol=1e-5)


def test_log_prob_far_from_origin_is_precise():
    # Data and means far from the origin: the shifted GEMM form must not cancel.
    w, mu, cov = random_params(3, 3, 4)
    mu = mu + 1e3
    x = mu[0] + np.random.default_rng(2).normal(size=(32, 4))
    # The reference sees the same float32 values as the code, so only the arithmetic
    # differs: the centred form is within ~1e-6, an uncentred one off by ~5e-4.
    w, mu, cov, x = (np.asarray(a, np.float32).astype(np.float64) for a in (w, mu, cov, x))
    g = G.make_gmm(w, mu, cov)
    ref = logsumexp(scipy_log_prob(w, mu, cov, x), axis=1)
    np.testing.assert_allclose(G.log_prob(g, x), ref, rtol=0, atol=2e-5)


@pytest.mark.parametrize("cov_type", ["full", "diag"])
def test_bic_equals_sklearn(cov_type):
    from sklearn.mixture import GaussianMixture
    from sklearn.mixture._gaussian_mixture import _compute_precision_cholesky

    k, d = 3, 4
    w, mu, cov = random_params(7, k, d, diag=cov_type == "diag")
    x = np.random.default_rng(3).normal(size=(200, d)) * 2
    sk = GaussianMixture(k, covariance_type=cov_type)
    sk.weights_, sk.means_ = w, mu
    sk.covariances_ = cov if cov_type == "full" else np.diagonal(cov, axis1=1, axis2=2)
    sk.precisions_cholesky_ = _compute_precision_cholesky(sk.covariances_, cov_type)
    g = G.make_gmm(w, mu, cov, covariance_type=cov_type)
    np.testing.assert_allclose(float(G.bic(g, x)), sk.bic(x), rtol=1e-5)


@pytest.mark.parametrize("cov_type", ["full", "diag"])
@pytest.mark.parametrize("k,d", [(3, 2), (4, 9)])
def test_em_reaches_sklearn_log_likelihood(k, d, cov_type):
    from sklearn.mixture import GaussianMixture

    x = separated_data(k + d, 400, d, k)
    sk = GaussianMixture(k, covariance_type=cov_type, tol=1e-6, max_iter=500, n_init=3,
                         random_state=0).fit(x.astype(np.float64))
    g = G.fit_gmm(x, k, key=jax.random.key(0), covariance_type=cov_type, tol=1e-6,
                  max_iter=500)
    assert bool(g.converged)
    assert abs(float(g.log_likelihood) - sk.score(x)) < 2e-3
    # The reported likelihood is that of the returned parameters.
    np.testing.assert_allclose(float(g.log_likelihood), float(jnp.mean(G.log_prob(g, x))),
                               rtol=1e-5)
    order = np.argsort(g.means[:, 0])
    np.testing.assert_allclose(np.asarray(g.means)[order],
                               sk.means_[np.argsort(sk.means_[:, 0])], atol=2e-2)


def test_tight_far_cluster_uses_exact_covariance():
    # A cluster with std 1e-3 at distance 1e2: the moment form would cancel.
    rng = np.random.default_rng(5)
    a = rng.normal(size=(300, 3)) * 1e-3 + 100.0
    b = rng.normal(size=(300, 3))
    x = np.concatenate([a, b]).astype(np.float32)
    g = G.fit_gmm(x, 2, key=jax.random.key(1), tol=1e-7, max_iter=200)
    tight = int(np.argmax(np.asarray(g.means)[:, 0]))
    np.testing.assert_allclose(np.diag(np.asarray(g.covariances)[tight]),
                               np.var(a.astype(np.float64), axis=0) + 1e-6, rtol=5e-2)


@pytest.mark.parametrize("options", [dict(estep="planes"), dict(estep="gemm"),
                                     dict(estep="planes", block=4),
                                     dict(estep="planes", block=4, chunk=128)])
def test_em_kernel_forms_agree(options):
    # The E-step forms (rows on CPUs, planes on GPUs, GEMM for large D), the
    # blocked convergence check (GPUs) and a layout of several short chunks (as on
    # GPUs: here 4 chunks of 128, the last padded with zero weights) give the fit
    # of the default form (one chunk).
    x = separated_data(6, 150, 3, 3)
    w = np.ones(len(x), np.float32)
    args = (x, w, jax.random.key(2), np.float32(1e-4), np.float32(1e-6))
    kw = dict(k=3, covariance_type="full", max_iter=60, init="kmeans++")
    ref = G._em._fit(*args, **kw, estep="rows")
    got = G._em._fit(*args, **kw, **options)
    assert int(got.n_iter) == int(ref.n_iter) and bool(got.converged)
    np.testing.assert_allclose(got.means, ref.means, atol=1e-4)
    np.testing.assert_allclose(got.covariances, ref.covariances, atol=1e-4)
    np.testing.assert_allclose(float(got.log_likelihood), float(ref.log_likelihood), atol=1e-5)


def test_chunk_length_per_platform(monkeypatch):
    # The layout rule (the fits of each layout agree: test_em_kernel_forms_agree):
    # 32,768 samples per chunk on a CPU; on an accelerator too while the data fill at
    # most 4 such chunks, else 8,192.
    em = G._em
    sizes = (1, 100_000, 4 * 32_768, 4 * 32_768 + 1, 1_000_000)
    shape = lambda n: jax.ShapeDtypeStruct((n, 9), jnp.float32)  # noqa: E731
    monkeypatch.setattr(em, "_platform", lambda x: "cpu")  # whatever runs the tests
    assert [em._chunk_length(shape(n)) for n in sizes] == [32_768] * 5
    monkeypatch.setattr(em, "_platform", lambda x: "gpu")
    assert [em._chunk_length(shape(n)) for n in sizes] == [32_768, 32_768, 32_768, 8_192, 8_192]


def test_vmap_reruns_exactly_only_where_needed():
    # One member has a tight, far cluster (the moment form cancels, the fit reruns
    # with exact covariances); the other does not. Both match their single fits.
    rng = np.random.default_rng(5)
    tight = np.concatenate([rng.normal(size=(200, 3)) * 1e-3 + 100.0, rng.normal(size=(200, 3))])
    xs = np.stack([tight, separated_data(7, 200, 3, 2)]).astype(np.float32)
    keys = jax.random.split(jax.random.key(1), 2)
    batched = jax.vmap(lambda x, key: G.fit_gmm(x, 2, key=key, tol=1e-7, max_iter=100))(xs, keys)
    for i in range(2):
        single = G.fit_gmm(xs[i], 2, key=keys[i], tol=1e-7, max_iter=100)
        np.testing.assert_allclose(batched.covariances[i], single.covariances, rtol=1e-3,
                                   atol=1e-9)
        np.testing.assert_allclose(batched.means[i], single.means, atol=1e-4)
    small = np.asarray(batched.covariances[0])[np.argmax(np.asarray(batched.means[0])[:, 0])]
    np.testing.assert_allclose(np.diag(small), np.var(tight[:200], axis=0) + 1e-6, rtol=5e-2)


def test_tol_zero_runs_exactly_max_iter():
    x = separated_data(0, 100, 2, 2)
    g = G.fit_gmm(x, 2, key=jax.random.key(0), tol=0.0, max_iter=7)
    assert int(g.n_iter) == 7 and not bool(g.converged)
    g = G.fit_gmm(x, 2, key=jax.random.key(0), tol=1e-3, max_iter=200)
    assert bool(g.converged) and int(g.n_iter) < 200


def test_same_key_same_fit_and_single_compile():
    x = separated_data(1, 50, 3, 2)
    g1 = G.fit_gmm(x, 2, key=jax.random.key(4), max_iter=20)
    before = G._em._fit._cache_size()
    g2 = G.fit_gmm(x + 0.0, 2, key=jax.random.key(4), max_iter=20)
    assert G._em._fit._cache_size() == before  # no retrace for new values
    np.testing.assert_array_equal(g1.means, g2.means)


def test_zero_weights_mask_samples_out():
    x = separated_data(2, 200, 2, 2)
    noise = np.random.default_rng(0).normal(size=(150, 2)).astype(np.float32) * 50
    padded = np.concatenate([x, noise])
    w = np.concatenate([np.ones(len(x)), np.zeros(len(noise))])
    g_sub = G.fit_gmm(x, 2, key=jax.random.key(0), tol=1e-7)
    g_pad = G.fit_gmm(padded, 2, key=jax.random.key(0), tol=1e-7, weights=w)
    np.testing.assert_allclose(float(g_pad.log_likelihood), float(g_sub.log_likelihood),
                               atol=1e-4)
    order = lambda g: np.asarray(g.means)[np.argsort(np.asarray(g.means)[:, 0])]
    np.testing.assert_allclose(order(g_pad), order(g_sub), atol=1e-3)


def test_integer_weights_act_as_repetitions():
    x = separated_data(3, 100, 2, 2)
    g_rep = G.fit_gmm(np.concatenate([x, x[:50]]), 2, key=jax.random.key(0), tol=1e-7)
    w = np.ones(len(x)); w[:50] = 2.0
    g_w = G.fit_gmm(x, 2, key=jax.random.key(0), tol=1e-7, weights=w)
    np.testing.assert_allclose(float(g_w.log_likelihood), float(g_rep.log_likelihood),
                               atol=1e-4)


def test_vmap_fits_many_mixtures_with_masks():
    rng = np.random.default_rng(0)
    counts = [300, 180, 240]
    xs = np.zeros((3, 300, 2), np.float32)
    ws = np.zeros((3, 300), np.float32)
    for i, c in enumerate(counts):
        xs[i, :c] = separated_data(10 + i, c // 2, 2, 2)
        xs[i, c:] = rng.normal(size=(300 - c, 2)) * 100  # padding, masked out
        ws[i, :c] = 1.0
    keys = jax.random.split(jax.random.key(0), 3)
    fit = jax.vmap(lambda x, w, key: G.fit_gmm(x, 2, key=key, weights=w, tol=1e-5))
    batched = fit(xs, ws, keys)
    assert batched.means.shape == (3, 2, 2)
    for i in range(3):
        single = G.fit_gmm(xs[i], 2, key=keys[i], weights=ws[i], tol=1e-5)
        np.testing.assert_allclose(batched.means[i], single.means, atol=1e-4)
        np.testing.assert_allclose(batched.log_likelihood[i], single.log_likelihood,
                                   atol=1e-5)
        assert int(batched.n_iter[i]) == int(single.n_iter)


def test_degenerate_identical_points_stay_finite():
    x = np.full((40, 3), 5.0, np.float32)
    g = G.fit_gmm(x, 3, key=jax.random.key(0))
    for leaf in (g.weights, g.means, g.covariances, g.precisions_cholesky, g.log_likelihood):
        assert np.isfinite(np.asarray(leaf)).all()
    assert np.isfinite(np.asarray(G.log_prob(g, x))).all()
    # Two distinct values in one dim, constant in the others.
    x2 = np.zeros((40, 2), np.float32); x2[20:, 0] = 1.0
    g2 = G.fit_gmm(x2, 2, key=jax.random.key(0))
    assert np.isfinite(np.asarray(G.log_prob(g2, x2))).all()


@pytest.mark.parametrize("bad,match", [
    (lambda x: x.at[3, 1].set(jnp.nan), "x must be finite"),
    (lambda x: x.at[0, 0].set(jnp.inf), "x must be finite"),
    (lambda x: x[:2], "fewer than num_components"),
    (lambda x: x[:, 0], "x must have 2 dimensions"),
])
def test_fit_gmm_rejects_bad_data(bad, match):
    x = jnp.asarray(separated_data(0, 10, 2, 2))
    with pytest.raises(ValueError, match=match):
        G.fit_gmm(bad(x), 3, key=jax.random.key(0))


@pytest.mark.parametrize("kwargs,match", [
    (dict(num_components=0), "num_components must be >= 1"),
    (dict(covariance_type="tied"), "covariance_type must be one of"),
    (dict(init="kmeans"), "init must be one of"),
    (dict(max_iter=0), "max_iter must be >= 1"),
    (dict(tol=-1.0), "tol must be"),
    (dict(reg_covar=float("nan")), "reg_covar must be"),
    (dict(weights=-np.ones(20)), "weights must be non-negative"),
    (dict(weights=np.ones(19)), "weights must have shape"),
    (dict(weights=np.r_[np.ones(1), np.zeros(19)]), "weights select 1 samples"),
    (dict(key=None), "key must be a PRNG key"),
])
def test_fit_gmm_rejects_bad_options(kwargs, match):
    x = separated_data(0, 10, 2, 2)
    args = dict(num_components=2, key=jax.random.key(0)) | kwargs
    with pytest.raises(ValueError, match=match):
        G.fit_gmm(x, **args)


def test_make_gmm_and_log_prob_reject_bad_input():
    w, mu, cov = random_params(0, 2, 3)
    g = G.make_gmm(w, mu, cov)
    with pytest.raises(ValueError, match="x must have 3 features"):
        G.log_prob(g, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="x must be finite"):
        G.log_prob(g, np.full((1, 3), np.nan))
    with pytest.raises(ValueError, match="positive definite"):
        G.make_gmm(w, mu, -cov)
    with pytest.raises(ValueError, match="weights must have shape"):
        G.make_gmm(w[:1], mu, cov)
    with pytest.raises(ValueError, match="covariances must have shape"):
        G.make_gmm(w, mu, cov[:, :2, :2])


# --- Gaussian Mixture Regression ------------------------------------------------------

@pytest.mark.parametrize("in_dims,out_dims", [([0], [1, 2]), ([0, 2], [1]), ([3, 1], [0, 2])])
def test_condition_matches_gmr(in_dims, out_dims):
    from gmr import GMM as RefGMM

    w, mu, cov = random_params(11, 3, 4)
    sub = list(in_dims) + list(out_dims)  # gmr conditions on all remaining dims
    ref = RefGMM(n_components=3, priors=w, means=mu[:, sub],
                 covariances=cov[:, sub][:, :, sub])
    ref_in = list(range(len(in_dims)))
    x_in = np.random.default_rng(0).normal(size=(6, len(in_dims))) * 1.5
    g = G.make_gmm(w, mu, cov)
    c = G.condition(g, x_in, in_dims, out_dims)
    for n in range(len(x_in)):
        rc = ref.condition(ref_in, x_in[n])
        np.testing.assert_allclose(c.weights[n], rc.priors, atol=1e-5)
        np.testing.assert_allclose(c.means[n], rc.means, atol=1e-4)
        np.testing.assert_allclose(c.covariances, rc.covariances, atol=1e-4)
        mvn = rc.to_mvn()
        np.testing.assert_allclose(c.mean[n], mvn.mean, atol=1e-4)
        np.testing.assert_allclose(c.covariance[n], mvn.covariance, atol=1e-4)
    np.testing.assert_allclose(c.mean, ref.predict(ref_in, x_in), atol=1e-4)


def test_condition_rejects_bad_dims():
    w, mu, cov = random_params(0, 2, 3)
    g = G.make_gmm(w, mu, cov)
    with pytest.raises(ValueError, match="overlap"):
        G.condition(g, np.zeros((2, 1)), [0], [0, 1])
    with pytest.raises(ValueError, match="out of range"):
        G.condition(g, np.zeros((2, 1)), [0], [5])
    with pytest.raises(ValueError, match="x_in must have 2 columns"):
        G.condition(g, np.zeros((2, 1)), [0, 1], [2])


# --- the GMR detector (seed 002 eqs. 3-5) --------------------------------------------

def sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


def test_detector_hand_computed_single_component():
    # One component, mean 0, identity covariance over [pose, fx, fy, dist]: GMR predicts
    # 0 with unit covariance, so D_M of a modality is the norm of its outputs.
    g = G.make_gmm([1.0], np.zeros((1, 4)), np.eye(4)[None])
    det = G.make_gmr_detector(g, num_inputs=1, modalities={"force": [0, 1], "distance": [2]},
                              d_max=[[2.0], [0.5]], alpha=3.0)
    x_in = np.zeros((4, 1))
    x_out = np.array([[1.0, 0.0, 0.1],    # force eps 0.5, dist eps 0.2 -> normal
                      [3.0, 4.0, 0.0],    # force eps 2.5 -> anomaly
                      [0.0, 0.0, 1.0],    # dist eps 2.0 -> anomaly
                      [1.2, 1.6, 0.75]])  # force eps 1.0 (not > 1), dist eps 1.5
    out = G.gmr_detect(det, x_in, x_out)
    eps_f = np.array([0.5, 2.5, 0.0, 1.0])
    eps_d = np.array([0.2, 0.0, 2.0, 1.5])
    conf_f, conf_d = sigmoid(3 * np.abs(eps_f - 1)), sigmoid(3 * np.abs(eps_d - 1))
    np.testing.assert_array_equal(out.pred, [False, True, True, True])
    np.testing.assert_allclose(out.eps, np.maximum(eps_f, eps_d), rtol=1e-5)
    # conf: max over anomalous modalities, else max over all.
    np.testing.assert_allclose(out.conf, [max(conf_f[0], conf_d[0]), conf_f[1], conf_d[2],
                                          conf_d[3]], rtol=1e-5)
    np.testing.assert_allclose(out.score, [1.0, 5.0, 1.0, 0.75], rtol=1e-5)
    per = G.gmr_detect_modalities(det, x_in, x_out)
    np.testing.assert_allclose(per["force"].eps, eps_f, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(per["distance"].conf, conf_d, rtol=1e-5)


def test_detector_threshold_follows_the_active_component():
    # Two components separated in the input; each has its own threshold.
    g = G.make_gmm([0.5, 0.5], [[-10.0, 0.0], [10.0, 0.0]], [np.eye(2), np.eye(2)])
    det = G.make_gmr_detector(g, num_inputs=1, modalities={"f": [0]}, d_max=[[1.0, 4.0]])
    out = G.gmr_detect(det, [[-10.0], [10.0]], [[2.0], [2.0]])
    np.testing.assert_allclose(out.eps, [2.0, 0.5], rtol=1e-5)
    np.testing.assert_array_equal(out.pred, [True, False])


def test_confidence_is_half_at_threshold_and_rises_both_ways():
    eps = jnp.array([0.0, 0.5, 1.0, 1.5, 3.0])
    c = np.asarray(G.gmr_confidence(eps, 2.0))
    assert c[2] == pytest.approx(0.5)
    assert c[0] > c[1] > c[2] < c[3] < c[4]
    np.testing.assert_allclose(c, sigmoid(2.0 * np.abs(np.asarray(eps) - 1)), rtol=1e-6)


def test_confidence_has_no_nan_from_a_zero_or_infinite_factor():
    # 0 * inf in alpha * |eps - 1| was NaN: an infinite slope at the threshold, or a
    # zero slope at an infinite score.
    c = np.asarray(G.gmr_confidence(jnp.array([1.0, 0.5, 2.0]), jnp.inf))
    np.testing.assert_array_equal(c, [0.5, 1.0, 1.0])
    c0 = np.asarray(G.gmr_confidence(jnp.array([jnp.inf, 0.0, 5.0]), 0.0))
    np.testing.assert_array_equal(c0, [0.5, 0.5, 0.5])
    grad = jax.grad(lambda a: G.gmr_confidence(jnp.array([1.0, jnp.inf]), a).sum())(0.0)
    assert np.isfinite(float(grad))
    # at a zero slope a finite score still pulls the slope: d sigmoid(a d) / da = d / 4
    g0 = jax.grad(lambda a: G.gmr_confidence(jnp.array([3.0]), a).sum())(0.0)
    assert float(g0) == pytest.approx(0.5)
    ga = jax.grad(lambda a: G.gmr_confidence(jnp.array([0.2, 1.0, 3.0]), a).sum())(1.5)
    d = np.array([0.8, 0.0, 2.0])
    np.testing.assert_allclose(float(ga), np.sum(d * sigmoid(1.5 * d) * (1 - sigmoid(1.5 * d))),
                               rtol=1e-5)


def _contact_demo(seed, n):
    """Force grows with pose in contact, plus a distance channel."""
    rng = np.random.default_rng(seed)
    pose = rng.uniform(0.0, 1.0, (n, 1))
    force = np.concatenate([np.where(pose > 0.5, 20 * (pose - 0.5), 0.0),
                            0.5 * pose], 1) + rng.normal(size=(n, 2)) * 0.1
    dist = 1.0 - pose + rng.normal(size=(n, 1)) * 0.02
    return pose.astype(np.float32), np.concatenate([force, dist], 1).astype(np.float32)


def test_fit_detector_thresholds_match_reference():
    from gmr import GMM as RefGMM

    x_in, x_out = _contact_demo(0, 600)
    mods = {"force": [0, 1], "distance": [2]}
    det = G.fit_gmr_detector(x_in, x_out, modalities=mods, num_components=3,
                             key=jax.random.key(0), alpha=2.0)
    # Independent float64 reference of D_M and the argmax component per training point.
    g = det.gmm
    ref = RefGMM(3, priors=np.asarray(g.weights, np.float64),
                 means=np.asarray(g.means, np.float64),
                 covariances=np.asarray(g.covariances, np.float64))
    d_max = np.zeros((2, 3))
    for n in range(len(x_in)):
        cond = ref.condition([0], x_in[n].astype(np.float64))
        mvn = cond.to_mvn()
        k = int(np.argmax(cond.priors))
        for m, dims in enumerate(mods.values()):
            r = x_out[n, dims] - mvn.mean[dims]
            cov = mvn.covariance[np.ix_(dims, dims)]
            d_max[m, k] = max(d_max[m, k], float(np.sqrt(r @ np.linalg.solve(cov, r))))
    np.testing.assert_allclose(det.d_max, d_max, rtol=2e-3)
    # By construction no training frame exceeds its component's maximum.
    out = G.gmr_detect(det, x_in, x_out)
    assert float(np.max(out.eps)) <= 1.0 + 1e-4
    assert not bool(np.any(np.asarray(out.eps) > 1.0 + 1e-4))


def test_detector_flags_force_anomalies_and_quantile_threshold():
    x_in, x_out = _contact_demo(1, 800)
    mods = {"force": [0, 1], "distance": [2]}
    det = G.fit_gmr_detector(x_in, x_out, modalities=mods, num_components=3,
                             key=jax.random.key(1), alpha=2.0)
    t_in, t_out = _contact_demo(2, 400)
    t_out = t_out.copy()
    t_out[:200, 0] += 3.0  # a push: force far from the expected value
    out = G.gmr_detect(det, t_in, t_out)
    pred = np.asarray(out.pred)
    assert pred[:200].mean() > 0.95 and pred[200:].mean() < 0.1
    robust = G.fit_gmr_detector(x_in, x_out, modalities=mods, num_components=3,
                                key=jax.random.key(1), threshold_quantile=0.9)
    frac = np.asarray(G.gmr_detect(robust, x_in, x_out).pred).mean()
    assert 0.05 < frac < 0.4  # about 10% per modality exceed the 90% quantile
    assert np.all(np.asarray(robust.d_max) <= np.asarray(det.d_max) + 1e-6)


def test_detector_vmaps_over_skills():
    parts = [_contact_demo(s, 300) for s in range(3)]
    x_in = np.stack([p[0] for p in parts]); x_out = np.stack([p[1] for p in parts])
    keys = jax.random.split(jax.random.key(0), 3)
    fit = jax.vmap(lambda a, b, key: G.fit_gmr_detector(
        a, b, modalities={"force": [0, 1], "distance": [2]}, num_components=2, key=key))
    dets = fit(x_in, x_out, keys)
    assert dets.d_max.shape == (3, 2, 2)
    single = G.fit_gmr_detector(x_in[1], x_out[1], modalities={"force": [0, 1], "distance": [2]},
                                num_components=2, key=keys[1])
    np.testing.assert_allclose(dets.d_max[1], single.d_max, rtol=1e-4)


@pytest.mark.parametrize("kwargs,match", [
    (dict(modalities={}), "modalities must be a non-empty mapping"),
    (dict(modalities={"f": [5]}), "out of range"),
    (dict(threshold_quantile=0.0), "threshold_quantile must be in"),
    (dict(alpha=-1.0), "alpha must be >= 0"),
])
def test_fit_detector_rejects_bad_options(kwargs, match):
    x_in, x_out = _contact_demo(0, 50)
    args = dict(modalities={"f": [0]}, num_components=2, key=jax.random.key(0)) | kwargs
    with pytest.raises(ValueError, match=match):
        G.fit_gmr_detector(x_in, x_out, **args)


def test_detect_rejects_bad_shapes_and_nan():
    x_in, x_out = _contact_demo(0, 50)
    det = G.fit_gmr_detector(x_in, x_out, modalities={"f": [0, 1]}, num_components=2,
                             key=jax.random.key(0))
    with pytest.raises(ValueError, match="x_out must have 3 columns"):
        G.gmr_detect(det, x_in, x_out[:, :2])
    with pytest.raises(ValueError, match="same number of rows"):
        G.gmr_detect(det, x_in[:3], x_out)
    bad = x_out.copy(); bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="x_out must be finite"):
        G.gmr_detect(det, x_in, bad)


def test_moment_matched_covariance_is_centred_and_matches_float64():
    # An output far from zero with a tiny spread: the raw second moment minus mu mu^T
    # cancels in float32 (it went negative at some frames, and the distances NaN).
    rng = np.random.default_rng(0)
    x_in = rng.normal(size=(400, 2)).astype(np.float32)
    x = np.c_[x_in, np.full((400, 1), 3.0, np.float32)]
    g = G.fit_gmm(x, 2, key=jax.random.key(0))
    c = G.condition(g, x_in, [0, 1], [2])
    w = np.asarray(c.weights, np.float64)
    w /= w.sum(1, keepdims=True)  # float32 weights sum to 1 +- 1e-7: times |mu|^2, too much
    m = np.asarray(c.means, np.float64)[..., 0]
    cc = np.asarray(c.covariances, np.float64)[:, 0, 0]
    ref = (w * (cc[None] + m * m)).sum(1) - (w * m).sum(1) ** 2  # float64: no cancellation
    got = np.asarray(c.covariance)[:, 0, 0]
    assert (got > 0).all()
    np.testing.assert_allclose(got, ref, rtol=1e-3)
    det = G.fit_gmr_detector(x_in, x[:, 2:], modalities={"f": [0]}, num_components=2,
                             key=jax.random.key(0))
    out = G.gmr_detect(det, x_in, x[:, 2:] + 0.01)
    assert np.isfinite(np.asarray(det.d_max)).all() and np.isfinite(np.asarray(out.eps)).all()
    assert bool(np.asarray(out.pred).all())  # 0.01 off a constant output is an anomaly


@pytest.mark.parametrize("reg_covar, scale", [(1e-6, 100.0), (0.0, None)])
def test_a_fit_left_with_nan_parameters_is_an_error(reg_covar, scale):
    rng = np.random.default_rng(0)
    if scale is None:  # a constant column without regularisation
        x = np.c_[rng.normal(size=200), np.full(200, 5.0)].astype(np.float32)
    else:  # the same quantity in two units: singular in float32 at this scale
        t = scale * rng.normal(size=400)
        x = np.c_[t, 2 * t].astype(np.float32)
    with pytest.raises(ValueError, match="NaN/inf parameters.*reg_covar"):
        G.fit_gmm(x, 1, key=jax.random.key(0), reg_covar=reg_covar)
    # under a transformation the check stays out of the way (no host sync in the trace)
    traced = jax.jit(lambda r: G.fit_gmm(x, 1, key=jax.random.key(0), reg_covar=r).means)(reg_covar)
    assert traced.shape == (1, 2)


def test_fit_detector_refuses_non_finite_thresholds(monkeypatch):
    """The last guard of ``fit_gmr_detector``: thresholds that came out NaN or inf (a
    regression covariance singular at some training frames) stop the fit with a
    ValueError naming the cure, instead of a detector that never alarms. The EM's own
    guard catches the singular inputs that are easy to build, so the thresholds are
    made non-finite here."""
    from ivadjax.gmm import _detector

    x_in, x_out = _contact_demo(1, 200)
    mods = {"force": [0, 1], "distance": [2]}
    for bad in (jnp.nan, jnp.inf):
        monkeypatch.setattr(_detector, "_thresholds",
                            lambda dist, comp, w, q, k, bad=bad: jnp.full((2, k), bad))
        with pytest.raises(ValueError, match="NaN/inf thresholds.*raise reg_covar"):
            G.fit_gmr_detector(x_in, x_out, modalities=mods, num_components=3,
                               key=jax.random.key(0))

"""The per-skill GMR expert over Episodes."""

import jax
import numpy as np
import pytest

from ivadjax import gmm as G
from ivadjax._types import Episodes


def make_episodes(seed, b=6, t=60, push=None):
    """Two skills; force follows pose differently in each; optional push offset."""
    rng = np.random.default_rng(seed)
    pose = np.tile(np.linspace(0, 1, t), (b, 1)) + rng.normal(size=(b, t)) * 0.01
    skill = np.tile((np.arange(t) >= t // 2).astype(np.int32), (b, 1))
    force = np.where(skill == 0, 2.0 * pose, 10.0 - 5.0 * pose) + rng.normal(size=(b, t)) * 0.05
    label = np.zeros((b, t), bool); anomaly = np.zeros(b, np.int32)
    if push is not None:
        force[:, push] += 1.5; label[:, push] = True; anomaly[:] = 1
    feats = np.stack([pose, force], -1).astype(np.float32)
    return Episodes(features=feats, phase=np.zeros((b, t), np.float32), skill=skill,
                    label=label, anomaly=anomaly, feature_names=("pose", "force"),
                    skill_names=("a", "b"), anomaly_names=("none", "push"), dt=0.1)


def test_skill_detectors_match_single_fits_and_detect():
    train = make_episodes(0, b=8)
    model = G.fit_skill_gmr(train, inputs=["pose"], modalities={"force": ["force"]},
                            num_components=2, key=jax.random.key(0))
    assert model.detectors.d_max.shape == (2, 1, 2)
    # Skill b fitted alone on its own frames gives the same thresholds.
    f = np.asarray(train.features).reshape(-1, 2); s = np.asarray(train.skill).ravel()
    keys = jax.random.split(jax.random.key(0), 2)
    single = G.fit_gmr_detector(f[s == 1][:, :1], f[s == 1][:, 1:], modalities={"force": [0]},
                                num_components=2, key=keys[1])
    # The mixtures agree to float32 rounding (the batched fit sums in another order)...
    gb, gs = model.detectors.gmm, single.gmm
    order = np.argsort(np.asarray(gs.means)[:, 0])
    border = np.argsort(np.asarray(gb.means)[1, :, 0])
    for name in ("weights", "means", "covariances"):
        np.testing.assert_allclose(np.asarray(getattr(gb, name))[1][border],
                                   np.asarray(getattr(gs, name))[order], rtol=1e-4, atol=1e-5)
    # ...and the thresholds to a few 1e-3: force is nearly a linear function of pose
    # here, so the conditional variance (Sigma_yy - Sigma_yx Sigma_xx^-1 Sigma_xy) is
    # 64-81x smaller than Sigma_yy and loses about two digits to cancellation, which
    # the largest training distance carries (1.35e-3 apart on one CPU). Skill a's
    # frames in place of skill b's give thresholds 5-14 % away.
    np.testing.assert_allclose(np.sort(np.asarray(model.detectors.d_max[1]).ravel()),
                               np.sort(np.asarray(single.d_max).ravel()), rtol=5e-3)
    test = make_episodes(1, push=slice(35, 45))
    out = G.skill_gmr_detect(model, test)
    assert out.pred.shape == (6, 60)
    pred = np.asarray(out.pred)
    assert pred[:, 36:44].mean() > 0.9 and pred[:, :30].mean() < 0.1
    # the normal frames of skill b after the push stay clean (skill a's detector on
    # them would flag nearly all)
    assert pred[:, 47:].mean() < 0.1


def test_detect_all_agrees_with_the_single_calls_and_references():
    """``skill_gmr_detect_all``: the three detect functions share their programs, so
    each must hand back the right part (fused output as ``skill_gmr_detect``'s,
    modalities as ``skill_gmr_detect_modalities``'); the fusion follows the paper's rule
    (numpy), and the component is the argmax of P(k | x_in) of the frame's skill (scipy,
    float64)."""
    from scipy.stats import multivariate_normal

    def with_second_force(ep, seed):
        f = np.asarray(ep.features)
        extra = 0.5 * f[..., 1:] + np.random.default_rng(seed).normal(size=f[..., 1:].shape) * 0.05
        return ep.replace(features=np.concatenate([f, extra], -1).astype(np.float32),
                           feature_names=("pose", "force", "force2"))

    train = with_second_force(make_episodes(0, b=8), 0)
    model = G.fit_skill_gmr(train, inputs=["pose"],
                            modalities={"f1": ["force"], "f2": ["force2"]},
                            num_components=3, key=jax.random.key(0))
    test = with_second_force(make_episodes(1, b=5, t=50, push=slice(30, 40)), 1)
    fused, per, comp = G.skill_gmr_detect_all(model, test)
    alone = G.skill_gmr_detect(model, test)
    modal = G.skill_gmr_detect_modalities(model, test)
    assert list(per) == ["f1", "f2"] == list(modal)
    for a, b in zip(fused, alone):
        assert a.shape == (5, 50)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for name in per:
        for a, b in zip(per[name], modal[name]):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the paper's fusion, by hand
    stack = lambda field: np.stack([np.asarray(getattr(per[n], field)) for n in per])  # noqa: E731
    pred, conf, eps = stack("pred"), stack("conf"), stack("eps")
    any_pred = pred.any(0)
    np.testing.assert_array_equal(np.asarray(fused.pred), any_pred)
    want_conf = np.where(any_pred, np.where(pred, conf, -np.inf).max(0), conf.max(0))
    np.testing.assert_array_equal(np.asarray(fused.conf), want_conf)
    top = eps.argmax(0)
    np.testing.assert_array_equal(np.asarray(fused.eps), np.take_along_axis(eps, top[None], 0)[0])
    np.testing.assert_array_equal(np.asarray(fused.score),
                                  np.take_along_axis(stack("score"), top[None], 0)[0])
    # the active component: argmax_k pi_k N(x_in; mu_k^in, Sigma_k^in) of the frame's skill
    g = model.detectors.gmm
    x = np.asarray(test.features, np.float64)[..., 0].ravel()
    skill = np.asarray(test.skill).ravel()
    want = np.empty(x.shape, np.int64)
    margin = np.empty(x.shape)  # log-probability of the best component over the second
    for s_ in (0, 1):
        w = np.asarray(g.weights[s_], np.float64); mu = np.asarray(g.means[s_], np.float64)
        cov = np.asarray(g.covariances[s_], np.float64)
        logp = np.stack([np.log(w[k]) + multivariate_normal(mu[k, :1], cov[k, :1, :1]).logpdf(
            x[:, None]) for k in range(w.size)], -1)
        top2 = np.sort(logp, -1)[:, -2:]
        want[skill == s_] = logp.argmax(-1)[skill == s_]
        margin[skill == s_] = (top2[:, 1] - top2[:, 0])[skill == s_]
    got = np.asarray(comp).ravel()
    assert comp.shape == (5, 50) and comp.dtype == np.int32
    # only a frame whose two best components tie to float32 rounding may differ
    assert np.all((got == want) | (margin < 1e-4))


def test_skill_gmr_errors():
    train = make_episodes(0)
    with pytest.raises(ValueError, match="feature 'speed' is not one of"):
        G.fit_skill_gmr(train, inputs=["speed"], modalities={"f": ["force"]},
                        num_components=2, key=jax.random.key(0))
    with pytest.raises(ValueError, match="both a GMR input and an output"):
        G.fit_skill_gmr(train, inputs=["pose"], modalities={"f": ["pose"]},
                        num_components=2, key=jax.random.key(0))
    bad = train.replace(features=np.asarray(train.features).copy())
    bad.features[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        G.fit_skill_gmr(bad, inputs=["pose"], modalities={"f": ["force"]},
                        num_components=2, key=jax.random.key(0))
    with pytest.raises(ValueError, match="fewer than num_components"):
        G.fit_skill_gmr(train, inputs=["pose"], modalities={"f": ["force"]},
                        num_components=500, key=jax.random.key(0))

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

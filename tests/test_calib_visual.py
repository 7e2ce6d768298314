"""The visual k-NN expert's conformal threshold: the order statistic, and the achieved
false-alarm rate on fresh normal image scores within its Clopper-Pearson interval and
the guarantee over calibration draws, per camera frame and per episode."""

import jax
import numpy as np
import pytest

from ivadjax import calib, knn

P_, C_, G_ = 16, 8, 6  # patches per image, channels, global dims


@pytest.fixture(scope="module")
def scorer():
    """Image scores of normal images from one distribution against a bank of others
    (the real two-stage search, jitted once per query shape)."""
    rng = np.random.default_rng(0)
    bank = knn.build_bank(rng.normal(size=(40, P_, C_)).astype(np.float32),
                          rng.normal(size=(40, G_)).astype(np.float32))
    score = jax.jit(lambda p, g: knn.score(bank, p, g, k=3, top_images=5, refine=2,
                                           grid=(4, 4))[1])

    def draw(b, tf):
        p = rng.normal(size=(b * tf, P_, C_)).astype(np.float32)
        g = rng.normal(size=(b * tf, G_)).astype(np.float32)
        return np.asarray(score(p, g)).reshape(b, tf)

    return draw


def test_threshold_is_the_conformal_order_statistic(scorer):
    s = scorer(40, 5)  # 200 frames
    thr, stats = calib.calibrate_visual_threshold(s, 0.1)
    assert thr == float(np.sort(s.reshape(-1))[int(np.ceil(201 * 0.9)) - 1])
    assert stats["calibration_scores"] == 200 and stats["level"] == "frame"
    thr_e, stats_e = calib.calibrate_visual_threshold(s, 0.1, level="episode")
    assert thr_e == float(np.sort(s.max(1))[int(np.ceil(41 * 0.9)) - 1])
    assert stats_e["calibration_scores"] == 40
    with pytest.raises(ValueError, match="needs at least 99"):
        calib.calibrate_visual_threshold(s, 0.01, level="episode")
    with pytest.raises(ValueError, match="image_scores"):
        calib.calibrate_visual_threshold(s.reshape(-1), 0.1)
    with pytest.raises(ValueError, match="level"):
        calib.calibrate_visual_threshold(s, 0.1, level="image")


@pytest.mark.parametrize("level,a,b_cal", [("frame", 0.05, 100), ("episode", 0.1, 99)])
def test_achieved_false_alarm_rate_within_its_interval(scorer, level, a, b_cal):
    """Over draws of the calibration set: the Clopper-Pearson interval of the rate achieved
    on fresh normal episodes covers the threshold's true rate (measured on 8,000 further
    episodes) about 95 % of the time, and the mean achieved rate is at most a and at least
    a - 1 / (n + 1) (n calibration scores), within Monte Carlo error."""
    tf, draws = 5, 20
    pool = scorer(8000, tf)
    pool = pool.reshape(-1) if level == "frame" else pool.max(1)
    achieved, covered = [], 0
    for _ in range(draws):
        thr, _ = calib.calibrate_visual_threshold(scorer(b_cal, tf), a, level=level)
        r = calib.visual_false_alarm_rate(scorer(200, tf), thr, level=level)
        assert r["n"] == (200 * tf if level == "frame" else 200)
        covered += r["low"] <= np.mean(pool > thr) <= r["high"]
        achieved.append(r["rate"])
    achieved = np.asarray(achieved)
    se = achieved.std() / np.sqrt(draws)
    n_cal = b_cal * tf if level == "frame" else b_cal
    assert a - 1.0 / (n_cal + 1) - 3 * se <= achieved.mean() <= a + 3 * se
    assert covered >= 16  # binomial(20, >= 0.95): below 16 has probability < 0.3 %

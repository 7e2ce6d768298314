"""ivadjax.calib: conformal thresholds, their false-alarm guarantee, Clopper-Pearson
intervals, GMR threshold calibration, the confidence slope fit, ECE, reliability plot."""

from fractions import Fraction

import jax
import numpy as np
import pytest
import scipy.optimize
import scipy.stats

from ivadjax import calib, gmm
from _synthetic import MODS, gmr_normal, two_skill_episodes  # noqa: E402

# ----------------------------------------------------------------------------- conformal


def _brute_threshold(scores, a):
    """The smallest score t with #{s <= t} >= (n + 1)(1 - a), exactly in fractions."""
    need = (len(scores) + 1) * (1 - Fraction(repr(a)))
    for t in sorted(scores):
        if sum(s <= t for s in scores) >= need:
            return t
    return None


@pytest.mark.parametrize("n", [1, 5, 9, 19, 20, 99, 100, 257])
@pytest.mark.parametrize("a", [0.01, 0.05, 0.1, 0.2, 0.5, 0.9])
def test_conformal_threshold_matches_brute_force(n, a):
    scores = np.random.default_rng(n).permutation(n).astype(np.float64) + 0.5
    want = _brute_threshold(list(scores), a)
    if want is None:
        with pytest.raises(ValueError, match=f"needs at least {calib.min_calibration_size(a)}"):
            calib.conformal_threshold(scores, a)
        assert float(calib.conformal_threshold(scores, a, allow_infinite=True)) == np.inf
        assert n < calib.min_calibration_size(a)
    else:
        assert float(calib.conformal_threshold(scores, a)) == want
        assert n >= calib.min_calibration_size(a)


def test_min_calibration_size_is_tight():
    for a in (0.01, 0.05, 0.1, 0.25, 0.3):
        m = calib.min_calibration_size(a)
        assert calib.conformal_rank(m, a) <= m
        assert m == 1 or calib.conformal_rank(m - 1, a) > m - 1
    assert calib.min_calibration_size(0.01) == 99
    assert calib.min_calibration_size(0.1) == 9


@pytest.mark.parametrize("bad, match", [
    (dict(normal_scores=np.ones((3, 2)), false_alarm_rate=0.1), "normal_scores"),
    (dict(normal_scores=np.array([1.0, np.nan] * 10), false_alarm_rate=0.1), "finite"),
    (dict(normal_scores=np.ones(30), false_alarm_rate=0.0), "false_alarm_rate"),
    (dict(normal_scores=np.ones(30), false_alarm_rate=1.0), "false_alarm_rate"),
])
def test_conformal_threshold_rejects_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        calib.conformal_threshold(**bad)


@pytest.mark.parametrize("k, n", [(0, 1), (1, 1), (0, 20), (3, 20), (20, 20), (7, 500),
                                  (48, 1000), (1, 5000)])
@pytest.mark.parametrize("level", [0.9, 0.95, 0.99])
def test_binomial_interval_matches_scipy(k, n, level):
    low, high = calib.binomial_interval(k, n, level)
    ref = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=level, method="exact")
    np.testing.assert_allclose([low, high], [ref.low, ref.high], rtol=1e-6, atol=1e-12)


def test_binomial_interval_rejects_bad_input():
    with pytest.raises(ValueError, match="k"):
        calib.binomial_interval(5, 4)
    with pytest.raises(ValueError, match="confidence_level"):
        calib.binomial_interval(1, 4, 1.5)


@pytest.mark.parametrize("a", [0.05, 0.1])
def test_false_alarm_guarantee_on_known_distribution(a):
    """Exp(1) scores: over independent (calibration, test) draws the mean achieved rate is
    within [a - 1/(n+1), a] (up to Monte Carlo error), and the Clopper-Pearson interval
    of each trial covers that trial's true conditional rate exp(-t) about 95 % of the
    time (at least, since the interval is conservative)."""
    rng = np.random.default_rng(7)
    trials, n_cal, n_test = 600, 199, 400
    achieved, covered = [], 0
    for _ in range(trials):
        t = float(calib.conformal_threshold(rng.exponential(size=n_cal), a))
        test = rng.exponential(size=n_test)
        k = int(np.sum(test > t))
        low, high = calib.binomial_interval(k, n_test, 0.95)
        covered += low <= np.exp(-t) <= high
        achieved.append(k / n_test)
    achieved = np.asarray(achieved)
    se = achieved.std() / np.sqrt(trials)
    assert achieved.mean() <= a + 3 * se
    assert achieved.mean() >= a - 1.0 / (n_cal + 1) - 3 * se
    # Coverage is a binomial(trials, >= 0.95) proportion: 0.95 - 3 sd is about 0.923.
    assert 0.92 <= covered / trials <= 0.995


# ----------------------------------------------------------------------------- GMR

N = 600  # rows of every GMR and slope test array, so each jitted function compiles once


@pytest.fixture(scope="module")
def detector():
    x_in, x_out = gmr_normal(np.random.default_rng(0), 300)
    return gmm.fit_gmr_detector(x_in, x_out, modalities=MODS, num_components=2,
                                key=jax.random.key(0), alpha=2.0)


def test_calibrated_gmr_thresholds_keep_false_alarm_rate(detector):
    """Frame level, per component: fresh normal frames alarm at most at rate a, overall and
    per active component (Mondrian), averaged over calibration draws."""
    rng = np.random.default_rng(1)
    a, trials = 0.1, 20
    rates, per_comp = [], []
    for _ in range(trials):  # every array has N = 600 rows: one compilation
        cal = calib.calibrate_gmr(detector, *gmr_normal(rng, N), a, table_rates=())
        x_in, x_out = gmr_normal(rng, N)
        pred = np.asarray(gmm.gmr_detect(cal.detector, x_in, x_out).pred)
        _, comp = calib.gmr_calibration_scores(cal.detector, x_in, x_out)
        rates.append(pred.mean())
        per_comp.append([pred[comp == j].mean() for j in range(2)])
        assert cal.stats["pooled_components"] == []
    rates, per_comp = np.asarray(rates), np.asarray(per_comp)
    se = rates.std() / np.sqrt(trials)
    assert a - 1 / 150 - 3 * se <= rates.mean() <= a + 3 * se
    assert (per_comp.mean(0) <= a + 0.025).all()


def test_calibration_rescales_fitted_thresholds_per_component(detector):
    """d_max' = t_k d_max with t_k the conformal quantile of the fitted detector's fused eps
    over the calibration frames of component k (checked against numpy)."""
    x_in, x_out = gmr_normal(np.random.default_rng(2), N)
    cal = calib.calibrate_gmr(detector, x_in, x_out, 0.05)
    eps = np.asarray(gmm.gmr_detect(detector, x_in, x_out).eps, np.float64)
    cond = gmm.condition(detector.gmm, x_in, [0, 1], [2, 3, 4, 5])
    comp = np.asarray(cond.weights).argmax(1)
    for j in range(2):
        s = np.sort(eps[comp == j])
        r = int(np.ceil((s.size + 1) * 0.95))
        np.testing.assert_allclose(np.asarray(cal.detector.d_max)[:, j],
                                   np.asarray(detector.d_max)[:, j] * s[r - 1], rtol=1e-6)
    # The table holds the thresholds at each rate with enough data; a = 0.05 among them.
    assert 0.001 not in cal.rates and 0.05 in cal.rates  # 0.001 needs 999 frames
    np.testing.assert_allclose(cal.table[list(cal.rates).index(0.05)],
                               np.asarray(cal.detector.d_max), rtol=1e-6)
    assert (np.diff(cal.table[:, 0, 0]) <= 0).all()  # larger rate, lower threshold


def test_episode_level_calibration(detector):
    """An episode alarms if any frame does; fresh normal episodes alarm at most at rate a."""
    rng = np.random.default_rng(3)
    a, t_len, trials = 0.1, 10, 30
    ids = np.repeat(np.arange(N // t_len), t_len)
    rates = []
    for _ in range(trials):
        cal = calib.calibrate_gmr(detector, *gmr_normal(rng, N), a, level="episode",
                                  episode_ids=ids, table_rates=())
        pred = np.asarray(gmm.gmr_detect(cal.detector, *gmr_normal(rng, N)).pred)
        rates.append(pred.reshape(-1, t_len).any(1).mean())
    se = np.std(rates) / np.sqrt(trials)
    assert np.mean(rates) <= a + 3 * se
    assert np.mean(rates) >= a - 1 / 61 - 3 * se
    with pytest.raises(ValueError, match="episode_ids"):
        calib.calibrate_gmr(detector, *gmr_normal(rng, 40), a, level="episode")
    with pytest.raises(ValueError, match="needs at least 99"):
        calib.calibrate_gmr(detector, *gmr_normal(rng, N), 0.01, level="episode",
                            episode_ids=ids)


# ----------------------------------------------------------------------------- confidence


def _nll64(alpha, eps, y):
    z = alpha * (eps - 1.0)
    return np.mean(y * np.logaddexp(0, -z) + (1 - y) * np.logaddexp(0, z))


@pytest.mark.parametrize("true_alpha, seed", [(3.0, 0), (0.7, 1), (8.0, 2)])
def test_fit_confidence_slope_matches_scipy(true_alpha, seed):
    rng = np.random.default_rng(seed)
    eps = rng.gamma(2.0, 0.6, size=N)
    y = (rng.random(N) < 1 / (1 + np.exp(-true_alpha * (eps - 1)))).astype(float)
    ref = scipy.optimize.minimize(lambda p: _nll64(p[0], eps, y), x0=[1.0], method="BFGS",
                                  options={"gtol": 1e-10}).x[0]
    got = calib.fit_confidence_slope(eps, y)
    assert got == pytest.approx(ref, rel=2e-3)
    assert abs(got - true_alpha) < 0.5 * true_alpha
    # The NLL used is the same function.
    assert float(calib.confidence_nll(got, eps, y)) == pytest.approx(_nll64(got, eps, y), rel=1e-4)


def test_fit_confidence_slope_clips_at_zero():
    rng = np.random.default_rng(4)
    eps = rng.gamma(2.0, 0.6, size=N)
    y = (eps < 1).astype(float)  # anti-correlated: the unconstrained optimum is negative
    assert calib.fit_confidence_slope(eps, y) == 0.0
    with pytest.raises(ValueError, match="labels"):
        calib.fit_confidence_slope(eps, np.full(N, 2.0))


def test_fit_temperature_matches_scipy():
    rng = np.random.default_rng(5)
    logits = rng.normal(size=(800, 3)) * 3.0
    p = np.exp(logits / 2.5)
    p /= p.sum(1, keepdims=True)
    labels = np.array([rng.choice(3, p=row) for row in p])

    def nll(log_t):
        z = logits / np.exp(log_t[0])
        z = z - z.max(1, keepdims=True)
        return -np.mean(z[np.arange(800), labels] - np.log(np.exp(z).sum(1)))

    ref = np.exp(scipy.optimize.minimize(nll, x0=[0.0], method="BFGS").x[0])
    assert calib.fit_temperature(logits, labels) == pytest.approx(ref, rel=2e-3)


def test_expected_calibration_error_matches_loop():
    rng = np.random.default_rng(6)
    conf = rng.uniform(0.5, 1.0, 1000)
    correct = rng.random(1000) < conf ** 2
    want = 0.0
    for b in range(10):
        lo, hi = b / 10, (b + 1) / 10
        m = (conf >= lo) & ((conf < hi) if b < 9 else (conf <= hi))
        if m.any():
            want += m.sum() / 1000 * abs(correct[m].mean() - conf[m].mean())
    assert calib.expected_calibration_error(conf, correct) == pytest.approx(want, rel=1e-12)
    # A calibrated sample has a small ECE, an overconfident one a large ECE.
    calibrated = rng.random(1000) < conf
    assert calib.expected_calibration_error(conf, calibrated) < 0.06
    assert calib.expected_calibration_error(np.full(1000, 0.99), calibrated) > 0.2


def test_calibrate_confidence_lowers_ece(detector):
    """Anomalous frames (output offsets) and normal frames: an overconfident slope (50) has a
    large ECE; the NLL-fitted slope lowers it and leaves the decisions unchanged."""
    rng = np.random.default_rng(8)
    x_in, x_out = gmr_normal(rng, N)
    y = rng.random(N) < 0.3
    x_out[y, 3] += rng.normal(0.0, 0.25, y.sum()).astype(np.float32)
    over = detector.replace(alpha=detector.alpha * 0 + 50.0)
    fitted = calib.calibrate_confidence(over, x_in, x_out, y)
    before, after = gmm.gmr_detect(over, x_in, x_out), gmm.gmr_detect(fitted, x_in, x_out)
    np.testing.assert_array_equal(np.asarray(before.pred), np.asarray(after.pred))
    ok = np.asarray(before.pred) == y
    ece0 = calib.expected_calibration_error(before.conf, ok)
    ece1 = calib.expected_calibration_error(after.conf, ok)
    assert ece1 < 0.5 * ece0


def test_reliability_plot(tmp_path):
    from ivadjax.eval import plot_reliability
    rng = np.random.default_rng(9)
    conf = rng.uniform(0.5, 1.0, 300)
    fig = plot_reliability({"before": (conf, rng.random(300) < 0.7),
                            "after": (conf, rng.random(300) < conf)},
                           low=0.5, path=tmp_path / "rel.png")
    assert (tmp_path / "rel.png").stat().st_size > 1000
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels[0] == "calibrated" and labels[1].startswith("before (ECE ")
    with pytest.raises(ValueError, match="curves"):
        plot_reliability({})


# ----------------------------------------------------------------------------- per skill


_skill_episodes = two_skill_episodes


def test_calibrate_skill_gmr_keeps_false_alarm_rate():
    rng = np.random.default_rng(11)
    model = gmm.fit_skill_gmr(_skill_episodes(rng, 10), inputs=["pose"],
                              modalities={"force": ["force"]}, num_components=2,
                              key=jax.random.key(0))
    a, frame_rates, ep_rates = 0.1, [], []
    for _ in range(8):
        cal, stats = calib.calibrate_skill_gmr(model, _skill_episodes(rng, 15), a)
        assert np.asarray(cal.detectors.d_max).shape == (2, 1, 2)
        fresh = _skill_episodes(rng, 15)
        pred = np.asarray(gmm.skill_gmr_detect(cal, fresh).pred)
        skill = np.asarray(fresh.skill)
        frame_rates.append([pred[skill == s].mean() for s in range(2)])
        ep_cal, _ = calib.calibrate_skill_gmr(model, _skill_episodes(rng, 60), a, level="episode")
        ep_rates.append(np.asarray(gmm.skill_gmr_detect(ep_cal, _skill_episodes(rng, 60)).pred)
                        .any(1).mean())
    assert (np.abs(np.mean(frame_rates, 0) - a) <= 0.03).all()  # per skill, near a
    assert a - 0.05 <= np.mean(ep_rates) <= a + 0.04
    bad = _skill_episodes(rng, 15).replace(anomaly=np.ones(15, np.int32))
    with pytest.raises(ValueError, match="normal"):
        calib.calibrate_skill_gmr(model, bad, a)


@pytest.mark.parametrize("call, match", [
    (lambda: calib.false_alarm_rate([1.0, 2.0], float("nan")), "threshold must be a number"),
    (lambda: calib.false_alarm_rate([1.0, 2.0], np.array([1.0, 2.0])), "threshold must be a number"),
    (lambda: calib.false_alarm_rate([], 1.0), "normal_scores must hold at least one"),
    (lambda: calib.expected_calibration_error([5.0, 0.9], [0, 1]), r"conf must be finite and within"),
    (lambda: calib.expected_calibration_error([np.nan, 0.9], [0, 1]), r"conf must be finite"),
    (lambda: calib.expected_calibration_error([], []), "conf must hold at least one"),
    (lambda: calib.fit_confidence_slope([0.5, 1.5], [0, 1], weights=[0.0, 0.0]), "weights must be non-negative"),
    (lambda: calib.fit_confidence_slope([0.5, 1.5], [0, 1], weights=[1.0, -1.0]), "weights must be non-negative"),
    (lambda: calib.fit_confidence_slope([], []), "eps must hold at least one"),
    (lambda: calib.fit_temperature(np.zeros((0, 2)), np.zeros(0, int)), r"logits must be \[N, E\]"),
])
def test_calibration_helpers_refuse_degenerate_inputs(call, match):
    # before: NaN thresholds counted no alarm, an ECE above 1, a NaN slope, numpy errors
    with pytest.raises(ValueError, match=match):
        call()


def test_an_infinite_threshold_never_alarms():
    assert calib.false_alarm_rate([1.0, 2.0, 3.0], float("inf"))["rate"] == 0.0

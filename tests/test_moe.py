"""Fusion rules, the visual experts' decision rules and the learned gate."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax import moe
from ivadjax.eval import frame_metrics


def out(pred, conf, eps=None):
    pred = np.asarray(pred, bool); conf = np.asarray(conf, np.float32)
    eps = conf if eps is None else np.asarray(eps, np.float32)
    return moe.ExpertOutput(score=eps, eps=eps, pred=pred, conf=conf)


def test_winner_takes_all_is_eq_11_with_ties_to_the_later_expert():
    gmr = out([True, False, True, False], [0.9, 0.6, 0.7, 0.8])
    vis = out([False, True, False, True], [0.8, 0.9, 0.7, 0.5])
    pred, conf = moe.winner_takes_all([gmr, vis])
    # C_GMM > C_VLM -> GMM; C_VLM >= C_GMM (tie at index 2) -> VLM.
    np.testing.assert_array_equal(pred, [True, True, False, False])
    np.testing.assert_allclose(conf, [0.9, 0.9, 0.7, 0.8])
    three = out([True, True, True, True], [0.1, 0.95, 0.1, 0.1])
    pred3, _ = moe.winner_takes_all([gmr, vis, three])
    np.testing.assert_array_equal(pred3, [True, True, False, False])
    with pytest.raises(ValueError, match="has shape"):
        moe.winner_takes_all([gmr, out([True], [0.5])])
    with pytest.raises(ValueError, match="at least one"):
        moe.winner_takes_all([])


def test_stage_output_eqs_9_and_10():
    probs = np.array([[0.7, 0.2, 0.1],    # pre expected, predicted pre -> ok, 0.7 / 1
                      [0.5, 0.4, 0.1],    # {pre, effect} expected -> ok, 0.5 / 2
                      [0.6, 0.3, 0.1],    # effect expected, predicted pre -> anomaly, 0.7
                      [0.1, 0.2, 0.7]])   # pre expected, unsatisfied -> anomaly, 0.2 + 0.7
    expected = moe.expected_stages(np.array([0.1, 0.5, 0.9, 0.1]))
    np.testing.assert_array_equal(expected, [[1, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0]])
    o = moe.stage_output(probs, expected)
    np.testing.assert_array_equal(o.pred, [False, False, True, True])
    np.testing.assert_allclose(o.conf, [0.7, 0.25, 0.7, 0.9], rtol=1e-6)
    np.testing.assert_allclose(o.score, [0.3, 0.1, 0.7, 0.9], rtol=1e-6)
    t = moe.stage_targets(np.array([[0.2, 0.8, 0.9]]), np.array([[False, False, True]]))
    np.testing.assert_array_equal(t, [[0, 1, 2]])


def test_hold_frames_is_causal():
    vals = np.array([[10.0, 20.0, 30.0]])
    held = moe.hold_frames(vals, np.array([2, 5, 8]), 10)
    np.testing.assert_array_equal(held, [[10, 10, 10, 10, 10, 20, 20, 20, 30, 30]])


def synthetic(seed, b=48, t=60):
    """Two experts, each sees one of two anomaly kinds; expert 0's threshold is 2x off."""
    rng = np.random.default_rng(seed)
    label = np.zeros((b, t), bool); kind = rng.integers(0, 3, b)
    eps = rng.uniform(0.0, 0.9, (b, t, 2)).astype(np.float32)
    eps[:, :, 0] *= 2.0  # expert 0 reports eps up to 1.8 on normal frames
    for i in range(b):
        if kind[i]:
            s = rng.integers(1, t - 15)
            label[i, s:s + 15] = True
            eps[i, s:s + 15, kind[i] - 1] = rng.uniform(2.5, 4.0, 15) * (2.0 if kind[i] == 1 else 1.0)
    phase = np.tile(np.linspace(0, 1, t, dtype=np.float32), (b, 1))
    skill = np.zeros((b, t), np.int32)
    return eps, label, phase, skill


@pytest.fixture(scope="module")
def trained():
    eps, label, phase, skill = synthetic(0)
    gate, hist = moe.train_gate(eps, label, phase, skill, key=jax.random.key(0),
                                expert_names=("a", "b"), num_skills=1, epochs=150)
    return gate, hist


def test_gate_learns_thresholds_and_beats_single_experts(trained):
    gate, hist = trained
    assert hist["val_loss"][hist["best_epoch"]] < hist["val_loss"][0]
    cal = moe.gate_calibration(gate)
    # Expert a reports eps up to 1.8 on normal frames: its learned threshold moves up.
    assert cal["a"]["threshold_scale"] > 1.15
    eps, label, phase, skill = synthetic(1)
    g = moe.gate_predict(gate, eps, phase, skill)
    f1_gate = frame_metrics(np.asarray(g.pred), label, dt=0.1)["f1"]
    for e in range(2):
        f1_e = frame_metrics(eps[:, :, e] > 1.0, label, dt=0.1)["f1"]
        assert f1_gate > f1_e + 0.1
    assert np.allclose(np.asarray(g.weights).sum(-1), 1.0, atol=1e-5)


def test_gate_is_causal(trained):
    gate, _ = trained
    eps, _, phase, skill = synthetic(2, b=4)
    base = np.asarray(moe.gate_predict(gate, eps, phase, skill).prob)
    eps2 = eps.copy(); eps2[:, 30:] = 5.0
    changed = np.asarray(moe.gate_predict(gate, eps2, phase, skill).prob)
    np.testing.assert_array_equal(changed[:, :30], base[:, :30])
    assert not np.allclose(changed[:, 30:], base[:, 30:])


def test_gate_stream_matches_whole_episode(trained):
    gate, _ = trained
    eps, _, phase, skill = synthetic(4, b=1, t=40)
    whole = moe.gate_predict(gate, eps, phase, skill)
    state = moe.gate_stream_init(gate)
    probs, weights = [], []
    for t in range(eps.shape[1]):  # shorter and longer than the receptive field (16)
        state, p, w = moe.gate_stream_step(gate, state, eps[0, t], phase[0, t], int(skill[0, t]))
        probs.append(float(p)); weights.append(np.asarray(w))
    np.testing.assert_allclose(probs, np.asarray(whole.prob)[0], atol=2e-6)
    np.testing.assert_allclose(np.stack(weights), np.asarray(whole.weights)[0], atol=2e-6)
    with pytest.raises(ValueError, match="skill_t must be an integer"):
        moe.gate_stream_step(gate, state, eps[0, 0], 0.0, 1)
    with pytest.raises(ValueError, match="eps_t must be 2 finite"):
        moe.gate_stream_step(gate, state, np.array([np.nan, 0.0]), 0.0, 0)
    with pytest.raises(ValueError, match="eps_t must be 2 finite"):
        moe.gate_stream_step(gate, state, jnp.zeros(3), 0.0, 0)


def test_gate_training_is_deterministic_and_checks_input():
    eps, label, phase, skill = synthetic(3, b=12, t=20)
    kw = dict(key=jax.random.key(5), expert_names=("a", "b"), num_skills=1, epochs=5)
    g1, _ = moe.train_gate(eps, label, phase, skill, **kw)
    g2, _ = moe.train_gate(eps, label, phase, skill, **kw)
    for a, b in zip(jax.tree.leaves(g1.params), jax.tree.leaves(g2.params)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="expert_names has 3 names"):
        moe.train_gate(eps, label, phase, skill, **(kw | dict(expert_names=("a", "b", "c"))))
    with pytest.raises(ValueError, match="skill values must be in"):
        moe.train_gate(eps, label, phase, skill + 1, **kw)
    with pytest.raises(ValueError, match="phase must have shape"):
        moe.train_gate(eps, label, phase[:, :5], skill, **kw)
    bad = eps.copy(); bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="eps must be finite"):
        moe.train_gate(bad, label, phase, skill, **kw)
    with pytest.raises(ValueError, match="eps has 1 experts"):
        moe.gate_predict(g1, eps[..., :1], phase, skill)


def test_onset_weights_emphasise_the_first_anomalous_frames():
    label = np.zeros((3, 12), bool)
    label[0, 4:10] = True; label[1, 0:3] = True
    w = np.asarray(moe.onset_weights(label, 3, 5.0))
    np.testing.assert_array_equal(w[0], [1, 1, 1, 1, 5, 5, 5, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(w[1], [5, 5, 5] + [1] * 9)
    np.testing.assert_array_equal(w[2], np.ones(12))  # a normal episode

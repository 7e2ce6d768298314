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
    # the deciding expert per frame, by the same rule (the tie at index 2 to vis)
    np.testing.assert_array_equal(moe.winner_index([gmr, vis]), [0, 1, 1, 0])
    np.testing.assert_array_equal(moe.winner_index([gmr, vis, three]), [0, 2, 1, 0])
    with pytest.raises(ValueError, match=r"outputs\[1\]\.conf holds NaN"):
        moe.winner_index([gmr, out([True] * 4, [0.1, np.nan, 0.1, 0.1])])


def test_winner_takes_all_never_lets_a_nan_confidence_win():
    gmr = out([True, False], [np.nan, 0.6])
    vis = out([False, True], [0.8, np.nan])
    with pytest.raises(ValueError, match=r"outputs\[0\]\.conf holds NaN"):
        moe.winner_takes_all([gmr, vis])
    # under a caller's jit the check cannot run: the finite expert wins each frame
    pred, conf = jax.jit(moe.winner_takes_all)([gmr, vis])
    np.testing.assert_array_equal(pred, [False, False])
    np.testing.assert_allclose(conf, [0.8, 0.6])
    _, both = jax.jit(moe.winner_takes_all)([out([True], [np.nan]), out([False], [np.nan])])
    assert np.isnan(np.asarray(both)).all()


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


def test_batched_pads_the_last_slice_and_drops_the_padding():
    from ivadjax.moe._frames import batched

    x = np.arange(23 * 2, dtype=np.float32).reshape(23, 2)
    s = np.arange(23)
    seen = []

    def fn(a, b):
        seen.append(a.shape[0])
        return a.sum(axis=1) * b, a[:, ::-1]

    total, flipped = batched(fn, (x, s), 8)
    assert seen == [8, 8, 8]  # one shape: the last 7 rows were padded to 8
    np.testing.assert_array_equal(total, x.sum(axis=1) * s)
    np.testing.assert_array_equal(flipped, x[:, ::-1])
    seen.clear()
    np.testing.assert_array_equal(batched(lambda a, b: fn(a, b)[0], (x[:5], s[:5]), 8),
                                  x[:5].sum(axis=1) * s[:5])
    assert seen == [8]  # shorter than a batch: the next power of two
    seen.clear()
    batched(lambda a, b: fn(a, b)[0], (x[:3], s[:3]), 8)
    assert seen == [4]
    seen.clear()
    total, _ = batched(fn, (x, s), 8, pad=False)  # the last slice as it is
    assert seen == [8, 8, 7]
    np.testing.assert_array_equal(total, x.sum(axis=1) * s)
    with pytest.raises(ValueError, match="same number of rows"):
        batched(fn, (x, s[:4]), 8)


def test_hold_frames_is_causal():
    vals = np.array([[10.0, 20.0, 30.0]])
    held = moe.hold_frames(vals, np.array([2, 5, 8]), 10)
    # nothing before the first image at step 2: no later image is used there
    np.testing.assert_array_equal(held, [[0, 0, 10, 10, 10, 20, 20, 20, 30, 30]])
    out = moe.ExpertOutput(score=held, eps=held / 10, pred=held > 15, conf=np.full((1, 10), 0.9))
    ab = moe.abstain_before_first_frame(out, np.array([2, 5, 8]), 10)
    np.testing.assert_array_equal(np.asarray(ab.conf)[0, :2], 0.0)
    np.testing.assert_array_equal(np.asarray(ab.pred)[0, :2], False)
    np.testing.assert_allclose(np.asarray(ab.conf)[0, 2:], 0.9, rtol=1e-6)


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
    assert cal["a"]["threshold_scale"] == [pytest.approx(cal["a"]["threshold_scale"][0])]
    assert cal["a"]["threshold_scale"][0] > 1.15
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
    with pytest.raises(ValueError, match="phase_t must be one finite number"):
        moe.gate_stream_step(gate, state, eps[0, 0], float("nan"), 0)  # NaN for a whole window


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
    w = np.asarray(moe.onset_weights(label, 3, 5.0, pre_onset_weight=0.25))
    np.testing.assert_array_equal(w[0], [.25] * 4 + [5, 5, 5] + [1] * 5)
    np.testing.assert_array_equal(w[1], [5, 5, 5] + [1] * 9)  # no frame before the onset
    np.testing.assert_array_equal(w[2], np.ones(12))  # a normal episode has no onset


def test_gate_loss_weighs_frames_by_onset_weights():
    """The training loss is the BCE weighted by ``onset_weights`` (hand-checked above),
    for the onset and the pre-onset weights alike."""
    from ivadjax.moe import _gate as G

    eps, label, phase, skill = _EPS_IN
    assert np.asarray(G._pre_onset_mask(label)).any()  # frames the pre-onset weight applies to
    su = G._setup(eps, label, phase, skill, None, None, None, expert_names=["a", "b"],
                  num_skills=1, epochs=1, batch_size=4, val_fraction=0.25, patience=1,
                  hidden=4, kernel=2, layers=1, early_frames=3)
    params = G._init_params(jax.random.key(0), su.net, 2, 1, 2, 1, 2.0)
    idx = jnp.arange(eps.shape[0])
    prob, _, _ = G._forward(params, su.net, jnp.asarray(eps), su.data[1], su.data[2], su.data[3],
                            1, su.alpha_index)
    p = np.clip(np.asarray(prob, np.float64), 1e-6, 1 - 1e-6)
    y = np.asarray(label, np.float64)
    bce = -(2.0 * y * np.log(p) + (1 - y) * np.log1p(-p))
    flick = np.mean(np.diff(np.asarray(prob, np.float64), axis=1) ** 2)
    assert flick > 0
    for ew, pw, sw in ((1.0, 1.0, 0.0), (4.0, 0.0, 0.0), (2.0, 0.5, 3.0)):
        w = np.asarray(moe.onset_weights(label, 3, ew, pre_onset_weight=pw), np.float64)
        hyper = {"early_weight": ew, "pos_weight": 2.0, "pre_onset_weight": pw,
                 "smooth_weight": sw}
        got = float(G._gate_loss(params, su.data, idx, su.static, hyper))
        np.testing.assert_allclose(got, np.sum(bce * w) / np.sum(w) + sw * flick, rtol=2e-5)


def test_flicker_is_the_mean_squared_frame_to_frame_change():
    p = np.array([[0.0, 1.0, 0.0, 1.0], [0.2, 0.2, 0.2, 0.8]])
    # per episode: 1 + 1 + 1 and 0 + 0 + 0.36, over 2 x 3 frame pairs
    np.testing.assert_allclose(float(moe.flicker(p)), (3.0 + 0.36) / 6, rtol=1e-6)
    assert float(moe.flicker(np.ones((2, 5)))) == 0.0
    assert float(moe.flicker(np.ones((2, 1)))) == 0.0  # one frame: nothing to change


def test_smooth_weight_makes_the_gate_flicker_less():
    """Trained on noisy experts, the gate with the flicker penalty changes its fused
    probability less from frame to frame than the same gate without it."""
    eps, label, phase, skill = synthetic(7, b=24, t=40)
    noisy = eps * np.random.default_rng(0).lognormal(0.0, 0.6, eps.shape).astype(np.float32)
    kw = dict(key=jax.random.key(0), expert_names=("a", "b"), num_skills=1, epochs=30,
              batch_size=8, patience=30)
    flick = {}
    for sw in (0.0, 10.0):
        g, _ = moe.train_gate(noisy, label, phase, skill, smooth_weight=sw, **kw)
        flick[sw] = float(moe.flicker(moe.gate_predict(g, noisy, phase, skill).prob))
    assert flick[10.0] < 0.5 * flick[0.0], flick


# ----------------------------------------------------------------------------- argument checks


def _tiny_episodes(frames=True, skill=0):
    from ivadjax._types import Episodes

    b, t, tf = 2, 6, 3
    rng = np.random.default_rng(0)
    return Episodes(
        features=np.zeros((b, t, 2), np.float32), phase=np.tile(np.linspace(0, 1, t, dtype=np.float32), (b, 1)),
        skill=np.full((b, t), skill, np.int32), label=np.zeros((b, t), bool), anomaly=np.zeros((b,), np.int32),
        frames=rng.integers(0, 256, (b, tf, 8, 8, 3), dtype=np.uint8) if frames else None,
        frame_index=np.array([0, 2, 4], np.int32) if frames else None,
        feature_names=("x", "y"), skill_names=("s",))


def test_stage_expert_trains_on_the_shared_trainer_and_resumes(tmp_path):
    """The stage classifier learns a stage that the frame's colour gives away, keeps
    the best validation epoch, and a run resumed from its checkpoint ends where an
    uninterrupted one does."""
    from ivadjax._types import Episodes

    b, t, tf = 8, 12, 6
    fidx = np.arange(0, t, 2, dtype=np.int32)
    phase = np.tile(np.linspace(0, 1, t, dtype=np.float32), (b, 1))
    label = np.zeros((b, t), bool)
    label[::2, 8:] = True  # every other episode fails late
    target = moe.stage_targets(phase, label)[:, fidx]  # [b, tf]
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    frames = np.broadcast_to(colours[target][:, :, None, None, :], (b, tf, 16, 16, 3)).copy()
    ep = Episodes(features=np.zeros((b, t, 2), np.float32), phase=phase,
                  skill=np.zeros((b, t), np.int32), label=label, anomaly=np.zeros(b, np.int32),
                  frames=frames, frame_index=fidx, feature_names=("x", "y"), skill_names=("s",))
    kw = dict(key=jax.random.key(1), image_size=16, epochs=6, batch_size=8, learning_rate=1e-2,
              patience=6)
    expert = moe.fit_stage_expert(ep, **kw)
    from ivadjax.moe._stage_expert import _stage_probs
    x = moe.stage_preprocess(frames.reshape(-1, 16, 16, 3), 16)
    probs = np.asarray(_stage_probs(expert.model, x, np.zeros(len(x), np.int32)))
    assert np.mean(probs.argmax(-1) == target.reshape(-1)) >= 0.9
    # interrupted after 3 epochs, then resumed to 6: the same parameters
    ck = str(tmp_path / "ck")
    moe.fit_stage_expert(ep, **{**kw, "epochs": 3}, checkpoint_dir=ck)
    resumed = moe.fit_stage_expert(ep, **kw, checkpoint_dir=ck)
    for a, c in zip(jax.tree.leaves(expert.model.params), jax.tree.leaves(resumed.model.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-5, atol=1e-6)


class _MeanColour:
    """A stand-in backbone: the unit-norm mean colour of a frame (plus a constant) as
    its global descriptor; counts its calls."""

    def __init__(self, name="mean_colour", input_size=16):
        self.name, self.input_size, self.calls = name, input_size, 0

    def extract(self, images):
        self.calls += 1
        x = np.asarray(images, np.float32).mean(axis=(1, 2)) / 255.0
        g = np.concatenate([x, np.full((len(x), 1), 0.2, np.float32)], -1)
        return None, jnp.asarray(g / np.linalg.norm(g, axis=-1, keepdims=True))


def test_stage_head_over_backbone_descriptors_learns_and_reuses_them(tmp_path):
    """encoder='backbone': a head over a frozen backbone's descriptors learns the stage
    the colour gives away; the descriptors the visual k-NN scoring keeps are reused
    (the backbone does not run again); scoring needs the same backbone."""
    from ivadjax._types import Episodes
    from ivadjax.moe._stage_expert import _stage_probs

    b, t, tf = 8, 12, 6
    fidx = np.arange(0, t, 2, dtype=np.int32)
    phase = np.tile(np.linspace(0, 1, t, dtype=np.float32), (b, 1))
    label = np.zeros((b, t), bool)
    label[::2, 8:] = True
    target = moe.stage_targets(phase, label)[:, fidx]
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    frames = np.broadcast_to(colours[target][:, :, None, None, :], (b, tf, 16, 16, 3)).copy()
    ep = Episodes(features=np.zeros((b, t, 2), np.float32), phase=phase,
                  skill=np.zeros((b, t), np.int32), label=label, anomaly=np.zeros(b, np.int32),
                  frames=frames, frame_index=fidx, feature_names=("x", "y"), skill_names=("s",))
    bb = _MeanColour()
    expert = moe.fit_stage_expert(ep, key=jax.random.key(1), encoder="backbone", backbone=bb,
                                  epochs=30, batch_size=8, learning_rate=1e-2, patience=30)
    assert expert.model.encoder == "backbone" and expert.backbone == ("mean_colour", 16)
    g = moe.frame_globals(bb, ep)  # kept from the fit: no new backbone call
    calls = bb.calls
    assert g.shape == (b, tf, 4) and calls > 0
    probs = np.asarray(_stage_probs(expert.model, jnp.asarray(g.reshape(-1, 4)),
                                    np.zeros(b * tf, np.int32)))
    assert np.mean(probs.argmax(-1) == target.reshape(-1)) >= 0.9
    out = moe.stage_expert_detect(expert, ep, backbone=bb)
    assert bb.calls == calls  # the same frame array: its descriptors are reused
    # a copy of the frames is another array: the backbone runs, with the same result
    ep2 = ep.replace(frames=frames.copy())
    out2 = moe.stage_expert_detect(expert, ep2, backbone=bb)
    assert bb.calls > calls
    np.testing.assert_allclose(np.asarray(out2.conf), np.asarray(out.conf), atol=1e-6)
    # a subset taken by take_episodes keeps the rows of its parent's descriptors
    from ivadjax.pipeline import take_episodes
    calls = bb.calls
    sub = take_episodes(ep, np.array([5, 1, 2]))
    np.testing.assert_array_equal(moe.frame_globals(bb, sub), g[[5, 1, 2]])
    out_sub = moe.stage_expert_detect(expert, sub, backbone=bb)
    assert bb.calls == calls
    np.testing.assert_array_equal(np.asarray(out_sub.conf), np.asarray(out.conf)[[5, 1, 2]])
    # an entry goes with its frame array
    import gc

    from ivadjax.moe import _frames
    kept = id(ep2.frames)
    assert kept in _frames._GLOBALS
    del ep2, out2
    gc.collect()
    assert kept not in _frames._GLOBALS
    # eqs. 9-10 at the camera frames: an anomaly exactly where 'unsatisfied' is the stage
    assert np.mean(np.asarray(out.pred)[:, fidx] == (target == 2)) >= 0.9
    # saved and loaded back (no pickle): the same expert, the same decisions
    from ivadjax.pipeline._serialize import load_tree, save_tree
    save_tree(str(tmp_path / "stage.npz"), expert)
    back = load_tree(str(tmp_path / "stage.npz"))
    assert back.backbone == expert.backbone and back.model.encoder == "backbone"
    out3 = moe.stage_expert_detect(back, ep, backbone=bb)
    np.testing.assert_array_equal(np.asarray(out3.conf), np.asarray(out.conf))
    with pytest.raises(ValueError, match="backbone is needed"):
        moe.stage_expert_detect(expert, ep)
    with pytest.raises(ValueError, match="backbone must be the one"):
        moe.stage_expert_detect(expert, ep, backbone=_MeanColour(input_size=32))
    with pytest.raises(ValueError, match="encoder"):
        moe.fit_stage_expert(ep, key=jax.random.key(1), encoder="vit")
    with pytest.raises(ValueError, match="backbone must be an ivadjax.models.Backbone"):
        moe.fit_stage_expert(ep, key=jax.random.key(1), encoder="backbone")
    with pytest.raises(ValueError, match=r"global descriptors \[B, G\]"):
        moe.stage_classifier_apply(expert.model, np.zeros((2, 8, 8, 3), np.float32),
                                   np.zeros(2, np.int32))


class _StubBackbone:
    def extract(self, images):  # never reached: the checks come first
        raise AssertionError("extract called")


_EPS_IN = synthetic(7, b=6, t=20)
_GATE_KW = dict(key=jax.random.key(0), expert_names=("a", "b"), num_skills=1, epochs=1)


def _train(**over):
    return moe.train_gate(*_EPS_IN, **(_GATE_KW | over))


@pytest.mark.parametrize("argname,call", [
    ("key", lambda: _train(key=0)),
    ("expert_names", lambda: _train(expert_names="ab")),
    ("num_skills", lambda: _train(num_skills=0)),
    ("epochs", lambda: _train(epochs=0)),
    ("epochs", lambda: _train(epochs=2.0)),
    ("patience", lambda: _train(patience=0)),
    ("batch_size", lambda: _train(batch_size=0)),
    ("hidden", lambda: _train(hidden=0)),
    ("kernel", lambda: _train(kernel=1.5)),
    ("layers", lambda: _train(layers=0)),
    ("val_fraction", lambda: _train(val_fraction=1.0)),
    ("learning_rate", lambda: _train(learning_rate=0.0)),
    ("weight_decay", lambda: _train(weight_decay=-1.0)),
    ("init_alpha", lambda: _train(init_alpha=0.0)),
    ("pos_weight", lambda: _train(pos_weight=float("nan"))),
    ("early_frames", lambda: _train(early_frames=-1)),
    ("early_weight", lambda: _train(early_weight=0.0)),
    ("smooth_weight", lambda: _train(smooth_weight=-1.0)),
    ("skill", lambda: moe.train_gate(*_EPS_IN[:3], _EPS_IN[3].astype(np.float32), **_GATE_KW)),
    ("label", lambda: moe.train_gate(_EPS_IN[0], _EPS_IN[1][:, :3], *_EPS_IN[2:], **_GATE_KW)),
    ("gate", lambda: moe.gate_predict(None, _EPS_IN[0], _EPS_IN[2], _EPS_IN[3])),
    ("key", lambda: moe.stage_classifier_init(3, num_skills=1)),
    ("num_skills", lambda: moe.stage_classifier_init(jax.random.key(0), num_skills=0)),
    (r"widths\[1\]", lambda: moe.stage_classifier_init(jax.random.key(0), num_skills=1, widths=(8, 0))),
    ("image_size", lambda: moe.stage_classifier_init(jax.random.key(0), num_skills=1, image_size=0)),
    ("model", lambda: moe.stage_classifier_apply(None, np.zeros((1, 8, 8, 3), np.float32),
                                                 np.zeros(1, np.int32))),
    ("size", lambda: moe.stage_preprocess(np.zeros((1, 8, 8, 3), np.uint8), size=0)),
    ("frames_uint8", lambda: moe.stage_preprocess([[1, 2, 3]])),
    ("episodes", lambda: moe.fit_stage_expert("not episodes", key=jax.random.key(0))),
    ("episodes", lambda: moe.fit_stage_expert(_tiny_episodes(frames=False), key=jax.random.key(0))),
    ("key", lambda: moe.fit_stage_expert(_tiny_episodes(), key=None)),
    ("image_size", lambda: moe.fit_stage_expert(_tiny_episodes(), key=jax.random.key(0), image_size=1.5)),
    ("epochs", lambda: moe.fit_stage_expert(_tiny_episodes(), key=jax.random.key(0), epochs=0)),
    ("batch_size", lambda: moe.fit_stage_expert(_tiny_episodes(), key=jax.random.key(0), batch_size=0)),
    ("learning_rate", lambda: moe.fit_stage_expert(_tiny_episodes(), key=jax.random.key(0),
                                                   learning_rate=-1.0)),
    (r"episodes\.skill", lambda: moe.fit_stage_expert(_tiny_episodes(skill=1), key=jax.random.key(0))),
    ("expert", lambda: moe.stage_expert_detect(None, _tiny_episodes())),
    ("bank_episodes", lambda: moe.fit_visual_knn(_tiny_episodes(frames=False), _tiny_episodes(),
                                                 _StubBackbone())),
    ("calib_episodes", lambda: moe.fit_visual_knn(_tiny_episodes(), None, _StubBackbone())),
    ("backbone", lambda: moe.fit_visual_knn(_tiny_episodes(), _tiny_episodes(), None)),
    ("k", lambda: moe.fit_visual_knn(_tiny_episodes(), _tiny_episodes(), _StubBackbone(), k=0)),
    ("top_images", lambda: moe.fit_visual_knn(_tiny_episodes(), _tiny_episodes(), _StubBackbone(),
                                              top_images=2.0)),
    ("refine", lambda: moe.fit_visual_knn(_tiny_episodes(), _tiny_episodes(), _StubBackbone(), refine=-1)),
    ("threshold_quantile", lambda: moe.fit_visual_knn(_tiny_episodes(), _tiny_episodes(), _StubBackbone(),
                                                      threshold_quantile=1.5)),
    ("alpha", lambda: moe.fit_visual_knn(_tiny_episodes(), _tiny_episodes(), _StubBackbone(), alpha=-1.0)),
    ("batch_size", lambda: moe.fit_visual_knn(_tiny_episodes(), _tiny_episodes(), _StubBackbone(),
                                              batch_size=0)),
    ("model", lambda: moe.visual_knn_detect(None, _StubBackbone(), _tiny_episodes())),
])
def test_bad_arguments_name_the_argument(argname, call):
    with pytest.raises(ValueError, match=rf"^{argname}(?!\w)"):
        call()


def test_numpy_integers_are_accepted_and_the_confidence_is_eq_5():
    gate, hist = _train(epochs=np.int64(2), batch_size=np.int32(2), hidden=np.int64(4))
    assert len(hist["val_loss"]) == 2 and gate.hidden == 4 and type(gate.hidden) is int
    model = moe.stage_classifier_init(jax.random.key(0), num_skills=np.int64(2), widths=(np.int32(4),))
    assert model.num_skills == 2 and model.widths == (4,)
    # Eq. 5 of seed 002 with its own sigma(x) = 1 / (1 + e^x), case by case, in float64.
    from ivadjax._confidence import confidence
    from ivadjax.gmm import gmr_confidence

    eps, alpha = np.array([0.0, 0.4, 1.0, 1.7, 5.0]), 3.0
    paper_sigma = lambda x: 1.0 / (1.0 + np.exp(x))  # noqa: E731
    ref = np.where(eps > 1, paper_sigma(-alpha * (eps - 1)), paper_sigma(alpha * (eps - 1)))
    np.testing.assert_allclose(np.asarray(confidence(jnp.asarray(eps), alpha)), ref, rtol=1e-6)
    np.testing.assert_allclose(ref[2], 0.5)  # 0.5 at the threshold, rising away from it
    assert gmr_confidence is confidence


def test_gate_learns_a_threshold_per_group():
    """Input a's normal frames reach eps 1.8 in group 1 but only 0.9 in group 0: the
    learned scale of group 1 rises above that of group 0."""
    eps, label, phase, skill = synthetic(0)
    eps = eps.copy()
    groups = np.zeros(eps.shape, np.int32)
    groups[:, 30:, 0] = 1
    eps[:, :30, 0] /= 2.0  # group 0 of input a is calibrated as it is
    gate, _ = moe.train_gate(eps, label, phase, skill, key=jax.random.key(0),
                             expert_names=("a", "b"), num_skills=1, epochs=120,
                             groups=groups, num_groups=(2, 1), alpha_index=(0, 1))
    cal = moe.gate_calibration(gate)
    assert len(cal["a"]["threshold_scale"]) == 2 and len(cal["b"]["threshold_scale"]) == 1
    assert cal["a"]["threshold_scale"][1] > cal["a"]["threshold_scale"][0] + 0.2
    with pytest.raises(ValueError, match="groups of input"):
        moe.gate_predict(gate, eps, phase, skill, groups=groups + 1)
    # online, frame by frame with the groups, as on the whole episode
    whole = np.asarray(moe.gate_predict(gate, eps[:1], phase[:1], skill[:1], groups[:1]).prob)
    state = moe.gate_stream_init(gate)
    for t in range(eps.shape[1]):
        state, p, _ = moe.gate_stream_step(gate, state, eps[0, t], phase[0, t], 0, groups[0, t])
        assert abs(float(p) - whole[0, t]) < 1e-5


def test_gate_calibration_selects_without_indexing():
    """The per-frame threshold scale and the shared slopes are selected by masked sums,
    equal to indexing in value and gradient, and the loss's gradient holds no
    scatter-add (XLA:GPU runs one into the few E x G cells as contended atomics)."""
    from ivadjax.moe import _gate as G

    rng = np.random.default_rng(3)
    eps = jnp.asarray(rng.gamma(2.0, 0.5, (3, 7, 3)), jnp.float32)
    group = jnp.asarray(rng.integers(0, 4, (3, 7, 3)), jnp.int32)
    log_scale = jnp.asarray(rng.normal(0.0, 0.3, (3, 4)), jnp.float32)
    log_alpha = jnp.asarray(rng.normal(0.5, 0.2, (2,)), jnp.float32)
    alpha_index = (0, 1, 0)

    def by_indexing(ls, la):  # the formula, written with gathers
        x = jnp.maximum(eps, 0.0) * jnp.exp(-ls[jnp.arange(3), group])
        a = jnp.exp(la[jnp.asarray(alpha_index)])
        return x, jax.nn.sigmoid(a * (x - 1.0)), jax.nn.sigmoid(a * jnp.abs(x - 1.0))

    def loss(f):
        return lambda ls, la: sum(jnp.sum(o * w) for o, w in zip(f(ls, la), (1.0, 2.0, -0.5)))

    ours = lambda ls, la: G._calibrate(eps, group, ls, la, alpha_index)  # noqa: E731
    for a, b in zip(ours(log_scale, log_alpha), by_indexing(log_scale, log_alpha)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    g_ours = jax.grad(loss(ours), argnums=(0, 1))(log_scale, log_alpha)
    g_ref = jax.grad(loss(by_indexing), argnums=(0, 1))(log_scale, log_alpha)
    for a, b in zip(g_ours, g_ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    assert "scatter" in str(jax.make_jaxpr(jax.grad(loss(by_indexing)))(log_scale, log_alpha))
    eps_in, label, phase, skill = _EPS_IN
    su = G._setup(eps_in, label, phase, skill, np.zeros(np.shape(eps_in), np.int32), (3, 1),
                  (0, 0), expert_names=["a", "b"], num_skills=1, epochs=1, batch_size=4,
                  val_fraction=0.25, patience=1, hidden=4, kernel=2, layers=1, early_frames=3)
    params = G._init_params(jax.random.key(0), su.net, 2, 3, 1, 1, 2.0)
    hyper = {"early_weight": 2.0, "pos_weight": 1.0, "pre_onset_weight": 1.0,
             "smooth_weight": 1.0}
    grad = jax.make_jaxpr(jax.grad(lambda p: G._gate_loss(p, su.data, jnp.arange(4), su.static,
                                                           hyper)))(params)
    assert "scatter" not in str(grad)


def test_calibration_parameters_get_no_weight_decay():
    from ivadjax._trainer import make_optimizer
    from ivadjax.moe._gate import _decay_mask

    params = {"net": {"w": jnp.ones(3)}, "log_scale": jnp.ones((2, 1)), "log_alpha": jnp.ones(2)}
    opt = make_optimizer(0.1, 1.0, _decay_mask)
    zero = jax.tree.map(jnp.zeros_like, params)
    upd, _ = opt.update(zero, opt.init(params), params)
    assert float(jnp.abs(upd["net"]["w"]).max()) > 0  # decayed
    assert float(jnp.abs(upd["log_scale"]).max()) == 0 and float(jnp.abs(upd["log_alpha"]).max()) == 0


def test_gate_sweep_equals_sequential_training():
    eps, label, phase, skill = synthetic(3, b=16, t=30)
    kw = dict(expert_names=("a", "b"), num_skills=1, epochs=6, batch_size=4)
    points = [dict(key=jax.random.key(1), learning_rate=1e-2, init_alpha=2.0, early_weight=3.0),
              dict(key=jax.random.key(2), learning_rate=3e-2, init_alpha=1.0, early_weight=1.0),
              dict(key=jax.random.key(1), learning_rate=3e-3, init_alpha=4.0, early_weight=10.0,
                   smooth_weight=2.0)]
    swept = moe.train_gate_sweep(eps, label, phase, skill, points=points, **kw)
    for pt, (g_sw, h_sw) in zip(points, swept):
        g_seq, h_seq = moe.train_gate(eps, label, phase, skill, **kw, **pt)
        # float32: under vmap XLA may sum in another order, and Adam's division by the
        # gradient's running scale magnifies the last bits of near-zero gradients
        for a, b in zip(jax.tree.leaves(g_sw.params), jax.tree.leaves(g_seq.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=2e-5)
        np.testing.assert_allclose(h_sw["val_loss"], h_seq["val_loss"], rtol=2e-5)
        assert h_sw["best_epoch"] == h_seq["best_epoch"]
    with pytest.raises(ValueError, match="change the program"):
        moe.train_gate_sweep(eps, label, phase, skill, points=[dict(hidden=8)], key=points[0]["key"],
                             **kw)


def test_gate_training_resumes_after_an_interruption(tmp_path):
    eps, label, phase, skill = synthetic(4, b=12, t=30)
    kw = dict(key=jax.random.key(0), expert_names=("a", "b"), num_skills=1, epochs=8,
              batch_size=4, patience=50)
    full, h_full = moe.train_gate(eps, label, phase, skill, **kw)
    ckpt = str(tmp_path / "ckpt")
    import ivadjax._trainer as T

    real = T._run_epoch
    calls = {"n": 0}

    def failing(*a, **k):  # the machine goes away during epoch 6
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return real(*a, **k)

    T._run_epoch = failing
    try:
        with pytest.raises(KeyboardInterrupt):
            moe.train_gate(eps, label, phase, skill, checkpoint_dir=ckpt, **kw)
    finally:
        T._run_epoch = real
    resumed, h_res = moe.train_gate(eps, label, phase, skill, checkpoint_dir=ckpt, **kw)
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert h_full["val_loss"] == h_res["val_loss"]


def test_causal_conv_equals_flax_conv_with_the_same_parameters():
    """The gate's matmul-form causal convolution is nn.Conv with left padding and
    dilation: same parameter tree, same initial values, same outputs."""
    import flax.linen as nn
    from ivadjax.moe._gate_net import _CausalConv

    x = jax.random.normal(jax.random.key(0), (3, 20, 5))
    for k, d in ((4, 1), (4, 4), (2, 3)):
        ref = nn.Conv(7, (k,), kernel_dilation=(d,), padding=(((k - 1) * d, 0),))
        mine = _CausalConv(7, k, d)
        p_ref, p_mine = ref.init(jax.random.key(1), x), mine.init(jax.random.key(1), x)
        assert jax.tree.structure(p_ref) == jax.tree.structure(p_mine)
        for a, b in zip(jax.tree.leaves(p_ref), jax.tree.leaves(p_mine)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_allclose(np.asarray(mine.apply(p_ref, x)), np.asarray(ref.apply(p_ref, x)),
                                   rtol=1e-5, atol=1e-5)

"""Frame-wise/event metrics and the majority filter against direct definitions."""

import math

import numpy as np
import pytest
from sklearn.metrics import accuracy_score, f1_score, precision_score, recall_score

from ivadjax.eval import detection_runs, frame_metrics, majority_filter


def test_frame_scores_equal_sklearn():
    rng = np.random.default_rng(0)
    label = rng.random((6, 50)) < 0.3
    pred = rng.random((6, 50)) < 0.4
    m = frame_metrics(pred, label, dt=0.1)
    y, p = label.ravel(), pred.ravel()
    assert m["accuracy"] == pytest.approx(accuracy_score(y, p))
    assert m["precision"] == pytest.approx(precision_score(y, p))
    assert m["recall"] == pytest.approx(recall_score(y, p))
    assert m["f1"] == pytest.approx(f1_score(y, p))


def test_event_f1_at_50_and_delay_hand_case():
    t = 20
    label = np.zeros((4, t), bool); pred = np.zeros((4, t), bool)
    label[0, 10:20] = True; pred[0, 8:20] = True     # IoU 10/12 -> TP, delay -2 frames
    label[1, 5:15] = True; pred[1, 12:15] = True     # IoU 3/10 -> FN and FP, delay +7
    label[2, 0:10] = True                            # missed -> FN
    pred[3, 3] = True                                # normal episode alarm -> FP
    m = frame_metrics(pred, label, dt=0.5)
    assert m["f1_at_50"] == pytest.approx(2 * 1 / (2 * 1 + 2 + 2))
    assert m["delay"] == pytest.approx(((8 - 10) + (12 - 5)) / 2 * 0.5)
    assert (m["anomalous"], m["detected"], m["missed"], m["false_alarms"]) == (3, 2, 1, 1)


def _event_delay_reference(pred, label, dt):
    """Direct loop over the definition in ivadjax/eval/_frame_metrics.py."""
    delays, early = [], 0
    for p, lab in zip(pred, label):
        both = np.flatnonzero(p & lab)
        if both.size == 0:
            continue
        start = both[0]
        while start > 0 and p[start - 1]:
            start -= 1
        delays.append((start - np.flatnonzero(lab)[0]) * dt)
        early += int(np.flatnonzero(p)[0] < start)
    return (float(np.mean(delays)) if delays else math.nan), early


def test_event_delay_separates_false_alarms_from_early_detections():
    t = 30
    label = np.zeros((3, t), bool); pred = np.zeros((3, t), bool)
    label[0, 10:] = True; pred[0, 2:4] = True; pred[0, 12:] = True   # false alarm, then +2
    label[1, 10:] = True; pred[1, 6:] = True                         # early run into it: -4
    label[2, 10:20] = True; pred[2, 1] = True                        # alarm only before it
    m = frame_metrics(pred, label, dt=0.1)
    assert m["delay"] == pytest.approx(((2 - 10) + (6 - 10) + (1 - 10)) / 3 * 0.1)
    assert m["event_delay"] == pytest.approx(((12 - 10) + (6 - 10)) / 2 * 0.1)
    assert m["early_false_alarms"] == 1
    rng = np.random.default_rng(3)
    label = np.zeros((40, 60), bool)
    for i, (a, b) in enumerate(rng.integers(0, 60, (40, 2))):
        label[i, min(a, b):max(a, b) + 1] = i % 4 != 0                # some normal episodes
    pred = np.asarray(majority_filter(rng.random((40, 60)) < 0.3, 3))
    m = frame_metrics(pred, label, dt=0.02)
    ref_delay, ref_early = _event_delay_reference(pred, label, 0.02)
    assert m["event_delay"] == pytest.approx(ref_delay)
    assert m["early_false_alarms"] == ref_early


def test_delay_nan_when_nothing_detected_and_bad_input():
    label = np.zeros((2, 5), bool); label[0, 2:] = True
    m = frame_metrics(np.zeros((2, 5), bool), label, dt=0.1)
    assert math.isnan(m["delay"]) and math.isnan(m["event_delay"]) and m["detected"] == 0
    with pytest.raises(ValueError, match="same shape"):
        frame_metrics(np.zeros((2, 4), bool), label, dt=0.1)
    with pytest.raises(ValueError, match="dt must be"):
        frame_metrics(label, label, dt=0.0)
    with pytest.raises(ValueError, match="boolean"):
        frame_metrics(label * 2, label, dt=0.1)


def _majority_reference(p, window, causal):
    out = np.zeros_like(p)
    t = p.shape[-1]
    for i in range(t):
        lo, hi = (max(i - window + 1, 0), i + 1) if causal else \
            (max(i - window // 2, 0), min(i - window // 2 + window, t))
        out[..., i] = 2 * p[..., lo:hi].sum(-1) > (hi - lo)
    return out


@pytest.mark.parametrize("window", [1, 3, 8])
@pytest.mark.parametrize("causal", [False, True])
def test_majority_filter_matches_loop(window, causal):
    p = np.random.default_rng(window).random((3, 40)) < 0.5
    np.testing.assert_array_equal(majority_filter(p, window, causal=causal),
                                  _majority_reference(p, window, causal))


def test_majority_filter_compiles_once_for_every_window():
    from ivadjax.eval._frame_metrics import _majority

    p = np.random.default_rng(0).random((3, 37)) < 0.5  # a shape no other test uses
    before = _majority._cache_size()
    for w in (1, 2, 3, 5, 8, 16, 40):  # longer than the episode too
        np.testing.assert_array_equal(majority_filter(p, w, causal=True),
                                      _majority_reference(p, w, True))
    assert _majority._cache_size() - before == 1


def test_majority_filter_removes_blips_and_causal_uses_no_future():
    p = np.zeros(30, bool); p[5] = True; p[10:25] = True
    f = np.asarray(majority_filter(p, 8))
    assert not f[5] and f[12:22].all()
    q = p.copy(); q[20:] = ~q[20:]
    fc, qc = np.asarray(majority_filter(p, 8, causal=True)), np.asarray(majority_filter(q, 8, causal=True))
    np.testing.assert_array_equal(fc[:20], qc[:20])
    with pytest.raises(ValueError, match="window must be"):
        majority_filter(p, 0)


def test_degenerate_inputs_are_named():
    from ivadjax.eval import frame_metrics, majority_filter

    with pytest.raises(ValueError, match=r"pred must be boolean \(or 0/1\)"):
        majority_filter(np.array([0.1, 0.2, 0.1, 0.3]))  # probabilities, not decisions
    with pytest.raises(ValueError, match="at least one frame"):
        majority_filter(np.zeros((2, 0), bool))
    with pytest.raises(ValueError, match="at least one episode and frame"):
        frame_metrics(np.zeros((0, 5), bool), np.zeros((0, 5), bool), dt=0.1)
    # numpy scalars are numbers of seconds too
    m = frame_metrics(np.array([1, 1, 0]), np.array([0, 1, 1]), dt=np.float32(0.1))
    assert m["f1"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="dt must be a positive number"):
        frame_metrics(np.array([1]), np.array([1]), dt=True)


def test_detection_runs_match_a_loop_and_give_the_event_delay():
    rng = np.random.default_rng(3)
    label = np.zeros((40, 30), bool)
    for b in range(30):  # the last 10 episodes stay normal
        s = rng.integers(0, 25)
        label[b, s:s + rng.integers(1, 10)] = True
    pred = rng.random((40, 30)) < 0.35
    runs = detection_runs(pred, label)
    for b in range(40):
        both = np.flatnonzero(pred[b] & label[b])
        first_label = np.flatnonzero(label[b])[0] if label[b].any() else -1
        assert runs["first_label"][b] == first_label
        assert runs["first_alarm"][b] == (np.flatnonzero(pred[b])[0] if pred[b].any() else -1)
        assert runs["hit"][b] == (both.size > 0)
        start = -1
        if both.size:  # walk back from the first alarmed label frame
            start = both[0]
            while start > 0 and pred[b, start - 1]:
                start -= 1
        assert runs["run_start"][b] == start
    hit = runs["hit"]
    delay = np.mean((runs["run_start"] - runs["first_label"])[hit]) * 0.02
    assert frame_metrics(pred, label, dt=0.02)["event_delay"] == pytest.approx(delay)
    with pytest.raises(ValueError, match="same shape"):
        detection_runs(pred, label[:, :5])

"""The ``patrol`` task (mobile camera, hazards) and seed 001's study on it."""

import jax
import numpy as np
import pytest

from ivadjax import sim
from ivadjax.sim import _patrol as P
from ivadjax.sim import _patrol_rollout as R

SIZE = 64


@pytest.fixture(scope="module")
def task():
    return sim.patrol_task("same", image_size=SIZE, frame_every=160)  # 5 frames a patrol


@pytest.fixture(scope="module")
def shifted():
    return sim.patrol_task("shifted", image_size=SIZE, frame_every=160)


@pytest.fixture(scope="module")
def every_hazard(task):
    return sim.patrol_rollout(task, jax.random.key(0), 9, anomalies=task.anomaly_names)


def _draw(task, key, kind):
    ep, hz = R._sample_fn(task)(key[None], jax.random.fold_in(key, 1)[None], jax.numpy.array([kind]))
    return ({k: np.asarray(v)[0] for k, v in ep.items()}, {k: np.asarray(v)[0] for k, v in hz.items()})


def test_registered_with_names_and_taxonomy(task):
    assert {"patrol", "patrol_shifted"} <= set(sim.task_names())
    assert task.anomaly_names == ("none",) + P.HAZARDS
    assert P.HAZARDS == ("cables", "trash_bin", "box", "trolley", "liquid", "person", "shards", "fire")
    assert set(task.anomaly_taxonomy.values()) <= set(sim.TAXONOMY) | {"none"}
    with pytest.raises(ValueError, match="condition"):
        sim.patrol_task("rainy")
    with pytest.raises(ValueError, match="patrol task"):
        sim.patrol_rollout(sim.make_task("box_grasp"), jax.random.key(0), 1)


def test_episodes_shapes_labels_and_masks(every_hazard, task):
    e = every_hazard
    B, Tf = 9, len(e.frame_index)
    assert e.frames.shape == (B, Tf, SIZE, SIZE, 3) and e.frames.dtype == np.uint8
    assert e.segmentation.shape == (B, Tf, SIZE, SIZE)
    assert e.features.shape == (B, task.num_frames, 3) and e.label.shape == (B, task.num_frames)
    assert e.segmentation_names == P.SEGMENTATION_CLASSES
    kinds = np.asarray(e.anomaly)
    assert sorted(kinds.tolist()) == list(range(9))
    seg = np.asarray(e.segmentation)
    label = np.asarray(e.label)[:, np.asarray(e.frame_index)]
    np.testing.assert_array_equal(label, R.frame_labels(seg) & (kinds[:, None] > 0))
    for b, k in enumerate(kinds):
        hazard_ids = set(np.unique(seg[b])) & set(range(P.HAZARD_CLASS0, len(P.SEGMENTATION_CLASSES)))
        # a patrol shows at most its own hazard class, a normal patrol none
        assert hazard_ids <= ({P.HAZARD_CLASS0 + k - 1} if k else set())
    assert label[kinds > 0].any()  # the hazards are seen
    onset = np.asarray(e.onset)
    assert (onset[kinds == 0] == -1).all()


def test_hazard_behind_a_wall_has_an_empty_mask(task):
    ep, hz = _draw(task, jax.random.key(3), 3)
    ep = dict(ep, route=np.int32(0))  # a box in the corridor, at x = 7 m
    hz = dict(hz, along=np.float32(0.6), lateral=np.float32(0.0))
    xy = R._hazard_anchor(ep, hz)[0]
    facing = np.array([[xy[0] - 2.0, xy[1], 0.0]])  # 2 m before it, facing it
    _, seen = R.render_patrol(task, ep, hz, 3, poses=facing)
    assert (seen >= P.HAZARD_CLASS0).sum() > 0
    # from room B, behind the corridor's south wall, looking north at the same box
    hidden = np.array([[xy[0], -2.5, np.pi / 2]])
    rgb, unseen = R.render_patrol(task, ep, hz, 3, poses=hidden)
    assert (unseen >= P.HAZARD_CLASS0).sum() == 0
    assert rgb.std() > 5  # the camera sees the wall, not nothing


def test_deterministic(task):
    a = sim.patrol_rollout(task, jax.random.key(5), 2)
    b = sim.patrol_rollout(task, jax.random.key(5), 2)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.segmentation, b.segmentation)
    np.testing.assert_array_equal(np.asarray(a.features), np.asarray(b.features))
    c = sim.patrol_rollout(task, jax.random.key(6), 2)
    assert not np.array_equal(a.frames, c.frames)


def test_conditions_differ_only_in_lights_and_moved_furniture(task, shifted):
    key = jax.random.key(11)
    (ea, ha), (eb, hb) = _draw(task, key, 4), _draw(shifted, key, 4)
    for k in ha:
        np.testing.assert_array_equal(ha[k], hb[k])  # the same hazard
    for k in ("route", "start", "end", "lateral", "wobble", "height"):
        np.testing.assert_array_equal(ea[k], eb[k])  # the same patrol
    assert not np.allclose(ea["light_scale"], eb["light_scale"])
    assert not np.allclose(ea["tint"], eb["tint"])
    moved = np.abs(eb["furniture"] - ea["furniture"]).max(axis=1) > 0.1
    assert [P.FURNITURE[i] for i in np.flatnonzero(moved)] == [
        n for n in P.FURNITURE if n in P.SHIFT_FURNITURE]
    a = sim.patrol_rollout(task, key, 2, anomalies=("none",))
    b = sim.patrol_rollout(shifted, key, 2, anomalies=("none",))
    np.testing.assert_array_equal(np.asarray(a.features), np.asarray(b.features))
    assert not np.array_equal(a.frames, b.frames)


def test_causal_mean_uses_only_the_past():
    from ivadjax.pipeline._patrol import causal_mean

    s = np.array([[1.0, 3.0, 5.0, 7.0]])
    np.testing.assert_allclose(causal_mean(s, 2), [[1.0, 2.0, 4.0, 6.0]])
    t = s.copy()
    t[0, 3] = 100.0  # a later frame changes nothing before it
    np.testing.assert_allclose(causal_mean(t, 3)[0, :3], causal_mean(s, 3)[0, :3])
    with pytest.raises(ValueError, match="window"):
        causal_mean(s, 0)


@pytest.mark.slow
def test_study_end_to_end(tmp_path):
    from ivadjax.pipeline import run_patrol_study

    m = run_patrol_study(str(tmp_path / "run"), sizes={"bank": 2, "validation": 9, "test": 9},
                         backbones={"resnet18": None}, ks=(2,), refine=(0, 3), image_size=64,
                         frame_every=160, timing_images=4, figures=1, log=lambda s: None)
    assert len(m["settings"]) == 3 and sum(bool(s.get("selected")) for s in m["settings"]) == 1
    for name in ("metrics.json", "table_same.md", "table_shifted.md", "table_settings.md",
                 "table_temporal.md", "table_search.md"):
        assert (tmp_path / "run" / name).is_file()


def test_stopped_study_leaves_no_temporary_folder(tmp_path, monkeypatch):
    """The study stopped in its first stage: no run folder, no temporary folder."""
    import os

    from ivadjax.pipeline import _patrol, run_patrol_study

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(_patrol, "_cached", stop)
    with pytest.raises(KeyboardInterrupt):
        run_patrol_study(str(tmp_path / "run"), sizes={"bank": 2, "validation": 9, "test": 9})
    assert os.listdir(tmp_path) == []

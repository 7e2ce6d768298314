"""Tests of ivadjax.sim: tasks, DMPs, labels, determinism, backends, frames, plots.

Simulations are short and few; the compiled helpers are shared through module-scoped
fixtures. Run with ``JAX_PLATFORMS=cpu MUJOCO_GL=egl``.
"""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")
pytest.importorskip("mujoco")

import jax.numpy as jnp  # noqa: E402

from ivadjax import sim  # noqa: E402
from ivadjax.sim import _box_grasp, _pour  # noqa: E402

BOX_KINDS = ("none", "missed_box", "locked_slide", "push_free", "pull_contact")
POUR_KINDS = ("none", "spill_overshoot", "spill_push", "empty")


def _by_kind(ep, name):
    return np.flatnonzero(np.asarray(ep.anomaly) == ep.anomaly_names.index(name))


def _col(ep, name):
    return np.asarray(ep.features[..., ep.feature_index(name)])


@pytest.fixture(scope="module")
def box_task():
    return sim.make_task("box_grasp")


@pytest.fixture(scope="module")
def box_eps(box_task):
    # Two episodes of every kind, native backend.
    return sim.rollout(box_task, jax.random.PRNGKey(7), 10, anomalies=BOX_KINDS + BOX_KINDS, backend="native")


@pytest.fixture(scope="module")
def pour_eps():
    task = sim.make_task("pour")
    return sim.rollout(task, jax.random.PRNGKey(3), 4, anomalies=POUR_KINDS, backend="native")


# ---- tasks ---------------------------------------------------------------------------


def test_task_registry_and_names():
    assert set(sim.task_names()) == {"box_grasp", "pour"}
    for name, kinds in (("box_grasp", BOX_KINDS), ("pour", POUR_KINDS)):
        task = sim.make_task(name)
        assert task.anomaly_names == kinds and task.anomaly_names[0] == "none"
        assert len(task.skill_names) == 4
        tax = task.anomaly_taxonomy
        assert set(tax) == set(kinds) and tax["none"] == "none"
        assert all(tax[k] in sim.TAXONOMY for k in kinds[1:])
        assert task.num_frames == sum(task.skill_frames) > 100


def test_make_task_errors_list_choices():
    with pytest.raises(ValueError, match="box_grasp"):
        sim.make_task("boxgrasp")
    with pytest.raises(ValueError, match="image_size"):
        sim.make_task("box_grasp", image_sz=32)
    with pytest.raises(ValueError, match="timestep"):
        sim.make_task("box_grasp", substeps=3)
    with pytest.raises(ValueError, match="normal_fraction"):
        sim.make_task("pour", normal_fraction=1.5)
    with pytest.raises(ValueError, match="skill_durations"):
        sim.make_task("pour", skill_durations=(1.0, 1.0))
    with pytest.raises(ValueError, match="camera"):
        sim.make_task("pour", camera="top")
    task = sim.make_task("box_grasp", image_size=96, randomize=0.5)
    assert task.image_size == 96 and task.randomize == 0.5


# ---- DMP (eqs. 6-8) --------------------------------------------------------------------


def test_dmp_reproduces_demonstration_and_generalises():
    dt, n = 0.02, 80
    u = np.linspace(0.0, 1.0, n + 1)
    mj = 10 * u**3 - 15 * u**4 + 6 * u**5
    demo = np.stack([0.3 * mj + 0.05 * np.sin(np.pi * u) ** 2, -0.2 * mj], axis=-1).astype(np.float32)
    dmp = sim.fit_dmp(demo, dt, num_basis=20)
    traj = sim.integrate_dmp(dmp, demo[0], demo[-1], n + 1, dt)
    err = np.abs(np.asarray(traj.y) - demo).max()
    assert err < 0.01, err  # the demo spans 0.3 m
    # Phase of eq. 8 against its closed form, and a new goal is reached at the end.
    np.testing.assert_allclose(np.asarray(traj.s), np.exp(-dmp.a_s * np.arange(n + 1) * dt / dmp.tau), rtol=1e-4)
    goal = demo[-1] + np.array([0.05, 0.02], np.float32)
    moved = sim.integrate_dmp(dmp, demo[0], goal, 3 * n, dt)
    np.testing.assert_allclose(np.asarray(moved.y[-1]), goal, atol=2e-3)
    with pytest.raises(ValueError, match="demo"):
        sim.fit_dmp(demo[:2], dt)


def test_phase_is_normalised_per_skill(box_task):
    phase, skill = sim.phase_and_skill(box_task)
    assert phase.shape == skill.shape == (box_task.num_frames,)
    assert np.all((phase >= 0) & (phase <= 1 + 1e-6))
    for k in range(4):
        p = phase[skill == k]
        assert np.all(np.diff(p) > 0) and p[-1] == pytest.approx(1.0, abs=1e-5) and p[0] < 0.15


# ---- label rule --------------------------------------------------------------------------


def test_twin_label_rule_on_synthetic_channels():
    T = 20
    twin = np.zeros((T, 2), np.float32)
    truth = twin.copy()
    truth[8:12, 0] = 1.0  # differs beyond tol on frames 8..11
    truth[15, 1] = 0.05  # within tolerance
    tol = np.array([0.5, 0.1], np.float32)
    lab = np.asarray(sim.twin_labels(truth, twin, tol, 5, False))
    np.testing.assert_array_equal(np.flatnonzero(lab), np.arange(8, 12))
    lab = np.asarray(sim.twin_labels(truth, twin, tol, 5, True))
    np.testing.assert_array_equal(np.flatnonzero(lab), np.arange(8, T))
    # Differences before the onset do not count; no onset means no label.
    assert not np.asarray(sim.twin_labels(truth, twin, tol, 12, True)).any()
    assert not np.asarray(sim.twin_labels(truth, twin, tol, -1, True)).any()


# ---- rollout: shapes, names, errors --------------------------------------------------------


def test_rollout_shapes_and_finiteness(box_task, box_eps):
    ep = box_eps
    B, T, F = 10, box_task.num_frames, len(box_task.feature_names)
    assert ep.features.shape == (B, T, F) and ep.features.dtype == jnp.float32
    assert ep.phase.shape == ep.skill.shape == ep.label.shape == (B, T)
    assert ep.label.dtype == jnp.bool_ and ep.anomaly.shape == (B,)
    assert np.isfinite(np.asarray(ep.features)).all()
    assert ep.feature_names == box_task.feature_names and ep.anomaly_names == BOX_KINDS
    assert ep.anomaly_taxonomy == tuple(box_task.anomaly_taxonomy[k] for k in BOX_KINDS)
    assert ep.dt == box_task.control_dt and ep.frames is None
    np.testing.assert_array_equal(np.bincount(np.asarray(ep.anomaly), minlength=5), [2] * 5)


def test_rollout_argument_errors(box_task):
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="missed_box"):
        sim.rollout(box_task, key, 2, anomalies=("spill_push",))
    with pytest.raises(ValueError, match="num_episodes"):
        sim.rollout(box_task, key, 0)
    with pytest.raises(ValueError, match="native"):
        sim.rollout(box_task, key, 2, backend="warp")
    with pytest.raises(ValueError, match="task"):
        sim.rollout("box_grasp", key, 2)
    with pytest.raises(ValueError, match="chunk_size"):
        sim.rollout(box_task, key, 2, chunk_size=0)


def test_default_mix_and_single_kind(box_task):
    from ivadjax.sim._rollout import _assign_kinds

    kinds = _assign_kinds(box_task, jax.random.PRNGKey(1), 100, None)
    counts = np.bincount(kinds, minlength=5)
    assert counts[0] == 50 and np.all(counts[1:] == 50 // 4 + np.array([1, 1, 0, 0]))
    only = _assign_kinds(box_task, jax.random.PRNGKey(1), 7, ("push_free",))
    assert np.all(only == BOX_KINDS.index("push_free"))


# ---- labels per anomaly kind (box_grasp) ------------------------------------------------------


def test_normal_episodes_unlabelled_and_varied(box_eps):
    ep = box_eps
    normal = _by_kind(ep, "none")
    assert not np.asarray(ep.label)[normal].any()
    assert np.all(np.asarray(ep.onset)[normal] == -1)
    # Randomisation: the two normal episodes differ, but both press on the ledge.
    x = np.asarray(ep.features)[normal]
    assert np.abs(x[0] - x[1]).max() > 1e-3
    push = np.asarray(ep.skill[0]) == 1
    assert np.all(_col(ep, "force_z")[normal][:, push].min(axis=1) < -8.0)


@pytest.mark.parametrize("kind", BOX_KINDS[1:])
def test_box_labels_start_after_onset_and_respect_persistence(box_eps, kind):
    ep = box_eps
    T = ep.num_steps
    persistent = kind in ("missed_box", "locked_slide")  # as documented in docs/sim.md
    for i in _by_kind(ep, kind):
        lab = np.asarray(ep.label[i])
        onset = int(ep.onset[i])
        assert onset >= 0 and lab.any(), (kind, i)
        first = int(np.argmax(lab))
        assert first >= onset
        run = np.flatnonzero(lab)
        assert np.all(np.diff(run) == 1)  # one contiguous interval
        if persistent:
            assert run[-1] == T - 1
        else:
            assert run[-1] < T - 1 and lab.sum() < T // 2


def test_box_anomalies_show_in_signals(box_eps):
    ep = box_eps
    fz, ez = _col(ep, "force_z"), _col(ep, "ee_z")
    normal = _by_kind(ep, "none")
    skill = np.asarray(ep.skill[0])
    # missed_box: no contact force ever builds up (only the tool weight, ~2.5 N, and noise).
    for i in _by_kind(ep, "missed_box"):
        assert fz[i].min() > 0.5 and fz[normal].min() < -8.0
        # ... and the first labelled frame is where the normal twins touch the ledge.
        assert skill[int(np.argmax(np.asarray(ep.label[i])))] == 1
    # locked_slide: after the onset the gripper stays higher than in normal episodes.
    for i in _by_kind(ep, "locked_slide"):
        after = np.arange(int(ep.onset[i]) + 25, ep.num_steps)
        assert ez[i, after].mean() > ez[normal][:, after].mean() + 0.01
    # push_free: labelled during the approach, in free space (no contact force).
    for i in _by_kind(ep, "push_free"):
        lab = np.asarray(ep.label[i])
        assert np.all(skill[lab] <= 1)
    # pull_contact: the pull acts on the sensor body, so the wrist force leaves the normal
    # band while labelled (the hand's force must balance the pull as well as the contact).
    for i in _by_kind(ep, "pull_contact"):
        lab = np.asarray(ep.label[i])
        assert np.abs(fz[i, lab] - fz[normal][:, lab].mean(axis=0)).max() > 8.0


# ---- determinism and chunking -------------------------------------------------------------------


def test_same_key_bit_identical_and_chunking_invariant(box_task, box_eps):
    again = sim.rollout(box_task, jax.random.PRNGKey(7), 10, anomalies=BOX_KINDS + BOX_KINDS, backend="native")
    for name in ("features", "label", "anomaly", "phase", "skill", "onset"):
        np.testing.assert_array_equal(np.asarray(getattr(again, name)), np.asarray(getattr(box_eps, name)), err_msg=name)
    # Another chunk size runs other compiled shapes: equal up to float32 rounding.
    chunked = sim.rollout(box_task, jax.random.PRNGKey(7), 10, anomalies=BOX_KINDS + BOX_KINDS, backend="native", chunk_size=5)
    np.testing.assert_allclose(np.asarray(chunked.features), np.asarray(box_eps.features), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(chunked.label), np.asarray(box_eps.label))
    other = sim.rollout(box_task, jax.random.PRNGKey(8), 10, anomalies=BOX_KINDS + BOX_KINDS, backend="native", chunk_size=5)
    assert np.abs(np.asarray(other.features) - np.asarray(box_eps.features)).max() > 1e-3


def test_jitted_helpers_compile_once_per_task(box_task, box_eps):
    from ivadjax.sim import _rollout

    fns = [_rollout._plan_fn(box_task), _rollout._observe_fn(box_task), _rollout._finish_fn(box_task)]
    if not all(hasattr(f, "_cache_size") for f in fns):
        pytest.skip("this jax version does not expose jit cache sizes")
    before = [f._cache_size() for f in fns]
    sim.rollout(box_task, jax.random.PRNGKey(5), 3, backend="native")
    sim.rollout(box_task, jax.random.PRNGKey(6), 13, anomalies=("push_free",), backend="native")
    assert [f._cache_size() for f in fns] == before


# ---- backends agree --------------------------------------------------------------------------


def test_mjx_and_native_backends_agree(box_task):
    key = jax.random.PRNGKey(11)
    native = sim.rollout(box_task, key, 5, anomalies=BOX_KINDS, backend="native")
    mjx = sim.rollout(box_task, key, 5, anomalies=BOX_KINDS, backend="mjx")
    np.testing.assert_array_equal(np.asarray(native.anomaly), np.asarray(mjx.anomaly))
    a, b = np.asarray(native.features), np.asarray(mjx.features)
    assert np.isfinite(b).all()
    pose = [native.feature_index(n) for n in ("ee_x", "ee_y", "ee_z", "slide", "dist_contact")]
    assert np.abs(a[..., pose] - b[..., pose]).max() < 2e-3
    assert np.abs(a[..., native.feature_index("ee_pitch")] - b[..., native.feature_index("ee_pitch")]).max() < 0.01
    force = [native.feature_index(n) for n in ("force_x", "force_y", "force_z")]
    assert np.abs(a[..., force] - b[..., force]).mean() < 0.1
    agree = (np.asarray(native.label) == np.asarray(mjx.label)).mean()
    assert agree > 0.98, agree
    assert np.asarray(mjx.label).sum() > 100


# ---- pour --------------------------------------------------------------------------------


def test_pour_episodes_and_labels(pour_eps):
    ep = pour_eps
    T = ep.num_steps
    assert ep.features.shape == (4, T, len(_pour.FEATURES))
    assert np.isfinite(np.asarray(ep.features)).all()
    lab, onset = np.asarray(ep.label), np.asarray(ep.onset)
    normal = _by_kind(ep, "none")[0]
    assert not lab[normal].any()
    for kind in POUR_KINDS[1:]:
        i = _by_kind(ep, kind)[0]
        run = np.flatnonzero(lab[i])
        # Persistent kinds by rule; spill_push because the spilled drops stay on the table.
        assert run.size and run[0] >= onset[i] and run[-1] == T - 1, kind
    # empty: the wrist feels no liquid weight while the container is upright (~2.6 N less).
    fz = _col(ep, "force_z")
    e = _by_kind(ep, "empty")[0]
    upright = np.asarray(ep.skill[0]) == 0
    assert fz[normal, upright].mean() - fz[e, upright].mean() > 1.0
    assert lab[e, 0]
    # spill_overshoot: the container pours from beyond the cup (goals 10-16 cm further).
    x = _col(ep, "ee_x")
    o = _by_kind(ep, "spill_overshoot")[0]
    pouring = np.asarray(ep.skill[0]) == 2
    assert x[o, pouring].mean() > x[normal, pouring].mean() + 0.07


@pytest.mark.slow
def test_pour_mjx_agrees_with_native():
    task = sim.make_task("pour")
    key = jax.random.PRNGKey(3)
    native = sim.rollout(task, key, 4, anomalies=POUR_KINDS, backend="native")
    mjx = sim.rollout(task, key, 4, anomalies=POUR_KINDS, backend="mjx")
    a, b = np.asarray(native.features), np.asarray(mjx.features)
    assert np.isfinite(b).all()
    assert np.abs(a[..., :4] - b[..., :4]).max() < 0.01
    assert (np.asarray(native.label) == np.asarray(mjx.label)).mean() > 0.97


# ---- frames ----------------------------------------------------------------------------------


def test_rendered_frames_and_segmentation():
    task = sim.make_task("box_grasp", image_size=32, frame_every=10)
    ep = sim.rollout(task, jax.random.PRNGKey(2), 2, anomalies=("none", "missed_box"), segmentation=True)
    Tf = len(range(task.frame_every - 1, task.num_frames, task.frame_every))
    assert ep.frames.shape == (2, Tf, 32, 32, 3) and ep.frames.dtype == np.uint8
    assert ep.segmentation.shape == (2, Tf, 32, 32)
    np.testing.assert_array_equal(np.asarray(ep.frame_index), np.arange(9, task.num_frames, 10))
    assert set(np.unique(ep.segmentation)) <= set(range(len(task.segmentation_classes)))
    assert ep.segmentation_names == task.segmentation_classes
    robot = task.segmentation_classes.index("robot")
    assert (ep.segmentation == robot).any() and (ep.segmentation == task.segmentation_classes.index("object")).any()
    frames = ep.frames.astype(int)
    assert np.abs(frames[0, 0] - frames[0, -1]).max() > 30  # the gripper moved
    # The box stands elsewhere in the missed_box episode: the object masks differ.
    obj = ep.segmentation == task.segmentation_classes.index("object")
    assert (obj[0, 0] != obj[1, 0]).sum() > 5


# ---- plotting ---------------------------------------------------------------------------------


def test_plot_episode(box_eps, tmp_path):
    from ivadjax._types import ExpertOutput
    from ivadjax.eval import plot_episode

    ep = box_eps
    i = int(_by_kind(ep, "locked_slide")[0])
    conf = np.full(ep.label.shape, 0.6, np.float32)
    out = ExpertOutput(score=conf, eps=conf, pred=np.asarray(ep.label), conf=conf)
    path = tmp_path / "episode.png"
    fig = plot_episode(ep, i, outputs={"gmr": out}, path=str(path))
    assert path.stat().st_size > 5000
    assert len(fig.axes) == 3 and "locked_slide" in fig.axes[0].get_title()
    with pytest.raises(ValueError, match="index"):
        plot_episode(ep, 99)
    with pytest.raises(ValueError, match="shape"):
        plot_episode(ep, 0, outputs=ExpertOutput(conf[:1], conf[:1], conf[:1], conf[:1]))
    with pytest.raises(ValueError, match="feature"):
        plot_episode(ep, 0, features=["torque"])

"""Tests of ivadjax.sim: tasks and their registry, DMPs, labels, determinism, backends,
frames, plots.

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
from ivadjax.sim import _pour, _registry  # noqa: E402

BOX_KINDS = ("none", "missed_box", "locked_slide", "push_free", "pull_contact")
PACKAGED = {"box_grasp", "pour", "patrol", "patrol_shifted"}  # the registered tasks
POUR_KINDS = ("none", "spill_overshoot", "spill_push", "empty")


def _by_kind(ep, name):
    return np.flatnonzero(np.asarray(ep.anomaly) == ep.anomaly_names.index(name))


def _col(ep, name):
    return np.asarray(ep.features[..., ep.feature_index(name)])


def _durations(phase, skill, num_skills):
    """Frames per skill of one episode, read from its phase and skill rows: skill ``k``
    runs from its first frame to the first frame where its phase reaches 1 (the last
    skill is followed by a hold at phase 1)."""
    out = []
    for k in range(num_skills):
        idx = np.flatnonzero(skill == k)
        end = idx[np.argmax(phase[idx] >= 1.0 - 1e-6)]
        out.append(int(end - idx[0] + 1))
    return np.array(out)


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
    assert set(sim.task_names()) == PACKAGED
    for name, kinds in (("box_grasp", BOX_KINDS), ("pour", POUR_KINDS)):
        task = sim.make_task(name)
        assert task.anomaly_names == kinds and task.anomaly_names[0] == "none"
        assert len(task.skill_names) == 4
        tax = task.anomaly_taxonomy
        assert set(tax) == set(kinds) and tax["none"] == "none"
        assert all(tax[k] in sim.TAXONOMY for k in kinds[1:])
        # T is the longest possible execution: every skill at its longest (+20 %).
        assert task.num_frames == sum(hi for _, hi in task.skill_frame_range) > sum(task.skill_frames) > 100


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


@pytest.fixture
def registry(monkeypatch):
    """A private copy of the task registry, restored after the test."""
    monkeypatch.setattr(_registry, "_REGISTRY", dict(_registry._REGISTRY))
    return _registry._REGISTRY


def test_register_task_variant(registry):
    assert {"register_task", "TaskSpec"} <= set(sim.__all__)
    base = sim.make_task("box_grasp")
    assert isinstance(base.spec, sim.TaskSpec)
    spec = base.spec._replace(skill_durations=[2.0, 1.6, 1.0, 1.6])  # a list is stored as a tuple
    sim.register_task("box_grasp_slow", spec)
    assert set(sim.task_names()) == PACKAGED | {"box_grasp_slow"}
    slow = sim.make_task("box_grasp_slow", image_size=32)
    assert slow.skill_durations == (2.0, 1.6, 1.0, 1.6) and slow.skill_frames == (100, 80, 50, 80)
    assert slow.num_frames == 120 + 96 + 60 + 96  # the longest execution, each skill +20 %
    assert slow.anomaly_names == base.anomaly_names and slow != base and hash(slow) != hash(base)
    with pytest.raises(ValueError, match="overwrite=True"):
        sim.register_task("box_grasp_slow", spec)
    sim.register_task("box_grasp_slow", base.spec, overwrite=True)
    assert sim.make_task("box_grasp_slow").num_frames == base.num_frames
    assert slow.num_frames == 372  # a task made before the overwrite keeps its spec


@pytest.mark.slow
def test_registered_copy_reproduces_the_task(registry, box_task):
    # Another name and MJX chunk limit, the same behaviour: the same plans for the same keys.
    from ivadjax.sim import _rollout

    sim.register_task("box_copy", box_task.spec._replace(max_chunk=64))
    copy = sim.make_task("box_copy")
    assert copy != box_task and copy.num_frames == box_task.num_frames
    n = 64  # the native chunk size, so that the box task's compiled planner is reused
    keys = _rollout._stack_keys(jax.random.PRNGKey(4), n)
    args = (keys, keys, jnp.arange(n) % 5, jnp.arange(n) % 3 > 0)
    ours, _ = _rollout._plan_fn(copy)(*args)
    theirs, _ = _rollout._plan_fn(box_task)(*args)
    for name, a, b in zip(ours._fields, ours, theirs):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)


def _sim_imports(module: str) -> set:
    """ivadjax modules that ``ivadjax/sim/<module>.py`` imports (any import statement)."""
    import ast
    import pathlib

    tree = ast.parse((pathlib.Path(sim.__file__).parent / f"{module}.py").read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("ivadjax")}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ivadjax"):
            if node.module == "ivadjax.sim":
                out |= {f"ivadjax.sim.{a.name}" for a in node.names}
            else:
                out.add(node.module)
    return out


def test_task_modules_import_one_way():
    assert _sim_imports("_spec") == set()
    assert _sim_imports("_kit") <= {"ivadjax.sim._dmp", "ivadjax.sim._model"}
    for task in ("_box_grasp", "_pour"):
        assert _sim_imports(task) <= {"ivadjax.sim._spec", "ivadjax.sim._kit", "ivadjax.sim._dmp"}, task
    assert {"ivadjax.sim._box_grasp", "ivadjax.sim._pour"} <= _sim_imports("_registry")
    assert "ivadjax.sim._registry" not in _sim_imports("_rollout")


def test_numpy_integers_accepted(box_task):
    task = sim.make_task("box_grasp", image_size=np.int64(32), frame_every=np.int32(10), substeps=np.int64(5))
    assert task == sim.make_task("box_grasp", image_size=32, frame_every=10)
    assert type(task.image_size) is int and type(task.frame_every) is int and type(task.substeps) is int
    key = jax.random.PRNGKey(5)
    a = sim.rollout(box_task, key, np.int64(3), backend="native", chunk_size=np.int32(64), nthread=np.int64(1))
    b = sim.rollout(box_task, key, 3, backend="native")
    np.testing.assert_array_equal(np.asarray(a.features), np.asarray(b.features))
    np.testing.assert_array_equal(np.asarray(a.label), np.asarray(b.label))


def _bad_calls():
    key = jax.random.PRNGKey(0)
    box = lambda: sim.make_task("box_grasp")
    spec = lambda: sim.make_task("box_grasp").spec
    cases = {
        "key-int": ("key", lambda: sim.rollout(box(), 0, 2)),
        "key-shape": ("key", lambda: sim.rollout(box(), jnp.zeros(3, jnp.uint32), 2)),
        "key-batch": ("key", lambda: sim.rollout(box(), jax.random.split(jax.random.key(0), 2), 2)),
        "episodes-float": ("num_episodes", lambda: sim.rollout(box(), key, 2.0)),
        "episodes-bool": ("num_episodes", lambda: sim.rollout(box(), key, True)),
        "episodes-negative": ("num_episodes", lambda: sim.rollout(box(), key, np.int64(-1))),
        "anomaly-unknown": ("missed_box.*spill_push", lambda: sim.rollout(box(), key, 2, anomalies=("spill_push",))),
        "anomaly-empty": ("anomalies", lambda: sim.rollout(box(), key, 2, anomalies=())),
        "anomaly-not-names": ("anomalies", lambda: sim.rollout(box(), key, 2, anomalies=3)),
        "chunk_size": ("chunk_size", lambda: sim.rollout(box(), key, 2, chunk_size=1.5)),
        "nthread": ("nthread", lambda: sim.rollout(box(), key, 2, nthread=0)),
        "backend": ("backend.*native", lambda: sim.rollout(box(), key, 2, backend="warp")),
        "task-unknown": ("task name.*pour", lambda: sim.make_task("pouring")),
        "override-unknown": ("setting.*image_size", lambda: sim.make_task("box_grasp", imagesize=32)),
        "override-spec": ("setting", lambda: sim.make_task("box_grasp", spec=None)),
        "override-small": ("image_size", lambda: sim.make_task("box_grasp", image_size=8)),
        "override-float": ("image_size", lambda: sim.make_task("box_grasp", image_size=32.0)),
        "override-zero": ("frame_every", lambda: sim.make_task("box_grasp", frame_every=0)),
        "override-negative": ("randomize", lambda: sim.make_task("pour", randomize=-0.1)),
        "override-scale": ("anomaly_scale", lambda: sim.make_task("pour", anomaly_scale=0)),
        "override-type": ("control_dt", lambda: sim.make_task("pour", control_dt="fast")),
        "override-durations": ("skill_durations", lambda: sim.make_task("pour", skill_durations=(1.2, 1.2, 1.4, 0.05))),
        "override-jitter": ("duration_jitter", lambda: sim.make_task("box_grasp", duration_jitter=0.6)),
        "override-jitter-negative": ("duration_jitter", lambda: sim.make_task("box_grasp", duration_jitter=-0.1)),
        "override-jitter-randomize": ("duration_jitter", lambda: sim.make_task("box_grasp", randomize=3.0)),
        "register-jitter": ("duration_jitter", lambda: sim.register_task("mine", spec()._replace(duration_jitter=0.7))),
        "register-duplicate": ("already registered", lambda: sim.register_task("box_grasp", spec())),
        "register-name": ("name", lambda: sim.register_task("", spec())),
        "register-spec": ("spec", lambda: sim.register_task("mine", "box_grasp")),
        "register-lengths": ("noise_std", lambda: sim.register_task("mine", spec()._replace(noise_std=(0.1,)))),
        "register-taxonomy": ("anomaly_taxonomy", lambda: sim.register_task(
            "mine", spec()._replace(anomaly_taxonomy=("none", "logical", "spatial", "semantic", "semantic")))),
        "register-none": ("none", lambda: sim.register_task("mine", spec()._replace(
            anomaly_names=spec().anomaly_names[::-1]))),
        "register-callable": ("plan", lambda: sim.register_task("mine", spec()._replace(plan=None))),
    }
    return [pytest.param(match, call, id=name) for name, (match, call) in cases.items()]


@pytest.mark.parametrize("match, call", _bad_calls())
def test_bad_arguments_raise_value_error(registry, match, call):
    with pytest.raises(ValueError, match=match):
        call()
    assert set(registry) == PACKAGED  # a rejected spec is not registered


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
    phase, skill = sim.phase_and_skill(box_task)  # the nominal durations
    assert phase.shape == skill.shape == (box_task.num_frames,)
    assert np.all((phase >= 0) & (phase <= 1 + 1e-6))
    n = sum(box_task.skill_frames)
    for k in range(4):
        p = phase[:n][skill[:n] == k]
        assert len(p) == box_task.skill_frames[k]
        assert np.all(np.diff(p) > 0) and p[-1] == pytest.approx(1.0, abs=1e-5) and p[0] < 0.15
    # After the last skill the episode holds still: phase 1, the last skill.
    assert np.all(phase[n:] == 1.0) and np.all(skill[n:] == 3)
    # One episode's own durations, and a batch of them.
    frames = np.array([[60, 70, 35, 72], [84, 48, 48, 50]])
    ph, sk = sim.phase_and_skill(box_task, frames)
    assert ph.shape == sk.shape == (2, box_task.num_frames)
    for b in range(2):
        np.testing.assert_array_equal(_durations(ph[b], sk[b], 4), frames[b])
    np.testing.assert_array_equal(sim.phase_and_skill(box_task, frames[1])[1], sk[1])
    for bad in (np.array([60, 70, 35]), np.array([60.0, 70, 35, 72]), np.array([0, 70, 35, 72]),
                np.array([84, 72, 48, 73])):
        with pytest.raises(ValueError, match="skill_frames"):
            sim.phase_and_skill(box_task, bad)


def test_integrate_skills_chains_and_rescales_dmps():
    dt, n = 0.02, 40
    u = np.linspace(0.0, 1.0, n + 1)
    mj = 10 * u**3 - 15 * u**4 + 6 * u**5
    demos = [np.stack([0.2 * mj + 0.03 * np.sin(np.pi * u) ** 2, -0.1 * mj], -1).astype(np.float32),
             np.stack([0.2 + 0.1 * mj, -0.1 + 0.05 * mj], -1).astype(np.float32)]
    dmps = [sim.fit_dmp(d, dt) for d in demos]
    goals = np.stack([d[-1] for d in demos])
    # Nominal frames: the same as integrate_dmp per skill, chained, then a hold.
    ys = np.asarray(sim.integrate_skills(dmps, demos[0][0], goals, np.array([n, n]), 2 * n + 10, dt))
    first = sim.integrate_dmp(dmps[0], demos[0][0], goals[0], n + 1, dt).y
    second = sim.integrate_dmp(dmps[1], first[-1], goals[1], n + 1, dt).y
    ref = np.concatenate([np.asarray(first[1:]), np.asarray(second[1:])])
    np.testing.assert_allclose(ys[: 2 * n], ref, atol=1e-5)
    np.testing.assert_array_equal(ys[2 * n:], np.repeat(ys[2 * n - 1: 2 * n], 10, axis=0))
    # Twice the frames: the same path at half the speed (tau is the skill's duration).
    slow = np.asarray(sim.integrate_skills(dmps[:1], demos[0][0], goals[:1], np.array([2 * n]), 2 * n, dt))
    np.testing.assert_allclose(slow[1::2], ys[:n], atol=2e-3)
    assert np.abs(slow[1::2] - ys[:n]).max() < 0.1 * np.abs(ys[:n] - ys[:1]).max()
    with pytest.raises(ValueError, match="frames"):
        sim.integrate_skills(dmps, demos[0][0], goals, np.array([n]), 2 * n, dt)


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
    skill = np.asarray(ep.skill)  # each episode's own timing
    fz = _col(ep, "force_z")
    assert all(fz[i, skill[i] == 1].min() < -8.0 for i in normal)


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
    skill = np.asarray(ep.skill)  # [B, T]: each episode's own timing
    # missed_box: no contact force ever builds up (only the tool weight, ~2.5 N, and noise).
    for i in _by_kind(ep, "missed_box"):
        assert fz[i].min() > 0.5 and fz[normal].min() < -8.0
        # ... and the first labelled frame is where the normal twins touch the ledge.
        assert skill[i, int(np.argmax(np.asarray(ep.label[i])))] == 1
    # locked_slide: after the onset the gripper stays higher than in normal episodes.
    for i in _by_kind(ep, "locked_slide"):
        after = np.arange(int(ep.onset[i]) + 25, ep.num_steps)
        assert ez[i, after].mean() > ez[normal][:, after].mean() + 0.01
    # push_free: labelled during the approach, in free space (no contact force).
    for i in _by_kind(ep, "push_free"):
        lab = np.asarray(ep.label[i])
        assert np.all(skill[i, lab] <= 1)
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


def test_rollout_batches_equal_separate_rollouts(box_task, box_eps):
    # The batches share chunks (an episode's rows move within them): with the native
    # backend's fixed chunk size every episode is bit-identical to its own rollout call.
    alone = sim.rollout(box_task, jax.random.PRNGKey(8), 3, backend="native")
    both = sim.rollout_batches(box_task, {
        "small": (jax.random.PRNGKey(8), 3, None),
        "mixed": (jax.random.PRNGKey(7), 10, BOX_KINDS + BOX_KINDS)}, backend="native")
    assert list(both) == ["small", "mixed"]
    for got, want in ((both["small"], alone), (both["mixed"], box_eps)):
        assert got.num_episodes == want.num_episodes and got.anomaly_names == want.anomaly_names
        for name in ("features", "label", "anomaly", "phase", "skill", "onset"):
            assert isinstance(getattr(got, name), jax.Array), name
            np.testing.assert_array_equal(np.asarray(getattr(got, name)),
                                          np.asarray(getattr(want, name)), err_msg=name)


@pytest.mark.parametrize("batches, match", [
    ({}, "batches must map"),
    ({"a": (jax.random.PRNGKey(0), 2)}, r"batches\['a'\] must be"),
    ({"a": (jax.random.PRNGKey(0), 0, None)}, r"batches\['a'\] num_episodes"),
    ({"a": (jax.random.PRNGKey(0), 2, ("spill_push",))}, "missed_box"),
    ({"a": (jax.random.PRNGKey(0), 2, None), "b": (jax.random.key(1), 2, None)}, "one kind"),
])
def test_rollout_batches_errors(box_task, batches, match):
    with pytest.raises(ValueError, match=match):
        sim.rollout_batches(box_task, batches, backend="native")


def test_jitted_helpers_compile_once_per_task(box_task, box_eps):
    from ivadjax.sim import _rollout

    fns = [_rollout._plan_fn(box_task), _rollout._observe_fn(box_task), _rollout._finish_fn(box_task)]
    if not all(hasattr(f, "_cache_size") for f in fns):
        pytest.skip("this jax version does not expose jit cache sizes")
    before = [f._cache_size() for f in fns]
    sim.rollout(box_task, jax.random.PRNGKey(5), 3, backend="native")
    sim.rollout(box_task, jax.random.PRNGKey(6), 13, anomalies=("push_free",), backend="native")
    assert [f._cache_size() for f in fns] == before


# ---- timing: no timing prior (docs/sim.md, "Timing") ----------------------------------------

# Onset windows per timed anomaly kind, as documented: (first skill, fraction) to
# (last skill, fraction) of the episode's own skills.
ONSET_WINDOWS = {
    ("box_grasp", "locked_slide"): ((1, 0.1), (1, 0.5)),
    ("box_grasp", "push_free"): ((0, 0.1), (0, 0.65)),
    ("box_grasp", "pull_contact"): ((1, 0.55), (2, 0.5)),
    ("pour", "spill_overshoot"): ((1, 0.0), (1, 0.5)),
    ("pour", "spill_push"): ((2, 0.05), (2, 0.4)),
}
MIN_ONSET_PHASE_STD = 0.1  # documented: the phase at onset spreads at least this much


def _planned_timing(task, kind: str, n: int = 64, seed: int = 0):
    """Onsets ``[n]`` and skill frames ``[n, S]`` of ``n`` episodes of one kind, from the
    planner alone (no physics)."""
    from ivadjax.sim import _rollout

    return _rollout._planned_timing(task, kind, n, seed)


def test_skill_durations_vary_within_documented_range(box_task, box_eps):
    ep = box_eps
    phase, skill = np.asarray(ep.phase), np.asarray(ep.skill)
    nominal = np.array(box_task.skill_frames)
    frames = np.stack([_durations(phase[i], skill[i], 4) for i in range(len(phase))])  # [B, S]
    # Within +-20 % of the nominal durations (rounded to frames), the documented range.
    lo, hi = np.array(box_task.skill_frame_range).T
    np.testing.assert_array_equal(lo, np.round(0.8 * nominal))
    np.testing.assert_array_equal(hi, np.round(1.2 * nominal))
    assert np.all((frames >= lo) & (frames <= hi)), frames
    # Each skill's duration differs between episodes, independently of the others.
    assert all(len(np.unique(frames[:, k])) >= 5 for k in range(4)), frames
    assert np.abs(np.corrcoef(frames.T)[np.triu_indices(4, 1)]).max() < 0.95
    # The phase follows each episode's own durations; after the last skill it holds at 1
    # and so does the robot (the targets hold the last skill's end).
    ref_phase, ref_skill = sim.phase_and_skill(box_task, frames)
    np.testing.assert_allclose(phase, ref_phase, atol=1e-6)
    np.testing.assert_array_equal(skill, ref_skill)
    x = _col(ep, "ee_x")
    for i in range(len(phase)):
        end = frames[i].sum()
        assert np.all(phase[i, end:] == 1.0) and np.all(skill[i, end:] == 3)
        if box_task.num_frames - end >= 10:
            assert np.ptp(x[i, end + 5:]) < 5e-3  # still, up to noise (0.5 mm)


@pytest.mark.parametrize("task_name, kind", list(ONSET_WINDOWS))
def test_onsets_vary_within_documented_windows(task_name, kind):
    task = sim.make_task(task_name)
    onset, frames = _planned_timing(task, kind)
    phase, skill = sim.phase_and_skill(task, frames)
    rows = np.arange(len(onset))
    starts = np.cumsum(frames, axis=1) - frames
    k = skill[rows, onset]
    frac = (onset - starts[rows, k]) / frames[rows, k]  # fraction of its skill at the onset
    (k0, f0), (k1, f1) = ONSET_WINDOWS[(task_name, kind)]
    slack = 1.0 / frames[rows, k]  # onsets are whole frames
    after_first = (k > k0) | ((k == k0) & (frac >= f0 - slack))
    before_last = (k < k1) | ((k == k1) & (frac <= f1 + slack))
    assert np.all(after_first & before_last), (k, frac)
    on_phase = phase[rows, onset]
    assert len(np.unique(onset)) > 20 and on_phase.std() > MIN_ONSET_PHASE_STD, on_phase.std()
    # The onset frames are spread too, not only their phase (durations vary).
    assert onset.std() > 2.0


def test_onset_phase_carries_little_information(box_task):
    # End to end: 64 locked_slide episodes; the phase at Episodes.onset is spread.
    ep = sim.rollout(box_task, jax.random.PRNGKey(21), 64, anomalies=("locked_slide",), backend="native")
    onset = np.asarray(ep.onset)
    on_phase = np.asarray(ep.phase)[np.arange(64), onset]
    assert np.all(np.asarray(ep.skill)[np.arange(64), onset] == 1)
    assert on_phase.std() > MIN_ONSET_PHASE_STD, on_phase.std()
    lab = np.asarray(ep.label)
    assert lab.any(axis=1).all()  # every injected anomaly is labelled ...
    assert np.all(np.argmax(lab, axis=1) >= onset)  # ... from its onset on


def test_zero_jitter_gives_fixed_timing():
    from ivadjax.sim import _kit, _timing

    # randomize = 0 (nominal episodes) fixes the durations as well.
    nominal = sim.make_task("box_grasp", randomize=0.0)
    assert nominal.timing_jitter == 0.0 and nominal.num_frames == 230
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    drawn = jax.vmap(lambda k: _timing.sample_skill_frames(nominal, k))(keys)
    np.testing.assert_array_equal(np.asarray(drawn), np.tile(nominal.skill_frames, (8, 1)))
    # duration_jitter = 0, end to end through the planner.
    task = sim.make_task("box_grasp", duration_jitter=0.0)
    assert task.num_frames == sum(task.skill_frames) == 230
    onset, frames = _planned_timing(task, "locked_slide", n=16)
    np.testing.assert_array_equal(frames, np.tile(task.skill_frames, (16, 1)))
    _, skill = sim.phase_and_skill(task, frames)
    bounds = np.flatnonzero(np.diff(skill, axis=1).any(axis=0)) + 1
    np.testing.assert_array_equal(bounds, np.cumsum(task.skill_frames)[:-1])  # the same in every episode
    # The onset is drawn as before, on the nominal timeline (one window, other draws).
    from ivadjax.sim import _rollout

    an_keys = _rollout._stack_keys(jax.random.PRNGKey(1), 16)
    draws = jax.vmap(lambda k: _kit.uniform_draws(k, 8)[0])(an_keys)
    np.testing.assert_array_equal(onset, np.asarray(_kit.frame_in_skill(task, 1, 0.1, 0.5, draws)))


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
    assert ep.features.shape == (4, T, len(_pour.SPEC.feature_names))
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
    skill = np.asarray(ep.skill)  # each episode's own timing
    assert fz[normal, skill[normal] == 0].mean() - fz[e, skill[e] == 0].mean() > 1.0
    assert lab[e, 0]
    # spill_overshoot: the container pours from beyond the cup (goals 10-16 cm further).
    x = _col(ep, "ee_x")
    o = _by_kind(ep, "spill_overshoot")[0]
    assert x[o, skill[o] == 2].mean() > x[normal, skill[normal] == 2].mean() + 0.07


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
    # Through one simulation with another batch, each batch keeps its own frames.
    both = sim.rollout_batches(task, {"other": (jax.random.PRNGKey(3), 1, ("push_free",)),
                                      "same": (jax.random.PRNGKey(2), 2, ("none", "missed_box"))},
                               segmentation=True)
    assert both["other"].frames.shape == (1, Tf, 32, 32, 3)
    np.testing.assert_array_equal(both["same"].frames, ep.frames)
    np.testing.assert_array_equal(both["same"].segmentation, ep.segmentation)
    np.testing.assert_array_equal(np.asarray(both["same"].frame_index), np.asarray(ep.frame_index))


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


# ---- tools/sim_facts.py (the figures docs/sim.md quotes) ---------------------------------


def _sim_facts():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "sim_facts.py"
    spec = importlib.util.spec_from_file_location("sim_facts", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sim_facts_tool_audits_labels_and_onsets(box_task, box_eps):
    facts = _sim_facts()
    rows = {r[0]: r[1:] for r in facts.label_audit(box_eps)}
    assert list(rows) == list(BOX_KINDS[1:])
    for kind, (n, labelled, early, to_end) in rows.items():
        assert n == 2 and labelled == 2 and early == 0, (kind, rows[kind])
    # the persistent kinds stay labelled to the last frame, the transient ones end
    assert rows["missed_box"][3] == rows["locked_slide"][3] == 2
    assert rows["push_free"][3] == 0
    # the phase spread of the docs' table, above the documented floor; none for a kind
    # present from frame 0
    std, distinct = facts.onset_phase_spread(box_task, "locked_slide", 16)
    assert std > MIN_ONSET_PHASE_STD and distinct > 8
    assert facts.onset_phase_spread(box_task, "missed_box", 4)[1] == 1
    with pytest.raises(SystemExit):
        facts.main(["onsets", "--episodes", "0"])

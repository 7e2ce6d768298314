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
    assert set(sim.task_names()) == {"box_grasp", "box_grasp_slow", "pour"}
    slow = sim.make_task("box_grasp_slow", image_size=32)
    assert slow.skill_durations == (2.0, 1.6, 1.0, 1.6) and slow.num_frames == 100 + 80 + 50 + 80
    assert slow.anomaly_names == base.anomaly_names and slow != base and hash(slow) != hash(base)
    with pytest.raises(ValueError, match="overwrite=True"):
        sim.register_task("box_grasp_slow", spec)
    sim.register_task("box_grasp_slow", base.spec, overwrite=True)
    assert sim.make_task("box_grasp_slow").num_frames == base.num_frames
    assert slow.num_frames == 310  # a task made before the overwrite keeps its spec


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
    assert set(registry) == {"box_grasp", "pour"}  # a rejected spec is not registered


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

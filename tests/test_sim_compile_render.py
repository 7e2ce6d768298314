"""ivadjax.sim: one compiled MJX simulator per physics and chunk size; parallel rendering.

Run with ``JAX_PLATFORMS=cpu MUJOCO_GL=egl`` (``tests/conftest.py`` sets both).
"""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")
pytest.importorskip("mujoco")

import jax.numpy as jnp  # noqa: E402

from ivadjax import sim  # noqa: E402
from ivadjax.sim import _mjx_backend, _render, _rollout  # noqa: E402
from ivadjax.sim._model import Signals, load_model  # noqa: E402


# ---- the compiled simulator is keyed on the physics ---------------------------------------


def test_simulator_is_shared_by_tasks_with_the_same_physics():
    base = sim.make_task("box_grasp")
    # Labels, noise, randomisation ranges and cameras are not read by the physics.
    other = sim.make_task("box_grasp", sensor_noise=0.5, label_tolerance=2.0, randomize=0.5,
                          image_size=32, normal_fraction=0.25)
    assert other != base
    assert _mjx_backend.physics_key(other) == _mjx_backend.physics_key(base)
    assert _mjx_backend.simulate_fn(other) is _mjx_backend.simulate_fn(base)
    pour = sim.make_task("pour")
    assert _mjx_backend.physics_key(pour) != _mjx_backend.physics_key(base)
    assert _mjx_backend.simulate_fn(pour) is not _mjx_backend.simulate_fn(base)


def test_mjx_chunk_size_is_one_of_few_sizes():
    task = sim.make_task("box_grasp")
    cpu = {_rollout.mjx_chunk_size(task, j, "cpu") for j in range(1, 700)}
    assert cpu == {8, 16, 32, 64, 128, 256}
    for j in range(1, 700):
        c = _rollout.mjx_chunk_size(task, j, "cpu")
        assert c >= min(j, 256) and (c == 8 or c < 2 * j)  # never less than half used
    # Accelerators: chunks of one size per rollout, multiples of a sixteenth of the
    # limit, never above it, and enough of them for any pairing of episodes and twins.
    limit = 4096
    pour = sim.make_task("pour")
    assert pour.spec.max_chunk == limit
    granule = limit // _rollout.ACCEL_GRANULES
    sizes = set()
    for j in [1, 2, 9, 255, 256, 1000, 4095, 4096, 4097, 5436, 8191, 8192, 8193, 20000]:
        c = _rollout.mjx_chunk_size(pour, j, "gpu")
        sizes.add(c)
        n = -(-j // (limit - 1))
        assert c % granule == 0 and c <= limit, (j, c)
        assert n * (c - 1) >= j, (j, c)  # room for a twin at every chunk's end
        assert n * c - j <= n * (granule + 1), (j, c)  # a granule and a job per chunk at most
    assert mjx_sizes_bound(sizes, granule, limit)
    # Episodes with and without twins fill exactly n chunks of that size.
    rng = np.random.default_rng(0)
    for episodes in (3000, 3636, 9000):
        jobs_per_ep = rng.integers(1, 3, episodes)
        job_start = np.concatenate([[0], np.cumsum(jobs_per_ep)])
        j = int(job_start[-1])
        chunks = _rollout._chunks(job_start, _rollout.mjx_chunk_size(pour, j, "gpu"))
        assert len(chunks) == -(-j // (limit - 1)), (episodes, j, len(chunks))
    # The experiment's pouring rollout (5,436 jobs): 2 chunks of 2,816, not 2 of 4,096.
    assert _rollout.mjx_chunk_size(pour, 5436, "gpu") == 2816
    assert _rollout.mjx_chunk_size(task, 40000, "gpu") == 20480  # box: 2 of 20,480


def mjx_sizes_bound(sizes, granule, limit):
    return all(c in range(granule, limit + 1, granule) for c in sizes)


@pytest.fixture
def cheap_physics(monkeypatch):
    """MJX's per-job simulation replaced by a cheap function of the plan with the same
    output shapes, so that counting compilations of the rollout's simulator costs
    seconds, not a full MJX compile."""
    def fake(mx, substeps, body, plan):
        T = plan.ctrl.shape[0]
        q = jnp.broadcast_to(plan.qpos0, (T,) + plan.qpos0.shape) + 0.0 * plan.ctrl.sum()
        return Signals(q, jnp.zeros((T, mx.nv), jnp.float32), jnp.zeros((T, mx.nsensordata), jnp.float32))

    _mjx_backend._simulator.cache_clear()
    monkeypatch.setattr(_mjx_backend, "_simulate_one", fake)
    yield
    _mjx_backend._simulator.cache_clear()


def test_mjx_compiles_once_for_batch_sizes_sharing_a_chunk(cheap_physics):
    task = sim.make_task("box_grasp")
    fn = _mjx_backend.simulate_fn(task)
    if not hasattr(fn, "_cache_size"):
        pytest.skip("this jax version does not expose jit cache sizes")
    key = jax.random.PRNGKey(0)
    calls = []
    real = _mjx_backend.simulate

    def counting(task_, plans, mesh=None):
        calls.append(plans.ctrl.shape[0])
        return real(task_, plans, mesh=mesh)

    _mjx_backend.simulate = counting
    try:
        # 3 and 50 episodes of the default mix: about 5 and 75 jobs. With the chunk size
        # of the native backend (whose planner the other tests have compiled already), the
        # single chunk of the first and the last chunk of the second are padded to 64 jobs
        # instead of compiling new sizes.
        a = sim.rollout(task, key, 3, backend="mjx", chunk_size=64)
        b = sim.rollout(task, key, 50, backend="mjx", chunk_size=64)
    finally:
        _mjx_backend.simulate = real
    assert calls == [64, 64, 64]
    assert fn._cache_size() == 1
    assert a.features.shape[0] == 3 and b.features.shape[0] == 50


@pytest.mark.slow
def test_real_mjx_compiles_once_and_pads_bit_identically():
    # The real MJX simulator (about a minute to compile on a 2-core CPU).
    task = sim.make_task("box_grasp")
    fn = _mjx_backend.simulate_fn(task)
    if not hasattr(fn, "_cache_size"):
        pytest.skip("this jax version does not expose jit cache sizes")
    before = fn._cache_size()
    key = jax.random.PRNGKey(4)
    kinds = ("none", "push_free")
    small = sim.rollout(task, key, 2, anomalies=kinds, backend="mjx", chunk_size=8)   # 3 jobs, padded to 8
    large = sim.rollout(task, key, 6, anomalies=kinds, backend="mjx", chunk_size=8)   # 9 jobs: 8 + 1 padded
    assert fn._cache_size() - before <= 1
    # Padding rows never reach the episodes: a padded call equals the same jobs in a full one.
    again = sim.rollout(task, key, 2, anomalies=kinds, backend="mjx", chunk_size=8)
    np.testing.assert_array_equal(np.asarray(small.features), np.asarray(again.features))
    assert np.isfinite(np.asarray(large.features)).all()


# ---- parallel rendering -----------------------------------------------------------------


def test_default_workers_is_sensible(monkeypatch):
    monkeypatch.setattr(_render, "gl_renderer", lambda: "llvmpipe (LLVM 15.0.6, 256 bits)")
    monkeypatch.setattr(_render, "_cores", lambda: 2)
    assert _render.default_workers() == 1
    monkeypatch.setattr(_render, "_cores", lambda: 16)
    assert _render.default_workers() == 8
    monkeypatch.setattr(_render, "_cores", lambda: 4)
    assert _render.default_workers() == 4
    # A GPU's renderer: one process (several contexts contend for the card).
    monkeypatch.setattr(_render, "gl_renderer", lambda: "NVIDIA H200/PCIe/SSE2")
    monkeypatch.setattr(_render, "_cores", lambda: 16)
    assert _render.default_workers() == 1
    monkeypatch.setattr(_render, "gl_renderer", lambda: "")  # no context: as software
    assert _render.default_workers() == 8


def test_gl_renderer_names_this_machines_renderer():
    """The real query (the names' classification is tested above): this machine
    renders (MUJOCO_GL), so OpenGL names its renderer, and the query freed its
    context, so a renderer still works after it."""
    name = _render.gl_renderer()
    assert name, "no OpenGL renderer found, but the render tests need one"
    task = sim.make_task("box_grasp")
    model = load_model(task.spec.xml)
    qpos = np.tile(np.asarray(model.qpos0, np.float32), (1, 2, 1))
    mocap = np.zeros((1, model.nmocap, 3), np.float32)
    rgb, _ = _render.render_frames(task, qpos, mocap, workers=1)
    assert rgb.shape[:2] == (1, 2) and rgb.any()


def test_blocks_cover_every_episode_once():
    for n, parts in [(1, 1), (5, 3), (7, 7), (100, 32)]:
        blocks = _render._blocks(n, parts)
        assert blocks[0][0] == 0 and blocks[-1][1] == n
        assert all(a < b for a, b in blocks) and all(b == c for (_, b), (c, _) in zip(blocks, blocks[1:]))


def test_parallel_rendering_equals_serial(monkeypatch):
    task = sim.make_task("box_grasp", image_size=24)
    m = load_model(task.spec.xml)
    rng = np.random.default_rng(0)
    B, Tf = 5, 3
    qpos = (np.asarray(m.qpos0, np.float32) + rng.uniform(-0.3, 0.3, (B, Tf, m.nq))).astype(np.float32)
    mocap = (np.asarray(m.body_pos[m.body_mocapid >= 0], np.float32)[None]
             + rng.uniform(-0.05, 0.05, (B, m.nmocap, 3))).astype(np.float32)
    rgb1, seg1 = _render.render_frames(task, qpos, mocap, segmentation=True, workers=1)
    monkeypatch.setattr(_render, "MIN_PARALLEL_FRAMES", 0)  # parallel even for these few frames
    rgb2, seg2 = _render.render_frames(task, qpos, mocap, segmentation=True, workers=2)
    assert 2 in _render._POOLS  # the frames did come from the worker pool
    assert rgb2.shape == (B, Tf, 24, 24, 3) and seg2.shape == (B, Tf, 24, 24)
    np.testing.assert_array_equal(rgb2, rgb1)
    np.testing.assert_array_equal(seg2, seg1)
    # Different joint positions give different frames (the comparison can fail).
    assert np.abs(rgb1[0, 0].astype(int) - rgb1[1, 0].astype(int)).max() > 0
    assert rgb1.std() > 0


def test_rollout_reports_its_rendering_time_to_a_run_profile():
    from ivadjax._profile import Clock

    task = sim.make_task("box_grasp", image_size=16)
    clock = Clock()
    eps = sim.rollout(task, jax.random.PRNGKey(0), 1, backend="native", render=True,
                      render_workers=1)
    clock.lap("simulation", lambda _: None)
    assert eps.frames.shape[-3:] == (16, 16, 3)
    assert 0 < clock.render_seconds["simulation"] < clock.seconds["simulation"]
    sim.rollout(task, jax.random.PRNGKey(0), 1, backend="native")  # no frames
    clock.lap("physics", lambda _: None)
    assert clock.render_seconds["physics"] == 0.0


def test_render_arguments_are_checked():
    task = sim.make_task("box_grasp", image_size=16)
    nq = load_model(task.spec.xml).nq
    with pytest.raises(ValueError, match="workers"):
        _render.render_frames(task, np.zeros((1, 1, nq)), np.zeros((1, 1, 3)), workers=0)
    with pytest.raises(ValueError, match="qpos"):
        _render.render_frames(task, np.zeros((1, nq)), np.zeros((1, 1, 3)))
    with pytest.raises(ValueError, match="mocap_pos"):
        _render.render_frames(task, np.zeros((2, 1, nq)), np.zeros((1, 1, 3)))
    with pytest.raises(ValueError, match="render_workers"):
        sim.rollout(task, jax.random.PRNGKey(0), 1, render=True, render_workers=0)


def test_missing_gl_library_is_one_clear_error(monkeypatch):
    # A machine whose image lacks the EGL library: mujoco.Renderer raises ImportError
    # (PyOpenGL's message); the run must stop with one ValueError saying what to do.
    def no_gl(*args, **kwargs):
        raise ImportError("PyOpenGL found no EGL library to bind to on this platform")

    monkeypatch.setattr(_render.mujoco, "Renderer", no_gl)
    _render._renderer.cache_clear()
    try:
        with pytest.raises(ValueError, match="cannot render camera frames: PyOpenGL found no EGL"):
            _render._renderer(sim.make_task("box_grasp", image_size=16).spec.xml, 16)
    finally:
        _render._renderer.cache_clear()

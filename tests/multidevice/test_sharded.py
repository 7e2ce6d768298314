"""Sharded paths on 8 host CPU devices equal the single-device ones.

Run by ``tests/test_parallel.py`` in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=8``.
"""

import re
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax import moe, parallel as par
from ivadjax.gmm import fit_gmm
from ivadjax.knn import knn
from ivadjax.knn._search import knn_numpy

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_moe import synthetic  # noqa: E402

assert len(jax.devices()) == 8, "run with XLA_FLAGS=--xla_force_host_platform_device_count=8"
MESH = par.make_mesh(8)


def _max_diff(a, b):
    return max(float(np.max(np.abs(np.asarray(u, np.float64) - np.asarray(v, np.float64))))
               for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _collectives(txt):
    return {op: len(re.findall(rf"= \S+ {op}(?:-start)?\(", txt))
            for op in ("all-reduce", "all-gather")}


@pytest.mark.parametrize("m", [1003, 64, 9])
def test_sharded_knn_equals_brute_force(m):
    """Bank rows padded to 8 blocks (1003 -> 1008, 9 -> 16); the global merge returns
    the float64 brute-force neighbours and the single-device search's."""
    rng = np.random.default_rng(m)
    q = rng.normal(size=(37, 16)).astype(np.float32)
    x = rng.normal(size=(m, 16)).astype(np.float32)
    k = 5
    s, i = par.knn_sharded(q, x, k, mesh=MESH, chunk_size=50)
    rs, ri = knn_numpy(q, x, k)
    np.testing.assert_array_equal(np.asarray(i), ri)
    np.testing.assert_allclose(np.asarray(s), rs, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(i), np.asarray(knn(q, x, k)[1]))


def test_sharded_knn_errors():
    q = np.ones((2, 4), np.float32)
    with pytest.raises(ValueError, match="k must be in"):
        par.knn_sharded(q, np.ones((3, 4), np.float32), 4, mesh=MESH)
    with pytest.raises(ValueError, match="channels"):
        par.knn_sharded(q, np.ones((3, 5), np.float32), 1, mesh=MESH)
    with pytest.raises(ValueError, match="mesh"):
        par.knn_sharded(q, np.ones((3, 4), np.float32), 1, mesh="not a mesh")
    bank = np.ones((9, 4), np.float32)
    bank[7, 2] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        par.knn_sharded(q, bank, 1, mesh=MESH)


_X = np.concatenate([np.random.default_rng(0).normal(size=(4000, 3)) + c
                     for c in (0.0, 4.0, 8.0)]).astype(np.float32)  # 12,000 = 8 x 1,500


@pytest.mark.parametrize("init,tol", [("kmeans++", 0.0), ("kmeans++", 1e-3), ("random", 0.0)])
def test_sharded_em_equals_single_device(init, tol):
    kw = dict(key=jax.random.key(0), max_iter=30, tol=tol, init=init)
    one = fit_gmm(_X, 3, **kw)
    eight = par.fit_gmm_sharded(_X, 3, mesh=MESH, **kw)
    assert int(eight.n_iter) == int(one.n_iter)
    # Up to 30 float32 iterations whose sums run in another order: the parameters
    # (means up to 8, unit covariances) drift apart by a few 1e-4 at most (2.4e-4 seen),
    # the mean log-likelihood by 2e-6. Dropping or doubling one block of 1,500 rows
    # moves the parameters by 0.5-8.8 and the log-likelihood by 5e-3-7e-2.
    assert _max_diff(one, eight) < 1e-3
    np.testing.assert_allclose(float(eight.log_likelihood), float(one.log_likelihood), rtol=1e-5)


def test_sharded_em_pads_with_zero_weights_and_handles_many_dims():
    x = _X[:11997]  # 3 zero-weight rows of padding on the last device
    got = par.fit_gmm_sharded(x, 3, key=jax.random.key(0), mesh=MESH, max_iter=20, tol=0.0)
    xp = np.concatenate([x, np.zeros((3, 3), np.float32)])
    w = np.r_[np.ones(11997), np.zeros(3)].astype(np.float32)
    ref = fit_gmm(xp, 3, key=jax.random.key(0), weights=w, max_iter=20, tol=0.0)
    assert _max_diff(got, ref) < 1e-4
    x20 = np.random.default_rng(1).normal(size=(800, 20)).astype(np.float32)  # centred M-step
    kw = dict(key=jax.random.key(2), max_iter=5, tol=0.0)
    assert _max_diff(fit_gmm(x20, 4, **kw), par.fit_gmm_sharded(x20, 4, mesh=MESH, **kw)) < 1e-4


def test_sharded_em_reduces_statistics_without_gathering_the_samples():
    from ivadjax.parallel import _em as PE

    n = 8 * 2048
    xs = par.shard_rows(jnp.asarray(np.random.default_rng(0).normal(size=(n, 9)), jnp.float32),
                        MESH)
    ws = par.shard_rows(jnp.ones((n,), jnp.float32), MESH)
    txt = PE._fit.lower(xs, ws, jax.random.key(0), jnp.float32(0), jnp.float32(1e-6),
                        mesh=MESH, k=10, covariance_type="full", max_iter=3, init="random",
                        fixed=True, block=1, chunk=32768).compile().as_text()
    ops = _collectives(txt)
    assert ops["all-reduce"] > 0 and ops["all-gather"] == 0, ops


_GATE = synthetic(3, b=40, t=30)
_GATE_KW = dict(expert_names=("a", "b"), num_skills=1, epochs=8, batch_size=16, patience=50)


def test_data_parallel_gate_training_equals_single_device():
    one, h1 = moe.train_gate(*_GATE, key=jax.random.key(1), **_GATE_KW)
    eight, h8 = moe.train_gate(*_GATE, key=jax.random.key(1), mesh=MESH, **_GATE_KW)
    assert _max_diff(one.params, eight.params) < 1e-4
    np.testing.assert_allclose(h8["val_loss"], h1["val_loss"], rtol=1e-5)
    assert h8["best_epoch"] == h1["best_epoch"]
    with pytest.raises(ValueError, match="multiple of the mesh's 8 devices"):
        moe.train_gate(*_GATE, key=jax.random.key(1), mesh=MESH, **{**_GATE_KW, "batch_size": 12})


def test_data_parallel_epoch_sums_gradients_across_devices():
    """The compiled epoch with a mesh all-reduces (the gradients); without one it has
    no collective."""
    from ivadjax import _trainer as T
    from ivadjax.moe import _gate as G

    eps, label, phase, skill = _GATE
    su = G._setup(eps, label, phase, skill, None, None, None, expert_names=("a", "b"),
                  num_skills=1, epochs=1, batch_size=16, val_fraction=0.2, patience=5,
                  hidden=16, kernel=4, layers=2, early_frames=10)
    state, k = G._point(su, jax.random.key(0), 1e-2, 1e-4, 2.0, 3.0, 1.0, 1.0, 0.0)
    kw = dict(loss_fn=G._gate_loss, static=su.static, n_batches=2, batch_size=16, patience=5,
              decay_mask=G._decay_mask, sweep=False)
    args = (state, k, su.data, jnp.asarray(su.train_idx), jnp.asarray(su.val_idx))
    plain = _collectives(T._run_epoch.lower(*args, **kw).compile().as_text())
    rep = par.replicate(args, MESH)
    sharded = _collectives(T._run_epoch.lower(*rep, mesh=MESH, **kw).compile().as_text())
    assert plain["all-reduce"] == 0 and sharded["all-reduce"] > 0, (plain, sharded)


def test_data_parallel_host_loop_equals_single_device():
    """The trainer's host loop (the stage classifier's on a CPU) with a mesh."""
    from ivadjax import _trainer as T
    from ivadjax.moe import _gate as G

    eps, label, phase, skill = _GATE
    su = G._setup(eps, label, phase, skill, None, None, None, expert_names=("a", "b"),
                  num_skills=1, epochs=1, batch_size=16, val_fraction=0.2, patience=5,
                  hidden=16, kernel=4, layers=2, early_frames=10)
    cfg = T.TrainConfig(epochs=4, batch_size=16, patience=5, host_loop=True)
    out = []
    for mesh in (None, MESH):
        state, k = G._point(su, jax.random.key(0), 1e-2, 1e-4, 2.0, 3.0, 1.0, 1.0, 0.0)
        st, hist = T.fit(G._gate_loss, state, su.data, key=k, train_idx=su.train_idx,
                         val_idx=su.val_idx, config=cfg, static=su.static,
                         decay_mask=G._decay_mask, mesh=mesh)
        out.append((st.best_params, hist["val_loss"]))
    assert _max_diff(out[0][0], out[1][0]) < 1e-4
    np.testing.assert_allclose(out[1][1], out[0][1], rtol=1e-5)


def test_mjx_rollout_split_over_devices_equals_single_device():
    from ivadjax import sim
    from ivadjax.sim import _mjx_backend as mb

    task = sim.make_task("box_grasp")
    kw = dict(anomalies=("none", "push_free"), backend="mjx", chunk_size=8)
    one = sim.rollout(task, jax.random.key(3), 4, **kw)
    eight = sim.rollout(task, jax.random.key(3), 4, mesh=MESH, **kw)
    np.testing.assert_array_equal(np.asarray(one.anomaly), np.asarray(eight.anomaly))
    np.testing.assert_array_equal(np.asarray(one.label), np.asarray(eight.label))
    # float32 rounding of another compiled program, through contacts: well under the
    # 1.5 N and 4 mm label tolerances
    np.testing.assert_allclose(np.asarray(eight.features), np.asarray(one.features), atol=0.05)
    # the simulator's outputs live on all 8 devices: each stepped its share of the jobs
    plans = jax.tree.map(lambda a: jnp.repeat(a[:1], 8, axis=0),
                         mb.Plan(*[np.asarray(f) for f in _plans(task)]))
    sig = mb.simulate(task, plans, mesh=MESH)
    assert len(jax.tree.leaves(sig)[0].sharding.device_set) == 8


def _plans(task):
    from ivadjax.sim import _rollout as R

    keys = R._stack_keys(jax.random.key(0), 1)
    plans, _ = R._plan_fn(task)(keys, keys, jnp.zeros((1,), jnp.int32), jnp.ones((1,), bool))
    return plans


def test_sweep_points_split_over_devices():
    """A sweep over a mesh gives every device its share of the points (padded with
    copies of the first): the compiled epoch has no collective, its state lives on all
    8 devices, and every point equals its single-device training."""
    from ivadjax import _trainer as T
    from ivadjax.moe import _gate as G

    pts = [dict(key=jax.random.key(1), learning_rate=1e-2),
           dict(key=jax.random.key(2), learning_rate=3e-2, smooth_weight=1.0),
           dict(key=jax.random.key(3), learning_rate=2e-2)]
    for (a, ha), (b, hb) in zip(moe.train_gate_sweep(*_GATE, points=pts, **_GATE_KW),
                                moe.train_gate_sweep(*_GATE, points=pts, mesh=MESH, **_GATE_KW)):
        assert _max_diff(a.params, b.params) < 1e-4
        np.testing.assert_allclose(hb["val_loss"], ha["val_loss"], rtol=1e-5)
        assert hb["best_epoch"] == ha["best_epoch"]
    eps, label, phase, skill = _GATE
    su = G._setup(eps, label, phase, skill, None, None, None, expert_names=("a", "b"),
                  num_skills=1, epochs=1, batch_size=16, val_fraction=0.2, patience=5,
                  hidden=16, kernel=4, layers=2, early_frames=10)
    state, k = jax.vmap(lambda key: G._point(su, key, 1e-2, 1e-4, 2.0, 3.0, 1.0, 1.0, 0.0))(
        jax.random.split(jax.random.key(0), 8))
    state, k = par.shard_rows((state, k), MESH)
    data, tr, va = par.replicate((su.data, jnp.asarray(su.train_idx), jnp.asarray(su.val_idx)),
                                 MESH)
    kw = dict(loss_fn=G._gate_loss, static=su.static, n_batches=2, batch_size=16, patience=5,
              decay_mask=G._decay_mask, sweep=True)
    compiled = T._run_epoch.lower(state, k, data, tr, va, **kw).compile()
    assert _collectives(compiled.as_text()) == {"all-reduce": 0, "all-gather": 0}
    out, _, _ = compiled(state, k, data, tr, va)
    assert len(out.best_val.sharding.device_set) == 8


def test_experiment_and_vmapped_sweep_over_the_mesh():
    """``prepare_experiment(devices=8)`` carries the mesh in its context, and the
    sweep's gates split over it equal those trained on one device."""
    from ivadjax import sweep as S
    from ivadjax import pipeline as P

    sizes = dict(demos=4, calibration=1, stage_train=0, gate_train=12, validation=4, test=4)
    prep = P.prepare_experiment(task="box_grasp", sizes=sizes, experts=("gmr",), holdout=None,
                                devices=8, log=lambda m: None,
                                expert_params={"gmr": {"num_components": 2}})
    assert par.mesh_size(prep.context.mesh) == 8
    pts = [{"train_gate.learning_rate": 1e-2}, {"train_gate.learning_rate": 3e-2},
           {"train_gate.early_weight": 3.0}]
    kw = dict(epochs=4, batch_size=8)
    one = prep._replace(context=prep.context._replace(mesh=None))
    for (a, _), (b, _) in zip(S.sweep_gates(prep, pts, gate_params=kw),
                              S.sweep_gates(one, pts, gate_params=kw)):
        assert _max_diff(a.params, b.params) < 1e-4
    with pytest.raises(ValueError, match="devices is 9, but only 8"):
        P.prepare_experiment(task="box_grasp", sizes=sizes, devices=9)


def _probe(tag):
    """Where a pinned worker's JAX puts a new array."""
    return {"tag": tag, "array_on": str(next(iter(jnp.zeros(2).devices())))}


def test_process_sweep_workers_pinned_to_devices():
    """The local process pool with devices: every point in a fresh process that puts
    its arrays on its own device, both devices used."""
    from ivadjax import sweep as S

    out = S._pinned(_probe, ("x",), "cpu", 5, "5", 1)
    assert out == {"tag": "x", "array_on": str(jax.devices()[5]), "device": "cpu:5"}
    tasks = [([("tag", str(i))],) for i in range(6)]
    got = dict(S._local_pool(tasks, 2, devices=("cpu", ["0", "1"]), fn=dict))
    assert sorted(got) == list(range(6))
    assert all(got[i]["tag"] == str(i) and "error" not in got[i] for i in got)
    assert {r["device"] for r in got.values()} == {"cpu:0", "cpu:1"}, got

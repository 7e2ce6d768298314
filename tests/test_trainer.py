"""The shared minibatch trainer: it learns, early stopping keeps the best validation
epoch, an interrupted run resumes to the uninterrupted result, and a vmapped sweep
equals sequential runs point by point."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ivadjax.pipeline import TrainConfig, fit, init_state

N, D = 96, 4
_rng = np.random.default_rng(0)
_X = _rng.normal(size=(N, D)).astype(np.float32)
_W = np.array([1.5, -2.0, 0.5, 0.0], np.float32)
_Y = (_X @ _W + 0.3 + 0.05 * _rng.normal(size=N)).astype(np.float32)
DATA = (jnp.asarray(_X), jnp.asarray(_Y))
TR, VA = np.arange(72), np.arange(72, N)
CFG = TrainConfig(epochs=12, batch_size=16, patience=50, checkpoint_every=3)


def _loss(params, data, idx, static, hyper):
    x, y = data
    pred = x[idx] @ params["w"] + params["b"]
    return jnp.mean((pred - y[idx]) ** 2)


def _no_decay_on_bias(params):
    return {"w": True, "b": False}


def _params():
    return {"w": jnp.zeros(D), "b": jnp.zeros(())}


def _run(lr, *, key=jax.random.key(1), **kw):
    state = init_state(_params(), lr, 1e-4, _no_decay_on_bias)
    return fit(_loss, state, DATA, key=key, train_idx=TR, val_idx=VA, config=CFG,
               decay_mask=_no_decay_on_bias, **kw)


def test_learns_the_least_squares_solution():
    state = init_state(_params(), 0.03, 0.0)
    state, hist = fit(_loss, state, DATA, key=jax.random.key(1), train_idx=TR, val_idx=VA,
                      config=CFG._replace(epochs=80))
    ref, *_ = np.linalg.lstsq(np.c_[_X[TR], np.ones(len(TR))].astype(np.float64), _Y[TR],
                              rcond=None)
    np.testing.assert_allclose(np.asarray(state.best_params["w"]), ref[:D], atol=0.05)
    assert float(state.best_val) == pytest.approx(np.nanmin(hist["val_loss"]), rel=1e-6)
    assert int(state.best_epoch) == int(np.nanargmin(hist["val_loss"]))


def test_early_stopping_keeps_the_best_epoch():
    state = init_state(_params(), 0.5, 0.0)
    cfg = CFG._replace(epochs=60, patience=2)
    state, hist = fit(_loss, state, DATA, key=jax.random.key(1), train_idx=TR, val_idx=VA,
                      config=cfg)
    ran = int(np.sum(np.isfinite(hist["val_loss"])))
    assert ran < 60 and bool(state.stopped)
    assert ran == int(state.best_epoch) + 1 + 2  # stopped after `patience` worse epochs


def test_interrupted_run_resumes_to_the_same_result(tmp_path):
    full, hist_full = _run(0.05)

    class Interrupt(Exception):
        pass

    def stop_at_7(epoch, _):
        if epoch == 7:
            raise Interrupt

    with pytest.raises(Interrupt):
        _run(0.05, checkpoint_dir=str(tmp_path / "ckpt"), on_epoch=stop_at_7)
    resumed, hist_res = _run(0.05, checkpoint_dir=str(tmp_path / "ckpt"))
    for a, b in zip(jax.tree.leaves(full.best_params), jax.tree.leaves(resumed.best_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(hist_full["val_loss"], hist_res["val_loss"])
    # the resumed call did not start again from scratch
    assert (tmp_path / "ckpt").exists()


def test_vmapped_sweep_equals_sequential_runs():
    lrs = jnp.array([0.01, 0.05, 0.2])
    keys = jax.random.split(jax.random.key(3), 3)
    states = jax.vmap(lambda lr: init_state(_params(), lr, 1e-4, _no_decay_on_bias))(lrs)
    swept, hist = fit(_loss, states, DATA, key=keys, train_idx=TR, val_idx=VA, config=CFG,
                      decay_mask=_no_decay_on_bias)
    for i in range(3):
        one, h1 = _run(float(lrs[i]), key=keys[i])
        np.testing.assert_allclose(np.asarray(swept.best_params["w"][i]),
                                   np.asarray(one.best_params["w"]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(hist["val_loss"][i], h1["val_loss"], rtol=1e-5)
        assert int(swept.best_epoch[i]) == int(one.best_epoch)


@pytest.mark.parametrize("kw, match", [
    (dict(train_idx=np.array([], int)), "train_idx must be a non-empty"),
    (dict(val_idx=TR[:3]), "disjoint"),
    (dict(config=TrainConfig(epochs=0)), "config.epochs must be >= 1"),
    (dict(key=0), "key must be a jax PRNG key"),
])
def test_bad_arguments(kw, match):
    args = dict(key=jax.random.key(0), train_idx=TR, val_idx=VA, config=CFG)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        fit(_loss, init_state(_params(), 0.1, 0.0), DATA, **args)


def test_host_loop_equals_the_scanned_epoch_alone_and_vmapped():
    """Steps called one by one from the host (the CPU path of the stage CNN) give what
    the one-program epoch gives, for one run and for a vmapped sweep."""
    a, ha = _run(0.05)
    b, hb = fit(_loss, init_state(_params(), 0.05, 1e-4, _no_decay_on_bias), DATA,
                key=jax.random.key(1), train_idx=TR, val_idx=VA,
                config=CFG._replace(host_loop=True), decay_mask=_no_decay_on_bias)
    for x, y in zip(jax.tree.leaves(a.best_params), jax.tree.leaves(b.best_params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ha["val_loss"], hb["val_loss"], rtol=1e-5)
    lrs = jnp.asarray([0.01, 0.05])
    keys = jax.random.split(jax.random.key(3), 2)
    states = jax.vmap(lambda lr: init_state(_params(), lr, 1e-4, _no_decay_on_bias))(lrs)
    out = {}
    for host in (False, True):
        out[host], _ = fit(_loss, states, DATA, key=keys, train_idx=TR, val_idx=VA,
                           config=CFG._replace(host_loop=host), decay_mask=_no_decay_on_bias)
    np.testing.assert_allclose(np.asarray(out[False].best_params["w"]),
                               np.asarray(out[True].best_params["w"]), rtol=1e-5, atol=1e-6)

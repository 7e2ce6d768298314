"""One minibatch trainer for every learned part (the gate, the stage classifier).

It sits below the experts and the fusion in the import graph (it imports only
``_checks``) so that ``ivadjax.moe`` trains with it; ``ivadjax.pipeline`` re-exports it.

An epoch is one compiled ``lax.scan`` over shuffled minibatches of training
examples with AdamW (``optax.inject_hyperparams``, so that the learning rate and the
weight decay are values in the optimiser state, not constants of the program: a
sweep vmaps over them), followed by the validation loss. Early stopping keeps the
parameters of the best validation epoch; the bookkeeping runs on the device inside
the same compiled step, so the whole trainer vmaps over sweep points and a vmapped
sweep gives, point by point, what a sequential run gives.

With ``checkpoint_dir`` the trainer state is written through orbax every
``checkpoint_every`` epochs; a call with the same arguments and folder resumes from
the newest checkpoint and ends where an uninterrupted run ends (each epoch's
shuffling key is ``fold_in(key, epoch)``, independent of where a run started).
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ivadjax._checks import check_int, check_key

__all__ = ["TrainConfig", "TrainState", "fit", "make_optimizer", "init_state"]


class TrainConfig(NamedTuple):
    """Static settings of a training run (hashable; fixes the compiled program).

    Attributes:
        epochs: maximum number of epochs.
        batch_size: training examples per minibatch.
        patience: epochs without a better validation loss before stopping.
        checkpoint_every: epochs between checkpoints (with ``checkpoint_dir``).
        host_loop: run an epoch's minibatch steps as one compiled step each, called
            from the host, instead of one ``lax.scan`` (the same arithmetic). XLA:CPU
            runs convolution gradients inside a loop about 15x slower than the same
            step compiled alone, so a CNN trains this way on a CPU.
    """

    epochs: int = 100
    batch_size: int = 64
    patience: int = 20
    checkpoint_every: int = 10
    host_loop: bool = False


class TrainState(NamedTuple):
    """Device-side trainer state (a pytree; a leading sweep axis when vmapped).

    Attributes:
        params: current parameters.
        opt_state: optimiser state (holds the learning rate and weight decay).
        best_params: parameters of the best validation epoch so far.
        best_val: ``[]`` best validation loss (``inf`` before the first epoch).
        best_epoch: ``[]`` int32 epoch of ``best_params`` (-1 before the first).
        since: ``[]`` int32 epochs since the best one.
        stopped: ``[]`` bool, patience ran out (later epochs change nothing kept).
        epoch: ``[]`` int32 epochs done.
        hyper: fixed per-run values the loss reads (e.g. a loss weight); a pytree,
            swept like the learning rate when vmapped.
    """

    params: Any
    opt_state: Any
    best_params: Any
    best_val: jax.Array
    best_epoch: jax.Array
    since: jax.Array
    stopped: jax.Array
    epoch: jax.Array
    hyper: Any = None


def make_optimizer(learning_rate, weight_decay, decay_mask: Optional[Callable] = None):
    """AdamW with its learning rate and weight decay as state (vmappable values).

    Args:
        learning_rate, weight_decay: scalars (Python floats or traced values).
        decay_mask: ``params -> pytree of bool``: which leaves get weight decay
            (e.g. not the calibration parameters); ``None`` decays every leaf.
    """
    return optax.inject_hyperparams(optax.adamw, static_args=("mask",))(
        learning_rate=learning_rate, weight_decay=weight_decay, mask=decay_mask)


def init_state(params, learning_rate, weight_decay, decay_mask=None, hyper=None) -> TrainState:
    """The trainer state before the first epoch (vmap it over sweep points).

    ``hyper`` is handed to the loss as its last argument, unchanged by training.
    """
    opt = make_optimizer(learning_rate, weight_decay, decay_mask)
    return TrainState(params=params, opt_state=opt.init(params), best_params=params,
                      best_val=jnp.asarray(jnp.inf, jnp.float32),
                      best_epoch=jnp.asarray(-1, jnp.int32), since=jnp.asarray(0, jnp.int32),
                      stopped=jnp.asarray(False), epoch=jnp.asarray(0, jnp.int32),
                      hyper=hyper)


def _batches(state: TrainState, key, train_idx, *, n_batches, batch_size, mesh=None):
    """``[n_batches, batch_size]`` example indices of this epoch (shuffled); with a
    ``mesh``, each minibatch split over its devices (data parallel: the loss and its
    gradient are then computed per device on its share and summed across devices)."""
    perm = jax.random.permutation(jax.random.fold_in(key, state.epoch), train_idx)
    batches = perm[: n_batches * batch_size].reshape(n_batches, batch_size)
    if mesh is None:
        return batches
    from jax.sharding import NamedSharding, PartitionSpec as P

    from ivadjax._mesh import AXIS

    return jax.lax.with_sharding_constraint(batches, NamedSharding(mesh, P(None, AXIS)))


def _step(carry, idx, *, data, hyper, loss_fn, static, decay_mask):
    """One AdamW step on the examples ``idx``: ``((params, opt_state), loss)``."""
    opt = make_optimizer(0.0, 0.0, decay_mask)  # the values in opt_state are the ones used
    p, o = carry
    value, grad = jax.value_and_grad(lambda q: loss_fn(q, data, idx, static, hyper))(p)
    upd, o = opt.update(grad, o, p)
    return (optax.apply_updates(p, upd), o), value


def _select(state: TrainState, params, opt_state, losses, data, val_idx, *, loss_fn, static,
            patience):
    """Validation after an epoch's steps, and the early-stopping bookkeeping."""
    val = loss_fn(params, data, val_idx, static, state.hyper)
    better = (val < state.best_val - 1e-6) & ~state.stopped
    pick = lambda new, old: jax.tree.map(lambda a, b: jnp.where(better, a, b), new, old)  # noqa: E731
    since = jnp.where(better, 0, state.since + 1)
    new = TrainState(params=params, opt_state=opt_state,
                     best_params=pick(params, state.best_params),
                     best_val=jnp.where(better, val, state.best_val),
                     best_epoch=jnp.where(better, state.epoch, state.best_epoch),
                     since=since, stopped=state.stopped | (since >= patience),
                     epoch=state.epoch + 1, hyper=state.hyper)
    return new, jnp.mean(losses), val


def _epoch(state: TrainState, key, data, train_idx, val_idx, *, loss_fn, static, n_batches,
           batch_size, patience, decay_mask, mesh=None):
    """One epoch for one sweep point: shuffled minibatch steps, validation, selection."""
    batches = _batches(state, key, train_idx, n_batches=n_batches, batch_size=batch_size,
                       mesh=mesh)
    step = functools.partial(_step, data=data, hyper=state.hyper, loss_fn=loss_fn,
                             static=static, decay_mask=decay_mask)
    (params, opt_state), losses = jax.lax.scan(step, (state.params, state.opt_state), batches)
    return _select(state, params, opt_state, losses, data, val_idx, loss_fn=loss_fn,
                   static=static, patience=patience)


@functools.partial(jax.jit, static_argnames=("loss_fn", "static", "n_batches", "batch_size",
                                             "patience", "decay_mask", "sweep", "mesh"))
def _run_epoch(state, key, data, train_idx, val_idx, *, loss_fn, static, n_batches, batch_size,
               patience, decay_mask, sweep, mesh=None):
    fn = functools.partial(_epoch, loss_fn=loss_fn, static=static, n_batches=n_batches,
                           batch_size=batch_size, patience=patience, decay_mask=decay_mask,
                           mesh=mesh)
    if sweep:  # one program over the sweep axis of state and key; data is shared
        fn = jax.vmap(fn, in_axes=(0, 0, None, None, None))
    return fn(state, key, data, train_idx, val_idx)


def _sweepable(fn, sweep, in_axes):
    return jax.vmap(fn, in_axes=in_axes) if sweep else fn


@functools.partial(jax.jit, static_argnames=("n_batches", "batch_size", "sweep", "mesh"))
def _host_batches(state, key, train_idx, *, n_batches, batch_size, sweep, mesh=None):
    fn = functools.partial(_batches, n_batches=n_batches, batch_size=batch_size, mesh=mesh)
    return _sweepable(fn, sweep, (0, 0, None))(state, key, train_idx)


@functools.partial(jax.jit, static_argnames=("loss_fn", "static", "decay_mask", "sweep"),
                   donate_argnums=(0, 1))
def _host_step(params, opt_state, hyper, idx, data, *, loss_fn, static, decay_mask, sweep):
    def fn(p, o, h, i):
        return _step((p, o), i, data=data, hyper=h, loss_fn=loss_fn, static=static,
                     decay_mask=decay_mask)
    (params, opt_state), value = _sweepable(fn, sweep, (0, 0, 0, 0))(params, opt_state, hyper,
                                                                      idx)
    return params, opt_state, value


@functools.partial(jax.jit, static_argnames=("loss_fn", "static", "patience", "sweep"))
def _host_select(state, params, opt_state, losses, data, val_idx, *, loss_fn, static, patience,
                 sweep):
    fn = functools.partial(_select, data=data, val_idx=val_idx, loss_fn=loss_fn, static=static,
                           patience=patience)
    return _sweepable(fn, sweep, (0, 0, 0, 0))(state, params, opt_state, losses)


def _run_epoch_host(state, key, data, train_idx, val_idx, *, loss_fn, static, n_batches,
                    batch_size, patience, decay_mask, sweep, mesh=None):
    """:func:`_run_epoch` with the minibatch steps called one by one from the host."""
    batches = _host_batches(state, key, train_idx, n_batches=n_batches, batch_size=batch_size,
                            sweep=sweep, mesh=mesh)
    params = jax.tree.map(jnp.copy, state.params)
    opt_state = jax.tree.map(jnp.copy, state.opt_state)
    losses = []
    for b in range(n_batches):
        params, opt_state, value = _host_step(params, opt_state, state.hyper, batches[..., b, :],
                                              data, loss_fn=loss_fn, static=static,
                                              decay_mask=decay_mask, sweep=sweep)
        losses.append(value)
    return _host_select(state, params, opt_state, jnp.stack(losses, axis=-1), data, val_idx,
                        loss_fn=loss_fn, static=static, patience=patience, sweep=sweep)


def _checkpoint_manager(directory: str):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options)


def _save(manager, state, history):
    import orbax.checkpoint as ocp

    step = int(np.max(np.asarray(state.epoch)))
    if manager.latest_step() == step:
        return
    item = {"state": state, "train_loss": history[0], "val_loss": history[1]}
    manager.save(step, args=ocp.args.StandardSave(item))
    manager.wait_until_finished()


def _restore(manager, state, epochs, sweep_shape):
    import orbax.checkpoint as ocp

    step = manager.latest_step()
    if step is None:
        return None
    blank = np.full(sweep_shape + (epochs,), np.nan, np.float32)
    target = {"state": state, "train_loss": blank, "val_loss": blank}
    item = manager.restore(step, args=ocp.args.StandardRestore(target))

    def fitted(h):  # a run resumed with more (or fewer) epochs than it was started with
        h = np.asarray(h)
        out = blank.copy()
        n = min(h.shape[-1], epochs)
        out[..., :n] = h[..., :n]
        return out

    return item["state"], (fitted(item["train_loss"]), fitted(item["val_loss"]))


def fit(loss_fn: Callable, state: TrainState, data, *, key, train_idx, val_idx,
        config: TrainConfig = TrainConfig(), static=None, decay_mask=None,
        checkpoint_dir: Optional[str] = None, progress: Optional[str] = None,
        on_epoch: Optional[Callable[[int, np.ndarray], None]] = None, mesh=None):
    """Minibatch training with early stopping on a validation split.

    Args:
        loss_fn: ``(params, data, idx[b], static, hyper) -> scalar`` mean loss over
            the examples ``idx`` of ``data`` (``hyper`` from :func:`init_state`). A module-level function: it is a static
            argument of the compiled epoch, so the epoch compiles once per
            configuration and is reused across calls.
        state: from :func:`init_state`, or stacked on a leading sweep axis (then
            ``key`` must be a matching array of keys and every point trains in one
            vmapped program).
        data: pytree of arrays indexed by example on axis 0 (shared by sweep points).
        key: PRNG key for the minibatch order (one per sweep point when vmapped).
        train_idx, val_idx: int arrays of example indices (disjoint, non-empty).
        config: epochs, batch size, patience, checkpoint interval.
        static: hashable settings passed to ``loss_fn`` (network sizes...).
        decay_mask: as in :func:`make_optimizer`; must be the one given to
            :func:`init_state` (a module-level function).
        checkpoint_dir: resume from / write orbax checkpoints in this folder.
        progress: label of a tqdm progress bar over epochs (``None``: no bar).
        on_epoch: called after every epoch with ``(epoch, val_loss)`` on the host.
        mesh: train over the devices of this mesh (``ivadjax.parallel.make_mesh``).
            One state: data parallel; parameters and data are replicated, each
            minibatch is split over the devices (the batch size must be a multiple of
            their number; a batch of every training example is rounded down to one)
            and the gradients are summed across them. A sweep: the
            points are split over the devices (each trains its share of the points
            on whole minibatches, with no communication; the points are padded to a
            multiple of the devices with copies of the first, dropped at the end).
            Either way the result equals the single-device training up to float32
            summation order.

    Returns:
        ``(state, history)``: the final ``TrainState`` (``best_params`` is the
        result) and ``{"train_loss": [.., epochs], "val_loss": [.., epochs]}`` as
        numpy arrays, NaN after the epoch where training stopped.
    """
    epochs = check_int("config.epochs", config.epochs, minimum=1)
    check_int("config.patience", config.patience, minimum=1)
    every = check_int("config.checkpoint_every", config.checkpoint_every, minimum=1)
    train_idx = np.asarray(train_idx)
    val_idx = np.asarray(val_idx)
    for name, idx in (("train_idx", train_idx), ("val_idx", val_idx)):
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"{name} must be a non-empty 1-D integer array, got "
                             f"{idx.dtype}{idx.shape}")
    if np.intersect1d(train_idx, val_idx).size:
        raise ValueError("train_idx and val_idx must be disjoint")
    batch_size = min(check_int("config.batch_size", config.batch_size, minimum=1),
                     train_idx.size)
    sweep_shape = tuple(np.shape(state.best_val))
    if len(sweep_shape) > 1:
        raise ValueError(f"state must have at most one sweep axis, got {sweep_shape}")
    if sweep_shape:
        if tuple(np.shape(jax.random.key_data(key))[:-1]) != sweep_shape:
            raise ValueError(f"key must hold one key per sweep point {sweep_shape}")
    else:
        check_key("key", key)
    # a sweep over a mesh splits its points, a single state its minibatches
    by_points = mesh is not None and bool(sweep_shape)
    static_kw = dict(loss_fn=loss_fn, static=static, n_batches=max(1, train_idx.size // batch_size),
                     batch_size=batch_size, patience=int(config.patience),
                     decay_mask=decay_mask, sweep=bool(sweep_shape),
                     mesh=None if by_points else mesh)
    if mesh is not None:
        from ivadjax._mesh import mesh_size, replicate, shard_rows

        n_dev = mesh_size(mesh)
        if not by_points and batch_size % n_dev:
            if batch_size < train_idx.size or batch_size < n_dev:
                raise ValueError(f"config.batch_size ({batch_size}) must be a multiple of "
                                 f"the mesh's {n_dev} devices for data-parallel training")
            # a batch of every training example: as many of them as split evenly
            batch_size -= batch_size % n_dev
            static_kw.update(batch_size=batch_size, n_batches=1)
        data = replicate(data, mesh)
    history = (np.full(sweep_shape + (epochs,), np.nan, np.float32),
               np.full(sweep_shape + (epochs,), np.nan, np.float32))
    manager = _checkpoint_manager(checkpoint_dir) if checkpoint_dir else None
    if manager is not None:
        restored = _restore(manager, state, epochs, sweep_shape)
        if restored is not None:
            state, history = restored
    tr, va = jnp.asarray(train_idx), jnp.asarray(val_idx)
    n_points = sweep_shape[0] if sweep_shape else None
    if by_points:
        state, key = shard_rows(_pad_points((state, key), (-n_points) % n_dev), mesh)
        tr, va = replicate((tr, va), mesh)
    elif mesh is not None:
        state, tr, va = replicate((state, tr, va), mesh)
    real = (lambda tree: jax.tree.map(lambda a: a[:n_points], tree)) if by_points else (
        lambda tree: tree)
    run_epoch = _run_epoch_host if config.host_loop else _run_epoch
    start = int(np.max(np.asarray(state.epoch)))
    bar = None
    if progress is not None:
        from tqdm.auto import tqdm
        bar = tqdm(total=epochs, initial=start, desc=progress, unit="epoch", leave=False)
    try:
        for ep in range(start, epochs):
            if bool(np.all(np.asarray(state.stopped))):
                break
            active = ~np.asarray(real(state.stopped))
            state, tr_loss, val_loss = run_epoch(state, key, data, tr, va, **static_kw)
            tr_loss, val_np = np.asarray(real(tr_loss)), np.asarray(real(val_loss))
            if not np.all(np.isfinite(val_np[active])):
                raise ValueError("training diverged (non-finite validation loss); lower the "
                                 "learning rate")
            history[0][..., ep] = np.where(active, tr_loss, np.nan)
            history[1][..., ep] = np.where(active, val_np, np.nan)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(val=f"{float(np.nanmin(val_np)):.4g}")
            if manager is not None and ((ep + 1) % every == 0 or ep + 1 == epochs):
                _save(manager, real(state), history)
            if on_epoch is not None:
                on_epoch(ep, val_np)
    finally:
        if bar is not None:
            bar.close()
    state = real(state)
    if manager is not None:
        _save(manager, state, history)
        manager.close()
    return state, {"train_loss": history[0], "val_loss": history[1]}


def _pad_points(tree, pad: int):
    """``tree`` with ``pad`` copies of its first sweep point appended (axis 0)."""
    if not pad:
        return tree
    return jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], pad, axis=0)]), tree)

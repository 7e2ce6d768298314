"""One epoch of gate training at the full experiment's size, against indexing.

The gate learns a threshold scale per input and threshold group (skill and mixture
component) and a slope per expert; each frame selects its own. Written as indexing
(``log_scale[arange(E), group]``), the selection's gradient is a scatter-add of every
frame of a minibatch into the few ``E x G`` cells; XLA:GPU runs that as atomic
updates contending for the same addresses. ``ivadjax/moe/_gate.py`` selects by masked
sums instead, whose gradient is a reduction. The peer is the same loss with the
indexing selection, compiled in the same process; both train from the same state on
the same data, so the table gives milliseconds per epoch of each, the speed-up, the
scatter operations in each compiled epoch, and how far apart the two states are after
the timed epochs (float32 summation order only).

The data are synthetic expert outputs (``benchmarks/sweep.py``'s generator, given the
full run's four gate inputs: the GMR expert's force and distance modalities, with 8
threshold groups each, the visual k-NN and the stage classifier); the
default size is about the full box-grasping run's: 2,000 gate-training episodes of 280
frames, minibatches of 64.

    python benchmarks/gate.py                       # CPU or GPU, whichever jax uses
    python benchmarks/gate.py --episodes 400 --epochs 3
"""

from __future__ import annotations

import argparse
import re

import jax
import jax.numpy as jnp
import numpy as np

from _timing import timed
from sweep import synthetic

from ivadjax import _trainer as T
from ivadjax.moe import _gate as G


def _by_indexing(eps, group, log_scale, log_alpha, alpha_index):
    """The calibration of ``ivadjax.moe._gate._calibrate`` written with gathers."""
    x = jnp.maximum(eps, 0.0) * jnp.exp(-log_scale[jnp.arange(eps.shape[-1]), group])
    alpha = jnp.exp(log_alpha[jnp.asarray(alpha_index)])
    return x, jax.nn.sigmoid(alpha * (x - 1.0)), jax.nn.sigmoid(alpha * jnp.abs(x - 1.0))


def _peer_loss(params, data, idx, static, hyper):  # a distinct static loss: its own program
    return G._gate_loss(params, data, idx, static, hyper)


def _inputs(episodes: int, steps: int):
    d = synthetic(episodes, steps)
    rng = np.random.default_rng(1)
    extra = rng.gamma(4.0, 0.15, (episodes, steps, 1)).astype(np.float32)
    eps = np.concatenate([d["eps"][..., :2], extra, d["eps"][..., 2:]], axis=-1)  # [B, T, 4]
    comp = rng.integers(0, 4, (episodes, steps))
    g = (d["skill"] * 4 + comp).astype(np.int32)  # 2 skills x 4 components
    zero = np.zeros_like(g)
    groups = np.stack([g, g, zero, zero], axis=-1)
    return eps, d["label"], d["phase"], d["skill"], groups, (8, 8, 1, 1), (0, 0, 1, 2)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--steps", type=int, default=280)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--epochs", type=int, default=5, help="timed epochs per repeat")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    if args.episodes < 2:
        p.error("--episodes must be at least 2 (training and validation episodes)")
    for name in ("steps", "batch_size", "epochs", "repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be a positive integer")
    dev = jax.devices()[0]
    print(f"gate training, one epoch; jax {jax.__version__} on {dev.platform} "
          f"({dev.device_kind}); {args.episodes} episodes x {args.steps} frames, 4 inputs, "
          f"batch {args.batch_size}", flush=True)
    eps, label, phase, skill, groups, num_groups, alpha_index = _inputs(args.episodes,
                                                                       args.steps)
    su = G._setup(eps, label, phase, skill, groups, num_groups, alpha_index,
                  expert_names=["force", "distance", "visual", "stage"], num_skills=2, epochs=1,
                  batch_size=args.batch_size, val_fraction=0.1, patience=10 ** 6, hidden=16,
                  kernel=4, layers=2, early_frames=10)
    start, key = G._point(su, jax.random.key(0),
                          *G._point_values(1e-2, 1e-4, 2.0, 3.0, 1.0, 1.0, 0.0))
    tr, va = jnp.asarray(su.train_idx), jnp.asarray(su.val_idx)
    kw = dict(static=su.static, n_batches=max(1, su.train_idx.size // su.config.batch_size),
              batch_size=su.config.batch_size, patience=10 ** 6, decay_mask=G._decay_mask,
              sweep=False)

    def compiled(loss_fn):
        return T._run_epoch.lower(start, key, su.data, tr, va, loss_fn=loss_fn, **kw).compile()

    ours = compiled(G._gate_loss)
    G._calibrate, kept = _by_indexing, G._calibrate  # the peer's selection, while tracing
    try:
        peer = compiled(_peer_loss)
    finally:
        G._calibrate = kept

    def epochs(fn):
        def run():
            s = start
            for _ in range(args.epochs):
                s = fn(s, key, su.data, tr, va)[0]
            return s
        return run

    rows = {}
    for name, fn in (("ivadjax (masked sums)", ours), ("indexing (scatter-add gradient)", peer)):
        times, state = timed(epochs(fn), args.repeats)
        scatters = len(re.findall(r"\bscatter\(", fn.as_text()))
        rows[name] = (min(times) / args.epochs * 1e3, scatters, state)
    (a, (ms_a, sc_a, st_a)), (b, (ms_b, sc_b, st_b)) = rows.items()
    gap = max(float(jnp.max(jnp.abs(x - y))) for x, y in
              zip(jax.tree.leaves(st_a.params), jax.tree.leaves(st_b.params)))
    print(f"\n{kw['n_batches']} minibatch steps per epoch; best of {args.repeats} x "
          f"{args.epochs} epochs\n")
    print("| selection | ms per epoch | scatter ops compiled |")
    print("|---|---|---|")
    print(f"| {a} | {ms_a:.1f} | {sc_a} |")
    print(f"| {b} | {ms_b:.1f} | {sc_b} |")
    print(f"\nspeed-up of the masked sums: {ms_b / ms_a:.2f}x; largest parameter difference "
          f"after {args.epochs} epochs: {gap:.2e}")


if __name__ == "__main__":
    main()

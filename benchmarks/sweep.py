"""A sweep of 16 gate configurations: one vmapped program against 16 trainings.

``ivadjax.moe.train_gate_sweep`` trains every point in one compiled epoch over a
leading sweep axis (learning rate and weight decay live in the optimiser state
through ``optax.inject_hyperparams``; the initial slope, the onset weight and the
seed are values too); the peer is 16 sequential ``train_gate`` calls in the same
process, which reuse one compiled epoch. Both get the same points and the same
synthetic expert outputs (3 gate inputs, 4 threshold groups, 2 skills); early
stopping is off (``patience`` > epochs) so both run every epoch. Compilation is
timed apart (a one-epoch warm-up of each); the table gives the time of the full
training after it and the speed-up.

    python benchmarks/sweep.py                      # CPU or GPU, whichever jax uses
    python benchmarks/sweep.py --episodes 512 --epochs 40
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import numpy as np


def synthetic(episodes: int, steps: int, seed: int = 0) -> dict:
    """Expert scores ``eps [B, T, 3]`` with an anomaly after a random onset in half
    of the episodes, two skills and two mixture components (4 threshold groups)."""
    rng = np.random.default_rng(seed)
    b, t = episodes, steps
    skill = np.tile((np.arange(t) >= t // 2).astype(np.int32), (b, 1))
    phase = np.tile(np.r_[np.linspace(0, 1, t // 2), np.linspace(0, 1, t - t // 2)],
                    (b, 1)).astype(np.float32)
    comp = rng.integers(0, 2, (b, t))
    group = np.stack([skill * 2 + comp] * 2 + [np.zeros_like(skill)], -1).astype(np.int32)
    label = np.zeros((b, t), bool)
    onset = rng.integers(t // 5, t - 10, b)
    for i in np.flatnonzero(rng.random(b) < 0.5):
        label[i, onset[i]:] = True
    eps = rng.gamma(4.0, 0.15, (b, t, 3)).astype(np.float32)
    eps[..., 0] += 1.2 * label * rng.uniform(0.5, 1.5, (b, 1))
    eps[..., 2] += 0.8 * label * rng.uniform(0.0, 1.5, (b, 1))
    return dict(eps=eps, label=label, phase=phase, skill=skill, groups=group)


def main(argv=None):
    from ivadjax import moe

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=32)
    args = p.parse_args(argv)
    dev = jax.devices()[0]
    print(f"gate sweep, 16 configurations; jax {jax.__version__} on {dev.platform} "
          f"({dev.device_kind}); {args.episodes} episodes x {args.steps} frames, "
          f"{args.epochs} epochs, batch {args.batch_size}", flush=True)
    d = synthetic(args.episodes, args.steps)
    common = dict(expert_names=("gmr_force", "gmr_distance", "visual_knn"), num_skills=2,
                  groups=d["groups"], num_groups=(4, 4, 1), alpha_index=(0, 0, 1),
                  batch_size=args.batch_size, patience=args.epochs + 1)
    base = jax.random.key(0)
    points = [{"learning_rate": lr, "init_alpha": a, "key": jax.random.fold_in(base, i)}
              for i, (lr, a) in enumerate(itertools.product((3e-3, 1e-2, 3e-2, 1e-1),
                                                            (1.0, 2.0, 4.0, 8.0)))]
    data = (d["eps"], d["label"], d["phase"], d["skill"])

    def sequential(epochs):
        return [moe.train_gate(*data, epochs=epochs, **common, **pt) for pt in points]

    def vmapped(epochs):
        return moe.train_gate_sweep(*data, points=points, epochs=epochs, **common)

    def timed(fn, epochs):
        t0 = time.perf_counter()
        out = fn(epochs)
        jax.block_until_ready([g.params for g, _ in out])
        return time.perf_counter() - t0, out

    rows = []
    for name, fn in (("16 sequential train_gate", sequential),
                     ("train_gate_sweep (one vmapped program)", vmapped)):
        warm, _ = timed(fn, 1)
        run, out = timed(fn, args.epochs)
        rows.append((name, warm, run, out))
    seq, vm = rows[0][3], rows[1][3]
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for (ga, _), (gb, _) in zip(seq, vm)
               for a, b in zip(jax.tree.leaves(ga.params), jax.tree.leaves(gb.params)))
    width = max(len(r[0]) for r in rows)
    print(f"{'method':<{width}}  warm-up 1 epoch [s]  {args.epochs} epochs [s]")
    for name, warm, run, _ in rows:
        print(f"{name:<{width}}  {warm:19.2f}  {run:12.2f}")
    speedup = rows[0][2] / rows[1][2]
    print(f"speed-up of the vmapped sweep: {speedup:.1f}x "
          f"(largest parameter difference to the sequential gates: {diff:.1e})")
    return speedup


if __name__ == "__main__":
    main()

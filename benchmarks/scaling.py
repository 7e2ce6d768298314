"""Scaling of the sharded paths over the devices of one host (``ivadjax.parallel``).

For each device count of ``--devices`` (a mesh over the first N devices), measures:

1. MJX rollout steps per second (``ivadjax.sim._mjx_backend.simulate`` with ``mesh=``;
   ``--jobs-per-device`` jobs per device, weak scaling; one step = one physics step of
   one job);
2. gate-training throughput, episodes per second (``ivadjax.moe.train_gate`` data
   parallel with ``mesh=``, ``--gate-batch-per-device`` episodes per device in each
   minibatch, weak scaling);
3. k-NN queries per second against one bank of ``--bank-rows`` x 384 float32 rows,
   generated directly on the devices, one block each (``knn_sharded``; strong scaling;
   a bank larger than one card's memory is reported as not fitting there);
4. EM iterations per second at ``--em-samples`` samples (D = 9, K = 10, full
   covariance; ``fit_gmm_sharded`` with the random initialisation, strong scaling).

Each rate is the best of ``--repeats`` calls after a first, compiling one. The
efficiency is the rate per device over that of the smallest device count measured:
1.0 is linear scaling (weak scaling: the rate should grow with N; strong scaling: the
time per call should fall as 1/N).

Examples::

    python benchmarks/scaling.py --devices 1 2 4 8 --json scaling.json      # GPUs
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
        python benchmarks/scaling.py --devices 1 2 4 --small                 # CPU smoke run

On a CPU the forced host devices share its cores, so the figures only show that every
path runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

try:
    import ivadjax  # noqa: F401
except ImportError:  # running from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from ivadjax import moe, parallel as par
from ivadjax._mesh import AXIS
from _timing import timed  # benchmarks/_timing.py


def _best(fn, repeats: int) -> float:
    """Seconds of the fastest of ``repeats`` calls of ``fn`` after a first one."""
    return min(timed(fn, repeats)[0])


def _mesh(n: int):
    return par.make_mesh(n) if n > 1 else None


def rollout_rate(n: int, jobs_per_device: int, repeats: int) -> float:
    from ivadjax.sim import _mjx_backend as mb, make_task
    from sim import _plans, _steps  # benchmarks/sim.py

    task = make_task("box_grasp")
    jobs = jobs_per_device * n
    plans = mb.Plan(*[np.asarray(f) for f in _plans(task, jobs)])
    mesh = _mesh(n)
    return _steps(task, jobs) / _best(lambda: mb.simulate(task, plans, mesh=mesh), repeats)


def _gate_data(b: int, t: int = 120, e: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    label = np.zeros((b, t), bool)
    eps = rng.uniform(0.0, 0.9, (b, t, e)).astype(np.float32)
    for i in np.flatnonzero(rng.random(b) < 0.5):
        s = int(rng.integers(1, t - 20))
        label[i, s:s + 20] = True
        eps[i, s:s + 20, i % e] = rng.uniform(2.0, 4.0, 20)
    phase = np.tile(np.linspace(0, 1, t, dtype=np.float32), (b, 1))
    return eps, label, phase, np.zeros((b, t), np.int32)


def gate_rate(n: int, batch_per_device: int, batches: int, epochs: int, repeats: int) -> float:
    batch = batch_per_device * n
    # 80 % of the episodes train (``val_fraction`` 0.2): ``batches`` minibatches an epoch
    b = int(np.ceil(batch * batches / 0.8)) + 1
    data = _gate_data(b)
    kw = dict(key=jax.random.key(0), expert_names=tuple("abcd"), num_skills=1, epochs=epochs,
              batch_size=batch, patience=epochs + 1, mesh=_mesh(n))
    sec = _best(lambda: moe.train_gate(*data, **kw)[0].params, repeats)
    return batch * batches * epochs / sec


def _sharded_normal(key, shape, mesh):
    if mesh is None:
        return jax.jit(lambda k: jax.random.normal(k, shape, jnp.float32))(key)
    return jax.jit(lambda k: jax.random.normal(k, shape, jnp.float32),
                   out_shardings=NamedSharding(mesh, P(AXIS)))(key)


def knn_rate(n: int, rows: int, queries: int, repeats: int):
    from ivadjax.knn import knn

    mesh = _mesh(n)
    try:
        bank = _sharded_normal(jax.random.key(1), (rows - rows % n, 384), mesh)
        q = jax.random.normal(jax.random.key(2), (queries, 384), jnp.float32)
        fn = ((lambda: knn(q, bank, 10)) if mesh is None
              else (lambda: par.knn_sharded(q, bank, 10, mesh=mesh)))
        return queries / _best(fn, repeats)
    except Exception as err:  # noqa: BLE001 - out of device memory: the bank does not fit
        if "RESOURCE_EXHAUSTED" in str(err) or "out of memory" in str(err).lower():
            return None
        raise


def em_rate(n: int, samples: int, iters: int, repeats: int) -> float:
    from ivadjax.gmm import fit_gmm

    mesh = _mesh(n)
    x = _sharded_normal(jax.random.key(3), (samples - samples % n, 9), mesh)
    kw = dict(key=jax.random.key(4), max_iter=iters, tol=0.0, init="random")
    fn = ((lambda: fit_gmm(x, 10, **kw)) if mesh is None
          else (lambda: par.fit_gmm_sharded(x, 10, mesh=mesh, **kw)))
    times, g = timed(fn, repeats)  # the warm-up fit compiles and says how many
    return int(np.asarray(g.n_iter)) / min(times)  # iterations each fit runs (tol 0: max_iter)


def _efficiency(rows, key):
    """Per row, the rate per device over that of the first row that has one (1.0:
    linear scaling, for weak and strong scaling alike)."""
    base = next((r for r in rows if r[key] is not None), None)
    for r in rows:
        r[key + "_eff"] = (None if r[key] is None or base is None
                           else (r[key] / r["devices"]) / (base[key] / base["devices"]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, nargs="+", default=None,
                    help="device counts (default: 1, 2, 4, ... up to all)")
    ap.add_argument("--small", action="store_true", help="tiny sizes (a CPU smoke run)")
    ap.add_argument("--jobs-per-device", type=int, default=2048)
    ap.add_argument("--gate-batch-per-device", type=int, default=256)
    ap.add_argument("--gate-batches", type=int, default=8)
    ap.add_argument("--gate-epochs", type=int, default=3)
    ap.add_argument("--bank-rows", type=int, default=50_000_000,
                    help="k-NN bank rows x 384 float32 (default 50M: 77 GB, more than one "
                    "80 GB card can hold beside the search)")
    ap.add_argument("--queries", type=int, default=1024)
    ap.add_argument("--em-samples", type=int, default=100_000_000)
    ap.add_argument("--em-iters", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip", nargs="*", default=[], choices=["rollout", "gate", "knn", "em"])
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    a = ap.parse_args(argv)
    if a.small:
        a.jobs_per_device, a.gate_batch_per_device, a.gate_batches = 16, 16, 2
        a.bank_rows, a.queries, a.em_samples, a.em_iters, a.repeats = 20_000, 64, 20_000, 3, 1
    avail = jax.device_count()
    counts = a.devices or [c for c in (1, 2, 4, 8, 16) if c <= avail]
    bad = [c for c in counts if not 1 <= c <= avail]
    if bad:
        raise SystemExit(f"--devices {bad}: JAX sees {avail} device(s)")
    dev = jax.devices()[0]
    print(f"{avail} x {dev.device_kind} ({dev.platform}), jax {jax.__version__}", flush=True)
    rows = []
    for n in counts:
        r = {"devices": n}
        if "rollout" not in a.skip:
            r["rollout_steps_s"] = rollout_rate(n, a.jobs_per_device, a.repeats)
        if "gate" not in a.skip:
            r["gate_episodes_s"] = gate_rate(n, a.gate_batch_per_device, a.gate_batches,
                                             a.gate_epochs, a.repeats)
        if "knn" not in a.skip:
            r["knn_queries_s"] = knn_rate(n, a.bank_rows, a.queries, a.repeats)
        if "em" not in a.skip:
            r["em_iters_s"] = em_rate(n, a.em_samples, a.em_iters, a.repeats)
        print("  " + ", ".join(f"{k} {v:,.4g}" if isinstance(v, float) else f"{k} {v}"
                               for k, v in r.items()), flush=True)
        rows.append(r)
    keys = [k for k in ("rollout_steps_s", "gate_episodes_s", "knn_queries_s", "em_iters_s")
            if k in rows[0]]
    for k in keys:
        _efficiency(rows, k)
    head = "| devices | " + " | ".join(f"{k} | eff" for k in keys) + " |"
    print(head)
    print("|---" * (1 + 2 * len(keys)) + "|")
    for r in rows:
        cells = []
        for k in keys:
            v, e = r[k], r[k + "_eff"]
            cells += ["does not fit" if v is None else f"{v:,.4g}",
                      "" if e is None else f"{e:.2f}"]
        print(f"| {r['devices']} | " + " | ".join(cells) + " |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": dev.device_kind, "platform": dev.platform, "rows": rows,
                       "args": vars(a)}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

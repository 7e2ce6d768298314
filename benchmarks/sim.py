"""Benchmark of ivadjax.sim: environment steps per second, MJX against native MuJoCo.

Measures, in one run:

1. the end-to-end time of ``sim.rollout(task, key, N)`` in a fresh process, compilation
   included (N = 16,384 on an accelerator; the default anomaly mix simulates a nominal
   twin per anomalous episode, so 1.5 N jobs);
2. MJX physics steps per second at each batch size (``--sizes``), compilation reported
   separately;
3. native ``mujoco.rollout`` steps per second on all CPU cores, for the same plans;

and prints a table with the ratios. One environment step = one physics step of one job.

Examples::

    python benchmarks/sim.py                               # accelerator defaults
    JAX_PLATFORMS=cpu python benchmarks/sim.py --sizes 64,256 --episodes 256
    python benchmarks/sim.py --no-mjx --no-native --no-e2e --render   # renderer frames/s only

``--render`` times MuJoCo's renderer alone (EGL; frames of ``--render-episodes``
episodes of joint positions around the model's rest pose, ``--image-size`` pixels,
with segmentation or without) for each renderer process count of ``--render-workers``
(default: 1 and ``_render.default_workers()``), and prints frames per second, the
speed-up over one process, and the pool's start-up time.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (before mujoco is imported)

try:
    import ivadjax  # noqa: F401
except ImportError:  # running from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import jax.numpy as jnp
import numpy as np

from ivadjax import sim
from ivadjax.sim import _mjx_backend, _native_backend, _render, _rollout


def _plans(task, n: int, seed: int = 0):
    """Plans of ``n`` jobs of the default mix (anomalous and normal alike)."""
    key = jax.random.PRNGKey(seed)
    k_kind, k_ep, k_an, _ = jax.random.split(key, 4)
    kinds = _rollout._assign_kinds(task, k_kind, n, None)
    ep_keys = _rollout._stack_keys(k_ep, n)
    an_keys = _rollout._stack_keys(k_an, n)
    plans, _ = _rollout._plan_fn(task)(ep_keys, an_keys, jnp.asarray(kinds), jnp.ones(n, bool))
    return jax.block_until_ready(plans)


def _steps(task, n: int) -> int:
    return n * task.num_frames * task.substeps


def bench_mjx(task, n: int, repeats: int) -> dict:
    plans = _plans(task, n)
    fn = _mjx_backend.simulate_fn(task)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(plans))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(plans))
        times.append(time.perf_counter() - t0)
    run = min(times)
    return dict(backend="mjx", B=n, run_s=run, compile_s=first - run, steps_per_s=_steps(task, n) / run)


def bench_native(task, n: int, nthread: int, repeats: int) -> dict:
    plans = {k: np.asarray(v) for k, v in _plans(task, n)._asdict().items()}
    _native_backend.simulate(task, {k: v[:2] for k, v in plans.items()}, nthread=nthread)  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _native_backend.simulate(task, plans, nthread=nthread)
        times.append(time.perf_counter() - t0)
    run = min(times)
    return dict(backend=f"native ({nthread} threads)", B=n, run_s=run, compile_s=0.0, steps_per_s=_steps(task, n) / run)


def compile_check(task, batches, chunk_size) -> None:
    """MJX rollouts of several batch sizes: seconds each and compiled simulator shapes."""
    fn = _mjx_backend.simulate_fn(task)
    print(f"\ncompile check: MJX rollouts of {batches} episodes (chunk size "
          f"{chunk_size or 'default'}) on {jax.devices()[0].device_kind}")
    for i, b in enumerate(batches):
        t0 = time.perf_counter()
        ep = sim.rollout(task, jax.random.PRNGKey(10 + i), b, backend="mjx", chunk_size=chunk_size)
        jax.block_until_ready(ep.features)
        size = fn._cache_size() if hasattr(fn, "_cache_size") else "?"
        print(f"  B={b:>6}: {time.perf_counter() - t0:7.1f} s, compiled simulator shapes so far: {size}", flush=True)


def bench_render(args) -> None:
    """Frames per second of MuJoCo's renderer for several renderer process counts."""
    from ivadjax.sim._model import load_model

    task = sim.make_task(args.task, image_size=args.image_size)
    m = load_model(task.spec.xml)
    Tf = len(range(task.frame_every - 1, task.num_frames, task.frame_every))
    B = args.render_episodes
    rng = np.random.default_rng(0)
    qpos = (np.asarray(m.qpos0, np.float32) + rng.uniform(-0.3, 0.3, (B, Tf, m.nq))).astype(np.float32)
    mocap = np.broadcast_to(np.asarray(m.body_pos[m.body_mocapid >= 0], np.float32)[None], (B, m.nmocap, 3))
    counts = ([int(w) for w in args.render_workers.split(",")] if args.render_workers
              else sorted({1, _render.default_workers()}))
    n = B * Tf
    print(f"\nrender: {task.name}, {B} episodes x {Tf} frames = {n} frames of {args.image_size}x"
          f"{args.image_size}{' + segmentation' if args.segmentation else ''}; MUJOCO_GL="
          f"{os.environ.get('MUJOCO_GL')}; {_render._cores()} CPU cores; default workers "
          f"{_render.default_workers()}", flush=True)
    saved = _render.MIN_PARALLEL_FRAMES
    _render.MIN_PARALLEL_FRAMES = 0  # time the pool at any size
    base = None
    ref = None
    print(f"{'workers':>8}{'frames/s':>12}{'speed-up':>10}{'start-up s':>12}{'same frames':>13}")
    try:
        for w in counts:
            t0 = time.perf_counter()  # start the pool (and each worker's GL context) once
            _render.render_frames(task, qpos[: 2 * w], mocap[: 2 * w], segmentation=args.segmentation, workers=w)
            startup = time.perf_counter() - t0
            t0 = time.perf_counter()
            rgb, _ = _render.render_frames(task, qpos, mocap, segmentation=args.segmentation, workers=w)
            fps = n / (time.perf_counter() - t0)
            base = base or fps
            same = "-" if ref is None else ("yes" if np.array_equal(rgb, ref) else "NO")
            ref = rgb if ref is None else ref
            print(f"{w:>8}{fps:>12,.0f}{fps / base:>9.2f}x{startup:>12.1f}{same:>13}", flush=True)
    finally:
        _render.MIN_PARALLEL_FRAMES = saved


def main(argv=None) -> int:
    accel = jax.default_backend() != "cpu"
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="box_grasp", choices=sim.task_names())
    p.add_argument("--sizes", default="1024,4096,16384" if accel else "64,256", help="MJX batch sizes")
    p.add_argument("--native-size", type=int, default=None, help="jobs for the native backend (default: 1024, CPU: 256)")
    p.add_argument("--episodes", type=int, default=16384 if accel else 256, help="episodes of the end-to-end rollout")
    p.add_argument("--chunk-size", type=int, default=None, help="jobs per simulator call in the end-to-end rollout")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-mjx", action="store_true", help="skip the MJX sizes")
    p.add_argument("--no-native", action="store_true", help="skip the native backend")
    p.add_argument("--no-e2e", action="store_true", help="skip the end-to-end rollout")
    p.add_argument("--render", action="store_true", help="also time frame rendering (needs an OpenGL context)")
    p.add_argument("--compile-check", default=None,
                   help="comma-separated batch sizes: roll each out with MJX and print the time and the "
                        "number of compiled simulator shapes (one per task and chunk size expected; on an "
                        "accelerator the default chunk size follows the batch, in sixteenths of max_chunk)")
    p.add_argument("--render-workers", default=None,
                   help="comma-separated renderer process counts (default: 1 and the default count)")
    p.add_argument("--render-episodes", type=int, default=64)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--segmentation", action="store_true", help="render segmentation too")
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    native_n = args.native_size or (1024 if accel else 256)
    nthread = _native_backend.default_threads()
    task = sim.make_task(args.task)

    print(f"ivadjax.sim benchmark: task={task.name}, T={task.num_frames} control frames x "
          f"{task.substeps} physics steps, jax {jax.__version__} on {jax.devices()[0].device_kind} "
          f"({jax.default_backend()}), {nthread} CPU threads, python {platform.python_version()}", flush=True)
    print(f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)

    if not args.no_e2e:
        t0 = time.perf_counter()
        ep = sim.rollout(task, jax.random.PRNGKey(0), args.episodes, render=False, chunk_size=args.chunk_size)
        jax.block_until_ready(ep.features)
        e2e = time.perf_counter() - t0
        jobs = args.episodes + int((np.asarray(ep.anomaly) > 0).sum())
        backend = "native" if jax.default_backend() == "cpu" else "mjx"
        print(f"end-to-end: {args.episodes} episodes of {task.name} ({jobs} jobs with twins, {backend}) in "
              f"{e2e:.1f} s including compilation ({_steps(task, jobs) / e2e:,.0f} steps/s overall; "
              f"{'meets' if e2e < 60 else 'misses'} the 60 s target)", flush=True)

    rows = []
    if not args.no_native:
        rows.append(bench_native(task, native_n, nthread, args.repeats))
        print(f"  native B={native_n}: {rows[-1]['steps_per_s']:,.0f} steps/s", flush=True)
    if not args.no_mjx:
        for n in sizes:
            rows.append(bench_mjx(task, n, args.repeats))
            print(f"  mjx B={n}: {rows[-1]['steps_per_s']:,.0f} steps/s (compile {rows[-1]['compile_s']:.1f} s)", flush=True)

    native = next((r["steps_per_s"] for r in rows if r["backend"].startswith("native")), None)
    print()
    print(f"{'backend':<22}{'B':>8}{'steps/s':>16}{'run s':>10}{'compile s':>11}{'vs native':>11}")
    for r in rows:
        ratio = f"{r['steps_per_s'] / native:.2f}x" if native else "-"
        print(f"{r['backend']:<22}{r['B']:>8}{r['steps_per_s']:>16,.0f}{r['run_s']:>10.2f}{r['compile_s']:>11.1f}{ratio:>11}")

    if args.compile_check:
        compile_check(task, [int(b) for b in args.compile_check.split(",") if b], args.chunk_size)
    if args.render:
        bench_render(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reproduce the CPU stall of two batched LAPACK calls in one jitted program.

``docs/gmm.md`` ("Per-frame algebra without LAPACK") says why the GMR expert's
per-frame algebra is element-wise: on the CPU, jaxlib's batched LAPACK kernels
(``lapack_strsm_ffi``, ``lapack_spotrf_ffi``) split a large batch over XLA's thread
pool and wait for the parts, and two such calls side by side in one program can each
hold a thread and wait for ever. This script runs the smallest case in a child
process and reports whether each variant finished within a time limit:

* ``one_solve``: one ``solve_triangular`` over N 3x3 systems (finishes);
* ``two_solves``: two independent ones in one jitted function (the stall);
* ``two_unrolled``: the same two through ``solve_lower_small``, the
  element-wise forward substitution in
  ``ivadjax/gmm/_small_linalg.py`` that the GMR expert uses (finishes).

Whether the stall shows depends on the thread pool's size: it needs a pool with
fewer free threads than the program has parallel LAPACK calls (the 2-core CPU of the
project's CI; ``--threads 2`` runs the child on 2 cores of a larger machine).
A stall is not a crash: the child process is killed after ``--timeout`` seconds.

    python tools/lapack_hang.py [--n 100000] [--calls 20] [--timeout 60] [--threads 2]
    python tools/lapack_hang.py --variants two_unrolled    # the form in use
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time

VARIANTS = ("one_solve", "two_solves", "two_unrolled")


def _child(variant: str, n: int, threads: int, calls: int, queue) -> None:
    if threads:  # XLA sizes its CPU pool from the cores this process may run on
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:threads])
    import jax
    import jax.numpy as jnp
    import jax.scipy.linalg as jsl
    import numpy as np

    from ivadjax.gmm._small_linalg import solve_lower_small  # the GMR expert's own form

    rng = np.random.default_rng(0)
    a = rng.normal(size=(2, n, 3, 3)).astype(np.float32)
    spd = a @ np.swapaxes(a, -1, -2) + 3.0 * np.eye(3, dtype=np.float32)
    b = rng.normal(size=(2, n, 3)).astype(np.float32)

    # each system's lower triangle is taken inside the program, as the GMR expert
    # computes its factors there
    def lapack(m, x):
        return jsl.solve_triangular(jnp.tril(m), x[..., None], lower=True)[..., 0]

    def unrolled(m, x):
        return solve_lower_small(jnp.tril(m), x)

    # each solution reduced on its own (as each modality's distances are), so that
    # the two branches are independent work the runtime may run side by side
    fns = {
        "one_solve": lambda m, x: lapack(m[0], x[0]).sum(),
        "two_solves": lambda m, x: lapack(m[0], x[0]).sum() + lapack(m[1], x[1]).sum(),
        "two_unrolled": lambda m, x: unrolled(m[0], x[0]).sum() + unrolled(m[1], x[1]).sum(),
    }
    fn = jax.jit(fns[variant])
    args = (jnp.asarray(spd), jnp.asarray(b))
    for _ in range(calls):
        fn(*args).block_until_ready()
    queue.put("done")


def run_variant(variant: str, n: int, timeout: float, threads: int, calls: int) -> str:
    """``'finished in X s'`` or ``'no result after T s (stalled)'`` for one variant."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(variant, n, threads, calls, queue), daemon=True)
    t0 = time.perf_counter()
    proc.start()
    proc.join(timeout)
    if proc.is_alive():
        proc.kill()
        proc.join()
        return f"no result after {timeout:.0f} s (stalled)"
    if proc.exitcode != 0 or queue.empty():
        return f"failed (exit code {proc.exitcode})"
    return f"finished in {time.perf_counter() - t0:.1f} s (start-up and compiling included)"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=100_000, help="systems per call (default 100000)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per variant")
    p.add_argument("--threads", type=int, default=0,
                   help="run on this many cores (XLA's CPU pool follows; 0: all)")
    p.add_argument("--calls", type=int, default=20, help="calls of the jitted function")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    a = p.parse_args(argv)
    for name, value in (("--n", a.n), ("--calls", a.calls)):
        if value < 1:
            print(f"{name} must be at least 1, got {value}", file=sys.stderr)
            return 2
    if a.timeout <= 0 or a.threads < 0:
        print("--timeout must be positive and --threads at least 0", file=sys.stderr)
        return 2
    print(f"{a.n} 3x3 lower-triangular systems per call, {a.calls} calls, "
          f"cores: {a.threads or len(os.sched_getaffinity(0))}")
    for v in a.variants:
        print(f"{v:>13}: {run_variant(v, a.n, a.timeout, a.threads, a.calls)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

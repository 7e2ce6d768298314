"""Exact cosine k-NN and patch-bank scoring: ivadjax against faiss and a naive JAX search.

Run from the repository root:

    python benchmarks/knn.py                 # CPU table (faiss column if faiss is installed)
    python benchmarks/knn.py --gpu-sweep     # per-image latency for banks of 10k .. 1M patches

Every competitor runs in this one process on the same arrays; repeats are
interleaved (a, b, c, a, b, c, ...) so that load from other processes hits all of
them alike, and the table reports the best and the median time and the ratios
of the best times.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ivadjax import knn as K  # noqa: E402

try:  # faiss is a benchmark peer only; the GPU image does not have it.
    import faiss  # noqa: E402
except ImportError:  # pragma: no cover
    faiss = None


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


CPU_TIMES: dict = {}  # name -> [process CPU seconds, ...] of the last interleaved() run


def interleaved(fns: dict, repeats: int) -> dict:
    """{name: [wall seconds, ...]} timing each fn ``repeats`` times, interleaved, after one warm-up.

    The process CPU time of each call (all threads) goes to ``CPU_TIMES``: on a shared
    machine it is less sensitive than wall time to other processes' load.
    """
    for f in fns.values():
        f()
    times = {name: [] for name in fns}
    CPU_TIMES.clear()
    CPU_TIMES.update({name: [] for name in fns})
    for _ in range(repeats):
        for name, f in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            f()
            times[name].append(time.perf_counter() - t0)
            CPU_TIMES[name].append(time.process_time() - c0)
    return times


def print_table(title: str, times: dict, unit_div: float = 1.0, unit: str = "ms", ref_names=("faiss", "naive")):
    print(f"\n{title}")
    best = {n: min(t) for n, t in times.items()}
    refs = [r for r in ref_names if r in best]
    head = f"{'method':34s} {'best ' + unit:>10s} {'median ' + unit:>10s}" + "".join(f" {'/ ' + r:>9s}" for r in refs)
    head += f" {'cpu ' + unit:>10s}"
    print(head)
    print("-" * len(head))
    for n, t in times.items():
        row = f"{n:34s} {best[n] * 1e3 / unit_div:10.2f} {statistics.median(t) * 1e3 / unit_div:10.2f}"
        row += "".join(f" {best[n] / best[r]:9.2f}" for r in refs)
        cpu = CPU_TIMES.get(n)
        row += f" {min(cpu) * 1e3 / unit_div:10.2f}" if cpu else ""
        print(row)
    print("(ratios are of the best wall times; cpu = least process CPU time of one call, all threads)")


def bench_search(m: int, q: int, c: int, k: int, repeats: int):
    rng = np.random.default_rng(0)
    bank = _unit(rng.standard_normal((m, c))).astype(np.float32)
    queries = _unit(rng.standard_normal((q, c))).astype(np.float32)
    bank_j, queries_j = jnp.asarray(bank), jnp.asarray(queries)

    # Full float32 products like ivadjax's search (the default would be TF32 on GPUs).
    naive = jax.jit(lambda a, b: jax.lax.top_k(
        jnp.dot(a, b.T, precision=jax.lax.Precision.HIGHEST), k))
    fns = {}
    if faiss is not None:
        index = faiss.IndexFlatIP(c)
        index.add(bank)
        fns["faiss IndexFlatIP"] = lambda: index.search(queries, k)
    fns["naive jnp (matmul + lax.top_k)"] = lambda: jax.block_until_ready(naive(queries_j, bank_j))
    fns["ivadjax.knn.knn"] = lambda: jax.block_until_ready(K.knn(queries_j, bank_j, k))

    # Exactness: ivadjax against faiss (or the naive search) on these arrays.
    sims, idx = K.knn(queries_j, bank_j, k)
    if faiss is not None:
        d_ref, i_ref = index.search(queries, k)
        peer = "faiss"
    else:
        d_ref, i_ref = (np.asarray(a) for a in naive(queries_j, bank_j))
        peer = "naive"
    agree = float(np.mean(np.asarray(idx) == i_ref))
    err = float(np.abs(np.asarray(sims) - d_ref).max())

    times = interleaved(fns, repeats)
    short = {n: n.split(" ")[0] if n.startswith(("faiss", "naive")) else n for n in times}
    times = {short[n]: t for n, t in times.items()}
    cpu = {short[n]: t for n, t in CPU_TIMES.items()}
    CPU_TIMES.clear()
    CPU_TIMES.update(cpu)
    qc, mc = K.default_chunks(q, m, c)
    print_table(
        f"exact cosine k-NN: bank {m:,} x {c}, {q:,} queries, k={k}  "
        f"(ivadjax tile {qc} x {mc}; index agreement with {peer} {agree:.4f}, max |sim diff| {err:.1e})",
        times,
    )


def bench_scoring(n_images: int, p: int, c: int, g: int, batch: int, k: int, top_images: int, repeats: int, key):
    """Cost per query image: two-stage (seed 001) against PatchCore over the whole bank / a coreset."""
    rng = np.random.default_rng(1)
    grid = (int(np.sqrt(p)), int(np.sqrt(p)))
    bank_p = rng.standard_normal((n_images, p, c)).astype(np.float32)
    bank_g = rng.standard_normal((n_images, g)).astype(np.float32)
    q_p = jnp.asarray(rng.standard_normal((batch, p, c)), jnp.float32)
    q_g = jnp.asarray(rng.standard_normal((batch, g)), jnp.float32)
    t0 = time.perf_counter()
    bank = K.build_bank(bank_p, bank_g, coreset_ratio=0.1, key=key)
    jax.block_until_ready(bank.coreset_patches)
    t_core = time.perf_counter() - t0
    full = K.Bank(bank.patches, bank.global_features, grid=bank.grid)

    def run(b, **kw):
        return lambda: jax.block_until_ready(K.score(b, q_p, q_g, k=k, grid=grid, **kw))

    fns = {
        f"two-stage (top_images={top_images})": run(full, top_images=top_images),
        "PatchCore, whole bank": run(full, mode="patchcore"),
        "PatchCore, 10% coreset": run(bank, mode="patchcore"),
    }
    times = interleaved(fns, repeats)
    print_table(
        f"scoring cost per image: bank {n_images} images x {p} patches x {c} ({n_images * p:,} patches), "
        f"batch {batch}, k={k}  (10% coreset built in {t_core:.1f} s)",
        times,
        unit_div=batch,
        unit="ms/img",
        ref_names=(f"two-stage (top_images={top_images})",),
    )


def gpu_sweep(c: int, g: int, p: int, k: int, top_images: int, repeats: int, sizes):
    """Latency of one frame (stream scorer, jit once) for growing banks."""
    print(f"\nper-image latency, one frame at a time ({jax.devices()[0].device_kind}); P={p}, C={c}, k={k}")
    head = (
        f"{'bank patches':>12s} {'images':>7s} {'two-stage ms':>13s} {'PatchCore ms':>13s} {'knn 1 img ms':>13s}"
        f" {'two-stage B=32 ms/img':>22s}"
    )
    print(head)
    print("-" * len(head))
    rng = np.random.default_rng(2)
    for m in sizes:
        n = max(top_images, m // p)
        bank = K.build_bank(
            jnp.asarray(rng.standard_normal((n, p, c), dtype=np.float32)),
            jnp.asarray(rng.standard_normal((n, g), dtype=np.float32)),
        )
        q = jnp.asarray(rng.standard_normal((p, c), dtype=np.float32))
        qg = jnp.asarray(rng.standard_normal((g,), dtype=np.float32))
        qb = jnp.asarray(rng.standard_normal((32, p, c), dtype=np.float32))
        qbg = jnp.asarray(rng.standard_normal((32, g), dtype=np.float32))
        two = K.make_stream_scorer(bank, k=k, top_images=top_images)
        pc = K.make_stream_scorer(bank, k=k, mode="patchcore")
        keys = bank.patches.reshape(-1, c)
        fns = {
            "two": lambda: jax.block_until_ready(two(q, qg)),
            "pc": lambda: jax.block_until_ready(pc(q, qg)),
            "knn": lambda: jax.block_until_ready(K.knn(q, keys, k)),
            "batch": lambda: jax.block_until_ready(K.score(bank, qb, qbg, k=k, top_images=top_images)),
        }
        t = interleaved(fns, repeats)
        print(
            f"{n * p:12,d} {n:7d} {min(t['two']) * 1e3:13.3f} {min(t['pc']) * 1e3:13.3f} {min(t['knn']) * 1e3:13.3f}"
            f" {min(t['batch']) * 1e3 / 32:22.3f}",
            flush=True,
        )
        del bank, keys, two, pc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bank", type=int, default=39_200, help="bank rows for the search table")
    ap.add_argument("--queries", type=int, default=1_568)
    ap.add_argument("--dim", type=int, default=384)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None, help="faiss OpenMP threads (default: all cores)")
    ap.add_argument("--skip-search", action="store_true")
    ap.add_argument("--skip-scoring", action="store_true")
    ap.add_argument("--score-images", type=int, default=200, help="bank images for the scoring table")
    ap.add_argument("--score-batch", type=int, default=8)
    ap.add_argument("--top-images", type=int, default=10)
    ap.add_argument("--gpu-sweep", action="store_true", help="per-image latency for banks of 10k .. 1M patches")
    ap.add_argument(
        "--sweep-sizes", type=str, default="10000,30000,100000,300000,1000000", help="bank sizes for --gpu-sweep"
    )
    args = ap.parse_args(argv)

    cores = os.cpu_count()
    if faiss is not None:
        faiss.omp_set_num_threads(args.threads or cores)
    print(
        f"jax {jax.__version__} on {jax.default_backend()} ({jax.devices()[0].device_kind}), "
        f"python {platform.python_version()}, {cores} cores, "
        f"faiss {faiss.__version__ + f' ({faiss.omp_get_max_threads()} threads)' if faiss is not None else 'not installed'}"
    )
    if args.gpu_sweep:
        sizes = [int(s) for s in args.sweep_sizes.split(",")]
        gpu_sweep(args.dim, args.dim, 196, args.k, args.top_images, args.repeats, sizes)
        bench_search(args.bank, args.queries, args.dim, args.k, args.repeats)
        return
    if not args.skip_search:
        bench_search(args.bank, args.queries, args.dim, args.k, args.repeats)
    if not args.skip_scoring:
        bench_scoring(
            args.score_images, 196, args.dim, args.dim, args.score_batch, args.k, args.top_images,
            max(3, args.repeats // 2), jax.random.key(0),
        )


if __name__ == "__main__":
    main()

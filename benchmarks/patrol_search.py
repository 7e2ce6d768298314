"""Search time per image of the patrol study: exact whole-bank search vs the two-stage search.

Seed 001 (section 5) times its k-NN per image. This script does the same for banks of
the patrol study's shapes (N bank images of a 14x14 patch grid, C = 512 patch channels,
G = 1280 global channels, as MobileNetV2 / EfficientNet-Lite0 give at 224x224), with
random unit features (search time does not depend on the values), on the device jax
runs on (CPU here; CUDA on a GPU machine). Repeats are interleaved so that load from
other processes hits both methods alike.

    python benchmarks/patrol_search.py                    # banks of 400, 1600, 6400 images
    python benchmarks/patrol_search.py --bank 1600 --queries 64 --k 10
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402

from ivadjax import knn as K  # noqa: E402


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _case(n_bank, queries, grid, c, g, k, repeats, rng):
    p = grid * grid
    bank = K.build_bank(_unit(rng.standard_normal((n_bank, p, c))), _unit(rng.standard_normal((n_bank, g))))
    qp = jax.device_put(_unit(rng.standard_normal((queries, p, c))))
    qg = jax.device_put(_unit(rng.standard_normal((queries, g))))
    runs = {
        "exact whole bank": lambda: K.score(bank, qp, qg, k=k, refine=0, mode="patchcore")[1].block_until_ready(),
        "two-stage": lambda: K.score(bank, qp, qg, k=k, top_images=min(k, n_bank), refine=0)[1].block_until_ready(),
    }
    for fn in runs.values():
        fn()  # compile
    times = {name: [] for name in runs}
    for _ in range(repeats):
        for name, fn in runs.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: (1000 * min(v) / queries, 1000 * statistics.median(v) / queries) for name, v in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bank", type=int, nargs="+", default=[400, 1600, 6400], help="bank images")
    ap.add_argument("--queries", type=int, default=64)
    ap.add_argument("--grid", type=int, default=14)
    ap.add_argument("--channels", type=int, default=512)
    ap.add_argument("--global-dim", type=int, default=1280)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    device = f"{dev.platform} {getattr(dev, 'device_kind', '')} ({os.cpu_count()} CPU cores)"
    rng = np.random.default_rng(0)
    print(f"device: {device}; {args.queries} queries, {args.grid}x{args.grid} patches, C={args.channels}, "
          f"G={args.global_dim}, k={args.k}")
    print("| bank images | bank patches | exact whole bank: best / median (ms/image) | "
          "two-stage: best / median (ms/image) | speed-up |")
    print("|---|---|---|---|---|")
    for n in args.bank:
        r = _case(n, args.queries, args.grid, args.channels, args.global_dim, args.k, args.repeats, rng)
        e, t = r["exact whole bank"], r["two-stage"]
        print(f"| {n} | {n * args.grid ** 2} | {e[0]:.3f} / {e[1]:.3f} | {t[0]:.3f} / {t[1]:.3f} | "
              f"{e[0] / t[0]:.1f}x |", flush=True)


if __name__ == "__main__":
    main()

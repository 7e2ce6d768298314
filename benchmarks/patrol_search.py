"""Search time per image of the patrol study: exact whole-bank search vs the two-stage search.

Seed 001 (section 5) times its k-NN per image. This script does the same for banks of
the patrol study's shapes (N bank images of a 14x14 patch grid, C = 512 patch channels,
G = 1280 global channels, as MobileNetV2 / EfficientNet-Lite0 give at 224x224), with
random unit features (search time does not depend on the values), on the device jax
runs on (CPU here; CUDA on a GPU machine; ``JAX_PLATFORMS=cpu`` forces the CPU), named
in the output. Repeats are interleaved so that load from other processes hits both
methods alike. Times are per query image, after compilation, the best and the median
of the repeats.

    python benchmarks/patrol_search.py                          # banks of 400, 1600, 6400 images
    python benchmarks/patrol_search.py --bank-images 200 2000 --queries 64 --k 10
    python benchmarks/patrol_search.py --bank-images 2000 --json search.json
"""

from __future__ import annotations

import argparse
import json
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


def _device() -> str:
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return f"cpu ({os.cpu_count()} cores)"
    return f"{dev.platform} {getattr(dev, 'device_kind', '')} ({os.cpu_count()} CPU cores)"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bank-images", "--bank", dest="bank_images", type=int, nargs="+",
                    default=[400, 1600, 6400], help="bank sizes in images (one row each)")
    ap.add_argument("--queries", type=int, default=64, help="query images per timed call")
    ap.add_argument("--grid", type=int, default=14, help="patch grid side (14 at 224 px)")
    ap.add_argument("--channels", type=int, default=512)
    ap.add_argument("--global-dim", type=int, default=1280)
    ap.add_argument("--k", type=int, default=10, help="neighbours per patch; stage 1 keeps k images")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    for name in ("queries", "grid", "channels", "global_dim", "k", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if min(args.bank_images) < 1:
        ap.error(f"--bank-images must be >= 1, got {args.bank_images}")
    device = _device()
    rng = np.random.default_rng(0)
    print(f"device: {device}; jax {jax.__version__}; {args.queries} queries, {args.grid}x{args.grid} "
          f"patches, C={args.channels}, G={args.global_dim}, k={args.k}")
    print("| bank images | bank patches | exact whole bank: best / median (ms/image) | "
          "two-stage: best / median (ms/image) | speed-up | device |")
    print("|---|---|---|---|---|---|")
    rows = []
    for n in args.bank_images:
        r = _case(n, args.queries, args.grid, args.channels, args.global_dim, args.k, args.repeats, rng)
        e, t = r["exact whole bank"], r["two-stage"]
        print(f"| {n} | {n * args.grid ** 2} | {e[0]:.3f} / {e[1]:.3f} | {t[0]:.3f} / {t[1]:.3f} | "
              f"{e[0] / t[0]:.1f}x | {device} |", flush=True)
        rows.append({"bank_images": n, "bank_patches": n * args.grid ** 2,
                     "exact_ms_best": e[0], "exact_ms_median": e[1],
                     "two_stage_ms_best": t[0], "two_stage_ms_median": t[1]})
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device, "jax": jax.__version__, "queries": args.queries,
                       "grid": args.grid, "channels": args.channels, "global_dim": args.global_dim,
                       "k": args.k, "repeats": args.repeats, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()

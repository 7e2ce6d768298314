"""EM time per iteration: ivadjax.gmm.fit_gmm against gmmx and scikit-learn.

All fit the same data in one process (full covariances, a fixed number of
iterations, no early stop), so the ratios are comparable even on a noisy machine.
Per-iteration time is measured as (time for 1 + R iterations - time for 1) / R, which
removes initialisation and the final likelihood pass; compilation is excluded by
running each configuration once before timing.

Beside each size it prints the floor of one iteration: its arithmetic (FLOP) and
the bytes it must move, and the time each implies at the given peaks (defaults: an
H100 SXM, 3.35 TB/s HBM and 60 TFLOP/s float32 without tensor cores; pass your
device's). The batched case fits B independent mixtures at once (``jax.vmap`` over
B skills of n samples each, as ``fit_skill_gmr`` does) against a Python loop of B
gmmx fits. ``--variants`` also times the other E-step forms of ivadjax (private
switch; the default is chosen per platform), and ``--chunks`` the default fit with
other sample-chunk lengths (private switch; the default is 32768 samples on a CPU
and 8192 on an accelerator).

    python benchmarks/gmm.py                                  # N=100k, D=9, K=10
    python benchmarks/gmm.py --n 20000 --repeats 3 --batch 8  # quick, CPU
    python benchmarks/gmm.py --n 100000 1000000 10000000 --variants --json em.json
    python benchmarks/gmm.py --n 1000000 --chunks 32768 131072 --batch 0  # vs the default
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import warnings

import jax
import numpy as np

from _timing import timed  # benchmarks/_timing.py


def make_data(n: int, d: int, k: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, d)) * 4.0
    scales = rng.uniform(0.5, 1.5, size=(k, d))
    labels = rng.integers(0, k, n)
    return (centres[labels] + rng.normal(size=(n, d)) * scales[labels]).astype(np.float32)


def floor(n: int, d: int, k: int) -> dict:
    """Arithmetic and memory-traffic floor of one EM iteration (float32, full covariance).

    FLOP per sample and component: the triangular solve ``(x - mu_k) U_k`` (D
    subtractions and D(D+1)/2 multiply-adds), its squared norm (2D), the weighted
    moment sums ``r x x^T`` (D(D+1)/2 multiply-adds), ``r x`` (D multiply-adds) and
    ``r`` (1): ``K (2 D^2 + 7 D + 1)`` per sample; exp/log and the K x D x D parameter
    update are left out. Bytes: one read of the data, ``4 N D``, if E- and M-step
    shared one pass; ``4 N (2 D + 2 K)`` for two passes (the E-step reads x and writes
    the responsibilities, the M-step reads both), the floor used for the time.
    """
    flop = n * k * (2 * d * d + 7 * d + 1)
    return {"flop": flop, "bytes_one_pass": 4 * n * d,
            "bytes_two_pass": 4 * n * (2 * d + 2 * k)}


def best_of(fn, repeats: int) -> float:
    return min(timed(fn, repeats, warmup=0)[0])


def per_iteration(run, iters: int, repeats: int) -> float:
    """Seconds per EM iteration: run(n_iter) must block until done."""
    run(1)
    run(1 + iters)  # compile both loop lengths (gmmx compiles per max_iter)
    t1 = best_of(lambda: run(1), repeats)
    tn = best_of(lambda: run(1 + iters), repeats)
    return max(tn - t1, 1e-9) / iters


def bench_ivadjax(x, k, iters, repeats, estep=None, chunk=None):
    from ivadjax.gmm import _em, fit_gmm

    xj = jax.device_put(x)
    key = jax.random.key(0)

    def run(n_iter):
        if estep is None and chunk is None:
            g = fit_gmm(xj, k, key=key, max_iter=n_iter, tol=0.0)
        else:  # the same fit with another E-step form or chunk length (private switches)
            w = jax.numpy.ones(x.shape[0], x.dtype)
            g = _em._fit(xj, w, key, jax.numpy.float32(0.0), jax.numpy.float32(1e-6), k=k,
                         covariance_type="full", max_iter=n_iter, init="kmeans++", fixed=True,
                         block=_em._block_size(xj), estep=estep or "auto",
                         chunk=chunk or _em._chunk_length(xj))
        jax.block_until_ready(g.means)

    return per_iteration(run, iters, repeats)


def _gmmx_start(x, k):
    from gmmx import GaussianMixtureModelJax

    # Start from a sensible point (random means from the data), as a user would.
    rng = np.random.default_rng(0)
    means = x[rng.choice(len(x), k, replace=False)]
    return GaussianMixtureModelJax.from_squeezed(
        means=means, covariances=np.repeat(np.eye(x.shape[1])[None], k, 0).astype(np.float32),
        weights=np.full(k, 1.0 / k, np.float32))


def bench_gmmx(x, k, iters, repeats):
    try:
        from gmmx import EMFitter
    except ImportError:
        return None
    xj = jax.device_put(x)
    gmm0 = _gmmx_start(x, k)
    fitters = {}

    def run(n_iter):
        fitter = fitters.setdefault(n_iter, EMFitter(max_iter=n_iter, tol=0.0))
        res = fitter.fit(xj, gmm0)
        jax.block_until_ready(res.gmm.means)

    return per_iteration(run, iters, repeats)


def bench_sklearn(x, k, iters, repeats):
    try:
        from sklearn.mixture import GaussianMixture
    except ImportError:
        return None

    def run(n_iter):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ConvergenceWarning at tol=0
            GaussianMixture(k, covariance_type="full", max_iter=n_iter, tol=0.0,
                            init_params="random_from_data", random_state=0).fit(x)

    return per_iteration(run, iters, max(1, repeats - 1))


def bench_batched_ivadjax(xs, k, iters, repeats):
    """``jax.vmap`` of fit_gmm over the leading axis of ``xs[B, n, D]``."""
    from ivadjax.gmm import fit_gmm

    xj = jax.device_put(xs)
    keys = jax.random.split(jax.random.key(0), xs.shape[0])
    fits = {}

    def run(n_iter):
        fit = fits.setdefault(n_iter, jax.jit(jax.vmap(
            lambda x, key: fit_gmm(x, k, key=key, max_iter=n_iter, tol=0.0))))
        jax.block_until_ready(fit(xj, keys).means)

    return per_iteration(run, iters, repeats)


def bench_batched_gmmx(xs, k, iters, repeats):
    """A Python loop of gmmx fits, one per member of ``xs[B, n, D]``."""
    try:
        from gmmx import EMFitter
    except ImportError:
        return None
    xj = [jax.device_put(x) for x in xs]
    starts = [_gmmx_start(x, k) for x in xs]
    fitters = {}

    def run(n_iter):
        fitter = fitters.setdefault(n_iter, EMFitter(max_iter=n_iter, tol=0.0))
        out = [fitter.fit(x, g0).gmm.means for x, g0 in zip(xj, starts)]
        jax.block_until_ready(out)

    return per_iteration(run, iters, repeats)


def _row(case, impl, seconds, ours, fl, peaks):
    flop_s = fl["flop"] / (peaks["tflops"] * 1e12)
    byte_s = fl["bytes_two_pass"] / (peaks["tbs"] * 1e12)
    row = {"case": case, "implementation": impl,
           "ms_per_iteration": None if seconds is None else seconds * 1e3,
           "ratio_vs_ivadjax": None if seconds is None or ours is None else seconds / ours,
           "floor_flop": fl["flop"], "floor_bytes_one_pass": fl["bytes_one_pass"],
           "floor_bytes_two_pass": fl["bytes_two_pass"],
           "floor_ms_flop": flop_s * 1e3, "floor_ms_bytes": byte_s * 1e3}
    if seconds is not None:
        row["fraction_of_floor"] = max(flop_s, byte_s) / seconds
    return row


def _print_rows(rows):
    print(f"{'case':<22}{'implementation':<30}{'ms / iter':>11}{'x ivadjax':>11}"
          f"{'GFLOP':>9}{'MB (1|2 pass)':>17}{'floor ms flop|bytes':>22}{'% of floor':>12}")
    for r in rows:
        t = r["ms_per_iteration"]
        ms = "n/a" if t is None else f"{t:.3f}"
        ratio = "" if r["ratio_vs_ivadjax"] is None else f"{r['ratio_vs_ivadjax']:.2f}"
        frac = f"{100 * r['fraction_of_floor']:.1f}" if "fraction_of_floor" in r else ""
        mb = f"{r['floor_bytes_one_pass'] / 1e6:.0f}|{r['floor_bytes_two_pass'] / 1e6:.0f}"
        fl = f"{r['floor_ms_flop']:.4f}|{r['floor_ms_bytes']:.4f}"
        print(f"{r['case']:<22}{r['implementation']:<30}{ms:>11}{ratio:>11}"
              f"{r['floor_flop'] / 1e9:>9.2f}{mb:>17}{fl:>22}{frac:>12}", flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, nargs="+", default=[100_000], help="sample counts")
    p.add_argument("--d", type=int, default=9)
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-sklearn", action="store_true", help="skip the (slow) sklearn peer")
    p.add_argument("--sklearn-max-n", type=int, default=100_000,
                   help="run sklearn only up to this N (it takes seconds per iteration beyond)")
    p.add_argument("--no-gmmx", action="store_true")
    p.add_argument("--variants", action="store_true",
                   help="also time ivadjax's other E-step forms (rows, planes, gemm)")
    p.add_argument("--chunks", type=int, nargs="*", default=[],
                   help="also time the default fit with these sample-chunk lengths")
    p.add_argument("--batch", type=int, default=64, help="fits in the batched case (0: skip)")
    p.add_argument("--batch-n", type=int, default=5000, help="samples per batched fit")
    p.add_argument("--batch-iters", type=int, default=20)
    p.add_argument("--peak-tflops", type=float, default=60.0,
                   help="float32 peak (TFLOP/s) for the floor; H100 SXM without tensor cores")
    p.add_argument("--peak-tbs", type=float, default=3.35,
                   help="memory bandwidth (TB/s) for the floor; H100 SXM HBM3")
    p.add_argument("--json", help="also write the table to this JSON file")
    args = p.parse_args(argv)

    dev = jax.devices()[0]
    peaks = {"tflops": args.peak_tflops, "tbs": args.peak_tbs}
    header = {"jax": jax.__version__, "platform": dev.platform, "device": dev.device_kind,
              "d": args.d, "k": args.k, "iters": args.iters, "peaks": peaks}
    try:
        header["gmmx"] = importlib.metadata.version("gmmx")
    except importlib.metadata.PackageNotFoundError:
        header["gmmx"] = None
    print(f"EM, full covariance, D={args.d}, K={args.k}, {args.iters} iterations; jax "
          f"{jax.__version__}, gmmx {header['gmmx']}, on {dev.platform} ({dev.device_kind}); "
          f"floor at {args.peak_tflops:g} TFLOP/s and {args.peak_tbs:g} TB/s", flush=True)
    rows = []
    for n in args.n:
        x = make_data(n, args.d, args.k)
        case = f"N={n:,}"
        fl = floor(n, args.d, args.k)
        ours = bench_ivadjax(x, args.k, args.iters, args.repeats)
        part = [_row(case, "ivadjax fit_gmm", ours, ours, fl, peaks)]
        if args.variants:
            for estep in ("rows", "planes", "gemm"):
                t = bench_ivadjax(x, args.k, args.iters, args.repeats, estep=estep)
                part.append(_row(case, f"ivadjax E-step {estep}", t, ours, fl, peaks))
        for chunk in args.chunks:
            part.append(_row(case, f"ivadjax chunks of {chunk:,}",
                             bench_ivadjax(x, args.k, args.iters, args.repeats, chunk=chunk),
                             ours, fl, peaks))
        if not args.no_gmmx:
            part.append(_row(case, "gmmx EMFitter", bench_gmmx(x, args.k, args.iters,
                                                               args.repeats), ours, fl, peaks))
        if not args.no_sklearn and n <= args.sklearn_max_n:
            part.append(_row(case, "sklearn GaussianMixture",
                             bench_sklearn(x, args.k, args.iters, args.repeats), ours, fl, peaks))
        _print_rows(part)
        rows += part
    if args.batch > 0:
        xs = np.stack([make_data(args.batch_n, args.d, args.k, seed=s) for s in range(args.batch)])
        case = f"{args.batch} x {args.batch_n:,}"
        fl = floor(args.batch * args.batch_n, args.d, args.k)
        ours = bench_batched_ivadjax(xs, args.k, args.batch_iters, args.repeats)
        part = [_row(case, "ivadjax vmap(fit_gmm)", ours, ours, fl, peaks)]
        if not args.no_gmmx:
            part.append(_row(case, f"gmmx, loop of {args.batch} fits",
                             bench_batched_gmmx(xs, args.k, args.batch_iters, args.repeats),
                             ours, fl, peaks))
        _print_rows(part)
        rows += part
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"header": header, "rows": rows}, f, indent=1)
    return rows


if __name__ == "__main__":
    main()

"""Scoring latency of the exported GMR detector: numpy runtime vs jitted jax vs ONNX Runtime.

One process, same detector (box-grasp-like shapes: I=4 pose inputs, O=4 outputs in two
modalities, K=3 components), batch 1 (one frame, the robot's case) and batch 1000. Each
figure is the median of `--repeats` timed calls after warm-up (compilation excluded);
the jax figure includes `block_until_ready` and host transfer of the results.

    python benchmarks/deploy.py
    python benchmarks/deploy.py --repeats 500
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import jax
import numpy as np

from ivadjax import export, gmm
import ivadjax.deploy as deploy


def make_data(n, rng):
    x_in = rng.normal(size=(n, 4))
    w = rng.normal(size=(4, 4))
    x_out = np.tanh(x_in @ w) + 0.1 * rng.normal(size=(n, 4))
    return x_in.astype(np.float32), x_out.astype(np.float32)


def median_time(fn, repeats):
    for _ in range(5):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    det = gmm.fit_gmr_detector(*make_data(2000, rng), modalities={"force": [0, 1, 2],
                               "distance": [3]}, num_components=3, key=jax.random.key(0))
    with tempfile.TemporaryDirectory() as tmp:
        runtime = deploy.load(export.export_detector(det, os.path.join(tmp, "d.npz")))
        onnx_rt = deploy.load(export.export_detector(det, os.path.join(tmp, "d"), format="onnx"))
        rows = []
        for batch in (1, 1000):
            x_in, x_out = make_data(batch, rng)

            def jax_path():
                out = gmm.gmr_detect(det, x_in, x_out)
                jax.block_until_ready(out)
                return np.asarray(out.pred), np.asarray(out.conf)

            t_np = median_time(lambda: runtime.score(x_in, x_out), args.repeats)
            t_jax = median_time(jax_path, args.repeats)
            t_onnx = median_time(lambda: onnx_rt.score(x_in, x_out), args.repeats)
            rows.append((batch, t_np, t_jax, t_onnx))
    print(f"device: {jax.devices()[0].platform}, {os.cpu_count()} cores; median of "
          f"{args.repeats} calls")
    print(f"{'batch':>6} | {'numpy runtime':>14} | {'jax (jit)':>12} | {'onnxruntime':>12} | "
          f"{'jax/numpy':>9} | {'onnx/numpy':>10}")
    for batch, t_np, t_jax, t_onnx in rows:
        print(f"{batch:>6} | {t_np * 1e6:>11.1f} us | {t_jax * 1e6:>9.1f} us | "
              f"{t_onnx * 1e6:>9.1f} us | {t_jax / t_np:>9.2f} | {t_onnx / t_np:>10.2f}")
        if batch > 1:
            print(f"{'':>6} | per frame: numpy {t_np / batch * 1e6:.2f} us, jax "
                  f"{t_jax / batch * 1e6:.2f} us, onnx {t_onnx / batch * 1e6:.2f} us")


if __name__ == "__main__":
    main()

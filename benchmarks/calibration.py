"""Conformal thresholds and confidence calibration of the GMR detector, on synthetic data.

Synthetic frames stand in for the box-grasp task (inputs: a 2-D pose; outputs: a 3-D force
linear in the pose plus a distance quadratic in it, Gaussian noise), since simulating
enough normal episodes for a 1 % target on 2 CPU cores takes minutes. A detector is fitted
on normal frames; its thresholds are calibrated on separate normal frames (frame level,
one threshold per mixture component) or episodes (episode level: an episode alarms if any
of its frames does); the achieved false-alarm rate is measured on fresh normal data, with
its 95 % Clopper-Pearson interval. Then the confidence slope of eq. 5 is fitted by NLL
(jaxopt L-BFGS) on labelled validation frames and the expected calibration error (ECE,
10 bins over [0.5, 1]) is measured before and after on separate test frames.

    python benchmarks/calibration.py
    python benchmarks/calibration.py --plot docs/img/reliability_gmr.png
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from ivadjax import calib, gmm

MODS = {"force": [0, 1, 2], "distance": [3]}
W = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, -1.0]])


def normal(rng, n):
    x_in = rng.normal(size=(n, 2))
    x_out = np.concatenate([x_in @ W, x_in[:, :1] ** 2], 1) + 0.1 * rng.normal(size=(n, 4))
    return x_in.astype(np.float32), x_out.astype(np.float32)


def mixed(rng, n, share=0.3):
    """Normal frames and anomalous ones (distance or force offsets of varying size)."""
    x_in, x_out = normal(rng, n)
    y = rng.random(n) < share
    size = rng.exponential(0.25, n)
    col = rng.integers(0, 4, n)
    x_out[y, col[y]] += (size[y] * rng.choice([-1, 1], y.sum())).astype(np.float32)
    return x_in, x_out, y


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", type=int, default=2000, help="normal frames to fit the GMM")
    ap.add_argument("--cal", type=int, default=5000, help="normal calibration frames")
    ap.add_argument("--test", type=int, default=50000, help="fresh normal test frames")
    ap.add_argument("--episode-len", type=int, default=25)
    ap.add_argument("--plot", default=None, help="save the reliability diagram here")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    det = gmm.fit_gmr_detector(*normal(rng, args.fit), modalities=MODS, num_components=3,
                               key=jax.random.key(0))
    cal_x = normal(rng, args.cal)
    test_x = normal(rng, args.test)
    t = args.episode_len
    cal_ids = np.repeat(np.arange(args.cal // t), t)
    cal_ep = tuple(a[: cal_ids.size] for a in cal_x)
    n_test_ep = args.test // t

    print(f"Frame level ({args.cal} calibration frames, per component) and episode level "
          f"({cal_ids.size // t} calibration episodes of {t} frames); fresh normal data: "
          f"{args.test} frames / {n_test_ep} episodes.")
    print(f"{'target':>7} | {'level':>7} | {'achieved':>9} | {'95% interval':>17} | "
          f"{'alarms':>12}")
    fitted_pred = np.asarray(gmm.gmr_detect(det, *test_x).pred)
    print(f"{'(fit)':>7} | {'frame':>7} | {fitted_pred.mean():>9.4f} | {'':>17} | "
          f"{int(fitted_pred.sum()):>5}/{fitted_pred.size}  (fitted D_max, no calibration)")
    for a in (0.01, 0.05, 0.10):
        for level in ("frame", "episode"):
            kw = {} if level == "frame" else dict(level="episode", episode_ids=cal_ids)
            data = cal_x if level == "frame" else cal_ep
            c = calib.calibrate_gmr(det, *data, a, table_rates=(), **kw)
            pred = np.asarray(gmm.gmr_detect(c.detector, *test_x).pred)
            if level == "episode":
                pred = pred[: n_test_ep * t].reshape(n_test_ep, t).any(1)
            k, n = int(pred.sum()), pred.size
            lo, hi = calib.binomial_interval(k, n)
            print(f"{a:>7.2f} | {level:>7} | {k / n:>9.4f} | [{lo:.4f}, {hi:.4f}] | "
                  f"{k:>5}/{n}")

    c = calib.calibrate_gmr(det, *cal_x, 0.05, table_rates=()).detector
    val_in, val_out, val_y = mixed(rng, 4000)
    te_in, te_out, te_y = mixed(rng, 20000)
    fitted = calib.calibrate_confidence(c, val_in, val_out, val_y)
    curves = {}
    print(f"\nConfidence (5 % thresholds; validation 4000 frames, test 20000, 30 % anomalous)")
    print(f"{'slope':>22} | {'alpha':>7} | {'ECE (test)':>10} | {'NLL (test)':>10}")
    for name, d in (("alpha = 1 (default)", c), ("alpha = 10", c.replace(alpha=c.alpha * 0 + 10.0)),
                    ("fitted (L-BFGS, NLL)", fitted)):
        out = gmm.gmr_detect(d, te_in, te_out)
        ok = np.asarray(out.pred) == te_y
        ece = calib.expected_calibration_error(out.conf, ok, low=0.5)  # eq. 5: conf in [0.5, 1]
        nll = float(calib.confidence_nll(d.alpha, out.eps, te_y.astype(np.float32)))
        curves[f"{name.split(' (')[0]}"] = (np.asarray(out.conf), ok)
        print(f"{name:>22} | {float(d.alpha):>7.3f} | {ece:>10.4f} | {nll:>10.4f}")
    if args.plot:
        from ivadjax.eval import plot_reliability
        plot_reliability(curves, low=0.5, path=args.plot,
                         title="GMR confidence (eq. 5) before and after fitting the slope")
        print(f"reliability diagram: {args.plot}")


if __name__ == "__main__":
    main()

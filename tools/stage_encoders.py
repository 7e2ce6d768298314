"""The stage classifier's two encoders compared on the quick experiment's validation split.

``docs/moe.md`` quotes this to say why the shipped experiment trains a head over the
frozen backbone's global descriptors (``stage_classifier.encoder = 'backbone'``)
rather than the CNN from scratch. For one task it simulates the ``stage_train`` (40)
and ``validation`` (30) splits of ``ivadjax demo --quick --seed SEED`` (the same
episodes: a split's key depends on its name only), fits the CNN (its library
defaults) and the head (8 and 30 epochs) on ``stage_train`` with one fixed key, and
prints, on the validation episodes, the share of normal frames whose raw decision is
an anomaly and the frame F1 after the causal majority filter of ``--window`` frames.
The test split is not touched.

    python tools/stage_encoders.py pour [--seed 0] [--window 8]
"""

from __future__ import annotations

import argparse
import os
import sys


def compare(task: str, *, seed: int = 0, window: int = 8, log=print) -> dict:
    """``{setting: {"normal_alarm_share", "f1"}}`` on the validation split (fractions)."""
    import jax
    import numpy as np

    from ivadjax import eval as ev
    from ivadjax import models, moe, sim
    from ivadjax.pipeline import simulate_splits

    sizes = {"stage_train": 40, "validation": 30}  # experiments/moe/quick.gin
    splits = simulate_splits(sim.make_task(task), jax.random.key(seed), sizes, progress=False)
    train, val = splits["stage_train"], splits["validation"]
    bb = models.get_backbone("mobilenet_v2", weights="imagenet", input_size=160)
    settings = {"cnn, 8 epochs": dict(encoder="cnn"),
                "head, 8 epochs": dict(encoder="backbone", backbone=bb, epochs=8),
                "head, 30 epochs": dict(encoder="backbone", backbone=bb, epochs=30)}
    label = np.asarray(val.label)
    normal = ~label.any(axis=1)
    out = {}
    for name, kw in settings.items():
        expert = moe.fit_stage_expert(train, key=jax.random.key(1), **kw)
        pred = np.asarray(moe.stage_expert_detect(expert, val, backbone=bb).pred)
        filt = np.asarray(ev.majority_filter(pred, window, causal=True))
        m = ev.frame_metrics(filt, label, dt=float(val.dt))
        out[name] = {"normal_alarm_share": float(pred[normal].mean()), "f1": float(m["f1"])}
        log(f"{task} {name}: raw anomaly in {100 * out[name]['normal_alarm_share']:.0f} % of "
            f"the normal frames, F1 {100 * m['f1']:.1f} % (causal filter {window})")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task", help="box_grasp or pour")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--window", type=int, default=8)
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    try:
        compare(args.task, seed=args.seed, window=args.window)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

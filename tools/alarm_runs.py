"""Which alarms make a method's event delay: the detecting runs that begin early.

``event_delay`` (``ivadjax/eval/_frame_metrics.py``) measures, per anomalous episode,
the start of the run of alarms that meets the anomaly; a run that begins before the
labelled onset and lasts into it counts as early. This script reads a run folder's
saved expert outputs (``RUN/expert_outputs/SPLIT.npz``, the hand-set experts) and the
filter windows chosen on validation (``RUN/run.json``), and lists, for
winner-takes-all (eq. 11) and each single expert, the anomalous episodes whose
detecting run began before the onset: how long before, and whose raw alarms fill the
part before the onset (for winner-takes-all, the expert that won each of those frames).
``docs/moe.md`` quotes it for the quick pouring run.

    ivadjax demo --quick --seed 0 --tasks pour --out runs/quick_pour
    python tools/alarm_runs.py runs/quick_pour/pour [--split test] [--kind spill_push]

The committed results (``experiments/results/``) leave the expert outputs out (they
are large), so the run is made again first. The learned gate's decisions need the
fitted gate and are not listed here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def early_runs(outputs: dict, windows: dict, *, kind: str = None) -> dict:
    """Early detecting runs of winner-takes-all and of each expert.

    Args:
        outputs: what ``ivadjax.pipeline.load_expert_outputs`` read.
        windows: causal filter window per method (``run.json``'s ``windows``).
        kind: only episodes of this anomaly kind (default: every anomalous one).

    Returns:
        ``{method: [row, ...]}``, one row per episode whose detecting run began
        before its first labelled frame: ``episode``, ``kind``, ``onset`` (frame),
        ``lead_s`` (seconds before the onset) and ``raw_alarms`` (``{expert: raw
        alarmed frames}`` between the run's start and the onset, for
        winner-takes-all the expert that decided each frame).
    """
    import jax.numpy as jnp

    from ivadjax import eval as ev
    from ivadjax import moe
    from ivadjax._types import ExpertOutput

    names = [str(n) for n in outputs["expert_names"]]
    kinds = [str(k) for k in outputs["anomaly_names"]]
    if kind is not None and kind not in kinds[1:]:
        raise ValueError(f"kind must be one of {kinds[1:]}, got {kind!r}")
    label, anomaly, dt = outputs["label"], outputs["anomaly"], float(outputs["dt"])
    experts = [ExpertOutput(*(jnp.asarray(outputs[f"{n}.{f}"]) for f in ExpertOutput._fields))
               for n in names]
    raw = np.stack([np.asarray(outputs[f"{n}.pred"], bool) for n in names])  # [E, B, T]
    winner = np.asarray(moe.winner_index(experts))  # [B, T]
    wta_pred = np.take_along_axis(raw, winner[None], axis=0)[0]  # eq. 11's decision
    methods = {"wta": (wta_pred, {n: winner == i for i, n in enumerate(names)})}
    for i, n in enumerate(names):
        methods[n] = (raw[i], {n: np.ones_like(raw[i])})
    out = {}
    for m, (pred, decides) in methods.items():
        if m not in windows:
            raise ValueError(f"windows has no entry for {m!r}: {sorted(windows)}")
        filtered = np.asarray(ev.majority_filter(pred, int(windows[m]), causal=True))
        runs = ev.detection_runs(filtered, label)
        rows = []
        for b in np.flatnonzero(runs["hit"] & (runs["run_start"] < runs["first_label"])):
            if kind is not None and kinds[anomaly[b]] != kind:
                continue
            seg = slice(runs["run_start"][b], runs["first_label"][b])
            rows.append({"episode": int(b), "kind": kinds[anomaly[b]],
                         "onset": int(runs["first_label"][b]),
                         "lead_s": float((runs["first_label"][b] - runs["run_start"][b]) * dt),
                         "raw_alarms": {n: int(np.sum(pred[b, seg] & d[b, seg]))
                                        for n, d in decides.items()}})
        out[m] = rows
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a run folder with expert_outputs/ (one task's folder)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--kind", default=None, help="only this anomaly kind")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    from ivadjax.pipeline import load_expert_outputs

    path = os.path.join(args.run, "expert_outputs", f"{args.split}.npz")
    manifest = os.path.join(args.run, "run.json")
    for p in (path, manifest):
        if not os.path.isfile(p):
            print(f"error: {p} not found (a run folder of ivadjax demo or train, with its "
                  f"expert outputs)", file=sys.stderr)
            return 2
    with open(manifest) as f:
        windows = json.load(f).get("windows", {})
    try:
        result = early_runs(load_expert_outputs(path), windows, kind=args.kind)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for m, rows in result.items():
        print(f"{m} (window {windows[m]}): {len(rows)} detecting run(s) began before the onset")
        for r in rows:
            alarms = ", ".join(f"{n} {c}" for n, c in r["raw_alarms"].items())
            print(f"  episode {r['episode']:3d} {r['kind']:<16} onset frame {r['onset']:4d}, "
                  f"{r['lead_s']:.2f} s before it; raw alarms before the onset: {alarms}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

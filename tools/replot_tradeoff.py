"""Draws a run's delay / false-alarm trade-off again from its ``metrics.json``.

A run of ``ivadjax demo`` or ``ivadjax train`` keeps its trade-off curves (the gate's
decision threshold, winner-takes-all's common threshold scale and each expert's,
swept on the test split) in ``metrics.json`` under ``tradeoff``, and draws them into
``plots/tradeoff.png``. This script draws the same figure from ``metrics.json`` alone,
for a run whose plots did not travel with its metrics (the committed full run,
``experiments/results/moe_full/``):

    python tools/replot_tradeoff.py experiments/results/moe_full/pour --out PATH [--overwrite]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="one task's run folder (with metrics.json)")
    ap.add_argument("--out", required=True, help="the PNG file to write")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = ap.parse_args(argv)
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    from ivadjax.pipeline._report import plot_tradeoff
    from ivadjax.pipeline._serialize import atomic_write_bytes

    path = os.path.join(args.run, "metrics.json")
    if not os.path.isfile(path):
        print(f"error: {path} not found (one task's folder of ivadjax demo or train)",
              file=sys.stderr)
        return 2
    with open(path) as f:
        metrics = json.load(f)
    curves = metrics.get("tradeoff")
    if not isinstance(curves, dict) or not curves:
        print(f"error: {path} holds no 'tradeoff' curves", file=sys.stderr)
        return 2
    if os.path.exists(args.out) and not args.overwrite:
        print(f"error: --out {args.out} exists (pass --overwrite to replace it)",
              file=sys.stderr)
        return 2
    png = io.BytesIO()
    plot_tradeoff(png, curves, title=os.path.basename(os.path.normpath(args.run)))
    atomic_write_bytes(args.out, png.getvalue())  # whole or absent
    print(f"wrote {args.out} ({', '.join(curves)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

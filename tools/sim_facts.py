"""Regenerate the simulator figures quoted in ``docs/sim.md``.

Three measurements, each printed as a table:

* ``onsets``: for every anomaly kind with an injection time, the standard deviation
  over ``--episodes`` planned episodes (planner only, no physics) of the phase at the
  onset ("Timing": how little the phase tells about when an anomaly starts).
* ``labels``: the twin-label audit ("Ground truth"): ``--box`` box-grasp and ``--pour``
  pouring episodes of the default anomaly mix, per kind the episodes, those labelled
  at all, those labelled before their onset (must be none) and those labelled up to
  the last frame.
* ``solver``: the pour model with its CG solver against the same model with Newton's
  ("Limits"): native-backend wall time of the same ``--episodes`` episodes (after one
  warm-up call each), whether the labels agree frame by frame, and the largest
  difference of the features.

    python tools/sim_facts.py onsets [--episodes 64] [--seed 0]
    python tools/sim_facts.py labels [--box 200] [--pour 48] [--seed 0]
    python tools/sim_facts.py solver [--episodes 16] [--seed 0]

Everything runs on the CPU (native MuJoCo); the figures depend on the installed
simulator version, which the script prints.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

try:
    import ivadjax  # noqa: F401
except ImportError:  # running from a checkout without installing
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import mujoco
import numpy as np

from ivadjax import sim


def onset_phase_spread(task, kind: str, n: int, seed: int = 0):
    """``(std of the phase at the onset, distinct onset frames)`` of ``n`` planned
    episodes of ``kind`` (the planner of ``sim.rollout``, without physics)."""
    from ivadjax.sim import _rollout

    onset, frames = _rollout._planned_timing(task, kind, n, seed)
    phase, _ = sim.phase_and_skill(task, frames)
    return float(phase[np.arange(n), onset].std()), int(np.unique(onset).size)


def _onsets(args) -> None:
    print(f"| task | anomaly | phase at onset, std over {args.episodes} episodes | distinct "
          "onset frames |\n|---|---|---|---|")
    for name in ("box_grasp", "pour"):
        task = sim.make_task(name)
        for kind in task.anomaly_names[1:]:
            std, distinct = onset_phase_spread(task, kind, args.episodes, args.seed)
            shown = "-" if distinct == 1 else f"{std:.2f}"  # no injection time
            print(f"| {name} | {kind} | {shown} | {distinct} |")


def label_audit(ep) -> list[tuple]:
    """Per anomaly kind ``(kind, episodes, labelled, labelled before onset, labelled to
    the last frame)`` of an :class:`~ivadjax.Episodes` batch."""
    kind, onset, lab = np.asarray(ep.anomaly), np.asarray(ep.onset), np.asarray(ep.label, bool)
    rows = []
    for k, name in enumerate(ep.anomaly_names):
        sel = np.flatnonzero(kind == k)
        if k == 0 or not sel.size:
            continue
        labelled = lab[sel].any(axis=1)
        first = np.where(labelled, np.argmax(lab[sel], axis=1), -1)
        early = labelled & (first < onset[sel])
        rows.append((name, sel.size, int(labelled.sum()), int(early.sum()),
                     int(lab[sel, -1].sum())))
    return rows


def _labels(args) -> None:
    print("| task | anomaly | episodes | labelled | labelled before onset | labelled to the "
          "end |\n|---|---|---|---|---|---|")
    for name, n in (("box_grasp", args.box), ("pour", args.pour)):
        ep = sim.rollout(sim.make_task(name), jax.random.PRNGKey(args.seed), n,
                         backend="native")
        for row in label_audit(ep):
            print(f"| {name} | " + " | ".join(str(v) for v in row) + " |")


def _solver(args) -> None:
    from ivadjax.sim._model import model_path

    base = sim.make_task("pour")
    text = open(model_path(base.spec.xml)).read()
    if 'solver="CG"' not in text:
        raise SystemExit("the pour model no longer names solver=\"CG\"; nothing to compare")
    with tempfile.TemporaryDirectory() as tmp:
        xml = os.path.join(tmp, "pour_newton.xml")
        with open(xml, "w") as f:
            f.write(text.replace('solver="CG"', 'solver="Newton"'))
        sim.register_task("pour_newton", base.spec._replace(xml=xml), overwrite=True)
        tasks = {"CG": base, "Newton": sim.make_task("pour_newton")}
        key = jax.random.PRNGKey(args.seed)
        out, seconds = {}, {}
        for solver, task in tasks.items():
            sim.rollout(task, key, 2, backend="native")  # warm-up (planner compiled)
            t0 = time.perf_counter()
            out[solver] = sim.rollout(task, key, args.episodes, backend="native")
            seconds[solver] = time.perf_counter() - t0
    a, b = out["CG"], out["Newton"]
    same = np.asarray(a.label) == np.asarray(b.label)
    diff = np.abs(np.asarray(a.features) - np.asarray(b.features)).max(axis=(0, 1))
    print(f"| solver | seconds for {args.episodes} episodes (and their twins) |\n|---|---|")
    for solver in tasks:
        print(f"| {solver} | {seconds[solver]:.2f} |")
    print(f"Newton / CG time: {seconds['Newton'] / seconds['CG']:.2f}x")
    print(f"labels equal in {same.all(axis=1).sum()} of {same.shape[0]} episodes "
          f"({same.mean():.4f} of the frames)")
    print("largest feature difference: " + ", ".join(
        f"{n} {d:.3g}" for n, d in zip(a.feature_names, diff)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    o = sub.add_parser("onsets", help="phase at the onset, per timed anomaly kind")
    o.add_argument("--episodes", type=int, default=64)
    o.add_argument("--seed", type=int, default=0)
    lab = sub.add_parser("labels", help="the twin-label audit of the default mix")
    lab.add_argument("--box", type=int, default=200)
    lab.add_argument("--pour", type=int, default=48)
    lab.add_argument("--seed", type=int, default=0)
    s = sub.add_parser("solver", help="the pour model's CG solver against Newton's")
    s.add_argument("--episodes", type=int, default=16)
    s.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for name in ("episodes", "box", "pour"):
        if getattr(args, name, 1) < 1:
            p.error(f"--{name} must be >= 1")
    print(f"mujoco {mujoco.__version__}, jax {jax.__version__}")
    {"onsets": _onsets, "labels": _labels, "solver": _solver}[args.what](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

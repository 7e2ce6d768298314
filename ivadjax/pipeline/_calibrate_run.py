"""Conformal calibration of a run's GMR and visual k-NN experts on fresh normal episodes.

``calibrate_run(run_dir, a)`` simulates normal executions of the run's task that no fit
used (split ``conformal``, and a second split ``conformal_check`` to measure the rate
achieved), sets the per-skill GMR thresholds by ``ivadjax.calib.calibrate_skill_gmr``
(frame level: per skill and mixture component; episode level: one factor) and, for a run
with a visual k-NN expert (episodes rendered), its threshold by
``ivadjax.calib.calibrate_visual_threshold`` (frame level: per camera frame; episode
level: the largest score of an episode), and writes::

    RUN/calibrated/gmr.npz            the calibrated SkillGMR (load with load_calibrated)
    RUN/calibrated/calibration.json   target, level, sizes, achieved rates and their
                                      intervals, the conformal thresholds
                                      (conformal_gmr_thresholds [S*M*K] with its shape,
                                      conformal_visual_knn_threshold)

A fused export of the run (``ivadjax export``) takes the conformal thresholds as its
operator parameters ``conformal_gmr_thresholds`` / ``conformal_visual_knn_threshold``:
the runtime's per-expert alarms (``FusedStep.alarms``) use them.

The folder is written under a temporary name and renamed; an existing one is replaced
only with ``overwrite=True``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from typing import Callable, Optional

import numpy as np

from ivadjax._checks import check_choice, check_int, check_range

__all__ = ["calibrate_run", "load_calibrated", "CALIBRATED_DIR"]

CALIBRATED_DIR = "calibrated"

#: The most fresh episodes a calibration simulates (per split).
MAX_EPISODES = 100_000


def _achieved(model, episodes, level: str) -> dict:
    from ivadjax import calib, gmm

    pred = np.asarray(gmm.skill_gmr_detect(model, episodes).pred, bool)
    alarms = pred.any(axis=1) if level == "episode" else pred.reshape(-1)
    k, n = int(alarms.sum()), int(alarms.size)
    lo, hi = calib.binomial_interval(k, n)
    return {"achieved_false_alarm_rate": k / max(n, 1), "achieved_alarms": k,
            "achieved_trials": n, "achieved_interval_95": [float(lo), float(hi)]}


def _image_scores(model, backbone, episodes) -> np.ndarray:
    """``[B, Tf]`` visual k-NN image score of every camera frame of ``episodes``."""
    from ivadjax import moe

    out = moe.visual_knn_detect(model, backbone, episodes)
    return np.asarray(out.score)[:, np.asarray(episodes.frame_index)]


def _calibrate_visual(run, splits, a, per, check_episodes, log) -> dict:
    """The visual k-NN expert's conformal threshold (flat statistics)."""
    from ivadjax import calib

    model, backbone = run.experts["visual_knn"], run.context.backbone
    cal = _image_scores(model, backbone, splits["conformal"])
    thr, st = calib.calibrate_visual_threshold(cal, a, level=per)
    out = {"conformal_visual_knn_threshold": thr,
           "visual_knn_run_threshold": float(np.asarray(model.threshold)),
           "visual_knn_calibration_scores": st["calibration_scores"]}
    if check_episodes:
        fresh = _image_scores(model, backbone, splits["conformal_check"])
        r = calib.visual_false_alarm_rate(fresh, thr, level=per)
        before = calib.visual_false_alarm_rate(fresh, float(np.asarray(model.threshold)),
                                               level=per)
        out.update(visual_knn_achieved_false_alarm_rate=r["rate"],
                   visual_knn_achieved_alarms=r["alarms"], visual_knn_achieved_trials=r["n"],
                   visual_knn_achieved_interval_95=[float(r["low"]), float(r["high"])],
                   visual_knn_uncalibrated_false_alarm_rate=before["rate"])
        log(f"visual k-NN false-alarm rate per {'episode' if per == 'episode' else 'camera frame'}"
            f": target {a:g}, achieved {r['rate']:.4f} ({r['alarms']} / {r['n']}; 95 % "
            f"interval {r['low']:.4f}-{r['high']:.4f})")
    return out


def calibrate_run(run_dir: str, false_alarm_rate: float, *, per: str = "episode",
                  episodes: Optional[int] = None, check_episodes: Optional[int] = None,
                  seed: int = 1, overwrite: bool = False, backend: str = "auto",
                  log: Callable = print) -> dict:
    """Calibrates a run's GMR (and visual k-NN) expert to a false-alarm rate and writes it
    into the run.

    Args:
        run_dir: a run folder with a ``gmr`` expert.
        false_alarm_rate: the target a in (0, 1), per frame or per episode.
        per: ``"episode"`` (a fresh normal execution has any alarm with probability
            <= a) or ``"frame"`` (per skill and component).
        episodes: fresh normal calibration episodes (default: the fewest enough for
            ``a`` at the episode level, ``ceil(1 / a) - 1``; 20 at the frame level).
        check_episodes: further fresh normal episodes on which the achieved rate is
            measured (default: as many as ``episodes``; 0 skips).
        seed: seed of the fresh episodes (split names ``conformal``, ``conformal_check``).
        overwrite: replace an existing ``RUN/calibrated``.
        backend: simulation backend.
        log: where progress lines go.

    Returns:
        The statistics written to ``calibration.json``.

    Raises:
        ValueError: not a run folder, no GMR expert, a bad argument, or too few
            episodes for the rate (the message says how many are needed).
        FileExistsError: ``RUN/calibrated`` exists and ``overwrite`` is False.
    """
    import jax

    from ivadjax import calib, sim
    from ivadjax.pipeline._runs import load_run, write_json
    from ivadjax.pipeline._serialize import save_tree
    from ivadjax.pipeline._splits import simulate_splits

    a = check_range("false_alarm_rate", false_alarm_rate, low=0.0, high=1.0, low_open=True,
                    high_open=True)
    per = check_choice("per", per, ("episode", "frame"))
    need = calib.min_calibration_size(a)
    if per == "episode" and need > MAX_EPISODES:
        raise ValueError(f"false_alarm_rate={a:g} per episode needs {float(need):.3g} "
                         f"calibration episodes, more than the {MAX_EPISODES} this "
                         f"simulates; choose a larger rate")
    if episodes is None:
        episodes = need if per == "episode" else 20
    episodes = check_int("episodes", episodes, minimum=1, maximum=MAX_EPISODES)
    if per == "episode" and episodes < need:
        raise ValueError(f"episodes={episodes} is too few for a false_alarm_rate of {a:g} per "
                         f"episode: the conformal threshold needs at least {need}")
    check_episodes = episodes if check_episodes is None else check_int(
        "check_episodes", check_episodes, minimum=0, maximum=MAX_EPISODES)
    out = os.path.join(os.fspath(run_dir), CALIBRATED_DIR)
    if os.path.lexists(out) and not overwrite:
        raise FileExistsError(f"{out!r} exists; pass overwrite (--overwrite) to replace it")
    probe = load_run(run_dir, backbone=False)
    if "gmr" not in probe.experts:
        raise ValueError(f"run {run_dir!r} has no gmr expert to calibrate "
                         f"(experts: {list(probe.experts)})")
    visual = "visual_knn" in probe.experts
    run = load_run(run_dir) if visual else probe  # the visual expert needs the backbone
    task = sim.make_task(run.manifest["task"])
    sizes = {"conformal": episodes, "conformal_check": check_episodes}
    splits = simulate_splits(task, jax.random.key(seed), sizes, backend=backend, render=visual,
                             anomalies={n: ("none",) for n in sizes})
    model, stats = calib.calibrate_skill_gmr(run.experts["gmr"], splits["conformal"], a,
                                             level=per)
    d_max = np.asarray(model.detectors.d_max, np.float64)  # [S, M, K]
    stats["conformal_gmr_thresholds"] = d_max.reshape(-1).tolist()
    stats["conformal_gmr_thresholds_shape"] = list(d_max.shape)
    stats = {"expert": "gmr", "false_alarm_rate": a, "level": per, "seed": int(seed),
             "calibration_episodes": episodes,
             "calibration_frames": int(np.size(splits["conformal"].label)),
             "calibration_split": "conformal", "check_split": "conformal_check",
             "check_episodes": check_episodes, **{
                 k: v for k, v in stats.items() if k not in ("false_alarm_rate", "level")}}
    if visual:
        stats.update(_calibrate_visual(run, splits, a, per, check_episodes, log))
    # flat statistics (scalars and flat lists), so that every export format can hold them
    if check_episodes:
        stats.update(_achieved(model, splits["conformal_check"], per))
        before = _achieved(run.experts["gmr"], splits["conformal_check"], per)
        stats["uncalibrated_false_alarm_rate"] = before["achieved_false_alarm_rate"]
        log(f"false-alarm rate per {per}: target {a:g}, achieved "
            f"{stats['achieved_false_alarm_rate']:.4f} on {check_episodes} fresh normal "
            f"episodes (95 % interval {stats['achieved_interval_95'][0]:.4f}-"
            f"{stats['achieved_interval_95'][1]:.4f})")
    parent = os.path.dirname(os.path.abspath(out))
    tmp = tempfile.mkdtemp(dir=parent, prefix=f".{CALIBRATED_DIR}.tmp-")
    try:
        save_tree(os.path.join(tmp, "gmr.npz"), model)
        write_json(os.path.join(tmp, "calibration.json"), stats)
        if os.path.lexists(out):
            old = tempfile.mkdtemp(dir=parent, prefix=".old-")
            os.rename(out, os.path.join(old, CALIBRATED_DIR))
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return stats


def load_calibrated(run_dir: str):
    """``(SkillGMR, stats)`` written by :func:`calibrate_run`, or ``None`` if there is none.

    Raises:
        ValueError: an unreadable ``RUN/calibrated``.
    """
    from ivadjax.pipeline._serialize import load_tree

    folder = os.path.join(os.fspath(run_dir), CALIBRATED_DIR)
    if not os.path.isdir(folder):
        return None
    try:
        with open(os.path.join(folder, "calibration.json")) as f:
            stats = json.load(f)
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{folder!r}: unreadable calibration.json: {err}") from None
    return load_tree(os.path.join(folder, "gmr.npz")), stats

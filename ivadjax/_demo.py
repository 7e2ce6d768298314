"""The demo job behind ``ivadjax demo``.

Per simulated task (seed 002's box grasping and pouring):

1. simulate successful demonstrations (the GMR expert's training data and the visual
   memory bank), other successes (to calibrate the visual threshold), mixed episodes
   for training the stage classifier and the gate, and separate mixed test episodes;
2. fit the experts: GMR per skill (force and distance modalities), the visual k-NN
   expert, the learned stage classifier;
3. fuse them by winner-takes-all (seed 002 eq. 11) and by the learned gate, trained
   end to end on the training episodes (and once more without one anomaly kind, to
   test generalisation to an unseen kind);
4. evaluate every method on the test episodes after the 8-frame majority filter and
   write ``metrics.json``, ``table.md`` (the layout of seed 002's Table I), one plot per
   anomaly kind, and the exported detector.

This is a plain function of plain arguments; the command line binds them from gin
(``ivadjax/configs/demo.gin``) and saves the operative config beside the results.
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Mapping, Sequence

import jax
import numpy as np

__all__ = ["run_demo", "DEFAULT_FEATURES", "METRIC_NAMES", "METHODS", "table_markdown"]

# GMR inputs (pose of the end effector relative to the object) and output
# modalities per task.
DEFAULT_FEATURES = {
    "box_grasp": {
        "inputs": ("ee_x", "ee_y", "ee_z", "ee_pitch"),
        "modalities": {"force": ("force_x", "force_y", "force_z"),
                       "distance": ("dist_contact",)},
    },
    "pour": {
        "inputs": ("ee_x", "ee_y", "ee_z", "ee_pitch"),
        "modalities": {"force": ("force_x", "force_y", "force_z"),
                       "distance": ("dist_mouth",)},
    },
}

METRIC_NAMES = ("accuracy", "precision", "recall", "f1", "f1_at_50", "delay", "event_delay")
METHODS = ("gate", "wta", "gmr", "visual_knn", "stage_classifier")


def _log(msg: str) -> None:
    print(msg, flush=True)


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    return obj


def table_markdown(metrics: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """Markdown table in the layout of seed 002's Table I (percent, delays in seconds),
    with the event delay (``ivadjax.eval.frame_metrics``) beside the paper's delay."""
    lines = ["| task | method | accuracy | precision | recall | F1 | F1@50 | delay [s] "
             "| event delay [s] |",
             "|---|---|---|---|---|---|---|---|---|"]
    sec = lambda d: "n/a" if d is None or not math.isfinite(d) else f"{d:.2f}"  # noqa: E731
    for task, methods in metrics.items():
        for method, m in methods.items():
            pct = [f"{100 * m[k]:.1f}" for k in ("accuracy", "precision", "recall", "f1",
                                                   "f1_at_50")]
            lines.append(f"| {task} | {method} | " + " | ".join(pct)
                         + f" | {sec(m['delay'])} | {sec(m.get('event_delay'))} |")
    return "\n".join(lines) + "\n"


def _plot(path, episodes, index, outputs, gate_out, expert_names):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ivadjax import eval as ev

    fig = Figure(figsize=(8.5, 7.5), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True, gridspec_kw=dict(height_ratios=[2, 1, 1.6, 1.2]))
    ev.plot_episode(episodes, index, outputs=outputs, ax=axes[:3])
    t = np.arange(episodes.num_steps) * float(episodes.dt)
    w = np.asarray(gate_out.weights)[index]
    axes[3].stackplot(t, w.T, labels=expert_names, alpha=0.8)
    axes[3].set_ylim(0, 1)
    axes[3].set_ylabel("gate weights")
    axes[3].set_xlabel("time [s]")
    axes[3].legend(loc="upper left", fontsize=7, ncol=len(expert_names))
    fig.savefig(path, dpi=100)


def _save_expert_outputs(path, names, task, splits) -> None:
    """Writes each split's expert outputs ``[B, T]`` per field and expert, the gate's
    input ``eps_SPLIT [B, T, E]`` (experts in ``expert_names`` order) and the episode
    labels, phase, skill and anomaly kinds, as one compressed npz."""
    arrays = {"expert_names": np.asarray(names), "anomaly_names": np.asarray(task.anomaly_names),
              "skill_names": np.asarray(task.skill_names)}
    for split, (ep, eps, gate_in, single) in splits.items():
        arrays[f"eps_{split}"] = eps
        for n, o in {**gate_in, **single}.items():
            for field in ("eps", "pred", "conf"):
                arrays[f"{split}_{n}_{field}"] = np.asarray(getattr(o, field))
        for field in ("label", "phase", "skill", "anomaly"):
            arrays[f"{field}_{split}"] = np.asarray(getattr(ep, field))
        arrays[f"dt_{split}"] = np.asarray(float(ep.dt))
    np.savez_compressed(path, **arrays)


def run_demo(out_dir: str, *, seed: int = 0, quick: bool = False,
             tasks: Sequence[str] = ("box_grasp", "pour"), num_train: int = 24,
             num_calib: int = 12, num_stage_train: int = 1000, num_gate_train: int = 2000,
             num_test: int = 400, quick_num_stage_train: int = 40,
             quick_num_gate_train: int = 60, quick_num_test: int = 40,
             num_components: Mapping[str, int] = None, alpha: float = 2.0,
             threshold_quantile: float = 1.0, window: int = 8,
             features: Mapping[str, Mapping] = None, backend: str = "auto",
             backbone: str = "mobilenet_v2", backbone_weights: str = "imagenet",
             backbone_input_size: int = 224, quick_backbone_input_size: int = 160,
             knn_k: int = 10, knn_top_images: int = 10, stage_epochs: int = 8,
             gate_epochs: int = 200, gate_early_frames: int = 10,
             gate_early_weight: float = 3.0, holdout: Mapping[str, str] = None,
             save_expert_outputs: bool = True) -> dict:
    """Runs the demo and writes its results under ``out_dir``.

    Args:
        out_dir: folder for ``metrics.json``, ``table.md``, ``plots/`` and ``detector/``.
        seed: seed of the simulation, the fits and the gate's training.
        quick: fewer gate-training and test episodes and a smaller backbone input,
            for a run of a few minutes on a CPU.
        tasks: simulated tasks to run.
        num_train: successful executions the GMR expert learns from and the visual
            bank is made of (seed 002 uses 24 skill examples for its box task).
        num_calib: further successes that set the visual expert's threshold.
        num_stage_train: mixed episodes the stage classifier learns from.
        num_gate_train: other mixed episodes the gate learns from (kept apart from the
            experts' training data, so that the gate sees the experts as they behave
            on unseen episodes).
        num_test: test episodes per task (default anomaly mix, normal ones included).
        quick_num_stage_train, quick_num_gate_train, quick_num_test: the same with
            ``quick``.
        num_components: GMM components per skill, per task (seed 002: 2 for the box,
            10 for pouring).
        alpha: initial confidence slope of every expert (eq. 5).
        threshold_quantile: 1.0 uses the paper's maximum training distance.
        window: majority-filter window in frames (seed 002 uses 8).
        features: GMR inputs/modalities per task (defaults: ``DEFAULT_FEATURES``).
        backend: simulation backend (``"auto"``: native MuJoCo on CPU, MJX on GPU).
        backbone, backbone_weights, backbone_input_size: the visual k-NN features.
        quick_backbone_input_size: backbone input size with ``quick``.
        knn_k, knn_top_images: the two-stage search settings.
        stage_epochs: training epochs of the stage classifier.
        gate_epochs: maximum training epochs of the gate (early stopping on a
            validation split of the training episodes).
        gate_early_frames, gate_early_weight: loss weight of the first anomalous
            frames of each episode (``ivadjax.moe.onset_weights``).
        holdout: per task, the anomaly kind left out of the gate's training for the
            generalisation split (default: the task's first anomaly kind).
        save_expert_outputs: also write ``expert_outputs/TASK.npz``: the experts'
            per-frame outputs on the gate-training and test episodes with their labels,
            phase, skill and anomaly kind, so that gate variants can be trained and
            compared without simulating again (``ivadjax.moe.train_gate`` takes them
            as they are).

    Returns:
        The metrics as written to ``metrics.json``:
        ``{task: {"gate": ..., "wta": ..., "gmr": ..., "visual_knn": ...,
        "stage_classifier": ..., "generalisation": ...}}``.
    """
    import flax.serialization

    from ivadjax import eval as ev
    from ivadjax import gmm, models, moe, sim
    from ivadjax.gmm._detector import _fuse_modalities

    num_components = dict({"box_grasp": 2, "pour": 10}, **(num_components or {}))
    features = dict(DEFAULT_FEATURES, **(features or {}))
    if not tasks:
        raise ValueError("tasks must name at least one task")
    unknown = [t for t in tasks if t not in sim.task_names()]
    if unknown:
        raise ValueError(f"tasks {unknown} are not simulated tasks; choose from "
                         f"{list(sim.task_names())}")
    for name in tasks:
        if name not in features:
            raise ValueError(f"no GMR features configured for task {name!r}")
        kinds = sim.make_task(name).anomaly_names[1:]
        if (holdout or {}).get(name, kinds[0]) not in kinds:
            raise ValueError(f"holdout for {name!r} must be one of {list(kinds)}, "
                             f"got {holdout[name]!r}")
    os.makedirs(os.path.join(out_dir, "plots"), exist_ok=True)
    os.makedirs(os.path.join(out_dir, "detector"), exist_ok=True)
    if save_expert_outputs:
        os.makedirs(os.path.join(out_dir, "expert_outputs"), exist_ok=True)
    n_stage = quick_num_stage_train if quick else num_stage_train
    n_gate = quick_num_gate_train if quick else num_gate_train
    n_test = quick_num_test if quick else num_test
    size = quick_backbone_input_size if quick else backbone_input_size
    bb = models.get_backbone(backbone, weights=backbone_weights, input_size=size)
    key = jax.random.key(seed)
    results = {}
    for t_i, name in enumerate(tasks):
        task = sim.make_task(name)
        keys = jax.random.split(jax.random.fold_in(key, t_i), 9)
        t0 = time.perf_counter()
        roll = lambda k, n, an=None: sim.rollout(task, k, n, anomalies=an, backend=backend,  # noqa: E731
                                                  render=True)
        demos = roll(keys[0], num_train, ("none",))
        calib = roll(keys[1], num_calib, ("none",))
        stage_train = roll(keys[8], n_stage)
        train = roll(keys[2], n_gate)
        test = roll(keys[3], n_test)
        _log(f"[{name}] simulated {num_train} demonstrations, {num_calib} calibration, "
             f"{n_stage} stage-training, {n_gate} gate-training and {n_test} test episodes "
             f"({time.perf_counter() - t0:.0f} s)")

        # --- the experts
        t0 = time.perf_counter()
        spec = features[name]
        gmr_model = gmm.fit_skill_gmr(demos, inputs=spec["inputs"],
                                      modalities=spec["modalities"],
                                      num_components=num_components[name], key=keys[4],
                                      alpha=alpha, threshold_quantile=threshold_quantile)
        knn_model = moe.fit_visual_knn(demos, calib, bb, k=knn_k, top_images=knn_top_images,
                                       alpha=alpha, threshold_quantile=threshold_quantile)
        stage_model = moe.fit_stage_expert(stage_train, key=keys[5], epochs=stage_epochs)
        _log(f"[{name}] fitted GMR, visual k-NN and stage experts "
             f"({time.perf_counter() - t0:.0f} s)")

        def experts(ep):
            per = gmm.skill_gmr_detect_modalities(gmr_model, ep)
            # the fused GMR expert from its modalities, as gmm.skill_gmr_detect does
            fused_gmr = _fuse_modalities(moe.ExpertOutput(
                *(np.stack(f) for f in zip(*per.values()))))
            single = {"gmr": fused_gmr,
                      "visual_knn": moe.visual_knn_detect(knn_model, bb, ep),
                      "stage_classifier": moe.stage_expert_detect(stage_model, ep)}
            gate_in = {f"gmr_{m}": o for m, o in per.items()}
            gate_in["visual_knn"] = single["visual_knn"]
            gate_in["stage_classifier"] = single["stage_classifier"]
            return single, gate_in

        t0 = time.perf_counter()
        tr_single, tr_gate_in = experts(train)
        te_single, te_gate_in = experts(test)
        names = tuple(tr_gate_in)
        eps_tr = np.stack([np.asarray(tr_gate_in[n].eps) for n in names], -1)
        eps_te = np.stack([np.asarray(te_gate_in[n].eps) for n in names], -1)
        gate, hist = moe.train_gate(eps_tr, train.label, train.phase, train.skill, key=keys[6],
                                    expert_names=names, num_skills=len(task.skill_names),
                                    epochs=gate_epochs, early_frames=gate_early_frames,
                                    early_weight=gate_early_weight)
        g_out = moe.gate_predict(gate, eps_te, test.phase, test.skill)
        if save_expert_outputs:
            _save_expert_outputs(os.path.join(out_dir, "expert_outputs", f"{name}.npz"),
                                 names, task, {"train": (train, eps_tr, tr_gate_in, tr_single),
                                               "test": (test, eps_te, te_gate_in, te_single)})
        _log(f"[{name}] scored the experts and trained the gate: best epoch "
             f"{hist['best_epoch']} of {len(hist['val_loss'])} "
             f"({time.perf_counter() - t0:.0f} s)")

        # --- fusion and evaluation
        wta_pred, _ = moe.winner_takes_all(
            [te_single["gmr"], te_single["visual_knn"], te_single["stage_classifier"]])
        raw = {"gate": g_out.pred, "wta": wta_pred,
               **{k: v.pred for k, v in te_single.items()}}
        label = np.asarray(test.label)
        dt = float(test.dt)
        filt = {m: np.asarray(ev.majority_filter(raw[m], window)) for m in METHODS}
        res = {m: ev.frame_metrics(filt[m], label, dt=dt) for m in METHODS}
        anomaly = np.asarray(test.anomaly)
        for m in METHODS:
            res[m]["per_anomaly"] = {
                kind: ev.frame_metrics(filt[m][anomaly == a], label[anomaly == a], dt=dt)
                for a, kind in enumerate(test.anomaly_names) if (anomaly == a).any()}
        res["gate"]["calibration"] = moe.gate_calibration(gate)
        res["gate"]["train_history"] = {"best_epoch": hist["best_epoch"],
                                        "epochs": len(hist["val_loss"]),
                                        "best_val_loss": hist["val_loss"][hist["best_epoch"]]}

        # --- generalisation: the gate trained without one anomaly kind
        held = (holdout or {}).get(name, task.anomaly_names[1])
        h_idx = task.anomaly_names.index(held)
        keep = np.asarray(train.anomaly) != h_idx
        gate_h, _ = moe.train_gate(eps_tr[keep], np.asarray(train.label)[keep],
                                   np.asarray(train.phase)[keep], np.asarray(train.skill)[keep],
                                   key=keys[7], expert_names=names,
                                   num_skills=len(task.skill_names), epochs=gate_epochs,
                                   early_frames=gate_early_frames,
                                   early_weight=gate_early_weight)
        sel = (anomaly == h_idx) | (anomaly == 0)
        gh = moe.gate_predict(gate_h, eps_te[sel], np.asarray(test.phase)[sel],
                              np.asarray(test.skill)[sel])
        res["generalisation"] = {
            "held_out": held,
            "test_episodes": int(sel.sum()),
            "gate_without_kind": ev.frame_metrics(
                np.asarray(ev.majority_filter(gh.pred, window)), label[sel], dt=dt),
            "gate_with_kind": ev.frame_metrics(filt["gate"][sel], label[sel], dt=dt),
            "wta": ev.frame_metrics(filt["wta"][sel], label[sel], dt=dt),
        }
        results[name] = res
        line = ", ".join(f"{m} F1 {res[m]['f1']:.3f}" for m in METHODS)
        _log(f"[{name}] {line}")

        # --- plots and the exported detector
        shown = {"gmr": te_single["gmr"], "visual_knn": te_single["visual_knn"],
                 "stage": te_single["stage_classifier"],
                 "gate": moe.ExpertOutput(score=g_out.prob, eps=g_out.prob / 0.5,
                                          pred=filt["gate"], conf=g_out.prob)}
        for a, kind in enumerate(test.anomaly_names):
            idx = np.flatnonzero(anomaly == a)
            if idx.size:
                _plot(os.path.join(out_dir, "plots", f"{name}_{kind}.png"), test, int(idx[0]),
                      shown, g_out, names)
        state = {"gmr": gmr_model, "gate": gate,
                 "visual_threshold": knn_model.threshold, "visual_alpha": knn_model.alpha,
                 "stage": stage_model.model.params}
        with open(os.path.join(out_dir, "detector", f"{name}.msgpack"), "wb") as f:
            f.write(flax.serialization.to_bytes(state))
        with open(os.path.join(out_dir, "detector", f"{name}.json"), "w") as f:
            json.dump(_json_safe({
                "task": name, "experts": list(names), "skills": list(task.skill_names),
                "gmr_inputs": list(spec["inputs"]),
                "gmr_modalities": {k: list(v) for k, v in spec["modalities"].items()},
                "gmr_d_max": np.asarray(gmr_model.detectors.d_max).tolist(),
                "visual_threshold": float(knn_model.threshold),
                "gate_calibration": moe.gate_calibration(gate),
                "backbone": {"name": backbone, "weights": backbone_weights, "input_size": size},
                "window": window}), f, indent=2)

    with open(os.path.join(out_dir, "metrics.json"), "w") as f:
        json.dump(_json_safe(results), f, indent=2)
    flat = {t: {m: {k: r[m][k] for k in METRIC_NAMES} for m in METHODS}
            for t, r in results.items()}
    table = table_markdown(flat)
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write(table)
    _log(table)
    return results

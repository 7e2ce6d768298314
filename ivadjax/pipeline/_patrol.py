"""The hazard-detection study of seed 001 on the simulated ``patrol`` task.

:func:`run_patrol_study` runs the paper's comparison (its Tables 2-4, Fig. 3) on
simulated patrols, into one run folder:

1. patrols (``ivadjax.sim.patrol_rollout``): ``bank`` normal patrols of the building
   (the memory bank, normal only), ``validation`` mixed patrols of the same building
   (every choice is made on them), and ``test`` mixed patrols in each condition:
   ``same`` (the bank's building) and ``shifted`` (other lighting, furniture moved),
   drawn from one key, so both conditions hold the same routes and hazards;
2. per backbone, the features of every frame are computed once; the bank is built
   from the bank frames (with a coreset for the PatchCore baseline);
3. every setting (k, map refinement) scores every split: image ROC AUC (image score =
   max of the map) and patch-level PR AUC (average precision of the map, upsampled
   to ``4 x`` the patch grid, against the hazard mask area-resized to it), overall
   and per hazard class (the class's hazard frames against every normal frame);
4. per backbone, the setting with the best validation image ROC AUC is *selected*
   (the test splits never choose anything);
5. temporal aggregation (causal: the score at frame ``t`` is the mean of the patrol's
   image scores at frames ``t - w + 1 .. t``), its alarm threshold and that of the
   single-frame detector each chosen on validation (best F1), and its effect on false
   alarms and detection in both test conditions;
6. search time per image (exact whole-bank search against the two-stage search);
7. tables in the paper's layout (``table_same.md``, ``table_shifted.md``: Tables 2-3;
   ``table_settings.md``: Table 4; ``table_temporal.md``, ``table_search.md``), figures
   in the style of its Fig. 3 (``figures/``), ``metrics.json`` and ``run.json``.
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, Dict, Mapping, Optional, Sequence

import numpy as np

__all__ = ["run_patrol_study", "DEFAULT_PATROL_SIZES", "DEFAULT_PATROL_BACKBONES",
           "causal_mean", "patrol_frames", "class_metrics"]

DEFAULT_PATROL_SIZES = {"bank": 40, "validation": 40, "test": 80}
#: Backbone name -> weights (``None``: random initialisation, the control).
DEFAULT_PATROL_BACKBONES = {"mobilenet_v2": "imagenet", "efficientnet_lite0": "imagenet",
                            "resnet18": None}
# Colours of Fig. 3 style masks (RGB): true positive, false positive, false negative.
_TP, _FP, _FN = (40, 200, 40), (220, 40, 40), (40, 90, 230)


# ---- small pure pieces ----------------------------------------------------------------------


def causal_mean(scores: np.ndarray, window: int) -> np.ndarray:
    """Causal moving mean over the last ``window`` frames of each patrol.

    Args:
        scores: ``[B, Tf]`` per-frame scores.
        window: frames (>= 1); the first frames of a patrol average what there is.

    Returns:
        ``[B, Tf]``: ``out[b, t] = mean(scores[b, max(0, t - window + 1): t + 1])``.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    s = np.asarray(scores, np.float64)
    c = np.cumsum(np.pad(s, ((0, 0), (1, 0))), axis=1)  # [B, Tf + 1]
    t = np.arange(s.shape[1])
    lo = np.maximum(0, t - window + 1)
    return (c[:, t + 1] - c[:, lo]) / (t + 1 - lo)


def patrol_frames(episodes, eval_size: int) -> dict:
    """The camera frames of patrols as a flat set, with labels and masks.

    Args:
        episodes: patrol :class:`~ivadjax._types.Episodes` with segmentation.
        eval_size: side of the masks returned (area-resized, a pixel is hazard when
            at least half of it is).

    Returns:
        dict: ``images [N, H, W, 3]`` uint8, ``label [N]`` bool (hazard visible),
        ``kind [N]`` int (the patrol's hazard class), ``patrol [N]``, ``time [N]``,
        ``masks [N, S, S]`` bool (``S = eval_size``), ``full_masks [N, H, W]`` bool.
    """
    import cv2

    from ivadjax.sim._patrol import HAZARD_CLASS0

    frames = np.asarray(episodes.frames)
    B, Tf = frames.shape[:2]
    seg = np.asarray(episodes.segmentation).reshape(B * Tf, *frames.shape[2:4])
    full = seg >= HAZARD_CLASS0
    small = np.stack([cv2.resize(m.astype(np.float32), (eval_size, eval_size),
                                 interpolation=cv2.INTER_AREA) >= 0.5 for m in full])
    label = np.asarray(episodes.label)[:, np.asarray(episodes.frame_index)].reshape(-1)
    return dict(
        images=frames.reshape(B * Tf, *frames.shape[2:]),
        label=label,
        kind=np.repeat(np.asarray(episodes.anomaly), Tf),
        patrol=np.repeat(np.arange(B), Tf),
        time=np.tile(np.arange(Tf), B),
        masks=small,
        full_masks=full,
    )


def class_metrics(scores: np.ndarray, maps: np.ndarray, frames: dict, names: Sequence[str]) -> dict:
    """Image ROC AUC and patch-level PR AUC, overall and per hazard class.

    Args:
        scores: ``[N]`` image scores.
        maps: ``[N, S, S]`` anomaly maps at the masks' resolution.
        frames: from :func:`patrol_frames`.
        names: ``anomaly_names`` (``"none"`` first).

    Returns:
        ``{"all": {"roc_auc", "pr_auc"}, <class>: {...}}``; a class with no visible
        hazard frame is left out.
    """
    from ivadjax.eval import pr_auc, roc_auc

    label, kind, masks = frames["label"], frames["kind"], frames["masks"]
    out = {}
    groups = [("all", np.ones_like(label))] + [(n, kind == i) for i, n in enumerate(names) if i > 0]
    for name, members in groups:
        sel = ~label | (label & members)
        if not (label & members).any() or label[sel].all():
            continue
        out[name] = {"roc_auc": roc_auc(scores[sel], label[sel]),
                     "pr_auc": pr_auc(maps[sel].reshape(-1), masks[sel].reshape(-1))}
    return out


def _alarm_stats(alarm: np.ndarray, label: np.ndarray, kind: np.ndarray) -> dict:
    """False alarms and detection of ``[B, Tf]`` alarms against ``[B, Tf]`` labels."""
    normal_frames = ~label
    normal_patrols = kind == 0
    hazard_patrols = (kind > 0) & label.any(axis=1)
    return {
        "frame_false_alarm_rate": float(alarm[normal_frames].mean()) if normal_frames.any() else None,
        "frame_recall": float(alarm[label].mean()) if label.any() else None,
        "patrols_with_false_alarm": float(alarm[normal_patrols].any(axis=1).mean()) if normal_patrols.any() else None,
        "hazards_detected": float((alarm & label)[hazard_patrols].any(axis=1).mean()) if hazard_patrols.any() else None,
    }


def _f1_threshold(scores, labels) -> float:
    from ivadjax.eval import f1_optimal_threshold

    return float(f1_optimal_threshold(scores, labels).threshold)


# ---- features and scoring -----------------------------------------------------------------


def _extract(backbone, images: np.ndarray, batch: int = 32):
    patches, globs = [], []
    for i in range(0, len(images), batch):
        p, g = backbone.extract(images[i:i + batch])
        patches.append(np.asarray(p, np.float32))
        globs.append(np.asarray(g, np.float32))
    return np.concatenate(patches), np.concatenate(globs)


def _score(bank, feats, *, k, refine, mode, eval_size, top_images=None):
    import jax

    from ivadjax import knn

    p, g = feats
    top = min(bank.num_images, top_images or k)  # stage 1 (two-stage mode only)
    maps, scores = [], []
    for i in range(0, len(p), 256):
        m, s = knn.score(bank, p[i:i + 256], g[i:i + 256], k=k, top_images=top, refine=refine,
                         mode=mode)
        m = jax.image.resize(m, (m.shape[0], eval_size, eval_size), method="bilinear")
        maps.append(np.asarray(m))
        scores.append(np.asarray(s))
    return np.concatenate(maps), np.concatenate(scores)


def _time_search(bank, feats, *, k, n, repeats=3) -> dict:
    """Milliseconds per image: exact whole-bank search and the two-stage search."""
    from ivadjax import knn

    p, g = feats[0][:n], feats[1][:n]
    full = bank.replace(coreset_patches=None, coreset_index=None)
    out = {}
    for name, kw in (("exact_whole_bank", dict(mode="patchcore")),
                     ("two_stage", dict(mode="two_stage", top_images=min(k, bank.num_images)))):
        run = lambda: knn.score(full, p, g, k=k, refine=0, **kw)[1].block_until_ready()
        run()  # compile
        best = min(_timed(run) for _ in range(repeats))
        out[name] = 1000.0 * best / len(p)
    return out


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# ---- figures -------------------------------------------------------------------------------


def _mask_overlay(image, pred, truth):
    import cv2

    h, w = image.shape[:2]
    pred = cv2.resize(pred.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    truth = cv2.resize(truth.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    out = image.astype(np.float32).copy()
    for sel, c in ((pred & truth, _TP), (pred & ~truth, _FP), (~pred & truth, _FN)):
        out[sel] = 0.45 * out[sel] + 0.55 * np.asarray(c, np.float32)
    return out.astype(np.uint8)


def _fig3(path, query, overlay, neighbours, title):
    """Query | predicted mask (TP/FP/FN) | retrieved bank images, one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 2 + len(neighbours)
    fig, axes = plt.subplots(1, n, figsize=(1.6 * n, 1.9))
    panels = [("query", query), ("mask", overlay)] + [(f"nn {i + 1}", im) for i, im in enumerate(neighbours)]
    for ax, (name, im) in zip(axes, panels):
        ax.imshow(im)
        ax.set_title(name, fontsize=7)
        ax.axis("off")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---- tables --------------------------------------------------------------------------------


def _f(v) -> str:
    return "–" if v is None else f"{v:.4f}"


def _class_table(per_backbone: Mapping[str, dict], names, title) -> str:
    bbs = list(per_backbone)
    head = "| Class | " + " | ".join(f"{b} ROC AUC | {b} PR AUC" for b in bbs) + " |\n"
    head += "|---|" + "---|---|" * len(bbs) + "\n"
    rows = []
    for cls in list(names[1:]) + ["all"]:
        cells = []
        for b in bbs:
            m = per_backbone[b].get(cls, {})
            cells += [_f(m.get("roc_auc")), _f(m.get("pr_auc"))]
        rows.append(f"| {'All' if cls == 'all' else cls} | " + " | ".join(cells) + " |")
    return f"{title}\n\n{head}" + "\n".join(rows) + "\n"


def _settings_table(settings: list) -> str:
    head = ("| Method | Weights | k | MR | Val ROC AUC | Same ROC AUC | Same PR AUC | "
            "Shifted ROC AUC | Shifted PR AUC |\n|---|---|---|---|---|---|---|---|---|\n")
    rows = []
    for s in settings:
        mark = " (selected)" if s.get("selected") else ""
        rows.append(f"| {s['method']}{mark} | {s['weights']} | {s['k']} | {'+' if s['refine'] > 1 else '–'} | "
                    f"{_f(s['validation']['all'].get('roc_auc'))} | {_f(s['same']['all'].get('roc_auc'))} | "
                    f"{_f(s['same']['all'].get('pr_auc'))} | {_f(s['shifted']['all'].get('roc_auc'))} | "
                    f"{_f(s['shifted']['all'].get('pr_auc'))} |")
    return head + "\n".join(rows) + "\n"


def _temporal_table(temporal: Mapping[str, dict], window: int) -> str:
    head = ("| Backbone (selected) | Condition | Frames | Frame false-alarm rate | Frame recall | "
            "Normal patrols with a false alarm | Hazards detected |\n|---|---|---|---|---|---|---|\n")
    rows = []
    for b, t in temporal.items():
        for cond in ("same", "shifted"):
            for w_name, w in (("single", 1), (f"causal mean of {window}", window)):
                m = t[cond][str(w)]
                rows.append(f"| {b} | {cond} | {w_name} | {_f(m['frame_false_alarm_rate'])} | "
                            f"{_f(m['frame_recall'])} | {_f(m['patrols_with_false_alarm'])} | "
                            f"{_f(m['hazards_detected'])} |")
    return head + "\n".join(rows) + "\n"


def _search_table(search: Mapping[str, dict], device: str) -> str:
    head = (f"| Backbone | Bank images | Exact whole-bank search (ms/image) | Two-stage search "
            f"(ms/image) | Device |\n|---|---|---|---|---|\n")
    rows = [f"| {b} | {s['bank_images']} | {s['exact_whole_bank']:.2f} | {s['two_stage']:.2f} | {device} |"
            for b, s in search.items()]
    return head + "\n".join(rows) + "\n"


# ---- the study -----------------------------------------------------------------------------


def run_patrol_study(
    out_dir: str,
    *,
    seed: int = 0,
    sizes: Optional[Mapping[str, int]] = None,
    backbones: Optional[Mapping[str, Optional[str]]] = None,
    ks: Sequence[int] = (10, 20, 30),
    refine: Sequence[int] = (0, 3),
    patchcore: bool = True,
    coreset_ratio: float = 0.1,
    image_size: int = 224,
    frame_every: int = 20,
    temporal_window: int = 5,
    timing_images: int = 32,
    figures: int = 3,
    overwrite: bool = False,
    log: Callable[[str], None] = print,
) -> Dict[str, Any]:
    """Seed 001's study (Tables 2-4, Fig. 3) on simulated patrols, into ``out_dir``.

    Args:
        out_dir: the run folder (written atomically; see ``prepare_run_dir``).
        seed: seed of the patrols, random backbones and coresets.
        sizes: patrols per split: ``bank`` (normal only), ``validation`` (mixed, the
            bank's building) and ``test`` (mixed, per condition).
        backbones: ``{name: weights}``, weights ``"imagenet"``, a file or ``None``
            (random initialisation). Default :data:`DEFAULT_PATROL_BACKBONES`.
        ks: neighbours per patch (stage 2); stage 1 keeps ``k`` bank images, as in
            the paper's Fig. 3.
        refine: map-refinement box sizes to compare (0 = off).
        patchcore: also run the PatchCore baseline (k = 1 over a coreset of the
            whole bank, no global stage, no refinement).
        coreset_ratio: PatchCore's coreset fraction.
        image_size: side of the rendered frames and of the backbone input (a
            multiple of 32).
        frame_every: control frames per camera frame (20 gives 40 frames a patrol).
        temporal_window: frames of the causal mean (1 = none).
        timing_images: test images timed per search method.
        figures: Fig. 3 style figures written (one per hazard class, most visible first).
        overwrite: replace an existing ``out_dir``.
        log: progress lines.

    Returns:
        The metrics dict also written to ``metrics.json``.

    Raises:
        ValueError: bad sizes, backbones, ``ks``, ``refine`` or ``image_size``.
    """
    import jax

    from ivadjax import knn, sim
    from ivadjax._checks import check_positive_int
    from ivadjax.models import get_backbone
    from ivadjax.pipeline._runs import finish_run_dir, prepare_run_dir, write_json

    sizes = dict(DEFAULT_PATROL_SIZES if sizes is None else sizes)
    for name in ("bank", "validation", "test"):
        if name not in sizes:
            raise ValueError(f"sizes must give 'bank', 'validation' and 'test', got {sorted(sizes)}")
        check_positive_int(f"sizes[{name!r}]", sizes[name])
    backbones = dict(DEFAULT_PATROL_BACKBONES if backbones is None else backbones)
    if not backbones:
        raise ValueError("backbones must name at least one backbone")
    ks = tuple(check_positive_int("ks", k) for k in ks)
    refine = tuple(int(r) for r in refine)
    if not ks or not refine:
        raise ValueError(f"ks and refine must be non-empty, got {ks} and {refine}")
    temporal_window = check_positive_int("temporal_window", temporal_window)
    if image_size % 32:
        raise ValueError(f"image_size must be a multiple of 32, got {image_size}")
    tmp = prepare_run_dir(out_dir, overwrite=overwrite)
    fig_dir = os.path.join(tmp, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    t_start = time.perf_counter()

    # 1. patrols
    key = jax.random.key(seed)
    settings = dict(image_size=image_size, frame_every=frame_every)
    same, shifted = sim.patrol_task("same", **settings), sim.patrol_task("shifted", **settings)
    k_bank, k_val, k_test = (jax.random.fold_in(key, i) for i in range(3))
    t0 = time.perf_counter()
    episodes = {
        "bank": sim.patrol_rollout(same, k_bank, sizes["bank"], anomalies=("none",)),
        "validation": sim.patrol_rollout(same, k_val, sizes["validation"]),
        "same": sim.patrol_rollout(same, k_test, sizes["test"]),
        "shifted": sim.patrol_rollout(shifted, k_test, sizes["test"]),  # same key: same routes, hazards
    }
    names = same.anomaly_names
    n_frames = sum(int(np.prod(e.frames.shape[:2])) for e in episodes.values())
    log(f"patrols rendered: {n_frames} frames at {image_size}x{image_size} in "
        f"{time.perf_counter() - t0:.1f} s")
    grid = image_size // 16
    eval_size = 4 * grid
    data = {s: patrol_frames(e, eval_size) for s, e in episodes.items()}
    for s in ("validation", "same", "shifted"):
        d = data[s]
        log(f"  {s}: {len(d['label'])} frames, {int(d['label'].sum())} show a hazard")

    results, search, temporal, per_table = [], {}, {}, {"same": {}, "shifted": {}}
    figure_paths = []
    for bi, (bname, weights) in enumerate(backbones.items()):
        t0 = time.perf_counter()
        bb = get_backbone(bname, weights=weights, input_size=image_size,
                          key=jax.random.fold_in(key, 100 + bi))
        feats = {s: _extract(bb, d["images"]) for s, d in data.items()}
        label = f"{bname} ({'ImageNet' if weights == 'imagenet' else 'random init' if weights is None else 'file'})"
        log(f"{label}: features of {n_frames} frames in {time.perf_counter() - t0:.1f} s")
        bank = knn.build_bank(*feats["bank"], coreset_ratio=coreset_ratio if patchcore else None,
                              key=jax.random.fold_in(key, 200 + bi))
        rows = []
        grid_settings = [("two_stage", k, r) for k in ks for r in refine]
        if patchcore:
            grid_settings.append(("patchcore", 1, 0))
        for mode, k, r in grid_settings:
            row = {"method": "PatchCore" if mode == "patchcore" else bname, "backbone": bname,
                   "weights": "ImageNet" if weights == "imagenet" else ("random" if weights is None else "file"),
                   "mode": mode, "k": k, "refine": r}
            scored = {}
            for s in ("validation", "same", "shifted"):
                maps, scores = _score(bank, feats[s], k=k, refine=r, mode=mode, eval_size=eval_size)
                scored[s] = (maps, scores)
                row[s] = class_metrics(scores, maps, data[s], names)
            row["_scored"] = scored
            rows.append(row)
            log(f"  {mode} k={k} MR={r}: val ROC {_f(row['validation']['all'].get('roc_auc'))} | same "
                f"ROC {_f(row['same']['all'].get('roc_auc'))} PR {_f(row['same']['all'].get('pr_auc'))} | "
                f"shifted ROC {_f(row['shifted']['all'].get('roc_auc'))} PR {_f(row['shifted']['all'].get('pr_auc'))}")
        # 4. selection on validation only
        two = [r for r in rows if r["mode"] == "two_stage"]
        best = max(two, key=lambda r: (r["validation"]["all"].get("roc_auc") or 0.0,
                                       r["validation"]["all"].get("pr_auc") or 0.0))
        best["selected"] = True
        for cond in ("same", "shifted"):
            per_table[cond][label] = best[cond]
        # 5. temporal aggregation of the selected setting, thresholds from validation
        temporal[label] = {"k": best["k"], "refine": best["refine"], "window": temporal_window,
                           "same": {}, "shifted": {}}
        for w in sorted({1, temporal_window}):
            def agg(split):
                s = best["_scored"][split][1]
                B = episodes[split].frames.shape[0]
                return causal_mean(s.reshape(B, -1), w)
            val_lab = data["validation"]["label"].reshape(episodes["validation"].frames.shape[0], -1)
            thr = _f1_threshold(agg("validation").reshape(-1), val_lab.reshape(-1))
            temporal[label][f"threshold_{w}"] = thr
            for cond in ("same", "shifted"):
                B = episodes[cond].frames.shape[0]
                lab = data[cond]["label"].reshape(B, -1)
                temporal[label][cond][str(w)] = _alarm_stats(agg(cond) >= thr, lab, np.asarray(episodes[cond].anomaly))
        # 6. search time
        search[label] = dict(_time_search(bank, feats["same"], k=10 if 10 in ks else ks[0], n=timing_images),
                             bank_images=bank.num_images, patches_per_image=bank.patches_per_image,
                             channels=bank.channels)
        # 7. Fig. 3 style figures for the first backbone's selected setting
        if bi == 0 and figures > 0:
            figure_paths = _write_figures(fig_dir, best, data, feats, bank, names, figures,
                                          temporal[label]["threshold_1"], bname)
        for r in rows:
            r.pop("_scored")
        results += rows
        log(f"  selected on validation: k={best['k']} MR={best['refine']}; search "
            f"{search[label]['exact_whole_bank']:.2f} ms exact vs {search[label]['two_stage']:.2f} ms two-stage")

    device = f"{jax.default_backend()} ({os.cpu_count()} cores)" if jax.default_backend() == "cpu" else jax.default_backend()
    tables = {
        "table_same.md": _class_table(per_table["same"], names,
                                      "Image ROC AUC and patch PR AUC per hazard, test in the bank's building (cf. seed 001, Table 2); each backbone at its setting selected on validation."),
        "table_shifted.md": _class_table(per_table["shifted"], names,
                                         "The same under other lighting with furniture moved (cf. Table 3)."),
        "table_settings.md": _settings_table(results),
        "table_temporal.md": _temporal_table(temporal, temporal_window),
        "table_search.md": _search_table(search, device),
    }
    for name, text in tables.items():
        with open(os.path.join(tmp, name), "w") as f:
            f.write(text)
    metrics = {
        "seed": seed, "sizes": sizes, "image_size": image_size, "frame_every": frame_every,
        "frames": {s: int(len(d["label"])) for s, d in data.items()},
        "hazard_frames": {s: int(d["label"].sum()) for s, d in data.items()},
        "eval_size": eval_size, "ks": list(ks), "refine": list(refine),
        "coreset_ratio": coreset_ratio if patchcore else None,
        "settings": results, "temporal": temporal, "search_ms_per_image": search,
        "device": device, "figures": [os.path.relpath(p, tmp) for p in figure_paths],
        "wall_s": time.perf_counter() - t_start,
    }
    write_json(os.path.join(tmp, "metrics.json"), metrics)
    write_json(os.path.join(tmp, "run.json"), {"experiment": "patrol", "task": "patrol",
                                               "conditions": ["same", "shifted"],
                                               "backbones": {b: w for b, w in backbones.items()}})
    final = finish_run_dir(tmp, out_dir)
    log(tables["table_settings.md"])
    log(tables["table_temporal.md"])
    log(tables["table_search.md"])
    log(f"study written to {out_dir} in {metrics['wall_s']:.0f} s")
    return metrics


def _write_figures(fig_dir, best, data, feats, bank, names, count, threshold, bname) -> list:
    """Fig. 3 style: for the most visible hazard frame of each class (test, same building)."""
    from ivadjax.knn._search import l2_normalize

    maps, scores = best["_scored"]["same"]
    d = data["same"]
    area = d["full_masks"].reshape(len(d["label"]), -1).mean(axis=1)
    paths = []
    order = [i for i, n in enumerate(names) if i > 0]
    cand = []
    for c in order:
        idx = np.flatnonzero(d["label"] & (d["kind"] == c))
        if len(idx):
            cand.append((float(area[idx].max()), c, int(idx[np.argmax(area[idx])])))
    cand.sort(reverse=True)
    bank_images = data["bank"]["images"]
    gq = np.asarray(l2_normalize(feats["same"][1]))
    gb = np.asarray(bank.global_features)
    for _, c, i in cand[:count]:
        nn = np.argsort(-(gb @ gq[i]))[:min(5, len(gb))]
        pred = maps[i] >= threshold
        overlay = _mask_overlay(d["images"][i], pred, d["masks"][i])
        path = os.path.join(fig_dir, f"patrol_fig3_{names[c]}.png")
        _fig3(path, d["images"][i], overlay, [bank_images[j] for j in nn],
              f"{names[c]}: score {scores[i]:.3f} (threshold {threshold:.3f}); {bname}, k={best['k']}, "
              f"MR={best['refine']}; green TP, red FP, blue FN")
        paths.append(path)
    return paths

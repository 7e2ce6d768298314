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

With ``cache_dir`` the rendered patrols and each backbone's features are kept on disk
and reused by later runs with the same data (``ivadjax sweep`` over a patrol config:
:data:`SWEEP_COLUMNS`, :func:`sweep_row`). Nothing here needs OpenCV: masks and
overlays are resized by integer factors in numpy (:func:`resize_area`,
:func:`resize_nearest`).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import hashlib
import json
import os
import time
import zlib
from typing import Any, Callable, Dict, Mapping, Optional, Sequence

import numpy as np

__all__ = ["run_patrol_study", "DEFAULT_PATROL_SIZES", "DEFAULT_PATROL_BACKBONES",
           "causal_mean", "patrol_frames", "class_metrics", "resize_area", "resize_nearest",
           "SWEEP_COLUMNS", "sweep_row"]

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


def _integer_factors(src: tuple, dst: tuple, *, down: bool):
    """``(fh, fw)`` when ``dst`` divides ``src`` (``down``) or ``src`` divides ``dst``."""
    (sh, sw), (dh, dw) = src, dst
    a, b = ((sh, dh), (sw, dw)) if down else ((dh, sh), (dw, sw))
    if a[0] % a[1] or b[0] % b[1]:
        return None
    return a[0] // a[1], b[0] // b[1]


def _check_resize_args(x, size) -> tuple:
    if np.ndim(x) < 2:
        raise ValueError(f"x must have at least 2 dimensions [..., H, W], got shape {np.shape(x)}")
    try:
        h, w = (int(size), int(size)) if np.ndim(size) == 0 else (int(size[0]), int(size[1]))
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"size must be an int or (height, width), got {size!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"size must be positive, got {size!r}")
    return h, w


def _cv2_resize(x: np.ndarray, h: int, w: int, interpolation: str) -> np.ndarray:
    """OpenCV's resize over the leading axes of ``[..., H, W]`` (non-integer factors)."""
    try:
        import cv2
    except ImportError:
        raise ValueError(f"resizing [{x.shape[-2]}, {x.shape[-1]}] to [{h}, {w}] is not by an "
                         "integer factor, which needs OpenCV (opencv-python-headless); "
                         "numpy handles integer factors only") from None
    flag = {"area": cv2.INTER_AREA, "nearest": cv2.INTER_NEAREST}[interpolation]
    flat = x.reshape(-1, *x.shape[-2:])
    out = np.stack([cv2.resize(m, (w, h), interpolation=flag) for m in flat])
    return out.reshape(*x.shape[:-2], h, w)


def resize_area(x: np.ndarray, size) -> np.ndarray:
    """Area (box) downsampling of ``[..., H, W]`` maps, OpenCV's ``INTER_AREA``.

    When ``size`` divides ``(H, W)`` (the study's masks: ``H / 4`` per side), each
    output pixel is the exact mean of its ``fh x fw`` block, in numpy, which is what
    ``cv2.resize(..., interpolation=cv2.INTER_AREA)`` computes for integer factors
    (tested). Other sizes fall back to OpenCV.

    Args:
        x: ``[..., H, W]`` float maps (e.g. 0/1 masks as float32).
        size: ``S`` or ``(h, w)``.

    Returns:
        ``[..., h, w]`` float32 (float64 input stays float64).

    Raises:
        ValueError: ``x`` below 2-D, a bad ``size``, or a non-integer factor without OpenCV.
    """
    h, w = _check_resize_args(x, size)
    x = np.asarray(x)
    x = x if x.dtype == np.float64 else x.astype(np.float32)
    H, W = x.shape[-2:]
    f = _integer_factors((H, W), (h, w), down=True)
    if f is None:
        return _cv2_resize(x, h, w, "area")
    # float64 sums, then back: the block mean of 0/1 masks is exact either way
    blocks = x.reshape(*x.shape[:-2], h, f[0], w, f[1]).astype(np.float64)
    return blocks.mean(axis=(-3, -1)).astype(x.dtype)


def resize_nearest(x: np.ndarray, size) -> np.ndarray:
    """Nearest-neighbour resize of ``[..., H, W]`` maps, OpenCV's ``INTER_NEAREST``.

    Output pixel ``(i, j)`` takes input ``(floor(i * H / h), floor(j * W / w))``. For
    integer up- or down-sampling factors that is a repeat (or a stride) in numpy,
    equal to ``cv2.resize(..., interpolation=cv2.INTER_NEAREST)`` (tested); other
    sizes fall back to OpenCV.

    Args:
        x: ``[..., H, W]`` maps of any dtype (bool masks included).
        size: ``S`` or ``(h, w)``.

    Returns:
        ``[..., h, w]``, the dtype of ``x``.

    Raises:
        ValueError: ``x`` below 2-D, a bad ``size``, or a non-integer factor without OpenCV.
    """
    h, w = _check_resize_args(x, size)
    x = np.asarray(x)
    H, W = x.shape[-2:]
    up = _integer_factors((H, W), (h, w), down=False)
    down = _integer_factors((H, W), (h, w), down=True)
    if up is not None and h >= H and w >= W:
        return np.repeat(np.repeat(x, up[0], axis=-2), up[1], axis=-1)
    if down is not None:
        return x[..., ::down[0], ::down[1]]
    dtype = x.dtype
    src = x.astype(np.uint8) if dtype == bool else x
    return _cv2_resize(src, h, w, "nearest").astype(dtype)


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
    from ivadjax.sim._patrol import HAZARD_CLASS0

    frames = np.asarray(episodes.frames)
    B, Tf = frames.shape[:2]
    seg = np.asarray(episodes.segmentation).reshape(B * Tf, *frames.shape[2:4])
    full = seg >= HAZARD_CLASS0
    label = np.asarray(episodes.label)[:, np.asarray(episodes.frame_index)].reshape(-1)
    return dict(
        images=frames.reshape(B * Tf, *frames.shape[2:]),
        label=label,
        kind=np.repeat(np.asarray(episodes.anomaly), Tf),
        patrol=np.repeat(np.arange(B), Tf),
        time=np.tile(np.arange(Tf), B),
        masks=_small_masks(full, eval_size),
        full_masks=full,
    )


def _small_masks(full: np.ndarray, eval_size: int) -> np.ndarray:
    """``[N, H, W]`` bool -> ``[N, S, S]`` bool: area-resized, hazard where >= half."""
    if len(full) == 0:
        return np.zeros((0, eval_size, eval_size), bool)
    return resize_area(full.astype(np.float32), eval_size) >= 0.5


def _average_precision(s_desc: np.ndarray, y: np.ndarray) -> float:
    """Average precision of scores sorted descending, ties grouped: ``ivadjax.eval.pr_auc``
    without its sort."""
    last = np.r_[np.flatnonzero(np.diff(s_desc)), s_desc.size - 1]  # last index of each tie run
    tps = np.cumsum(y, dtype=np.float64)[last]
    precision = tps / (last + 1)
    recall = tps / tps[-1]
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def class_metrics(scores: np.ndarray, maps: np.ndarray, frames: dict, names: Sequence[str]) -> dict:
    """Image ROC AUC and patch-level PR AUC, overall and per hazard class.

    The pixels of all maps are sorted once; each class's PR AUC takes its frames'
    pixels from that order (equal to ``ivadjax.eval.pr_auc`` of the selection, without
    sorting millions of pixels once per class).

    Args:
        scores: ``[N]`` image scores.
        maps: ``[N, S, S]`` anomaly maps at the masks' resolution.
        frames: from :func:`patrol_frames`.
        names: ``anomaly_names`` (``"none"`` first).

    Returns:
        ``{"all": {"roc_auc", "pr_auc"}, <class>: {...}}``; a class with no visible
        hazard frame is left out, and ``pr_auc`` is ``None`` where no mask pixel is set.
    """
    from ivadjax.eval import roc_auc

    label, kind, masks = frames["label"], frames["kind"], frames["masks"]
    maps = np.asarray(maps, np.float32)
    if maps.shape != masks.shape or not np.all(np.isfinite(maps)):
        raise ValueError(f"maps must be finite and match the masks {masks.shape}, got {maps.shape}")
    order = np.argsort(-maps.reshape(-1))  # ties need no stable order: they are grouped
    s_desc = maps.reshape(-1)[order]
    y_desc = masks.reshape(-1)[order]
    frame_of = order // int(np.prod(maps.shape[1:]))
    groups = [("all", np.ones_like(label))] + [(n, kind == i) for i, n in enumerate(names) if i > 0]

    def one(members):
        sel = ~label | (label & members)
        if not (label & members).any() or label[sel].all():
            return None
        keep = sel[frame_of]
        y = y_desc[keep]
        # PR AUC needs a hazard pixel at the masks' size (a visible thin cable may have none)
        return {"roc_auc": roc_auc(scores[sel], label[sel]),
                "pr_auc": _average_precision(s_desc[keep], y) if y.any() else None}

    # numpy releases the GIL in these passes over millions of pixels: one thread per class
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(len(groups), os.cpu_count() or 1)) as ex:
        done = list(ex.map(one, [m for _, m in groups]))
    return {name: r for (name, _), r in zip(groups, done) if r is not None}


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


def _label(bname: str, weights) -> str:
    """``"mobilenet_v2 (ImageNet)"``: a backbone as the tables name it."""
    kind = "ImageNet" if weights == "imagenet" else "random init" if weights is None else "file"
    return f"{bname} ({kind})"


def _name_key(key, tag: int, name: str):
    """``fold_in(fold_in(key, tag), crc32(name))``: a key per backbone name, whatever
    the order or number of backbones in the run."""
    import jax

    return jax.random.fold_in(jax.random.fold_in(key, tag), zlib.crc32(name.encode()) & 0x7FFFFFFF)


def _weights_id(weights) -> Optional[str]:
    """What identifies a backbone's weights in the cache (a file: path, size, time)."""
    if weights is None or weights == "imagenet":
        return weights
    path = os.path.abspath(str(weights))
    st = os.stat(path) if os.path.exists(path) else None
    return f"{path}:{st.st_size}:{int(st.st_mtime)}" if st else path


def device_name() -> str:
    """The device jax runs on, as the search tables name it: ``"cpu (16 cores)"`` or
    ``"gpu NVIDIA H100 80GB HBM3"``."""
    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return f"cpu ({os.cpu_count()} cores)"
    return f"{dev.platform} {getattr(dev, 'device_kind', '')}".strip()


def _render_splits(key, sizes, image_size: int, frame_every: int, workers: int = 1) -> dict:
    """The study's patrols as flat frame sets (:func:`patrol_frames`, masks left out)."""
    import jax

    from ivadjax import sim

    settings = dict(image_size=image_size, frame_every=frame_every)
    same, shifted = sim.patrol_task("same", **settings), sim.patrol_task("shifted", **settings)
    k_bank, k_val, k_test = (jax.random.fold_in(key, i) for i in range(3))
    kw = dict(workers=workers)
    episodes = {
        "bank": sim.patrol_rollout(same, k_bank, sizes["bank"], anomalies=("none",), **kw),
        "validation": sim.patrol_rollout(same, k_val, sizes["validation"], **kw),
        "same": sim.patrol_rollout(same, k_test, sizes["test"], **kw),
        "shifted": sim.patrol_rollout(shifted, k_test, sizes["test"], **kw),  # same key: same routes, hazards
    }
    out = {}
    for split, e in episodes.items():
        d = patrol_frames(e, 4 * (image_size // 16))
        d.pop("masks")
        out[split] = d
    return out


def _extract_splits(backbone, data: Mapping[str, dict]) -> dict:
    out = {}
    for split, d in data.items():
        p, g = _extract(backbone, d["images"])
        out[split] = {"patches": p, "global": g}
    return out


# ---- the on-disk cache of patrols and features ----------------------------------------------

#: Bumped when what the cache holds changes meaning.
_CACHE_VERSION = 1


@contextlib.contextmanager
def _file_lock(path: str):
    """An exclusive lock on ``path`` (POSIX ``flock``; none where it does not exist)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: runs in parallel may compute an entry twice
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _cache_path(cache_dir: str, name: str, params: Mapping) -> str:
    text = json.dumps({"version": _CACHE_VERSION, **params}, sort_keys=True, default=str)
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    return os.path.join(cache_dir, f"{name}_{digest}")


def _cached(cache_dir: Optional[str], name: str, params: Mapping, compute: Callable[[], dict], *,
            log: Callable[[str], None] = print):
    """``compute()`` (``{split: {field: array}}``), kept in ``cache_dir`` under ``name``
    and a hash of ``params``.

    Returns:
        ``(value, loaded)``: ``loaded`` is True when it came from the cache.
    """
    if cache_dir is None:
        return compute(), False
    os.makedirs(cache_dir, exist_ok=True)
    base = _cache_path(cache_dir, name, params)
    path = base + ".npz"
    with _file_lock(base + ".lock"):  # a parallel run computing it: wait, then load
        if os.path.isfile(path):
            with np.load(path, allow_pickle=False) as z:
                out: Dict[str, dict] = {}
                for k in z.files:
                    split, field = k.split("/", 1)
                    out.setdefault(split, {})[field] = z[k]
            return out, True
        value = compute()
        tmp = base + ".tmp.npz"
        with open(tmp, "wb") as f:
            np.savez(f, **{f"{split}/{field}": np.asarray(v) for split, d in value.items()
                           for field, v in d.items()})
        os.replace(tmp, path)  # whole or absent, never half written
        with open(base + ".json", "w") as f:
            json.dump({"version": _CACHE_VERSION, **params}, f, indent=1, default=str)
        log(f"  cached {os.path.basename(path)} ({os.path.getsize(path) / 2**20:.0f} MiB)")
        return value, False



def _extract(backbone, images: np.ndarray, batch: int = 32):
    """Features of ``[N, H, W, 3]`` images in batches of ``batch``, the last one padded
    (one compiled shape per backbone, whatever ``N``; images are independent)."""
    patches, globs = [], []
    for i in range(0, len(images), batch):
        chunk = images[i:i + batch]
        n = len(chunk)
        if n < batch:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch - n, axis=0)])
        p, g = backbone.extract(chunk)
        patches.append(np.asarray(p, np.float32)[:n])
        globs.append(np.asarray(g, np.float32)[:n])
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
    h, w = image.shape[:2]
    pred = resize_nearest(np.asarray(pred, bool), (h, w))
    truth = resize_nearest(np.asarray(truth, bool), (h, w))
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
    head = ("| Backbone | Bank images | Exact whole-bank search (ms/image) | Two-stage search "
            "(ms/image) | Device |\n|---|---|---|---|---|\n")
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
    render_workers: int = 1,
    cache_dir: Optional[str] = None,
    overwrite: bool = False,
    log: Callable[[str], None] = print,
) -> Dict[str, Any]:
    """Seed 001's study (Tables 2-4, Fig. 3) on simulated patrols, into ``out_dir``.

    Args:
        out_dir: the run folder (written atomically; see ``staged_run_dir``).
        seed: seed of the patrols, random backbones and coresets (the keys of a
            backbone and of its coreset follow from the seed and the backbone's name).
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
        render_workers: processes that render patrols (1: this one; 0: one per CPU
            core); the frames do not depend on it.
        cache_dir: a folder that keeps the rendered patrols (per seed, sizes, image
            size, frame rate) and each backbone's features of them (per backbone and
            weights as well) between runs, so that runs differing only in ``ks``,
            ``refine``, ``patchcore``, ``coreset_ratio``, ``temporal_window`` or the
            choice of backbones render and extract nothing twice (``ivadjax sweep``
            sets it to ``SWEEP_DIR/cache``); runs in parallel wait for each other
            instead of rendering the same patrols twice. Keyed by those arguments,
            not by the code: clear it after changing the task or a backbone.
            ``None``: no cache.
        overwrite: replace an existing ``out_dir``.
        log: progress lines.

    Returns:
        The metrics dict also written to ``metrics.json`` (``timings_s``: seconds per
        stage, per backbone).

    Raises:
        ValueError: bad sizes, backbones, ``ks``, ``refine`` or ``image_size``.
    """
    import jax

    from ivadjax import knn, sim
    from ivadjax._checks import check_int, check_positive_int
    from ivadjax.models import get_backbone
    from ivadjax.pipeline._runs import finish_run_dir, staged_run_dir, write_json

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
    render_workers = check_int("render_workers", render_workers, minimum=0)
    if image_size % 32:
        raise ValueError(f"image_size must be a multiple of 32, got {image_size}")
    with staged_run_dir(out_dir, overwrite=overwrite) as tmp:
        fig_dir = os.path.join(tmp, "figures")
        os.makedirs(fig_dir, exist_ok=True)
        t_start = time.perf_counter()

        # 1. patrols (rendered once; with ``cache_dir``, once per sweep)
        key = jax.random.key(seed)
        grid = image_size // 16
        eval_size = 4 * grid
        names = sim.patrol_task("same", image_size=image_size, frame_every=frame_every).anomaly_names
        timings: Dict[str, Any] = {"features": {}, "bank": {}, "scoring": {}, "search": {}}
        t0 = time.perf_counter()
        data, cached = _cached(cache_dir, "patrols", dict(seed=seed, sizes=sizes, image_size=image_size,
                                                         frame_every=frame_every),
                               lambda: _render_splits(key, sizes, image_size, frame_every, render_workers),
                               log=log)
        for d in data.values():  # masks at the study's evaluation size (not cached: cheap)
            d["masks"] = _small_masks(d["full_masks"], eval_size)
        n_patrols = {s_: int(d["patrol"].max()) + 1 if len(d["patrol"]) else 0 for s_, d in data.items()}
        n_frames = sum(len(d["label"]) for d in data.values())
        timings["render"] = time.perf_counter() - t0
        log(f"patrols {'loaded from the cache' if cached else 'rendered'}: {n_frames} frames at "
            f"{image_size}x{image_size} in {timings['render']:.1f} s")
        for s in ("validation", "same", "shifted"):
            d = data[s]
            log(f"  {s}: {len(d['label'])} frames, {int(d['label'].sum())} show a hazard")

        results, search, temporal, per_table = [], {}, {}, {"same": {}, "shifted": {}}
        figure_paths = []
        for bi, (bname, weights) in enumerate(backbones.items()):
            t0 = time.perf_counter()
            label = _label(bname, weights)
            bb_key = _name_key(key, 100, bname)  # by name: a backbone's init does not depend on its position
            feats, cached = _cached(
                cache_dir, f"features_{bname}",
                dict(seed=seed, sizes=sizes, image_size=image_size, frame_every=frame_every,
                     backbone=bname, weights=_weights_id(weights)),
                lambda: _extract_splits(get_backbone(bname, weights=weights, input_size=image_size,
                                                     key=bb_key), data),
                log=log)
            feats = {s_: (f["patches"], f["global"]) for s_, f in feats.items()}
            timings["features"][label] = time.perf_counter() - t0
            log(f"{label}: features of {n_frames} frames {'loaded from the cache' if cached else 'computed'} "
                f"in {timings['features'][label]:.1f} s")
            t0 = time.perf_counter()
            bank = knn.build_bank(*feats["bank"], coreset_ratio=coreset_ratio if patchcore else None,
                                  key=_name_key(key, 200, bname))
            jax.block_until_ready(bank)
            timings["bank"][label] = time.perf_counter() - t0
            t0 = time.perf_counter()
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
            timings["scoring"][label] = time.perf_counter() - t0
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
                    return causal_mean(s.reshape(n_patrols[split], -1), w)
                val_lab = data["validation"]["label"].reshape(n_patrols["validation"], -1)
                thr = _f1_threshold(agg("validation").reshape(-1), val_lab.reshape(-1))
                temporal[label][f"threshold_{w}"] = thr
                for cond in ("same", "shifted"):
                    B = n_patrols[cond]
                    lab = data[cond]["label"].reshape(B, -1)
                    kinds = data[cond]["kind"].reshape(B, -1)[:, 0]
                    temporal[label][cond][str(w)] = _alarm_stats(agg(cond) >= thr, lab, kinds)
            # 6. search time
            t0 = time.perf_counter()
            search[label] = dict(_time_search(bank, feats["same"], k=10 if 10 in ks else ks[0], n=timing_images),
                                 bank_images=bank.num_images, patches_per_image=bank.patches_per_image,
                                 channels=bank.channels)
            timings["search"][label] = time.perf_counter() - t0
            # 7. Fig. 3 style figures for the first backbone's selected setting
            if bi == 0 and figures > 0:
                t0 = time.perf_counter()
                figure_paths = _write_figures(fig_dir, best, data, feats, bank, names, figures,
                                              temporal[label]["threshold_1"], bname)
                timings["figures"] = time.perf_counter() - t0
            for r in rows:
                r.pop("_scored")
            results += rows
            log(f"  selected on validation: k={best['k']} MR={best['refine']}; search "
                f"{search[label]['exact_whole_bank']:.2f} ms exact vs {search[label]['two_stage']:.2f} ms two-stage")

        device = device_name()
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
            "timings_s": timings, "cache_dir": cache_dir is not None,
            "wall_s": time.perf_counter() - t_start,
        }
        write_json(os.path.join(tmp, "metrics.json"), metrics)
        write_json(os.path.join(tmp, "run.json"), {"experiment": "patrol", "task": "patrol",
                                                   "conditions": ["same", "shifted"],
                                                   "backbones": {b: w for b, w in backbones.items()}})
        finish_run_dir(tmp, out_dir)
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


# ---- one row of a sweep (``ivadjax sweep`` over a patrol config) ----------------------------

#: Columns of a patrol sweep's results table, after the point's parameters: the
#: two-stage setting with the best validation image ROC AUC over the point's backbones,
#: its test metrics in both conditions, the PatchCore baseline (best on validation),
#: false alarms and detection of the selected backbone without and with the causal
#: mean (bank's building), and its search times.
SWEEP_COLUMNS = ("selected", "val_roc_auc", "same_roc_auc", "same_pr_auc", "shifted_roc_auc",
                 "shifted_pr_auc", "patchcore_same_roc_auc", "patchcore_shifted_roc_auc",
                 "same_fa_patrols_single", "same_fa_patrols_mean", "same_detected_single",
                 "same_detected_mean", "exact_ms", "two_stage_ms")

#: What a patrol sweep's ``plots/PARAM.png`` draw: ``(column, legend, style)``.
SWEEP_PLOT = (("same_roc_auc", "same ROC AUC", "-o"), ("shifted_roc_auc", "shifted ROC AUC", "-s"),
              ("same_pr_auc", "same PR AUC", "--^"), ("shifted_pr_auc", "shifted PR AUC", "--v"))


def _val_key(row) -> tuple:
    v = row["validation"]["all"]
    return (v.get("roc_auc") or 0.0, v.get("pr_auc") or 0.0)


def sweep_row(metrics: Mapping[str, Any]) -> Dict[str, Any]:
    """The :data:`SWEEP_COLUMNS` of one study's metrics (``metrics.json``).

    Args:
        metrics: what :func:`run_patrol_study` returns.

    Returns:
        ``{column: value}``; ``selected`` reads ``"backbone k=K MR=R"``; a column with
        nothing to report (no PatchCore run, no hazard frame) is ``None``.

    Raises:
        ValueError: ``metrics`` without the study's ``settings``.
    """
    settings = metrics.get("settings") if isinstance(metrics, Mapping) else None
    if not settings:
        raise ValueError("metrics must be a patrol study's metrics, with 'settings'")
    out: Dict[str, Any] = {c: None for c in SWEEP_COLUMNS}
    two = [r for r in settings if r["mode"] == "two_stage"]
    pc = [r for r in settings if r["mode"] == "patchcore"]
    best = max(two, key=_val_key)
    out["selected"] = f"{best['backbone']} k={best['k']} MR={best['refine']}"
    out["val_roc_auc"] = best["validation"]["all"].get("roc_auc")
    for cond in ("same", "shifted"):
        for m in ("roc_auc", "pr_auc"):
            out[f"{cond}_{m}"] = best[cond]["all"].get(m)
    if pc:
        p = max(pc, key=_val_key)
        out["patchcore_same_roc_auc"] = p["same"]["all"].get("roc_auc")
        out["patchcore_shifted_roc_auc"] = p["shifted"]["all"].get("roc_auc")
    weights = {"ImageNet": "imagenet", "random": None}.get(best["weights"], "file")
    label = _label(best["backbone"], weights)
    t = metrics.get("temporal", {}).get(label)
    if t is not None:
        w = str(t["window"])
        out["same_fa_patrols_single"] = t["same"]["1"]["patrols_with_false_alarm"]
        out["same_fa_patrols_mean"] = t["same"][w]["patrols_with_false_alarm"]
        out["same_detected_single"] = t["same"]["1"]["hazards_detected"]
        out["same_detected_mean"] = t["same"][w]["hazards_detected"]
    sr = metrics.get("search_ms_per_image", {}).get(label)
    if sr is not None:
        out["exact_ms"], out["two_stage_ms"] = sr["exact_whole_bank"], sr["two_stage"]
    return out

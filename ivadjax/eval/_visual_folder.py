"""Run the visual k-NN expert on a folder of images (MVTec AD layout) and evaluate it."""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Optional

import numpy as np

__all__ = ["evaluate_image_folder", "heatmap_overlay"]


def heatmap_overlay(rgb: np.ndarray, heat: np.ndarray, *, alpha: float = 0.5, vmin: float = 0.0, vmax: float = 1.0):
    """Blends a JET colour map of ``heat`` over an image.

    Args:
        rgb: uint8 ``[H, W, 3]``.
        heat: ``[h, w]`` scores, resized bilinearly to ``H x W``.
        alpha: weight of the colour map.
        vmin, vmax: scores mapped to the two ends of the colour map.

    Returns:
        uint8 RGB ``[H, W, 3]``.
    """
    import cv2

    h, w = rgb.shape[:2]
    heat = np.asarray(heat, np.float32)
    if heat.shape != (h, w):
        heat = cv2.resize(heat, (w, h), interpolation=cv2.INTER_LINEAR)
    span = max(float(vmax) - float(vmin), 1e-12)
    u8 = np.clip((heat - vmin) / span * 255.0, 0, 255).astype(np.uint8)
    color = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    return cv2.addWeighted(np.asarray(rgb, np.uint8), 1.0 - alpha, color, alpha, 0.0)


def _extract_all(backbone, paths, image_size, batch_size, desc, progress):
    from tqdm.auto import tqdm

    from ivadjax.io import read_images

    patches, globs = [], []
    for i in tqdm(range(0, len(paths), batch_size), desc=desc, disable=not progress, leave=False):
        imgs = read_images(paths[i : i + batch_size], image_size)
        p, g = backbone.extract(imgs)
        patches.append(np.asarray(p, np.float32))
        globs.append(np.asarray(g, np.float32))
    return np.concatenate(patches), np.concatenate(globs)


def evaluate_image_folder(
    root: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    backbone: Any = "mobilenet_v2",
    weights: Optional[str] = "imagenet",
    k: int = 10,
    top_images: int = 10,
    refine: int = 3,
    image_size: int = 224,
    mode: str = "two_stage",
    coreset_ratio: Optional[float] = None,
    seed: int = 0,
    batch_size: int = 16,
    overlays: bool = True,
    alpha: float = 0.5,
    progress: bool = True,
) -> Dict[str, Any]:
    """Builds a bank from ``ROOT/train/good``, scores ``ROOT/test/*`` and evaluates.

    The folder follows MVTec AD (see :func:`ivadjax.io.scan_mvtec_layout`):
    ``train/good`` normal images, ``test/<defect>`` test images (``good`` =
    normal), optional ``ground_truth/<defect>/<name>_mask.png``. Each test image
    is scored by the two-stage k-NN of seed 001 (or PatchCore mode), eq. 1
    ``s_i = 1 - mean_k cos(f_i, f_j)``, refined by a box filter.

    Writes to ``out_dir``:

    - ``overlays/<defect>/<name>.png``: JET heat map over the image, one colour
      scale for the whole test set (its 1st to 99.9th percentile of map values);
    - ``scores.csv``: path, defect, label, image score;
    - ``metrics.json``: the returned dict.

    Args:
        root: the category folder.
        out_dir: output folder (created).
        backbone: a registry name for :func:`ivadjax.models.get_backbone`, or any
            object with ``extract(images_uint8 [B, H, W, 3]) -> (patches
            [B, h, w, C], global_features [B, G])``.
        weights: backbone weights when ``backbone`` is a name: ``"imagenet"``,
            ``None`` (random init) or a file path.
        k: neighbours per patch in eq. 1.
        top_images: bank images kept by the global stage.
        refine: box-filter size (0 = off).
        image_size: square size the images are read at, fed to the backbone, and at
            which maps and masks are compared.
        mode: ``"two_stage"`` or ``"patchcore"``.
        coreset_ratio: PatchCore coreset fraction (``mode="patchcore"``), or None.
        seed: seed of the coreset and of a randomly initialised backbone.
        batch_size: images per feature-extraction step.
        overlays: write the overlay images.
        alpha: overlay opacity of the heat map.
        progress: show progress bars.

    Returns:
        dict with ``num_train``, ``num_test``, ``num_anomalous``, ``image_auroc``,
        ``image_ap`` and ``f1_optimal`` (threshold, f1, precision, recall) when
        both classes are present, ``per_defect_image_auroc``, ``pixel_auroc`` and
        ``aupro`` (FPR up to 0.3) when every anomalous image has a mask (else
        ``pixel_metrics`` says how many have one), and the settings used.
    """
    import jax
    from tqdm.auto import tqdm

    from ivadjax import knn
    from ivadjax.eval import _image_metrics as M
    from ivadjax.io import read_image, read_mask, scan_mvtec_layout, write_image

    layout = scan_mvtec_layout(root)
    if not layout.test:
        raise ValueError(f"no test images under {os.path.join(os.fspath(root), 'test')!r}")
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    key = jax.random.PRNGKey(seed)
    if isinstance(backbone, str):
        from ivadjax.models import get_backbone

        backbone_name = backbone
        backbone = get_backbone(backbone, weights=weights, input_size=image_size, key=key)
    else:
        backbone_name = type(backbone).__name__
        weights = None

    train_p, train_g = _extract_all(backbone, layout.train, image_size, batch_size, "bank features", progress)
    bank = knn.build_bank(
        train_p,
        train_g,
        coreset_ratio=coreset_ratio if mode == "patchcore" else None,
        key=jax.random.fold_in(key, 1),
    )
    top_images = min(int(top_images), bank.num_images)
    test_paths = [t.path for t in layout.test]
    maps, scores = [], []
    for i in tqdm(range(0, len(test_paths), batch_size), desc="scoring", disable=not progress, leave=False):
        p, g = _extract_all(backbone, test_paths[i : i + batch_size], image_size, batch_size, "", False)
        m, s = knn.score(
            bank, p, g, k=k, top_images=top_images, refine=refine, mode=mode, image_size=(image_size, image_size)
        )
        maps.append(np.asarray(m))
        scores.append(np.asarray(s))
    maps = np.concatenate(maps)  # [N_test, S, S]
    scores = np.concatenate(scores)  # [N_test]
    labels = np.array([t.label for t in layout.test], bool)
    # Images lying directly in test/ have no defect folder, hence no label: scored and
    # listed in scores.csv, but left out of every metric.
    labelled = np.array([t.defect != "" for t in layout.test], bool)

    metrics: Dict[str, Any] = {
        "root": os.path.abspath(os.fspath(root)),
        "backbone": backbone_name,
        "weights": weights if isinstance(weights, (str, type(None))) else os.fspath(weights),
        "mode": mode,
        "k": int(k),
        "top_images": int(top_images),
        "refine": int(refine),
        "image_size": int(image_size),
        "coreset_ratio": coreset_ratio,
        "num_train": len(layout.train),
        "num_test": len(layout.test),
        "num_anomalous": int(labels.sum()),
    }
    ls, ll = scores[labelled], labels[labelled]
    if 0 < ll.sum() < ll.size:
        metrics["image_auroc"] = M.roc_auc(ls, ll)
        metrics["image_ap"] = M.pr_auc(ls, ll)
        metrics["f1_optimal"] = M.f1_optimal_threshold(ls, ll)._asdict()
        defects = sorted({t.defect for t in layout.test if t.label})
        normal = ~labels & labelled
        per = {}
        if normal.any():
            for d in defects:
                sel = normal | np.array([t.defect == d for t in layout.test])
                per[d] = M.roc_auc(scores[sel], labels[sel])
        metrics["per_defect_image_auroc"] = per
    if layout.has_masks:
        masks = np.zeros((int(labelled.sum()), image_size, image_size), bool)
        for j, t in enumerate(t for t in layout.test if t.defect != ""):
            if t.mask_path is not None:
                masks[j] = read_mask(t.mask_path, image_size)
        lm = maps[labelled]
        metrics["pixel_auroc"] = M.pixel_roc_auc(lm, masks)
        metrics["aupro"] = M.aupro(lm, masks, max_fpr=0.3)
    elif labels.any():
        with_mask = sum(t.mask_path is not None for t in layout.test if t.label)
        metrics["pixel_metrics"] = (f"not computed: {with_mask} of the {int(labels.sum())} "
                                    "anomalous test images have a ground_truth mask; "
                                    "pixel_auroc and aupro need one for each")

    with open(os.path.join(out_dir, "scores.csv"), "w") as f:
        f.write("path,defect,label,score\n")
        for t, s in zip(layout.test, scores):
            f.write(f"{os.path.relpath(t.path, os.fspath(root))},{t.defect},{int(t.label)},{float(s):.6f}\n")
    if overlays:
        lo, hi = (float(v) for v in np.percentile(maps, [1.0, 99.9]))
        for t, m in tqdm(list(zip(layout.test, maps)), desc="overlays", disable=not progress, leave=False):
            img = read_image(t.path)
            name = os.path.splitext(os.path.basename(t.path))[0] + ".png"
            write_image(
                os.path.join(out_dir, "overlays", t.defect, name), heatmap_overlay(img, m, alpha=alpha, vmin=lo, vmax=hi)
            )
        metrics["overlay_range"] = [lo, hi]
    with open(os.path.join(out_dir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2, sort_keys=True)
    return metrics

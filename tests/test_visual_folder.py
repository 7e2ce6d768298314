"""The folder example end to end on a tiny synthetic MVTec-layout folder."""

import json
import os

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from ivadjax import eval as ev  # noqa: E402
from ivadjax import io as iio  # noqa: E402

SIZE = 64


_BASE = np.random.default_rng(42).random((4, 4, 3)).astype(np.float32) * 0.3 + 0.35


def _texture(rng):
    # One smooth pattern, shifted a little and with noise: a product surface.
    base = _BASE + rng.normal(0, 0.03, _BASE.shape).astype(np.float32)
    img = cv2.resize(base, (SIZE, SIZE), interpolation=cv2.INTER_CUBIC)
    img += rng.normal(0, 0.02, img.shape).astype(np.float32)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def mvtec_folder(tmp_path_factory):
    """train/good (10), test/good (4), test/scratch (4) with masks in ground_truth/scratch."""
    root = tmp_path_factory.mktemp("category")
    rng = np.random.default_rng(0)
    for d in ("train/good", "test/good", "test/scratch", "ground_truth/scratch"):
        os.makedirs(root / d)
    for i in range(10):
        cv2.imwrite(str(root / f"train/good/{i:03d}.png"), _texture(rng))
    for i in range(4):
        cv2.imwrite(str(root / f"test/good/{i:03d}.png"), _texture(rng))
    for i in range(4):
        img = _texture(rng)
        mask = np.zeros((SIZE, SIZE), np.uint8)
        y, x = rng.integers(8, SIZE - 24, 2)
        mask[y : y + 14, x : x + 14] = 255
        img[mask > 0] = (250, 20, 250)
        cv2.imwrite(str(root / f"test/scratch/{i:03d}.png"), img)
        cv2.imwrite(str(root / f"ground_truth/scratch/{i:03d}_mask.png"), mask)
    return root


class PooledColour:
    """Stand-in backbone: mean colour and colour spread of 8x8 cells, and a constant (grid 8x8, C=7)."""

    def extract(self, images):
        x = np.asarray(images, np.float32) / 255.0
        b, h, w, _ = x.shape
        cells = x.reshape(b, 8, h // 8, 8, w // 8, 3)
        mean = cells.mean(axis=(2, 4))
        std = cells.std(axis=(2, 4))
        const = np.full(mean.shape[:-1] + (1,), 0.3, np.float32)
        patches = np.concatenate([mean - 0.5, std, const], axis=-1)  # [B, 8, 8, 7]
        return patches, patches.mean(axis=(1, 2))


def test_scan_layout(mvtec_folder):
    layout = iio.scan_mvtec_layout(mvtec_folder)
    assert len(layout.train) == 10 and len(layout.test) == 8
    assert sum(t.label for t in layout.test) == 4
    assert layout.has_masks
    assert all(t.mask_path.endswith("_mask.png") for t in layout.test if t.label)
    img = iio.read_image(layout.test[0].path, 32)
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    with pytest.raises(ValueError, match="not a directory"):
        iio.scan_mvtec_layout(mvtec_folder / "nope")
    with pytest.raises(ValueError, match="cannot read"):
        iio.read_image(mvtec_folder / "ground_truth")


@pytest.mark.parametrize("mode", ["two_stage", "patchcore"])
def test_evaluate_image_folder(mvtec_folder, tmp_path, mode):
    out = tmp_path / "out"
    m = ev.evaluate_image_folder(
        mvtec_folder, out, backbone=PooledColour(), k=3, top_images=4, refine=3, image_size=SIZE,
        mode=mode, coreset_ratio=0.5 if mode == "patchcore" else None, progress=False,
    )
    assert m["num_train"] == 10 and m["num_test"] == 8 and m["num_anomalous"] == 4
    # The defects are obvious to the stand-in features: every metric must be near perfect.
    assert m["image_auroc"] == 1.0
    assert m["pixel_auroc"] > 0.9
    assert m["aupro"] > 0.6
    assert m["per_defect_image_auroc"] == {"scratch": 1.0}
    assert json.loads((out / "metrics.json").read_text())["image_auroc"] == m["image_auroc"]
    overlay = cv2.imread(str(out / "overlays" / "scratch" / "000.png"))
    assert overlay.shape == (SIZE, SIZE, 3)
    assert len((out / "scores.csv").read_text().splitlines()) == 9


def test_unlabelled_test_images_are_scored_but_not_counted(mvtec_folder, tmp_path):
    import shutil

    root = tmp_path / "category"
    shutil.copytree(mvtec_folder, root)
    # An image straight in test/ (no defect folder, so no label) that looks defective:
    # counted as a normal image, it would pull the image AUROC below 1.
    odd = _texture(np.random.default_rng(7))
    odd[8:40, 8:40] = (250, 20, 250)
    cv2.imwrite(str(root / "test" / "loose.png"), odd)
    m = ev.evaluate_image_folder(root, tmp_path / "out", backbone=PooledColour(), k=3,
                                 top_images=4, image_size=SIZE, overlays=False, progress=False)
    assert m["num_test"] == 9 and m["num_anomalous"] == 4
    assert m["image_auroc"] == 1.0 and m["per_defect_image_auroc"] == {"scratch": 1.0}
    assert "loose.png" in (tmp_path / "out" / "scores.csv").read_text()
    assert "pixel_metrics" not in m and "pixel_auroc" in m


def test_missing_masks_are_reported_instead_of_silently_dropping_pixel_metrics(mvtec_folder,
                                                                              tmp_path):
    import shutil

    root = tmp_path / "category"
    shutil.copytree(mvtec_folder, root)
    masks = sorted((root / "ground_truth").rglob("*.png"))
    masks[0].unlink()
    m = ev.evaluate_image_folder(root, tmp_path / "out", backbone=PooledColour(), k=3,
                                 top_images=4, image_size=SIZE, overlays=False, progress=False)
    assert "pixel_auroc" not in m and "aupro" not in m
    assert m["pixel_metrics"].startswith(
        f"not computed: {len(masks) - 1} of the {m['num_anomalous']} anomalous test images")


def test_evaluate_image_folder_with_registry_backbone(mvtec_folder, tmp_path):
    models = pytest.importorskip("ivadjax.models")
    if not hasattr(models, "get_backbone"):
        pytest.skip("ivadjax.models.get_backbone not available")
    m = ev.evaluate_image_folder(
        mvtec_folder, tmp_path / "mnv2", backbone="mobilenet_v2", weights=None, k=3, top_images=4,
        image_size=SIZE, overlays=False, progress=False,
    )
    for name in ("image_auroc", "pixel_auroc", "aupro"):
        assert 0.0 <= m[name] <= 1.0


def test_command_line_eval_folder(mvtec_folder, tmp_path, capsys):
    from ivadjax.cli import main

    out = tmp_path / "cli"
    rc = main(["eval", "folder", str(mvtec_folder), "--out", str(out), "--weights", "none",
               "--k", "3", "--top-images", "3"])
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= metrics["image_auroc"] <= 1.0
    assert (out / "overlays").is_dir()
    assert main(["eval", "folder", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "ivadjax: error:" in capsys.readouterr().err

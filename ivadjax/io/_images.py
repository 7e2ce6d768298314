"""Image folders and the MVTec AD layout, read with OpenCV.

MVTec AD (Bergmann et al., CVPR 2019) lays out one category as::

    ROOT/train/good/*.png                      normal training images
    ROOT/test/good/*.png                       normal test images
    ROOT/test/<defect>/*.png                   anomalous test images
    ROOT/ground_truth/<defect>/<name>_mask.png pixel masks of the anomalous ones

Images come back as uint8 RGB ``[H, W, 3]`` (OpenCV reads BGR; it is converted).
"""

from __future__ import annotations

import os
from typing import List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ivadjax._checks import check_array, check_positive_int

__all__ = [
    "IMAGE_EXTENSIONS",
    "ImageFolderLayout",
    "FolderImage",
    "list_images",
    "read_image",
    "read_images",
    "read_mask",
    "scan_mvtec_layout",
    "write_image",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def _cv2():
    import cv2

    return cv2


def list_images(folder: str | os.PathLike) -> List[str]:
    """Sorted paths of the image files directly inside ``folder``.

    Raises:
        ValueError: if ``folder`` is not a directory.
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise ValueError(f"{folder!r} is not a directory")
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(IMAGE_EXTENSIONS))
    return [os.path.join(folder, n) for n in names]


def _check_size(size, name: str = "size") -> Optional[Tuple[int, int]]:
    """``None``, ``S`` or ``(H, W)`` -> ``None`` or ``(H, W)`` of positive ints."""
    if size is None:
        return None
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        s = check_positive_int(name, size)
        return (s, s)
    if not isinstance(size, (tuple, list)) or len(size) != 2:
        raise ValueError(f"{name} must be an integer S or a pair (H, W), got {size!r}")
    return check_positive_int(f"{name}[0]", size[0]), check_positive_int(f"{name}[1]", size[1])


def _resize(img: np.ndarray, size, interpolation) -> np.ndarray:
    size = _check_size(size)
    if size is None:
        return img
    h, w = size
    if img.shape[:2] == (h, w):
        return img
    return _cv2().resize(img, (int(w), int(h)), interpolation=interpolation)


def read_image(path: str | os.PathLike, size: int | Tuple[int, int] | None = None) -> np.ndarray:
    """One image as uint8 RGB ``[H, W, 3]`` (grey and alpha images are converted).

    Args:
        path: image file.
        size: optional ``S`` or ``(H, W)`` to resize to (area interpolation when
            shrinking, bilinear otherwise).

    Raises:
        ValueError: if the file cannot be read as an image.
    """
    size = _check_size(size)
    cv2 = _cv2()
    path = os.fspath(path)
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {path!r}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if size is not None:
        h, w = size
        shrink = h < img.shape[0] or w < img.shape[1]
        img = _resize(img, (h, w), cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return np.ascontiguousarray(img)


def read_images(paths: Sequence[str], size: int | Tuple[int, int]) -> np.ndarray:
    """Images resized to one size, stacked as uint8 ``[N, H, W, 3]``."""
    if isinstance(paths, (str, bytes, os.PathLike)):
        raise ValueError(f"paths must be a sequence of image paths, got the single path {paths!r}")
    size = _check_size(size)
    if size is None:
        raise ValueError("size must be given (an integer S or a pair (H, W)) to stack the images")
    if not paths:
        return np.zeros((0, *size, 3), np.uint8)
    return np.stack([read_image(p, size) for p in paths])


def read_mask(path: str | os.PathLike, size: int | Tuple[int, int] | None = None) -> np.ndarray:
    """A ground-truth mask as bool ``[H, W]`` (nonzero = anomalous), nearest-neighbour resized."""
    cv2 = _cv2()
    path = os.fspath(path)
    m = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ValueError(f"cannot read mask {path!r}")
    return _resize(m, size, cv2.INTER_NEAREST) > 0


def write_image(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Writes uint8 RGB ``[H, W, 3]`` (format from the extension); creates the folder."""
    rgb = check_array("rgb", np.asarray(rgb), rank=3, dims="[H, W, 3]")
    if rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    cv2 = _cv2()
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise ValueError(f"cannot write image {path!r}")


class FolderImage(NamedTuple):
    """One test image of an MVTec-style folder.

    Attributes:
        path: the image file.
        defect: its sub-folder of ``test/`` (``"good"`` for normal images).
        label: True for an anomaly (any folder but ``good``).
        mask_path: its ground-truth mask, or None (normal images, or no mask found).
    """

    path: str
    defect: str
    label: bool
    mask_path: Optional[str]


class ImageFolderLayout(NamedTuple):
    """Files of one MVTec-style category: ``train`` paths and ``test`` items."""

    root: str
    train: List[str]
    test: List[FolderImage]

    @property
    def has_masks(self) -> bool:
        """True if every anomalous test image has a mask."""
        bad = [t for t in self.test if t.label]
        return bool(bad) and all(t.mask_path is not None for t in bad)


def _find_mask(gt_dir: str, image_path: str) -> Optional[str]:
    stem = os.path.splitext(os.path.basename(image_path))[0]
    for cand in (stem + "_mask", stem):
        for ext in IMAGE_EXTENSIONS:
            p = os.path.join(gt_dir, cand + ext)
            if os.path.isfile(p):
                return p
    return None


def scan_mvtec_layout(
    root: str | os.PathLike, *, train_dir: str = os.path.join("train", "good"), normal_name: str = "good"
) -> ImageFolderLayout:
    """Lists the files of an MVTec AD-style folder (see the module docstring).

    ``test/`` may also hold images directly (no defect sub-folders): they are
    listed with ``defect=""`` and ``label=False`` (unlabelled, scored only).

    Args:
        root: the category folder.
        train_dir: normal images for the bank, relative to ``root``.
        normal_name: the ``test/`` sub-folder of normal images.

    Raises:
        ValueError: missing ``train_dir`` or ``test`` folders, or no training images.
    """
    root = os.fspath(root)
    train = list_images(os.path.join(root, train_dir))
    if not train:
        raise ValueError(f"no training images in {os.path.join(root, train_dir)!r}")
    test_root = os.path.join(root, "test")
    if not os.path.isdir(test_root):
        raise ValueError(f"{test_root!r} is not a directory")
    items: List[FolderImage] = [FolderImage(p, "", False, None) for p in list_images(test_root)]
    for defect in sorted(d for d in os.listdir(test_root) if os.path.isdir(os.path.join(test_root, d))):
        label = defect != normal_name
        gt_dir = os.path.join(root, "ground_truth", defect)
        for p in list_images(os.path.join(test_root, defect)):
            mask = _find_mask(gt_dir, p) if label and os.path.isdir(gt_dir) else None
            items.append(FolderImage(p, defect, label, mask))
    return ImageFolderLayout(root, train, items)

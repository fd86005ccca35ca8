"""Small helpers shared by the readers: path checks and one-line errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def require_file(path, what: str) -> Path:
    """Return ``path`` as a ``Path``, or raise ``FileNotFoundError`` naming ``what``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    return path


def read_image(path) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB (or ``(H, W)`` for grey files)."""
    path = require_file(path, "image")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: cannot decode image (corrupt or unsupported format)")
    if image.dtype != np.uint8:
        raise ValueError(f"{path}: expected an 8-bit image, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image

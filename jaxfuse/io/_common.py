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


def check_finite(M: np.ndarray, where, key: str) -> np.ndarray:
    """``M`` unchanged, or a ``ValueError`` naming ``where`` (a file) and ``key`` when any
    value is NaN or infinite."""
    if not np.isfinite(M).all():
        raise ValueError(f"{where}: {key} holds NaN or infinite values; a calibration must "
                         "be finite numbers")
    return M


def check_rotation(R: np.ndarray, where, key: str, *, tol: float = 1e-3) -> np.ndarray:
    """``R`` (``(3, 3)``) unchanged, or a ``ValueError`` when it is not a rotation:
    ``R Rᵀ = I`` within ``tol`` and ``det R = +1``."""
    check_finite(R, where, key)
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: {key} is not a rotation (R·Rᵀ must be I within {tol:g}, "
                         "det R = +1); check the file")
    return R


def check_principal_point(K: np.ndarray, width: int, height: int, where, key: str) -> None:
    """A ``ValueError`` when the camera matrix ``K`` cannot belong to an image of
    ``width`` x ``height`` pixels: focal lengths not positive, or the principal point
    outside the image (a cropped or resized image under the full image's calibration)."""
    check_finite(K, where, key)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise ValueError(f"{where}: {key} has focal lengths {fx:g}, {fy:g}; both must be > 0")
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise ValueError(f"{where}: {key} puts the principal point at ({cx:.0f}, {cy:.0f}), "
                         f"outside the {width}x{height} image: the calibration does not belong "
                         "to this image (cropped or resized?)")

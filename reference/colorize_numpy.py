"""A numpy/OpenCV implementation of ``jaxfuse.colorize`` (robust mode, rectified images).

The same steps as the JAX kernel, written independently: pinhole projection, a
z-buffer of the nearest point per pixel (``np.minimum.at``), its minimum over a square
window (``cv2.erode``), the occlusion test, and bilinear colours. Used
by ``tests/test_colorize.py`` as the reference and by ``benchmarks/sequence_speed.py``
as the speed baseline of ``jaxfuse colorize`` on a drive.
"""

from __future__ import annotations

import cv2
import numpy as np


def colorize_frame(points, image, T_cam_lidar, K, *, radius: int = 1,
                   tolerance: float = 0.05, min_depth: float = 0.1):
    """``(N, 3)`` lidar points, an ``(H, W, 3)`` uint8 RGB image, ``(4, 4)`` lidar ->
    camera and ``(3, 3)`` K -> ``mask (N,)`` (the point is seen and not hidden) and
    ``rgb (N, 3)`` float32 (0 where not seen)."""
    h, w = image.shape[:2]
    cam = np.asarray(points, np.float32) @ T_cam_lidar[:3, :3].T.astype(np.float32) \
        + T_cam_lidar[:3, 3].astype(np.float32)
    z = cam[:, 2]
    front = z > min_depth
    safe = np.where(front, z, 1.0)
    u = K[0, 0] * cam[:, 0] / safe + K[0, 2]
    v = K[1, 1] * cam[:, 1] / safe + K[1, 2]
    valid = front & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    col = np.clip(np.round(u).astype(np.int64), 0, w - 1)
    row = np.clip(np.round(v).astype(np.int64), 0, h - 1)
    zbuf = np.full(h * w, np.inf, np.float32)
    np.minimum.at(zbuf, (row * w + col)[valid], z[valid])
    window = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    nearest = cv2.erode(zbuf.reshape(h, w), window, borderType=cv2.BORDER_CONSTANT,
                        borderValue=np.inf)[row, col]
    mask = valid & (z <= np.maximum(nearest, nearest * (1.0 + tolerance)))
    return mask, np.where(mask[:, None], _bilinear(image, u, v), 0.0).astype(np.float32)


def _bilinear(image, u, v):
    """``(N, C)`` float32 bilinear samples at pixel coordinates clamped to the image."""
    h, w = image.shape[:2]
    u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    x0 = np.minimum(np.floor(u).astype(np.int64), w - 2)
    y0 = np.minimum(np.floor(v).astype(np.int64), h - 2)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    img = image.reshape(h, w, -1).astype(np.float32)
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy

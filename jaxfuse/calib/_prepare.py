"""Front end (numpy / OpenCV): the maps and point sets the objectives sample.

These run once per frame and stage, outside the differentiated path: they do not
depend on the extrinsic being refined.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["edge_distance", "lidar_edges", "smooth_disparity", "to_grey"]


def to_grey(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 grey from an RGB ``(H, W, 3)`` or grey uint8 image."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 2:
        return image
    raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {image.shape}")


def smooth_disparity(disparity: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing that ignores NaN (normalised convolution), ``sigma`` in pixels.

    Pixels where less than a fifth of the kernel's weight is valid stay NaN.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    if sigma <= 0:
        return disparity.copy()
    valid = np.isfinite(disparity)
    num = cv2.GaussianBlur(np.where(valid, disparity, 0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    out = np.full_like(disparity, np.nan)
    keep = den > 0.2
    out[keep] = num[keep] / den[keep]
    return out


def edge_distance(image: np.ndarray, *, sigma: float = 0.0, max_distance: float = 30.0,
                  blur: float = 1.0) -> np.ndarray:
    """Distance (pixels, float32 ``(H, W)``) to the nearest Canny edge of ``image``.

    ``blur`` (pixels) smooths the image before Canny (fewer texture edges); the
    distance is truncated at ``max_distance`` and then Gaussian-smoothed with
    ``sigma`` (pixels) so that it is differentiable at the edges themselves. Large
    ``sigma``/``blur`` give a wide, coarse basin; small ones a precise optimum.
    """
    grey = to_grey(image)
    if blur > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur)
    median = float(np.median(grey))
    lo, hi = max(0.0, 0.66 * median), min(255.0, 1.33 * median)
    edges = cv2.Canny(grey, lo, hi, L2gradient=True)
    dist = cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, 5)
    dist = np.minimum(dist, max_distance).astype(np.float32)
    if sigma > 0:
        dist = cv2.GaussianBlur(dist, (0, 0), sigma)
    return dist


def lidar_edges(points: np.ndarray, rings: np.ndarray, *, min_jump: float = 0.5,
                rel_jump: float = 0.1, max_gap_deg: float = 1.0) -> np.ndarray:
    """``(N,)`` bool: points on the near side of a depth discontinuity.

    Within each ring (sorted by azimuth), a point is an edge point when a neighbour
    that is at most ``max_gap_deg`` away in azimuth is farther by more than
    ``max(min_jump, rel_jump * range)`` metres. Foreground boundaries are what a
    camera sees as an edge; the background side is occluded or shadowed.
    """
    points = np.asarray(points, dtype=np.float64)
    rings = np.asarray(rings)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if rings.shape != (len(points),):
        raise ValueError(f"rings must have shape ({len(points)},), got {rings.shape}")
    r = np.linalg.norm(points[:, :3], axis=1)
    az = np.arctan2(points[:, 1], points[:, 0])
    order = np.lexsort((az, rings))
    rs, azs, rg = r[order], az[order], rings[order]
    same = (rg[1:] == rg[:-1]) & (np.abs(azs[1:] - azs[:-1]) <= np.deg2rad(max_gap_deg))
    thr = np.maximum(min_jump, rel_jump * rs)
    jump_next = same & (rs[1:] - rs[:-1] > thr[:-1])   # next is farther: i is foreground
    jump_prev = same & (rs[:-1] - rs[1:] > thr[1:])    # previous is farther: i+1 is foreground
    edge_sorted = np.zeros(len(points), dtype=bool)
    edge_sorted[:-1] |= jump_next
    edge_sorted[1:] |= jump_prev
    edge = np.zeros(len(points), dtype=bool)
    edge[order] = edge_sorted
    return edge

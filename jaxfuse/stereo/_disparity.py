"""Dense stereo with OpenCV's semi-global block matching, and disparity -> depth."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["SGBMParams", "compute_disparity", "depth_to_points", "disparity_to_depth",
           "to_grey"]


@dataclass(frozen=True)
class SGBMParams:
    """Settings of ``cv2.StereoSGBM``.

    The defaults suit KITTI-like images (1242x375, baseline about 0.54 m, depth from
    about 3 m): 128 disparities, 5x5 blocks, the smoothness penalties OpenCV's docs
    suggest for 3 channels (``P1 = 8·3·5²``... here ``8·25`` and ``32·25`` on grey
    images), uniqueness 10 %, speckle filtering over 100-pixel blobs, 3-way mode.
    """

    min_disparity: int = 0
    num_disparities: int = 128
    block_size: int = 5
    p1: int = 8 * 25
    p2: int = 32 * 25
    disp12_max_diff: int = 1
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    pre_filter_cap: int = 63
    mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise ValueError(f"SGBMParams.{field.name} must be an int, got {value!r}")
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, "
                             f"got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and >= 1, got {self.block_size}")

    def create(self) -> cv2.StereoSGBM:
        return cv2.StereoSGBM_create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=self.block_size,
            P1=self.p1,
            P2=self.p2,
            disp12MaxDiff=self.disp12_max_diff,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window_size,
            speckleRange=self.speckle_range,
            preFilterCap=self.pre_filter_cap,
            mode=self.mode,
        )


def to_grey(image: np.ndarray, name: str) -> np.ndarray:
    """``(H, W)`` uint8 grey view of a uint8 RGB or grey image; ``name`` goes in errors."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8, got {image.dtype}")
    if image.ndim in (2, 3) and 0 in image.shape[:2]:  # (OpenCV's assertion, before)
        raise ValueError(f"{name} is empty, shape {image.shape}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 2:
        return image
    raise ValueError(f"{name} must be (H, W) or (H, W, 3), got {image.shape}")


def compute_disparity(left: np.ndarray, right: np.ndarray,
                      params: SGBMParams = SGBMParams()) -> np.ndarray:
    """Disparity (pixels, float32, ``(H, W)``) of a rectified pair; NaN where invalid.

    Images are uint8 RGB ``(H, W, 3)`` or grey ``(H, W)``. Invalid: where SGBM found no
    match, and where it stopped at the top of its search range
    (``min_disparity + num_disparities - 1``): there the scene may be nearer than the
    search reaches, so the value is a bound, not a measurement (on KITTI frame 000000,
    2,871 pixels sit at 127 px, i.e. 3.03 m, whose lidar depths run from 2.7 to 13 m).
    """
    gl, gr = to_grey(left, "left image"), to_grey(right, "right image")
    if gl.shape != gr.shape:
        raise ValueError(f"left and right images differ in shape: {gl.shape} vs {gr.shape}")
    reach = abs(params.min_disparity) + params.num_disparities
    if reach >= gl.shape[1]:
        raise ValueError(f"|min_disparity| + num_disparities = {reach} px leaves no column to "
                         f"match in a {gl.shape[1]} px wide image; search fewer disparities")
    raw = params.create().compute(gl, gr).astype(np.float32) / 16.0
    top = params.min_disparity + params.num_disparities - 1
    raw[(raw <= params.min_disparity - 1 + 1e-3) | (raw >= top) | (raw <= 0)] = np.nan
    return raw


def disparity_to_depth(disparity: np.ndarray, *, focal: float, baseline: float,
                       max_depth: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``f·B/d`` (metres) and its validity mask; invalid pixels are NaN."""
    if not (np.isfinite(focal) and np.isfinite(baseline) and focal > 0 and baseline > 0):
        raise ValueError(f"focal and baseline must be finite and positive, got {focal}, "
                         f"{baseline}")
    if not max_depth > 0:
        raise ValueError(f"max_depth must be > 0 metres, got {max_depth}")
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(disparity) & (disparity > 0)
    depth = np.full(disparity.shape, np.nan, dtype=np.float32)
    depth[valid] = focal * baseline / disparity[valid]
    valid &= depth <= max_depth
    depth[~valid] = np.nan
    return depth, valid


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Organized camera point cloud ``(H, W, 3)`` (NaN where invalid) and its mask."""
    depth = np.asarray(depth, dtype=np.float32)
    K = np.asarray(K, dtype=np.float64)
    if depth.ndim != 2 or K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"depth must be (H, W) and K a (3, 3) camera matrix with fx, fy > 0, "
                         f"got {depth.shape} and {K.shape}")
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    valid = np.isfinite(depth) & (depth > 0)
    points = np.stack([x, y, depth], axis=-1).astype(np.float32)
    points[~valid] = np.nan
    return points, valid

"""nuScenes lidar sweeps: ``samples/LIDAR_TOP/*.pcd.bin``, float32 x y z intensity ring.

The layout is the nuScenes devkit's (``LidarPointCloud.from_file``: "x, y, z, intensity,
ring index", five float32 a point); the ring index is the laser of the HDL-32E.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._common import require_file

__all__ = ["is_nuscenes_bin", "read_nuscenes_bin"]

SUFFIX = ".pcd.bin"


def is_nuscenes_bin(path) -> bool:
    """Whether ``path`` is named as a nuScenes lidar file (``*.pcd.bin``)."""
    return Path(path).name.lower().endswith(SUFFIX)


def read_nuscenes_bin(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points (N, 3) float32, ring (N,) int32, intensity (N,) float32)`` of a nuScenes
    ``.pcd.bin``."""
    path = require_file(path, "nuScenes lidar file")
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path}: empty lidar file")
    if size % 20:
        raise ValueError(f"{path}: size {size} bytes is not a multiple of 20 (5 float32 a "
                         "point: x y z intensity ring); the file is truncated or not a "
                         "nuScenes .pcd.bin")
    rows = np.fromfile(path, dtype="<f4").reshape(-1, 5)
    if not np.isfinite(rows).all():
        raise ValueError(f"{path}: contains NaN or infinite values")
    ring = rows[:, 4]
    bad = (ring != np.round(ring)) | (ring < 0) | (ring > 1023)
    if bad.any():
        raise ValueError(f"{path}: its fifth column holds {ring[bad][0]:g}, not a ring "
                         "index: not a nuScenes .pcd.bin")
    return (np.ascontiguousarray(rows[:, :3]), ring.astype(np.int32),
            np.ascontiguousarray(rows[:, 3]))

"""nuScenes lidar sweeps: ``samples/LIDAR_TOP/*.pcd.bin``, float32 x y z intensity ring.

The layout is the nuScenes devkit's (``LidarPointCloud.from_file``: "x, y, z, intensity,
ring index", five float32 a point); the ring index is the laser of the HDL-32E.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._common import read_float32_rows

__all__ = ["is_nuscenes_bin", "read_nuscenes_bin"]

SUFFIX = ".pcd.bin"


def is_nuscenes_bin(path) -> bool:
    """Whether ``path`` is named as a nuScenes lidar file (``*.pcd.bin``)."""
    return Path(path).name.lower().endswith(SUFFIX)


def read_nuscenes_bin(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points (N, 3) float32, ring (N,) int32, intensity (N,) float32)`` of a nuScenes
    ``.pcd.bin``."""
    rows = read_float32_rows(path, 5, "nuScenes lidar file",
                             "5 float32 a point: x y z intensity ring", "nuScenes .pcd.bin")
    ring = rows[:, 4]
    bad = (ring != np.round(ring)) | (ring < 0) | (ring > 1023)
    if bad.any():
        raise ValueError(f"{path}: its fifth column holds {ring[bad][0]:g}, not a ring "
                         "index: not a nuScenes .pcd.bin")
    return (np.ascontiguousarray(rows[:, :3]), ring.astype(np.int32),
            np.ascontiguousarray(rows[:, 3]))

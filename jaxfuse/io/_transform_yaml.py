"""Rigid transforms from YAML files, e.g. ``--lidar-to-camera T.yaml``.

The file holds one 4x4 (or 3x4, the last row ``0 0 0 1`` implied) matrix that maps
points from the source frame into the target frame, in metres. Any of these works::

    T_cam_lidar:                 # nested rows
      - [0.0, -1.0,  0.0,  0.10]
      - [0.0,  0.0, -1.0, -0.05]
      - [1.0,  0.0,  0.0, -0.20]
      - [0.0,  0.0,  0.0,  1.0]

    T_cam_lidar: !!opencv-matrix   # OpenCV FileStorage (cv2.FileStorage.write)
       rows: 4
       cols: 4
       dt: d
       data: [0., -1., 0., 0.1, ...]

    T_cam_lidar: {rows: 3, cols: 4, data: [...]}   # ROS-style, 12 numbers

The entry is looked up under ``key`` (default ``T_cam_lidar``); a file with a single
entry may name it anything.
"""

from __future__ import annotations

import numpy as np

from ._common import check_rigid
from ._yaml import as_matrix, read_yaml

__all__ = ["read_transform_yaml"]

_ORTHONORMAL_TOL = 1e-4


def _matrix_shape(value) -> tuple[int, int]:
    """3x4 or 4x4, guessed from the number of rows or values."""
    if isinstance(value, dict):
        return (4, 4) if value.get("rows") == 4.0 else (3, 4)
    if isinstance(value, list) and value and isinstance(value[0], list):
        return (4, 4) if len(value) == 4 else (3, 4)
    return (4, 4) if isinstance(value, list) and len(value) == 16 else (3, 4)


def read_transform_yaml(path, *, key: str = "T_cam_lidar") -> np.ndarray:
    """``(4, 4)`` float64 rigid transform read from a YAML file (format above).

    Raises ``FileNotFoundError``, or ``ValueError`` when the entry is missing, has the
    wrong size, or is not a rigid motion (rotation part orthonormal with determinant
    +1 within 1e-4, last row ``0 0 0 1``).
    """
    entries = read_yaml(path, "transform file")
    if key in entries:
        value = entries[key]
    elif len(entries) == 1:
        (value,) = entries.values()
    else:
        raise ValueError(f"{path}: no '{key}' entry (found {', '.join(entries) or 'none'}); "
                         f"name the 4x4 matrix '{key}'")
    shape = _matrix_shape(value)
    matrix = as_matrix(value, shape, name=key, where=path)
    T = np.eye(4)
    T[: shape[0]] = matrix
    return check_rigid(T, path, key, tol=_ORTHONORMAL_TOL)

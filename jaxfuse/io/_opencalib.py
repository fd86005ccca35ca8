"""OpenCalib (PJLab-ADG SensorsCalibration) calibration JSON and sample folders.

An intrinsic file holds ``{"<name>-intrinsic": {"param": {"cam_K": {"data": 3x3},
"cam_dist": {"data": [[k1, k2, p1, p2, k3]]}, "img_dist_w": W, "img_dist_h": H}}}``;
an extrinsic file ``{"<lidar>-to-<camera>-extrinsic": {"param": {"sensor_calib":
{"data": 4x4}}}}``, the matrix mapping lidar coordinates into the camera frame.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ._common import (check_camera_matrix, check_finite, check_principal_point, check_rigid,
                      data_files, read_image, require_file)
from ._pcd import per_point, read_pcd

__all__ = ["OpenCalibFrame", "load_opencalib", "read_opencalib_extrinsic",
           "read_opencalib_intrinsic", "write_opencalib_extrinsic"]

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _load_param(path, what: str) -> tuple[dict, dict]:
    """Return (whole document, its ``param`` dict) of an OpenCalib JSON file."""
    path = require_file(path, f"OpenCalib {what} file")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict) or len(doc) != 1:
        raise ValueError(f"{path}: expected one top-level key '<sensor>-{what}'")
    (entry,) = doc.values()
    if not isinstance(entry, dict) or not isinstance(entry.get("param"), dict):
        raise ValueError(f"{path}: missing required key 'param'")
    return doc, entry["param"]


def _matrix(path, param: dict, key: str, shape: tuple[int, ...]) -> np.ndarray:
    block = param.get(key)
    if not isinstance(block, dict) or "data" not in block:
        raise ValueError(f"{path}: missing required key 'param.{key}.data'")
    try:
        M = np.array(block["data"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: 'param.{key}.data' is not a numeric matrix") from None
    if M.size != int(np.prod(shape)):
        raise ValueError(f"{path}: 'param.{key}.data' has shape {M.shape}, expected {shape}")
    return check_finite(M.reshape(shape), path, f"'param.{key}.data'")


def read_opencalib_intrinsic(path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Read an OpenCalib camera intrinsic file.

    Returns ``(K (3, 3), dist (5,) = k1, k2, p1, p2, k3 (OpenCV order), (width, height))``.
    A 4-coefficient distortion is padded with ``k3 = 0``.
    """
    _, param = _load_param(path, "intrinsic")
    K = _matrix(path, param, "cam_K", (3, 3))
    block = param.get("cam_dist")
    if not isinstance(block, dict) or "data" not in block:
        raise ValueError(f"{path}: missing required key 'param.cam_dist.data'")
    try:
        dist = np.asarray(block["data"], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"{path}: 'param.cam_dist.data' is not a list of numbers") from None
    if dist.size not in (4, 5):
        raise ValueError(f"{path}: 'param.cam_dist.data' has {dist.size} values, expected 5 "
                         "(k1, k2, p1, p2, k3) or 4")
    check_finite(dist, path, "'param.cam_dist.data'")
    dist = np.pad(dist, (0, 5 - dist.size))
    size = []
    for key in ("img_dist_w", "img_dist_h"):
        if key not in param:
            raise ValueError(f"{path}: missing required key 'param.{key}'")
        try:
            size.append(int(param[key]))
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{path}: 'param.{key}' is not an integer") from None
    if K[2, 2] > 0:  # (a K scaled as a whole is the same camera)
        K = K / K[2, 2]
    return check_camera_matrix(K, path, "cam_K", hint="; transposed?"), dist, tuple(size)


def read_opencalib_extrinsic(path) -> np.ndarray:
    """Read an OpenCalib lidar-to-camera extrinsic file: ``(4, 4)`` ``T_cam_lidar``.

    Checks that the rotation block is orthonormal (1e-3) and the last row ``0 0 0 1``.
    """
    _, param = _load_param(path, "extrinsic")
    return check_rigid(_matrix(path, param, "sensor_calib", (4, 4)), path,
                       "'param.sensor_calib.data'")


def write_opencalib_extrinsic(path, T, template_path) -> None:
    """Write ``T`` (``(4, 4)`` lidar -> camera) as an OpenCalib extrinsic file, atomically.

    Every other entry (sensor names, time lag, ...) is copied from ``template_path``,
    an existing extrinsic file, so the result is a drop-in replacement for it.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T must be a finite (4, 4) matrix, got shape {T.shape}")
    doc, param = _load_param(template_path, "extrinsic")
    if not isinstance(param.get("sensor_calib"), dict):
        raise ValueError(f"{template_path}: missing required key 'param.sensor_calib'")
    param["sensor_calib"]["data"] = [[float(v) for v in row] for row in T]
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=4) + "\n")


@dataclass(frozen=True)
class OpenCalibFrame:
    """One OpenCalib sample: lidar scan, camera image and their calibration.

    ``points`` ``(N, 3)`` float32 in the lidar frame; ``intensity``/``ring`` ``(N,)`` or
    None; ``image`` ``(H, W, 3)`` uint8 RGB; ``K`` ``(3, 3)``; ``dist`` ``(5,)`` OpenCV
    order; ``image_size`` ``(width, height)``; ``T_cam_lidar`` ``(4, 4)``; ``time``
    ``(N,)`` float64 seconds of each point's return (a ``timestamp`` or ``time``
    field), or None.
    """

    points: np.ndarray
    intensity: np.ndarray | None
    ring: np.ndarray | None
    image: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    T_cam_lidar: np.ndarray
    pcd_path: Path
    image_path: Path
    intrinsic_path: Path
    extrinsic_path: Path
    time: np.ndarray | None = None


def _one(folder: Path, pattern: str, what: str, suffixes=None) -> Path:
    found = [p for p in data_files(folder, pattern)
             if suffixes is None or p.suffix.lower() in suffixes]
    if len(found) != 1:
        names = ", ".join(p.name for p in found) or "none"
        raise ValueError(f"{folder}: expected exactly one {what}, found {len(found)} ({names})")
    return found[0]


def load_opencalib(folder) -> OpenCalibFrame:
    """Load an OpenCalib-style folder: one ``.pcd``, one image, one ``*-intrinsic.json``
    and one ``*-extrinsic.json`` (as in OpenCalib's ``auto_calib`` sample)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"OpenCalib folder not found: {folder}")
    pcd_path = _one(folder, "*.pcd", "point cloud (*.pcd)")
    image_path = _one(folder, "*", "image (png/jpg/bmp/tif)", _IMAGE_SUFFIXES)
    intrinsic_path = _one(folder, "*-intrinsic.json", "intrinsic file (*-intrinsic.json)")
    extrinsic_path = _one(folder, "*-extrinsic.json", "extrinsic file (*-extrinsic.json)")
    K, dist, size = read_opencalib_intrinsic(intrinsic_path)
    T = read_opencalib_extrinsic(extrinsic_path)
    image = read_image(image_path)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    h, w = image.shape[:2]
    check_principal_point(K, w, h, f"{intrinsic_path} for {image_path.name}", "cam_K")
    if (w, h) != size:
        # OpenCalib's own tools use K and the distortion only; its manual_calib sample
        # states 1920x1080 for a 1920x1200 image
        warnings.warn(f"{intrinsic_path.name} states img_dist_w/h {size[0]}x{size[1]} but "
                      f"{image_path.name} is {w}x{h}; using K and the distortion as given "
                      "(the principal point lies inside the image)", stacklevel=2)
        size = (w, h)
    cloud = read_pcd(pcd_path)
    name = next((k for k in ("timestamp", "time") if k in cloud.fields), None)
    time = per_point(pcd_path, cloud.fields, name)
    return OpenCalibFrame(cloud.points, cloud.intensity, cloud.ring, image, K, dist, size, T,
                          pcd_path, image_path, intrinsic_path, extrinsic_path,
                          time=None if time is None else time.astype(np.float64))

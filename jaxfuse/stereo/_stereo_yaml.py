"""Stereo calibration files: OpenCV ``FileStorage`` YAML and ROS ``camera_info`` YAML.

**OpenCV** (:func:`save_stereo_calibration`, one file for the rig), the names of
OpenCV's ``stereo_calib`` sample, readable with ``cv2.FileStorage(path, READ)``:
``image_width``, ``image_height``; ``M1``, ``D1``, ``M2``, ``D2`` (left/right
intrinsics ``3x3`` and distortion ``1x5``); ``R`` ``3x3``, ``T`` ``3x1`` (right camera
from left: ``x_right = R x_left + T``); ``R1``, ``R2`` ``3x3``, ``P1``, ``P2`` ``3x4``,
``Q`` ``4x4`` (``cv2.stereoRectify``); ``rms_left``, ``rms_right``, ``rms_stereo``
(pixels); ``ray_sigma`` ``1x2`` (pixels) and ``ray_sigma_at`` ``2x2`` when known (see
:class:`~jaxfuse.stereo.StereoCalibration`), and, for reading by eye, ``baseline`` and
``focal``.

**ROS** (:func:`save_ros_camera_info`, one file per camera, the format of
``camera_calibration_parsers`` and ``camera_info_manager``): ``image_width``,
``image_height``, ``camera_name``, ``camera_matrix``, ``distortion_model``
(``plumb_bob``), ``distortion_coefficients``, ``rectification_matrix``,
``projection_matrix``. The rig's ``R``, ``T`` follow from the two files:
``R = R2ᵀ R1`` and ``T = R2ᵀ (P2[0,3]/fx, P2[1,3]/fy, 0)``. ROS files carry no RMS.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from jaxfuse._atomic import atomic_path, write_text
from jaxfuse.io._common import check_camera_matrix, check_rotation
from jaxfuse.io._yaml import as_matrix, read_yaml

from ._calibrate import StereoCalibration

__all__ = ["load_ros_camera_info", "load_stereo_calibration", "save_ros_camera_info",
           "save_stereo_calibration"]

_HEADER = ("jaxfuse stereo calibration (OpenCV stereo_calib names). Right camera from "
           "left: x_right = R x_left + T. Rectified depth = P1[0,0] * baseline / disparity.")


def _require_yaml_suffix(path) -> None:
    if str(path).lower().rsplit(".", 1)[-1] not in ("yaml", "yml"):
        raise ValueError(f"{path}: calibration files are YAML; name it *.yaml or *.yml")


def save_stereo_calibration(path, calibration: StereoCalibration) -> None:
    """Write ``calibration`` as an OpenCV ``FileStorage`` YAML file (atomically)."""
    _require_yaml_suffix(path)
    c = calibration
    with atomic_path(path) as tmp:
        storage = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        try:
            storage.writeComment(_HEADER)
            storage.write("image_width", c.image_size[0])
            storage.write("image_height", c.image_size[1])
            for name, value in (("M1", c.K_left), ("D1", c.dist_left.reshape(1, 5)),
                                ("M2", c.K_right), ("D2", c.dist_right.reshape(1, 5)),
                                ("R", c.R_right_left), ("T", c.t_right_left.reshape(3, 1)),
                                ("R1", c.rect_left), ("R2", c.rect_right),
                                ("P1", c.P_left), ("P2", c.P_right), ("Q", c.Q)):
                storage.write(name, np.ascontiguousarray(value, dtype=np.float64))
            for name in ("rms_left", "rms_right", "rms_stereo"):
                if math.isfinite(getattr(c, name)):
                    storage.write(name, float(getattr(c, name)))
            if c.ray_sigma is not None and c.ray_sigma_at is not None:
                storage.write("ray_sigma", c.ray_sigma.reshape(1, 2))
                storage.write("ray_sigma_at", c.ray_sigma_at)
            storage.write("baseline", c.baseline)
            storage.write("focal", c.focal)
        finally:
            storage.release()


def _entry(entries: dict, key: str, path):
    if key not in entries:
        raise ValueError(f"{path}: missing '{key}'; expected an OpenCV stereo calibration "
                         f"(M1 D1 M2 D2 R T R1 R2 P1 P2) as written by "
                         f"jaxfuse calibrate-stereo")
    return entries[key]


def _size(entries: dict, path) -> tuple[int, int]:
    size = []
    for key in ("image_width", "image_height"):
        value = _entry(entries, key, path)
        if not isinstance(value, float) or value <= 0 or value != int(value):
            raise ValueError(f"{path}: {key} must be a positive integer, got {value!r}")
        size.append(int(value))
    return size[0], size[1]


def _distortion(value, name: str, path) -> np.ndarray:
    data = value.get("data") if isinstance(value, dict) else value
    if isinstance(data, list) and len(data) != 5:
        raise ValueError(f"{path}: {name} has {len(data)} coefficients; only OpenCV's "
                         f"5-coefficient model (k1 k2 p1 p2 k3, ROS plumb_bob) is supported")
    rows = value.get("rows", 1) if isinstance(value, dict) else 1
    if rows not in (1, 5):  # a row or a column of the 5 coefficients
        raise ValueError(f"{path}: {name} has rows {rows!r}; the 5 coefficients are 1 row "
                         "(1x5) or 1 column (5x1)")
    rows = int(rows)
    return as_matrix(value, (rows, 5 // rows), name=name, where=path).reshape(5)


def _checked(M: np.ndarray, key: str, path, *, rotation: bool) -> np.ndarray:
    """``M`` unchanged: a rotation (``rotation``), else a camera or projection matrix
    (rows ``fx 0 cx``, ``0 fy cy``, ``0 0 1`` with ``fx, fy > 0``); a one-line error naming
    ``path`` and ``key`` otherwise."""
    return check_rotation(M, path, key) if rotation else check_camera_matrix(M, path, key)


def load_stereo_calibration(path) -> StereoCalibration:
    """Read a file written by :func:`save_stereo_calibration` (or OpenCV's sample).

    Raises ``FileNotFoundError``, or a one-line ``ValueError`` naming the missing or
    malformed entry (a ROS ``camera_info`` file is pointed to
    :func:`load_ros_camera_info`).
    """
    entries = read_yaml(path, "stereo calibration")
    if "camera_matrix" in entries and "projection_matrix" in entries:
        raise ValueError(f"{path}: this is a ROS camera_info file of one camera; load both "
                         f"with jaxfuse.stereo.load_ros_camera_info(left, right)")

    def matrix(key, shape):
        M = as_matrix(_entry(entries, key, path), shape, name=key, where=path)
        return M if key == "T" else _checked(M, key, path, rotation=key[0] == "R")

    def rms(key):
        value = entries.get(key, float("nan"))
        if not isinstance(value, float):
            raise ValueError(f"{path}: {key} must be a number, got {value!r}")
        return value

    return StereoCalibration(
        image_size=_size(entries, path),
        K_left=matrix("M1", (3, 3)), dist_left=_distortion(_entry(entries, "D1", path),
                                                           "D1", path),
        K_right=matrix("M2", (3, 3)), dist_right=_distortion(_entry(entries, "D2", path),
                                                             "D2", path),
        R_right_left=matrix("R", (3, 3)), t_right_left=matrix("T", (3, 1)).reshape(3),
        rect_left=matrix("R1", (3, 3)), rect_right=matrix("R2", (3, 3)),
        P_left=matrix("P1", (3, 4)), P_right=matrix("P2", (3, 4)),
        rms_left=rms("rms_left"), rms_right=rms("rms_right"), rms_stereo=rms("rms_stereo"),
        **_ray_sigma_entries(entries, path))


def _ray_sigma_entries(entries: dict, path) -> dict:
    """``ray_sigma``/``ray_sigma_at`` keyword arguments from the file's optional entries;
    NaN or infinite where ``calibrate_stereo`` could not determine a view, as written."""
    if "ray_sigma" not in entries and "ray_sigma_at" not in entries:
        return {}
    sigma = as_matrix(_entry(entries, "ray_sigma", path), (1, 2), name="ray_sigma",
                      where=path, finite=False)
    at = as_matrix(_entry(entries, "ray_sigma_at", path), (2, 2), name="ray_sigma_at",
                   where=path, finite=False)
    if (sigma < 0).any():
        raise ValueError(f"{path}: ray_sigma must be non-negative pixels, got {sigma.tolist()}")
    return {"ray_sigma": sigma.reshape(2), "ray_sigma_at": at}


def _ros_matrix(name: str, matrix: np.ndarray) -> str:
    rows, cols = matrix.shape
    data = ", ".join(repr(float(v)) for v in matrix.ravel())
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"


def _ros_text(name: str, size, K, dist, rect, P) -> str:
    return (f"image_width: {size[0]}\nimage_height: {size[1]}\ncamera_name: {name}\n"
            + _ros_matrix("camera_matrix", K)
            + "distortion_model: plumb_bob\n"
            + _ros_matrix("distortion_coefficients", dist.reshape(1, 5))
            + _ros_matrix("rectification_matrix", rect)
            + _ros_matrix("projection_matrix", P))


def save_ros_camera_info(calibration: StereoCalibration, left_path, right_path, *,
                         left_name: str = "left", right_name: str = "right") -> None:
    """Write one ROS ``camera_info`` YAML file per camera (atomically)."""
    c = calibration
    for path, name in ((left_path, left_name), (right_path, right_name)):
        _require_yaml_suffix(path)
        if not name or any(ch in name for ch in ":#\n'\""):
            raise ValueError(f"camera name {name!r} must be non-empty without : # or quotes")
    write_text(left_path, _ros_text(left_name, c.image_size, c.K_left, c.dist_left,
                                    c.rect_left, c.P_left))
    write_text(right_path, _ros_text(right_name, c.image_size, c.K_right, c.dist_right,
                                     c.rect_right, c.P_right))


def _read_ros(path) -> dict:
    entries = read_yaml(path, "ROS camera_info file")
    model = entries.get("distortion_model", "plumb_bob")
    if model != "plumb_bob":
        raise ValueError(f"{path}: distortion_model {model!r} is not supported; only "
                         f"plumb_bob (OpenCV's 5 coefficients)")

    def matrix(key, shape):
        if key not in entries:
            raise ValueError(f"{path}: missing '{key}'; expected a ROS camera_info YAML file")
        M = as_matrix(entries[key], shape, name=key, where=path)
        return _checked(M, key, path, rotation=key == "rectification_matrix")

    return {"size": _size(entries, path), "K": matrix("camera_matrix", (3, 3)),
            "dist": _distortion(entries.get("distortion_coefficients", [0.0] * 5),
                                "distortion_coefficients", path),
            "rect": matrix("rectification_matrix", (3, 3)),
            "P": matrix("projection_matrix", (3, 4))}


def load_ros_camera_info(left_path, right_path) -> StereoCalibration:
    """Rebuild the rig from the left and right ROS ``camera_info`` files (RMS unknown)."""
    left, right = _read_ros(left_path), _read_ros(right_path)
    if left["size"] != right["size"]:
        raise ValueError(f"{left_path} and {right_path} differ in image size: "
                         f"{left['size']} vs {right['size']}")
    P2 = right["P"]
    if P2[0, 3] == 0 and P2[1, 3] == 0:
        raise ValueError(f"{right_path}: projection_matrix has no baseline (P[0,3] = 0); "
                         f"give the right camera's file second")
    t_rect = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1], 0.0])
    return StereoCalibration(
        image_size=left["size"], K_left=left["K"], dist_left=left["dist"],
        K_right=right["K"], dist_right=right["dist"],
        R_right_left=right["rect"].T @ left["rect"], t_right_left=right["rect"].T @ t_rect,
        rect_left=left["rect"], rect_right=right["rect"], P_left=left["P"], P_right=P2)

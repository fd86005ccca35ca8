"""Rectification from a known rig: your own calibration (intrinsics, distortion, the
right camera's pose) -> the :class:`StereoCalibration` that :func:`rectify_pair` and
:func:`rectification_maps` use, and SGBM depth of a raw pair in the rectified frame."""

from __future__ import annotations

import cv2
import numpy as np

from ._calibrate import StereoCalibration, rectify_pair
from ._disparity import SGBMParams, compute_disparity, disparity_to_depth

__all__ = ["rectified_depth", "stereo_rectify"]


def stereo_rectify(K_left, dist_left, K_right, dist_right, R_right_left, t_right_left,
                   image_size, *, alpha: float = 0.0) -> StereoCalibration:
    """Rectify a calibrated rig with ``cv2.stereoRectify`` (zero disparity at infinity).

    K_left, K_right: ``(3, 3)`` pixels. dist_left, dist_right: OpenCV distortion
    ``(5,)`` (or None for none). R_right_left ``(3, 3)``, t_right_left ``(3,)`` metres:
    ``x_right = R_right_left @ x_left + t_right_left`` (OpenCV's ``R``, ``T``; the right
    camera sits at ``-R^T t``, to the right: ``t[0] < 0``). image_size: ``(width,
    height)``. alpha: 0 zooms so every rectified pixel is valid, 1 keeps every source
    pixel.
    """
    width, height = (int(v) for v in image_size)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be within [0, 1], got {alpha}")
    mats = {}
    for name, value, shape in (("K_left", K_left, (3, 3)), ("K_right", K_right, (3, 3)),
                               ("R_right_left", R_right_left, (3, 3)),
                               ("t_right_left", t_right_left, (3,))):
        a = np.asarray(value, dtype=np.float64)
        if a.shape != shape or not np.isfinite(a).all():
            raise ValueError(f"{name} must be a finite {shape} array, got shape {a.shape}")
        mats[name] = a
    dists = [np.zeros(5) if d is None else np.asarray(d, dtype=np.float64).reshape(-1)
             for d in (dist_left, dist_right)]
    if any(d.shape != (5,) for d in dists):
        raise ValueError("distortion must have 5 coefficients (k1, k2, p1, p2, k3)")
    R = mats["R_right_left"]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError("R_right_left is not a rotation matrix (R R^T != I or det < 0)")
    R1, R2, P1, P2, *_ = cv2.stereoRectify(mats["K_left"], dists[0], mats["K_right"], dists[1],
                                           (width, height), R, mats["t_right_left"].reshape(3, 1),
                                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    return StereoCalibration(image_size=(width, height), K_left=mats["K_left"],
                             dist_left=dists[0], K_right=mats["K_right"], dist_right=dists[1],
                             R_right_left=R, t_right_left=mats["t_right_left"],
                             rect_left=R1, rect_right=R2, P_left=P1, P_right=P2)


def rectified_depth(left: np.ndarray, right: np.ndarray, calibration: StereoCalibration, *,
                    params: SGBMParams = SGBMParams(), maps=None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Rectify a raw pair and compute SGBM depth ``(H, W)`` (metres, NaN invalid) in the
    rectified left camera (``calibration.rectified_camera()``; lidar points map into it
    with ``calibration.T_rect_left @ T_cam_lidar``). Returns ``(depth, valid)``."""
    left_r, right_r = rectify_pair(left, right, calibration, maps=maps)
    return disparity_to_depth(compute_disparity(left_r, right_r, params),
                              focal=calibration.focal, baseline=calibration.baseline)

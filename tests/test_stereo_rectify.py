"""Rectification from a known rig: synthetic geometry, then a real KITTI pair whose
right image is rotated by a known 1 degree and rectified back."""

import cv2
import numpy as np
import pytest

from jaxfuse.geometry import so3_exp
from jaxfuse.stereo import rectified_depth, rectify_points, stereo_rectify

K = np.array([[700.0, 0, 320], [0, 705.0, 240], [0, 0, 1]])


def _rotation(axis_angle):
    return np.asarray(so3_exp(np.asarray(axis_angle, np.float32)), np.float64)


def test_rectified_points_share_rows_and_give_depth():
    R = _rotation([0.01, -0.02, 0.015])
    t = R @ np.array([-0.12, 0.003, 0.002])
    dist = np.array([-0.1, 0.02, 0.001, -0.001, 0.0])
    calib = stereo_rectify(K, dist, K, dist, R, t, (640, 480))
    rng = np.random.default_rng(0)
    X = np.stack([rng.uniform(-1, 1, 50), rng.uniform(-0.7, 0.7, 50), rng.uniform(2, 10, 50)], 1)
    left, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)
    right, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)
    ul = rectify_points(left.reshape(-1, 2), calib, side="left")
    ur = rectify_points(right.reshape(-1, 2), calib, side="right")
    np.testing.assert_allclose(ul[:, 1], ur[:, 1], atol=0.05)
    z_rect = (X @ calib.rect_left.T)[:, 2]
    depth = calib.focal * calib.baseline / (ul[:, 0] - ur[:, 0])
    np.testing.assert_allclose(depth, z_rect, rtol=2e-3)
    np.testing.assert_allclose(calib.baseline, np.linalg.norm(t), rtol=1e-6)


def test_bad_rig():
    with pytest.raises(ValueError, match="rotation"):
        stereo_rectify(K, None, K, None, 2 * np.eye(3), [-0.1, 0, 0], (640, 480))
    with pytest.raises(ValueError, match=r"K_left must be a finite \(3, 3\)"):
        stereo_rectify(np.eye(4), None, K, None, np.eye(3), [-0.1, 0, 0], (640, 480))
    with pytest.raises(ValueError, match="5 coefficients"):
        stereo_rectify(K, np.zeros(4), K, None, np.eye(3), [-0.1, 0, 0], (640, 480))
    with pytest.raises(ValueError, match="alpha"):
        stereo_rectify(K, None, K, None, np.eye(3), [-0.1, 0, 0], (640, 480), alpha=2)


def test_kitti_pair_with_rotated_right_camera(kitti_root):
    from jaxfuse.io import load_kitti_frame
    from jaxfuse.stereo import compute_disparity, disparity_to_depth

    frame = load_kitti_frame(kitti_root, 0, need_right=True)
    Kk, B = frame.calib.K, frame.calib.baseline
    h, w = frame.left.shape[:2]
    Rr = _rotation(np.deg2rad([0.3, 1.0, -0.5]))  # the right camera turned by ~1.2 degrees
    raw_right = cv2.warpPerspective(frame.right, Kk @ Rr @ np.linalg.inv(Kk), (w, h))
    calib = stereo_rectify(Kk, None, Kk, None, Rr, Rr @ np.array([-B, 0.0, 0.0]), (w, h))

    T = calib.T_rect_left @ frame.calib.T_cam_velo()
    cloud = frame.velodyne[:, :3] @ T[:3, :3].T + T[:3, 3]
    z = cloud[:, 2]
    keep = (z > 1) & (z < 40)
    uvw = cloud[keep] @ calib.K_rect.T
    u, v = np.rint(uvw[:, :2].T / uvw[:, 2]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)

    def median_error(depth):
        d = depth[v[inside], u[inside]]
        ok = np.isfinite(d)
        return np.median(np.abs(d[ok] - z[keep][inside][ok])), ok.mean()

    depth, _ = rectified_depth(frame.left, raw_right, calib)
    err, coverage = median_error(depth)
    unrectified, _ = disparity_to_depth(compute_disparity(frame.left, raw_right),
                                        focal=Kk[0, 0], baseline=B)
    err_raw, _ = median_error(unrectified)
    assert err < 0.35 and coverage > 0.6
    assert err_raw > 2 * err

"""SGBM front end: a known shift, depth conversion, bad input, the real KITTI pair."""

import numpy as np
import pytest

from jaxfuse import stereo


def _textured_pair(shift=8, h=120, w=200, seed=0):
    rng = np.random.default_rng(seed)
    left = (rng.uniform(0, 255, size=(h, w + shift))).astype(np.uint8)
    left = np.repeat(np.repeat(left, 1, 0), 1, 1)
    right = left[:, shift:]
    return left[:, :w].copy(), right[:, :w].copy()


def test_constant_shift_gives_constant_disparity():
    left, right = _textured_pair(shift=8)
    disp = stereo.compute_disparity(left, right, stereo.SGBMParams(num_disparities=32))
    core = disp[20:-20, 50:-20]
    assert np.nanmedian(core) == pytest.approx(8.0, abs=0.1)
    assert np.isfinite(core).mean() > 0.9


def test_disparity_at_the_top_of_the_search_is_invalid():
    """SGBM stops at min_disparity + num_disparities - 1 for anything nearer than its
    search reaches: that value is a bound, not a measurement, and comes back NaN."""
    params = stereo.SGBMParams(num_disparities=32)
    left, right = _textured_pair(shift=31)
    raw = params.create().compute(left, right)[20:-20, 50:-20] / 16.0
    assert (raw == 31).mean() > 0.9  # the case: OpenCV reports the top of its range
    assert np.isnan(stereo.compute_disparity(left, right, params)[20:-20, 50:-20]).all()
    left, right = _textured_pair(shift=30)
    core = stereo.compute_disparity(left, right, params)[20:-20, 50:-20]
    assert np.nanmedian(core) == pytest.approx(30.0, abs=0.1)
    assert np.isfinite(core).mean() > 0.9


def test_a_search_wider_than_the_image_is_refused():
    """SGBM asked for more disparities than the image has columns tried to allocate
    2**64 bytes (an OpenCV traceback)."""
    left, right = _textured_pair(w=200)
    with pytest.raises(ValueError, match="no column to match in a 200 px wide image"):
        stereo.compute_disparity(left, right, stereo.SGBMParams(num_disparities=208))
    assert np.isfinite(stereo.compute_disparity(
        left, right, stereo.SGBMParams(num_disparities=192))).any()
    with pytest.raises(ValueError, match="no column to match"):  # OpenCV: 2**64 bytes too
        stereo.compute_disparity(left, right, stereo.SGBMParams(min_disparity=-500))
    with pytest.raises(ValueError, match="num_disparities must be an int"):
        stereo.SGBMParams(num_disparities=16.0)


def test_disparity_to_depth():
    disp = np.array([[10.0, np.nan, 0.0, 5.0]], dtype=np.float32)
    depth, valid = stereo.disparity_to_depth(disp, focal=700.0, baseline=0.5)
    assert valid.tolist() == [[True, False, False, True]]
    np.testing.assert_allclose(depth[0, [0, 3]], [35.0, 70.0])
    assert np.isnan(depth[0, 1]) and np.isnan(depth[0, 2])
    depth, valid = stereo.disparity_to_depth(disp, focal=700.0, baseline=0.5, max_depth=50)
    assert valid.tolist() == [[True, False, False, False]]
    for kwargs in ({"focal": np.nan}, {"baseline": np.inf}, {"max_depth": -1.0}):
        with pytest.raises(ValueError, match="must be"):  # NaN or inf depths came back
            stereo.disparity_to_depth(disp, **{"focal": 700.0, "baseline": 0.5, **kwargs})


def test_depth_to_points():
    depth = np.array([[2.0, np.nan]], dtype=np.float32)
    K = np.array([[100.0, 0, 1], [0, 100, 0], [0, 0, 1]])
    points, valid = stereo.depth_to_points(depth, K)
    np.testing.assert_allclose(points[0, 0], [-0.02, 0.0, 2.0])
    assert valid.tolist() == [[True, False]] and np.isnan(points[0, 1]).all()
    for bad_depth, bad_K in ((depth, np.eye(2)), (depth, np.zeros((3, 3))), (depth[0], K)):
        with pytest.raises(ValueError, match="camera matrix with fx, fy > 0"):  # IndexError,
            stereo.depth_to_points(bad_depth, bad_K)             # or inf points flagged valid


def test_bad_input():
    left, right = _textured_pair()
    with pytest.raises(ValueError, match="differ in shape"):
        stereo.compute_disparity(left, right[:, :-1])
    with pytest.raises(ValueError, match="uint8"):
        stereo.compute_disparity(left.astype(np.float32), right)
    with pytest.raises(ValueError, match="multiple of 16"):
        stereo.SGBMParams(num_disparities=100)
    with pytest.raises(ValueError, match="positive"):
        stereo.disparity_to_depth(np.ones((2, 2)), focal=700.0, baseline=0.0)
    with pytest.raises(ValueError, match=r"left image is empty, shape \(0, 64\)"):  # cv2.error
        stereo.compute_disparity(np.zeros((0, 64), np.uint8), np.zeros((0, 64), np.uint8))


def test_kitti_sgbm_depth_against_lidar(kitti_root):
    """SGBM depth on the real pair scored against the 64-beam cloud (0-60 m)."""
    from jaxfuse.io import load_kitti_frame

    frame = load_kitti_frame(kitti_root, 0)
    disp = stereo.compute_disparity(frame.left, frame.right)
    depth, _ = stereo.disparity_to_depth(disp, focal=frame.calib.P2[0, 0],
                                         baseline=frame.calib.baseline)
    X = frame.velodyne[:, :3] @ frame.calib.T_cam_velo()[:3, :3].T + frame.calib.T_cam_velo()[:3, 3]
    uvw = X @ frame.calib.K.T
    front = (X[:, 2] > 0.5) & (X[:, 2] < 60)
    uv = np.round(uvw[front, :2] / uvw[front, 2:]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 1242) & (uv[:, 1] >= 0) & (uv[:, 1] < 375)
    z_stereo = depth[uv[inside, 1], uv[inside, 0]]
    z_lidar = X[front][inside, 2]
    ok = np.isfinite(z_stereo)
    err = np.abs(z_stereo[ok] - z_lidar[ok])
    assert ok.mean() > 0.7
    assert 0.15 < np.median(err) < 0.3

"""Tests of the synthetic scenes: exact geometry, sensor conventions, injected errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jaxfuse import sim
from jaxfuse.stereo import SGBMParams, compute_disparity, disparity_to_depth

SMALL = sim.StereoCamera(width=320, height=180, focal=190.0, baseline=0.12)
SMALL_SGBM = SGBMParams(num_disparities=32)


def _rig(**kwargs) -> sim.Rig:
    return sim.Rig(stereo=SMALL, **kwargs)


@pytest.fixture(scope="module")
def frame() -> sim.Frame:
    return sim.simulate(1, seed=0, rig=_rig())[0]


def _translation(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _project(K, points_cam):
    uv = points_cam @ K.T
    return uv[:, :2] / uv[:, 2:]


def _se3_reference(tangent):
    """SE(3) exponential of ``(v, w)`` with OpenCV's Rodrigues and the closed-form V."""
    v, w = np.asarray(tangent[:3], float), np.asarray(tangent[3:], float)
    theta = np.linalg.norm(w)
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    V = np.eye(3) + (1 - np.cos(theta)) / theta**2 * W + (theta - np.sin(theta)) / theta**3 * W @ W
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(w)[0]
    T[:3, 3] = V @ v
    return T


def _to_cam(T_cam_lidar, points):
    return points @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]


# --------------------------------------------------------------------------- scene


def test_same_seed_same_frames_other_seed_differs():
    rig = _rig(multibeam=sim.MultiBeamLidar.vlp16(azimuth_step=np.deg2rad(1.0)))
    a, b = (sim.simulate(1, seed=5, rig=rig) for _ in range(2))
    c = sim.simulate(1, seed=6, rig=rig)
    for fa, fb, fc in zip(a, b, c):
        np.testing.assert_array_equal(fa.left, fb.left)
        np.testing.assert_array_equal(fa.right, fb.right)
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.planar.ranges, fb.planar.ranges)
        np.testing.assert_array_equal(fa.multibeam.points, fb.multibeam.points)
        assert not np.array_equal(fa.left, fc.left)
        assert not np.array_equal(fa.planar.ranges, fc.planar.ranges)


def test_raycast_single_box_exact():
    scene = sim.Scene((sim.Box("b", (1.0, -1.0, 0.0), (2.0, 1.0, 3.0)),))
    origins = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.5, 3.0, 1.0], [0.0, 0.0, 5.0],
                        [1.5, 0.0, 4.0]])
    dirs = np.array([[1.0, 0.0, 0.0], [2.0, 0.5, 0.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0],
                     [0.0, 0.0, -1.0]])
    hit = scene.raycast(origins, dirs)
    np.testing.assert_allclose(hit.t[[0, 1, 2, 4]], [1.0, 0.5, 2.0, 1.0], rtol=0, atol=1e-12)
    assert np.isinf(hit.t[3]) and hit.box[3] == -1          # passes above the box
    np.testing.assert_array_equal(hit.face[[0, 1, 2, 4]], [0, 0, 3, 5])  # -x, -x, +y, +z
    np.testing.assert_array_equal(hit.normal[[0, 2, 4]], [[-1, 0, 0], [0, 1, 0], [0, 0, 1]])
    seen = scene.visible_from(np.array([0.0, 0.0, 1.0]),
                              np.array([[3.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.5, 0.0, 1.0]]))
    np.testing.assert_array_equal(seen, [False, True, True])


def test_planar_beams_hit_walls_at_known_distance():
    scene = sim.indoor_scene(0)
    lidar = sim.PlanarLidar(range_sigma=0.0)
    scan = sim.scan_planar(scene, _translation(0.0, 0.0, 0.45), lidar)
    for angle, expected in [(0.0, 10.0), (-np.pi, 2.0), (np.pi / 2, 4.0), (-np.pi / 2, 4.0)]:
        i = int(np.argmin(np.abs(scan.angles - angle)))
        assert abs(scan.angles[i] - angle) < 1e-6
        assert scan.valid[i]
        np.testing.assert_allclose(scan.ranges[i], expected, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(scan.points, axis=1), scan.ranges, atol=1e-5)
    assert np.all(scan.points[:, 2] == 0)


def test_max_range_and_noise():
    scene = sim.indoor_scene(0)
    short = sim.scan_planar(scene, _translation(0, 0, 0.45), sim.PlanarLidar(max_range=3.0))
    assert not short.valid.all() and short.valid.any()
    assert np.all(short.ranges[~short.valid] == 0) and np.all(short.points[~short.valid] == 0)
    noisy = sim.scan_planar(scene, _translation(0, 0, 0.45), sim.PlanarLidar(range_sigma=0.02),
                            rng=np.random.default_rng(1))
    resid = noisy.ranges - noisy.true_ranges
    assert 0.015 < resid.std() < 0.025 and abs(resid.mean()) < 0.003


def test_table_legs_cross_the_planar_lidar_but_the_top_does_not(frame):
    scene = sim.indoor_scene(0)
    T = frame.truth.T_world_planar
    a = frame.planar.angles.astype(np.float64)
    dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1) @ T[:3, :3].T
    boxes = scene.raycast(T[:3, 3], dirs).box
    names = {scene.boxes[k].name for k in boxes}
    assert sum(n.startswith("table_leg") for n in names) >= 3
    assert {"arch_pillar_0", "arch_pillar_1"} <= names
    assert not names & {"table_top", "arch_beam", "crate_3"}
    top = scene.box("table_top")
    assert top.lo[2] > T[2, 3] > scene.box("table_leg_0").lo[2]
    # The scan's world points on the legs lie inside the leg footprints.
    world = frame.planar.points @ T[:3, :3].T + T[:3, 3]
    on_legs = np.isin(boxes, [scene.index(f"table_leg_{i}") for i in range(4)])
    assert on_legs.sum() >= 4
    inside_top = ((world[:, 0] > top.lo[0]) & (world[:, 0] < top.hi[0])
                  & (world[:, 1] > top.lo[1]) & (world[:, 1] < top.hi[1]))
    assert np.all(on_legs[inside_top])


def test_true_ranges_scores_points_against_the_surface(frame):
    scene = sim.indoor_scene(0)
    mb = frame.multibeam
    truth = scene.true_ranges(frame.truth.T_world_multibeam, mb.points)
    np.testing.assert_allclose(truth, mb.true_ranges, atol=1e-4)
    assert np.abs(np.linalg.norm(mb.points, axis=1) - truth).max() < 0.1  # 10 sigma


def test_open_room_gives_missing_returns_and_infinite_depth():
    scene = sim.indoor_scene(0, ceiling=False)
    T = _translation(0.0, 0.0, 1.3)
    mb = sim.scan_multibeam(scene, T, sim.MultiBeamLidar.vlp16(azimuth_step=np.deg2rad(1.0)))
    hit = mb.range_image > 0
    assert not hit[0].all() and hit[-1].all()           # top ring sees sky, bottom the floor
    assert len(mb.points) == hit.sum()
    pair = sim.render_stereo(scene, sim.Rig(stereo=SMALL).T_rig_cam, SMALL)
    assert np.isinf(pair.depth[0]).all() and np.isfinite(pair.depth[-1]).all()
    assert pair.left[0].max() < 10                      # black sky, up to image noise


# --------------------------------------------------------------------------- multi-beam


def test_vlp16_layout_ring_ids_and_elevations(frame):
    lidar = sim.MultiBeamLidar.vlp16()
    np.testing.assert_allclose(np.rad2deg(lidar.ring_elevations), np.arange(15, -16, -2),
                               atol=1e-12)
    mb = frame.multibeam
    assert mb.range_image.shape == (16, 1800)
    assert np.array_equal(np.unique(mb.ring), np.arange(16))
    assert np.all(np.diff(mb.ring) >= 0)                    # ring by ring, top first
    p = mb.points.astype(np.float64)
    elevation = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    np.testing.assert_allclose(elevation, lidar.ring_elevations[mb.ring], atol=1e-5)
    azimuth = np.arctan2(p[:, 1], p[:, 0])
    wrapped = np.angle(np.exp(1j * (azimuth - lidar.azimuths[mb.column])))
    assert np.abs(wrapped).max() < 1e-5
    np.testing.assert_array_equal(mb.range_image[mb.ring, mb.column], mb.ranges)


def test_hdl64_layout_two_uneven_blocks():
    el = np.rad2deg(sim.MultiBeamLidar.hdl64().ring_elevations)
    assert len(el) == 64 and np.all(np.diff(el) < 0)
    np.testing.assert_allclose([el[0], el[-1]], [2.0, -24.87], atol=1e-9)
    gaps = -np.diff(el)
    assert gaps[:31].max() < 0.35 < 0.5 < gaps[32:].min()


# --------------------------------------------------------------------------- stereo


def test_exact_depth_matches_right_view_through_f_b_over_d(frame):
    """A left pixel's world point lands in the right image at ``u - f·B/Z`` on the same
    row (rectified), and both images show the same texture there."""
    K, B = frame.K, frame.truth.baseline
    h, w = frame.depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = frame.depth.astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    pts = pts.reshape(-1, 3)
    T_right_left = np.eye(4)
    T_right_left[0, 3] = -B
    uv_r = _project(K, _to_cam(T_right_left, pts))
    np.testing.assert_allclose(uv_r[:, 0], (u - K[0, 0] * B / z).ravel(), atol=1e-3)
    np.testing.assert_allclose(uv_r[:, 1], v.ravel(), atol=1e-3)
    # Right-view colour at the predicted position agrees, where the point is not occluded.
    ur = np.rint(uv_r[:, 0]).astype(int)
    ok = (ur >= 0) & (ur < w)
    right_depth = sim.render_stereo(sim.indoor_scene(0), frame.truth.T_world_cam @ np.linalg.inv(
        T_right_left), SMALL).depth
    vis = np.zeros(h * w, bool)
    vis[ok] = np.abs(right_depth[v.ravel()[ok], ur[ok]] - z.ravel()[ok]) < 0.01 * z.ravel()[ok]
    left = frame.left.reshape(-1, 3).astype(float)
    diff = np.abs(left[vis] - frame.right[v.ravel()[vis], ur[vis]].astype(float)).mean(axis=1)
    assert vis.mean() > 0.8
    assert np.median(diff) < 8                         # same texture up to resampling
    unrelated = np.abs(left[vis] - frame.right[v.ravel()[vis], (ur[vis] + 7) % w]).mean(axis=1)
    assert np.median(unrelated) > 2 * np.median(diff)


def _sgbm_depth(f: sim.Frame):
    disparity = compute_disparity(f.left, f.right, SMALL_SGBM)
    return disparity, disparity_to_depth(disparity, focal=f.focal, baseline=f.baseline)[0]


def test_sgbm_recovers_exact_depth(frame):
    disparity, depth = _sgbm_depth(frame)
    ok = np.isfinite(depth)
    assert ok.mean() > 0.7
    true_disp = frame.focal * frame.truth.baseline / frame.depth
    assert np.median(np.abs(disparity[ok] - true_disp[ok])) < 0.3
    assert np.median(np.abs(depth[ok] - frame.depth[ok]) / frame.depth[ok]) < 0.03


@pytest.mark.parametrize("offset", [1.0, -1.5])
def test_disparity_offset_shifts_sgbm_disparity(frame, offset):
    f = sim.simulate(1, seed=0, rig=_rig(multibeam=None),
                     errors=sim.Errors(disparity_offset_px=offset))[0]
    assert f.truth.disparity_offset_px == offset and f.baseline == frame.baseline
    disparity, depth = _sgbm_depth(f)
    true_disp = f.focal * f.truth.baseline / f.depth
    ok = np.isfinite(disparity)
    assert abs(np.median(disparity[ok] - true_disp[ok]) - offset) < 0.15
    # 1 / Z_stereo = 1 / Z_true + offset / (f·B)
    inv_err = 1 / depth[ok] - 1 / f.depth[ok]
    np.testing.assert_allclose(np.median(inv_err), offset / (f.focal * f.baseline), rtol=0.15)


def test_baseline_scale_scales_stereo_depth(frame):
    f = sim.simulate(1, seed=0, rig=_rig(multibeam=None), errors=sim.Errors(baseline_scale=1.05))[0]
    assert f.baseline == pytest.approx(1.05 * f.truth.baseline)
    np.testing.assert_array_equal(f.left, frame.left)      # the images are unchanged
    _, depth = _sgbm_depth(f)
    ok = np.isfinite(depth)
    assert abs(np.median(depth[ok] / f.depth[ok]) - 1.05) < 0.01


# --------------------------------------------------------------------------- extrinsics


def test_extrinsics_follow_the_axis_conventions(frame):
    # Lidar x forward -> camera z; lidar y left -> camera -x; lidar z up -> camera -y.
    R = frame.truth.T_cam_planar[:3, :3]
    np.testing.assert_allclose(R, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)
    # The planar lidar sits 0.5 m below and 0.05 m ahead of the left camera, 0.06 m to its right.
    np.testing.assert_allclose(frame.truth.T_cam_planar[:3, 3], [0.06, 0.5, 0.05], atol=1e-12)
    # Pitching the camera down turns the lidar's forward axis up in the image (-y).
    pitched = sim.Rig(camera_pitch=np.deg2rad(10.0)).T_cam_planar[:3, :3]
    np.testing.assert_allclose(pitched[:, 0], [0, -np.sin(np.deg2rad(10)), np.cos(np.deg2rad(10))],
                               atol=1e-12)
    np.testing.assert_array_equal(frame.T_cam_planar, frame.truth.T_cam_planar)


@pytest.mark.parametrize("pitch_deg", [0.0, 8.0])
def test_lidar_points_project_onto_the_exact_depth(pitch_deg):
    """Noise-free lidar points, moved into the camera with the true extrinsic, have the
    camera's exact depth at the pixel they land on when the camera sees them, and lie
    behind it when something occludes them."""
    rig = _rig(camera_pitch=np.deg2rad(pitch_deg))
    frame = sim.simulate(1, seed=0, rig=rig)[0]
    scene = sim.indoor_scene(0)
    h, w = frame.depth.shape
    for scan, T, T_world in [
            (frame.planar, frame.truth.T_cam_planar, frame.truth.T_world_planar),
            (frame.multibeam, frame.truth.T_cam_multibeam, frame.truth.T_world_multibeam)]:
        ranges = np.linalg.norm(scan.points, axis=1)
        keep = ranges > 0
        points = (scan.points[keep] / ranges[keep, None] * scan.true_ranges[keep, None]
                  ).astype(np.float64)
        cam = _to_cam(T, points)
        uv = np.rint(_project(frame.K, cam)).astype(int)
        inside = ((cam[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0)
                  & (uv[:, 1] < h))
        z = cam[inside, 2]
        depth = frame.depth[uv[inside, 1], uv[inside, 0]]
        world = points[inside] @ T_world[:3, :3].T + T_world[:3, 3]
        seen = scene.visible_from(frame.truth.T_world_cam[:3, 3], world)
        assert seen.sum() > 50
        assert np.median(np.abs(depth[seen] - z[seen]) / z[seen]) < 0.01
        if (~seen).sum() > 10:                           # occluded: something is in front
            assert np.median(z[~seen] - depth[~seen]) > 0.05


def test_extrinsic_offset_is_applied_on_the_right_and_moves_projections(frame):
    offset = np.array([0.0, 0.1, 0.0, 0.0, 0.0, 0.02])
    f = sim.simulate(1, seed=0, rig=_rig(multibeam=None),
                     errors=sim.Errors(extrinsic_offset=tuple(offset)))[0]
    delta = _se3_reference(offset)
    for reported, true in [(f.T_cam_planar, f.truth.T_cam_planar),
                           (f.T_cam_multibeam, f.truth.T_cam_multibeam)]:
        np.testing.assert_allclose(reported, true @ delta, atol=1e-6)  # float32 se3_exp
    np.testing.assert_array_equal(f.planar.points, frame.planar.points)  # sensors unchanged
    # A pure 0.1 m shift along lidar y (left) moves points 0.1 m along camera -x.
    shift = sim.Errors(extrinsic_offset=(0.0, 0.1, 0.0, 0.0, 0.0, 0.0))
    T_shift = shift.perturb(frame.truth.T_cam_planar)
    pts = frame.planar.points[frame.planar.valid].astype(np.float64)
    cam_true, cam_shift = _to_cam(frame.truth.T_cam_planar, pts), _to_cam(T_shift, pts)
    front = cam_true[:, 2] > 0.5
    du = _project(frame.K, cam_shift[front])[:, 0] - _project(frame.K, cam_true[front])[:, 0]
    np.testing.assert_allclose(du, -frame.focal * 0.1 / cam_true[front, 2], rtol=1e-5)


# --------------------------------------------------------------------------- sequence


def test_trajectory_sequence_moves_forward_and_frames_reproduce():
    poses = sim.trajectory(5)
    assert poses.shape == (5, 4, 4)
    for T in poses:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.all(np.diff(poses[:, 0, 3]) > 0)
    np.testing.assert_allclose(poses[-1, 0, 3], 1.5)
    rig = _rig(multibeam=None)
    frames = sim.simulate(2, seed=2, rig=rig)
    assert [f.index for f in frames] == [0, 1]
    assert not np.array_equal(frames[0].depth, frames[1].depth)
    np.testing.assert_array_equal(frames[1].truth.T_world_rig, sim.trajectory(2)[1])
    again = sim.render_frame(sim.indoor_scene(2), sim.trajectory(2)[1], rig=rig, seed=2, index=1)
    np.testing.assert_array_equal(again.left, frames[1].left)
    np.testing.assert_array_equal(again.planar.ranges, frames[1].planar.ranges)


def test_bad_input_is_rejected_with_a_message():
    with pytest.raises(ValueError, match="baseline_scale"):
        sim.Errors(baseline_scale=0.0)
    with pytest.raises(ValueError, match="6-vector"):
        sim.Errors(extrinsic_offset=(0.0, 0.0))
    with pytest.raises(ValueError, match="lo"):
        sim.Box("bad", (1.0, 0.0, 0.0), (0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        sim.indoor_scene(0).raycast(np.zeros(3), np.ones((4, 2)))
    with pytest.raises(ValueError, match="T_world_rig"):
        sim.render_frame(sim.indoor_scene(0), np.eye(3))
    with pytest.raises(ValueError, match="num_frames"):
        sim.trajectory(0)
    with pytest.raises(ValueError, match="num_frames must be an int"):  # numpy's message
        sim.trajectory(2.5)
    for seed in (-1, 0.5):  # numpy's "expected non-negative integer" named no option
        with pytest.raises(ValueError, match="seed must be an int >= 0"):
            sim.simulate(1, seed=seed)
    with pytest.raises(ValueError, match="index must be an int >= 0"):
        sim.render_frame(sim.indoor_scene(0), np.eye(4), index=-2)
    with pytest.raises(ValueError, match="into the default scene's walls"):  # frames of
        sim.simulate(2, length=100.0)                                        # nothing


# --------------------------------------------------------------------------- real sensors


def _elevations_deg(points):
    p = np.asarray(points, dtype=np.float64)
    return np.rad2deg(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))


def test_vlp16_layout_matches_a_real_vlp16_scan(data_root):
    """The real scan's ``channel`` c has elevation -15 + 2c degrees: channel = 15 - ring."""
    from jaxfuse.io import read_pcd

    path = data_root / "velodyne_vlp16" / "1673400472138016708.pcd"
    if not path.exists():
        pytest.skip(f"VLP-16 sample not found: {path}")
    cloud = read_pcd(path)
    elevation = _elevations_deg(cloud.points)
    ours = np.rad2deg(sim.MultiBeamLidar.vlp16().ring_elevations)
    channels = np.unique(cloud.ring)
    assert len(channels) >= 12
    real = [np.median(elevation[cloud.ring == c]) for c in channels]
    np.testing.assert_allclose(real, ours[15 - channels.astype(int)], atol=0.01)


def test_hdl64_layout_has_the_block_spacing_of_a_real_kitti_scan(kitti_root):
    from jaxfuse.io import load_kitti_frame

    frame = load_kitti_frame(kitti_root, 0)
    elevation = _elevations_deg(frame.velodyne[:, :3])
    real = np.array([np.median(elevation[frame.rings == r]) for r in range(64)])
    ours = np.rad2deg(sim.MultiBeamLidar.hdl64().ring_elevations)
    for gaps in (-np.diff(real), -np.diff(ours)):
        assert np.all(gaps > 0)
    for block in (slice(0, 31), slice(32, 63)):
        assert abs(np.median(-np.diff(real)[block]) - np.median(-np.diff(ours)[block])) < 0.05

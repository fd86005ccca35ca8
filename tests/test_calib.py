"""Calibration refinement: sampler, losses, objectives (gradients vs finite differences),
recovery of a known perturbation on a synthetic scene and on real KITTI data, CLI."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from jaxfuse import calib
from jaxfuse._sampling import bilinear
from jaxfuse.geometry import PinholeCamera, project, se3_exp, transform_points

# ----------------------------------------------------------------------------- helpers

W, H, F = 192, 96, 120.0
CX, CY = W / 2 - 0.5, H / 2 - 0.5
CAMERA = PinholeCamera(fx=F, fy=F, cx=CX, cy=CY, width=W, height=H)
FB = F * 0.5  # focal * baseline
# velodyne-like lidar axes (x forward, y left, z up) -> camera (x right, y down, z forward)
R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _rot(w):
    return np.asarray(se3_exp(jnp.asarray(np.r_[0, 0, 0, w], jnp.float32)))[:3, :3]


def _true_extrinsic():
    T = np.eye(4)
    T[:3, :3] = _rot([0.02, -0.01, 0.015]) @ R_CAM_LIDAR
    T[:3, 3] = [0.05, -0.2, -0.1]
    return T


def _perturb(T, deg, cm, seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=3), rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = _rot(a / np.linalg.norm(a) * np.deg2rad(deg))
    P[:3, 3] = b / np.linalg.norm(b) * cm / 100
    return P @ T


def _errors(T, T_ref):
    D = np.linalg.inv(T_ref) @ np.asarray(T, np.float64)
    angle = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return angle, 100 * np.linalg.norm(D[:3, 3])


def _scene():
    """Depth (m) and grey image of a ground plane, a back wall and three boxes."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    x, y = (u - CX) / F, (v - CY) / F
    depth = np.full((H, W), 14.0) + 2.0 * x            # slanted back wall
    grey = 60 + 20 * np.sin(u / 7.0)
    ground = y > 0.01
    z_ground = np.where(ground, 1.6 / np.where(ground, y, 1.0), np.inf)
    take = z_ground < depth
    depth[take], grey[take] = z_ground[take], 120
    boxes = [(-0.9, -0.3, -0.25, 0.05, 5.0, 200), (0.1, 0.5, -0.35, 0.1, 7.0, 30),
             (0.55, 0.8, -0.2, 0.12, 4.0, 170)]
    for x0, x1, y0, y1, z, g in boxes:
        m = (x > x0) & (x < x1) & (y > y0) & (y < y1) & (z < depth)
        depth[m], grey[m] = z, g
    return depth, grey.astype(np.uint8)


def _synthetic_frame():
    """A CalibFrame with exact stereo disparity and a 24-ring lidar scan of the scene."""
    depth, grey = _scene()
    T = _true_extrinsic()
    rows = np.linspace(8, H - 4, 24).astype(int)
    u = np.arange(0, W, 1.0)
    pts, rings = [], []
    for k, r in enumerate(rows):
        z = depth[r, u.astype(int)]
        p_cam = np.stack([(u - CX) / F * z, (r - CY) / F * z, z], axis=1)
        pts.append(p_cam)
        rings.append(np.full(len(u), k))
    p_cam = np.concatenate(pts)
    p_lidar = (p_cam - T[:3, 3]) @ T[:3, :3]
    image = np.repeat(grey[:, :, None], 3, axis=2)
    frame = calib.CalibFrame(points=p_lidar.astype(np.float32), image=image,
                             rings=np.concatenate(rings), intensity=None,
                             disparity=(FB / depth).astype(np.float32), focal_baseline=FB)
    return frame, T


SYNTH_STAGES = (calib.Stage(smooth=4.0, scale=2.0, free=("rx", "ry", "rz")),
                calib.Stage(smooth=2.0, scale=1.0), calib.Stage(smooth=0.0, scale=0.5))

# ----------------------------------------------------------------------------- sampler


def test_bilinear_matches_numpy_and_rejects_nan():
    rng = np.random.default_rng(0)
    img = rng.normal(size=(7, 9)).astype(np.float32)
    img[3, 4] = np.nan
    uv = np.array([[0.0, 0.0], [8.0, 6.0], [2.25, 1.5], [3.5, 2.5], [4.2, 3.1], [-0.1, 2.0],
                   [8.5, 1.0]], np.float32)
    vals, ok = bilinear(jnp.asarray(img), jnp.asarray(uv))
    x0, y0 = 2, 1
    ref = (img[y0, x0] * 0.75 * 0.5 + img[y0, x0 + 1] * 0.25 * 0.5
           + img[y0 + 1, x0] * 0.75 * 0.5 + img[y0 + 1, x0 + 1] * 0.25 * 0.5)
    np.testing.assert_allclose(vals[2], ref, rtol=1e-6)
    np.testing.assert_allclose(vals[:2], [img[0, 0], img[6, 8]], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(ok), [True, True, True, False, False, False, False])
    assert np.all(np.asarray(vals)[~np.asarray(ok)] == 0)
    g = jax.grad(lambda q: jnp.sum(bilinear(jnp.asarray(img), q)[0]))(jnp.asarray(uv))
    assert np.isfinite(np.asarray(g)).all()
    # channels and jit agree with the single-channel result
    stack = jnp.stack([jnp.asarray(img), 2 * jnp.asarray(img)], axis=-1)
    v2, ok2 = jax.jit(bilinear)(stack, jnp.asarray(uv))
    np.testing.assert_allclose(v2[:, 1], 2 * np.asarray(vals), rtol=1e-6)
    np.testing.assert_array_equal(ok2, ok)


@pytest.mark.parametrize("loss", [calib.L2(), calib.Huber(0.7), calib.Cauchy(0.7)])
def test_robust_residual_squares_to_rho(loss):
    r = jnp.linspace(-5, 5, 101)
    np.testing.assert_allclose(0.5 * loss.robust(r) ** 2, loss.rho(r), rtol=1e-4, atol=1e-6)
    g = jax.grad(lambda x: jnp.sum(loss.robust(x)))(jnp.zeros(3))
    np.testing.assert_allclose(g, 1.0, rtol=1e-5)

# ----------------------------------------------------------------------------- objectives


def _fd_check(f, delta, eps=1e-3, rtol=0.05):
    g = np.asarray(jax.grad(f)(delta))
    fd = np.array([(f(delta + eps * e) - f(delta - eps * e)) / (2 * eps)
                   for e in np.eye(6, dtype=np.float32)])
    assert np.isfinite(g).all()
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=0.02 * np.abs(fd).max())


def test_objective_gradients_match_finite_differences():
    frame, T = _synthetic_frame()
    T0 = jnp.asarray(_perturb(T, 1.0, 5.0, 0), jnp.float32)
    disp = calib.smooth_disparity(frame.disparity, 3.0)
    pts = jnp.asarray(frame.points)
    # Only points well inside the image, so that no point enters or leaves the valid
    # set within the finite-difference step (that would make the sum jump).
    uv = project(transform_points(T0, pts), CAMERA).uv
    central = jnp.asarray((np.abs(uv[:, 0] - CX) < 0.4 * W) & (np.abs(uv[:, 1] - CY) < 0.4 * H))
    stereo = calib.StereoData(pts, central, jnp.asarray(disp), jnp.float32(FB))
    edges = calib.lidar_edges(frame.points, frame.rings)
    dist = calib.edge_distance(frame.image, sigma=3.0, max_distance=15.0)
    edge = calib.EdgeData(pts, jnp.asarray(edges) & central, jnp.asarray(dist))
    grey = jnp.asarray(cv2.GaussianBlur(frame.image[..., 0] / 255.0, (0, 0), 2.0), jnp.float32)
    mi = calib.MIData(pts, central, jnp.asarray(
        np.clip(frame.points[:, 2] / 3 + 0.5, 0, 1), jnp.float32), grey)
    delta = jnp.asarray([0.01, -0.02, 0.01, 0.002, -0.003, 0.001], jnp.float32)
    loss = calib.Cauchy(1.0)
    # Bilinear sampling is piecewise linear: its exact gradient and a finite difference
    # across cell borders differ by a few per cent, more with few points (edges).
    for fn, data, rtol in [(calib.stereo_residuals, stereo, 0.05),
                           (calib.edge_residuals, edge, 0.15)]:
        def f(d, fn=fn, data=data):
            r, v = fn(T0 @ se3_exp(d), data, CAMERA)
            return jnp.sum(jnp.where(v, loss.rho(r), 0.0))
        _fd_check(f, delta, rtol=rtol)
    _fd_check(lambda d: 100 * calib.mutual_information(T0 @ se3_exp(d), mi, CAMERA)[0], delta)


def test_stereo_residuals_vanish_at_truth_and_vmap_matches_loop():
    frame, T = _synthetic_frame()
    pts = jnp.asarray(frame.points)
    data = calib.StereoData(pts, jnp.ones(len(pts), bool), jnp.asarray(frame.disparity),
                            jnp.float32(FB))
    r, v = calib.stereo_residuals(jnp.asarray(T, jnp.float32), data, CAMERA)
    assert int(v.sum()) > 0.8 * len(pts)
    assert float(jnp.median(jnp.abs(r[v]))) < 1e-3
    batched = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), data)
    T2 = jnp.asarray(_perturb(T, 1.0, 5.0, 1), jnp.float32)
    rb, vb = jax.vmap(calib.stereo_residuals, in_axes=(None, 0, None))(T2, batched, CAMERA)
    r1, v1 = jax.jit(calib.stereo_residuals)(T2, data, CAMERA)
    np.testing.assert_allclose(rb[1], r1, atol=1e-5)
    np.testing.assert_array_equal(vb[0], v1)

# ----------------------------------------------------------------------------- refinement


@pytest.mark.parametrize("objective", ["stereo", "edges"])
def test_recovers_known_perturbation_on_synthetic_scene(objective):
    frame, T = _synthetic_frame()
    T0 = _perturb(T, 2.0, 10.0, 3)
    result, used = calib.calibrate(T0, [frame], CAMERA, objective=objective,
                                   stages=SYNTH_STAGES)
    rot, trans = _errors(result.T_cam_lidar, T)
    assert used == objective
    assert int(result.status) in (0, 1), calib.status_message(result.status)
    assert float(result.cost) < float(result.cost_initial)
    assert rot < 0.1 and trans < 2.0, (rot, trans)
    assert np.all(np.asarray(result.stddev) > 0)
    np.testing.assert_allclose(np.asarray(T0) @ np.asarray(se3_exp(result.tangent)),
                               result.T_cam_lidar, atol=1e-4)


def test_free_axes_stay_fixed_and_bad_options_raise():
    frame, T = _synthetic_frame()
    T0 = _perturb(T, 1.0, 5.0, 2)
    pts = jnp.asarray(frame.points)
    data = calib.StereoData(pts, jnp.ones(len(pts), bool),
                            jnp.asarray(calib.smooth_disparity(frame.disparity, 2.0)),
                            jnp.float32(FB))
    term = calib.Term(calib.stereo_residuals, data, calib.Cauchy(1.0))
    res = calib.refine(T0, [term], CAMERA, free=("y", "rz"))
    t = np.asarray(res.tangent)
    assert np.all(t[[0, 2, 3, 4]] == 0) and np.any(t[[1, 5]] != 0)
    assert np.all(np.asarray(res.stddev)[[0, 2, 3, 4]] == 0)
    with pytest.raises(ValueError, match="free must name"):
        calib.refine(T0, [term], CAMERA, free=("pitch",))
    with pytest.raises(ValueError, match="needs a disparity"):
        calib.calibrate(T0, [calib.CalibFrame(frame.points, frame.image, frame.rings)],
                        CAMERA, objective="stereo")
    with pytest.raises(ValueError, match="objective must be"):
        calib.calibrate(T0, [frame], CAMERA, objective="icp")


def test_too_few_points_is_a_status_not_an_exception():
    frame, T = _synthetic_frame()
    pts = jnp.asarray(frame.points[:10] + np.array([0, 0, 500.0], np.float32))
    data = calib.StereoData(pts, jnp.ones(10, bool), jnp.asarray(frame.disparity), jnp.float32(FB))
    res = calib.refine(T, [calib.Term(calib.stereo_residuals, data)], CAMERA)
    assert calib.status_message(res.status) == "too few points"


def test_refines_real_kitti_frame_from_small_perturbation(kitti_root):
    frame, camera, T_ref, _ = calib.from_kitti(kitti_root, 0, stereo=True)
    T0 = _perturb(T_ref, 1.0, 5.0, 0)
    result, used = calib.calibrate(T0, [frame], camera)
    rot, trans = _errors(result.T_cam_lidar, T_ref)
    assert used == "stereo+edges"
    assert float(result.cost) < float(result.cost_initial)
    assert rot < 0.4, rot
    # KITTI's forward offset is weakly observable on one frame: see the benchmark.
    assert trans < 15.0, trans

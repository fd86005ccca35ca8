"""Calibration refinement: sampler, losses, objectives (gradients vs finite differences),
recovery of a known perturbation on a synthetic scene and on real KITTI data, CLI."""

from __future__ import annotations

import dataclasses

import cv2
import equinox as eqx
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from _checks import finite_differences, opencalib_with_cloud
from jaxfuse import calib
from jaxfuse.geometry import PinholeCamera, project, se3_exp, transform_points
from jaxfuse.sampling import bilinear


W, H, F = 480, 192, 300.0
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


# Fronto-parallel boxes (X range, Y range, depth Z, grey) in front of a slanted wall
# Z = 14 + 0.1 X over a ground plane Y = 1.6 (camera frame, metres).
_BOXES = [(-3.6, -1.2, -1.0, 0.2, 4.0, 230), (0.7, 3.5, -2.4, 0.7, 7.0, 15),
          (2.2, 3.2, -0.8, 0.5, 4.0, 170), (-1.0, 0.0, -1.6, -0.6, 6.0, 200)]


def _cast(origin, dirs):
    """Range along unit ``dirs`` (M, 3) from ``origin`` (camera frame) and the grey level hit."""
    o = np.asarray(origin, np.float64)
    t_best = np.full(len(dirs), np.inf)
    grey = np.zeros(len(dirs))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (14.0 + 0.1 * o[0] - o[2]) / (dirs[:, 2] - 0.1 * dirs[:, 0])     # wall
        hit = t > 0
        t_best[hit], grey[hit] = t[hit], 90 + 8 * np.sin(4 * (o[0] + t[hit] * dirs[hit, 0]))
        t = (1.6 - o[1]) / dirs[:, 1]                                         # ground
        hit = (t > 0) & (t < t_best)
        t_best[hit], grey[hit] = t[hit], 140
        for x0, x1, y0, y1, z, g in _BOXES:
            t = (z - o[2]) / dirs[:, 2]
            p = o + t[:, None] * dirs
            hit = (t > 0) & (t < t_best) & (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) \
                & (p[:, 1] < y1)
            t_best[hit], grey[hit] = t[hit], g
    return t_best, grey


def _synthetic_frame():
    """A CalibFrame of the box scene: exact stereo disparity and grey image from the
    camera, a 48-ring scan ray-cast from the lidar (so occlusions differ as in reality)."""
    T = _true_extrinsic()
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - CX) / F, (v - CY) / F, np.ones_like(u)], -1).reshape(-1, 3)
    norm = np.linalg.norm(rays, axis=1)
    t, grey = _cast(np.zeros(3), rays / norm[:, None])
    depth = (t / norm).reshape(H, W)
    elevation = np.deg2rad(np.linspace(10.0, -15.0, 48))
    azimuth = np.deg2rad(np.arange(-40.0, 40.0, 0.25))
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    d_lidar = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    d_lidar = d_lidar.reshape(-1, 3)
    r, _ = _cast(T[:3, 3], d_lidar @ T[:3, :3].T)
    rings = np.repeat(np.arange(48), len(azimuth))
    keep = np.isfinite(r) & (r < 60)
    image = np.repeat(grey.reshape(H, W).astype(np.uint8)[:, :, None], 3, axis=2)
    frame = calib.CalibFrame(points=(d_lidar * r[:, None])[keep].astype(np.float32),
                             image=image, rings=rings[keep], intensity=None,
                             disparity=(FB / depth).astype(np.float32), focal_baseline=FB)
    return frame, T


SYNTH_STAGES = (calib.Stage(smooth=4.0, scale=2.0, free=("rx", "ry", "rz")),
                calib.Stage(smooth=2.0, scale=1.0),
                calib.Stage(smooth=0.0, scale=0.5, redescending=True))
# as calib.STEREO_STAGES: translation refined on the raw disparity only
SYNTH_STEREO_STAGES = (calib.Stage(smooth=4.0, scale=2.0, free=("rx", "ry", "rz")),
                       calib.Stage(smooth=0.0, scale=0.5), calib.Stage(smooth=0.0, scale=0.5))


def _fd_check(f, delta, eps=1e-3, rtol=0.05):
    f = jax.jit(f)  # one compile for the 12 differences, not op by op each time
    g = np.asarray(jax.jit(jax.grad(f))(delta))
    fd = finite_differences(f, delta, np.eye(6, dtype=np.float32), eps)
    assert np.isfinite(g).all()
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=0.02 * np.abs(fd).max())


def _bias_data(frame, bias, names=("offset", "column2")):
    """Stereo data of the synthetic frame with a disparity error ``b0 + b2 x^2`` added."""
    b0, b2 = bias
    x = (np.arange(W) - CX) / F
    disp = frame.disparity + (b0 + b2 * x[None, :] ** 2).astype(np.float32)
    on = jnp.asarray([float(n in names) for n in calib.STEREO_BIAS], jnp.float32)
    pts = jnp.asarray(frame.points)
    return calib.StereoData(pts, jnp.ones(len(pts), bool), jnp.asarray(disp), jnp.float32(FB),
                            on, jnp.float32(0.5))


def eqx_replace_bias(data, bias):
    return eqx.tree_at(lambda d: d.bias, data, bias)


def eqx_replace_disparity(data, disparity):
    return eqx.tree_at(lambda d: d.disparity, data, jnp.asarray(disparity))


def eqx_replace_mask(data, mask):
    return eqx.tree_at(lambda d: d.mask, data, mask)


def _wall_scan(reflectance):
    """Three rings (elevation -1, 0, 1 deg) over a flat wall 10 m ahead (0.2 deg steps),
    ``reflectance(azimuth_deg, elevation_deg)``."""
    az = np.deg2rad(np.arange(-10.0, 10.0, 0.2))
    el = np.deg2rad([-1.0, 0.0, 1.0])
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    pts = d * (10.0 / d[:, :1])  # the plane x = 10 m
    return pts, np.repeat(np.arange(3), len(az)), reflectance(np.degrees(a).ravel(),
                                                              np.degrees(e).ravel())


def _box_scan():
    """Five rings (elevation -2 to 2 deg, 0.2 deg steps) over a wall 10 m ahead, with a
    box 5 m ahead from azimuth 0 to 4 deg, up to elevation 0.5 deg."""
    az, el = np.meshgrid(np.deg2rad(np.arange(-10.0, 10.0, 0.2) + 0.1),
                         np.deg2rad(np.arange(-2.0, 2.5, 1.0)), indexing="xy")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    on_box = (az > 0) & (az < np.deg2rad(4.0)) & (el < np.deg2rad(0.5))
    pts = d * (np.where(on_box, 5.0, 10.0)[..., None] / d[..., :1])
    return pts.reshape(-1, 3), np.repeat(np.arange(5), az.shape[1])


class _Seen(Exception):
    pass


def _first_terms(monkeypatch, T0, frame, camera, **options):
    """The terms ``calibrate`` hands its first solve (which is skipped)."""
    from jaxfuse.calib import _pipeline

    seen = []

    def spy(T, terms, camera, **kw):
        seen.append(terms)
        raise _Seen

    monkeypatch.setattr(_pipeline, "refine", spy)
    with pytest.raises(_Seen):
        calib.calibrate(T0, [frame], camera, search_deg=0, **options)
    return seen[0]


def _stereo_term(frame):
    """The stereo objective over every point of a synthetic frame, Cauchy loss."""
    pts = jnp.asarray(frame.points)
    data = calib.StereoData(pts, jnp.ones(len(pts), bool),
                            jnp.asarray(calib.smooth_disparity(frame.disparity, 2.0)),
                            jnp.float32(FB))
    return calib.Term(calib.stereo_residuals, data, calib.Cauchy(1.0))


def _kitti_copy(kitti_root, tmp_path, T_cam_velo):
    """A KITTI folder whose calib holds the Tr_velo_to_cam that gives ``T_cam_velo``."""
    from jaxfuse.io import read_kitti_calib

    root = tmp_path / "kitti"
    for sub in ("image_2", "image_3", "velodyne"):
        (root / sub).mkdir(parents=True)
        for f in (kitti_root / sub).glob("000000.*"):
            (root / sub / f.name).symlink_to(f)
    (root / "calib").mkdir()
    src = kitti_root / "calib" / "000000.txt"
    c = read_kitti_calib(src)
    pre = c.T_cam_velo(2) @ np.linalg.inv(np.r_[c.Tr_velo_to_cam, [[0, 0, 0, 1]]])
    Tr = np.linalg.solve(pre, T_cam_velo)[:3]
    lines = [f"Tr_velo_to_cam: {' '.join(f'{v:.12e}' for v in Tr.ravel())}"
             if ln.startswith("Tr_velo_to_cam") else ln for ln in src.read_text().splitlines()]
    (root / "calib" / "000000.txt").write_text("\n".join(lines) + "\n")
    return root


class TestSampler:
    """The bilinear sampler and the robust losses."""

    def test_bilinear_matches_numpy_and_rejects_nan(self):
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
    def test_robust_residual_squares_to_rho(self, loss):
        r = jnp.linspace(-5, 5, 101)
        np.testing.assert_allclose(0.5 * loss.robust(r) ** 2, loss.rho(r), rtol=1e-4, atol=1e-6)
        g = jax.grad(lambda x: jnp.sum(loss.robust(x)))(jnp.zeros(3))
        np.testing.assert_allclose(g, 1.0, rtol=1e-5)

    def test_stage_loss_is_cauchy_or_geman_mcclure_in_one_pytree(self):
        # calibrate's stages switch to Geman-McClure last; one pytree structure for both
        # means one compile of the solver for all stages (two before)
        r = jnp.linspace(-5, 5, 101)
        for flag, ref in ((False, calib.Cauchy(0.7)), (True, calib.GemanMcClure(0.7))):
            loss = calib.CauchyOrGemanMcClure(0.7, flag)
            np.testing.assert_allclose(loss.rho(r), ref.rho(r), rtol=1e-6)
            np.testing.assert_allclose(jax.vmap(jax.grad(loss.robust))(r),
                                       jax.vmap(jax.grad(ref.robust))(r), rtol=1e-5, atol=1e-7)
        assert (jax.tree_util.tree_structure(calib.CauchyOrGemanMcClure(0.5, True))
                == jax.tree_util.tree_structure(calib.CauchyOrGemanMcClure(3.0, False)))



class TestObjectives:
    """The objectives: gradients, stereo residuals and the stereo bias."""

    def test_objective_gradients_match_finite_differences(self):
        frame, T = _synthetic_frame()
        T0 = jnp.asarray(_perturb(T, 1.0, 5.0, 0), jnp.float32)
        disp = calib.smooth_disparity(frame.disparity, 3.0)
        pts = jnp.asarray(frame.points)
        # Only points well inside the image, so that no point enters or leaves the valid
        # set within the finite-difference step (that would make the sum jump).
        uv = project(transform_points(T0, pts), CAMERA).uv
        central = jnp.asarray((np.abs(uv[:, 0] - CX) < 0.4 * W) & (np.abs(uv[:, 1] - CY) < 0.4 * H))
        stereo = calib.StereoData(pts, central, jnp.asarray(disp), jnp.float32(FB))
        edges = jnp.asarray(calib.lidar_edges(frame.points, frame.rings))
        uv_e = project(transform_points(T0, edges), CAMERA).uv
        central_e = (np.abs(uv_e[:, 0] - CX) < 0.4 * W) & (np.abs(uv_e[:, 1] - CY) < 0.4 * H)
        dist = calib.edge_distance(frame.image, sigma=3.0, max_distance=15.0)
        edge = calib.EdgeData(edges, jnp.asarray(central_e), jnp.asarray(dist))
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

    def test_mi_stddev_is_inf_where_the_hessian_is_not_positive(self):
        # BFGS can stop where -MI is flat or saddle-shaped along an axis; the inverse Hessian
        # then has a variance <= 0 there, which used to print as a sigma of exactly 0
        from jaxfuse.calib._refine import _mi_stddev

        cov = jnp.diag(jnp.asarray([4e-4, -1e-4, 0.0, 9e-6, 1e-6, 5.0], jnp.float32))
        on = jnp.asarray([1, 1, 1, 1, 1, 0], jnp.float32)
        np.testing.assert_allclose(np.asarray(_mi_stddev(cov, on)),
                                   [0.02, np.inf, np.inf, 0.003, 0.001, 0.0], rtol=1e-6)

    def test_stereo_residuals_vanish_at_truth_and_vmap_matches_loop(self):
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

    def test_stereo_bias_fit_matches_numpy_and_is_profiled_out(self):
        frame, T = _synthetic_frame()
        Tj = jnp.asarray(T, jnp.float32)
        data = _bias_data(frame, (0.4, 1.0))
        b = np.asarray(calib.stereo_bias(Tj, data, CAMERA))
        # numpy reference: Cauchy-reweighted least squares of the raw residuals on (1, x^2)
        raw = eqx_replace_bias(data, jnp.zeros(4, jnp.float32))
        r, v = calib.stereo_residuals(Tj, raw, CAMERA)
        uv = np.asarray(project(transform_points(Tj, data.points), CAMERA).uv)
        v = np.asarray(v)
        A = np.stack([np.ones(v.sum()), ((uv[v, 0] - CX) / F) ** 2], 1)
        rv, ref = np.asarray(r, np.float64)[v], np.zeros(2)
        for _ in range(3):
            w = 1 / (1 + ((rv - A @ ref) / 0.5) ** 2)
            ref = np.linalg.solve((A * w[:, None]).T @ A, (A * w[:, None]).T @ rv)
        np.testing.assert_allclose(b[[0, 2]], ref, atol=1e-3)
        np.testing.assert_allclose(b[[0, 2]], [-0.4, -1.0], atol=0.05)
        assert b[1] == 0 and b[3] == 0
        r_prof, v_prof = calib.stereo_residuals(Tj, data, CAMERA)
        assert float(jnp.median(jnp.abs(r_prof[v_prof]))) < 0.02 < float(jnp.median(jnp.abs(r[v])))
        # jit == eager, and the profiled residuals' gradient matches finite differences
        r_jit, _ = jax.jit(calib.stereo_residuals)(Tj, data, CAMERA)
        np.testing.assert_allclose(r_jit, r_prof, atol=1e-4)
        T0 = jnp.asarray(_perturb(T, 0.5, 3.0, 4), jnp.float32)
        smooth = eqx_replace_disparity(data, calib.smooth_disparity(np.asarray(data.disparity), 3.0))
        uv0 = project(transform_points(T0, data.points), CAMERA).uv
        central = (jnp.abs(uv0[:, 0] - CX) < 0.4 * W) & (jnp.abs(uv0[:, 1] - CY) < 0.4 * H)
        smooth = eqx_replace_mask(smooth, central)

        def f(d, data=smooth):
            r, v = calib.stereo_residuals(T0 @ se3_exp(d), data, CAMERA)
            return jnp.sum(jnp.where(v, calib.Cauchy(1.0).rho(r), 0.0))

        delta = jnp.asarray([0.01, -0.02, 0.01, 0.002, -0.003, 0.001], jnp.float32)
        _fd_check(f, delta)
        # the bias fit's weights held (calibrate's refinements): the same residuals, a
        # gradient near the exact one but not equal to it
        held = dataclasses.replace(smooth, hold_bias_weights=True)
        np.testing.assert_array_equal(calib.stereo_residuals(T0, held, CAMERA)[0],
                                      calib.stereo_residuals(T0, smooth, CAMERA)[0])
        g_exact, g_held = (np.asarray(jax.jit(jax.grad(f))(delta, data=d)) for d in (smooth, held))
        apart = np.linalg.norm(g_held - g_exact) / np.linalg.norm(g_exact)
        assert 1e-4 < apart < 0.2, apart

    def test_stereo_bias_no_longer_pulls_the_translation(self):
        # A disparity error like a rectification yaw (0.3 + 1.0 x^2 px) pulls a plain fit
        # off by centimetres; with the bias profiled out the translation comes back.
        # The default's stages (translation on the raw map only): a smoothed translation
        # stage lands 0.2-1.8 cm off depending on float summation order.
        frame, T = _synthetic_frame()
        x = (np.arange(W) - CX) / F
        biased = dataclasses.replace(
            frame, disparity=frame.disparity + (0.3 + 1.0 * x[None, :] ** 2).astype(np.float32))
        T0 = _perturb(T, 2.0, 10.0, 3)
        errs = {}
        for names in [(), ("offset", "column2")]:
            result = calib.calibrate(T0, [biased], CAMERA, objective="stereo",
                                     stages=SYNTH_STEREO_STAGES, stereo_bias=names,
                                         checks=calib.Checks(restarts=0, starts=0, windows=False))
            errs[names] = _errors(result.T_cam_lidar, T)
        assert errs[()][1] > 3.0, errs
        assert errs[("offset", "column2")][0] < 0.2 and errs[("offset", "column2")][1] < 1.5, errs
        with pytest.raises(ValueError, match="stereo_bias must name"):
            calib.calibrate(T0, [biased], CAMERA, objective="stereo", stereo_bias=("yaw",))



class TestEdges:
    """Lidar edges, image edges and the edge objective's data."""

    def test_lidar_edges_on_reflectance_steps(self):
        # a paint stripe at azimuth 0-2 deg on a wall with no depth edge: each step is marked
        # halfway between the returns either side of it, and (a strong step) one azimuth step
        # (0.2 deg) before and after; noise below the contrast is not
        pts, rings, refl = _wall_scan(lambda a, e: np.where((a > 0.05) & (a < 2.05), 0.9, 0.1)
                                      + 0.05 * np.sin(7.0 * a))
        assert len(calib.lidar_edges(pts, rings)) == 0
        found = calib.lidar_edges(pts, rings, intensity=refl)
        az = np.degrees(np.arctan2(found[:, 1], found[:, 0]))
        np.testing.assert_allclose(np.sort(az), np.repeat([-0.1, 0.1, 0.3, 1.9, 2.1, 2.3], 3),
                                   atol=1e-4)
        np.testing.assert_allclose(found[:, 0], 10.0, atol=1e-3)
        _, _, faint = _wall_scan(lambda a, e: np.where((a > 0.05) & (a < 2.05), 0.9, 0.7))
        assert len(calib.lidar_edges(pts, rings, intensity=faint)) == 0  # 0.2 of the 99th pct
        # a horizontal band (the upper two rings bright): marked between the rings, at
        # elevation -0.5 deg, where the contrast is over twice min_contrast
        _, _, band = _wall_scan(lambda a, e: np.where(e > -0.5, 0.9, 0.3))
        found = calib.lidar_edges(pts, rings, intensity=band)
        el = np.degrees(np.arctan2(found[:, 2], np.hypot(found[:, 0], found[:, 1])))
        assert len(found) == 100 and np.allclose(el, -0.5, atol=0.01), (len(found), el)
        assert len(calib.lidar_edges(pts, rings, intensity=band, across_rings=False)) == 0
        assert len(calib.lidar_edges(pts, rings, intensity=band, min_contrast=0.35)) == 0
        with pytest.raises(ValueError, match="intensity must have shape"):
            calib.lidar_edges(pts, rings, intensity=refl[:-1])
        with pytest.raises(ValueError, match="intensity contains NaN"):
            calib.lidar_edges(pts, rings, intensity=np.where(np.arange(len(refl)) == 7, np.nan, refl))
        assert len(calib.lidar_edges(pts, rings, intensity=np.zeros_like(refl))) == 0

    def test_edge_distance_keeps_the_edges_of_one_orientation(self):
        # a bright square: its left and right sides are upright edges, its top and bottom
        # level ones; each oriented map keeps only its own sides (the corners, diagonal,
        # stay in both), so the top's midpoint is 20 px from the nearest upright edge
        image = np.zeros((100, 100, 3), np.uint8)
        image[30:70, 30:70] = 200
        side, top = (50, 30), (30, 50)  # (row, column) on the left side / the top
        both = calib.edge_distance(image)
        upright = calib.edge_distance(image, orientation="upright")
        level = calib.edge_distance(image, orientation="level")
        assert max(both[side], both[top], upright[side], level[top]) <= 1.0
        assert upright[top] > 15.0 and level[side] > 15.0, (upright[top], level[side])
        np.testing.assert_array_equal(calib.edge_distance(image, orientation="level", angle_deg=0.0),
                                      both)
        with pytest.raises(ValueError, match="orientation must be"):
            calib.edge_distance(image, orientation="vertical")

    def test_edge_residuals_measure_each_point_on_its_channel(self):
        # a (H, W, 2) stack: each point reads the map its channel names, exactly as a term
        # on that map alone would; under jit and vmap over frames as well
        frame, T = _synthetic_frame()
        along, across = calib.lidar_edges(frame.points, frame.rings, split=True)
        maps = [calib.edge_distance(frame.image, sigma=2.0, orientation=o) for o in ("upright", "level")]
        assert np.abs(maps[0] - maps[1]).max() > 1.0
        T = jnp.asarray(T, jnp.float32)
        pts = jnp.asarray(np.concatenate([along, across]))
        channel = jnp.asarray(np.repeat([0, 1], [len(along), len(across)]), jnp.int32)
        mask = jnp.ones(len(pts), bool)
        data = calib.EdgeData(pts, mask, jnp.asarray(np.stack(maps, -1)), channel)
        residuals = jax.jit(calib.edge_residuals)
        r, v = residuals(T, data, CAMERA)
        for k, edge_pts in enumerate((along, across)):
            one = calib.EdgeData(jnp.asarray(edge_pts), jnp.ones(len(edge_pts), bool),
                                 jnp.asarray(maps[k]))
            r_k, v_k = residuals(T, one, CAMERA)
            np.testing.assert_allclose(r[channel == k], r_k, atol=1e-5)
            np.testing.assert_array_equal(v[channel == k], v_k)
        two = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), data)
        r2, _ = jax.jit(jax.vmap(calib.edge_residuals, in_axes=(None, 0, None)))(T, two, CAMERA)
        np.testing.assert_allclose(r2[1], r, atol=1e-5)
        with pytest.raises(ValueError, match="a channel per point"):
            calib.edge_residuals(T, calib.EdgeData(pts, mask, data.distance), CAMERA)
        with pytest.raises(ValueError, match="a channel per point"):
            calib.edge_residuals(T, calib.EdgeData(pts, mask, data.distance[..., 0], channel), CAMERA)

    def test_edge_data_is_the_calibrate_stage_term_of_one_frame(self):
        # the public one-frame helper packs exactly what a calibrate stage measures: each
        # kind of lidar edge on the distance map of its own image-edge orientation
        frame, T = _synthetic_frame()
        data = calib.edge_data(frame.points, frame.rings, frame.image, sigma=2.0, max_distance=11.0)
        along, across = calib.lidar_edges(frame.points, frame.rings, split=True)
        maps = [calib.edge_distance(frame.image, sigma=2.0, max_distance=11.0, orientation=o)
                for o in ("upright", "level")]
        assert len(along) > 0 and len(across) > 0 and bool(jnp.all(data.mask))
        np.testing.assert_allclose(data.points, np.concatenate([along, across]), atol=1e-6)
        np.testing.assert_array_equal(data.channel, np.repeat([0, 1], [len(along), len(across)]))
        np.testing.assert_array_equal(data.distance, np.stack(maps, -1))
        r, v = calib.edge_residuals(jnp.asarray(T, jnp.float32), data, CAMERA)
        r1, v1 = calib.edge_residuals(jnp.asarray(_perturb(T, 1.0, 0.0, 0), jnp.float32), data, CAMERA)
        assert int(jnp.sum(v)) > 0.8 * len(v)
        assert float(jnp.median(r[v])) < float(jnp.median(r1[v1]))

    def test_lidar_edges_split_along_and_across_rings(self):
        # the box's sides cut the three lower rings (edges along rings, at azimuth 0 and
        # 4 deg); its top lies between the 0 and 1 deg rings (edges across rings, between
        # its sides); all on the box, 5 m ahead
        pts, rings = _box_scan()
        along, across = calib.lidar_edges(pts, rings, split=True)
        az = np.degrees(np.arctan2(along[:, 1], along[:, 0]))
        assert len(along) == 6 and np.allclose(np.sort(az), [0.0] * 3 + [4.0] * 3, atol=1e-4), az
        el = np.degrees(np.arctan2(across[:, 2], np.hypot(across[:, 0], across[:, 1])))
        az = np.degrees(np.arctan2(across[:, 1], across[:, 0]))
        assert len(across) == 20 and np.allclose(el, 0.5, atol=0.01) and (az > 0).all() \
            and (az < 4).all(), (len(across), el, az)
        np.testing.assert_allclose(np.r_[along[:, 0], across[:, 0]], 5.0, atol=1e-3)
        np.testing.assert_array_equal(calib.lidar_edges(pts, rings), np.concatenate([along, across]))
        assert len(calib.lidar_edges(pts, rings, across_rings=False, split=True)[1]) == 0

    def test_lidar_edges_take_ring_neighbours_by_elevation_not_by_id(self):
        # Laser ids in firing order (a VLP-16's interleave) or a subset of rings (every
        # tenth id) find the same edges as ids in elevation order: neighbours are the
        # lasers above and below, not ids +-1
        pts, rings = _box_scan()
        expected = [e[np.lexsort(e.T[::-1])]
                    for e in calib.lidar_edges(pts, rings, split=True)]
        for ids in (np.array([3, 0, 4, 1, 2]), np.arange(5) * 10, np.arange(5)[::-1]):
            found = calib.lidar_edges(pts, ids[rings], split=True)
            for e, want in zip(found, expected):
                np.testing.assert_array_equal(e[np.lexsort(e.T[::-1])], want)

    def test_reflectance_edges_do_not_depend_on_which_way_ids_run(self):
        # A painted band on a wall, rings with jittered azimuths (as real lasers fire):
        # numbering the lasers bottom-up must pair the same returns across rings as
        # numbering them top-down (it did not when the ids' direction was kept)
        rows = []
        for k, e in enumerate(np.arange(-2.0, 2.5, 1.0)):
            jitter = np.random.default_rng(k).uniform(-0.06, 0.06, 100)
            az = np.deg2rad(np.arange(-10.0, 10.0, 0.2) + 0.1 + 0.07 * k + jitter)
            el = np.full_like(az, np.deg2rad(e))
            d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
            rows.append(d * (10.0 / d[:, :1]))
        pts, rings = np.concatenate(rows), np.repeat(np.arange(5), 100)
        el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
        paint = np.where((el > 0.5) & (np.abs(az) < 3), 1.0, 0.1)
        down, up = (calib.lidar_edges(pts, ids, intensity=paint, split=True)
                    for ids in (rings, 4 - rings))
        assert len(down[1]) > 0
        for a, b in zip(down, up):
            np.testing.assert_array_equal(a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])])

    def test_oriented_edges_hold_kitti_left_rotation_on_a_sub_scene(self, kitti_root):
        # KITTI left image only, its right two-thirds (parked cars and trees), seed 0 from
        # 2 deg / 10 cm: matching every lidar edge to every image edge ends 0.97 deg off
        # (edge_angle_deg=0; benchmarks/calib_eval.md); by orientation 0.52 deg. Translation
        # stays 12-13 cm off either way (this sub-scene's edge minimum)
        frame, camera, T_ref, _ = calib.from_kitti(kitti_root, 0, stereo=False)
        x0, width = calib.window_columns(camera.width, 2 / 3)["right"]
        frame, camera = calib.crop_columns(frame, camera, x0, width)
        result = calib.calibrate(_perturb(T_ref, 2.0, 10.0, 0), [frame], camera,
            checks=calib.Checks(restarts=0, starts=0, windows=False))
        rot, trans = _errors(result.T_cam_lidar, T_ref)
        assert rot < 0.7 and trans < 15.0, (rot, trans)

    def test_fill_disparity(self):
        disp = np.arange(60, dtype=np.float32).reshape(6, 10) + 1
        disp[2:4, 3:5] = np.nan
        filled, support = calib.fill_disparity(disp, margin=1)
        assert np.isfinite(filled).all()
        np.testing.assert_array_equal(filled[np.isfinite(disp)], disp[np.isfinite(disp)])
        assert filled[2, 3] > disp[1, 3] and filled[3, 4] < disp[4, 4]  # between its neighbours
        ref = np.ones_like(support)
        ref[1:5, 2:6] = False
        ref[[0, -1], :] = ref[:, [0, -1]] = True  # the image border is not a hole
        np.testing.assert_array_equal(support, ref & np.isfinite(disp))

    def test_reflectance_edges_pull_opencalib_translation_in(self, data_root):
        # one camera, edges objective, from 2 deg / 10 cm: the depth edges alone end about
        # 8 cm from the given calibration (benchmarks/calib_eval.md); with the lidar's
        # reflectance edges about 4 cm
        folder = data_root / "opencalib" / "auto_calib"
        if not folder.is_dir():
            pytest.skip("OpenCalib sample not found")
        frame, camera, T_ref, _ = calib.from_opencalib(folder)
        T0 = _perturb(T_ref, 2.0, 10.0, 0)
        fit = calib.calibrate(T0, [frame], camera)
        rot, trans = _errors(fit.T_cam_lidar, T_ref)
        assert fit.objective == "edges" and rot < 0.2 and trans < 6.0, (rot, trans)
        assert fit.trusted, fit.reasons
        # its PCD carries each point's time: the sweep's seam is checked, and closes
        motion = {c.name: c for c in fit.verdict.checks}["motion"]
        assert motion.passed and motion.value < 1.0, motion.message



class TestRefinement:
    """calibrate and refine: recovery, compiles, shapes, held axes, status."""

    @pytest.mark.parametrize("chunk", [64, 7])
    def test_rotation_search_finds_the_grid_minimum(self, chunk):
        """The grid search against numpy over the same 729 poses, whatever the batch
        (equal batches, the last pose repeated to fill them: the score is traced once),
        and with the best pose last: the padding's copies of it do not move the answer."""
        T0 = _perturb(np.eye(4), 1.0, 5.0, 0)
        steps = np.deg2rad(np.arange(-4, 5) * 0.75)
        grid = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
        rodrigues = [cv2.Rodrigues(w)[0] for w in grid]
        for target in (np.deg2rad([0.7, -1.6, 2.2]), grid[-1]):
            R_target = cv2.Rodrigues(target)[0]
            R_goal = jnp.asarray(T0[:3, :3] @ R_target, jnp.float32)
            # |R0 Rw - R0 Rt|^2 = |Rw - Rt|^2
            values = [np.sum((R - R_target) ** 2) for R in rodrigues]
            best = int(np.argmin(values))
            traces = []

            def score(T, R_goal=R_goal):
                traces.append(T.shape)
                return jnp.sum((T[:3, :3] - R_goal) ** 2)

            T, value = calib.search_rotation(T0, score, span_deg=3.0, step_deg=0.75,
                                             chunk=chunk)
            assert len(traces) == 1  # equal batches: no second program for a remainder
            expected = T0.copy()
            expected[:3, :3] = T0[:3, :3] @ rodrigues[best]
            np.testing.assert_allclose(np.asarray(T), expected, atol=1e-5)
            assert float(value) == pytest.approx(values[best], abs=1e-5)

    # Edges are quantised by the ring spacing (about 2.8 px here) and this scene has few of
    # them; the stereo map is exact.
    @pytest.mark.parametrize("objective, max_deg, max_cm", [("stereo", 0.2, 1.0), ("edges", 0.8, 8.0)])
    def test_recovers_known_perturbation_on_synthetic_scene(self, objective, max_deg, max_cm):
        frame, T = _synthetic_frame()
        T0 = _perturb(T, 2.0, 10.0, 3)
        stages = SYNTH_STEREO_STAGES if objective == "stereo" else SYNTH_STAGES
        # (the windows check is left out: two thirds of this small scene's image, with the
        # stereo bias profiled, leave its yaw to within 0.45 deg; see test_calib_verdict.py)
        fit = calib.calibrate(T0, [frame], CAMERA, objective=objective, stages=stages,
                              checks=calib.Checks(windows=False))
        result, used = fit.result, fit.objective
        assert fit.trusted, fit.reasons
        rot, trans = _errors(fit.T_cam_lidar, T)
        assert used == objective
        assert bool(calib.Status.refined(result.status)), calib.status_message(result.status)
        assert int(fit.status) == int(result.status)
        assert float(result.cost) < float(result.cost_initial)
        assert rot < max_deg and trans < max_cm, (rot, trans)
        assert np.all(np.asarray(result.stddev) > 0)
        np.testing.assert_allclose(np.asarray(T0) @ np.asarray(se3_exp(result.tangent)),
                                   result.T_cam_lidar, atol=1e-4)

    def test_later_starts_compile_nothing(self):
        # One compile serves every start: nothing calibrate jits is re-traced per call (a
        # fresh closure under jit recompiles on every call, 15-25 s on KITTI). That the
        # term lengths do not follow the start is test_kitti_starts_share_term_shapes.
        # Traces are counted, not compiles: a re-traced program that the test run's disk
        # cache serves compiles nothing, yet costs its tracing on every call.
        traces = []

        def listen(event, seconds, **kwargs):
            if event == "/jax/core/compile/jaxpr_trace_duration":
                traces.append(seconds)

        frame, T = _synthetic_frame()
        jax.monitoring.register_event_duration_secs_listener(listen)
        try:
            counts = []
            for seed in (0, 1):
                traces.clear()
                calib.calibrate(_perturb(T, 2.0, 10.0, seed), [frame], CAMERA,
                                objective="stereo+edges", stages=SYNTH_STEREO_STAGES,
                                checks=calib.Checks(restarts=1))  # one restart, every window
                counts.append(len(traces))
        finally:
            jax.monitoring.unregister_event_duration_listener(listen)
        assert counts[0] > 0 and counts[1:] == [0], counts

    def test_stereo_points_are_a_fixed_subset_of_one_length_at_every_start(self, monkeypatch):
        # Every start fits the same number of stereo points (one compile serves all), at
        # most stereo_points, chosen by a fixed rank: two starts share nearly all of them
        frame, T = _synthetic_frame()
        data, kept = [], []
        for seed, cap in ((0, 1500), (1, 1500), (0, 10**6)):
            d = _first_terms(monkeypatch, _perturb(T, 2.0, 10.0, seed), frame, CAMERA,
                             objective="stereo", stereo_points=cap)[0].data
            data.append(d)
            kept.append({tuple(p) for p in np.asarray(d.points[0])[np.asarray(d.mask[0])]})
        assert [d.mask.shape for d in data] == [(1, 2048), (1, 2048), (1, 16384)]
        assert len(kept[0]) == len(kept[1]) == 1500 and len(kept[2]) > 8192
        assert len(kept[0] & kept[1]) > 0.9 * 1500 and kept[0] <= kept[2]
        with pytest.raises(ValueError, match="stereo_points must be a positive integer"):
            calib.calibrate(T, [frame], CAMERA, objective="stereo", stereo_points=0)

    def test_kitti_starts_share_term_shapes(self, kitti_root, monkeypatch):
        # Before the stereo points were capped and lengths rounded to powers of two, seed 0
        # fitted 16384 stereo points and seed 1 12288: a second 15-25 s compile on KITTI
        frame, camera, T_ref, _ = calib.from_kitti(kitti_root, 0, stereo=True)
        shapes = {tuple(t.data.mask.shape for t in
                        _first_terms(monkeypatch, _perturb(T_ref, 2.0, 10.0, seed), frame, camera))
                  for seed in range(3)}
        assert shapes == {((1, 8192), (1, 4096))}, shapes

    def test_free_axes_stay_fixed_and_bad_options_raise(self):
        frame, T = _synthetic_frame()
        T0 = _perturb(T, 1.0, 5.0, 2)
        term = _stereo_term(frame)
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
        with pytest.raises(ValueError, match="edge_angle_deg must be within"):
            calib.calibrate(T0, [frame], CAMERA, edge_angle_deg=60.0)
        bad = dataclasses.replace(frame, intensity=np.full(len(frame.points), np.nan, np.float32))
        with pytest.raises(ValueError, match="frame 0: intensity must be"):
            calib.calibrate(T0, [bad], CAMERA)
        # accepted before: a non-rigid start (a non-rigid answer came back), an all-NaN
        # answer (edge_weight < 0, scale 0), deep errors (no stages, a dict, short times)
        scaled = T0.copy()
        scaled[:3, :3] *= 2
        short = dataclasses.replace(frame, time=np.zeros(3))
        untimed = dataclasses.replace(frame, time=np.full(len(frame.points), np.nan))
        for kwargs, match in (({"frames": [untimed]}, "frame 0: time holds "  # trusted before
                               f"{len(frame.points)} non-finite values"),
                              ({"T0": scaled}, "T0 must be a rigid transform"),
                              ({"edge_weight": -1.0}, "edge_weight must be >= 0"),
                              ({"stages": ()}, "stages must be a non-empty"),
                              ({"frames": [{}]}, "frame 0 must be a calib.CalibFrame"),
                              ({"frames": [short]}, r"frame 0: time must be \(")):
            args = {"T0": T0, "frames": [frame], **kwargs}
            with pytest.raises(ValueError, match=match):
                calib.calibrate(args.pop("T0"), args.pop("frames"), CAMERA, **args)
        with pytest.raises(ValueError, match="Stage scale must be > 0"):
            calib.Stage(smooth=1.0, scale=0.0)

    def test_degenerate_directions_are_held_at_the_start(self):
        frame, T = _synthetic_frame()
        T0 = _perturb(T, 1.0, 5.0, 2)
        term = _stereo_term(frame)
        free = calib.refine(T0, [term], CAMERA)
        assert np.all(np.asarray(free.held) == 0)
        # A threshold of 1 keeps only the best-observed direction: five of six are held.
        one = calib.refine(T0, [term], CAMERA, degenerate=1.0)
        np.testing.assert_allclose(np.sum(np.asarray(one.held)), 5.0, atol=1e-3)
        assert float(one.cost) < float(one.cost_initial)
        assert float(free.cost) < float(one.cost)

    def test_solver_stops_when_steps_in_a_row_fail_to_lower_the_cost(self):
        # optimistix's LM tests convergence on accepted steps only: where every step is
        # rejected (a robust, bilinearly sampled cost at its noise) it would go on to
        # max_steps. The default solver stops after 8 rejections in a row, with the
        # answer of the same solver whose patience is unbounded (optimistix's own LM).
        import lineax as lx
        from jaxfuse.calib._refine import _StallingLevenbergMarquardt

        frame, T = _synthetic_frame()
        data = calib.StereoData(jnp.asarray(frame.points), jnp.ones(len(frame.points), bool),
                                jnp.asarray(frame.disparity), jnp.float32(FB))
        terms = [calib.Term(calib.stereo_residuals, data, calib.GemanMcClure(0.5), outside=2.0)]
        T0 = _perturb(T, 1.0, 5.0, 0)
        plain = calib.refine(T0, terms, CAMERA, max_steps=100, solver=_StallingLevenbergMarquardt(
            1e-5, 1e-7, patience=1000, linear_solver=lx.Normal(lx.Cholesky())))
        stalled = calib.refine(T0, terms, CAMERA, max_steps=100)  # the default solver
        assert int(stalled.status) == calib.Status.OK
        # measured 23 steps against 55
        assert int(stalled.num_steps) < 0.6 * int(plain.num_steps), (stalled.num_steps, plain.num_steps)
        deg, cm = calib.pose_change(np.asarray(plain.T_cam_lidar), np.asarray(stalled.T_cam_lidar))
        assert deg < 0.01 and cm < 0.1, (deg, cm)  # measured 0.001 deg, 0.036 cm
        assert abs(float(stalled.cost) / float(plain.cost) - 1) < 1e-3

    def test_too_few_points_is_a_status_not_an_exception(self):
        frame, T = _synthetic_frame()
        pts = jnp.asarray(frame.points[:10] + np.array([0, 0, 500.0], np.float32))
        data = calib.StereoData(pts, jnp.ones(10, bool), jnp.asarray(frame.disparity), jnp.float32(FB))
        res = calib.refine(T, [calib.Term(calib.stereo_residuals, data)], CAMERA)
        assert int(res.status) == calib.Status.TOO_FEW_POINTS
        assert calib.status_message(res.status) == "TOO_FEW_POINTS (too few points)"


class TestFrames:
    """Adapters from recorded folders to calibration frames."""

    def test_kitti_frames_of_two_folders_share_one_rig(self, kitti_root, data_root):
        cropped = data_root / "kitti" / "object_fov" / "testing"
        if not (cropped / "calib" / "000002.txt").is_file():
            pytest.skip("no kitti/object_fov/testing/000002 in the shared data")
        seen = []
        frames, camera, T, first = calib.from_kitti_frames(
            [(kitti_root, "000000"), (cropped, "000002")],
            on_load=lambda i, n: seen.append((i, n)))
        one, cam1, T1, _ = calib.from_kitti(kitti_root, "000000")
        assert seen == [(0, 2), (1, 2)] and first.frame_id == "000000"
        assert frames[0].disparity is not None and frames[1].disparity is None  # left only
        np.testing.assert_array_equal(frames[0].points, one.points)
        np.testing.assert_array_equal(T, T1)
        assert (camera.width, camera.fx) == (cam1.width, cam1.fx)
        with pytest.raises(ValueError, match="no frames"):
            calib.from_kitti_frames([])


class TestCli:
    """jaxfuse calibrate on real folders and on bad input."""

    def test_cli_refines_perturbed_kitti_calibration(self, kitti_root, tmp_path, capsys):
        from jaxfuse.cli import main
        from jaxfuse.io import read_kitti_calib

        T_ref = read_kitti_calib(kitti_root / "calib" / "000000.txt").T_cam_velo(2)
        root = _kitti_copy(kitti_root, tmp_path, _perturb(T_ref, 1.0, 5.0, 0))
        out = tmp_path / "out" / "calib.txt"
        assert main(["calibrate", str(root), "--frame", "0", "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        assert "objective stereo+edges" in printed and "uncertainty" in printed
        assert "check restarts: ok" in printed and "trusted; wrote" in printed
        src, new = (root / "calib" / "000000.txt").read_text().splitlines(), out.read_text().splitlines()
        assert [a == b for a, b in zip(src, new)] == [not a.startswith("Tr_velo_to_cam") for a in src]
        rot, trans = _errors(read_kitti_calib(out).T_cam_velo(2), T_ref)
        # measured 0.026 deg, 4.9 cm: the stereo term's own minimum lies about 4 cm from
        # the given calibration on this frame (benchmarks/calib_eval.md)
        assert rot < 0.2 and trans < 7.0, (rot, trans)

    def test_cli_refines_a_raw_drive(self, data_root, kitti_root, tmp_path, capsys):
        """A KITTI raw drive (as recorded: calibration in its date folder) is refined like
        an object folder, and the answer is written as the drive's own
        calib_velo_to_cam.txt, R and T replaced."""
        from jaxfuse.cli import main
        from jaxfuse.io import read_kitti_raw_calib, write_kitti_raw_calib
        from reference.kitti_drive import raw_drive

        drive = raw_drive(data_root, tmp_path, 1)
        date = drive.parent
        cam, velo = date / "calib_cam_to_cam.txt", date / "calib_velo_to_cam.txt"
        T_ref = read_kitti_raw_calib(cam, velo).T_cam_velo(2)
        start = tmp_path / "start.txt"
        write_kitti_raw_calib(start, _perturb(T_ref, 1.0, 5.0, 0), cam, velo)
        velo.unlink()
        start.rename(velo)
        out = tmp_path / "out" / "calib_velo_to_cam.txt"
        assert main(["calibrate", str(drive), "--frame", "0", "--out", str(out)]) == 0
        assert "objective stereo+edges" in capsys.readouterr().out
        src, new = velo.read_text().splitlines(), out.read_text().splitlines()
        assert [a == b for a, b in zip(src, new)] == [not a.startswith(("R:", "T:")) for a in src]
        rot, trans = _errors(read_kitti_raw_calib(cam, out).T_cam_velo(2), T_ref)
        assert rot < 0.2 and trans < 7.0, (rot, trans)  # as the object folder's frame
        assert main(["calibrate", str(drive), "--frame", "3", "--out", str(out)]) == 2
        assert "no frame 0000000003" in capsys.readouterr().err
        for where, said in ((velo, "would overwrite the input"),  # refused before the solve
                            (drive / "calib.txt", "lies inside the input folder")):
            assert main(["calibrate", str(drive), "--frame", "0", "--out", str(where)]) == 2
            captured = capsys.readouterr()
            assert said in captured.err and "stage 1" not in captured.err, captured.err
        assert velo.read_text().splitlines() == src and not (drive / "calib.txt").exists()

    def test_cli_refines_opencalib_folder(self, data_root, tmp_path, capsys):
        """Mutual information from the given calibration: it barely moves (the start is as
        good as its answer) and its forward axis is flat (the MI Hessian's sigma is inf
        there), so the verdict does not stand behind it: exit 3, OUT written as asked (that
        OUT is not written unless asked: test_calib_verdict's tiled-image CLI test)."""
        from jaxfuse.cli import main
        from jaxfuse.io import read_opencalib_extrinsic

        folder = data_root / "opencalib" / "auto_calib"
        if not folder.is_dir():
            pytest.skip("OpenCalib sample not found")
        out = tmp_path / "extrinsic.json"
        args = ["calibrate", str(folder), "--out", str(out), "--objective", "mi"]
        assert main(args + ["--write-untrusted"]) == 3 and out.is_file()
        captured = capsys.readouterr()
        assert "objective mi" in captured.out and "check gain: FAILED" in captured.out
        assert "check lens: " in captured.out  # profiled on -MI
        ref = read_opencalib_extrinsic(next(folder.glob("*-extrinsic.json")))
        rot, trans = _errors(read_opencalib_extrinsic(out), ref)
        assert rot < 0.5 and trans < 10.0, (rot, trans)

    def test_opencalib_cloud_without_ring_field_gets_ids_from_elevation(self, data_root, tmp_path, capsys):
        """OpenCalib's manual_calib sample ships a PCD of x y z intensity only: the edge
        objective takes laser ids from the elevations and finds the same edges as with
        the sensor's ring field; the CLI refines such a folder."""
        from jaxfuse.cli import main
        from jaxfuse.io import read_opencalib_extrinsic, read_pcd

        folder = data_root / "opencalib" / "auto_calib"
        if not folder.is_dir():
            pytest.skip("OpenCalib sample not found")
        cloud = read_pcd(folder / "calib.pcd")
        bare = opencalib_with_cloud(folder, tmp_path / "no_ring", cloud.points,
                                    {"intensity": cloud.intensity})
        with_ids, _, T_ref, _ = calib.from_opencalib(folder)
        without, _, _, frame = calib.from_opencalib(bare)
        assert frame.ring is None
        edges = [np.unique(np.round(calib.lidar_edges(f.points, f.rings, intensity=f.intensity), 5),
                           axis=0) for f in (with_ids, without)]
        np.testing.assert_array_equal(edges[0], edges[1])
        out = tmp_path / "extrinsic.json"
        assert main(["calibrate", str(bare), "--out", str(out)]) == 0
        assert "objective edges" in capsys.readouterr().out
        rot, trans = _errors(read_opencalib_extrinsic(out), T_ref)
        assert rot < 0.2 and trans < 6.0, (rot, trans)

    def test_cli_bad_input_is_one_line(self, tmp_path, capsys):
        from jaxfuse.cli import main

        assert main(["calibrate", str(tmp_path / "missing"), "--out", str(tmp_path / "o.txt")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "folder not found" in err[0]
        assert main(["calibrate", str(tmp_path), "--out", str(tmp_path / "o.txt")]) == 2
        assert "neither a KITTI folder" in capsys.readouterr().err
        (tmp_path / "calib").mkdir()
        (tmp_path / "velodyne").mkdir()
        assert main(["calibrate", str(tmp_path), "--out", str(tmp_path / "o.txt")]) == 2
        assert "--frame" in capsys.readouterr().err
        assert main(["calibrate", str(tmp_path), "--out", str(tmp_path / "o.json")]) == 2
        assert "--out must end in .txt: the result is written as the input's own KITTI " \
            "calib text, got 'o.json'" in capsys.readouterr().err  # (it wrote KITTI text)
        assert main(["calibrate", str(tmp_path), "--scan-elevation", "0", "--objective",
                     "edges", "--out", str(tmp_path / "o.txt")]) == 2  # (it ran on edges)
        assert "objective edges does not use it" in capsys.readouterr().err
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "scan.pcd").write_text("")  # the layout of an OpenCalib folder
        for where, said in (("missing", "folder not found"), ("other", "an OpenCalib folder")):
            frame = f"{tmp_path / where}:000000"
            assert main(["calibrate", str(tmp_path), "--frame", frame, "--out",
                         str(tmp_path / "o.txt")]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and f"--frame {frame}: " in err[0] and said in err[0], err
        assert main(["calibrate", str(tmp_path), "--frame", "3", "--out", str(tmp_path / "o.txt")]) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
        assert len(err) == 1 and "not found" in err[0]
        assert not (tmp_path / "o.txt").exists()

    @pytest.mark.parametrize("key, index, delta", [("Tr_velo_to_cam", 3, 0.05),
                                                     ("P2", 0, 5.0), ("P3", 3, -2.0)])
    def test_cli_refuses_frames_with_different_calibrations(self, kitti_root, tmp_path, capsys,
                                                            key, index, delta):
        """KITTI object frames come from several recording days, each with its own
        calibration: refined together under the first frame's, the others would be wrong
        without a word, so the command refuses them."""
        from jaxfuse.cli import main

        root = tmp_path / "kitti"
        for sub in ("image_2", "image_3", "velodyne", "calib"):
            (root / sub).mkdir(parents=True)
            for f in (kitti_root / sub).glob("000000.*"):
                for fid in ("000000", "000001", "000002"):
                    (root / sub / f"{fid}{f.suffix}").symlink_to(f)
        other = root / "calib" / "000002.txt"
        lines = other.read_text().splitlines()
        other.unlink()
        for i, ln in enumerate(lines):
            if ln.startswith(key + ":"):
                name, values = ln.split(":", 1)
                v = [float(x) for x in values.split()]
                v[index] += delta
                lines[i] = f"{name}: " + " ".join(f"{x:.12e}" for x in v)
        other.write_text("\n".join(lines) + "\n")
        out = tmp_path / "calib.txt"
        args = ["calibrate", str(root), "--frame", "0", "--frame", "1", "--frame", "2",
                "--out", str(out)]
        assert main(args) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
        assert len(err) == 1 and "frame 000002: its calibration" in err[0], err
        assert "separate call" in err[0] and not out.exists()

    def test_cli_rotation_only_keeps_the_translation(self, kitti_root, tmp_path, capsys):
        from jaxfuse.cli import main
        from jaxfuse.io import read_kitti_calib

        T_ref = read_kitti_calib(kitti_root / "calib" / "000000.txt").T_cam_velo(2)
        T_start = _perturb(T_ref, 1.0, 0.0, 1)
        root = _kitti_copy(kitti_root, tmp_path, T_start)
        out = tmp_path / "calib.txt"
        assert main(["calibrate", str(root), "--frame", "0", "--out", str(out),
                     "--rotation-only"]) == 0
        T_out = read_kitti_calib(out).T_cam_velo(2)
        # T = T0 @ exp(delta) with a rotation-only delta turns about the lidar origin, so the
        # translation column is the start's (up to the calib file's printed precision).
        np.testing.assert_allclose(T_out[:3, 3], T_start[:3, 3], atol=1e-5)
        rot, _ = _errors(T_out, T_ref)
        rot_start, _ = _errors(T_start, T_ref)
        assert rot < 0.5 * rot_start, (rot, rot_start)  # measured: 1.00 -> 0.20 deg

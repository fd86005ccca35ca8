"""jaxfuse.planar kernels against the numpy reference, under jit and vmap, with
gradients, degenerate cases and bad input (small synthetic scenes: fast)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _checks import finite_differences
from reference import planar_numpy as ref
from jaxfuse import PinholeCamera
from jaxfuse import geometry as g
from jaxfuse import planar as P

W, H = 96, 64
CAM = PinholeCamera(fx=80.0, fy=80.0, cx=47.5, cy=31.5, width=W, height=H)
CAM_TUPLE = (80.0, 80.0, 47.5, 31.5)


_correct = jax.jit(P.correct_depth, static_argnames=("method",))
_plain = jax.jit(functools.partial(P.correct_depth, fallback=False))  # robust, unguarded
_sequence = jax.jit(functools.partial(P.correct_sequence, camera=CAM),
                    static_argnames=("pooled", "fallback"))
_fit = jax.jit(P.fit_depth_error, static_argnames=("model", "loss", "iterations", "min_pairs",
                                                  "fallback"))


def true_depth_of_column(u):
    """Vertical structures: depth (m) as a smooth function of the image column (at
    most about 1 % per pixel: smooth enough for the robust matcher's edge gate)."""
    return 6.0 + 2.0 * np.sin(u / 30.0) + 0.02 * u


def scene(*, disparity_offset=0.0, baseline_scale=1.0, n_scan=150, seed=0, fb=40.0):
    """True depth map (H, W), distorted "stereo" depth, and a scan on row cy in the
    camera frame lying on the true surface (beyond the image too: half in view)."""
    u = np.arange(W, dtype=np.float64)
    z = np.tile(true_depth_of_column(u), (H, 1))
    # stereo: disparity f·B/Z shifted by an offset, depth with a wrong baseline
    stereo = baseline_scale * fb / (fb / z + disparity_offset)
    rng = np.random.default_rng(seed)
    us = np.sort(rng.uniform(-W / 2, 1.5 * W, n_scan))
    zs = true_depth_of_column(us)
    xs = (us - CAM_TUPLE[2]) / CAM_TUPLE[0] * zs
    scan = np.stack([xs, np.zeros_like(xs), zs], axis=1)
    return z.astype(np.float32), stereo.astype(np.float32), scan.astype(np.float32)


def _outlier_blobs(stereo, n=4, size=8, seed=1):
    """Blobs of wrong depth (10-25 % off, as block matching makes them), every other
    one across the scan row: their insides pass the matcher's edge gate and its 30 %
    gate, so only the robust loss can reject them."""
    rng = np.random.default_rng(seed)
    out = stereo.copy()
    for i in range(n):
        r = int(CAM_TUPLE[3]) - size // 2 if i % 2 else int(rng.integers(0, H - size))
        c = int(rng.integers(0, W - size))
        out[r:r + size, c:c + size] *= rng.choice([0.8, 1.2]) * rng.uniform(0.95, 1.05)
    return out


# ------------------------------------------------------------------------ fit


class TestFit:
    def _pairs(self, n=300, seed=0):
        rng = np.random.default_rng(seed)
        z = rng.uniform(3.0, 40.0, n)
        d = 1.0 / (1.0 / z * 1.04 - 0.002) + rng.normal(0, 0.01, n)  # D from Z
        return d.astype(np.float32), z.astype(np.float32)

    def test_affine_inverse_recovers_and_matches_numpy(self):
        d, z = self._pairs()
        d_out = d.copy()
        d_out[::10] *= 1.5  # 10 % gross outliers
        mask = np.ones(len(d), bool)
        fit = _fit(jnp.asarray(d_out), jnp.asarray(z), jnp.asarray(mask))
        assert int(fit.status) == P.Status.OK and int(fit.n_pairs) == len(d)
        # truth: 1/Z = (1/D + 0.002) / 1.04
        np.testing.assert_allclose(np.asarray(fit.coeffs), [1 / 1.04, 0.002 / 1.04], rtol=0.01,
                                   atol=2e-4)
        a, status, _ = ref.fit(d_out.astype(np.float64), z.astype(np.float64), mask)
        assert status == 0
        np.testing.assert_allclose(np.asarray(fit.coeffs), a, rtol=2e-3, atol=1e-5)

    def test_least_squares_quadratic_is_polyfit(self):
        rng = np.random.default_rng(3)
        d = rng.uniform(2, 30, 200).astype(np.float32)
        z = (0.003 * d**2 + 0.9 * d + 0.4 + rng.normal(0, 0.2, 200)).astype(np.float32)
        mask = rng.random(200) > 0.2
        fit = _fit(jnp.asarray(d), jnp.asarray(z), jnp.asarray(mask),
                                model=P.QuadraticDepth(), loss=P.LeastSquares(), iterations=1)
        expect = np.polyfit(d[mask].astype(np.float64), z[mask].astype(np.float64), 2)
        np.testing.assert_allclose(np.asarray(fit.coeffs), expect, rtol=2e-3, atol=2e-3)

    @pytest.mark.parametrize("planar_loss, calib_loss", [
        (P.Huber(1.345), "Huber"), (P.Cauchy(2.3849), "Cauchy"), (P.LeastSquares(), "L2")])
    def test_irls_weight_is_the_loss_derivative_and_calib_agrees(self, planar_loss, calib_loss):
        from jaxfuse import calib

        u = jnp.linspace(-9.0, 9.0, 181)
        grad = jax.vmap(jax.grad(planar_loss.rho))(u)
        nonzero = jnp.abs(u) > 1e-3
        np.testing.assert_allclose(np.asarray(planar_loss.weight(u))[nonzero],
                                   np.asarray(grad / u)[nonzero], rtol=1e-5)
        scale = getattr(planar_loss, "k", getattr(planar_loss, "c", None))
        same = getattr(calib, calib_loss)(*(() if scale is None else (scale,)))
        np.testing.assert_allclose(np.asarray(same.rho(u)), np.asarray(planar_loss.rho(u)),
                                   rtol=1e-6)

    @pytest.mark.parametrize("loss", [P.Cauchy(), P.Huber(), P.LeastSquares()])
    def test_losses_exact_data(self, loss):
        d, z = self._pairs()
        z_exact = (1.0 / (1.0 / d.astype(np.float64) * 0.97 + 0.001)).astype(np.float32)
        fit = _fit(jnp.asarray(d), jnp.asarray(z_exact), jnp.ones(len(d), bool),
                                loss=loss)
        np.testing.assert_allclose(np.asarray(fit.coeffs), [0.97, 0.001], rtol=1e-3, atol=1e-5)

    def test_offset_model(self):
        d, z = self._pairs()
        z_exact = 1.0 / (1.0 / d.astype(np.float64) + 0.003)
        fit = _fit(jnp.asarray(d), jnp.asarray(z_exact, jnp.float32),
                                jnp.ones(len(d), bool), model=P.InverseDepthOffset())
        np.testing.assert_allclose(np.asarray(fit.coeffs), [0.003], rtol=1e-3)
        a, status, _ = ref.fit(d.astype(np.float64), z_exact, np.ones(len(d), bool),
                               model="inverse_offset")
        np.testing.assert_allclose(np.asarray(fit.coeffs), a, rtol=1e-3)

    def test_column_model_matches_numpy_and_needs_columns(self):
        d, z = self._pairs()
        x = np.random.default_rng(3).uniform(-0.8, 0.8, len(d)).astype(np.float32)
        z_exact = 1.0 / (1.02 / d.astype(np.float64) - 0.001 + 0.004 * x.astype(np.float64) ** 2)
        fit = _fit(jnp.asarray(d), jnp.asarray(z_exact, jnp.float32), jnp.ones(len(d), bool),
                   column=jnp.asarray(x), model=P.AffineInverseDepthColumn())
        np.testing.assert_allclose(np.asarray(fit.coeffs), [1.02, -0.001, 0.004], rtol=1e-3,
                                   atol=2e-6)
        a, status, _ = ref.fit(d.astype(np.float64), z_exact, np.ones(len(d), bool),
                               column=x.astype(np.float64), model="affine_inverse_column")
        np.testing.assert_allclose(np.asarray(fit.coeffs), a, rtol=1e-3, atol=2e-6)
        with pytest.raises(ValueError, match="column="):
            P.fit_depth_error(jnp.asarray(d), jnp.asarray(z), jnp.ones(len(d), bool),
                              model=P.AffineInverseDepthColumn())
        with pytest.raises(ValueError, match=r"no pairs to fit \(N = 0\)"):  # numpy's words
            P.fit_depth_error(jnp.zeros(0), jnp.zeros(0), jnp.zeros(0, bool))
        lists = P.fit_depth_error(d.tolist(), z.tolist(), [True] * len(d))  # AttributeError
        np.testing.assert_allclose(lists.coeffs, P.fit_depth_error(
            jnp.asarray(d), jnp.asarray(z), jnp.ones(len(d), bool)).coeffs)
        with pytest.raises(ValueError, match="camera"):
            P.apply_correction(jnp.ones((H, W)), fit)
        # the column term is applied per image column (from the camera, or column=)
        out = np.asarray(P.apply_correction(jnp.full((H, W), 10.0), fit, camera=CAM))
        xs = (np.arange(W) - CAM_TUPLE[2]) / CAM_TUPLE[0]
        np.testing.assert_allclose(out, np.tile(1 / (0.102 - 0.001 + 0.004 * xs**2), (H, 1)),
                                   rtol=1e-4)
        np.testing.assert_allclose(np.asarray(fit(jnp.full(3, 10.0), column=0.0)),
                                   1 / (0.102 - 0.001), rtol=1e-4)

    def test_too_few_pairs_leaves_depth_unchanged(self):
        d, z = self._pairs(n=50)
        mask = np.zeros(50, bool)
        mask[:2] = True  # fewer than 3
        for model, min_pairs in [(P.AffineInverseDepth(), 20), (P.QuadraticDepth(), 3)]:
            fit = _fit(jnp.asarray(d), jnp.asarray(z), jnp.asarray(mask),
                                    model=model, min_pairs=min_pairs)
            assert int(fit.status) == P.Status.TOO_FEW_PAIRS
            np.testing.assert_array_equal(np.asarray(fit.coeffs), np.asarray(model.identity()))
            depth = jnp.asarray([[1.0, np.nan], [5.0, -1.0], [999.0, 1000.0]])
            out = np.asarray(P.apply_correction(depth, fit))
            np.testing.assert_array_equal(out, [[1.0, np.nan], [5.0, np.nan], [999.0, np.nan]])
            out = np.asarray(P.apply_correction(depth, fit, max_depth=5.0))
            np.testing.assert_array_equal(out, [[1.0, np.nan], [np.nan] * 2, [np.nan] * 2])

    def test_repeated_depth_fixes_the_scale(self):
        # one depth determines an offset, not a slope: alpha is held at 1
        d = np.full(40, 7.0, np.float32)
        z = np.full(40, 7.5, np.float32)
        fit = _fit(jnp.asarray(d), jnp.asarray(z), jnp.ones(40, bool))
        assert int(fit.status) == P.Status.SCALE_FIXED
        np.testing.assert_allclose(np.asarray(fit.coeffs), [1.0, 1 / 7.5 - 1 / 7], rtol=1e-4)
        a, status, _ = ref.fit(d.astype(np.float64), z.astype(np.float64), np.ones(40, bool))
        assert status == P.Status.SCALE_FIXED
        np.testing.assert_allclose(np.asarray(fit.coeffs), a, rtol=1e-4)
        # without the fallback the full model is singular: unchanged
        plain = _fit(jnp.asarray(d), jnp.asarray(z), jnp.ones(40, bool), fallback=False)
        assert int(plain.status) == P.Status.ILL_CONDITIONED
        np.testing.assert_array_equal(np.asarray(plain.coeffs), [1.0, 0.0])
        # the one-parameter model is determined by a single depth
        fit1 = _fit(jnp.asarray(d), jnp.asarray(z), jnp.ones(40, bool),
                    model=P.InverseDepthOffset())
        assert int(fit1.status) == P.Status.OK

    @staticmethod
    def _guard_pairs(depth_range, column_range, n=300, seed=4):
        """Pairs of a disparity offset (1/Z = 1/D + 0.002) with stereo noise."""
        rng = np.random.default_rng(seed)
        z = rng.uniform(*depth_range, n)
        x = rng.uniform(*column_range, n)
        d = 1.0 / (1.0 / z - 0.002 + rng.normal(0, 5e-4, n))
        return d.astype(np.float32), z.astype(np.float32), x.astype(np.float32)

    @pytest.mark.parametrize("depth_range,column_range,status", [
        ((19.5, 20.5), (-0.6, 0.6), P.Status.SCALE_FIXED),  # narrow depth range
        ((5.0, 40.0), (0.30, 0.33), P.Status.COLUMN_DROPPED),  # one narrow column band
        ((19.5, 20.5), (0.30, 0.33), P.Status.OFFSET_ONLY),  # both
        ((5.0, 40.0), (-0.6, 0.6), P.Status.OK),  # both determined
    ])
    def test_guard_reduces_poorly_determined_model(self, depth_range, column_range, status):
        d, z, x = self._guard_pairs(depth_range, column_range)
        mask = np.ones(len(d), bool)
        args = (jnp.asarray(d), jnp.asarray(z), jnp.asarray(mask))
        model = P.AffineInverseDepthColumn()
        fit = _fit(*args, column=jnp.asarray(x), model=model)
        assert int(fit.status) == status
        a, st, _ = ref.fit(d.astype(np.float64), z.astype(np.float64), mask,
                           column=x.astype(np.float64), model="affine_inverse_column")
        assert st == status
        np.testing.assert_allclose(np.asarray(fit.coeffs), a, rtol=2e-3, atol=2e-5)
        alpha, beta, gamma = np.asarray(fit.coeffs)
        if status in (P.Status.SCALE_FIXED, P.Status.OFFSET_ONLY):
            assert alpha == 1.0
        if status in (P.Status.COLUMN_DROPPED, P.Status.OFFSET_ONLY):
            assert gamma == 0.0
        # the guarded fit extrapolates: near pixels (4 m, below every depth range) at the
        # image centre (x^2 = 0, outside the band's x^2 of 0.09-0.11) are corrected. Inside
        # the band the unguarded column term does no harm (on COLUMN_DROPPED the two
        # errors there differ by 0.3 %, float rounding), so that is not where to look;
        # at the centre it is 13 times the guarded error.
        near = jnp.full(3, 4.0)
        truth = 1.0 / (1.0 / 4.0 + 0.002)
        plain = _fit(*args, column=jnp.asarray(x), model=model, fallback=False)
        err = abs(float(fit(near, column=0.0)[0]) - truth)
        assert err < 0.01
        if status != P.Status.OK:
            plain_err = abs(float(plain(near, column=0.0)[0]) - truth)
            assert plain_err > 5 * err, (plain_err, err)

    def test_no_gain_leaves_depth_unchanged(self):
        # stereo without a systematic error: a fit only follows the noise
        rng = np.random.default_rng(5)
        z = rng.uniform(5, 40, 300)
        d = (1.0 / (1.0 / z + rng.normal(0, 5e-4, 300))).astype(np.float32)
        x = rng.uniform(-0.6, 0.6, 300).astype(np.float32)
        mask = np.ones(300, bool)
        fit = _fit(jnp.asarray(d), jnp.asarray(z, jnp.float32), jnp.asarray(mask),
                   column=jnp.asarray(x), model=P.AffineInverseDepthColumn())
        assert int(fit.status) == P.Status.NO_GAIN
        np.testing.assert_array_equal(np.asarray(fit.coeffs), [1.0, 0.0, 0.0])
        depth = jnp.asarray(d[:12].reshape(3, 4))
        np.testing.assert_array_equal(np.asarray(fit(depth, column=0.1)), np.asarray(depth))
        _, status, _ = ref.fit(d.astype(np.float64), z, mask, column=x.astype(np.float64),
                               model="affine_inverse_column")
        assert status == P.Status.NO_GAIN
        # a real offset is worth its parameters
        shifted = (1.0 / (1.0 / d.astype(np.float64) - 0.002)).astype(np.float32)
        fit2 = _fit(jnp.asarray(shifted), jnp.asarray(z, jnp.float32), jnp.asarray(mask),
                    column=jnp.asarray(x), model=P.AffineInverseDepthColumn())
        assert int(fit2.status) == P.Status.OK

    def test_offset_start_resists_leverage_outliers(self):
        # a disparity offset over a narrow far band plus a few near pairs off by 12 %
        # (stereo at a depth edge): weights from "no correction" let the near pairs in
        # (alpha 0.96, beta -0.0002 in the numpy reference without the offset start);
        # the first solve fits the offset alone, which sees them as outliers
        rng = np.random.default_rng(6)
        z = np.concatenate([rng.uniform(14, 22, 200), rng.uniform(9.4, 9.6, 12)])
        d = 1.0 / (1.0 / z + 0.0026 + rng.normal(0, 3e-4, 212))
        d[200:] = z[200:] * 0.88
        x = rng.uniform(-0.6, 0.15, 212)
        d, z, x = (a.astype(np.float32) for a in (d, z, x))
        fit = _fit(jnp.asarray(d), jnp.asarray(z), jnp.ones(212, bool),
                   column=jnp.asarray(x), model=P.AffineInverseDepthColumn())
        a, _, _ = ref.fit(d.astype(np.float64), z.astype(np.float64), np.ones(212, bool),
                          column=x.astype(np.float64), model="affine_inverse_column")
        np.testing.assert_allclose(np.asarray(fit.coeffs), a, rtol=2e-3, atol=2e-5)
        alpha, beta, _ = np.asarray(fit.coeffs)
        assert abs(alpha - 1) < 0.01 and abs(beta + 0.0026) < 3e-4


# ------------------------------------------------------------------------ scan + match


class TestScan:
    def test_polar_and_to_camera(self):
        angles = jnp.array([0.0, np.pi / 2, 1.0, 0.3])
        ranges = jnp.array([2.0, 3.0, np.nan, -1.0])
        pts, ok = P.scan_from_polar(angles, ranges)
        np.testing.assert_allclose(np.asarray(pts[:2]), [[2, 0, 0], [0, 3, 0]], atol=1e-6)
        np.testing.assert_array_equal(np.asarray(ok), [True, True, False, False])
        # lidar x forward, y left, z up -> camera x right, y down, z forward, 0.3 m above
        T = np.array([[0, -1, 0, 0], [0, 0, -1, -0.3], [1, 0, 0, 0], [0, 0, 0, 1]], float)
        scan = P.scan_to_camera(pts, ok, jnp.asarray(T))
        np.testing.assert_allclose(np.asarray(scan.points[0]), [0, -0.3, 2], atol=1e-6)
        np.testing.assert_allclose(np.asarray(scan.plane.normal), [0, -1, 0], atol=1e-6)
        np.testing.assert_allclose(float(scan.plane.offset), 0.3, atol=1e-6)
        fitted = P.fit_plane(scan.points[:2], jnp.array([True, True]))  # 2 points: a line
        assert np.isfinite(np.asarray(fitted.normal)).all()

    def test_slice(self):
        pts = jnp.asarray([[[0, -0.05, 3], [0, 0.5, 3]]], jnp.float32)
        plane = P.LidarPlane(jnp.array([0.0, -1.0, 0.0]), jnp.array(0.0))
        m = P.slice_cloud(pts, jnp.array([[True, True]]), plane, band=0.1)
        np.testing.assert_array_equal(np.asarray(m), [[True, False]])

    def test_bad_scan_input(self):
        depth = jnp.ones((H, W))
        with pytest.raises(ValueError, match=r"\(N, 3\)"):
            P.correct_depth(depth, CAM, jnp.ones((5, 2)), jnp.ones(5, bool))
        with pytest.raises(ValueError, match="boolean"):
            P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5))
        with pytest.raises(ValueError, match=r"\(5,\)"):
            P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(4, bool))
        with pytest.raises(ValueError, match="camera"):
            P.correct_depth(jnp.ones((H, W + 1)), CAM, jnp.ones((5, 3)), jnp.ones(5, bool))
        with pytest.raises(ValueError, match="method must be one of"):
            P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool), method="fast")
        with pytest.raises(ValueError, match=r"\(4, 4\)"):
            P.scan_to_camera(jnp.ones((5, 3)), jnp.ones(5, bool), jnp.eye(3))
        with pytest.raises(ValueError, match="holds no points"):  # was XLA's "modulo by zero"
            P.correct_depth(depth, CAM, jnp.ones((0, 3)), jnp.ones(0, bool))
        # accepted before: a bool depth (NaN came out), an int scan; a camera of the wrong
        # type was an AttributeError
        for call, match in (
                (lambda: P.correct_depth(depth > 0, CAM, jnp.ones((5, 3)), jnp.ones(5, bool)),
                 "depth must be a floating-point"),
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3), int), jnp.ones(5, bool)),
                 "scan points must be a floating-point"),
                (lambda: P.correct_depth(depth, "cam", jnp.ones((5, 3)), jnp.ones(5, bool)),
                 "camera must be a jaxfuse.PinholeCamera"),
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool),
                                         min_pairs=-5), "min_pairs must be an int >= 1"),
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool),
                                         iterations=2.5), "iterations must be an int"),
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool),
                                         loss="cauchy"), "loss must be a jaxfuse.planar"),
                # a model, matcher or plane given as a string (AttributeError, "'str' object
                # is not callable", and a plane the robust matcher ignored)
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool),
                                         model="quadratic"), "model must be a jaxfuse.planar"),
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool),
                                         matcher="window"), "matcher must be a jaxfuse.planar"),
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool),
                                         matcher=P.WindowMatcher), "matcher must be"),
                (lambda: P.correct_depth(depth, CAM, jnp.ones((5, 3)), jnp.ones(5, bool),
                                         plane="xy"), "plane must be a jaxfuse.planar.LidarPlane"),
                (lambda: P.correct_sequence(depth[None], CAM, jnp.ones((1, 5, 3)),
                                            jnp.ones((1, 5), bool), pooled=True,
                                            matcher="window"), "matcher must be")):
            with pytest.raises(ValueError, match=match):
                call()


class TestMatch:
    def test_sample_depth_vs_numpy(self):
        rng = np.random.default_rng(0)
        depth = rng.uniform(2, 20, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.1] = np.nan
        uv = rng.uniform(-2, W + 1, (500, 2)).astype(np.float32)
        uv[:, 1] = rng.uniform(-2, H + 1, 500)
        d, ok = P.sample_depth(jnp.asarray(depth), jnp.asarray(uv))
        d_ref, ok_ref = ref.sample_depth(depth.astype(np.float64), uv.astype(np.float64))
        np.testing.assert_array_equal(np.asarray(ok), ok_ref)
        np.testing.assert_allclose(np.asarray(d)[ok_ref], d_ref[ok_ref], rtol=1e-4)
        # exact at pixel centres, the last row and column included
        depth[:6, :6] = 5.0 + np.arange(36, dtype=np.float32).reshape(6, 6)
        depth[-2:, -2:] = [[7.0, 8.0], [9.0, 10.0]]
        centres = jnp.array([[3.0, 4.0], [W - 1.0, H - 1.0], [W - 1.0, H - 2.0]])
        d0, ok0 = P.sample_depth(jnp.asarray(depth), centres)
        assert np.asarray(ok0).all()
        np.testing.assert_allclose(np.asarray(d0), [depth[4, 3], 10.0, 8.0], rtol=1e-6)
        _, out = P.sample_depth(jnp.asarray(depth), jnp.array([[W - 0.99, 1.0], [1.0, -0.01]]))
        assert not np.asarray(out).any()

    def test_projection_matcher_vs_numpy(self):
        _, stereo, scan = scene(disparity_offset=0.5)
        m = jax.jit(P.ProjectionMatcher())(jnp.asarray(stereo), CAM, jnp.asarray(scan),
                                           jnp.ones(len(scan), bool))
        d, z, matched = ref.projection_match(stereo.astype(np.float64), CAM_TUPLE,
                                             scan.astype(np.float64), np.ones(len(scan), bool))
        np.testing.assert_array_equal(np.asarray(m.matched), matched)
        assert 0.3 * len(scan) < matched.sum() < 0.8 * len(scan)  # about half in view
        np.testing.assert_allclose(np.asarray(m.camera_depth)[matched], d[matched], rtol=1e-4)

    def test_edge_gate_drops_pairs_at_stereo_depth_edges(self):
        # a box at 3 m (columns 40-59) before a wall at 8 m: pairs whose 5x5 stereo
        # window straddles a side are dropped (their depth mixes two surfaces)
        box = np.full((H, W), 8.0, np.float32)
        box[:, 40:60] = 3.0
        u = np.linspace(-10, W + 10, 300)
        z = np.where((u >= 39.5) & (u < 59.5), 3.0, 8.0)
        scan = np.stack([(u - CAM_TUPLE[2]) / CAM_TUPLE[0] * z, np.zeros_like(z), z], axis=1)
        scan = scan.astype(np.float32)
        proj = g.project(jnp.asarray(scan), CAM)
        ratio = P.local_depth_ratio(jnp.asarray(box), proj.uv)
        np.testing.assert_allclose(np.asarray(ratio), ref.local_depth_ratio(
            box.astype(np.float64), np.asarray(proj.uv, np.float64)), rtol=1e-6)
        valid = jnp.ones(len(scan), bool)
        gated = np.asarray(P.ProjectionMatcher()(jnp.asarray(box), CAM, jnp.asarray(scan),
                                                 valid).matched)
        plain = np.asarray(P.ProjectionMatcher(max_edge=None)(jnp.asarray(box), CAM,
                                                              jnp.asarray(scan), valid).matched)
        c = np.rint(np.asarray(proj.uv[:, 0]))  # window straddles a side: c in 38-41, 58-61
        near_edge = ((c >= 38) & (c <= 41)) | ((c >= 58) & (c <= 61))
        assert (plain & near_edge).sum() >= 10 and not gated[near_edge].any()
        # a window that leaves the image counts as an edge (as NaN padding would)
        border = (c < 2) | (c > W - 3)
        assert (plain & border).any() and not gated[border].any()
        np.testing.assert_array_equal(gated[~near_edge & ~border], plain[~near_edge & ~border])
        _, _, matched = ref.projection_match(box.astype(np.float64), CAM_TUPLE,
                                             scan.astype(np.float64), np.ones(len(scan), bool))
        np.testing.assert_array_equal(gated, matched)

    def test_window_matcher_vs_numpy_and_brute_force(self):
        _, stereo, scan = scene(disparity_offset=0.5)
        valid = np.ones(len(scan), bool)
        valid[::7] = False
        m = jax.jit(P.WindowMatcher(fill=False))(jnp.asarray(stereo), CAM, jnp.asarray(scan),
                                                 jnp.asarray(valid))
        cx, cz, matched = ref.window_match(stereo.astype(np.float64), CAM_TUPLE,
                                           scan.astype(np.float64), valid)
        np.testing.assert_array_equal(np.asarray(m.matched), matched)
        np.testing.assert_allclose(np.asarray(m.camera_depth)[matched], cz[matched], rtol=1e-4)
        # brute force: smallest distance among all slice points in the window
        cloud, cvalid = ref.unproject(stereo.astype(np.float64), *CAM_TUPLE)
        n, off = ref.fit_plane(scan.astype(np.float64), valid)
        sl = cloud[cvalid & (np.abs(cloud @ n - off) <= 0.1)]
        step = ref.angular_step(scan.astype(np.float64), valid)
        for i in np.flatnonzero(matched)[:40]:
            a, b = scan[i, 0], scan[i, 2]
            inside = np.abs(sl[:, 0] - a) <= np.hypot(a, b) * step
            if inside.sum() <= 64:  # exact when the window holds <= max_candidates
                j = np.argmin((sl[inside, 0] - a) ** 2 + (sl[inside, 2] - b) ** 2)
                np.testing.assert_allclose(float(m.camera_depth[i]), sl[inside][j, 2], rtol=1e-4)

    def test_fill_missing_vs_numpy(self):
        rng = np.random.default_rng(2)
        n = 60
        lx = rng.uniform(-3, 3, n)
        lz = rng.uniform(2, 10, n)
        cx = lx + rng.normal(0, 0.05, n)
        cz = lz + rng.normal(0, 0.1, n)
        matched = rng.random(n) < 0.6
        valid = rng.random(n) < 0.95
        matched &= valid
        m = P.Matches(*(jnp.asarray(a, jnp.float32) for a in (lx, lz, cx, cz)),
                      jnp.asarray(matched), jnp.zeros(n, bool))
        out = P.fill_missing(m, valid=jnp.asarray(valid))
        rx, rz, filled = ref.fill_missing(lx, lz, cx, cz, matched, valid)
        np.testing.assert_array_equal(np.asarray(out.filled), filled)
        np.testing.assert_allclose(np.asarray(out.camera_depth)[filled], rz[filled], rtol=1e-3,
                                   atol=1e-3)
        np.testing.assert_allclose(np.asarray(out.camera_depth)[matched], cz[matched], rtol=1e-6)

    def test_fill_missing_degenerate(self):
        # repeated x among the three nearest: mean of their depths
        lx = np.array([0.0, 0.0, 0.0, 1.0])
        lz = np.array([5.0, 5.1, 5.2, 5.05])
        cz = np.array([4.0, 5.0, 6.0, 0.0])
        matched = np.array([True, True, True, False])
        m = P.Matches(*(jnp.asarray(a, jnp.float32) for a in (lx, lz, lx, cz)),
                      jnp.asarray(matched), jnp.zeros(4, bool))
        out = P.fill_missing(m, valid=jnp.ones(4, bool))
        assert bool(out.filled[3])
        np.testing.assert_allclose(float(out.camera_depth[3]), 5.0, rtol=1e-6)
        # fewer than three matches: nothing filled
        m2 = m._replace(matched=jnp.array([True, True, False, False]))
        out2 = P.fill_missing(m2, valid=jnp.ones(4, bool))
        assert not np.asarray(out2.filled).any()
        # a true parabola through three distinct points is reproduced
        lx3 = np.array([-1.0, 0.0, 1.0, 0.5])
        cz3 = 2 * lx3**2 + 3 * lx3 + 4
        m3 = P.Matches(*(jnp.asarray(a, jnp.float32) for a in (lx3, lz, lx3, cz3)),
                       jnp.asarray(matched), jnp.zeros(4, bool))
        out3 = P.fill_missing(m3, valid=jnp.ones(4, bool))
        np.testing.assert_allclose(float(out3.camera_depth[3]), 2 * 0.25 + 1.5 + 4, rtol=1e-5)


# ------------------------------------------------------------------------ composed


class TestCorrectDepth:
    @pytest.mark.parametrize("offset,scale", [(0.5, 1.0), (-0.5, 1.0), (0.0, 0.95),
                                              (0.0, 1.05)])
    def test_robust_removes_injected_error(self, offset, scale):
        truth, stereo, scan = scene(disparity_offset=offset, baseline_scale=scale)
        noisy = _outlier_blobs(stereo)
        res = _correct(jnp.asarray(noisy), CAM, jnp.asarray(scan),
                              jnp.ones(len(scan), bool))
        assert int(res.model.status) == P.Status.OK
        clean = np.abs(noisy - truth) < 0.5 * truth  # pixels that are not outliers
        before = np.median(np.abs(noisy - truth)[clean])
        after = np.median(np.abs(np.asarray(res.depth) - truth)[clean])
        assert before > 0.1 and after < 0.05 * before
        np.testing.assert_array_equal(np.isnan(np.asarray(res.depth)), np.isnan(noisy))

    def test_robust_removes_column_dependent_error(self):
        # a rig mis-rectified by a small yaw: inverse depth off by b + g·x² (x the
        # normalized column). Near surfaces sit where x² is large, so the affine model's
        # slope absorbs the column term and leaves an error the column model removes.
        truth, _, scan = scene()
        xs = (np.arange(W) - CAM_TUPLE[2]) / CAM_TUPLE[0]
        stereo = (1.0 / (1.0 / truth + 0.004 + 0.03 * xs**2)).astype(np.float32)
        valid = jnp.ones(len(scan), bool)
        before = np.median(np.abs(stereo - truth))
        after = {}
        for name, model in [("column", None), ("affine", P.AffineInverseDepth())]:
            res = jax.jit(lambda d, s, v, m=model: P.correct_depth(d, CAM, s, v, model=m))(
                jnp.asarray(stereo), jnp.asarray(scan), valid)
            after[name] = np.median(np.abs(np.asarray(res.depth) - truth))
        assert after["column"] < 0.02 * before
        assert after["affine"] > 0.1 * before

    def test_paper_works_where_its_assumptions_hold(self):
        # every scan point in view, a dense scan (narrow windows): the literal method works
        truth, stereo, scan = scene(disparity_offset=0.5, n_scan=800)
        proj = g.project(jnp.asarray(scan), CAM)
        keep = np.asarray(proj.valid)
        res = _correct(jnp.asarray(stereo), CAM, jnp.asarray(scan[keep]),
                              jnp.ones(keep.sum(), bool), method="paper")
        assert int(res.model.status) == P.Status.OK
        before = np.median(np.abs(stereo - truth))
        after = np.median(np.abs(np.asarray(res.depth) - truth))
        assert after < 0.25 * before

    @pytest.mark.parametrize("method", ["robust", "paper"])
    def test_vs_numpy(self, method):
        _, stereo, scan = scene(disparity_offset=0.5, baseline_scale=0.97)
        valid = np.ones(len(scan), bool)
        res = _correct(jnp.asarray(stereo), CAM, jnp.asarray(scan), jnp.asarray(valid),
                              method=method)
        out, coeffs, status = ref.correct_depth(stereo.astype(np.float64), CAM_TUPLE,
                                                scan.astype(np.float64), valid, method=method)
        assert status == int(res.model.status) == 0
        np.testing.assert_allclose(np.asarray(res.model.coeffs), coeffs, rtol=5e-3, atol=1e-4)
        np.testing.assert_allclose(np.asarray(res.depth), out, rtol=5e-3)

    @pytest.mark.parametrize("method", ["robust"])  # eager is slow; paper is jit-tested
    def test_jit_equals_eager(self, method):
        _, stereo, scan = scene(disparity_offset=0.5)
        args = (jnp.asarray(stereo), CAM, jnp.asarray(scan), jnp.ones(len(scan), bool))
        eager = P.correct_depth(*args, method=method)
        jitted = jax.jit(lambda d, c, s, v: P.correct_depth(d, c, s, v, method=method))(*args)
        np.testing.assert_allclose(np.asarray(jitted.depth), np.asarray(eager.depth), rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(jitted.matched), np.asarray(eager.matched))

    def test_too_few_matches_returns_input(self):
        _, stereo, scan = scene()
        behind = scan * np.array([1, 1, -1], np.float32)  # every point behind the camera
        for method in ("robust", "paper"):
            res = _correct(jnp.asarray(stereo), CAM, jnp.asarray(behind),
                                  jnp.ones(len(scan), bool), method=method)
            assert int(res.model.status) == P.Status.TOO_FEW_PAIRS
            np.testing.assert_array_equal(np.asarray(res.depth), stereo)

    @pytest.mark.parametrize("method", ["robust", "paper"])
    def test_nan_points_are_invalid_masked_or_not(self, method):
        """NaN pad points turned the paper method's plane NaN (its fit multiplied them by
        the 0/1 mask): nothing paired (TOO_FEW_PAIRS) and the scan's gradient held NaN."""
        _, stereo, scan = scene(disparity_offset=0.5, n_scan=800)
        nan = np.full((16, 3), np.nan, np.float32)
        padded = jnp.asarray(np.concatenate([scan, nan, nan]))
        valid = jnp.asarray(np.r_[np.ones(len(scan) + 16, bool), np.zeros(16, bool)])
        plain = _correct(jnp.asarray(stereo), CAM, jnp.asarray(scan),
                         jnp.ones(len(scan), bool), method=method)
        res = _correct(jnp.asarray(stereo), CAM, padded, valid, method=method)
        assert int(res.model.status) == int(plain.model.status) == P.Status.OK
        # (float32 sums over 832 against 800 points: the same fit to 2e-5 relative)
        np.testing.assert_allclose(res.model.coeffs, plain.model.coeffs, rtol=1e-4, atol=1e-4)
        grad = jax.grad(lambda s: jnp.nansum(P.correct_depth(
            jnp.asarray(stereo), CAM, s, valid, method=method).depth))(padded)
        assert np.isfinite(grad).all()
        plane = P.fit_plane(padded, valid)
        np.testing.assert_allclose(plane.normal, P.fit_plane(jnp.asarray(scan), jnp.ones(
            len(scan), bool)).normal, atol=1e-6)

    def test_all_invalid_scan(self):
        _, stereo, scan = scene()
        res = _correct(jnp.asarray(stereo), CAM, jnp.asarray(scan),
                              jnp.zeros(len(scan), bool), method="paper")
        assert int(res.model.status) == P.Status.TOO_FEW_PAIRS
        assert not np.asarray(res.matched).any()


class TestBeyondRange:
    """Pixels a correction puts beyond range come back invalid (NaN), counted, never as
    a sentinel depth: a +0.5 px disparity error (beta = -0.5/f·B) puts everything the
    stereo saw at disparity <= 0.5 px, far background and sky, at or beyond infinity
    when the fit is extrapolated there (the paper's quadratic, or a plain fit); the
    guarded fit gives pixels deeper than its pairs the relative correction it has at the
    pairs' far end (``far_depth``), so they stay finite."""

    def _far_scene(self):
        truth, stereo, scan = scene(disparity_offset=0.5, fb=40.0)
        stereo = stereo.copy()
        stereo[:6] = 100.0   # sky: stereo disparity 0.4 px, 1/Z = 1/100 - 1/80 < 0
        stereo[6:8] = 78.0   # 0.51 px: 1/Z = 1/78 - 1/80, Z = 3120 m
        stereo[8:10] = 70.0  # 0.57 px: Z = 560 m
        return truth, stereo, scan

    def _args(self):
        _, stereo, scan = self._far_scene()
        return stereo, (jnp.asarray(stereo), CAM, jnp.asarray(scan), jnp.ones(len(scan), bool))

    @pytest.mark.parametrize("method", ["robust", "paper"])
    def test_far_pixels_match_numpy_and_no_sentinel(self, method):
        stereo, args = self._args()
        res = _correct(*args, method=method)
        depth = np.asarray(res.depth)
        assert P.Status.corrects(res.model.status)
        lost = np.isfinite(stereo) & ~np.isfinite(depth)
        assert int(res.beyond_range) == int(lost.sum())
        # no sentinel: every value that comes back is a depth below max_depth
        assert np.nanmax(depth) < P.DEFAULT_MAX_DEPTH
        out, _, _ = ref.correct_depth(stereo.astype(np.float64), CAM_TUPLE,
                                      np.asarray(args[2], np.float64), np.ones(len(args[2]), bool),
                                      method=method)
        np.testing.assert_array_equal(np.isnan(depth), np.isnan(out))
        np.testing.assert_allclose(depth, out, rtol=5e-3)

    def test_guarded_fit_is_not_extrapolated_beyond_its_pairs(self):
        stereo, args = self._args()
        res = _correct(*args)
        m = res.model
        paired = np.asarray(res.matches.paired)
        far = np.quantile(np.asarray(res.matches.camera_depth)[paired], 0.95, method="lower")
        assert float(m.far_depth) == pytest.approx(far, rel=1e-3) and 5.0 < far < 12.0
        alpha, beta, gamma = np.asarray(m.coeffs)
        assert beta == pytest.approx(-0.5 / 40.0, rel=0.1)  # the injected offset
        x = (np.arange(W) - CAM.cx) / CAM.fx
        relative = alpha + (beta + gamma * x * x) * far  # D / Z beyond far_depth
        depth = np.asarray(res.depth)
        np.testing.assert_allclose(depth[:6], 100.0 / relative[None, :].repeat(6, 0), rtol=1e-4)
        np.testing.assert_allclose(depth[8:10], 70.0 / relative[None, :].repeat(2, 0), rtol=1e-4)
        assert int(res.beyond_range) == 0
        tight = _correct(*args, max_depth=100.0)  # the sky now lands beyond 100 m
        lost = np.isfinite(stereo) & ~np.isfinite(np.asarray(tight.depth))
        assert lost[:6].all() and not lost[8:].any()
        assert int(tight.beyond_range) == int(lost.sum())
        assert np.nanmax(np.asarray(tight.depth)) < 100.0

    def test_plain_fit_extrapolated_goes_beyond_range(self):
        stereo, args = self._args()
        res = _plain(*args)
        assert np.isinf(float(res.model.far_depth))
        lost = np.isfinite(stereo) & ~np.isfinite(np.asarray(res.depth))
        assert lost[:8].all() and not lost[8:].any()  # 1/Z <= 1/1000 for rows 0-7
        assert int(res.beyond_range) == 8 * W
        tight = _plain(*args, max_depth=300.0)
        assert not np.isfinite(np.asarray(tight.depth)[8:10]).any()
        assert int(tight.beyond_range) == 10 * W
        assert np.nanmax(np.asarray(tight.depth)) < 300.0

    def test_describe_names_status_hold_and_pixels_beyond(self):
        _, args = self._args()
        res, plain = _correct(*args, method="robust"), _plain(*args, max_depth=300.0)
        far = float(res.model.far_depth)
        line = P.describe(res)
        assert line.startswith(f"{int(res.model.n_pairs)} pairs, status "
                               f"{P.Status.name(res.model.status)}, coeffs [")
        assert f"(held beyond {far:.1f} m), " in line
        assert line.endswith(f"{int(res.beyond_range)} pixels put beyond 1000 m (NaN)")
        # the plain fit is not held anywhere, and the line says so by leaving it out
        assert "held" not in P.describe(plain, max_depth=300.0)
        assert P.describe(plain, max_depth=300.0).endswith(
            f"{int(plain.beyond_range)} pixels put beyond 300 m (NaN)")

    def test_sequence_counts_per_frame_and_pooled(self):
        _, stereo, scan = self._far_scene()
        depth = jnp.asarray(np.stack([stereo, stereo]))
        scans = jnp.asarray(np.stack([scan, scan]))
        valid = jnp.ones(scans.shape[:2], bool)
        for pooled in (False, True):
            seq = _sequence(depth, scan_points_cam=scans, scan_valid=valid, pooled=pooled,
                            fallback=False)
            np.testing.assert_array_equal(np.asarray(seq.beyond_range), [8 * W, 8 * W])
            guarded = _sequence(depth, scan_points_cam=scans, scan_valid=valid, pooled=pooled,
                                max_depth=100.0)
            np.testing.assert_array_equal(np.asarray(guarded.beyond_range), [6 * W, 6 * W])

    def test_the_model_alone_and_bad_max_depth(self):
        fit = P.DepthCorrection(P.AffineInverseDepth(), jnp.array([1.0, -0.0125]),
                                jnp.int32(10), jnp.int32(10), jnp.float32(0.0),
                                jnp.int32(P.Status.OK))
        out = np.asarray(fit(jnp.array([10.0, 70.0, 80.0, 100.0, np.nan])))
        np.testing.assert_allclose(out[:2], [1 / (0.1 - 0.0125), 1 / (1 / 70 - 0.0125)],
                                   rtol=1e-4)
        assert np.isnan(out[2:]).all()  # at infinity, behind, invalid input
        quadratic = P.DepthCorrection(P.QuadraticDepth(), jnp.array([-0.01, 1.0, 0.0]),
                                      jnp.int32(10), jnp.int32(10), jnp.float32(0.0),
                                      jnp.int32(P.Status.OK))
        out = np.asarray(quadratic(jnp.array([50.0, 150.0])))  # 25 m, then -75 m
        assert out[0] == pytest.approx(25.0) and np.isnan(out[1])
        with pytest.raises(ValueError, match="max_depth"):
            P.apply_correction(jnp.ones(3), fit, max_depth=0.0)


class TestSequence:
    def _stack(self):
        frames = [scene(disparity_offset=o, seed=i) for i, o in enumerate([0.3, 0.5, 0.7])]
        depth = np.stack([f[1] for f in frames])
        scans = np.stack([f[2] for f in frames])
        return depth, scans, np.ones(scans.shape[:2], bool)

    def test_vmap_equals_loop(self):
        depth, scans, valid = self._stack()
        seq = _sequence(jnp.asarray(depth), scan_points_cam=jnp.asarray(scans),
                        scan_valid=jnp.asarray(valid))
        for t in range(len(depth)):
            one = _correct(jnp.asarray(depth[t]), CAM, jnp.asarray(scans[t]),
                                  jnp.asarray(valid[t]))
            np.testing.assert_allclose(np.asarray(seq.depth[t]), np.asarray(one.depth), rtol=1e-5)
            # atol: gamma is ~0 here and its float32 noise depends on summation order
            np.testing.assert_allclose(np.asarray(seq.model.coeffs[t]),
                                       np.asarray(one.model.coeffs), rtol=1e-5, atol=5e-6)

    def test_pooled_is_one_fit_over_all_pairs(self):
        depth, scans, valid = self._stack()
        seq = _sequence(jnp.asarray(depth), scan_points_cam=jnp.asarray(scans),
                        scan_valid=jnp.asarray(valid), pooled=True)
        assert seq.model.coeffs.shape == (3,) and seq.depth.shape == depth.shape
        matcher = jax.jit(P.ProjectionMatcher())
        m = [matcher(jnp.asarray(depth[t]), CAM, jnp.asarray(scans[t]), jnp.asarray(valid[t]))
             for t in range(3)]
        fit = _fit(jnp.concatenate([x.camera_depth for x in m]),
                   jnp.concatenate([x.lidar_depth for x in m]),
                   jnp.concatenate([x.matched for x in m]),
                   column=jnp.concatenate([x.lidar_x / x.lidar_depth for x in m]),
                   model=P.AffineInverseDepthColumn())
        np.testing.assert_allclose(np.asarray(seq.model.coeffs), np.asarray(fit.coeffs),
                                   rtol=1e-5, atol=1e-6)
        assert int(seq.model.n_pairs) == sum(int(x.matched.sum()) for x in m)

    def test_bad_stack(self):
        depth, scans, valid = self._stack()
        with pytest.raises(ValueError, match=r"\(T, 64, 96\)"):
            P.correct_sequence(jnp.asarray(depth[0]), CAM, jnp.asarray(scans), jnp.asarray(valid))
        with pytest.raises(ValueError, match="scan_points_cam"):
            P.correct_sequence(jnp.asarray(depth), CAM, jnp.asarray(scans[:2]),
                               jnp.asarray(valid[:2]))
        with pytest.raises(ValueError, match="scan_valid must have shape"):  # vmap's error
            P.correct_sequence(jnp.asarray(depth), CAM, jnp.asarray(scans),
                               jnp.asarray(valid[:-1]))
        with pytest.raises(ValueError, match="no frames"):  # an IndexError when pooled
            P.correct_sequence(jnp.asarray(depth[:0]), CAM, jnp.asarray(scans[:0]),
                               jnp.asarray(valid[:0]), pooled=True)


class TestGradient:
    @staticmethod
    @jax.jit
    def _loss_robust(tangent, depth, scan_lidar, T0, reference):
        return TestGradient._loss(tangent, depth, scan_lidar, T0, reference, "robust")

    @staticmethod
    @jax.jit
    def _loss_paper(tangent, depth, scan_lidar, T0, reference):
        return TestGradient._loss(tangent, depth, scan_lidar, T0, reference, "paper")

    @staticmethod
    def _loss(tangent, depth, scan_lidar, T0, reference, method):
        T = g.se3_exp(tangent) @ T0
        res = P.correct_depth_from_lidar(depth, CAM, scan_lidar, jnp.ones(len(scan_lidar), bool),
                                         T, method=method)
        err = jnp.where(jnp.isfinite(res.depth), res.depth - reference, 0.0)
        return jnp.mean(err**2)

    @pytest.mark.parametrize("method", ["robust", "paper"])
    def test_grad_wrt_extrinsic_matches_finite_differences(self, method):
        with jax.enable_x64(True):
            truth, stereo, scan_cam = scene(disparity_offset=0.5)
            # lidar frame = camera frame rotated (x fwd, y left, z up), 0.3 m above
            T0 = np.array([[0, -1, 0, 0.02], [0, 0, -1, -0.3], [1, 0, 0, -0.05], [0, 0, 0, 1.0]])
            inv = np.linalg.inv(T0)
            scan_lidar = scan_cam.astype(np.float64) @ inv[:3, :3].T + inv[:3, 3]
            args = (jnp.asarray(stereo, jnp.float64), jnp.asarray(scan_lidar), jnp.asarray(T0),
                    jnp.asarray(truth, jnp.float64))
            loss = self._loss_robust if method == "robust" else self._loss_paper
            x0 = jnp.asarray([0.01, -0.005, 0.02, 0.002, -0.003, 0.001])
            grad = jax.jit(jax.grad(loss))(x0, *args)
            assert np.isfinite(np.asarray(grad)).all() and np.abs(np.asarray(grad)).max() > 0
            fd = finite_differences(lambda x: loss(x, *args), x0, np.eye(6), 1e-6)
            np.testing.assert_allclose(np.asarray(grad), fd, rtol=2e-3,
                                       atol=1e-6 * float(np.abs(grad).max()) + 1e-9)
            # nothing in view (the scan turned behind the camera): still finite, zero
            flip = jnp.asarray(np.diag([-1.0, 1.0, -1.0, 1.0]) @ T0)
            grad0 = jax.jit(jax.grad(loss))(x0, args[0], args[1], flip, args[3])
            np.testing.assert_array_equal(np.asarray(grad0), 0.0)


def test_status_names_and_which_statuses_correct():
    assert P.Status.name(P.Status.SCALE_FIXED) == "SCALE_FIXED"
    assert P.Status.name(np.int32(6)) == "NO_GAIN"
    assert P.Status.name(99) == "unknown status 99"
    statuses = jnp.arange(7)
    np.testing.assert_array_equal(P.Status.corrects(statuses),
                                  [True, False, False, True, True, True, False])

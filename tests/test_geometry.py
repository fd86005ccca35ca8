"""Geometry kernels against OpenCV / numpy, under jit and vmap, with gradients."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _checks import assert_jit_matches_eager, assert_vmap_matches_loop
from jax.test_util import check_grads

from jaxfuse import geometry as g

CAM = g.PinholeCamera(fx=700.0, fy=710.0, cx=320.0, cy=240.0, width=640, height=480)


def _random_points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3, 3, size=(n, 2))
    z = rng.uniform(0.5, 20.0, size=(n, 1))
    return np.concatenate([xy, z], axis=1).astype(np.float32)


def _random_tangent(seed, scale=0.5):
    return np.random.default_rng(seed).normal(scale=scale, size=6).astype(np.float32)


class TestCamera:
    def test_from_matrix_and_projection(self):
        K = np.array([[700.0, 0, 320], [0, 710, 240], [0, 0, 1]])
        cam = g.PinholeCamera.from_matrix(K, width=640, height=480)
        np.testing.assert_allclose(np.asarray(cam.K), K, rtol=1e-6)
        P = np.concatenate([K, [[44.0], [0.2], [0.003]]], axis=1)
        cam2 = g.PinholeCamera.from_projection(P, width=640, height=480)
        np.testing.assert_allclose(np.asarray(cam2.K), K, rtol=1e-6)

    def test_bad_matrices(self):
        with pytest.raises(ValueError, match="shape"):
            g.PinholeCamera.from_matrix(np.eye(4), width=1, height=1)
        with pytest.raises(ValueError, match="skew"):
            g.PinholeCamera.from_matrix([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]], width=1, height=1)
        with pytest.raises(ValueError, match=r"\(3, 4\)"):
            g.PinholeCamera.from_projection(np.eye(3), width=1, height=1)
        with pytest.raises(ValueError, match="width and height must be >= 1 pixel, got 0x10"):
            g.PinholeCamera.from_matrix(np.eye(3), width=0, height=10)
        for K in (np.zeros((3, 3)), np.full((3, 3), np.nan), np.diag([-50.0, 1, 1])):
            with pytest.raises(ValueError, match="fx, fy > 0"):  # accepted before
                g.PinholeCamera.from_matrix(K, width=10, height=10)
        with pytest.raises(ValueError, match="whole pixels"):  # 60.7 was cut to 60
            g.PinholeCamera.from_matrix(np.eye(3), width=60.7, height=10)
        # the constructor took them (fx = 0: NaN depth everywhere under a correcting status)
        for bad, said in (({"fx": 0.0}, "fx must be finite and > 0"),
                          ({"fy": -5.0}, "fy must be finite and > 0"),
                          ({"cx": np.nan}, r"cx must be finite \(pixels\), got nan"),
                          ({"fx": [500.0, np.inf]}, r"fx must be finite and > 0 \(pixels\), "
                                                    r"got \[500.0, inf\]")):
            with pytest.raises(ValueError, match=said):
                g.PinholeCamera(**{"fx": 5.0, "fy": 5.0, "cx": 1.0, "cy": 1.0, **bad},
                                width=4, height=4)
        traced = jax.jit(lambda f: g.PinholeCamera(fx=f, fy=f, cx=1.0, cy=1.0, width=4,
                                                   height=4).fx)  # (checked only when known)
        assert float(traced(2.0)) == 2.0
        assert g.PinholeCamera.from_matrix(np.eye(3), width=np.float32(60), height=np.int64(9)
                                           ).width == 60  # numpy's numbers are numbers
        with pytest.raises(ValueError, match="min_depth must be > 0"):  # z < 0 mirrored in
            g.project(jnp.array([[0.0, 0.0, -0.5]]), CAM, min_depth=-1.0)

    def test_is_pytree_with_static_size(self):
        leaves = jax.tree_util.tree_leaves(CAM)
        assert len(leaves) == 4
        doubled = jax.tree_util.tree_map(lambda x: 2 * x, CAM)
        assert doubled.width == 640 and float(doubled.fx) == 1400.0


class TestProject:
    def test_matches_cv2_project_points(self):
        pts = _random_points()
        K = np.asarray(CAM.K, dtype=np.float64)
        ref, _ = cv2.projectPoints(pts.astype(np.float64), np.zeros(3), np.zeros(3), K, None)
        proj = g.project(jnp.asarray(pts), CAM)
        np.testing.assert_allclose(np.asarray(proj.uv), ref[:, 0], rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(np.asarray(proj.depth), pts[:, 2])

    def test_valid_mask(self):
        pts = jnp.array([[0.0, 0.0, 5.0],      # centre: valid
                         [0.0, 0.0, -5.0],     # behind
                         [0.0, 0.0, 0.0],      # at the centre of projection
                         [100.0, 0.0, 1.0]])   # outside the image
        proj = g.project(pts, CAM)
        assert proj.valid.tolist() == [True, False, False, False]
        assert np.isfinite(np.asarray(proj.uv)).all()

    def test_gradient_is_finite_at_zero_depth(self):
        pts = jnp.array([[0.3, -0.2, 0.0], [0.1, 0.2, 3.0]])
        grad = jax.grad(lambda p: jnp.sum(g.project(p, CAM).uv))(pts)
        assert np.isfinite(np.asarray(grad)).all()

    def test_gradient_matches_finite_differences(self):
        with jax.enable_x64(True):
            pts = jnp.asarray(_random_points(5, seed=1), dtype=jnp.float64)
            cam = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), CAM)
            check_grads(lambda p: g.project(p, cam).uv, (pts,), order=1, modes=["rev"])

    def test_jit_and_vmap(self):
        batch = jnp.stack([jnp.asarray(_random_points(50, s)) for s in range(3)])
        project = lambda points: g.project(points, CAM)  # noqa: E731
        assert_jit_matches_eager(project, batch[0], rtol=1e-6)
        assert_vmap_matches_loop(project, batch, rtol=1e-6)

    def test_rejects_wrong_shape(self):
        with pytest.raises(ValueError, match=r"points_cam must have shape \(\.\.\., 3\)"):
            g.project(jnp.zeros((4, 2)), CAM)


class TestUnproject:
    def test_round_trip(self):
        depth = np.random.default_rng(0).uniform(1, 30, size=(480, 640)).astype(np.float32)
        depth[10, 20] = np.nan
        depth[11, 20] = -1.0
        points, valid = g.unproject(jnp.asarray(depth), CAM)
        assert not bool(valid[10, 20]) and not bool(valid[11, 20])
        assert int(valid.sum()) == 480 * 640 - 2
        proj = g.project(points.reshape(-1, 3), CAM)
        uu, vv = np.meshgrid(np.arange(640), np.arange(480))
        grid = np.stack([uu, vv], -1).reshape(-1, 2)
        m = np.asarray(valid).reshape(-1)
        np.testing.assert_allclose(np.asarray(proj.uv)[m], grid[m], atol=2e-3)
        np.testing.assert_allclose(np.asarray(proj.depth)[m], depth.reshape(-1)[m], rtol=1e-6)

    def test_matches_numpy(self):
        depth = np.full((480, 640), 2.0, dtype=np.float32)
        points, _ = g.unproject(jnp.asarray(depth), CAM)
        u, v = 100, 50
        expected = [(u - 320) / 700 * 2, (v - 240) / 710 * 2, 2.0]
        np.testing.assert_allclose(np.asarray(points[v, u]), expected, rtol=1e-6)

    def test_shape_mismatch(self):
        with pytest.raises(ValueError, match="camera expects"):
            g.unproject(jnp.zeros((10, 10)), CAM)
        with pytest.raises(ValueError, match="camera expects"):  # a list: AttributeError
            g.unproject(np.zeros((10, 10)).tolist(), CAM)


class TestAngles:
    def test_azimuth_elevation_match_numpy(self):
        pts = np.random.default_rng(3).normal(size=(100, 3)).astype(np.float32)
        np.testing.assert_allclose(np.asarray(g.azimuth(jnp.asarray(pts))),
                                   np.arctan2(pts[:, 1], pts[:, 0]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(g.elevation(jnp.asarray(pts))),
                                   np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])),
                                   rtol=1e-5, atol=1e-6)

    def test_gradients_finite_at_origin(self):
        f = lambda p: g.azimuth(p) + g.elevation(p) + g.safe_norm(p)  # noqa: E731
        grad = jax.grad(lambda p: jnp.sum(f(p)))(jnp.zeros((2, 3)))
        assert np.isfinite(np.asarray(grad)).all()

    def test_within_3e7_rad_of_the_exact_angle_all_around(self):
        # every direction of a dense sweep, at lidar ranges from 1 mm to 100 m, on and
        # beside the axes and diagonals, where the arctangent's argument reduction switches
        theta = np.concatenate([np.linspace(-np.pi, np.pi, 400_001),
                                np.arange(-4, 5) * np.pi / 4 + np.float32(1e-7)])
        for r in (1e-3, 1.0, 100.0):
            x, y = (r * np.cos(theta)).astype(np.float32), (r * np.sin(theta)).astype(np.float32)
            pts = np.stack([x, y, 0.3 * y], axis=1)
            p64 = pts.astype(np.float64)
            exact_az = np.arctan2(p64[:, 1], p64[:, 0])
            exact_el = np.arctan2(p64[:, 2], np.hypot(p64[:, 0], p64[:, 1]))
            az, el = (np.asarray(jax.jit(f)(pts)) for f in (g.azimuth, g.elevation))
            wrapped = np.abs(np.angle(np.exp(1j * (az - exact_az))))  # +pi and -pi agree
            assert wrapped.max() < 3e-7, r
            assert np.abs(el - exact_el).max() < 3e-7, r
            assert (az > -np.pi - 1e-6).all() and (az <= np.pi + 1e-6).all()

    def test_gradients_match_the_arctangent(self):
        pts = jnp.asarray(np.random.default_rng(4).normal(size=(50, 3)), jnp.float32)
        ours = jax.grad(lambda p: jnp.sum(jnp.sin(g.azimuth(p)) + g.elevation(p) ** 2))(pts)
        exact = jax.grad(lambda p: jnp.sum(
            jnp.sin(jnp.arctan2(p[:, 1], p[:, 0]))
            + jnp.arctan2(p[:, 2], jnp.hypot(p[:, 0], p[:, 1])) ** 2))(pts)
        np.testing.assert_allclose(np.asarray(ours), np.asarray(exact), rtol=1e-5, atol=1e-6)

    def test_safe_norm_over_any_axis(self):
        x = jnp.asarray(np.random.default_rng(5).normal(size=(4, 3, 6)), jnp.float32)
        for axis in (0, 1, 2, -1):
            np.testing.assert_allclose(np.asarray(g.safe_norm(x, axis=axis)),
                                       np.linalg.norm(np.asarray(x), axis=axis), rtol=1e-6)


class TestSE3:
    @pytest.mark.parametrize("seed", range(5))
    def test_exp_is_rigid_and_matches_rodrigues(self, seed):
        xi = _random_tangent(seed)
        T = np.asarray(g.se3_exp(jnp.asarray(xi)))
        R_cv, _ = cv2.Rodrigues(xi[3:].astype(np.float64))
        np.testing.assert_allclose(T[:3, :3], R_cv, atol=1e-5)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])

    @pytest.mark.parametrize("seed", range(5))
    def test_log_inverts_exp(self, seed):
        xi = _random_tangent(seed)
        back = g.se3_log(g.se3_exp(jnp.asarray(xi)))
        np.testing.assert_allclose(np.asarray(back), xi, atol=1e-4)

    @pytest.mark.parametrize("angle", [0.0, 1e-4, 0.3])
    def test_log_jacobian_is_finite_at_the_identity(self, angle):
        """arccos' is infinite at the identity: the jacobian there was NaN."""
        xi = jnp.array([0.1, -0.2, 0.3, angle, 0.0, 0.0])
        J = np.asarray(jax.jacobian(lambda x: g.se3_log(g.se3_exp(x)))(xi))
        np.testing.assert_allclose(J, np.eye(6), atol=2e-3)  # log inverts exp
        assert np.isfinite(np.asarray(jax.jacobian(g.se3_log)(g.se3_exp(xi)))).all()

    def test_transforms_refuse_the_wrong_shapes(self):
        """A 3x3 T was indexed past its end (JAX clamps): [2, 2, 4], no error."""
        pts = jnp.zeros((2, 3))
        for call, match in ((lambda: g.transform_points(jnp.eye(3), pts), r"T_b_a .* \(4, 4\)"),
                            (lambda: g.so3_exp(jnp.array([0.1, 0.2])), r"w .* \(3,\)"),
                            (lambda: g.se3_log(jnp.eye(3)), r"T .* \(4, 4\)"),
                            (lambda: g.compose(jnp.eye(3), jnp.eye(4)), "T_c_b"),
                            (lambda: g.invert(jnp.eye(3)), "T_b_a")):
            with pytest.raises(ValueError, match=match):
                call()

    def test_pure_translation(self):
        T = g.se3_exp(jnp.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]))
        np.testing.assert_allclose(np.asarray(T[:3, 3]), [1, 2, 3])
        np.testing.assert_allclose(np.asarray(g.se3_log(T)), [1, 2, 3, 0, 0, 0], atol=1e-6)

    def test_compose_invert_transform(self):
        A = g.se3_exp(jnp.asarray(_random_tangent(1)))
        B = g.se3_exp(jnp.asarray(_random_tangent(2)))
        pts = jnp.asarray(_random_points(20))
        np.testing.assert_allclose(
            np.asarray(g.transform_points(g.compose(A, B), pts)),
            np.asarray(g.transform_points(A, g.transform_points(B, pts))), atol=1e-4)
        np.testing.assert_allclose(np.asarray(g.compose(A, g.invert(A))), np.eye(4), atol=1e-5)
        np.testing.assert_allclose(np.asarray(g.invert(A)), np.linalg.inv(np.asarray(A)),
                                   atol=1e-5)

    def test_gradient_at_zero_rotation_is_finite_and_correct(self):
        @jax.jit  # compiled once: float64 op by op is compiled anew for every primitive
        def f(xi):
            return g.transform_points(g.se3_exp(xi), pts)

        with jax.enable_x64(True):
            pts = jnp.asarray(_random_points(3), dtype=jnp.float64)
            zero = jnp.zeros(6, dtype=jnp.float64)
            jac = jax.jit(jax.jacobian(f))(zero)
            assert np.isfinite(np.asarray(jac)).all()
            # d(R p + t)/d(v, w) at identity = [I, -[p]x]
            p = np.asarray(pts[0])
            skew = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
            np.testing.assert_allclose(np.asarray(jac[0]), np.hstack([np.eye(3), -skew]),
                                       atol=1e-9)
            check_grads(f, (zero,), order=2, modes=["rev"])
            check_grads(f, (jnp.asarray(_random_tangent(4), jnp.float64),), order=1)

    def test_jit_and_vmap(self):
        xis = jnp.stack([jnp.asarray(_random_tangent(s)) for s in range(4)])
        assert_vmap_matches_loop(g.se3_exp, xis, atol=1e-6)
        assert_jit_matches_eager(g.se3_exp, xis[0], atol=1e-6)

    def test_bad_tangent_shape(self):
        with pytest.raises(ValueError, match=r"\(6,\)"):
            g.se3_exp(jnp.zeros(3))

"""Camera and rigid-body geometry, pure JAX.

Conventions
-----------
* Units are metres and radians.
* ``T_b_a`` is a ``(4, 4)`` homogeneous matrix mapping coordinates in frame ``a``
  into frame ``b``: ``p_b = T_b_a @ p_a``.
* Camera frame: x right, y down, z forward (OpenCV / KITTI rectified camera).
* An SE(3) tangent is a 6-vector ``(v, w)``: translation part ``v`` first, rotation
  part ``w`` (axis times angle) second, as in jaxlie.

Every function works on one item; batch with ``jax.vmap``.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_shape
from ._fusion import sum_small_axis

__all__ = [
    "PinholeCamera",
    "Projection",
    "azimuth",
    "compose",
    "distort",
    "elevation",
    "invert",
    "pixel_rays",
    "project",
    "safe_norm",
    "se3_exp",
    "se3_log",
    "so3_exp",
    "transform_points",
    "unproject",
]

_EPS = 1e-6


def safe_norm(x: jax.Array, *, axis: int = -1, eps: float = 1e-12) -> jax.Array:
    """Euclidean norm with a finite gradient at zero (safe-``where`` pattern)."""
    sq = sum_small_axis(x * x, axis=axis)
    nonzero = sq > eps
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def _check_intrinsics(**values) -> None:
    """A ``ValueError`` for intrinsics known now (not traced) that are not finite, or a
    focal length that is not positive: fx = 0 gave NaN everywhere under a correcting
    status, a negative one a mirrored image."""
    for name, value in values.items():
        if isinstance(value, jax.core.Tracer):
            continue
        v = np.asarray(value)
        if not np.isfinite(v).all() or (name in ("fx", "fy") and not (v > 0).all()):
            need = "finite and > 0" if name in ("fx", "fy") else "finite"
            raise ValueError(f"camera {name} must be {need} (pixels), got {v.tolist()}")


class PinholeCamera(eqx.Module):
    """An undistorted pinhole camera.

    ``fx, fy, cx, cy`` are scalar arrays (pixels) so they can be differentiated or
    batched; ``width`` and ``height`` (pixels) are static Python ints.
    """

    fx: jax.Array
    fy: jax.Array
    cx: jax.Array
    cy: jax.Array
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(self, *, fx, fy, cx, cy, width: int, height: int):
        self.fx = jnp.asarray(fx, dtype=jnp.float32)
        self.fy = jnp.asarray(fy, dtype=jnp.float32)
        self.cx = jnp.asarray(cx, dtype=jnp.float32)
        self.cy = jnp.asarray(cy, dtype=jnp.float32)
        _check_intrinsics(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy)
        if not all(isinstance(n, numbers.Real) and float(n).is_integer()
                   for n in (width, height)):
            raise ValueError(f"camera width and height must be whole pixels, got {width!r} x "
                             f"{height!r}")
        self.width = int(width)
        self.height = int(height)
        if self.width < 1 or self.height < 1:
            raise ValueError(f"camera width and height must be >= 1 pixel, got "
                             f"{self.width}x{self.height}")

    @classmethod
    def from_matrix(cls, K, *, width: int, height: int) -> "PinholeCamera":
        """From a ``(3, 3)`` intrinsic matrix (skew must be zero)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        if abs(K[0, 1]) > 1e-9:
            raise ValueError("K has a non-zero skew term K[0, 1]; PinholeCamera assumes none")
        if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0
                and np.allclose(K[1:, 0], 0) and np.allclose(K[2], [0, 0, 1])):
            raise ValueError(f"K must be finite with fx, fy > 0 and rows fx 0 cx, 0 fy cy, 0 0 1, "
                             f"got {K.tolist()}")
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width, height=height)

    @classmethod
    def from_projection(cls, P, *, width: int, height: int) -> "PinholeCamera":
        """From a KITTI-style ``(3, 4)`` rectified projection matrix ``P = K [I | t]``.

        The translation column is not part of the camera; see
        :func:`jaxfuse.io.KittiCalib.T_cam_velo` for the transform that includes it.
        """
        P = np.asarray(P, dtype=np.float64)
        if P.shape != (3, 4):
            raise ValueError(f"P must have shape (3, 4), got {P.shape}")
        return cls.from_matrix(P[:, :3], width=width, height=height)

    @property
    def K(self) -> jax.Array:
        """The ``(3, 3)`` intrinsic matrix."""
        zero = jnp.zeros_like(self.fx)
        one = jnp.ones_like(self.fx)
        return jnp.stack(
            [
                jnp.stack([self.fx, zero, self.cx]),
                jnp.stack([zero, self.fy, self.cy]),
                jnp.stack([zero, zero, one]),
            ]
        )


class Projection(NamedTuple):
    """Result of :func:`project`.

    uv: ``(N, 2)`` pixel coordinates (x right, y down; pixel centres at integers).
    depth: ``(N,)`` z in the camera frame (metres).
    valid: ``(N,)`` bool, in front of the camera and inside the image.
    """

    uv: jax.Array
    depth: jax.Array
    valid: jax.Array


def project(points_cam: jax.Array, camera: PinholeCamera, *, min_depth: float = 0.05,
            dist=None) -> Projection:
    """Project ``(N, 3)`` camera-frame points to pixels (centres at integers).

    dist: optional OpenCV distortion ``(5,)`` (k1, k2, p1, p2, k3) or ``(4,)``
    (:func:`distort`); a point outside the model's valid zone is not ``valid``.
    Points with ``z <= min_depth`` get ``valid=False`` and finite (meaningless) pixel
    coordinates; gradients stay finite everywhere.
    """
    _check_points(points_cam, "points_cam")
    if isinstance(min_depth, (int, float)) and not min_depth > 0:  # may also be traced
        raise ValueError(f"min_depth must be > 0 metres, got {min_depth!r} (points behind the "
                         "camera would project mirrored)")
    x, y, z = points_cam[..., 0], points_cam[..., 1], points_cam[..., 2]
    front = z > min_depth
    z_safe = jnp.where(front, z, 1.0)
    if dist is None:
        u = camera.fx * x / z_safe + camera.cx
        v = camera.fy * y / z_safe + camera.cy
    else:
        xy, zone = distort(jnp.stack([x / z_safe, y / z_safe], axis=-1), dist)
        u = camera.fx * xy[..., 0] + camera.cx
        v = camera.fy * xy[..., 1] + camera.cy
        front = front & zone
    inside = (u >= -0.5) & (u <= camera.width - 0.5) & (v >= -0.5) & (v <= camera.height - 0.5)
    return Projection(jnp.stack([u, v], axis=-1), z, front & inside)


def _check_dist(dist) -> jax.Array:
    dist = jnp.asarray(dist, dtype=jnp.float32)
    if dist.shape not in ((4,), (5,)):
        raise ValueError(f"dist must hold 5 coefficients (k1, k2, p1, p2, k3; OpenCV order) "
                         f"or 4 (k3 = 0), got shape {dist.shape}")
    return jnp.pad(dist, (0, 5 - dist.shape[0]))


def distort(xy: jax.Array, dist) -> tuple[jax.Array, jax.Array]:
    """OpenCV radial-tangential distortion of ``(N, 2)`` normalised coordinates.

    Returns the distorted ``(N, 2)`` coordinates and an ``(N,)`` mask of points where
    the radial factor is positive and increasing with radius (the model's valid zone).
    """
    k1, k2, p1, p2, k3 = _check_dist(dist)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    slope = 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + r2 * 7.0 * k3))  # d(r * radial)/dr
    return jnp.stack([xd, yd], axis=-1), (radial > 0) & (slope > 0)


def pixel_rays(camera: PinholeCamera) -> jax.Array:
    """``(H, W, 3)`` ray directions with ``z = 1`` through every pixel centre."""
    u = jnp.arange(camera.width, dtype=jnp.float32)
    v = jnp.arange(camera.height, dtype=jnp.float32)
    uu, vv = jnp.meshgrid(u, v)
    return jnp.stack(
        [(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, jnp.ones_like(uu)], axis=-1
    )


def unproject(depth: jax.Array, camera: PinholeCamera) -> tuple[jax.Array, jax.Array]:
    """Back-project an ``(H, W)`` z-depth map (metres).

    Returns ``(H, W, 3)`` camera-frame points and an ``(H, W)`` mask of pixels with a
    finite, positive depth. Invalid pixels hold zeros.
    """
    depth = jnp.asarray(depth)
    if depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"depth has shape {depth.shape}, camera expects ({camera.height}, {camera.width})"
        )
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(valid, depth, 0.0)
    return pixel_rays(camera) * d[..., None], valid


def azimuth(points: jax.Array) -> jax.Array:
    """Azimuth ``atan2(y, x)`` in ``(-pi, pi]`` of ``(..., 3)`` points (lidar frame)."""
    x, y = points[..., 0], points[..., 1]
    origin = (x == 0) & (y == 0)
    return jnp.where(origin, 0.0, _atan2(y, jnp.where(origin, 1.0, x)))


def elevation(points: jax.Array) -> jax.Array:
    """Elevation ``atan2(z, hypot(x, y))`` of ``(..., 3)`` points (lidar frame)."""
    rho = safe_norm(points[..., :2])
    z = points[..., 2]
    origin = (rho == 0) & (z == 0)
    return jnp.where(origin, 0.0, _atan2(z, jnp.where(origin, 1.0, rho)))


# Cephes' single-precision arctangent (S. L. Moshier, ``atanf.c``): odd polynomial in
# the argument reduced to |u| <= tan(pi/8)
_ATAN_POLY = (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1)


@jax.custom_jvp
def _atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """``atan2(y, x)`` in ``[-pi, pi]`` from vectorisable arithmetic, within 3e-7 rad of
    the exact value in float32 (XLA's CPU ``atan2`` is a scalar call per element; float64
    inputs still use it, see ``benchmarks/range_speed.md``). ``-0.0`` counts as ``+0.0``."""
    if jnp.result_type(y, x) == jnp.float64:
        return jnp.arctan2(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = lo / jnp.where(hi > 0, hi, 1.0)  # tan of the angle to the nearer axis, in [0, 1]
    above = t > 0.41421356237309503  # tan(pi/8): atan(t) = pi/4 + atan((t - 1)/(t + 1))
    u = jnp.where(above, (t - 1.0) / (t + 1.0), t)
    z = u * u
    c0, c1, c2, c3 = _ATAN_POLY
    a = u + u * z * (((c0 * z + c1) * z + c2) * z + c3) + jnp.where(above, np.pi / 4, 0.0)
    a = jnp.where(ay > ax, np.pi / 2 - a, a)
    a = jnp.where(x < 0, np.pi - a, a)
    return jnp.where(y < 0, -a, a)


@_atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    r2 = x * x + y * y
    ok = r2 > 0
    return _atan2(y, x), jnp.where(ok, (x * dy - y * dx) / jnp.where(ok, r2, 1.0), 0.0)


# --------------------------------------------------------------------------- SE(3)


def _hat(w: jax.Array) -> jax.Array:
    zero = jnp.zeros_like(w[0])
    return jnp.stack(
        [
            jnp.stack([zero, -w[2], w[1]]),
            jnp.stack([w[2], zero, -w[0]]),
            jnp.stack([-w[1], w[0], zero]),
        ]
    )


def _rotation_coefficients(theta_sq: jax.Array):
    """``sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3`` with Taylor series near zero."""
    small = theta_sq < 1e-4
    ts = jnp.where(small, 1.0, theta_sq)
    t = jnp.sqrt(ts)
    a = jnp.where(small, 1.0 - theta_sq / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - theta_sq / 24.0, (1.0 - jnp.cos(t)) / ts)
    c = jnp.where(small, 1.0 / 6.0 - theta_sq / 120.0, (t - jnp.sin(t)) / (ts * t))
    return a, b, c


def so3_exp(w: jax.Array) -> jax.Array:
    """Rotation matrix ``(3, 3)`` from an axis-angle 3-vector (Rodrigues)."""
    w = jnp.asarray(w)
    check_shape(w, (3,), "w")
    W = _hat(w)
    a, b, _ = _rotation_coefficients(jnp.sum(w * w))
    return jnp.eye(3, dtype=w.dtype) + a * W + b * (W @ W)


def se3_exp(tangent: jax.Array) -> jax.Array:
    """``(4, 4)`` rigid transform from a 6-vector tangent ``(v, w)``.

    Gradients are finite at (and near) zero rotation.
    """
    tangent = jnp.asarray(tangent)
    if tangent.shape != (6,):
        raise ValueError(f"tangent must have shape (6,), got {tangent.shape}")
    v, w = tangent[:3], tangent[3:]
    W = _hat(w)
    a, b, c = _rotation_coefficients(jnp.sum(w * w))
    eye = jnp.eye(3, dtype=tangent.dtype)
    R = eye + a * W + b * (W @ W)
    V = eye + b * W + c * (W @ W)
    top = jnp.concatenate([R, (V @ v)[:, None]], axis=1)
    bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=tangent.dtype)
    return jnp.concatenate([top, bottom], axis=0)


def se3_log(T: jax.Array) -> jax.Array:
    """6-vector tangent ``(v, w)`` of a ``(4, 4)`` rigid transform (inverse of
    :func:`se3_exp` for rotation angles below pi)."""
    T = jnp.asarray(T)
    check_shape(T, (4, 4), "T")
    R, t = T[:3, :3], T[:3, 3]
    cos = jnp.clip((jnp.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    small = cos > 1.0 - 5e-7  # theta < 1e-3
    # safe where: arccos' is infinite at cos = 1, the identity (theta^2 ~ 2 (1 - cos))
    theta = jnp.arccos(jnp.where(small, 0.0, cos))
    sin = jnp.where(small, 1.0, jnp.sin(theta))
    scale = jnp.where(small, 0.5 + (1.0 - cos) / 6.0, theta / (2.0 * sin))
    w = scale * jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    W = _hat(w)
    theta_sq = jnp.sum(w * w)
    a, b, _ = _rotation_coefficients(theta_sq)
    ts = jnp.where(small, 1.0, theta_sq)
    d = jnp.where(small, 1.0 / 12.0 + theta_sq / 720.0, (1.0 - a / (2.0 * b)) / ts)
    V_inv = jnp.eye(3, dtype=T.dtype) - 0.5 * W + d * (W @ W)
    return jnp.concatenate([V_inv @ t, w])


def compose(T_c_b: jax.Array, T_b_a: jax.Array) -> jax.Array:
    """``T_c_a = T_c_b @ T_b_a``, both ``(4, 4)``."""
    check_shape(T_c_b, (4, 4), "T_c_b")
    check_shape(T_b_a, (4, 4), "T_b_a")
    return T_c_b @ T_b_a


def invert(T_b_a: jax.Array) -> jax.Array:
    """Inverse of a rigid ``(4, 4)`` transform, using ``R^T`` (no general inverse)."""
    check_shape(T_b_a, (4, 4), "T_b_a")
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    top = jnp.concatenate([R.T, (-R.T @ t)[:, None]], axis=1)
    return jnp.concatenate([top, T_b_a[3:4]], axis=0)


def transform_points(T_b_a: jax.Array, points_a: jax.Array) -> jax.Array:
    """Apply a ``(4, 4)`` transform to ``(N, 3)`` points."""
    check_shape(T_b_a, (4, 4), "T_b_a")
    _check_points(points_a, "points_a")
    return points_a @ T_b_a[:3, :3].T + T_b_a[:3, 3]


def _check_points(points, name: str) -> None:
    check_shape(points, (..., 3), name)

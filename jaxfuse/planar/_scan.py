"""Planar scans: polar -> Cartesian, lidar -> camera frame, the scan plane, slicing."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._checks import check_shape
from ..geometry import transform_points

__all__ = ["LidarPlane", "ScanInCamera", "fit_plane", "scan_from_polar", "scan_to_camera",
           "slice_cloud"]


class LidarPlane(NamedTuple):
    """The scan plane in the camera frame: points ``p`` with ``normal · p = offset``.

    normal: ``(3,)`` unit vector, oriented towards camera ``-y`` (up). offset: metres.
    """

    normal: jax.Array
    offset: jax.Array


class ScanInCamera(NamedTuple):
    """A planar scan in the camera frame.

    points: ``(N, 3)`` metres. valid: ``(N,)`` bool. plane: the :class:`LidarPlane`.
    """

    points: jax.Array
    valid: jax.Array
    plane: LidarPlane


def scan_from_polar(angles: jax.Array, ranges: jax.Array, *, valid: jax.Array | None = None
                    ) -> tuple[jax.Array, jax.Array]:
    """``(N,)`` bearings (radians, from the lidar x axis towards y) and ranges (metres)
    -> ``(N, 3)`` points in the lidar frame (``z = 0``) and their ``(N,)`` mask.

    Ranges that are not finite and positive are invalid (their points are zeros).
    """
    angles, ranges = jnp.asarray(angles), jnp.asarray(ranges)
    if angles.ndim != 1 or angles.shape != ranges.shape:
        raise ValueError(f"angles and ranges must be (N,) arrays of one shape, got "
                         f"{angles.shape} and {ranges.shape}")
    ok = jnp.isfinite(ranges) & (ranges > 0) & jnp.isfinite(angles)
    if valid is not None:
        ok = ok & jnp.asarray(valid, dtype=bool)
    r = jnp.where(ok, ranges, 0.0)
    a = jnp.where(ok, angles, 0.0)
    points = jnp.stack([r * jnp.cos(a), r * jnp.sin(a), jnp.zeros_like(r)], axis=-1)
    return points, ok


def _orient_up(normal: jax.Array) -> jax.Array:
    return jnp.where(normal[1] > 0, -normal, normal)


def scan_to_camera(points_lidar: jax.Array, valid: jax.Array, T_cam_lidar: jax.Array
                   ) -> ScanInCamera:
    """Map ``(N, 3)`` lidar-frame scan points into the camera with ``T_cam_lidar`` (4x4).

    The scan plane is the lidar's ``z = 0`` plane: normal ``R e_z`` through the lidar
    origin ``t`` (its height in the camera frame is ``-offset`` along the normal).
    Differentiable in ``T_cam_lidar``.
    """
    if T_cam_lidar.shape != (4, 4):
        raise ValueError(f"T_cam_lidar must be (4, 4), got {T_cam_lidar.shape}")
    _check_scan(points_lidar, valid)
    points = transform_points(T_cam_lidar, points_lidar)
    normal = _orient_up(T_cam_lidar[:3, 2])
    return ScanInCamera(points, valid, LidarPlane(normal, normal @ T_cam_lidar[:3, 3]))


def fit_plane(points: jax.Array, valid: jax.Array) -> LidarPlane:
    """Least-squares plane through the valid ``(N, 3)`` points (no gradient: it only
    selects which camera points form the slice)."""
    _check_scan(points, valid)
    points, valid = finite_scan(jax.lax.stop_gradient(points), jax.lax.stop_gradient(valid))
    w = valid.astype(points.dtype)
    n = jnp.maximum(jnp.sum(w), 1.0)
    centroid = jnp.sum(points * w[:, None], axis=0) / n
    centred = (points - centroid) * w[:, None]
    _, vecs = jnp.linalg.eigh(centred.T @ centred / n + 1e-9 * jnp.eye(3, dtype=points.dtype))
    normal = _orient_up(vecs[:, 0])
    return LidarPlane(normal, normal @ centroid)


def slice_cloud(points: jax.Array, valid: jax.Array, plane: LidarPlane, *, band: float
                ) -> jax.Array:
    """Mask of the camera points within ``band`` metres of the scan plane.

    points: ``(H, W, 3)`` organized cloud (camera frame). valid: ``(H, W)`` bool.
    Returns ``(H, W)`` bool.
    """
    return valid & (jnp.abs(points @ plane.normal - plane.offset) <= band)


def finite_scan(points: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(points, valid)`` with non-finite points invalid and every invalid point at the
    origin: a NaN pad point (masked or not) made the paper method's plane NaN, which
    then paired nothing."""
    valid = valid & jnp.all(jnp.isfinite(points), axis=-1)
    return jnp.where(valid[..., None], points, 0.0), valid


def _check_scan(points, valid) -> None:
    if not hasattr(points, "dtype") or not jnp.issubdtype(points.dtype, jnp.floating):
        raise ValueError(f"scan points must be a floating-point (N, 3) array (metres), got "
                         f"{getattr(points, 'dtype', type(points).__name__)}")
    check_shape(points, (None, 3), "scan points")
    if points.shape[0] == 0:
        raise ValueError("the scan holds no points (shape (0, 3)); pad a frame without "
                         "returns to a fixed length with scan_valid False")
    check_shape(valid, points.shape[:1], "scan mask")
    if valid.dtype != jnp.bool_:
        raise ValueError(f"scan mask must be boolean, got {valid.dtype}")

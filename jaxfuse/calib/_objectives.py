"""Differentiable lidar-camera consistency objectives.

Each objective takes a candidate extrinsic ``T_cam_lidar`` ``(4, 4)``, one frame's
data (an ``eqx.Module`` with fixed shapes and a point mask) and a
:class:`~jaxfuse.geometry.PinholeCamera`, and returns per-point ``residuals`` ``(N,)``
(pixels) with a ``valid`` ``(N,)`` mask; invalid points have residual 0 and no
gradient. Objectives are pure and work on one frame; batch frames with ``jax.vmap``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._losses import cauchy_weight
from ..geometry import PinholeCamera, project, transform_points
from ..sampling import bilinear

__all__ = ["STEREO_BIAS", "EdgeData", "MIData", "StereoData", "edge_residuals",
           "mutual_information", "stereo_bias", "stereo_residuals"]

STEREO_BIAS = ("offset", "column", "column2", "scale")
"""Nuisance terms of a stereo disparity error ``b0 + b1 x + b2 x^2 + b3 d`` (pixels;
``x`` the normalised image column ``(u - cx) / fx``, ``d`` the disparity): a
rectification yaw between the two cameras shifts disparity by ``f * yaw * (1 + x^2)``;
a baseline or focal error scales it."""


class StereoData(eqx.Module):
    """One frame for :func:`stereo_residuals`.

    points: ``(N, 3)`` lidar points (metres, lidar frame); mask ``(N,)`` bool.
    disparity: ``(H, W)`` stereo disparity of the left camera (pixels, NaN invalid),
        possibly smoothed for a coarse stage.
    focal_baseline: ``f * B`` (pixels * metres), so that ``disparity = f * B / depth``.
    bias: ``(4,)`` float mask of the :data:`STEREO_BIAS` terms profiled out of the
        residuals (default none); bias_scale: Cauchy scale (pixels) of the weights of
        that fit.
    hold_bias_weights: differentiate that fit with its Cauchy weights held, as
        Gauss-Newton treats reweighted least squares: the same residuals, a Jacobian
        about 4 % from the exact one (KITTI 000000), computed in half the time.
        :func:`~jaxfuse.calib.calibrate` refines with it; the default (False) is the
        exact derivative.
    """

    points: jax.Array
    mask: jax.Array
    disparity: jax.Array
    focal_baseline: jax.Array
    bias: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(4, jnp.float32))
    bias_scale: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(1.0, jnp.float32))
    hold_bias_weights: bool = eqx.field(static=True, default=False)


def _raw_stereo(T_cam_lidar, data: StereoData, camera: PinholeCamera):
    """Residuals before the bias fit, their ``valid`` mask and the ``(N, 4)`` bias basis."""
    p = transform_points(T_cam_lidar, data.points)
    proj = project(p, camera, min_depth=0.5)
    d_stereo, ok = bilinear(data.disparity, proj.uv)
    z = jnp.where(proj.valid, proj.depth, 1.0)
    valid = data.mask & proj.valid & ok
    r = jnp.where(valid, data.focal_baseline / z - d_stereo, 0.0)
    x = jnp.where(valid, (proj.uv[:, 0] - camera.cx) / camera.fx, 0.0)
    d = jnp.where(valid, d_stereo, 0.0)
    return r, valid, jnp.stack([jnp.ones_like(x), x, x * x, d], axis=1)


def _fit_bias(r, valid, A, on, scale, iterations=3, hold=False):
    """Robust (Cauchy-weighted, ``iterations`` reweightings) fit ``r ~ A @ b`` over the
    terms ``on``; differentiable in ``r`` (so the profiled residuals are too), through
    the weights too unless ``hold``."""
    off = jnp.diag(1.0 - on)
    b = jnp.zeros(A.shape[1], r.dtype)
    for _ in range(iterations):
        w = jnp.where(valid, cauchy_weight(r - A @ b, scale), 0.0)
        if hold:
            w = jax.lax.stop_gradient(w)
        M = (A * w[:, None]).T @ A
        M = M * on[:, None] * on[None, :] + off + 1e-6 * jnp.eye(A.shape[1])
        b = jnp.linalg.solve(M, ((A * w[:, None]).T @ r) * on)
    return b


def stereo_bias(T_cam_lidar: jax.Array, data: StereoData, camera: PinholeCamera):
    """``(4,)`` coefficients of the :data:`STEREO_BIAS` terms enabled in ``data.bias``,
    fitted robustly to the disparity residuals at ``T_cam_lidar``: the lidar disparity
    ``f B / z`` exceeds the stereo one ``d`` by about ``b0 + b1 x + b2 x^2 + b3 d``
    (pixels; ``b3`` unitless). Zero where not enabled."""
    r, valid, A = _raw_stereo(T_cam_lidar, data, camera)
    return _fit_bias(r, valid, A, data.bias, data.bias_scale)


def stereo_residuals(T_cam_lidar: jax.Array, data: StereoData, camera: PinholeCamera):
    """Disparity of each projected lidar point minus the stereo disparity sampled there.

    Residual in pixels of disparity, ``f B / z_lidar - d_stereo(u, v)``: stereo noise is
    roughly constant in disparity, so this weighs points by how well stereo sees them.
    Works for a planar (2D) scan as well as a 3D cloud. The stereo bias terms enabled
    in ``data.bias`` are profiled out (fitted at every pose, see :func:`stereo_bias`),
    so a systematic disparity error does not pull the extrinsic.
    Returns ``(residuals, valid)``.
    """
    r, valid, A = _raw_stereo(T_cam_lidar, data, camera)
    b = _fit_bias(r, valid, A, data.bias, data.bias_scale, hold=data.hold_bias_weights)
    return jnp.where(valid, r - A @ b, 0.0), valid


class EdgeData(eqx.Module):
    """One frame for :func:`edge_residuals`.

    points: ``(N, 3)`` lidar points on depth discontinuities (lidar frame); mask ``(N,)``.
    distance: ``(H, W)`` distance (pixels) from each pixel to the nearest image edge,
        possibly smoothed and truncated (see :func:`jaxfuse.calib.edge_distance`), or
        ``(H, W, K)``: K such maps, e.g. one per edge orientation.
    channel: with a ``(H, W, K)`` distance, ``(N,)`` int32, the map each point is
        measured on (e.g. the orientation its lidar edge matches); None for one map.
    """

    points: jax.Array
    mask: jax.Array
    distance: jax.Array
    channel: jax.Array | None = None


def edge_residuals(T_cam_lidar: jax.Array, data: EdgeData, camera: PinholeCamera):
    """Image-edge distance (pixels) at each projected lidar edge point.

    Needs no stereo: lidar depth discontinuities should land on image edges.
    Returns ``(residuals, valid)``.
    """
    if (data.channel is None) != (data.distance.ndim == 2):
        raise ValueError("EdgeData needs a (H, W) distance map without channel, or a "
                         f"(H, W, K) stack with a channel per point; got distance "
                         f"{data.distance.shape} and channel "
                         f"{None if data.channel is None else data.channel.shape}")
    p = transform_points(T_cam_lidar, data.points)
    proj = project(p, camera, min_depth=0.5)
    dist, ok = bilinear(data.distance, proj.uv)
    if data.channel is not None:
        dist = jnp.take_along_axis(dist, data.channel[:, None], axis=1)[:, 0]
    valid = data.mask & proj.valid & ok
    return jnp.where(valid, dist, 0.0), valid


class MIData(eqx.Module):
    """One frame for :func:`mutual_information`.

    points ``(N, 3)``, mask ``(N,)``, intensity ``(N,)`` lidar reflectance scaled to
    ``[0, 1]``, grey ``(H, W)`` image intensity in ``[0, 1]``.
    """

    points: jax.Array
    mask: jax.Array
    intensity: jax.Array
    grey: jax.Array


def mutual_information(T_cam_lidar: jax.Array, data: MIData, camera: PinholeCamera, *,
                       bins: int = 16, bandwidth: float = 1.0):
    """Mutual information (nats) between lidar reflectance and image grey level.

    Joint histogram of ``bins x bins`` cells with Gaussian (Parzen) weights of
    ``bandwidth`` cells, so the estimate is differentiable in ``T_cam_lidar``.
    Returns ``(mi, num_points)``; maximise ``mi``.
    """
    p = transform_points(T_cam_lidar, data.points)
    proj = project(p, camera, min_depth=0.5)
    g, ok = bilinear(data.grey, proj.uv)
    valid = data.mask & proj.valid & ok
    w = valid.astype(jnp.float32)
    centres = (jnp.arange(bins, dtype=jnp.float32) + 0.5) / bins

    def parzen(x):
        k = jnp.exp(-0.5 * ((x[:, None] - centres[None, :]) * bins / bandwidth) ** 2)
        return k / jnp.maximum(jnp.sum(k, axis=1, keepdims=True), 1e-12)

    a = parzen(jnp.clip(data.intensity, 0.0, 1.0)) * w[:, None]
    b = parzen(jnp.clip(g, 0.0, 1.0))
    joint = a.T @ b
    joint = joint / jnp.maximum(jnp.sum(joint), 1e-12)
    pa, pb = jnp.sum(joint, axis=1), jnp.sum(joint, axis=0)
    outer = pa[:, None] * pb[None, :]
    pos = joint > 1e-12
    log_ratio = jnp.log(jnp.where(pos, joint, 1.0)) - jnp.log(jnp.where(pos, outer, 1.0))
    mi = jnp.sum(jnp.where(pos, joint * log_ratio, 0.0))
    return mi, jnp.sum(valid)

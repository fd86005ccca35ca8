"""Colour lidar points from a calibrated camera, with lens distortion and occlusion.

Pipeline for one scan and one image (batch with ``jax.vmap``):

1. :func:`project_points`: lidar points -> camera frame (``T_cam_lidar``) -> pinhole
   with OpenCV's radial-tangential distortion (``dist = k1, k2, p1, p2, k3``). A point
   is valid when it is in front of the camera (``z > min_depth``), inside the image,
   and where the distortion polynomial is still monotonic (beyond that, points far
   outside the field of view fold back into the image).
2. :func:`depth_image`: a sparse depth image, the nearest projected point per pixel.
3. :func:`visible`: z-buffer test: a point is hidden when a point nearer by more than
   ``max(min_gap, tolerance * depth)`` projects within ``radius`` pixels of it.
4. :func:`sample_bilinear`: the colour under each visible point.

:func:`colorize` runs all four (``method="robust"``, the default). ``method="paper"``
colours as the seed's node does: every projected point takes the colour of the pixel
nearest to it, with no occlusion test, so background points seen through a foreground
object's silhouette are painted with the object's colour. In both modes points behind
the camera are never coloured (the node projects them too, mirrored into the image).
Robust colours are differentiable with respect to the points and the extrinsic
(through ``uv``); the masks, and paper colours, are not.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_shape
from ._status import points_status
from .geometry import PinholeCamera, Projection, distort, project, transform_points
from .sampling import bilinear

__all__ = ["Colors", "colorize", "depth_image", "distort", "project_points",
           "render_overlay", "sample_bilinear", "visible"]


def project_points(points, T_cam_lidar, camera: PinholeCamera, *, dist=None,
                   min_depth: float = 0.1) -> Projection:
    """Project ``(N, 3)`` points (e.g. lidar frame) into a camera.

    T_cam_lidar: ``(4, 4)`` maps the points' frame into the camera frame (x right,
    y down, z forward). dist: optional ``(5,)`` OpenCV coefficients. Returns
    :class:`jaxfuse.geometry.Projection` (``uv`` pixels with centres at integers,
    ``depth`` = camera z in metres, ``valid``).
    """
    points = jnp.asarray(points)
    check_shape(points, (None, 3), "points")
    if not jnp.issubdtype(points.dtype, jnp.floating):  # (int points got an int rotation)
        raise ValueError(f"points must be floating point, got dtype {points.dtype}")
    dtype = jnp.promote_types(points.dtype, jnp.float32)  # (float16 as float32)
    T = jnp.asarray(T_cam_lidar)
    check_shape(T, (4, 4), "T_cam_lidar")
    for name, value in (("T_cam_lidar", T), ("dist", dist)):
        if value is not None and not isinstance(value, jax.core.Tracer) \
                and not np.isfinite(np.asarray(value)).all():
            raise ValueError(f"{name} holds NaN or infinite values")  # (nothing coloured)
    return project(transform_points(T.astype(dtype), points.astype(dtype)), camera,
                   min_depth=min_depth, dist=dist)


def _pixel_index(proj: Projection, camera: PinholeCamera):
    col = jnp.clip(jnp.round(proj.uv[:, 0]).astype(jnp.int32), 0, camera.width - 1)
    row = jnp.clip(jnp.round(proj.uv[:, 1]).astype(jnp.int32), 0, camera.height - 1)
    return row, col


def depth_image(proj: Projection, camera: PinholeCamera) -> tuple[jax.Array, jax.Array]:
    """Sparse ``(H, W)`` depth image (metres) of the nearest valid point per pixel, and
    its mask; empty pixels hold 0."""
    row, col = _pixel_index(proj, camera)
    npix = camera.height * camera.width
    pix = jnp.where(proj.valid, row * camera.width + col, npix)
    depth = jax.lax.stop_gradient(jnp.where(proj.valid, proj.depth, jnp.inf))
    zbuf = jax.ops.segment_min(depth, pix, num_segments=npix + 1)[:npix]
    zbuf = zbuf.reshape(camera.height, camera.width)
    mask = jnp.isfinite(zbuf)
    return jnp.where(mask, zbuf, 0.0), mask


def visible(proj: Projection, camera: PinholeCamera, *, radius: int = 1,
            tolerance: float = 0.05, min_gap: float = 0.0) -> jax.Array:
    """``(N,)`` bool: valid and not hidden, i.e. no valid point nearer by more than
    ``max(min_gap, tolerance * its depth)`` metres projects within ``radius`` pixels
    (a square window). A z-buffer test: lidar-camera parallax shows the camera a
    nearer surface where the lidar saw a farther one."""
    if not isinstance(radius, (int, np.integer)) or radius < 0:
        raise ValueError(f"radius must be a non-negative int (pixels), got {radius!r}")
    for name, value in (("tolerance", tolerance), ("min_gap", min_gap)):
        if not (isinstance(value, numbers.Real) and np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    depth, mask = depth_image(proj, camera)
    zbuf = jnp.where(mask, depth, jnp.inf)
    # a window past the image's size sees what one of its size sees (10**6 px ran for
    # minutes)
    size = 2 * min(radius, max(camera.height, camera.width)) + 1
    nearest = jax.lax.reduce_window(zbuf, jnp.inf, jax.lax.min, (size, size), (1, 1), "SAME")
    row, col = _pixel_index(proj, camera)
    own = jax.lax.stop_gradient(proj.depth)
    near = nearest[row, col]
    return proj.valid & (own <= jnp.maximum(near + min_gap, near * (1.0 + tolerance)))


def _as_channels(image) -> jax.Array:
    """``(H, W, C)`` float32 of an ``(H, W, C)`` or ``(H, W)`` image."""
    img = jnp.asarray(image, dtype=jnp.float32)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or min(img.shape) == 0:
        raise ValueError(f"image must have shape (H, W) or (H, W, C), none of them 0, got "
                         f"{img.shape}")
    return img


def sample_bilinear(image, uv) -> jax.Array:
    """Bilinear samples ``(N, C)`` float32 of an ``(H, W, C)`` (or ``(H, W)``) image at
    ``(N, 2)`` pixel coordinates (centres at integers; clamped at the border)."""
    img = _as_channels(image)
    h, w = img.shape[:2]
    uv = jnp.asarray(uv)
    check_shape(uv, (None, 2), "uv")
    uv = jnp.stack([jnp.clip(uv[:, 0], 0.0, w - 1.0), jnp.clip(uv[:, 1], 0.0, h - 1.0)], -1)
    return bilinear(img, uv)[0]


class Colors(NamedTuple):
    """Result of :func:`colorize`.

    rgb: ``(N, C)`` float32 colour in the image's units (0-255 for uint8); 0 where
        ``mask`` is False. mask: ``(N,)`` bool, the point was coloured.
    uv, depth: the projection (pixels, metres), for overlays.
    status: ``Status.OK``, or ``Status.NO_POINTS`` when no point was coloured.
    """

    rgb: jax.Array
    mask: jax.Array
    uv: jax.Array
    depth: jax.Array

    @property
    def status(self) -> jax.Array:
        """int32 :class:`~jaxfuse.Status` (a batch: one per frame)."""
        return points_status(self.mask, ndim=1)


def colorize(points, image, T_cam_lidar, camera: PinholeCamera, *, method: str = "robust",
             dist=None, valid=None, radius: int = 1, tolerance: float = 0.05,
             min_depth: float = 0.1) -> Colors:
    """Colour ``(N, 3)`` points from an ``(H, W, C)`` image of a calibrated camera.

    ``method="robust"``: projection with distortion (:func:`project_points`), a z-buffer
    occlusion test (:func:`visible`, ``radius`` pixels, relative ``tolerance``), bilinear
    colours. ``"paper"``: the same projection, the nearest pixel's colour, no occlusion
    test (``radius`` and ``tolerance`` unused). valid: optional ``(N,)`` mask of real
    points (e.g. ``to_points``'s mask). The image must match ``camera.height,
    camera.width``.
    """
    if method not in ("robust", "paper"):
        raise ValueError(f"method must be 'robust' or 'paper', got {method!r}")
    if not isinstance(camera, PinholeCamera):
        raise ValueError(f"camera must be a jaxfuse.PinholeCamera, got {type(camera).__name__}")
    dtype = getattr(image, "dtype", None)
    dtype = np.asarray(image).dtype if dtype is None else dtype  # (a list, a path)
    if not (jnp.issubdtype(dtype, jnp.number) or dtype == bool):
        raise ValueError("image must be an array of pixel values (H, W[, C]), such as "
                         f"cv2.imread's, got {type(image).__name__} of dtype {dtype}")
    image = jnp.asarray(image)
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"image has shape {image.shape[:2]}, camera expects "
                         f"({camera.height}, {camera.width})")
    proj = project_points(points, T_cam_lidar, camera, dist=dist, min_depth=min_depth)
    if valid is not None:
        valid = jnp.asarray(valid, dtype=bool)
        if valid.shape != proj.valid.shape:
            raise ValueError(f"valid must have shape {proj.valid.shape}, got {valid.shape}")
        proj = proj._replace(valid=proj.valid & valid)
    if method == "paper":
        row, col = _pixel_index(proj, camera)
        return Colors(jnp.where(proj.valid[:, None], _as_channels(image)[row, col], 0.0),
                      proj.valid, proj.uv, proj.depth)
    seen = visible(proj, camera, radius=radius, tolerance=tolerance)
    rgb = jnp.where(seen[:, None], sample_bilinear(image, proj.uv), 0.0)
    return Colors(rgb, seen, proj.uv, proj.depth)


def render_overlay(image, uv, depth, mask, *, max_depth: float | None = None,
                   dot: int = 2) -> np.ndarray:
    """Numpy figure helper: ``image`` (``(H, W, 3)`` uint8 RGB) darkened, with each masked
    point drawn as a ``dot``-pixel square coloured by depth (near = red, far = blue).
    Returns a new ``(H, W, 3)`` uint8 RGB image."""
    import cv2

    out = (np.asarray(image, dtype=np.float32) * 0.5).astype(np.uint8)
    if out.ndim == 2:
        out = np.repeat(out[..., None], 3, axis=2)
    mask = np.asarray(mask, bool)
    if not (np.shape(uv) == (len(mask), 2) and np.shape(depth) == mask.shape):
        raise ValueError(f"uv (N, 2), depth (N,) and mask (N,) must describe the same points, "
                         f"got {np.shape(uv)}, {np.shape(depth)} and {mask.shape}")
    uv = np.round(np.asarray(uv)[mask]).astype(np.int64)
    d = np.asarray(depth, dtype=np.float32)[mask]
    if len(d) == 0:
        return out
    top = float(max_depth) if max_depth else float(np.percentile(d, 95))
    level = np.clip(255.0 * (1.0 - d / max(top, 1e-6)), 0, 255).astype(np.uint8)
    colours = cv2.applyColorMap(level[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]  # BGR -> RGB
    order = np.argsort(-d)                                   # near points drawn last
    h, w = out.shape[:2]
    for dy in range(dot):
        for dx in range(dot):
            x = np.clip(uv[order, 0] + dx - dot // 2, 0, w - 1)
            y = np.clip(uv[order, 1] + dy - dot // 2, 0, h - 1)
            out[y, x] = colours[order]
    return out

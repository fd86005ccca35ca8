"""The composed correction: match, fit, apply, for one frame or a sequence."""

from __future__ import annotations

from collections import Counter

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._status import Status
from ..geometry import PinholeCamera
from ._fit import (DEFAULT_MAX_DEPTH, AffineInverseDepthColumn, Cauchy, DepthCorrection,
                   LeastSquares, QuadraticDepth, apply_correction, fit_depth_error)
from ._match import Matches, ProjectionMatcher, WindowMatcher
from ._scan import LidarPlane, _check_scan, finite_scan, scan_to_camera

__all__ = ["CorrectionResult", "correct_depth", "correct_depth_from_lidar",
           "correct_sequence", "describe", "describe_uncorrected", "method_parts"]


class CorrectionResult(eqx.Module):
    """Result of :func:`correct_depth` (leading ``T`` axis from :func:`correct_sequence`).

    depth: ``(H, W)`` corrected depth (metres), NaN exactly where the input was invalid
        or where the pixel comes out beyond range, corrected or not (see ``max_depth``
        of :func:`correct_depth`).
    model: the fitted :class:`DepthCorrection`.
    matched: ``(N,)`` bool, lidar points paired with a stereo depth by the matcher.
    matches: the :class:`Matches` (pairs used by the fit: ``matches.paired``).
    beyond_range: int32, valid input pixels that came out beyond range (returned NaN).
    status: ``model.status``, a :class:`~jaxfuse.Status` code.
    """

    depth: jax.Array
    model: DepthCorrection
    matched: jax.Array
    matches: Matches
    beyond_range: jax.Array

    @property
    def status(self) -> jax.Array:
        """int32 :class:`~jaxfuse.Status`: which model corrected the depth, or why not."""
        return self.model.status


# method -> (matcher, error model, loss, iterations, min_pairs, fallback)
_PARTS = ("matcher", "model", "loss", "iterations", "min_pairs", "fallback")
_METHODS = {
    "paper": (WindowMatcher(), QuadraticDepth(), LeastSquares(), 1, 3, False),
    "robust": (ProjectionMatcher(), AffineInverseDepthColumn(), Cauchy(), 8, 20, True),
}


def method_parts(method: str) -> dict:
    """The parts a ``method`` name stands for (matcher, model, loss, iterations,
    min_pairs, fallback); any of them can be overridden by keyword in
    :func:`correct_depth`."""
    if method not in _METHODS:
        raise ValueError(f"method must be one of {sorted(_METHODS)}, got {method!r}")
    return dict(zip(_PARTS, _METHODS[method]))


def _parts(method, overrides):
    parts = method_parts(method)
    parts.update({k: v for k, v in overrides.items() if v is not None})
    if not isinstance(parts["matcher"], eqx.Module):  # e.g. P.WindowMatcher(), not "window"
        raise ValueError(f"matcher must be a jaxfuse.planar matcher instance, such as "
                         f"WindowMatcher(), got {parts['matcher']!r}")
    return parts


def _fit(matches: Matches, p: dict, reshape=lambda a: a) -> DepthCorrection:
    paired = matches.paired
    column = jnp.where(paired, matches.camera_x / jnp.where(paired, matches.camera_depth, 1.0),
                       0.0)
    return fit_depth_error(reshape(matches.camera_depth), reshape(matches.lidar_depth),
                           reshape(paired), column=reshape(column), model=p["model"],
                           loss=p["loss"], iterations=p["iterations"], min_pairs=p["min_pairs"],
                           fallback=p["fallback"])


def _check_depth(depth, camera: PinholeCamera) -> None:
    if not isinstance(camera, PinholeCamera):
        raise ValueError(f"camera must be a jaxfuse.PinholeCamera, got {type(camera).__name__}")
    if not hasattr(depth, "dtype") or not jnp.issubdtype(depth.dtype, jnp.floating):
        raise ValueError(f"depth must be a floating-point array (metres), got "
                         f"{getattr(depth, 'dtype', type(depth).__name__)}")
    if depth.ndim != 2 or depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth must have shape ({camera.height}, {camera.width}) to match the "
                         f"camera, got {depth.shape}")


def correct_depth(depth: jax.Array, camera: PinholeCamera, scan_points_cam: jax.Array,
                  scan_valid: jax.Array, *, method: str = "robust",
                  plane: LidarPlane | None = None, matcher: eqx.Module | None = None,
                  model: eqx.Module | None = None, loss: eqx.Module | None = None,
                  iterations: int | None = None, min_pairs: int | None = None,
                  fallback: bool | None = None,
                  max_depth: float = DEFAULT_MAX_DEPTH) -> CorrectionResult:
    """Correct a stereo depth map with a planar lidar scan (one frame).

    depth: ``(H, W)`` stereo depth in metres (NaN or <= 0 invalid).
    camera: the left camera of the stereo pair.
    scan_points_cam: ``(N, 3)`` scan points in the camera frame (metres);
        scan_valid: ``(N,)`` bool. Pad ragged scans with invalid points.
    method: ``"robust"`` (default): lidar points in view, paired with the stereo
        depth where they project (not at stereo depth edges), Cauchy-weighted fit of
        ``1/Z = α/D + β + γ·x²`` (:class:`AffineInverseDepthColumn`, ``x`` the
        normalized image column), guarded: ``α`` or ``γ`` the pairs determine poorly
        is fixed, a fit no better than "no correction" is not applied, and pixels
        deeper than the pairs (``result.model.far_depth``) get the relative correction
        at the pairs' far end instead of an extrapolated one.
        ``"paper"``: slice + x-window matching + fill-in + least-squares quadratic.
    plane: the scan plane (used by the window matcher), default fitted to the scan.
    matcher, model, loss, iterations, min_pairs, fallback: override the method's parts
        (see :func:`fit_depth_error`).
    max_depth: metres; a pixel the correction puts at or beyond it (corrected
        inverse depth at most ``1/max_depth``, including at infinity or behind the
        camera), or that lies there uncorrected, comes back NaN and is counted in
        ``result.beyond_range``. Default
        :data:`DEFAULT_MAX_DEPTH` (1000 m); ``f·B / d_min`` for a rig whose smallest
        trustworthy disparity is ``d_min`` pixels.

    ``result.status`` (a :class:`~jaxfuse.Status`) says which model corrected the depth
    (full, or reduced by the guard), or why it was returned unchanged (fewer than
    ``min_pairs`` pairs, degenerate pairs, no gain). jit with the keyword
    options static; vmap over ``(depth, scan_points_cam, scan_valid)``.
    """
    _check_depth(depth, camera)
    _check_scan(scan_points_cam, scan_valid)
    if plane is not None and not isinstance(plane, LidarPlane):
        raise ValueError(f"plane must be a jaxfuse.planar.LidarPlane (from fit_plane) or None, "
                         f"got {plane!r}")
    p = _parts(method, dict(matcher=matcher, model=model, loss=loss, iterations=iterations,
                            min_pairs=min_pairs, fallback=fallback))
    scan_points_cam, scan_valid = finite_scan(scan_points_cam, scan_valid)
    matches = p["matcher"](depth, camera, scan_points_cam, scan_valid, plane=plane)
    fit = _fit(matches, p)
    corrected = apply_correction(depth, fit, camera=camera, max_depth=max_depth)
    return CorrectionResult(corrected, fit, matches.matched, matches,
                            _beyond_range(depth, corrected))


def describe(result: CorrectionResult, *, max_depth: float = DEFAULT_MAX_DEPTH) -> str:
    """One line for a concrete single-frame result (not inside ``jit``): pairs, status,
    coefficients, the depth beyond which the correction is held, and the pixels put
    beyond ``max_depth`` (the value the result was computed with)."""
    fit = result.model
    coeffs = np.round(np.asarray(fit.coeffs, dtype=np.float64), 5).tolist()
    far = float(fit.far_depth)
    held = f" (held beyond {far:.1f} m)" if np.isfinite(far) else ""
    return (f"{int(fit.n_pairs)} pairs, status {Status.name(fit.status)}, coeffs {coeffs}{held}, "
            f"{int(result.beyond_range)} pixels put beyond {max_depth:g} m (NaN)")


def describe_uncorrected(statuses) -> str | None:
    """A warning line for the frames whose depth came back as the stereo gave it
    (``TOO_FEW_PAIRS``, ``ILL_CONDITIONED``, ``NO_GAIN``), or ``None`` when every frame
    of ``statuses`` (one status per frame) was corrected."""
    statuses = np.atleast_1d(np.asarray(statuses))
    kept = [int(s) for s in statuses if not Status.corrects(s)]
    if not kept:
        return None
    if statuses.size == 1:
        return f"warning: the depth is not corrected, status {Status.name(kept[0])} " \
               f"({Status.message(kept[0])})"
    named = ", ".join(f"{n} {name}" for name, n in Counter(map(Status.name, kept)).items())
    return (f"warning: the depth is not corrected in {len(kept)} of {statuses.size} frames "
            f"({named}); each frame's status says why")


def _beyond_range(depth, corrected) -> jax.Array:
    """Valid (finite, positive) input pixels that came back NaN, over the last two axes."""
    lost = jnp.isfinite(depth) & (depth > 0) & ~jnp.isfinite(corrected)
    return jnp.sum(lost, axis=(-2, -1), dtype=jnp.int32)


def correct_depth_from_lidar(depth: jax.Array, camera: PinholeCamera,
                             scan_points_lidar: jax.Array, scan_valid: jax.Array,
                             T_cam_lidar: jax.Array, **options) -> CorrectionResult:
    """:func:`correct_depth` for a scan in the lidar frame, mapped with ``T_cam_lidar``
    ``(4, 4)``; differentiable with respect to ``T_cam_lidar`` (through the lidar
    depths and, in robust mode, the projected pixels). Options as in
    :func:`correct_depth`."""
    scan = scan_to_camera(scan_points_lidar, scan_valid, T_cam_lidar)
    return correct_depth(depth, camera, scan.points, scan.valid, plane=scan.plane, **options)


def correct_sequence(depths: jax.Array, camera: PinholeCamera, scan_points_cam: jax.Array,
                     scan_valid: jax.Array, *, pooled: bool = False, method: str = "robust",
                     matcher: eqx.Module | None = None, model: eqx.Module | None = None,
                     loss: eqx.Module | None = None, iterations: int | None = None,
                     min_pairs: int | None = None, fallback: bool | None = None,
                     max_depth: float = DEFAULT_MAX_DEPTH) -> CorrectionResult:
    """Correct a stack of frames, vectorized with ``jax.vmap`` (no Python loop).

    depths: ``(T, H, W)``; scan_points_cam: ``(T, N, 3)``; scan_valid: ``(T, N)``.
    pooled=False fits each frame on its own pairs; pooled=True fits one model to the
    pairs of all frames (for a rig whose error does not change over the sequence),
    then applies it to every frame. The result has a leading ``T`` axis on ``depth``,
    ``matched``, ``matches`` and ``beyond_range``; ``model`` has one too unless pooled.
    ``max_depth`` as in :func:`correct_depth`.
    """
    if depths.ndim != 3 or depths.shape[1:] != (camera.height, camera.width):
        raise ValueError(f"depths must have shape (T, {camera.height}, {camera.width}), got "
                         f"{depths.shape}")
    if depths.shape[0] == 0:
        raise ValueError("depths holds no frames (T = 0)")
    if scan_points_cam.ndim != 3 or scan_points_cam.shape[0] != depths.shape[0]:
        raise ValueError(f"scan_points_cam must have shape ({depths.shape[0]}, N, 3), got "
                         f"{scan_points_cam.shape}")
    if jnp.shape(scan_valid) != scan_points_cam.shape[:2]:
        raise ValueError(f"scan_valid must have shape {scan_points_cam.shape[:2]}, got "
                         f"{jnp.shape(scan_valid)}")
    options = dict(method=method, matcher=matcher, model=model, loss=loss,
                   iterations=iterations, min_pairs=min_pairs, fallback=fallback,
                   max_depth=max_depth)
    if not pooled:
        return jax.vmap(lambda d, s, v: correct_depth(d, camera, s, v, **options))(
            depths, scan_points_cam, scan_valid)
    _check_scan(scan_points_cam[0], scan_valid[0])
    p = _parts(method, {k: v for k, v in options.items() if k not in ("method", "max_depth")})
    matches = jax.vmap(lambda d, s, v: p["matcher"](d, camera, s, v))(
        depths, scan_points_cam, scan_valid)
    fit = _fit(matches, p, reshape=lambda a: a.reshape(-1))
    corrected = jax.vmap(lambda d: apply_correction(d, fit, camera=camera, max_depth=max_depth))(depths)
    return CorrectionResult(corrected, fit, matches.matched, matches,
                            _beyond_range(depths, corrected))

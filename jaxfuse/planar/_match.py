"""Pairing lidar points with stereo depth: the paper's window matcher, a projection
matcher for real data, and the paper's fill-in of unmatched lidar points.

Both matchers are small immutable pytrees with the same call,
``matcher(depth, camera, points_cam, valid, *, plane=None) -> Matches``, so
:func:`jaxfuse.planar.correct_depth` takes either.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..geometry import PinholeCamera, project, unproject
from ..sampling import bilinear
from ._scan import LidarPlane, fit_plane, slice_cloud

__all__ = ["Matches", "ProjectionMatcher", "WindowMatcher", "local_depth_ratio",
           "estimate_angular_step", "fill_missing", "sample_depth"]


class Matches(NamedTuple):
    """Lidar points and their stereo partners, ``(N,)`` each (camera frame, metres).

    lidar_x, lidar_depth: horizontal coordinate ``x`` and depth ``z`` of each lidar
        point (the paper's ``A_i``, ``B_i``).
    camera_x, camera_depth: the same of its partner camera point; meaningless where
        neither ``matched`` nor ``filled``.
    matched: bool, a partner was found (the paper's set E).
    filled: bool, unmatched (set F) but given a partner by :func:`fill_missing`.
    """

    lidar_x: jax.Array
    lidar_depth: jax.Array
    camera_x: jax.Array
    camera_depth: jax.Array
    matched: jax.Array
    filled: jax.Array

    @property
    def paired(self) -> jax.Array:
        """``(N,)`` bool: pairs that enter the fit."""
        return self.matched | self.filled


def estimate_angular_step(points: jax.Array, valid: jax.Array) -> jax.Array:
    """Median bearing step (radians) between neighbouring valid scan points, bearings
    ``atan2(x, z)`` in the camera frame. 0 with fewer than two valid points."""
    bearing = jnp.arctan2(points[:, 0], jnp.where(valid, points[:, 2], 1.0))
    s = jnp.sort(jnp.where(valid, bearing, jnp.inf))
    gaps = jnp.diff(s)
    ok = jnp.isfinite(gaps) & (gaps > 0)
    n = jnp.sum(ok)
    g = jnp.sort(jnp.where(ok, gaps, jnp.inf))
    return jnp.where(n > 0, g[jnp.maximum((n - 1) // 2, 0)], 0.0)


class WindowMatcher(eqx.Module):
    """The paper's step (a): slice, then nearest camera point in an x window.

    The stereo cloud is cut to the points within ``band`` metres of the scan plane.
    Each lidar point ``(A_i, B_i)`` takes, among the slice points with
    ``|x - A_i| <= Δ_i`` (``Δ_i = r_i·Δθ``, ``r_i = hypot(A_i, B_i)``), the one
    nearest in ``(x, z)``. Scalable: slice points are sorted by ``x`` once and each
    window is found by binary search. At most ``max_candidates`` points of a window
    are examined (evenly strided when it holds more); at most ``capacity`` slice
    points are kept (the first in raster order; the KITTI frame's ±0.1 m slice holds
    about 7,000, a ±0.2 m one 16,000). With ``fill`` the paper's step (b) follows.

    band: metres. angular_step: Δθ in radians; None estimates it from the scan.
    """

    band: float = eqx.field(static=True, default=0.1)
    angular_step: float | None = eqx.field(static=True, default=None)
    max_candidates: int = eqx.field(static=True, default=64)
    capacity: int = eqx.field(static=True, default=16384)
    fill: bool = eqx.field(static=True, default=True)

    def __call__(self, depth: jax.Array, camera: PinholeCamera, points: jax.Array,
                 valid: jax.Array, *, plane: LidarPlane | None = None) -> Matches:
        plane = fit_plane(points, valid) if plane is None else plane
        cloud, cloud_valid = unproject(depth, camera)
        in_slice = slice_cloud(cloud, cloud_valid, plane, band=self.band).reshape(-1)
        flat = cloud.reshape(-1, 3)
        cap = min(self.capacity, flat.shape[0])
        (idx,) = jnp.nonzero(in_slice, size=cap, fill_value=0)
        kept = jnp.arange(cap) < jnp.sum(in_slice)
        sx = jnp.where(kept, flat[idx, 0], jnp.inf)
        order = jnp.argsort(sx)
        sx, sz = sx[order], flat[idx, 2][order]

        a, b = points[:, 0], points[:, 2]
        step = estimate_angular_step(points, valid) if self.angular_step is None \
            else self.angular_step
        half = jnp.hypot(a, b) * step
        lo = jnp.searchsorted(sx, a - half, side="left")
        hi = jnp.searchsorted(sx, a + half, side="right")
        count = hi - lo
        k = self.max_candidates
        stride = jnp.maximum(1, (count + k - 1) // k)
        cand = lo[:, None] + stride[:, None] * jnp.arange(k)
        ok = cand < hi[:, None]
        cand = jnp.minimum(cand, cap - 1)
        cx, cz = sx[cand], sz[cand]
        d2 = jnp.where(ok, (cx - a[:, None]) ** 2 + (cz - b[:, None]) ** 2, jnp.inf)
        best = jnp.argmin(d2, axis=1)
        rows = jnp.arange(points.shape[0])
        matched = valid & ok[:, 0]
        m = Matches(a, b, jnp.where(matched, cx[rows, best], 0.0),
                    jnp.where(matched, cz[rows, best], 0.0), matched,
                    jnp.zeros_like(matched))
        return fill_missing(m, valid=valid) if self.fill else m


def fill_missing(matches: Matches, *, valid: jax.Array, min_separation: float = 1e-3
                 ) -> Matches:
    """The paper's step (b): give each unmatched valid lidar point a stereo depth.

    The three matched lidar points nearest to it in depth are taken; the parabola
    ``z = a x² + b x + c`` through their camera points ``(x, z)`` is evaluated at the
    lidar point's ``x``. Fallbacks: when two of the three camera ``x`` lie within
    ``min_separation`` metres, or the parabola leaves the band ``[z_min - s, z_max + s]``
    of the three depths (``s = z_max - z_min``; extrapolating far from close points),
    the mean of their depths is used; with fewer than three matches in total nothing
    is filled. ``valid``: ``(N,)`` lidar mask.
    """
    key = jnp.where(matches.matched, matches.lidar_depth, jnp.inf)
    order = jnp.argsort(key)
    sorted_depth = key[order]
    n_matched = jnp.sum(matches.matched)
    pos = jnp.searchsorted(sorted_depth, matches.lidar_depth)
    cand = pos[:, None] + jnp.arange(-3, 3)
    in_range = (cand >= 0) & (cand < n_matched)
    cand = jnp.clip(cand, 0, sorted_depth.shape[0] - 1)
    dist = jnp.where(in_range, jnp.abs(sorted_depth[cand] - matches.lidar_depth[:, None]),
                     jnp.inf)
    _, nearest = jax.lax.top_k(-dist, 3)
    j = order[jnp.take_along_axis(cand, nearest, axis=1)]  # (N, 3) matched lidar indices
    xs, zs = matches.camera_x[j], matches.camera_depth[j]
    x = matches.lidar_x[:, None]

    # Lagrange form of the parabola through the three points, safe when x repeat.
    diff = xs[:, :, None] - xs[:, None, :]
    distinct = jnp.all(jnp.abs(diff) + 2.0 * min_separation * jnp.eye(3) >= min_separation,
                       axis=(1, 2))
    diff_safe = jnp.where(jnp.eye(3, dtype=bool), 1.0, jnp.where(distinct[:, None, None],
                                                                   diff, 1.0))
    num = jnp.where(jnp.eye(3, dtype=bool), 1.0, x[:, :, None] - xs[:, None, :])
    basis = jnp.prod(num / diff_safe, axis=2)
    parabola = jnp.sum(basis * zs, axis=1)
    z_lo, z_hi = jnp.min(zs, axis=1), jnp.max(zs, axis=1)
    span = z_hi - z_lo
    sane = distinct & (parabola >= z_lo - span) & (parabola <= z_hi + span)
    depth = jnp.where(sane, parabola, jnp.mean(zs, axis=1))

    filled = valid & ~matches.matched & (n_matched >= 3)
    return matches._replace(
        camera_x=jnp.where(filled, matches.lidar_x, matches.camera_x),
        camera_depth=jnp.where(filled, depth, matches.camera_depth),
        filled=filled)


def sample_depth(depth: jax.Array, uv: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Bilinear sample of inverse depth at ``(N, 2)`` pixels (centres at integers).

    depth: ``(H, W)`` metres, NaN/<=0 invalid. Returns ``(N,)`` depth (1 where not
    ok) and ``(N,)`` ok: all four neighbours valid and inside. Differentiable in
    ``uv``.
    """
    s, ok = bilinear(depth, uv, of=_inverse_depth)
    ok = ok & (s > 0)
    return 1.0 / jnp.where(ok, s, 1.0), ok


def _inverse_depth(depth: jax.Array) -> jax.Array:
    """``1/depth``, NaN where the depth is invalid (NaN or <= 0)."""
    good = jnp.isfinite(depth) & (depth > 0)
    return jnp.where(good, 1.0 / jnp.where(good, depth, 1.0), jnp.nan)


def local_depth_ratio(depth: jax.Array, uv: jax.Array, *, radius: int = 2) -> jax.Array:
    """``(N,)`` ratio ``max/min`` of the depths in the ``(2·radius + 1)²`` pixels
    around each of the ``(N, 2)`` pixel positions (rounded); +inf where one of them is
    invalid (NaN or <= 0) or outside the image (so that a map padded with NaN gives
    the same). 1 on a fronto-parallel surface, large across a depth edge. Not
    differentiable (a selection test)."""
    h, w = depth.shape
    offsets = jnp.arange(-radius, radius + 1)
    rows = jnp.round(uv[:, 1]).astype(jnp.int32)[:, None] + offsets
    cols = jnp.round(uv[:, 0]).astype(jnp.int32)[:, None] + offsets
    inside = (((rows >= 0) & (rows < h))[:, :, None]
              & ((cols >= 0) & (cols < w))[:, None, :]).reshape(uv.shape[0], -1)
    # one flat gather (N·(2r+1)² reads); +inf marks invalid pixels and the max carries
    # it (not NaN: XLA's vectorized CPU reductions do not always propagate NaN)
    flat = (jnp.clip(rows, 0, h - 1)[:, :, None] * w
            + jnp.clip(cols, 0, w - 1)[:, None, :]).reshape(uv.shape[0], -1)
    window = depth.reshape(-1)[flat]
    window = jnp.where(inside & (window > 0) & jnp.isfinite(window), window, jnp.inf)
    hi, lo = jnp.max(window, axis=1), jnp.min(window, axis=1)
    return jnp.where(jnp.isfinite(hi), hi / lo, jnp.inf)


class ProjectionMatcher(eqx.Module):
    """Pairs each lidar point with the stereo depth where it projects (robust mode).

    Only lidar points in the camera's view with depth in ``[min_depth, max_depth]``
    metres are used; the stereo depth is sampled bilinearly (in inverse depth) at
    the projected pixel and the pair is kept when ``|D/Z - 1| <= max_rel_diff``.
    There is no choice among candidates, which would bias towards "no correction";
    the robust loss of the fit rejects the remaining outliers.

    Pairs at a stereo depth edge are dropped: where the ``(2·edge_radius + 1)²``
    stereo pixels around the projection are not all valid or their depths differ by
    more than a factor ``1 + max_edge`` (None: keep them). There, the stereo depth
    is least reliable (foreground fattening of block matching, lidar-camera
    parallax, bilinear mixing of two surfaces), and a few such pairs at the ends of
    the depth range can set the fit's slope ``α`` (``benchmarks/planar_eval.py
    --all-rings`` measures it on every ring of the shared frame).
    """

    max_rel_diff: float = eqx.field(static=True, default=0.3)
    min_depth: float = eqx.field(static=True, default=1.0)
    max_depth: float = eqx.field(static=True, default=80.0)
    max_edge: float | None = eqx.field(static=True, default=0.05)
    edge_radius: int = eqx.field(static=True, default=2)

    def __call__(self, depth: jax.Array, camera: PinholeCamera, points: jax.Array,
                 valid: jax.Array, *, plane: LidarPlane | None = None) -> Matches:
        del plane  # not needed: the projection decides
        proj = project(points, camera)
        z = proj.depth
        sampled, ok = sample_depth(depth, proj.uv)
        if self.max_edge is not None:
            uv = jax.lax.stop_gradient(proj.uv)
            ok = ok & (local_depth_ratio(depth, uv, radius=self.edge_radius) <= 1.0 + self.max_edge)
        z_safe = jnp.where(proj.valid, z, 1.0)
        matched = valid & proj.valid & ok & (z >= self.min_depth) & (z <= self.max_depth) \
            & (jnp.abs(sampled / z_safe - 1.0) <= self.max_rel_diff)
        x = points[:, 0]
        return Matches(x, z, jnp.where(matched, x * sampled / z_safe, 0.0),
                       jnp.where(matched, sampled, 1.0), matched, jnp.zeros_like(matched))

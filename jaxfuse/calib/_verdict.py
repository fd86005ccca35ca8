"""Whether a refinement can be trusted: checks measured on the refinement's own terms.

A refinement always returns a pose; whether the scene determined that pose is a
separate question. The checks here answer it from the data the last stage fitted:

- ``solver``: the last stage converged (or stopped at its step limit) on enough points;
- ``gain``: the answer fits significantly better than the start;
- ``restarts``: refined again from starts around the answer, the translation stages
  come back to it, and every such start fits significantly worse than the answer
  (a scene that determines the pose has one clear minimum there);
- ``starts``: whole refinements from the start moved a little land on the answer too
  (an answer that follows where the refinement began is one of several minima);
- ``lens``: at the answer, the fit is best without lens distortion: profiled over a
  radial distortion ``k1``, the best one scales the image's corners by less than a
  tolerance (an image left distorted fits best with the distortion it has, which the
  answer has partly absorbed; intrinsics a pose can imitate, such as a shifted principal
  point, it does not see);
- ``prior``: the change is within the drift the user expects (by default 6° / 40 cm,
  beyond the starts the refinement is measured to recover from);
- ``motion`` (frames whose points carry their time: a PCD's time field, or a KITTI
  scan's order, :func:`jaxfuse.io.sweep_time`): the sweep closes on itself at its
  seam (:func:`jaxfuse.io.seam_gap`): a lidar that moved during it, not deskewed,
  biases the answer.

Significance is judged on per-point loss differences grouped into image tiles (a
jackknife over tiles), because neighbouring points share an edge or a surface and are
not independent: ``z = mean / standard error``.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._program_store import stored_jit
from ..geometry import PinholeCamera, distort, invert, project, transform_points
from ._objectives import MIData, mutual_information
from ._refine import AXES, _all_residuals, _term_residuals
from ._views import pose_change

__all__ = ["Check", "Verdict", "corner_radius", "gain_z", "lens_fit", "mi_gain_z",
           "point_losses", "spread_by_axis", "undetermined_axes"]

TILES = (4, 8)
"""Rows and columns of the image tiles whose losses the jackknife leaves out in turn."""


@dataclass(frozen=True)
class Check:
    """One measured check: ``passed``, the ``value`` measured against its ``limit``
    (units in ``message``), and a one-line ``message`` with both."""

    name: str
    passed: bool
    value: float
    limit: float
    message: str


@dataclass(frozen=True)
class Verdict:
    """Whether a refinement is trusted, and why: ``checks`` in the order run (see the
    module docstring); ``undetermined`` names the tangent axes (:data:`AXES`) along
    which the restarts disagree beyond the tolerance; ``held`` those kept at the
    start (not refined: by the stages, or as undetermined); ``unmeasured``, one line a
    check the data could not feed (``"motion: ..."``), which the verdict then does not
    cover."""

    checks: tuple[Check, ...]
    undetermined: tuple[str, ...] = ()
    held: tuple[str, ...] = ()
    unmeasured: tuple[str, ...] = ()

    @property
    def trusted(self) -> bool:
        """True when every check passed."""
        return all(c.passed for c in self.checks)

    @property
    def reasons(self) -> tuple[str, ...]:
        """The messages of the failed checks (empty when trusted)."""
        return tuple(c.message for c in self.checks if not c.passed)

    def __str__(self) -> str:
        held = f" (held at the start: {'/'.join(self.held)})" if self.held else ""
        if self.trusted:
            return "trusted" + held + ": " + "; ".join(c.message for c in self.checks)
        return "untrusted" + held + ": " + "; ".join(self.reasons)


@stored_jit
def point_losses(T_cam_lidar, terms, camera: PinholeCamera):
    """Per-point robust loss of ``terms`` at ``T_cam_lidar`` (as :func:`cost` sums it:
    points out of view charged ``Term.outside``), their mask and the pixel each point
    projects to: ``(M,)``, ``(M,)`` bool, ``(M, 2)`` (NaN behind the camera)."""
    loss, mask, uv = [], [], []
    for t in terms:
        r, _, m = _term_residuals(t, T_cam_lidar, camera)
        p = transform_points(T_cam_lidar, t.data.points.reshape(-1, 3))
        proj = project(p, camera, min_depth=0.5)
        loss.append(0.5 * r * r)
        mask.append(m)
        uv.append(jnp.where(proj.depth[:, None] > 0, proj.uv, jnp.nan))
    return jnp.concatenate(loss), jnp.concatenate(mask), jnp.concatenate(uv)


def _tiles(uv, camera: PinholeCamera, tiles=TILES):
    """Tile index of each pixel ``(M, 2)``; points outside the image go to the nearest
    border tile (they still count, charged as out of view)."""
    uv = np.nan_to_num(np.asarray(uv, np.float64), nan=-1.0)
    rows, cols = tiles
    r = np.clip((uv[:, 1] * rows / camera.height).astype(int), 0, rows - 1)
    c = np.clip((uv[:, 0] * cols / camera.width).astype(int), 0, cols - 1)
    return r * cols + c


def gain_z(T_from, T_to, terms, camera: PinholeCamera, *, tiles=TILES) -> tuple[float, float]:
    """How much better ``T_to`` fits ``terms`` than ``T_from``: the mean per-point loss
    drop and its z (mean over its jackknife standard error, leaving out one image tile
    of ``tiles`` at a time, tiles taken where the points project at ``T_to``).
    ``z`` >= 2 is a drop that no tile's points alone account for; ``inf`` when every
    tile agrees exactly; 0 with fewer than two tiles holding points."""
    l0, m, _ = (np.asarray(a) for a in point_losses(jnp.asarray(T_from, jnp.float32),
                                                      terms, camera))
    l1, _, uv = (np.asarray(a) for a in point_losses(jnp.asarray(T_to, jnp.float32),
                                                     terms, camera))
    d = (l0 - l1)[m].astype(np.float64)
    if len(d) == 0:
        return 0.0, 0.0
    tile = _tiles(uv[m], camera, tiles)
    k = tiles[0] * tiles[1]
    s = np.bincount(tile, weights=d, minlength=k)
    n = np.bincount(tile, minlength=k).astype(np.float64)
    used = n > 0
    mean = float(s.sum() / n.sum())
    if used.sum() < 2:  # one tile: nothing to leave out
        return mean, 0.0
    left_out = (s.sum() - s[used]) / (n.sum() - n[used])
    return mean, _jackknife_z(mean, left_out)


def _jackknife_z(full, left_out) -> float:
    """``full / se`` with ``se`` the jackknife standard error of ``left_out`` (the
    statistic with each group left out in turn)."""
    g = len(left_out)
    if g < 2:
        return 0.0
    se = float(np.sqrt((g - 1) / g * np.sum((left_out - left_out.mean()) ** 2)))
    if se == 0.0:
        return float(np.inf) if full > 0 else 0.0
    return float(full / se)


@eqx.filter_jit
def _mi_without(T_cam_lidar, data, camera, keep):
    """Mutual information at ``T_cam_lidar`` with the points of ``keep`` ``(G, N)``
    only, one value per row."""
    def one(k):
        return mutual_information(T_cam_lidar, eqx.tree_at(lambda d: d.mask, data,
                                                           data.mask & k), camera)[0]
    return jax.vmap(one)(keep)


def mi_gain_z(T_from, T_to, data, camera: PinholeCamera, *, tiles=TILES) -> tuple[float, float]:
    """:func:`gain_z` for mutual information (``data`` an :class:`MIData`): the MI gained
    from ``T_from`` to ``T_to`` and its jackknife z, leaving out one image tile (where
    the points project at ``T_to``) at a time."""
    T_to = jnp.asarray(T_to, jnp.float32)
    proj = project(transform_points(T_to, data.points), camera, min_depth=0.5)
    mask = np.asarray(data.mask)
    tile = _tiles(np.asarray(proj.uv), camera, tiles)
    used = np.unique(tile[mask])
    keep = np.stack([np.ones_like(mask)] + [tile != k for k in used])
    gain = (np.asarray(_mi_without(T_to, data, camera, jnp.asarray(keep)), np.float64)
            - np.asarray(_mi_without(jnp.asarray(T_from, jnp.float32), data, camera,
                                     jnp.asarray(keep)), np.float64))
    return float(gain[0]), _jackknife_z(gain[0], gain[1:])


LENS_SCALES = np.linspace(-0.5, 0.5, 201)
"""Radial scale errors at the image corners (``k1 r_c^2``) that :func:`lens_fit` tries:
up to half the corner radius either way, in steps of 0.5 % (KITTI's colour lenses make
31 %; ``benchmarks/calib_eval.md`` on why the range does not stop at 40 %)."""


def corner_radius(camera: PinholeCamera) -> float:
    """The largest normalised radius ``sqrt(x^2 + y^2)`` of the image's corners."""
    u = (np.array([-0.5, camera.width - 0.5]) - float(camera.cx)) / float(camera.fx)
    v = (np.array([-0.5, camera.height - 0.5]) - float(camera.cy)) / float(camera.fy)
    return float(np.sqrt(np.max(u ** 2) + np.max(v ** 2)))


def _radially_moved(T, points, k1):
    """``points`` (``(..., 3)``, lidar frame) moved so that at ``T`` they project where a
    lens of radial distortion ``k1`` images them: camera-frame ``x, y`` scaled by
    ``1 + k1 (x^2 + y^2) / z^2`` (points within 0.5 m of the camera plane or behind it
    stay)."""
    p = transform_points(T, points)
    z = p[..., 2:]
    front = z > 0.5
    zs = jnp.where(front, z, 1.0)
    xy, _ = distort(p[..., :2] / zs, jnp.stack([k1, 0.0, 0.0, 0.0]))
    moved = jnp.concatenate([jnp.where(front, xy * zs, p[..., :2]), z], axis=-1)
    return transform_points(invert(T), moved)


@stored_jit
def _lens_costs(T, terms, camera, k1s):
    """The summed loss of ``terms`` at ``T`` with their points moved as by each radial
    distortion of ``k1s`` ``(K,)``: ``(K,)``."""
    def one(k1):
        moved = [eqx.tree_at(lambda t: t.data.points, t, _radially_moved(T, t.data.points, k1))
                 for t in terms]
        r, _, _ = _all_residuals(T, moved, camera)
        return 0.5 * jnp.sum(r * r)
    return jax.vmap(one)(k1s)


@eqx.filter_jit
def _lens_neg_mi(T, data, camera, k1s):
    """:func:`_lens_costs` for mutual information: ``-MI`` per ``k1``."""
    def one(k1):
        moved = eqx.tree_at(lambda d: d.points, data, _radially_moved(T, data.points, k1))
        return -mutual_information(T, moved, camera)[0]
    return jax.vmap(one)(k1s)


def lens_fit(T, fitted, camera: PinholeCamera) -> tuple[float, float]:
    """The radial distortion ``k1`` with which ``fitted`` (the terms of a stage, or its
    :class:`MIData`) fits best at ``T``, and the scale error it makes at the image's
    corners, ``k1 r_c^2`` (``r_c``: :func:`corner_radius`). Profiled over
    :data:`LENS_SCALES`, parabolic between grid points; 0 unless some distortion fits
    strictly better than none."""
    rc2 = corner_radius(camera) ** 2
    k1s = LENS_SCALES / rc2
    T = jnp.asarray(T, jnp.float32)
    fn = _lens_neg_mi if isinstance(fitted, MIData) else _lens_costs
    data = fitted if isinstance(fitted, MIData) else tuple(fitted)
    costs = np.asarray(fn(T, data, camera, jnp.asarray(k1s, jnp.float32)), np.float64)
    i, none = int(np.argmin(costs)), len(k1s) // 2
    if not costs[i] < costs[none]:
        return 0.0, 0.0
    k1 = k1s[i]
    if 0 < i < len(k1s) - 1:
        a, b, c = costs[i - 1:i + 2]
        if a - 2 * b + c > 0:
            k1 += 0.5 * (a - c) / (a - 2 * b + c) * (k1s[1] - k1s[0])
    return float(k1), float(k1 * rc2)


def spread_by_axis(T_ref, poses) -> tuple[np.ndarray, float, float]:
    """How far ``poses`` (``(K, 4, 4)``) lie from ``T_ref``: the largest ``|delta|`` per
    tangent axis of ``T_ref^-1 T`` (lidar frame; metres, radians), and the largest
    rotation (deg) and translation (cm) of any pose."""
    T_ref = np.asarray(T_ref, np.float64)
    worst = np.zeros(6)
    deg = cm = 0.0
    for T in poses:
        D = np.linalg.solve(T_ref, np.asarray(T, np.float64))
        w = _rotation_vector(D[:3, :3])
        worst = np.maximum(worst, np.abs(np.r_[D[:3, 3], w]))
        a, b = pose_change(T_ref, T)
        deg, cm = max(deg, a), max(cm, b)
    return worst, deg, cm


def _rotation_vector(R) -> np.ndarray:
    """Axis-angle vector (radians) of a rotation matrix."""
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.sin(angle)
    return axis / (2 * s) * angle if s > 1e-9 else 0.5 * axis


def undetermined_axes(worst, deg_tol, cm_tol) -> tuple[str, ...]:
    """Names of the axes whose spread ``worst`` (``(6,)``, metres / radians) exceeds
    the tolerances (degrees, centimetres)."""
    limit = np.r_[np.full(3, cm_tol / 100.0), np.full(3, np.radians(deg_tol))]
    return tuple(a for a, w, lim in zip(AXES, worst, limit) if w > lim)


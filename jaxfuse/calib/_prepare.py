"""Front end (numpy / OpenCV): the maps and point sets the objectives sample.

These run once per frame and stage, outside the differentiated path: they do not
depend on the extrinsic being refined.
"""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from .._checks import check_shape
from ..range_image import sort_rings
from ..stereo import to_grey
from ._objectives import EdgeData

__all__ = ["edge_data", "edge_distance", "fill_disparity", "lidar_edges", "smooth_disparity"]

ORIENTATIONS = ("upright", "level")
"""Image-edge orientations matched by the lidar edges found along rings, then across."""


def _blur_valid(disparity: np.ndarray, valid: np.ndarray, sigma: float):
    """Gaussian blurs (``sigma`` pixels) of the valid values and of the validity mask:
    their ratio is the normalised convolution, the second the valid weight. Wide blurs
    (``sigma`` > 4) run on a map shrunk by ``sigma // 2`` (a blur of about 2 px there)
    and are enlarged back, which makes :func:`fill_disparity` about 15x faster."""
    num = np.where(valid, disparity, 0).astype(np.float32)
    den = valid.astype(np.float32)
    factor = int(sigma // 2) if sigma > 4 else 1
    if factor == 1:
        return (cv2.GaussianBlur(num, (0, 0), sigma), cv2.GaussianBlur(den, (0, 0), sigma))
    h, w = num.shape
    small = (max(1, w // factor), max(1, h // factor))
    return tuple(cv2.resize(cv2.GaussianBlur(cv2.resize(a, small, interpolation=cv2.INTER_AREA),
                                             (0, 0), sigma / factor),
                            (w, h), interpolation=cv2.INTER_LINEAR) for a in (num, den))


def smooth_disparity(disparity: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing that ignores NaN (normalised convolution), ``sigma`` in pixels.

    Pixels where less than a fifth of the kernel's weight is valid stay NaN.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    if sigma <= 0:
        return disparity.copy()
    num, den = _blur_valid(disparity, np.isfinite(disparity), sigma)
    out = np.full_like(disparity, np.nan)
    keep = den > 0.2
    out[keep] = num[keep] / den[keep]
    return out


def fill_disparity(disparity: np.ndarray, *, margin: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """NaN holes of a disparity map filled by wider and wider normalised convolutions.

    Returns ``(filled, support)``: ``filled`` ``(H, W)`` float32 is finite wherever any
    pixel is valid, so a sample does not switch between valid and invalid as a point
    slides over a hole (a jump in cost that solvers exploit); ``support`` ``(H, W)``
    bool marks the original valid pixels at least ``margin`` pixels from a hole: select
    the points to fit there, and their samples stay on measured disparity.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(disparity)
    filled = disparity.copy()
    for sigma in (2.0, 8.0, 32.0, 128.0):
        hole = ~np.isfinite(filled)
        if not hole.any():
            break
        n, d = _blur_valid(disparity, valid, sigma)
        ok = hole & (d > 1e-4)
        filled[ok] = n[ok] / d[ok]
    size = 2 * int(margin) + 1
    support = cv2.erode(valid.astype(np.uint8), np.ones((size, size), np.uint8)) > 0
    return filled, support


def edge_distance(image: np.ndarray, *, sigma: float = 0.0, max_distance: float = 30.0,
                  blur: float = 1.0, edge_fraction: float = 0.1, orientation: str | None = None,
                  angle_deg: float = 20.0) -> np.ndarray:
    """Distance (pixels, float32 ``(H, W)``) to the nearest Canny edge of ``image``.

    ``blur`` (pixels) smooths the image before Canny; the Canny thresholds adapt to
    the image: the upper one keeps roughly the strongest ``edge_fraction`` of
    gradients, the lower one is half of it. The distance is truncated at
    ``max_distance`` and then Gaussian-smoothed with ``sigma`` (pixels), so that it is
    differentiable at the edges themselves; a large ``sigma`` gives a wide, coarse
    basin, a small one a precise optimum.

    ``orientation`` keeps only some edges, judged by their gradient direction:
    ``"upright"`` drops edges within ``angle_deg`` of horizontal, ``"level"`` those
    within ``angle_deg`` of vertical (the maps for the along-ring and the across-ring
    edges of :func:`lidar_edges`, ``split=True``).
    """
    edges = _canny(image, (orientation,), blur=blur, edge_fraction=edge_fraction,
                   angle_deg=angle_deg)[0]
    return _distance_to(edges, sigma, max_distance)


def edge_data(points: np.ndarray, rings: np.ndarray, image: np.ndarray, *,
              intensity: np.ndarray | None = None, sigma: float = 1.0,
              max_distance: float = 8.0, angle_deg: float = 20.0, blur: float = 1.0) -> EdgeData:
    """One frame's :class:`EdgeData` as a :func:`calibrate` stage builds it: the lidar edges
    (:func:`lidar_edges` of ``points`` ``(N, 3)``, ``rings`` ``(N,)`` and, if given,
    ``intensity`` ``(N,)``) found along rings measured on the distance map of the
    ``image``'s upright edges, those found across rings on that of its level ones
    (``(H, W, 2)``, a channel per point; ``sigma``, ``max_distance`` (pixels),
    ``angle_deg`` and ``blur`` as in :func:`edge_distance`). Every point is masked in."""
    lidar = lidar_edges(points, rings, intensity=intensity, split=True)
    maps = _canny(image, ORIENTATIONS, blur=blur, angle_deg=angle_deg)
    pts, channel, dist = _oriented(list(zip(lidar, maps)), sigma, max_distance)
    return EdgeData(jnp.asarray(pts), jnp.ones(len(pts), bool), jnp.asarray(dist),
                    jnp.asarray(channel))


def _oriented(pairs, sigma, max_distance):
    """``pairs`` of (lidar edge points ``(M_k, 3)``, image edges ``(H, W)`` bool), one
    per orientation, as float32 points ``(M, 3)``, int32 channels ``(M,)`` and the
    distance stack ``(H, W, K)`` (see :func:`_distance_to`)."""
    pts = np.concatenate([p for p, _ in pairs]).astype(np.float32)
    channel = np.repeat(np.arange(len(pairs), dtype=np.int32), [len(p) for p, _ in pairs])
    dist = np.stack([_distance_to(m, sigma, max_distance) for _, m in pairs], -1)
    return pts, channel, dist


def _canny(image, orientations, *, blur=1.0, edge_fraction=0.1, angle_deg=20.0):
    """Canny edges of ``image`` (``(H, W)`` bool), one map per entry of
    ``orientations`` (None: all edges; see :func:`edge_distance`)."""
    bad = [o for o in orientations if o not in ORIENTATIONS + (None,)]
    if bad:
        raise ValueError(f"orientation must be 'upright', 'level' or None, got {bad[0]!r}")
    grey = to_grey(image, "image")
    if blur > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    hi = max(float(np.percentile(np.hypot(gx, gy), 100 * (1 - edge_fraction))), 1.0)
    edges = cv2.Canny(grey, 0.5 * hi, hi, L2gradient=True) > 0
    r, c = np.nonzero(edges)
    steep = np.degrees(np.arctan2(np.abs(gy[r, c]), np.abs(gx[r, c])))  # 0: upright, 90: level
    keep = {None: np.ones(len(r), bool), "upright": steep <= 90.0 - angle_deg,
            "level": steep >= angle_deg}
    out = []
    for orientation in orientations:
        kept = np.zeros_like(edges)
        kept[r[keep[orientation]], c[keep[orientation]]] = True
        out.append(kept)
    return out


def _distance_to(edges, sigma, max_distance):
    """Distance map of an ``(H, W)`` bool edge map, truncated, then smoothed."""
    dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)
    dist = np.minimum(dist, max_distance).astype(np.float32)
    if sigma > 0:
        dist = cv2.GaussianBlur(dist, (0, 0), sigma)
    return dist


def lidar_edges(points: np.ndarray, rings: np.ndarray, *, intensity: np.ndarray | None = None,
                min_jump: float = 0.5, rel_jump: float = 0.1, max_gap_deg: float = 1.0,
                across_rings: bool = True, min_contrast: float = 0.25, split: bool = False):
    """``(M, 3)`` points on the depth discontinuities of a scan, and on its reflectance
    edges when ``intensity`` ``(N,)`` is given; with ``split``, ``(along, across)``:
    the edges found along rings and those found across them.

    A pair of neighbouring returns is an edge when the far one is farther by more than
    ``max(min_jump, rel_jump * range)`` metres. Neighbours are consecutive points of a
    ring (sorted by azimuth) and the azimuth-nearest point of the ring above and
    below, at most ``max_gap_deg`` apart in azimuth; across rings the jump must also
    be three times the step to the opposite ring, so that ground rings, whose ranges
    grow apart smoothly, are not edges. The true boundary lies somewhere between the
    two rays, so each edge point is placed at the foreground range on the ray halfway
    between them: the foreground return itself would sit up to a whole ring spacing
    (about 5 px on KITTI) inside the object and bias the fit. ``across_rings=False``
    keeps only the edges found along rings.

    Reflectance edges (paint, door frames, number plates: texture the camera sees too,
    often on near, flat surfaces that have no depth edge) are found along rings, where
    the mean reflectance (scaled by its 99th percentile) of two consecutive returns
    differs from that of the next two by more than ``min_contrast``, over a surface
    with no range step above ``rel_jump / 2`` of the range, halfway between the two
    middle returns. The windows either side of a step see half its contrast, so a
    step of more than twice ``min_contrast`` is marked three times, one azimuth step
    apart: strong steps weigh more (measured better on both shared rigs than one mark
    per step, ``benchmarks/calib_eval.md``). Across rings (unless ``across_rings`` is
    False) a step needs twice the contrast, between three-return means of a ring and
    the next (see :func:`_reflectance_edges`).

    An edge found along a ring is a boundary that crosses the ring, so in the image it
    is not level; one found across rings is not upright. Matching each kind only to
    image edges of its orientation (:func:`edge_distance` ``orientation``) keeps a
    silhouette from snapping onto a nearby roof line or kerb.
    """
    points = np.asarray(points, dtype=np.float64)[:, :3] if np.ndim(points) == 2 else None
    rings = np.asarray(rings)
    if points is None or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {np.shape(points)}")
    check_shape(rings, (len(points),), "rings")
    rings = _by_elevation(points, rings)
    r = np.linalg.norm(points, axis=1)
    az = np.arctan2(points[:, 1], points[:, 0])
    order = np.lexsort((az, rings))
    rs, azs, rg, ps = r[order], az[order], rings[order], points[order]
    gap = np.deg2rad(max_gap_deg)
    thr = np.maximum(min_jump, rel_jump * rs)
    along = [_depth_edges_along(ps, rs, azs, rg, thr, gap)]
    edges, below = _depth_edges_across(ps, rs, azs, rg, thr, gap, across_rings)
    across = [edges]
    if intensity is not None:
        inten = _check_intensity(intensity, len(points))
        hi = float(np.percentile(inten, 99)) or float(inten.max())
        if hi > 0:  # else no reflectance to compare
            steps = _reflectance_edges(ps, rs, azs, rg, inten[order] / hi, below, gap,
                                       0.5 * rel_jump, min_contrast)
            along.append(steps[0])
            across.append(steps[1])
    along, across = (np.concatenate(e).astype(np.float32) for e in (along, across))
    return (along, across) if split else np.concatenate([along, across])


def _check_intensity(intensity, n: int) -> np.ndarray:
    inten = np.asarray(intensity, np.float64)
    if inten.shape != (n,):
        raise ValueError(f"intensity must have shape ({n},), got {inten.shape}")
    if not np.isfinite(inten).all():
        raise ValueError("intensity contains NaN or infinite values")
    return inten


def _depth_edges_along(ps, rs, azs, rg, thr, gap) -> np.ndarray:
    """Boundary points of the range steps between consecutive returns of a ring
    (arrays sorted by ring, then azimuth; ``thr`` the step threshold per return)."""
    i = np.arange(len(rs) - 1)
    same = (rg[1:] == rg[:-1]) & (np.abs(azs[1:] - azs[:-1]) <= gap)
    a = same & (rs[1:] - rs[:-1] > thr[:-1])
    b = same & (rs[:-1] - rs[1:] > thr[1:])
    return _boundary(ps, rs, np.r_[i[a], i[b] + 1], np.r_[i[a] + 1, i[b]])


def _depth_edges_across(ps, rs, azs, rg, thr, gap, across_rings: bool):
    """Boundary points of the range steps to the azimuth-nearest return of the ring above
    or below (none unless ``across_rings``), and ``below`` ``(N,)``: the index of each
    return's neighbour in the next ring, -1 where none (found only with ``across_rings``)."""
    ids, starts = np.unique(rg, return_index=True)
    bounds = dict(zip(ids.tolist(), zip(starts, np.r_[starts[1:], len(rg)])))

    def nearest(lo, hi, other):
        """Index (into the sorted arrays) of the azimuth-nearest point of ring ``other``."""
        if other not in bounds or bounds[other][1] - bounds[other][0] < 2:
            return np.full(hi - lo, -1)
        c, d = bounds[other]
        az_o = azs[c:d]
        j = np.clip(np.searchsorted(az_o, azs[lo:hi]), 1, len(az_o) - 1)
        j = np.where(np.abs(azs[lo:hi] - az_o[j - 1]) < np.abs(azs[lo:hi] - az_o[j]), j - 1, j)
        return np.where(np.abs(azs[lo:hi] - az_o[j]) <= gap, c + j, -1)

    below = np.full(len(rs), -1)
    near_idx, far_idx = [np.zeros(0, int)], [np.zeros(0, int)]
    for ring, (lo, hi) in (bounds.items() if across_rings else ()):
        idx = np.arange(lo, hi)
        up, down = nearest(lo, hi, ring - 1), nearest(lo, hi, ring + 1)
        below[lo:hi] = down
        ok = (up >= 0) & (down >= 0)
        step_up = np.where(ok, rs[up] - rs[lo:hi], 0.0)
        step_down = np.where(ok, rs[down] - rs[lo:hi], 0.0)
        for far, step, other in ((up, step_up, step_down), (down, step_down, step_up)):
            e = ok & (step > thr[lo:hi]) & (step > 3.0 * np.abs(other))
            near_idx.append(idx[e])
            far_idx.append(far[e])
    return _boundary(ps, rs, np.concatenate(near_idx), np.concatenate(far_idx)), below


def _by_elevation(points, rings):
    """``rings`` renumbered ``0 .. n-1`` from the highest laser down (:func:`sort_rings`):
    :func:`lidar_edges` takes rings ``i - 1`` and ``i + 1`` for the lasers above and
    below ``i``, which laser ids in firing order (a VLP-16's) or a subset of rings are
    not, and pairs reflectance across rings with the laser below, so that ids running
    bottom-up would pair other returns than the same lasers numbered top-down."""
    return rings if len(rings) == 0 else sort_rings(points, rings)[0]


def _boundary(ps, rs, near, far):
    """``(M, 3)``: at the near return's range, the ray halfway between pairs of returns
    ``near``/``far`` (indices into ``ps`` with ranges ``rs``)."""
    mid = ps[near] / rs[near, None] + ps[far] / rs[far, None]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    return mid * rs[near, None]


def _reflectance_edges(ps, rs, azs, rg, inten, below, gap, rel_step, min_contrast, k=2):
    """Reflectance steps of a scan sorted by ring, then azimuth (``inten`` scaled to
    about ``[0, 1]``; ``below[i]``: the index of the next ring's azimuth-nearest return,
    -1 for none). Along a ring: midpoints between returns ``i - 1`` and ``i`` where the
    mean of the ``k`` returns before and of the ``k`` from ``i`` on differ by more than
    ``min_contrast``, all ``2k`` on one ring, at most ``gap`` radians apart and with
    range steps below ``rel_step`` times the range. Across rings: midpoints between a
    return and ``below`` where their means over three returns of their rings differ by
    more than twice ``min_contrast`` (different lasers, 0.4 deg apart on KITTI, whose
    reflectance also differs by the lasers' own gains), with the same range test.
    Returns the ``(M, 3)`` steps found along rings and those found across them."""
    if len(rs) < 2 * k:
        return np.zeros((0, 3)), np.zeros((0, 3))
    same = rg[1:] == rg[:-1]
    smooth = (same & (np.abs(azs[1:] - azs[:-1]) <= gap)
              & (np.abs(rs[1:] - rs[:-1]) <= rel_step * rs[:-1]))
    i = np.arange(k, len(rs) - k + 1)
    # steps i-k .. i+k-2 join the 2k returns
    joined = np.lib.stride_tricks.sliding_window_view(smooth, 2 * k - 1).all(axis=1)
    c = np.concatenate([[0.0], np.cumsum(inten)])
    contrast = np.abs(c[i + k] - 2 * c[i] + c[i - k]) / k
    e = i[joined & (contrast > min_contrast)]
    along = 0.5 * (ps[e - 1] + ps[e])
    j = np.arange(len(rs))
    mean3 = (inten + inten[np.where(np.r_[False, same], j - 1, j)]
             + inten[np.where(np.r_[same, False], j + 1, j)]) / 3.0
    a, b = j[below >= 0], below[below >= 0]
    e = ((np.abs(rs[b] - rs[a]) <= rel_step * rs[a])
         & (np.abs(mean3[b] - mean3[a]) > 2.0 * min_contrast))
    return along, 0.5 * (ps[a[e]] + ps[b[e]])

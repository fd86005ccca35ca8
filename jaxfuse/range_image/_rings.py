"""Numpy helpers at the data edge: ring ids -> image rows, and ring ids for scans
that carry none."""

from __future__ import annotations

import numpy as np

from .._checks import check_metres, check_shape

__all__ = ["check_scan", "laser_ids", "rings_from_elevation", "sort_rings"]


def sort_rings(points, ring) -> tuple[np.ndarray, int]:
    """Renumber laser ids ``0 .. n-1`` by elevation, highest first.

    points: ``(N, 3)``; ring: ``(N,)`` integer ids in any order or numbering (VLP-16
    firing order, a subset such as every 4th ring). Returns ``(row (N,) int32, n)``
    ready for ``from_points(points, ring=row, rows=n, sorted_rings=True, ...)``.
    """
    points = _floating(points)
    ring = np.asarray(ring)
    check_shape(points, (None, 3), "points")
    check_shape(ring, (len(points),), "ring")
    if len(ring) == 0:
        raise ValueError("empty scan: no points")
    if ring.dtype.kind not in "iu":
        raise ValueError(f"ring must hold integer laser ids, got dtype {ring.dtype}")
    ids, inverse = _unique_ids(ring)
    el = np.arctan2(points[:, 2], np.sqrt(points[:, 0] ** 2 + points[:, 1] ** 2))
    finite = np.isfinite(el)  # a NaN point's ring is ranked by its other points
    el = np.where(finite, el, 0.0)
    with np.errstate(invalid="ignore"):  # a ring of NaN points only: ranked last
        mean_el = np.bincount(inverse, weights=el) / np.bincount(inverse, weights=finite)
    mean_el = np.where(np.isfinite(mean_el), mean_el, -np.inf)
    rank = np.empty(len(ids), np.int32)
    rank[np.argsort(-mean_el, kind="stable")] = np.arange(len(ids), dtype=np.int32)
    return rank[inverse], len(ids)


def rings_from_elevation(points, *, min_gap_deg: float = 0.05) -> tuple[np.ndarray, int]:
    """Laser ids for a scan without a ring field, from its points' elevation angles.

    Sensors whose points carry each laser's exact elevation (OpenCalib's 64-beam
    clouds, a VLP-16) put every return of a laser at one angle seen from the origin,
    so the sorted elevations fall into groups separated by the laser spacing (0.17 deg
    near the horizon on OpenCalib's lidar). Groups are split where consecutive sorted
    elevations differ by more than ``min_gap_deg``. Returns ``(row (N,) int32, n)``
    as :func:`sort_rings` does, 0 = highest laser.

    Raises ``ValueError`` when the groups are not clearly apart (a group spanning more
    than half the distance to its neighbour): an HDL-64's laser offsets spread one
    laser over degrees at short range, and KITTI scans need :func:`jaxfuse.io.recover_rings`.
    """
    points = np.asarray(points, dtype=np.float64)
    check_shape(points, (None, 3), "points")
    if len(points) == 0:
        raise ValueError("empty scan: no points")
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or infinite values")
    el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    order = np.argsort(-el, kind="stable")
    group = np.concatenate([[0], np.cumsum(-np.diff(el[order]) > min_gap_deg)])
    n = int(group[-1]) + 1
    row = np.empty(len(el), np.int32)
    row[order] = group
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, group, el[order])
    np.maximum.at(hi, group, el[order])
    centre, span = 0.5 * (lo + hi), hi - lo
    apart = -np.diff(centre)  # to the next lower group
    nearest = np.minimum(np.r_[np.inf, apart], np.r_[apart, np.inf])
    if n < 2 or np.any(span > 0.5 * nearest):
        widest = int(np.argmax(span))
        raise ValueError(
            f"cannot tell the lasers apart by elevation ({n} groups, one spanning "
            f"{span[widest]:.2f} deg): give a cloud with a ring (laser id) field")
    return row, n


def laser_ids(points, ring=None, *, source: str = "scan") -> np.ndarray:
    """``(N,)`` laser ids of a cloud: its ``ring`` field as given, or for a cloud without
    one (``ring=None``) the rows of :func:`rings_from_elevation` (0 = highest laser),
    whose error then names ``source`` (a file) and the missing field."""
    if ring is not None:
        return ring
    try:
        return rings_from_elevation(points)[0]
    except ValueError as err:
        raise ValueError(f"{source}: no ring field, and {err}") from None


_CHECK_SAMPLE = 8192  # points: a strided subset of about this many decides a normal scan
MAX_RINGS = 1024  # laser ids a scan may hold: spinning lidars have up to 128 lasers


def check_scan(points, row, *, cols: int, source: str = "scan") -> None:
    """A one-line ``ValueError`` naming ``source`` when a scan cannot form a range image
    to upsample: ``points`` ``(N, 3)`` with ``row`` ``(N,)`` from :func:`sort_rings`.
    Degenerate are more than :data:`MAX_RINGS` laser ids, an id that holds several
    lasers' returns (a ring field that does not number them), fewer than two rings with
    points, all points on one azimuth column (of ``cols`` over 360 degrees), and no two
    neighbouring rings with points at a shared column (nothing to interpolate between,
    e.g. a handful of stray points).

    The ids are counted on the whole scan, and the lasers' mixing is judged on a strided
    subset of about 8,192 points. Each other test can only pass more easily with more
    points, so the subset passing them clears the whole scan (0.3 against 4.2 ms on a
    KITTI scan); the whole scan is tested where the subset fails. A
    scan not in metres is refused too (:func:`jaxfuse._checks.check_metres`: the range
    filters are in metres)."""
    points = _floating(points)
    row = np.asarray(row)
    check_metres(points, source)
    if not np.isfinite(points).all():  # (the row test alone costs 3 ms on a KITTI scan)
        finite = np.isfinite(points).all(axis=1)
        points, row = points[finite], row[finite]
    wide = row.size and int(row.max()) - int(row.min()) >= MAX_RINGS  # (cheap first)
    if wide and (ids := len(_unique_ids(row)[0])) > MAX_RINGS:
        raise ValueError(f"{source}: {ids} distinct laser ids for {len(points)} points, more "
                         f"than the {MAX_RINGS} a scan may hold: its ring field does not "
                         "number the lasers; drop it (ids then come from elevation) or fix it")
    step = max(len(points) // _CHECK_SAMPLE, 1)
    if step == 1 or _degenerate(points[::step], row[::step], cols, source) is not None:
        why = _degenerate(points, row, cols, source)
        if why is not None:
            raise ValueError(why)
    why = _mixed_ring(points[::step], row[::step], source)
    if why is not None:
        raise ValueError(why)


_MIXED_SHARE = 0.25  # a laser id spread over a quarter of the scan's field is no laser


def _mixed_ring(points, row, source: str) -> str | None:
    """Why ``row`` does not number the lasers, or None: a ring whose points spread in
    elevation (4x their mean absolute deviation, the width of a uniform spread) over more
    than :data:`_MIXED_SHARE` of the scan's field (its rings' mean elevations) holds
    several lasers' returns. One laser spreads over 0-5 % of the field on the
    shared OpenCalib, Ouster and VLP-16 scans and 9-11 % on KITTI's HDL-64, whose lasers
    sit off its axis; a corrupt or foreign field (a return number, say) mixes the whole
    field into an id (84 % on the VLP-16 scan with every 7th or 50th id replaced)."""
    el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    _, index = _unique_ids(row)
    count = np.bincount(index)
    mean = np.bincount(index, weights=el) / np.maximum(count, 1)
    judged = count >= 10
    if np.count_nonzero(judged) < 2:
        return None
    dev = np.bincount(index, weights=np.abs(el - mean[index])) / np.maximum(count, 1)
    spread = np.where(judged, 4.0 * dev, 0.0)
    field = np.ptp(mean[judged])
    worst = int(np.argmax(spread))
    if spread[worst] <= max(_MIXED_SHARE * field, 1.0):
        return None
    return (f"{source}: one laser id holds points spread over {spread[worst]:.1f} deg of "
            f"elevation around {mean[worst]:.1f} deg, {spread[worst] / field:.0%} of the "
            f"scan's {field:.1f} deg: its ring field does not number the lasers; drop it "
            "(ids then come from elevation) or fix it")


def _degenerate(points, row, cols: int, source: str) -> str | None:
    """Why the finite ``points`` with rows ``row`` form no range image (see
    :func:`check_scan`), or None."""
    rings, ring_index = _unique_ids(row)
    if len(rings) < 2:
        return (f"{source}: {len(points)} points on {len(rings)} ring; a range image needs "
                "at least two rings to interpolate between")
    az = np.arctan2(points[:, 1], points[:, 0])
    col = np.clip(np.floor((np.pi - az) * (cols / (2 * np.pi))).astype(np.int64), 0, cols - 1)
    cells = np.zeros(len(rings) * cols, bool)  # the occupied (ring, column) cells
    cells[ring_index * cols + col] = True
    cells = cells.reshape(len(rings), cols)
    if np.count_nonzero(cells.any(axis=0)) < 2:
        return (f"{source}: all {len(points)} points lie on one azimuth (one of {cols} "
                "columns); nothing to interpolate along the rings")
    below = rings[1:] == rings[:-1] + 1  # consecutive ids: neighbouring rings
    if not (cells[:-1][below] & cells[1:][below]).any():
        return (f"{source}: {len(points)} points, but no two neighbouring rings have points "
                "at a shared azimuth; nothing to interpolate between (too few points for a "
                "range image)")
    return None


def _floating(points) -> np.ndarray:
    """``points`` as float32 when they are (as scans are: their trigonometry then costs
    half), else as float64."""
    points = np.asarray(points)
    return points.astype(np.result_type(points.dtype, np.float32), copy=False)


def _unique_ids(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(ids, return_inverse=True)`` for integer ids; by counting (no sort)
    when they are small non-negative numbers, as laser ids are (4 against 1 ms for a
    KITTI scan)."""
    if ids.size and ids.dtype.kind in "iu" and 0 <= ids.min() and ids.max() < 1 << 16:
        present = np.bincount(ids) > 0
        values = np.flatnonzero(present)
        lookup = np.cumsum(present) - 1
        return values.astype(ids.dtype), lookup[ids]
    return np.unique(ids, return_inverse=True)

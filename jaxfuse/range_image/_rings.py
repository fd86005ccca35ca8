"""Numpy helper at the data edge: ring ids -> image rows."""

from __future__ import annotations

import numpy as np

__all__ = ["sort_rings"]


def sort_rings(points, ring) -> tuple[np.ndarray, int]:
    """Renumber laser ids ``0 .. n-1`` by elevation, highest first.

    points: ``(N, 3)``; ring: ``(N,)`` integer ids in any order or numbering (VLP-16
    firing order, a subset such as every 4th ring). Returns ``(row (N,) int32, n)``
    ready for ``from_points(points, ring=row, rows=n, ...)``.
    """
    points = np.asarray(points, dtype=np.float64)
    ring = np.asarray(ring)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if ring.shape != (len(points),):
        raise ValueError(f"ring must have shape ({len(points)},), got {ring.shape}")
    if len(ring) == 0:
        raise ValueError("empty scan: no points")
    if ring.dtype.kind not in "iu":
        raise ValueError(f"ring must hold integer laser ids, got dtype {ring.dtype}")
    ids, inverse = np.unique(ring, return_inverse=True)
    el = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    mean_el = np.bincount(inverse, weights=el) / np.bincount(inverse)
    rank = np.empty(len(ids), np.int32)
    rank[np.argsort(-mean_el, kind="stable")] = np.arange(len(ids), dtype=np.int32)
    return rank[inverse], len(ids)

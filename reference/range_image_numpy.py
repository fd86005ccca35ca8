"""A vectorised numpy implementation of the range-image pipeline (reference).

The same steps as ``jaxfuse.range_image`` (``from_points`` -> ``upsample`` ->
``to_points``), written independently with numpy sorting instead of scatter-min; used
by ``tests/test_range_image.py`` as the reference and by ``benchmarks/range_speed.py``
as the speed baseline.
"""

from __future__ import annotations

import numpy as np


def from_points(points, ring, rows, cols):
    """Dict with ``points (rows, cols, 3)``, ``range``, ``mask``; nearest return wins."""
    points = np.asarray(points, np.float32)
    ring = np.asarray(ring)
    r = np.sqrt((points.astype(np.float32) ** 2).sum(1))
    ok = (ring >= 0) & (ring < rows) & (r >= 1e-3) & np.isfinite(points).all(1)
    el = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    cnt = np.bincount(ring[ok], minlength=rows)
    mean = np.where(cnt > 0, np.bincount(ring[ok], weights=el[ok], minlength=rows)
                    / np.maximum(cnt, 1), -np.inf)
    row_of_ring = np.empty(rows, np.int64)
    row_of_ring[np.argsort(-mean, kind="stable")] = np.arange(rows)
    az = np.arctan2(points[:, 1], points[:, 0])
    col = np.clip(np.floor((np.pi - az) * (cols / (2 * np.pi))).astype(np.int64), 0, cols - 1)
    idx = np.flatnonzero(ok)
    pix = row_of_ring[ring[idx]] * cols + col[idx]
    order = np.lexsort((idx, r[idx], pix))          # by pixel, then range, then index
    first = np.ones(len(order), bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    win = idx[order[first]]
    wpix = pix[order[first]]
    out = np.zeros((rows * cols, 3), np.float32)
    rng = np.zeros(rows * cols, np.float32)
    mask = np.zeros(rows * cols, bool)
    out[wpix], rng[wpix], mask[wpix] = points[win], r[win], True
    return {"points": out.reshape(rows, cols, 3), "range": rng.reshape(rows, cols),
            "mask": mask.reshape(rows, cols)}


def _rows(rows, k):
    m = np.arange((rows - 1) * k + 1)
    lo = np.minimum(m // k, rows - 2)
    return lo, ((m - lo * k) / k).astype(np.float32)


def upsample_paper(img, k, max_std=None):
    """The paper's steps (see ``jaxfuse.range_image._upsample``), vectorised."""
    P, R, M = img["points"], img["range"], img["mask"]
    rows, cols = R.shape
    lo, w = _rows(rows, k)
    hi = lo + 1
    R0 = np.where(M, R, 0.0)
    Z0 = np.where(M, P[..., 2], 0.0)
    r = (1 - w)[:, None] * R0[lo] + w[:, None] * R0[hi]
    z = (1 - w)[:, None] * Z0[lo] + w[:, None] * Z0[hi]
    # zero every row within +-k of an empty input pixel (row j*k of empty ring j)
    empty_rows = np.zeros(((rows - 1) * k + 1, cols), bool)
    for d in range(-k, k + 1):                       # 2k+1 shifted copies, not per point
        src = np.arange(rows) * k + d
        keep = (src >= 0) & (src < empty_rows.shape[0])
        empty_rows[src[keep]] |= ~M[keep]
    r = np.where(empty_rows, 0.0, r)
    keep = ~empty_rows
    if max_std is not None:
        blocks = r[: (rows - 1) * k].reshape(rows - 1, k, cols)
        drop = np.repeat(blocks.std(axis=1) > max_std, k, axis=0)
        keep[: (rows - 1) * k] &= ~drop
    omega = np.pi - (np.arange(cols) + 0.5) * (2 * np.pi / cols)
    rho = np.sqrt(np.maximum(r * r - z * z, 0.0))
    new = np.stack([rho * np.cos(omega), rho * np.sin(omega), z], -1).astype(np.float32)
    ring_row = (w == 0) | (np.arange(len(w)) == len(w) - 1)
    ring_of = np.where(w == 1, hi, lo)
    pts = np.where(ring_row[:, None, None], P[ring_of], new)
    pts = np.where(keep[..., None], pts, 0.0)
    return {"points": pts, "range": np.where(keep, r, 0.0), "mask": keep}


def _line_residual(a, b, c):
    d = b - a
    num = a[..., 0] * d[..., 1] - a[..., 1] * d[..., 0]
    den = c[..., 0] * d[..., 1] - c[..., 1] * d[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = num / den
    ok = (np.abs(den) > 1e-9 * (np.abs(num) + 1e-9)) & (lam > 0)
    return np.where(ok, np.abs(lam - 1), np.inf)


def _fill_gaps(P, R, M, gap_tol=0.05):
    """One-column gaps of a ring between two returns within ``gap_tol`` of each other:
    the planar midpoint of the two (stand-ins, never output)."""
    Pl, Rl, Ml = (np.roll(x, 1, axis=1) for x in (P, R, M))
    Pr, Rr, Mr = (np.roll(x, -1, axis=1) for x in (P, R, M))
    gap = ~M & Ml & Mr & (np.abs(Rl - Rr) <= gap_tol * np.minimum(Rl, Rr))
    with np.errstate(divide="ignore", invalid="ignore"):
        mid = (Rr[..., None] * Pl + Rl[..., None] * Pr) / (Rl + Rr)[..., None]
    P = np.where(gap[..., None], mid, P)
    return P, np.where(gap, np.linalg.norm(P, axis=-1), R), M | gap


def upsample_robust(img, k, max_std=0.6, planar_tol=0.08, planar_max_m=0.6):
    """Planar-exact chord interpolation with the four-ring edge test, vectorised."""
    real = img["mask"]
    P, R, M = _fill_gaps(img["points"], img["range"], real)
    rows, cols = R.shape
    rz = np.stack([np.hypot(P[..., 0], P[..., 1]), P[..., 2]], -1)
    planar = np.zeros((rows - 1, cols), bool)
    for j in range(rows - 1):                       # rows-1 ring pairs, whole rows at once
        if j >= 1:                                  # line j-1, j at ring j+1's ray
            res = _line_residual(rz[j - 1], rz[j], rz[j + 1])
            ok = M[j - 1] & M[j] & M[j + 1] & (res <= planar_tol)
            planar[j] |= ok & (np.where(ok, res, 0.0) * R[j + 1] <= planar_max_m)
        if j + 2 < rows:                            # line j+2, j+1 at ring j's ray
            res = _line_residual(rz[j + 2], rz[j + 1], rz[j])
            ok = M[j] & M[j + 1] & M[j + 2] & (res <= planar_tol)
            planar[j] |= ok & (np.where(ok, res, 0.0) * R[j] <= planar_max_m)
    both = M[1:] & M[:-1]
    jump = np.abs(R[1:] - R[:-1])
    rel = min(0.3 * max(1.0, max_std / 0.6), 1.0)  # the relative cap grows with max_std
    small = (jump / np.sqrt(12) <= max_std) & (jump <= rel * np.minimum(R[1:], R[:-1]))
    accepted = both & (planar | small)
    keep = accepted & (real[1:] | real[:-1])
    edge = ~accepted & (M[1:] | M[:-1])
    ring_ok = real.copy()
    ring_ok[:-1] &= ~edge
    ring_ok[1:] &= ~edge
    lo, w = _rows(rows, k)
    hi = lo + 1
    a = (1 - w)[:, None] * R[hi]
    b = w[:, None] * R[lo]
    den = np.where(a + b > 0, a + b, 1.0)
    new = (a[..., None] * P[lo] + b[..., None] * P[hi]) / den[..., None]
    at0 = (w == 0)[:, None]
    at1 = (w == 1)[:, None]
    mask = np.where(at0, ring_ok[lo], np.where(at1, ring_ok[hi], keep[lo]))
    pts = np.where(at0[..., None], P[lo], np.where(at1[..., None], P[hi], new))
    pts = np.where(mask[..., None], pts, 0.0).astype(np.float32)
    return {"points": pts, "range": np.where(mask, np.linalg.norm(pts, axis=-1), 0.0),
            "mask": mask}


def to_points(img):
    rows, cols = img["mask"].shape
    return img["points"].reshape(rows * cols, 3), img["mask"].reshape(rows * cols)

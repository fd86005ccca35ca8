"""New rows between the rings of a range image: the paper's method and a robust one.

``method="paper"`` reproduces Velasco-Sanchez et al.'s ``interpolated_lidar`` node
(ROS package ``lidar-camera-fusion``) step by step, for a factor ``k``:

1. Linear interpolation down each column (their ``arma::interp2`` with unchanged
   columns): ``(rows - 1) * k + 1`` rows; new row ``j*k + s`` is
   ``(1 - s/k) R[j] + (s/k) R[j+1]``, for range and for ``z``. Empty pixels enter as 0.
2. Every output row within ``+-k`` rows of an empty input pixel is zeroed (so a new row
   is dropped when either of its rings is empty, and a measured ring is dropped when
   it or a ring next to it is empty).
3. Standard-deviation filter (``max_std``, metres; their launch files use 5 and 100, the
   code default is 50): for each column and each block of the ``k`` rows
   ``j*k .. j*k + k - 1`` (measured ring ``j`` and the new rows below it), the
   population standard deviation of range (``sqrt(sum (r - mean)^2 / k)``, zeros
   included) above ``max_std`` drops the whole block, measured ring included. The
   last ring belongs to no block. (Their ``lidar_camera_node`` variant forgets the
   square root and the division by ``k``; we follow ``interpolated_lidar``.)
4. Back-projection of new pixels: ``x = sqrt(r^2 - z^2) cos w``, ``y = sqrt(r^2 - z^2)
   sin w``, ``z`` interpolated, ``w`` the column centre azimuth (``pi`` to ``-pi``).

Deliberate differences: rows come from ring ids (see :func:`from_points`), measured
pixels keep their measured coordinates (their node recomputes them from pixel centres),
and three loop-bound quirks of their code are not copied (no zeroing near the image's
top/bottom border, the filter skipping the last 5 columns, the last ``k`` rows never
back-projected), nor the fixed 0.6 degree pitch correction of their robot.

``method="robust"`` (default) differs in four ways, each measured on held-out rings
(``benchmarks/range_eval.py``):

* One-column gaps: when the image has more columns than the sensor has shots per
  revolution, or the rings fire at staggered azimuths (Ouster), a ring leaves empty
  pixels between two of its returns and two rings rarely share a column. An empty
  pixel whose left and right neighbours (same ring) agree in range within
  ``_GAP_TOL`` gets their planar midpoint as a stand-in for the tests and the
  interpolation below; it is never output itself, and new rows are only made in a
  column where at least one of the two rings has a real return.
* Planar-exact interpolation: a new pixel is the intersection of its ray (the
  normalised blend of the two ring directions) with the chord between the two ring
  points, ``p = ((1-w) r1 p0 + w r0 p1) / ((1-w) r1 + w r0)``. For any plane through
  both points (ground, walls) this is exact; it is linear in ``1/r``, not in ``r``.
* Edge test from four rings instead of a range threshold: the block between rings
  ``j`` and ``j+1`` is a surface when the line through rings ``j-1, j`` meets ring
  ``j+1``'s ray within ``planar_tol`` (relative range, default 8 %) and within
  ``_PLANAR_MAX_M`` (0.6 m; far away a relative bound alone accepts metres of
  curvature), or the line through ``j+2, j+1`` meets ring ``j``'s ray so. A block
  failing both is accepted only when its range step is small: ``|r1 - r0| /
  sqrt(12)`` (the population standard deviation of a linear ramp between the two
  rings, the paper's statistic for large ``k``) at most ``max_std`` metres (default
  1 m), and ``|r1 - r0|`` at most ``0.3 max(1, max_std / 0.6)`` (capped at 1) of the
  nearer range (0.5 at the default; 2 m at 3 m is an object's edge; a larger
  ``max_std`` relaxes both bounds together, so sweeping it reaches plain bilinear's
  coverage). So ground seen at grazing angles is kept however large its step.
* What a rejected block removes: its new rows, and the returns bordering it (a
  return next to a depth edge or an empty pixel is often a mixed return, and the
  directions just beside it are as likely to lie on the other side of the edge).
  Nothing else: unlike the paper, one empty pixel does not remove ``2k + 1`` rows,
  and a ring bordering only accepted blocks is never removed.

``method="linear"`` (linear in range, no filter) and ``method="nearest"`` (copy the
nearer ring's range) are the baselines of the evaluation.

Intensity, where the image has one (``from_points(..., intensity=)``): a measured pixel
keeps its own; a new pixel takes the two rings' intensities blended as its position is
(robust: by where it lies along the chord; paper and linear: by ``w``; nearest: the
nearer ring's). The paper's node carries none; this is ours.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._fusion import materialize, sum_small_axis
from ._image import RangeImage, _check_finite_table, column_azimuths

__all__ = ["upsample"]

METHODS = ("robust", "paper", "linear", "nearest")
_SQRT12 = math.sqrt(12.0)
ROBUST_MAX_STD = 1.0  # metres; default of method="robust" (benchmarks/range_eval.md)
_MAX_REL_STEP = 0.3   # a non-planar step above 30 % of the nearer range is an edge
_REL_STEP_FROM = 0.6  # metres: max_std up to which that holds; beyond, it grows in
#                       proportion to max_std, up to 100 %
_PLANAR_MAX_M = 0.6   # metres: the four-ring plane test's absolute residual bound
_SNAP = 1e-4          # target-beam weight this close to 0 or 1 takes the ring itself
_GAP_TOL = 0.05       # a one-column gap is filled when its neighbours agree within 5 %


def _target_rows(image: RangeImage, elevations):
    """``lo`` and per-column weight for a target beam table (radians)."""
    target = jnp.sort(jnp.asarray(elevations, dtype=jnp.float32))[::-1]
    el = jax.lax.stop_gradient(image.elevation)
    valid = image.mask
    count = jnp.sum(valid, axis=1)
    ring_el = jnp.sum(jnp.where(valid, el, 0.0), axis=1) / jnp.maximum(count, 1)
    ring_el = jnp.where(count > 0, ring_el, jnp.nan)
    rows = image.shape[0]
    above = jnp.sum(ring_el[None, :] >= target[:, None], axis=1)  # rings at or above
    inside = (above >= 1) & (above <= rows - 1) | (target == ring_el[rows - 1])
    lo = jnp.clip(above - 1, 0, rows - 2).astype(jnp.int32)
    # Per-column weight, so that each new point lands on the target elevation.
    e0, e1 = el[lo], el[lo + 1]
    fallback0, fallback1 = ring_el[lo][:, None], ring_el[lo + 1][:, None]
    e0 = jnp.where(valid[lo], e0, fallback0)
    e1 = jnp.where(valid[lo + 1], e1, fallback1)
    span = e0 - e1
    ok = jnp.abs(span) > 1e-7
    w = jnp.where(ok, (e0 - target[:, None]) / jnp.where(ok, span, 1.0), 0.0)
    w = jnp.clip(jnp.nan_to_num(w), 0.0, 1.0)
    return lo, w, inside[:, None]


def _unit(points, r):
    ok = r > 0
    return points / jnp.where(ok, r, 1.0)[..., None]


def _blend_direction(u0, u1, w):
    """Normalised blend of two unit directions (``(..., 3)``)."""
    u = (1.0 - w)[..., None] * u0 + w[..., None] * u1
    n = jnp.sqrt(jnp.maximum(sum_small_axis(u * u), 1e-20))
    return u / n[..., None]


def _chord_weights(r0, r1, w):
    """The weights ``(a, b)`` of ``p0`` and ``p1`` (unnormalised) where the blended ray
    meets the chord p0-p1, and their sum (1 where it is 0)."""
    a = (1.0 - w) * r1
    b = w * r0
    den = a + b
    return a, b, jnp.where(den > 0, den, 1.0)


def _lerp(x0, x1, t):
    return x0 + t * (x1 - x0)


def _chord(p0, r0, p1, r1, w):
    """Intersection of the blended ray with the chord p0-p1 (exact for planes)."""
    a, b, den = _chord_weights(r0, r1, w)
    return (a[..., None] * p0 + b[..., None] * p1) / den[..., None]


def _line_hits_ray(a, b, c):
    """Relative range residual ``|lambda - 1|`` where ``lambda * c`` lies on the line
    through ``a`` and ``b``; all ``(..., 2)`` points in a column's (rho, z) plane."""
    d = b - a
    num = a[..., 0] * d[..., 1] - a[..., 1] * d[..., 0]
    den = c[..., 0] * d[..., 1] - c[..., 1] * d[..., 0]
    ok = jnp.abs(den) > 1e-9 * (jnp.abs(num) + 1e-9)
    lam = num / jnp.where(ok, den, 1.0)
    return jnp.where(ok & (lam > 0), jnp.abs(lam - 1.0), jnp.inf)


def _planar_blocks(points, r, mask, planar_tol: float):
    """``(rows-1, cols)`` bool: the chord between rings j and j+1 follows a surface
    seen by three rings (j-1, j, j+1 or j, j+1, j+2): the line through two of them
    meets the third ring's ray within ``planar_tol`` (relative) and ``_PLANAR_MAX_M``
    metres of its return."""
    p = jax.lax.stop_gradient(points)
    m = mask
    rz = jnp.stack([jnp.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2), p[..., 2]], axis=-1)
    r = jax.lax.stop_gradient(r)
    pad = jnp.zeros_like(rz[:1])
    mpad = jnp.zeros_like(m[:1])
    rzp = jnp.concatenate([pad, rz, pad])          # index i+1 <-> ring i
    mp = jnp.concatenate([mpad, m, mpad])
    a, b, c, d = rzp[:-3], rzp[1:-2], rzp[2:-1], rzp[3:]   # rings j-1, j, j+1, j+2
    ma, mb, mc, md = mp[:-3], mp[1:-2], mp[2:-1], mp[3:]
    down = jnp.where(ma & mb & mc, _line_hits_ray(a, b, c), jnp.inf)   # at ring j+1
    up = jnp.where(mb & mc & md, _line_hits_ray(d, c, b), jnp.inf)     # at ring j

    def fits(res, rng):
        return (res <= planar_tol) & (res * rng <= _PLANAR_MAX_M)
    return fits(down, r[1:]) | fits(up, r[:-1])


def _fill_gaps(image: RangeImage):
    """Stand-in ``(points, range, mask, intensity)`` for the robust method: an empty
    pixel between two returns of its ring (columns ``c -+ 1``) that agree in range
    within ``_GAP_TOL`` holds their planar midpoint (the image wraps around in azimuth)
    and the mean of their intensities."""
    P, R, M = image.points, image.range, image.mask
    Pl, Rl, Ml = (jnp.roll(x, 1, axis=1) for x in (P, R, M))
    Pr, Rr, Mr = (jnp.roll(x, -1, axis=1) for x in (P, R, M))
    gap = ~M & Ml & Mr & (jnp.abs(Rl - Rr) <= _GAP_TOL * jnp.minimum(Rl, Rr))
    mid = _chord(Pl, Rl, Pr, Rr, 0.5)
    inten = image.intensity
    if inten is not None:
        mean = 0.5 * (jnp.roll(inten, 1, axis=1) + jnp.roll(inten, -1, axis=1))
        inten = jnp.where(gap, mean, inten)
    return (jnp.where(gap[..., None], mid, P), jnp.where(gap, _norm(mid), R), M | gap, inten)


def _check_options(image, factor, elevations, max_std, method, planar_tol):
    if not isinstance(image, RangeImage):
        raise ValueError(f"image must be a RangeImage (from from_points), got {type(image)}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if (factor is None) == (elevations is None):
        raise ValueError("give exactly one of factor= (int >= 1) or elevations= "
                         "(target beam table, radians)")
    if factor is not None and (not isinstance(factor, (int, np.integer))
                               or isinstance(factor, bool) or factor < 1):
        raise ValueError(f"factor must be a Python int >= 1 (static), got {factor!r}")
    if elevations is not None and method == "paper":
        raise ValueError("method='paper' is defined for a uniform factor only; use "
                         "factor= or method='robust' for a target beam table")
    if elevations is not None:  # (an empty, 2-D or NaN table made no points, or JAX's error)
        if jnp.ndim(elevations) != 1 or jnp.size(elevations) == 0:
            raise ValueError(f"elevations must be a 1-D table of at least one beam angle "
                             f"(radians), got shape {jnp.shape(elevations)}")
        _check_finite_table(elevations)
    if max_std is not None and not (isinstance(max_std, (int, float)) and max_std >= 0):
        raise ValueError(f"max_std must be a non-negative number of metres or None, "
                         f"got {max_std!r}")
    if not planar_tol > 0:
        raise ValueError(f"planar_tol must be positive, got {planar_tol!r}")
    if image.points.ndim != 3:
        raise ValueError("upsample takes one range image; batch with jax.vmap")
    if image.shape[0] < 2:
        raise ValueError(f"need at least 2 rows to interpolate, got {image.shape[0]}")


def upsample(image: RangeImage, *, factor: int | None = None, elevations=None,
             max_std: float | None = None, method: str = "robust",
             planar_tol: float = 0.08) -> RangeImage:
    """Interpolate new rows between the rings of a range image.

    image: from :func:`from_points`, ``(rows, cols)``.
    factor: static int ``k``: output has ``(rows - 1) * k + 1`` rows, ring ``j`` at row
        ``j * k`` (measured), ``k - 1`` new rows between consecutive rings.
    elevations: instead of ``factor``, a target beam table ``(M,)`` (radians, e.g. a
        64-beam sensor's angles for a 16-beam scan): ``M`` output rows, highest first,
        all interpolated; beams outside the scan's rings are masked.
    max_std: threshold in metres (semantics per method in the module docstring);
        ``None``: paper = no filter (their ``filter_output_pc: false``), robust =
        :data:`ROBUST_MAX_STD` (1 m).
    method: ``"robust"`` (default), ``"paper"``, or the baselines ``"linear"``,
        ``"nearest"``. planar_tol: relative residual of the robust edge test.

    Returns a :class:`RangeImage` whose ``measured`` tells measured from interpolated
    pixels. Pure and jit-able (options static); batch with ``jax.vmap``. Gradients of
    the output points with respect to the input points are finite.
    """
    _check_options(image, factor, elevations, max_std, method, planar_tol)
    if method == "robust" and max_std is None:
        max_std = ROBUST_MAX_STD
    if method == "paper":
        return _paper(image, factor, max_std)
    # The support feeds every new row: computed once (see materialize), not k times.
    support = materialize(_fill_gaps(image)) if method == "robust" else (
        image.points, image.range, image.mask, image.intensity)
    keep, ring_ok = _block_decisions(image, support, method, max_std, planar_tol)
    # Compute the decisions once per ring pair, not once per output pixel: XLA's CPU
    # fusion copies cheap producers into every consumer but not a sqrt, so the masks
    # pass through one (an identity on 0/1; measured 1.8x faster at x20).
    keep, ring_ok = (jnp.sqrt(x.astype(jnp.float32)) > 0.5 for x in (keep, ring_ok))
    if factor is not None:
        return _by_factor(image, support, factor, method, keep, ring_ok)
    return _to_beams(image, support, elevations, method, keep)


def _block_decisions(image: RangeImage, support, method: str, max_std, planar_tol):
    """``keep (rows-1, cols)``: make block j's new rows; ``ring_ok (rows, cols)``: keep the
    measured return. ``support``: ``(points, range, mask, intensity)`` the blocks are judged
    on."""
    P, R, M, _ = support
    both = M[1:] & M[:-1]
    if method != "robust":
        return both, image.mask
    jump = jnp.abs(R[1:] - R[:-1])
    rel = min(_MAX_REL_STEP * max(1.0, max_std / _REL_STEP_FROM), 1.0)
    small = (jump / _SQRT12 <= max_std) & (jump <= rel * jnp.minimum(R[1:], R[:-1]))
    planar = _planar_blocks(P, R, M, planar_tol)
    accepted = both & (planar | small)
    # New rows only in a column where at least one of the two rings has a real return.
    real = image.mask
    keep = accepted & (real[1:] | real[:-1])
    edge = ~accepted & (M[1:] | M[:-1])
    none = jnp.zeros_like(edge[:1])
    ring_ok = real & ~(jnp.concatenate([edge, none]) | jnp.concatenate([none, edge]))
    return keep, ring_ok


def _new_points(method, p0, r0, p1, r1, w):
    """Interpolated points between rings (arrays broadcast together), and the weight
    ``t`` of ring 1 in each (the intensity is blended by it)."""
    if method == "robust":  # t: where the point lies along the chord (unused: no cost)
        _, b, den = _chord_weights(r0, r1, w)
        return _chord(p0, r0, p1, r1, w), b / den
    u = _blend_direction(_unit(p0, r0), _unit(p1, r1), w)
    t = w if method == "linear" else (w > 0.5).astype(w.dtype)
    return u * _lerp(r0, r1, t)[..., None], t


def _blend_intensity(i0, i1, t, mask):
    """``(1 - t) i0 + t i1`` where ``mask``, else 0."""
    return jnp.where(mask, _lerp(i0, i1, t), 0.0)


def _stack_blocks(blocks, last):
    """``(rows-1, k, cols, ...)`` blocks + the last ring ``(cols, ...)`` -> output rows.

    (A concatenate fuses into the producers; padding the last ring to a whole block
    and slicing measured 3x slower under ``vmap``.)"""
    n, k = blocks.shape[:2]
    return jnp.concatenate([blocks.reshape(n * k, *blocks.shape[2:]), last[None]])


def _by_factor(image, support, k, method, keep, ring_ok) -> RangeImage:
    P, R, _, inten = support
    w = jnp.asarray(np.arange(k) / k, dtype=P.dtype)[None, :, None]      # (1, k, 1)
    new, t = _new_points(method, P[:-1, None], R[:-1, None], P[1:, None], R[1:, None], w)
    first = (np.arange(k) == 0)[None, :, None]
    mask = jnp.where(first, ring_ok[:-1, None], keep[:, None])
    pts = jnp.where(first[..., None], P[:-1, None], new)
    pts = jnp.where(mask[..., None], pts, 0.0)
    measured = first & image.measured[:-1, None] & mask
    if inten is not None:  # t = 0 on a block's first row, ring j itself
        inten = _stack_blocks(_blend_intensity(inten[:-1, None], inten[1:, None], t, mask),
                              jnp.where(ring_ok[-1], inten[-1], 0.0))
    mask = _stack_blocks(mask, ring_ok[-1])
    pts = _stack_blocks(pts, jnp.where(ring_ok[-1][:, None], P[-1], 0.0))
    measured = _stack_blocks(measured, image.measured[-1] & ring_ok[-1])
    return RangeImage(points=pts, range=_norm(pts), mask=mask, measured=measured,
                      intensity=inten)


def _to_beams(image, support, elevations, method, keep) -> RangeImage:
    lo, w, inside = _target_rows(image, elevations)
    hi = lo + 1
    P, R, _, inten = support
    p0, p1 = P[lo], P[hi]
    r0, r1 = R[lo], R[hi]
    new, t = _new_points(method, p0, r0, p1, r1, w)
    # A beam within float precision of a ring's own elevation is that ring.
    at0, at1 = w <= _SNAP, w >= 1.0 - _SNAP
    mask = jnp.where(at0, image.mask[lo], jnp.where(at1, image.mask[hi], keep[lo]))
    mask = mask & inside
    pts = jnp.where(at0[..., None], image.points[lo],
                    jnp.where(at1[..., None], image.points[hi], new))
    pts = jnp.where(mask[..., None], pts, 0.0)
    if inten is not None:  # a snapped beam is its ring, measured intensity and all
        i0, i1 = image.intensity[lo], image.intensity[hi]
        inten = jnp.where(at0, jnp.where(mask, i0, 0.0), jnp.where(
            at1, jnp.where(mask, i1, 0.0), _blend_intensity(inten[lo], inten[hi], t, mask)))
    return RangeImage(points=pts, range=_norm(pts), mask=mask, measured=jnp.zeros_like(mask),
                      intensity=inten)


def _norm(p):
    sq = sum_small_axis(p * p)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def _paper_drop(R, a0_zero, both, k: int, max_std: float):
    """Closed-form population std of each block's ``k`` range values (step 3).

    Block j holds ``v_0`` (ring j, or 0 when zeroed in step 2) and the linear values
    ``R_j + s (R_{j+1} - R_j) / k``, ``s = 1..k-1``; centred on ``R_j`` for precision.
    """
    d = R[1:] - R[:-1]
    v0 = jnp.where(a0_zero, -R[:-1], 0.0)
    s1 = v0 + d * ((k - 1) / 2.0)
    s2 = v0 * v0 + d * d * ((k - 1) * (2 * k - 1) / (6.0 * k))
    var = s2 / k - (s1 / k) ** 2
    return both & (var > max_std * max_std)


def _paper(image: RangeImage, k: int, max_std: float | None) -> RangeImage:
    """The paper's steps 1-4 (module docstring), in blocks of ``k`` rows."""
    P, M, inten = image.points, image.mask, image.intensity
    R = jnp.where(M, image.range, 0.0)
    Z = jnp.where(M, P[..., 2], 0.0)
    empty = ~M
    near = empty | jnp.concatenate([empty[1:], empty[-1:]]) | jnp.concatenate(
        [empty[:1], empty[:-1]])                           # ring or a neighbour empty
    both = M[1:] & M[:-1]
    keep = both                                            # step 2: new rows
    if max_std is not None:                                # step 3
        keep = keep & ~_paper_drop(R, near[:-1], both, k, max_std)
        ring_keep = ~near[:-1] & ~_paper_drop(R, near[:-1], both, k, max_std)
    else:
        ring_keep = ~near[:-1]
    w = jnp.asarray(np.arange(k) / k, dtype=R.dtype)[None, :, None]
    r = (1.0 - w) * R[:-1, None] + w * R[1:, None]       # step 1
    z = (1.0 - w) * Z[:-1, None] + w * Z[1:, None]
    rho_sq = r * r - z * z                                 # step 4
    pos = rho_sq > 0
    rho = jnp.where(pos, jnp.sqrt(jnp.where(pos, rho_sq, 1.0)), 0.0)
    omega = column_azimuths(image.shape[1])
    new = jnp.stack([rho * np.cos(omega), rho * np.sin(omega), z], axis=-1)
    first = (np.arange(k) == 0)[None, :, None]
    mask = jnp.where(first, ring_keep[:, None], keep[:, None])
    pts = jnp.where(first[..., None], P[:-1, None], new)
    pts = jnp.where(mask[..., None], pts, 0.0)
    rng = jnp.where(mask, r, 0.0)
    measured = first & image.measured[:-1, None] & mask
    last = ~near[-1]
    if inten is not None:  # linear in w, as range and z are
        inten = _stack_blocks(_blend_intensity(inten[:-1, None], inten[1:, None], w, mask),
                              jnp.where(last, inten[-1], 0.0))
    return RangeImage(points=_stack_blocks(pts, jnp.where(last[:, None], P[-1], 0.0)),
                      range=_stack_blocks(rng, jnp.where(last, R[-1], 0.0)),
                      mask=_stack_blocks(mask, last),
                      measured=_stack_blocks(measured, image.measured[-1] & last),
                      intensity=inten)

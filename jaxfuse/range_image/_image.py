"""The spherical range image of one lidar scan: build it from points, read points back.

Conventions
-----------
* Row 0 is the highest beam; rows follow the beams' elevation downwards. Rows come
  from ring (laser) ids or from a per-beam elevation table, never from rounding the
  elevation of each point onto a uniform grid (uneven beams such as the HDL-64's would
  alias: two rings in one row, one of them silently lost).
* Column ``c`` covers azimuths ``(pi - (c + 1) * 2pi / cols, pi - c * 2pi / cols]``:
  column 0 starts at ``+pi`` and azimuth decreases to ``-pi`` (the paper's order).
* Each pixel stores the full 3D point, so measured points keep their measured
  coordinates exactly; elevation and azimuth are derived from it.
"""

from __future__ import annotations

import functools
import math
import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_shape
from .._fusion import materialize
from .._status import points_status
from ..geometry import azimuth as _azimuth
from ..geometry import elevation as _elevation
from ..geometry import safe_norm

__all__ = ["RangeImage", "column_azimuths", "from_points", "to_points"]


class RangeImage(eqx.Module):
    """A range image of one scan (all arrays ``(rows, cols)`` unless noted).

    points: ``(rows, cols, 3)`` float32 lidar-frame point of each pixel (metres); zeros
        where ``mask`` is False.
    range: distance of that point from the sensor origin (metres); 0 where masked.
    mask: the pixel holds a point (measured or interpolated).
    measured: the pixel holds a measured return (a subset of ``mask``); False for
        pixels created by :func:`jaxfuse.range_image.upsample`.
    intensity: optional float32 intensity (reflectance) of each pixel's point, in the
        input's own units; 0 where masked. None when the scan came without one.

    Batch with ``jax.vmap``: a stacked ``RangeImage`` has a leading axis on every field.
    """

    points: jax.Array
    range: jax.Array
    mask: jax.Array
    measured: jax.Array
    intensity: jax.Array | None = None

    @property
    def status(self) -> jax.Array:
        """int32 :class:`~jaxfuse.Status`: ``OK``, or ``NO_POINTS`` for an image without a
        point (a batch: one per image)."""
        return points_status(self.mask, ndim=2)

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``."""
        return self.range.shape[-2:]

    @property
    def elevation(self) -> jax.Array:
        """Elevation of each pixel's point (radians; 0 where masked)."""
        return jnp.where(self.mask, _elevation(self.points), 0.0)

    @property
    def azimuth(self) -> jax.Array:
        """Azimuth ``atan2(y, x)`` of each pixel's point (radians; 0 where masked)."""
        return jnp.where(self.mask, _azimuth(self.points), 0.0)


def column_azimuths(cols: int) -> np.ndarray:
    """``(cols,)`` azimuth of each column centre: ``pi - (c + 0.5) * 2pi / cols``."""
    _check_shape_options(2, cols)
    return (math.pi - (np.arange(cols) + 0.5) * (2 * math.pi / cols)).astype(np.float32)


def _check_shape_options(rows, cols) -> None:
    for name, value in (("rows", rows), ("cols", cols)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive Python int (static), got {value!r}")
    if rows < 2:
        raise ValueError(f"rows must be at least 2 to form a range image, got {rows}")


def _ring_rows(ring, el, valid, rows, elevations, sorted_rings):
    """Row of each point from its ring id: rings sorted by elevation, highest first (or
    the ids themselves, ``sorted_rings``)."""
    ring = jnp.asarray(ring)
    if ring.shape != el.shape:
        raise ValueError(f"ring must have shape {el.shape} (one id per point), got {ring.shape}")
    if not jnp.issubdtype(ring.dtype, jnp.integer):
        raise ValueError(f"ring must hold integer laser ids, got dtype {ring.dtype}")
    ring = ring.astype(jnp.int32)
    valid = valid & (ring >= 0) & (ring < rows)
    ring_safe = jnp.where(valid, ring, 0)
    if sorted_rings:
        return ring_safe, valid
    if elevations is not None:
        table = jnp.asarray(elevations, dtype=jnp.float32)
        if table.shape != (rows,):
            raise ValueError(f"elevations must have shape ({rows},) (one angle per ring id, "
                             f"radians), got {table.shape}")
        _check_finite_table(table)
    else:
        # Mean elevation of each ring from its own points; empty rings sort last.
        w = valid.astype(jnp.float32)
        total = jax.ops.segment_sum(w * el, ring_safe, num_segments=rows)
        count = jax.ops.segment_sum(w, ring_safe, num_segments=rows)
        table = jnp.where(count > 0, total / jnp.maximum(count, 1.0), -jnp.inf)
    table = jax.lax.stop_gradient(table)
    order = jnp.argsort(-table, stable=True)           # row -> ring id
    row_of_ring = jnp.zeros(rows, jnp.int32).at[order].set(jnp.arange(rows, dtype=jnp.int32))
    return row_of_ring[ring_safe], valid


def _check_finite_table(table) -> None:
    """A beam table given as numbers must be finite (NaN put every point in row 0) and
    within +-90 degrees (one in degrees matched no beam)."""
    if isinstance(table, jax.core.Tracer):
        return
    table = np.asarray(table)
    if not np.isfinite(table).all():
        raise ValueError("elevations holds NaN or infinite angles")
    if table.size and np.abs(table).max() > np.pi / 2 + 1e-6:
        raise ValueError(f"elevations up to {np.abs(table).max():.1f} rad: beyond 90 degrees; "
                         "give them in radians")


def _table_rows(el, elevations, rows):
    """Row of each point: the nearest beam of a per-row elevation table."""
    table = jnp.asarray(elevations, dtype=jnp.float32)
    if table.shape != (rows,):
        raise ValueError(f"elevations must have shape ({rows},) (one angle per beam, radians) "
                         f"when ring is None, got {table.shape}")
    _check_finite_table(table)
    table = jnp.sort(jax.lax.stop_gradient(table))[::-1]  # row 0 = highest beam
    return jnp.argmin(jnp.abs(jax.lax.stop_gradient(el)[:, None] - table[None, :]), axis=1)


def _checked_points(points, min_range, max_range) -> jax.Array:
    """``points`` as a float32 (or wider) ``(N, 3)`` array, or a one-line error about them or
    the range window."""
    if not (isinstance(min_range, numbers.Real) and isinstance(max_range, numbers.Real)
            and 0 <= min_range < max_range):  # (a NaN max_range gave an empty image)
        raise ValueError(f"need 0 <= min_range < max_range (metres), got {min_range!r} and "
                         f"{max_range!r}")
    points = jnp.asarray(points)
    check_shape(points, (None, 3), "points")
    if points.shape[0] == 0:
        raise ValueError("points is empty (0, 3): give at least one point (a fixed-shape "
                         "batch pads with valid=False instead)")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        raise ValueError(f"points must be floating point, got dtype {points.dtype}")
    if points.dtype.itemsize < 4:  # float16 / bfloat16: ranges in metres need float32
        points = points.astype(jnp.float32)
    return points


def from_points(points, *, ring=None, elevations=None, rows: int, cols: int,
                valid=None, min_range: float = 1e-3, max_range: float = math.inf,
                sorted_rings: bool = False, intensity=None) -> RangeImage:
    """Build the range image of one scan; the nearest return wins each pixel.

    points: ``(N, 3)`` lidar-frame points (metres).
    ring: optional ``(N,)`` integer laser id in ``[0, rows)``; rows are the rings sorted
        by elevation (from ``elevations[ring]`` when given, else each ring's mean point
        elevation), highest first. Points with an id outside ``[0, rows)`` are ignored.
    elevations: ``(rows,)`` radians; with ``ring``, the elevation of each ring id; without
        ``ring``, the beam table: each point goes to the beam nearest its elevation.
    rows, cols: static image size. valid: optional ``(N,)`` bool (padding mask).
    min_range, max_range: returns outside ``[min_range, max_range]`` metres are ignored.
    sorted_rings: the ``ring`` ids are rows already, highest first (as
        :func:`sort_rings` returns them): each id is its row, and the kernel does not
        sort the rings again by their mean elevation (a third of this function's time
        on a 64-beam scan; see ``benchmarks/range_speed.md``). Not with ``elevations``.
    intensity: optional ``(N,)`` intensity (reflectance) of each point; each pixel keeps
        its winning point's (``RangeImage.intensity``).

    Pure and jit-able (``rows``/``cols`` static); batch with ``jax.vmap``. The z-buffer
    is a scatter-min (no sort): ties keep the lowest point index. Gradients flow to the
    winning points' coordinates.
    """
    _check_shape_options(rows, cols)
    points = _checked_points(points, min_range, max_range)
    if ring is None and elevations is None:
        raise ValueError("give ring= (laser id per point) or elevations= (beam table, "
                         "radians) so that rows follow the beams")
    if sorted_rings and (ring is None or elevations is not None):
        raise ValueError("sorted_rings=True takes ring= (rows, highest first, as sort_rings "
                         "returns them) and no elevations=")
    n = points.shape[0]
    if intensity is not None:
        intensity = jnp.asarray(intensity)
        check_shape(intensity, (n,), "intensity")
        intensity = jax.lax.stop_gradient(intensity.astype(jnp.float32))
    finite = functools.reduce(jnp.logical_and, [jnp.isfinite(points[:, i]) for i in range(3)])
    points = jnp.where(finite[:, None], points, 0.0)  # (safe where: no NaN in gradients)
    r = safe_norm(points)
    ok = finite & (r >= min_range) & (r <= max_range)
    if valid is not None:
        valid = jnp.asarray(valid)
        if valid.shape != (n,):
            raise ValueError(f"valid must have shape ({n},), got {valid.shape}")
        ok = ok & valid.astype(bool)
    points = jnp.where(ok[:, None], points, 0.0)
    el = _elevation(points)
    if ring is not None:
        row, ok = _ring_rows(ring, el, ok, rows, elevations, sorted_rings)
    else:
        row = _table_rows(el, elevations, rows)
    az = jax.lax.stop_gradient(_azimuth(points))
    col = jnp.floor((math.pi - az) * (cols / (2 * math.pi))).astype(jnp.int32)
    col = jnp.clip(col, 0, cols - 1)
    npix = rows * cols
    pix = jnp.where(ok, row * cols + col, npix)        # invalid points go to a spare slot
    r_key = jnp.where(ok, jax.lax.stop_gradient(r), jnp.inf)
    nearest = jax.ops.segment_min(r_key, pix, num_segments=npix + 1)
    index = jnp.arange(n, dtype=jnp.int32)
    is_min = ok & (r_key <= nearest[pix])
    winner = jax.ops.segment_min(jnp.where(is_min, index, n), pix, num_segments=npix + 1)[:npix]
    mask = winner < n
    safe = jnp.where(mask, winner, 0)
    pts = jnp.where(mask[:, None], points[safe], 0.0).reshape(rows, cols, 3)
    rng = jnp.where(mask, r[safe], 0.0).reshape(rows, cols)
    inten = None if intensity is None else jnp.where(
        mask, jnp.nan_to_num(intensity[safe]), 0.0).reshape(rows, cols)
    mask = mask.reshape(rows, cols)
    # Materialise the image: otherwise XLA fuses the work above into every pixel of a
    # later upsample (measured: 4x slower at x20).
    pts, rng, mask, inten = materialize((pts, rng, mask, inten))
    return RangeImage(points=pts, range=rng, mask=mask, measured=mask, intensity=inten)


def to_points(image: RangeImage) -> tuple[jax.Array, jax.Array]:
    """Points of a range image: ``(rows * cols, 3)`` (row-major) and a ``(rows * cols,)``
    mask. Measured pixels return their measured coordinates unchanged; masked pixels
    are zeros. Batch with ``jax.vmap``."""
    if not isinstance(image, RangeImage) or image.points.ndim != 3:
        raise ValueError("to_points takes one RangeImage (from from_points or upsample); "
                         "batch with jax.vmap")
    rows, cols = image.shape
    return image.points.reshape(rows * cols, 3), image.mask.reshape(rows * cols)

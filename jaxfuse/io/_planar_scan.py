"""Planar (2D) lidar scans from simple files, for data that is not in KITTI layout.

Two formats, chosen by the file name's ending:

- ``.npz``: arrays ``angles`` and ``ranges``, both 1-D of the same length.
- anything else: text, one ``angle range`` pair per line, separated by spaces, tabs
  or a comma; ``#`` starts a comment; blank lines are skipped. Example::

      # angle [rad]  range [m]
      -0.7854  3.215
      -0.7767  3.198
      -0.7679  inf        # no return

Angles are radians in the lidar's scan plane, measured from the lidar's +x axis
towards +y (ROS ``LaserScan`` convention), so a point is ``(r cos a, r sin a, 0)``
in the lidar frame. Ranges are metres; a missing return is written as ``nan``,
``inf``, ``0`` or a negative number and comes back as NaN.
"""

from __future__ import annotations

import warnings
import zipfile

import numpy as np

from .._checks import MAX_RANGE
from ._common import require_file

__all__ = ["read_planar_scan"]


def _parse_text(path) -> tuple[np.ndarray, np.ndarray]:
    angles, ranges = [], []
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text scan file (for binary scans use .npz with "
                         f"'angles' and 'ranges')") from None
    for number, line in enumerate(lines, start=1):
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if not fields:
            continue
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: expected 'angle range', got {line.strip()!r}")
        try:
            angle, rng = float(fields[0]), float(fields[1])
        except ValueError:
            raise ValueError(f"{path}:{number}: not two numbers: {line.strip()!r}") from None
        angles.append(angle)
        ranges.append(rng)
    return np.asarray(angles, dtype=np.float64), np.asarray(ranges, dtype=np.float64)


def _parse_npz(path) -> tuple[np.ndarray, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as archive:
            files = archive.files
            arrays = {k: archive[k] for k in ("angles", "ranges") if k in files}
    except (zipfile.BadZipFile, OSError, EOFError):
        raise ValueError(f"{path}: not a readable .npz archive") from None
    except ValueError as err:  # an object array (pickled), which is not read
        raise ValueError(f"{path}: 'angles' and 'ranges' must be numeric arrays ({err})") \
            from None
    missing = {"angles", "ranges"} - set(arrays)
    if missing:
        raise ValueError(f"{path}: missing array(s) {', '.join(sorted(missing))} "
                         f"(found {', '.join(files) or 'none'})")
    angles, ranges = arrays["angles"], arrays["ranges"]
    for name, array in (("angles", angles), ("ranges", ranges)):
        if array.ndim != 1 or not np.issubdtype(array.dtype, np.number):
            raise ValueError(f"{path}: '{name}' must be a 1-D numeric array, got "
                             f"{array.dtype} {array.shape}")
    if angles.shape != ranges.shape:
        raise ValueError(f"{path}: 'angles' {angles.shape} and 'ranges' {ranges.shape} "
                         f"differ in length")
    return angles.astype(np.float64), ranges.astype(np.float64)


def read_planar_scan(path) -> tuple[np.ndarray, np.ndarray]:
    """Angles (radians) and ranges (metres) of one planar scan, ``(N,)`` float32 each.

    Ranges without a return are NaN, so the validity mask is ``np.isfinite(ranges)``;
    so are ranges beyond :data:`~jaxfuse._checks.MAX_RANGE` (1000 m, further than a lidar
    measures: corrupt returns), with a warning that counts them. Raises
    ``FileNotFoundError``, or a one-line ``ValueError`` naming the file (and line) for
    malformed content, an empty scan, or angles that are not finite or
    exceed 2π (degrees by mistake).
    """
    path = require_file(path, "planar scan file")
    angles, ranges = (_parse_npz if path.suffix.lower() == ".npz" else _parse_text)(path)
    if angles.size == 0:
        raise ValueError(f"{path}: the scan holds no points")
    if not np.all(np.isfinite(angles)):
        first = int(np.flatnonzero(~np.isfinite(angles))[0])
        raise ValueError(f"{path}: angle of point {first} is not finite ({angles[first]})")
    if np.max(np.abs(angles)) > 2 * np.pi + 1e-3:
        raise ValueError(f"{path}: angles up to {np.max(np.abs(angles)):.1f} look like degrees; "
                         f"write them in radians")
    far = np.isfinite(ranges) & (ranges > MAX_RANGE)
    if far.any():
        warnings.warn(f"{path}: {int(far.sum())} of {ranges.size} ranges lie beyond "
                      f"{MAX_RANGE:g} m, further than a lidar measures (corrupt returns?); "
                      "left out")
    ranges = np.where(np.isfinite(ranges) & (ranges > 0) & ~far, ranges, np.nan)
    return angles.astype(np.float32), ranges.astype(np.float32)

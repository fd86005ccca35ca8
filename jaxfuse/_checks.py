"""The one-line shape errors of the API boundary, written once."""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_MEDIAN_RANGE", "MAX_RANGE", "check_metres", "check_shape", "far_returns"]


def check_shape(array, shape: tuple, name: str) -> None:
    """A ``ValueError`` naming ``name`` unless ``array.shape`` is ``shape``: a tuple of
    sizes where ``None`` is any size (shown as ``N``) and a leading ``...`` any number of
    leading axes, e.g. ``(None, 3)`` for points, ``(4, 4)`` for a transform."""
    got = tuple(getattr(array, "shape", ()))
    tail = shape[1:] if shape[:1] == (...,) else shape
    lead = len(got) - len(tail)
    ok = lead >= 0 if shape[:1] == (...,) else lead == 0
    ok = ok and all(want is None or want == have for want, have in zip(tail, got[lead:]))
    if not ok:
        shown = ", ".join("..." if s is ... else "N" if s is None else str(s) for s in shape)
        shown = f"({shown},)" if len(shape) == 1 else f"({shown})"
        raise ValueError(f"{name} must have shape {shown}, got {got}")


MAX_MEDIAN_RANGE = 1000.0
"""Metres: no lidar's scan has half its returns beyond this (long-range sensors reach a
few hundred metres; street and indoor scans have medians of 5-50 m)."""


def check_metres(points, source: str) -> None:
    """A one-line ``ValueError`` naming ``source`` when the returns of a scan ``(N, 3)``
    lie at a median range beyond :data:`MAX_MEDIAN_RANGE` from the sensor: points in
    millimetres, or in world coordinates, which every threshold in metres (a range
    image's filter, a calibration's restarts) would misread without a word. Points at
    the origin (no return) and non-finite ones are not counted."""
    points = np.asarray(points)
    sample = points[:: max(1, len(points) // 8192)].astype(np.float64)
    r = np.sqrt(np.sum(sample * sample, axis=1))
    r = r[np.isfinite(r) & (r > 0)]
    if len(r) and np.median(r) > MAX_MEDIAN_RANGE:
        raise ValueError(f"{source}: the points lie at a median range of {np.median(r):,.0f} m "
                         f"from the sensor, beyond {MAX_MEDIAN_RANGE:g} m: give a scan in "
                         "the sensor's frame, in metres (is it in millimetres?)")


MAX_RANGE = 1000.0
"""Metres: beyond this a return is no measurement (the longest-range lidars reach a few
hundred metres); the scan commands leave such returns out."""


def far_returns(points, source: str, *, warn: bool = True) -> np.ndarray:
    """``(N,)`` bool: the returns of ``points`` ``(N, 3)`` beyond :data:`MAX_RANGE`, with a
    warning line on stderr naming ``source`` and their count when there are any (and
    ``warn``)."""
    import sys

    p = np.asarray(points, np.float64)
    far = np.sum(p * p, axis=1) > MAX_RANGE ** 2  # NaN compares False
    if warn and far.any():
        print(f"jaxfuse: warning: {source}: {int(far.sum())} of {len(p)} returns lie beyond "
              f"{MAX_RANGE:g} m, further than a lidar measures (corrupt returns?); left out",
              file=sys.stderr)
    return far

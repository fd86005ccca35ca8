"""Whether a scan was recorded while its lidar moved: the sweep's seam.

A spinning lidar's sweep ends where it began, one turn (about 0.1 s) later. Standing
still, each laser sees the same surfaces at the start and at the end; moving at ``v``,
the sensor has travelled ``v·T`` between them, and the ranges there differ by up to
that much. A scan that is not deskewed holds every point where the sensor stood when it
fired, which biases an extrinsic fitted to an image exposed at one instant (the KITTI
stereo frame driven at 10 m/s: up to 44 cm off, ``benchmarks/calib_eval.md``) and
colours points from where the camera saw something else.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SEAM_MIN_PAIRS", "SEAM_TOLERANCE_CM", "deskew", "seam_gap"]

SEAM_MIN_PAIRS = 8
"""The fewest pairs of returns a seam gap is the median of (robust to three bad pairs):
on every shared scan standing still, thinned to every 2nd, 4th or 8th ring too, a seam
of 8 or more pairs measures within 2.2 cm (KITTI 32 beams, cropped: 17 pairs)."""

SEAM_TOLERANCE_CM = 5.0
"""The seam gap above which a scan is taken to have moved (the calibration verdict's
``motion`` check, ``jaxfuse colorize``'s warning): 0.4 cm standing still on the shared
OpenCalib frame, 4.3 cm there at 1 m/s."""


def seam_gap(points, rings, time, *, edge: float = 0.05, max_deg: float = 0.25,
             min_pairs: int = SEAM_MIN_PAIRS) -> tuple[float, int]:
    """The sensor's travel between the start and the end of the sweep, as seen at its
    seam: the median range difference (metres, end minus start) of the returns of one
    laser in the first and the last ``edge`` of the sweep's time that lie within
    ``max_deg`` of each other in azimuth, and the number of such pairs. NaN when fewer
    than ``min_pairs`` (no overlap at the seam, a scan cropped there). Sees the part of
    the travel along the seam's direction: motion across it moves the seam's points
    sideways, not in range. ``points`` ``(N, 3)``, ``rings`` ``(N,)``, ``time`` ``(N,)``
    seconds."""
    time = np.asarray(time, np.float64)
    span = time.max() - time.min()
    phase = (time - time.min()) / max(span, 1e-12)
    kept = (phase < edge) | (phase > 1 - edge)  # only these are compared: 10x faster
    points = np.asarray(points, np.float64)[kept]
    phase, rings = phase[kept], np.asarray(rings)[kept]
    rng = np.linalg.norm(points, axis=1)
    az = np.arctan2(points[:, 1], points[:, 0])
    diffs = []
    for ring in np.unique(rings):
        on = rings == ring
        start, end = on & (phase < edge), on & (phase > 1 - edge)
        if not start.any() or not end.any():
            continue
        # azimuths from the seam's, so that a seam behind the sensor does not wrap at 180°
        seam = np.angle(np.mean(np.exp(1j * az[start])))
        start_az, end_az = (np.angle(np.exp(1j * (az[w] - seam))) for w in (start, end))
        order = np.argsort(end_az)
        end_az, end_r = end_az[order], rng[end][order]
        at = np.clip(np.searchsorted(end_az, start_az), 1, len(end_az) - 1)
        near = np.where(np.abs(end_az[at - 1] - start_az) < np.abs(end_az[at] - start_az),
                        at - 1, at)
        close = np.abs(end_az[near] - start_az) < np.radians(max_deg)
        diffs.append(end_r[near][close] - rng[start][close])
    diffs = np.concatenate(diffs) if diffs else np.zeros(0)
    if len(diffs) < min_pairs:
        return float("nan"), len(diffs)
    return float(np.median(diffs)), len(diffs)


def deskew(points, time, *, velocity, yaw_rate: float = 0.0, at: float) -> np.ndarray:
    """``points`` as the lidar would have measured them all at time ``at``, for a sensor
    moving at a constant ``velocity`` (``(3,)`` m/s, lidar frame) and turning at
    ``yaw_rate`` (rad/s about its z axis) over the sweep: each point, fired at ``time``
    ``(N,)`` s, is moved by the sensor's motion between ``at`` and then. ``at`` is the
    instant to express the scan at, on the points' clock: the camera's exposure when the
    scan is fused with an image (for KITTI, as the lidar faces forward: the middle of a
    sweep whose seam lies behind, the start or the end of one whose seam lies ahead,
    :func:`~jaxfuse.io.sweep_time`; a raw drive's velodyne and camera time stamps tell
    which). A wrong ``at`` moves the whole scan by the travel between the two instants,
    and the seam still closes. The motion comes from odometry (a KITTI raw drive's oxts,
    a ROS odometry topic); :func:`seam_gap` of the result should close.
    Returns ``(N, 3)`` float32."""
    points = np.asarray(points, np.float64)
    dt = np.asarray(time, np.float64) - float(at)
    velocity = np.asarray(velocity, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or dt.shape != (len(points),):
        raise ValueError(f"points must be (N, 3) with time (N,), got {points.shape} and "
                         f"{dt.shape}")
    if velocity.shape != (3,) or not np.isfinite(velocity).all():
        raise ValueError(f"velocity must be 3 finite numbers (m/s, lidar frame), got "
                         f"{velocity.tolist()}")
    if not (np.isfinite(yaw_rate) and np.isfinite(at) and np.isfinite(dt).all()):
        raise ValueError(f"yaw_rate, at and time must be finite, got yaw_rate {yaw_rate}, at "
                         f"{at} and {int((~np.isfinite(dt)).sum())} non-finite times")
    a = float(yaw_rate) * dt
    c, s = np.cos(a), np.sin(a)
    # where the sensor was at each point's time: v integrated along the arc it turned
    along, across = dt * np.sinc(a / np.pi), dt * np.sin(a / 2) * np.sinc(a / (2 * np.pi))
    vx, vy, vz = velocity
    x, y, z = points.T
    moved = np.stack([c * x - s * y + along * vx - across * vy,
                      s * x + c * y + across * vx + along * vy, z + dt * vz], -1)
    return moved.astype(np.float32)

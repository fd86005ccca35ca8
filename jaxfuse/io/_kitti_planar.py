"""A KITTI frame as planar-correction input: SGBM stereo depth and one velodyne ring
as the planar scan, both in the left rectified camera (numpy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._checks import check_metres

__all__ = ["KittiPlanarInputs", "kitti_planar_inputs", "ring_elevations", "ring_nearest",
           "ring_scan", "to_camera"]


def ring_elevations(points: np.ndarray, rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ring ids present in ``rings`` ``(N,)`` and their median elevations (degrees) over
    ``points`` ``(N, 3)`` (lidar frame, z up)."""
    elev = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    rings = np.asarray(rings)
    if len(rings) and np.all(rings[1:] >= rings[:-1]):
        # one run per ring, as a KITTI scan stores its lasers: slices, not a mask per
        # ring (8.2 -> 5.2 ms on a KITTI scan, in `correct`'s loaders)
        starts = np.r_[0, np.flatnonzero(rings[1:] != rings[:-1]) + 1]
        ends = np.r_[starts[1:], len(rings)]
        return rings[starts], np.array([np.median(elev[a:b]) for a, b in zip(starts, ends)])
    ids = np.unique(rings)
    return ids, np.array([np.median(elev[rings == r]) for r in ids])


def ring_nearest(points: np.ndarray, rings: np.ndarray, elevation_deg: float) -> int:
    """Ring id whose median elevation (degrees) is nearest ``elevation_deg``."""
    if not (np.isfinite(elevation_deg) and abs(elevation_deg) <= 90):
        raise ValueError(f"the scan elevation must be finite degrees within +-90, got "
                         f"{elevation_deg}")
    ids, medians = ring_elevations(points, rings)
    return int(ids[np.argmin(np.abs(medians - elevation_deg))])


def to_camera(points: np.ndarray, T_cam_lidar: np.ndarray) -> np.ndarray:
    """``(N, 3)`` float32: ``points`` ``(N, 3)`` (float64) mapped by ``T_cam_lidar`` ``(4, 4)``."""
    return (points @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]).astype(np.float32)


def ring_scan(points, rings, T_cam_lidar, *, scan_elevation: float = 0.0
              ) -> tuple[np.ndarray, int]:
    """One ring of a multi-beam cloud as a planar scan: the ring whose median elevation
    is nearest ``scan_elevation`` degrees, its points ``(M, 3)`` float32 mapped into the
    camera by ``T_cam_lidar`` ``(4, 4)``, and its ring id. ``points`` ``(N, 3+)`` in the
    lidar frame (z up, metres: a scan at a median range beyond 1 km is refused; extra
    columns ignored), ``rings`` ``(N,)``."""
    xyz = np.asarray(points, np.float64)[:, :3]
    check_metres(xyz, "scan")
    ring = ring_nearest(xyz, rings, scan_elevation)
    return to_camera(xyz[rings == ring], np.asarray(T_cam_lidar, np.float64)), ring


@dataclass(frozen=True)
class KittiPlanarInputs:
    """One frame's inputs (numpy, metres, left rectified camera frame).

    depth: ``(H, W)`` SGBM stereo depth, NaN invalid. scan_cam: ``(N, 3)`` the planar
    scan (velodyne ring ``ring``). cloud_cam: ``(M, 3)`` the full cloud, cloud_rings
    ``(M,)`` its ring ids (another ring as the scan: ``cloud_cam[cloud_rings == r]``).
    K: ``(3, 3)``; baseline: metres (as used for ``depth``); left: ``(H, W, 3)`` RGB.
    """

    frame_id: str
    depth: np.ndarray
    scan_cam: np.ndarray
    cloud_cam: np.ndarray
    cloud_rings: np.ndarray
    K: np.ndarray
    baseline: float
    ring: int
    left: np.ndarray


def kitti_planar_inputs(root, frame_id, *, scan_elevation: float = 0.0,
                        right_shift_px: float = 0.0, baseline_scale: float = 1.0
                        ) -> KittiPlanarInputs:
    """Load a frame of a KITTI object-layout folder or raw drive; stereo depth from the
    colour pair (``image_2``/``image_3``, a drive's ``image_02``/``image_03``; default
    :class:`~jaxfuse.stereo.SGBMParams`), the scan = the ring whose median
    elevation is nearest ``scan_elevation`` degrees. Injected errors for evaluation:
    ``right_shift_px`` shifts the right image horizontally (a disparity offset),
    ``baseline_scale`` scales the calibrated baseline used for depth."""
    import cv2

    from ..stereo import compute_disparity, disparity_to_depth
    from ._kitti_raw import kitti_frame

    frame = kitti_frame(root, frame_id, need_right=True)
    right = frame.right
    if right_shift_px:
        M = np.float32([[1, 0, right_shift_px], [0, 1, 0]])
        right = cv2.warpAffine(right, M, (right.shape[1], right.shape[0]),
                               borderMode=cv2.BORDER_REPLICATE)
    K = frame.calib.K
    baseline = frame.calib.baseline * baseline_scale
    depth, _ = disparity_to_depth(compute_disparity(frame.left, right), focal=K[0, 0],
                                  baseline=baseline)
    T = frame.calib.T_cam_velo()
    xyz = frame.velodyne[:, :3].astype(np.float64)
    scan, ring = ring_scan(xyz, frame.rings, T, scan_elevation=scan_elevation)
    cloud = to_camera(xyz, T)
    return KittiPlanarInputs(frame.frame_id, depth, scan, cloud, frame.rings, K, baseline,
                             ring, frame.left)

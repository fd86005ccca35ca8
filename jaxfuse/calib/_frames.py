"""Adapters from recorded data (KITTI, OpenCalib) to :class:`CalibFrame` + camera + start."""

from __future__ import annotations

import cv2

from ..geometry import PinholeCamera
from ..io import load_kitti_frame, load_opencalib, ring_nearest
from ..range_image import laser_ids
from ..stereo import compute_disparity
from ._pipeline import CalibFrame

__all__ = ["from_kitti", "from_opencalib"]


def from_kitti(root, frame_id, *, stereo: bool | None = None,
               scan_elevation: float | None = None):
    """One KITTI object-layout frame as ``(CalibFrame, camera, T_cam_velo, frame)``.

    The camera is the left colour camera (rectified, pinhole); the extrinsic is
    velodyne -> rectified left camera (``KittiCalib.T_cam_velo(2)``). ``stereo=None``
    uses the right image when the frame has one; ``True`` requires it.
    ``scan_elevation`` (degrees): keep only the ring nearest it, a stand-in for a
    planar 2D lidar at the velodyne (as ``jaxfuse correct`` takes its scan).
    """
    frame = load_kitti_frame(root, frame_id, need_right=bool(stereo))
    h, w = frame.left.shape[:2]
    K = frame.calib.K
    camera = PinholeCamera.from_matrix(K, width=w, height=h)
    use_right = frame.right is not None if stereo is None else stereo
    disparity = focal_baseline = None
    if use_right:
        disparity = compute_disparity(frame.left, frame.right)
        focal_baseline = float(K[0, 0] * frame.calib.baseline)
    keep = slice(None)
    if scan_elevation is not None:
        keep = frame.rings == ring_nearest(frame.velodyne[:, :3], frame.rings, scan_elevation)
    cf = CalibFrame(points=frame.velodyne[keep, :3], image=frame.left, rings=frame.rings[keep],
                    intensity=frame.velodyne[keep, 3], disparity=disparity,
                    focal_baseline=focal_baseline)
    return cf, camera, frame.calib.T_cam_velo(2), frame


def from_opencalib(folder):
    """An OpenCalib folder as ``(CalibFrame, camera, T_cam_lidar, frame)``.

    The image is undistorted once with OpenCV (``cv2.undistort`` to the same ``K``),
    so the JAX side is a plain pinhole camera with intrinsics ``K``. A cloud without a
    ring field (OpenCalib's ``manual_calib`` sample) gets laser ids from its elevation
    angles (:func:`jaxfuse.range_image.rings_from_elevation`).
    """
    frame = load_opencalib(folder)
    rings = laser_ids(frame.points, frame.ring, source=str(frame.pcd_path))
    w, h = frame.image_size
    image = cv2.undistort(frame.image, frame.K, frame.dist)
    camera = PinholeCamera.from_matrix(frame.K, width=w, height=h)
    cf = CalibFrame(points=frame.points, image=image, rings=rings,
                    intensity=frame.intensity)
    return cf, camera, frame.T_cam_lidar, frame

"""Adapters from recorded data (KITTI, OpenCalib) to :class:`CalibFrame` + camera + start."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..geometry import PinholeCamera
from ..io import cloud_laser_ids, kitti_frame, load_opencalib, ring_nearest, sweep_time
from ..stereo import compute_disparity
from ._pipeline import CalibFrame

__all__ = ["from_kitti", "from_kitti_frames", "from_opencalib"]


def from_kitti(root, frame_id, *, stereo: bool | None = None,
               scan_elevation: float | None = None):
    """One KITTI frame (object folder or raw drive) as ``(CalibFrame, camera, T_cam_velo,
    frame)``.

    The camera is the left colour camera (rectified, pinhole); the extrinsic is
    velodyne -> rectified left camera (``KittiCalib.T_cam_velo()``). ``stereo=None``
    uses the right image when the frame has one; ``True`` requires it.
    ``scan_elevation`` (degrees): keep only the ring nearest it, a stand-in for a
    planar 2D lidar at the velodyne (as ``jaxfuse correct`` takes its scan).
    """
    frame = kitti_frame(root, frame_id, need_right=bool(stereo))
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
    points, rings = frame.velodyne[keep, :3], frame.rings[keep]
    cf = CalibFrame(points=points, image=frame.left, rings=rings,
                    intensity=frame.velodyne[keep, 3], disparity=disparity,
                    focal_baseline=focal_baseline, time=sweep_time(points, rings=rings))
    return cf, camera, frame.calib.T_cam_velo(), frame


def from_kitti_frames(sources, *, stereo: bool | None = None,
                      scan_elevation: float | None = None, on_load=None):
    """Several KITTI frames of one rig, to refine one extrinsic from all of them:
    ``(frames, camera, T_cam_velo, first)``, ``first`` the first frame as read.

    sources: ``[(folder, frame_id), ...]``, from one or several KITTI object folders or
    raw drives.
    stereo, scan_elevation: as in :func:`from_kitti`, for every frame (``stereo=None``:
    each frame's right image where it has one). on_load: called with ``(i, n)`` before
    frame ``i`` (of ``n``) is read, for progress. Raises ``ValueError`` naming the frame
    when its image size, intrinsics, extrinsic or stereo baseline differ from the first
    frame's: frames refined together must share one calibration (KITTI: one recording
    day).
    """
    sources = [(Path(folder), str(fid)) for folder, fid in sources]
    if not sources:
        raise ValueError("no frames given: pass at least one (folder, frame id)")
    frames, camera, T0, first = [], None, None, None
    for i, (folder, fid) in enumerate(sources):
        if on_load is not None:
            on_load(i, len(sources))
        cf, cam, T, raw = from_kitti(folder, fid, stereo=stereo, scan_elevation=scan_elevation)
        name = fid if folder == sources[0][0] else f"{folder}:{fid}"
        if camera is None:
            camera, T0, first = cam, T, raw
        elif (cam.width, cam.height) != (camera.width, camera.height):
            raise ValueError(f"frame {name}: image size {cam.width}x{cam.height} differs from "
                             f"frame {sources[0][1]}'s {camera.width}x{camera.height}")
        elif not _same_calibration(cf, cam, T, frames, camera, T0):
            raise ValueError(f"frame {name}: its calibration (P2, P3, R0_rect or "
                             f"Tr_velo_to_cam) differs from frame {sources[0][1]}'s; frames "
                             "refined together must share one (KITTI frames of one recording "
                             "day): refine the others in a separate call")
        frames.append(cf)
    return frames, camera, T0, first


def _same_calibration(frame, camera, T, frames, camera0, T0) -> bool:
    """Whether a frame shares the first frame's intrinsics and extrinsic, and the stereo
    baseline of every earlier frame with a right image."""
    def close(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return bool(np.all(np.abs(a - b) <= 1e-6 * np.maximum(1.0, np.abs(b))))

    intrinsics = [camera.fx, camera.fy, camera.cx, camera.cy]
    same = np.allclose(T, T0, rtol=0.0, atol=1e-9) and close(
        intrinsics, [camera0.fx, camera0.fy, camera0.cx, camera0.cy])
    baselines = [f.focal_baseline for f in frames if f.focal_baseline]
    if frame.focal_baseline and baselines:
        same = same and close(frame.focal_baseline, baselines[0])
    return same


def from_opencalib(folder):
    """An OpenCalib folder as ``(CalibFrame, camera, T_cam_lidar, frame)``.

    The image is undistorted once with OpenCV (``cv2.undistort`` to the same ``K``),
    so the JAX side is a plain pinhole camera with intrinsics ``K``. A cloud without a
    ring field (OpenCalib's ``manual_calib`` sample) gets laser ids from its elevation
    angles (:func:`jaxfuse.range_image.rings_from_elevation`).
    """
    frame = load_opencalib(folder)
    rings = cloud_laser_ids(frame.points, frame.ring, source=str(frame.pcd_path))
    w, h = frame.image_size
    image = cv2.undistort(frame.image, frame.K, frame.dist)
    camera = PinholeCamera.from_matrix(frame.K, width=w, height=h)
    cf = CalibFrame(points=frame.points, image=image, rings=rings,
                    intensity=frame.intensity, time=frame.time)
    return cf, camera, frame.T_cam_lidar, frame

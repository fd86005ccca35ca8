"""Failure cases for the calibration verdict, built from a real frame.

Each case keeps the frame's sensors and given calibration but takes away what lets a
scene determine the extrinsic, so a refinement of it should be refused (or, where the
case still constrains the pose, land within the no-silent-failure bound):

- ``tiled``: the image's top 70 % under a brick pattern (a tiled wall: edges
  everywhere, none of them the lidar's);
- ``other image``: another scene's image of the same size (a wrong pairing);
- ``mirrored``: the image flipped left to right (a camera driver's flip setting);
- ``blurred``: the image under a 5 px Gaussian blur (out of focus, or motion blur);
- ``distorted``: the image as its lens would record it, barrel distortion ``k1 = -0.37``
  (KITTI's colour cameras: ``D_02`` of the 2011-09-26 raw calibration) at the camera's own
  intrinsics (a raw frame passed with the intrinsics of the undistorted one);
- ``8 rings``: every 8th laser ring (thinned edges; 8 beams of a 64-beam scan);
- ``ground``: the points within 0.3 m of the lowest tenth (one plane);
- ``sector``: the points within 10 deg of the camera's axis (a cropped cloud);
- ``camera view``: the points the camera sees, in scan order, rings recovered again from
  that order where the frame's came from it (a KITTI scan as 3D-detection toolchains
  store it, ``kitti/object_fov``); only for a scan that reaches beyond the image;
- ``driving 10 m/s``: the scan as a lidar spinning at 10 Hz records it while the rig
  drives at 10 m/s along the camera's axis, not deskewed (raw driver output; KITTI's raw
  drives, by their devkit): each point moved by the travel between the camera's exposure
  and the point's time (the frame's own; a KITTI scan's from its order, its sweep
  starting straight ahead at the exposure);
- ``driving 10 m/s (seam behind)`` (a KITTI scan): the same with the sweep starting
  behind and the exposure halfway, facing forward: a KITTI ``.bin``'s order does not say
  which half of the turn fired first. Both KITTI cases carry the times a reader infers
  from the moved points (:func:`jaxfuse.io.sweep_time`).

Stereo frames keep their disparity only where the case leaves the image as it was.

:func:`camera_cases` pass the frame's image with other intrinsics than it was taken with
(a wrong or stale calibration file, an image resized without its ``K``), so a case carries
its own camera; all are single-image:

- ``focal +3 %`` / ``focal -3 %``: ``fx`` and ``fy`` scaled;
- ``principal point +20 px``: ``cx`` moved right;
- ``half size, K unscaled``: the image at half its width and height, ``K`` as it was
  (its principal point still inside the smaller image, so no input check refuses it).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

__all__ = ["camera_cases", "camera_view", "cases", "distorted_image", "driving", "tiled_image"]


def tiled_image(image: np.ndarray, *, period: int = 48, top: float = 0.7) -> np.ndarray:
    """``image`` with its top ``top`` under a brick pattern of ``period`` pixels."""
    out = image.copy()
    h, w = image.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    shift = (yy // (period // 2)) % 2 * (period // 2)
    mortar = ((yy % (period // 2)) < 3) | (((xx + shift) % period) < 3)
    brick = np.where(mortar, 200, 90).astype(np.uint8)
    n = int(top * h)
    out[:n] = brick[:n, :, None]
    return out


def _mono(frame):
    return dataclasses.replace(frame, disparity=None, focal_baseline=None)


def driving(frame, axis, speed: float):
    """``frame`` with its points where a spinning lidar measures them while moving at
    ``speed`` m/s along ``axis`` (lidar frame, its horizontal part), not deskewed: each
    point moved by the travel between the exposure and its time (``frame.time``: a PCD's
    field, or a KITTI scan's order). The exposure is when the lidar faced ``axis``; where
    the sweep's seam lies there (KITTI's, straight ahead), the sweep's start, as KITTI
    triggers its cameras."""
    from jaxfuse.io import deskew

    if frame.time is None:
        raise ValueError("driving needs the points' times (frame.time)")
    points = np.asarray(frame.points, np.float64)
    heading = np.arctan2(axis[1], axis[0])
    az = np.angle(np.exp(1j * (np.arctan2(points[:, 1], points[:, 0]) - heading)))
    time = np.asarray(frame.time, np.float64)
    facing = time[np.abs(az) < np.radians(1.0)]
    seam_there = np.ptp(facing) > 0.5 * np.ptp(time)
    exposure = facing.min() if seam_there else np.median(facing)
    direction = np.array([np.cos(heading), np.sin(heading), 0.0])
    # skewing is deskewing backwards: each point where the lidar stood when it fired
    moved = deskew(points, time, velocity=-speed * direction, at=exposure)
    return dataclasses.replace(frame, points=moved)


def distorted_image(image: np.ndarray, camera, k1: float = -0.37) -> np.ndarray:
    """``image`` (undistorted, seen by ``camera``) as a lens of radial distortion ``k1``
    would record it at the same intrinsics; what falls outside the image is black."""
    h, w = image.shape[:2]
    K = np.array([[float(camera.fx), 0, float(camera.cx)], [0, float(camera.fy), float(camera.cy)],
                  [0, 0, 1]])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    where = cv2.undistortPoints(np.stack([xx.ravel(), yy.ravel()], -1)[:, None], K,
                                np.array([k1, 0.0, 0.0, 0.0]), P=K).reshape(h, w, 2)
    return cv2.remap(image, where[..., 0], where[..., 1], cv2.INTER_LINEAR)


def camera_view(frame, camera, T_ref, *, scan_order: bool = False):
    """``frame`` with only the points that project into ``camera``'s image through
    ``T_ref``, in their order; ``scan_order``: their rings recovered from that order
    (:func:`jaxfuse.io.recover_rings`), as a cropped KITTI ``.bin`` would be read.

    The crop is the detection toolchains' (``0 <= u < W``, ``0 <= v < H``, in front of the
    camera: OpenPCDet's ``get_fov_flag`` for KITTI), not
    :func:`jaxfuse.geometry.project`'s ``valid`` (pixel centres at integers, depth above
    5 cm): on 000000 the two differ by 19 of 17,835 points, and the left-only results
    with them (``benchmarks/calib_eval.md``)."""
    points = np.asarray(frame.points, np.float64)
    cam = points @ T_ref[:3, :3].T + T_ref[:3, 3]
    z = np.where(cam[:, 2] > 0, cam[:, 2], np.inf)
    u = float(camera.fx) * cam[:, 0] / z + float(camera.cx)
    v = float(camera.fy) * cam[:, 1] / z + float(camera.cy)
    seen = np.isfinite(z) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    out = frame.subset(seen)
    if scan_order and frame.rings is not None:
        from jaxfuse.io import recover_rings

        out = dataclasses.replace(out, rings=recover_rings(points[seen]))
    return out, float(seen.mean())


def cases(frame, camera, T_ref, other_image=None, *, scan_order: bool = False) -> dict:
    """``{name: frame}``: the cases above (``other image`` only with ``other_image``, an
    image of the same size), for ``frame`` seen by ``camera`` with extrinsic ``T_ref``;
    ``scan_order``: the frame's rings came from its points' order (KITTI)."""
    points = np.asarray(frame.points, np.float64)
    out = {"tiled": _mono(dataclasses.replace(frame, image=tiled_image(frame.image))),
           "mirrored": _mono(dataclasses.replace(frame, image=frame.image[:, ::-1].copy())),
           "blurred": _mono(dataclasses.replace(
               frame, image=cv2.GaussianBlur(frame.image, (0, 0), 5.0))),
           "distorted": _mono(dataclasses.replace(
               frame, image=distorted_image(frame.image, camera)))}
    if other_image is not None:
        image = cv2.resize(other_image, (frame.image.shape[1], frame.image.shape[0]))
        out["other image"] = _mono(dataclasses.replace(frame, image=image))
    if frame.rings is not None:
        from jaxfuse.range_image import sort_rings

        row, _ = sort_rings(points, frame.rings)
        thin = frame.subset(row % 8 == 0)
        out["8 rings"] = dataclasses.replace(thin, rings=row[row % 8 == 0] // 8)
    z = points[:, 2]
    out["ground"] = frame.subset(z < np.percentile(z, 10) + 0.3)
    axis = np.linalg.solve(T_ref[:3, :3], [0.0, 0.0, 1.0])  # the camera's axis, lidar frame
    az = np.arctan2(points[:, 1], points[:, 0]) - np.arctan2(axis[1], axis[0])
    out["sector"] = frame.subset(np.abs(np.angle(np.exp(1j * az))) < np.radians(10.0))
    if scan_order:  # times as a reader infers them from the moved points
        from jaxfuse.io import sweep_time

        ahead = dataclasses.replace(frame, time=sweep_time(points))
        behind = dataclasses.replace(frame, time=np.mod(ahead.time + 0.05, 0.1))
        for name, f in (("driving 10 m/s", ahead), ("driving 10 m/s (seam behind)", behind)):
            moved = driving(f, axis, 10.0)
            out[name] = dataclasses.replace(moved, time=sweep_time(moved.points, rings=moved.rings))
    else:
        out["driving 10 m/s"] = driving(frame, axis, 10.0)
    view, share = camera_view(frame, camera, T_ref, scan_order=scan_order)
    if share < 0.95:  # a scan already cropped to the image is its own camera view
        out["camera view"] = view
    return out


def camera_cases(frame, camera) -> dict:
    """``{name: (frame, camera)}``: the cases of other intrinsics (module docstring)."""
    from jaxfuse.geometry import PinholeCamera

    k = dict(fx=float(camera.fx), fy=float(camera.fy), cx=float(camera.cx),
             cy=float(camera.cy), width=camera.width, height=camera.height)
    mono = _mono(frame)
    out = {f"focal {sign}3 %": (mono, PinholeCamera(**{**k, "fx": k["fx"] * f,
                                                       "fy": k["fy"] * f}))
           for sign, f in (("+", 1.03), ("-", 0.97))}
    out["principal point +20 px"] = (mono, PinholeCamera(**{**k, "cx": k["cx"] + 20.0}))
    w, h = camera.width // 2, camera.height // 2
    if 0 <= k["cx"] < w and 0 <= k["cy"] < h:
        half = cv2.resize(frame.image, (w, h), interpolation=cv2.INTER_AREA)
        out["half size, K unscaled"] = (dataclasses.replace(mono, image=half),
                                        PinholeCamera(**{**k, "width": w, "height": h}))
    return out

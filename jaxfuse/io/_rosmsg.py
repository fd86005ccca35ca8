"""ROS ``sensor_msgs`` messages (as deserialized by rosbags, ROS 1 or ROS 2) to numpy.

Each converter takes one message object and returns validated numpy data; the
field names of ROS 1 (``K``, ``D``) and ROS 2 (``k``, ``d``) are both accepted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ._common import as_rgb, cut_short, imdecode
from ._pcd import PointCloud

__all__ = ["CameraInfo", "PlanarScan", "camera_info_to_numpy", "compressed_image_to_numpy",
           "image_to_numpy", "laserscan_to_numpy", "pointcloud2_to_numpy", "stamp_ns"]

# sensor_msgs/PointField datatypes.
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
# ROS bayer names -> OpenCV codes (OpenCV names the pattern by its second row).
_BAYER = {"bayer_rggb8": cv2.COLOR_BayerBG2RGB, "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
          "bayer_gbrg8": cv2.COLOR_BayerGR2RGB, "bayer_grbg8": cv2.COLOR_BayerGB2RGB}


def stamp_ns(header) -> int:
    """A ``std_msgs/Header``'s stamp in integer nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass(frozen=True)
class PlanarScan:
    """One ``sensor_msgs/LaserScan``.

    ``angles``/``ranges`` ``(N,)`` float32 (radians, counter-clockwise from x in
    the scanner frame; metres, NaN where invalid); ``valid`` ``(N,)`` bool, range
    finite and within ``[range_min, range_max]``; ``intensities`` ``(N,)`` or None.
    """

    stamp_ns: int
    frame_id: str
    angles: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    intensities: np.ndarray | None

    @property
    def points(self) -> np.ndarray:
        """``(N, 2)`` float32 x, y in the scanner frame (NaN where invalid)."""
        return np.stack([self.ranges * np.cos(self.angles), self.ranges * np.sin(self.angles)],
                        axis=1).astype(np.float32)


def laserscan_to_numpy(msg) -> PlanarScan:
    ranges = np.asarray(msg.ranges, dtype=np.float32)
    angles = (msg.angle_min + msg.angle_increment * np.arange(len(ranges))).astype(np.float32)
    valid = np.isfinite(ranges) & (ranges >= msg.range_min) & (ranges <= msg.range_max)
    intensities = np.asarray(msg.intensities, dtype=np.float32)
    if len(intensities) not in (0, len(ranges)):
        raise ValueError(f"LaserScan has {len(intensities)} intensities for {len(ranges)} ranges")
    return PlanarScan(stamp_ns(msg.header), msg.header.frame_id, angles,
                      np.where(valid, ranges, np.nan).astype(np.float32), valid,
                      intensities if len(intensities) else None)


def pointcloud2_to_numpy(msg) -> PointCloud:
    """``sensor_msgs/PointCloud2`` -> :class:`PointCloud` (same NaN rule as ``read_pcd``:
    points with a non-finite x, y or z are dropped, ``index`` keeps their position)."""
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _POINTFIELD_DTYPES:
            raise ValueError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        base = np.dtype(endian + _POINTFIELD_DTYPES[f.datatype])
        names.append(f.name)
        formats.append(base if f.count <= 1 else (base, (f.count,)))
        offsets.append(f.offset)
    for axis in "xyz":
        if axis not in names:
            raise ValueError(f"PointCloud2 has no {axis!r} field (fields: {', '.join(names)})")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                      "itemsize": msg.point_step})
    height, width = int(msg.height), int(msg.width)
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.row_step < width * msg.point_step or len(data) < height * msg.row_step:
        raise ValueError(f"PointCloud2 data has {len(data)} bytes, expected {height} rows of "
                         f"{msg.row_step} (truncated message)")
    rows = data[: height * msg.row_step].reshape(height, msg.row_step)[:, : width * msg.point_step]
    records = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    xyz = np.stack([records[a] for a in "xyz"], axis=1).astype(np.float32)
    keep = np.isfinite(xyz).all(axis=1)
    fields = {n: np.ascontiguousarray(records[n][keep]).astype(records[n].dtype.newbyteorder("="))
              for n in names}
    ring_name = next((k for k in ("ring", "channel") if k in fields), None)
    ring = fields[ring_name].astype(np.int32) if ring_name else None
    intensity = fields["intensity"].astype(np.float32) if "intensity" in fields else None
    return PointCloud(xyz[keep], fields, ring, intensity, np.flatnonzero(keep), (height, width))


def image_to_numpy(msg) -> np.ndarray:
    """``sensor_msgs/Image`` -> ``(H, W, 3)`` uint8 RGB for colour and bayer encodings,
    ``(H, W)`` uint8/uint16 for ``mono8``/``8UC1``/``mono16``/``16UC1``."""
    enc = msg.encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4, "8uc4": 4,
                "mono8": 1, "8uc1": 1, "mono16": 1, "16uc1": 1, **{k: 1 for k in _BAYER}}
    if enc not in channels:
        raise ValueError(f"unsupported image encoding {msg.encoding!r} (supported: "
                         f"{', '.join(sorted(channels))})")
    itemsize = 2 if enc in ("mono16", "16uc1") else 1
    h, w, c = int(msg.height), int(msg.width), channels[enc]
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < w * c * itemsize or len(data) < h * msg.step:
        raise ValueError(f"image data has {len(data)} bytes, expected {h} rows of {msg.step} "
                         "(truncated message)")
    rows = data[: h * msg.step].reshape(h, msg.step)[:, : w * c * itemsize]
    if itemsize == 2:
        order = ">" if msg.is_bigendian else "<"
        return np.ascontiguousarray(rows).view(order + "u2").reshape(h, w).astype(np.uint16)
    image = np.ascontiguousarray(rows).reshape(h, w, c) if c > 1 else rows.reshape(h, w).copy()
    if enc in _BAYER:
        return cv2.cvtColor(image, _BAYER[enc])
    if enc in ("bgr8", "8uc3"):
        return image[:, :, ::-1].copy()
    if enc in ("bgra8", "8uc4"):
        return image[:, :, 2::-1].copy()
    if enc == "rgba8":
        return image[:, :, :3].copy()
    return image


def compressed_image_to_numpy(msg) -> np.ndarray:
    """``sensor_msgs/CompressedImage`` (JPEG/PNG) -> ``(H, W, 3)`` uint8 RGB or ``(H, W)``."""
    data = np.asarray(msg.data, dtype=np.uint8)
    why = cut_short(data.tobytes())
    if why is not None:
        raise ValueError(f"CompressedImage ({msg.format!r}) is cut short or corrupt ({why})")
    image = imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"CompressedImage ({msg.format!r}) cannot be decoded")
    return as_rgb(image)


@dataclass(frozen=True)
class CameraInfo:
    """``sensor_msgs/CameraInfo``: ``K`` ``(3, 3)``, ``D`` ``(n,)`` (OpenCV order for
    ``plumb_bob``/``rational_polynomial``), ``R`` ``(3, 3)`` rectification, ``P``
    ``(3, 4)`` projection of the rectified image, image ``width``/``height``."""

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    distortion_model: str
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    P: np.ndarray


def camera_info_to_numpy(msg) -> CameraInfo:
    def get(name):  # ROS 1 spells K, D, R, P; ROS 2 k, d, r, p
        return np.asarray(getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.lower()),
                          dtype=np.float64)

    K, D = get("K").reshape(3, 3), get("D").ravel()
    R, P = get("R").reshape(3, 3), get("P").reshape(3, 4)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"CameraInfo on {msg.header.frame_id!r} has no calibration (K is zero)")
    return CameraInfo(stamp_ns(msg.header), msg.header.frame_id, int(msg.width), int(msg.height),
                      msg.distortion_model, K, D, R, P)

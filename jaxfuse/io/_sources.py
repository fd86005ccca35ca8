"""Recorded sequences as sources of frames: ``len(source)``, ``source[i]``, ``source.keys``.

One opener per need, whatever the recording:

* :func:`open_kitti`: a KITTI object folder or raw ``*_sync`` drive, frame by frame;
* :func:`open_scans`: the multi-beam scans of a KITTI folder or drive, a Velodyne or
  Ouster capture, or a ROS bag, each as ``(points (N, 3) float32, ring (N,) int)``;
* :func:`open_stereo`: rectified stereo pairs with a planar scan in the left camera
  (:class:`StereoFrame`), from a KITTI folder or drive (one velodyne ring as the scan)
  or a ROS bag;
* :func:`read_scan`: one scan from a single file;
* :func:`load_lidar_camera`: one lidar scan with its camera image and calibration, from
  a KITTI object folder or an OpenCalib sample folder (:func:`lidar_camera_layout`).

Sources are safe to index from several threads: readers that hold one file handle
(bags, captures) are read one frame at a time.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from ._common import data_files

__all__ = ["FrameSource", "LidarCameraFrame", "STEREO_TOPICS", "StereoFrame",
           "cloud_laser_ids", "is_bag", "is_capture", "is_sequence",
           "lidar_camera_layout", "load_lidar_camera", "open_kitti", "open_lidar_camera",
           "open_scans", "open_stereo", "read_capture", "read_scan"]

STEREO_TOPICS = ("left", "right", "left_info", "right_info", "scan")


class FrameSource:
    """The frames of one recording, in order.

    ``len(source)``; ``source[i]`` reads frame ``i`` (negative ``i`` counts from the end),
    ``source.load(key)`` the frame whose id is ``key``; ``keys``: the frame ids (KITTI's,
    nuScenes' file names less ``.pcd.bin``, or ``000000, 000001, ...`` for bags and
    captures);
    ``report``: lines about frames left out or damaged; ``left_out``: the ids of frames
    the recording has but that miss a file a frame needs (KITTI layouts; a capture's or
    bag's partial first and last rotations are not counted); ``layout``: ``"object"``,
    ``"raw"``, ``"tracking"``, ``"nuscenes"``, ``"pcd"``, ``"pcap"`` or ``"bag"``.
    """

    def __init__(self, keys: Sequence[str], load: Callable, *, layout: str,
                 report: Sequence[str] = (), left_out: Sequence[str] = (),
                 serial: bool = False):
        self.keys = list(keys)
        self.layout = layout
        self.report = list(report)
        self.left_out = list(left_out)
        self._read = load
        self._position = {key: i for i, key in enumerate(self.keys)}
        self._lock = threading.Lock() if serial else None

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int):
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for a source of {len(self)} frames")
        if self._lock is None:
            return self._read(i % len(self))
        with self._lock:
            return self._read(i % len(self))

    def load(self, key: str):
        """The frame whose id is ``key`` (a ``KeyError`` naming it if there is none)."""
        if key not in self._position:
            raise KeyError(f"no frame {key!r} in this source of {len(self)} frames")
        return self[self._position[key]]

    def __iter__(self):
        return (self[i] for i in range(len(self)))


def is_capture(path) -> bool:
    """A packet capture: ``.pcap`` / ``.pcapng`` (Velodyne, or Ouster with its JSON)."""
    return Path(path).suffix.lower() in (".pcap", ".pcapng")


def is_bag(path) -> bool:
    """A ROS 1 ``.bag`` file or a ROS 2 bag folder (``metadata.yaml``, ``.db3``, ``.mcap``)."""
    path = Path(path)
    return (path.suffix == ".bag" and path.is_file()) or (path.is_dir() and bool(
        (path / "metadata.yaml").is_file() or data_files(path, "*.db3")
        or data_files(path, "*.mcap")))


def is_sequence(path) -> bool:
    """True for inputs of many frames: a folder (KITTI layout, ROS 2 bag), a ROS 1 bag
    or a packet capture."""
    path = Path(path)
    return path.is_dir() or is_bag(path) or is_capture(path)


def read_capture(path, *, metadata=None):
    """The frames of a capture: an Ouster one (``metadata`` given, or ``SCAN.json``
    beside ``SCAN.pcap``) as :class:`~jaxfuse.io.OusterFrames`, else a Velodyne one as
    :class:`~jaxfuse.io.VelodyneScans`; both give one ``PointCloud`` per frame."""
    from ._ouster import read_ouster_pcap
    from ._velodyne import read_velodyne_pcap

    path = Path(path)
    if metadata is not None or path.with_suffix(".json").is_file():
        return read_ouster_pcap(path, metadata)
    try:
        return read_velodyne_pcap(path)
    except ValueError as err:
        if "no Velodyne data packets" not in str(err):
            raise
        raise ValueError(f"{err}; for an Ouster capture put its metadata JSON beside it "
                         f"({path.with_suffix('.json').name}) or pass --metadata JSON") from None


def open_kitti(path, *, need_right: bool = False):
    """A KITTI object-layout folder (``image_2/``, ``velodyne/``, ``calib/``) as a
    :class:`~jaxfuse.io.KittiFolder`, or a raw ``*_sync`` drive (``image_02/data/``, ...)
    as a :class:`~jaxfuse.io.KittiRawDrive`: both give ``len()``, ``[i]`` -> a KITTI
    frame, ``frame_ids``, ``scan(i)`` and ``report``."""
    from ._kitti import KittiFolder, kitti_cameras
    from ._kitti_raw import KittiRawDrive, is_kitti_raw_drive

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"input folder not found: {path}")
    if (path / kitti_cameras(path)[0]).is_dir():
        return KittiFolder(path, need_right=need_right)
    if is_kitti_raw_drive(path):
        return KittiRawDrive(path, need_right=need_right)
    raise ValueError(f"{path} is neither a KITTI object folder (image_2/, velodyne/, calib/) "
                     "nor a raw drive (image_02/data/, velodyne_points/data/)")


def _nuscenes_folder(path: Path) -> list[str] | None:
    """The frame ids (names less ``.pcd.bin``) of a folder of nuScenes lidar files (such
    as ``samples/LIDAR_TOP``), or None when ``path`` holds none."""
    from ._nuscenes import SUFFIX, is_nuscenes_bin

    if not path.is_dir():
        return None
    names = [p.name for p in data_files(path, "*.bin") if is_nuscenes_bin(p)]
    return [n[: -len(SUFFIX)] for n in names] or None


def _velodyne_folder(path: Path) -> Path | None:
    """The folder of KITTI ``.bin`` scans that ``path`` is, or holds as ``velodyne/``
    (an object folder, or its velodyne download alone); None otherwise (a raw drive
    keeps its scans in ``velodyne_points/data/``)."""
    for folder in (path / "velodyne", path):
        if folder.is_dir() and data_files(folder, "*.bin"):
            return folder
    return None


def _pcd_folder(path: Path) -> list[str] | None:
    """The frame ids (names less ``.pcd``) of a folder of PCD scans, one per frame (as
    ``pcl_ros``'s ``bag_to_pcd`` writes them), in the order their numbers run
    (``scan_2`` before ``scan_10``); None when ``path`` holds none."""
    def natural(name):
        return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]

    names = [p.stem for p in data_files(path, "*.pcd")]
    return sorted(names, key=natural) or None


def _scans_missing(stream: str, ids: list[str], others: set[str]) -> tuple[list, list]:
    """The report line naming the frames of ``others`` (the ids of the recording's
    images or calibration files) that have no scan in ``stream``, and those frames
    (``left_out``); the scans alone need neither, so the second stream holds every frame."""
    from ._kitti import complete_frames

    _, report, missing = complete_frames({stream: set(ids), "frames": others | set(ids)})
    return report, missing


def _bin_scans(folder: Path, ids: list[str], return_intensity: bool, *, layout: str,
               report=(), left_out=()) -> FrameSource:
    """The KITTI ``.bin`` scans ``folder/ID.bin`` as a :class:`FrameSource`."""
    return FrameSource(ids, lambda i: read_scan(folder / f"{ids[i]}.bin",
                                                return_intensity=return_intensity),
                       layout=layout, report=report, left_out=left_out)


def _raw_drive_scans(path: Path, return_intensity: bool) -> FrameSource:
    """A raw drive's scans (``velodyne_points/data``) alone: upsampling reads neither the
    images nor the calibration files (a drive's download comes without the latter)."""
    from ._kitti_raw import stream_ids

    ids = sorted(stream_ids(path, "velodyne"))
    if not ids:
        raise ValueError(f"{path}: velodyne_points/data holds no .bin scans")
    report, missing = _scans_missing("velodyne_points", ids, stream_ids(path, "left"))
    return _bin_scans(path / "velodyne_points" / "data", ids, return_intensity, layout="raw",
                      report=report, left_out=missing)


def _layout(kitti) -> str:
    from ._kitti import KittiFolder
    from ._kitti_tracking import is_kitti_tracking

    if isinstance(kitti, KittiFolder):
        return "tracking" if is_kitti_tracking(kitti.root) else "object"
    return "raw"


def _numbered(n: int) -> list[str]:
    return [f"{i:06d}" for i in range(n)]


def _scan(points, ring, intensity, return_intensity: bool) -> tuple:
    """``(points, ring)``, and ``intensity`` third when asked for."""
    points = np.ascontiguousarray(points, np.float32)
    return (points, ring, intensity) if return_intensity else (points, ring)


def _cloud_scan(cloud, return_intensity: bool = False) -> tuple:
    return _scan(cloud.points, cloud.ring, cloud.intensity, return_intensity)


def _bin_scan(scan: np.ndarray, rings: np.ndarray, return_intensity: bool) -> tuple:
    """Of a KITTI ``(N, 4)`` scan; its reflectance is the intensity."""
    return _scan(scan[:, :3], rings, np.ascontiguousarray(scan[:, 3]), return_intensity)


def open_scans(path, *, topic: str | None = None, metadata=None,
               return_intensity: bool = False) -> FrameSource:
    """The multi-beam scans of a recording; ``source[i] -> (points (N, 3) float32,
    ring (N,) int)``, and with ``return_intensity`` a third entry, the ``(N,)`` float32
    intensity (KITTI: reflectance), or None where the recording has none.

    * KITTI object folder, odometry sequence, tracking folder or raw drive, or a folder
      of KITTI ``.bin`` scans alone (as ``velodyne/`` or itself): the velodyne scans,
      rings from scan order
      (:func:`~jaxfuse.io.recover_rings`); no image or calibration is read or needed
      (an object folder's frames with an image but no scan are named, ``left_out``).
    * A folder of nuScenes lidar files (``samples/LIDAR_TOP``, ``*.pcd.bin``): their ring
      index and intensity columns.
    * A folder of PCD scans, one per frame (``bag_to_pcd``'s output): each read as
      :func:`read_scan` reads it, frames in the order their names' numbers run.
    * Packet capture (:func:`read_capture`): Velodyne rotations, or Ouster frames
      (``metadata``: the sensor's JSON).
    * ROS bag: ``topic=None`` decodes the bag's VelodyneScan packets into full rotations
      (any Velodyne model); a named topic is read per message (PointCloud2, laser ids
      as :func:`cloud_laser_ids` finds them; or VelodyneScan).
    """
    path = Path(path)
    if metadata is not None and not is_capture(path):
        raise ValueError(f"--metadata is for an Ouster .pcap, but {path} is not a capture")
    if topic is not None and not is_bag(path):
        raise ValueError(f"--topic is for bag input, but {path} is "
                         + ("a packet capture" if is_capture(path) else "not a ROS bag"))
    if is_capture(path):
        frames = read_capture(path, metadata=metadata)
        return FrameSource(_numbered(len(frames)),
                           lambda i: _cloud_scan(frames[i], return_intensity),
                           layout="pcap", report=frames.report, serial=True)
    if not is_bag(path):
        return _folder_scans(path, return_intensity)
    return _bag_scans(path, topic, return_intensity)


def _folder_scans(path: Path, return_intensity: bool) -> FrameSource:
    """:func:`open_scans` of a folder: nuScenes lidar files, KITTI scans (a folder of
    them, an object folder, a raw drive, a tracking folder) or PCD scans."""
    nuscenes = _nuscenes_folder(path)
    if nuscenes is not None:
        return FrameSource(nuscenes, lambda i: read_scan(
            path / f"{nuscenes[i]}.pcd.bin", return_intensity=return_intensity),
            layout="nuscenes")
    scans = _velodyne_folder(path)
    if scans is not None:
        ids = [p.stem for p in data_files(scans, "*.bin")]
        pcds = data_files(scans, "*.pcd")
        if pcds:  # one kind a folder: which frames were meant is not ours to guess
            raise ValueError(f"{scans}: holds both KITTI .bin scans ({len(ids)}) and .pcd "
                             f"scans ({len(pcds)}); put each kind in a folder of its own")
        others = {f.stem for sub, suffix in (("image_2", ".png"), ("calib", ".txt"))
                  for f in data_files(path / sub, f"*{suffix}")}
        report, missing = (_scans_missing("velodyne", ids, others) if scans != path
                           else ([], []))
        return _bin_scans(scans, ids, return_intensity, layout="object", report=report,
                          left_out=missing)
    from ._kitti_raw import is_kitti_raw_drive

    if is_kitti_raw_drive(path):
        return _raw_drive_scans(path, return_intensity)
    pcds = _pcd_folder(path)
    if pcds is not None:
        return FrameSource(pcds, lambda i: read_scan(path / f"{pcds[i]}.pcd",
                                                     return_intensity=return_intensity),
                           layout="pcd")
    captures = data_files(path, "*.pcap")
    if captures:
        raise ValueError(f"{path}: a folder holding {captures[0].name}"
                         + (f" and {len(captures) - 1} more" if len(captures) > 1 else "")
                         + ": give the capture itself as the input")
    kitti = open_kitti(path)  # names what a folder that is no KITTI layout lacks
    if _layout(kitti) != "tracking":
        raise ValueError(f"{path}: holds no KITTI scans (velodyne/*.bin)")
    return FrameSource(kitti.frame_ids, lambda i: _bin_scan(*kitti.scan(i), return_intensity),
                       layout="tracking", report=kitti.report, left_out=kitti.left_out)


def _bag_scans(path: Path, topic: str | None, return_intensity: bool) -> FrameSource:
    """:func:`open_scans` of a ROS bag: full Velodyne rotations, or a topic's clouds."""
    from ._rosbag import RosbagSource, read_velodyne_bag

    if topic is None:
        rotations = read_velodyne_bag(path)
        return FrameSource(_numbered(len(rotations)),
                           lambda i: _cloud_scan(rotations[i], return_intensity),
                           layout="bag", report=rotations.report, serial=True)
    source = RosbagSource(path, {"cloud": topic})

    def load_message(i):
        cloud = source[i]["cloud"]
        points = cloud.points.astype(np.float32)
        return _scan(points, cloud_laser_ids(points, cloud.ring, source=f"topic {topic}"),
                     cloud.intensity, return_intensity)

    return FrameSource(_numbered(len(source)), load_message, layout="bag",
                       report=source.report, serial=True)


def cloud_laser_ids(points, ring, *, source: str = "scan") -> np.ndarray:
    """``(N,)`` laser ids of a cloud read from a file or a bag: its ``ring`` field as
    given; without one (``ring=None``), from its elevations
    (:func:`jaxfuse.range_image.laser_ids`), else from its order, for a KITTI scan stored
    without ids (a ``.bin`` converted to PCD, or kitti2bag's PointCloud2 of x y z
    intensity; :func:`recover_rings` refuses any other order). The error names
    ``source``."""
    from ..range_image import laser_ids
    from ._kitti import recover_rings

    if ring is None and len(points) == 0:
        raise ValueError(f"{source}: holds no points")
    try:
        return laser_ids(points, ring, source=source)
    except ValueError:
        try:
            return recover_rings(np.asarray(points))
        except ValueError:
            raise ValueError(f"{source}: no ring field, and neither the elevations nor the "
                             "order of its points tell the lasers apart (it is no KITTI scan "
                             "in laser-by-laser order either): give a cloud with a ring "
                             "(laser id) field") from None


def read_scan(path, *, metadata=None, return_intensity: bool = False) -> tuple:
    """One scan from a file: ``(points (N, 3) float32, ring (N,) int)``, and with
    ``return_intensity`` a third entry, the ``(N,)`` float32 intensity (KITTI:
    reflectance; a PCD: its ``intensity`` field), or None where the file has none.

    A KITTI ``.bin`` (rings from scan order), a nuScenes ``.pcd.bin`` (x y z intensity
    ring), a PCD (laser ids from its ``ring`` or ``channel`` field, else from its
    elevations) or a capture of one full frame.
    """
    from ._kitti import read_velodyne_bin, recover_rings
    from ._nuscenes import is_nuscenes_bin, read_nuscenes_bin
    from ._pcd import read_pcd

    path = Path(path)
    if metadata is not None and not is_capture(path):
        raise ValueError(f"--metadata is for an Ouster .pcap, but {path} is not a capture")
    if is_capture(path):
        frames = read_capture(path, metadata=metadata)
        if len(frames) != 1:
            raise ValueError(f"{path}: holds {len(frames)} full frames; give --out a folder "
                             "for one FRAME.npz per frame")
        return _cloud_scan(frames[0], return_intensity)
    suffix = path.suffix.lower()
    if is_nuscenes_bin(path):
        return _scan(*read_nuscenes_bin(path), return_intensity)
    if suffix == ".bin":
        scan = read_velodyne_bin(path)
        return _bin_scan(scan, recover_rings(scan), return_intensity)
    if suffix == ".pcd":
        cloud = read_pcd(path)
        if len(cloud) == 0:
            raise ValueError(f"{path}: the PCD holds no finite points")
        rings = cloud_laser_ids(cloud.points, cloud.ring, source=str(path))
        return _scan(cloud.points, rings, cloud.intensity, return_intensity)
    raise ValueError(f"{path}: unsupported input {suffix!r}; give a KITTI .bin, a .pcd or a "
                     ".pcap")


def lidar_camera_layout(path) -> str:
    """``"kitti"`` for a KITTI object folder (``calib/`` and ``velodyne/``), odometry
    sequence (``calib.txt`` and ``velodyne/``) or tracking folder, ``"kitti_raw"``
    for a KITTI raw drive (``image_02/data/`` and ``velodyne_points/data/``, calibration
    beside it or in its date folder), ``"opencalib"`` for an OpenCalib sample folder (a
    ``.pcd`` beside its image and JSON calibration)."""
    from ._kitti_raw import is_kitti_raw_drive

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"folder not found: {path}")
    has_calib = (path / "calib").is_dir() or (path / "calib.txt").is_file()
    if has_calib and (path / "velodyne").is_dir():  # an object folder or odometry sequence
        return "kitti"
    if is_kitti_raw_drive(path) and (path / "velodyne_points" / "data").is_dir():
        return "kitti_raw"
    if data_files(path, "*.pcd"):
        return "opencalib"
    raise ValueError(f"{path}: neither a KITTI folder (calib/ and velodyne/), a KITTI raw "
                     "drive (image_02/data/ and velodyne_points/data/) nor an OpenCalib "
                     "folder (a .pcd with image and JSON calibration)")


@dataclass(frozen=True)
class LidarCameraFrame:
    """One lidar scan and the camera image it was calibrated to (numpy).

    points: ``(N, 3)`` float32, lidar frame. ring: ``(N,)`` laser ids (KITTI: from scan
    order; a cloud without a ring field: from its elevations). intensity: ``(N,)`` or
    None. image: ``(H, W, 3)`` uint8 RGB. K: ``(3, 3)``; dist: ``(5,)`` OpenCV
    coefficients, or None for a rectified image. T_cam_lidar: ``(4, 4)``. time: ``(N,)``
    seconds of each point's return where the file holds them (OpenCalib) or its scan
    order tells them (KITTI: :func:`~jaxfuse.io.sweep_time`), else None.
    """

    points: np.ndarray
    ring: np.ndarray
    intensity: np.ndarray | None
    image: np.ndarray
    K: np.ndarray
    dist: np.ndarray | None
    T_cam_lidar: np.ndarray
    source: str
    time: np.ndarray | None = None


def load_lidar_camera(path, *, frame_id=None) -> LidarCameraFrame:
    """The scan, image and calibration of a KITTI object folder's or raw drive's frame
    ``frame_id`` (the left colour camera) or of an OpenCalib sample folder (``frame_id``
    None)."""
    from ._opencalib import load_opencalib

    layout = lidar_camera_layout(path)
    if layout in ("kitti", "kitti_raw"):
        if frame_id is None:
            raise ValueError(f"{path}: a KITTI folder needs a frame id")
        from ._kitti_raw import kitti_frame

        return _kitti_lidar_camera(kitti_frame(path, frame_id), path)
    if frame_id is not None:
        raise ValueError(f"{path}: an OpenCalib folder holds one frame; give no frame id")
    f = load_opencalib(path)
    rings = cloud_laser_ids(f.points, f.ring, source=str(f.pcd_path))
    return LidarCameraFrame(f.points, rings, f.intensity, f.image, f.K, f.dist, f.T_cam_lidar,
                            str(f.pcd_path), time=f.time)


def _kitti_lidar_camera(frame, path) -> LidarCameraFrame:
    """A KITTI frame's scan, left image and calibration as a :class:`LidarCameraFrame`."""
    from ._kitti import sweep_time

    points = np.ascontiguousarray(frame.velodyne[:, :3])
    return LidarCameraFrame(points, frame.rings, frame.velodyne[:, 3], frame.left,
                            frame.calib.K, None, frame.calib.T_cam_velo(),
                            f"{path} frame {frame.frame_id}",
                            time=sweep_time(points, rings=frame.rings))


def open_lidar_camera(path) -> FrameSource:
    """Every frame of a KITTI folder (object, odometry or tracking layout) or raw drive
    that has a scan, a left image and calibration; ``source[i] ->``
    :class:`LidarCameraFrame`. An OpenCalib folder holds one frame: use
    :func:`load_lidar_camera`."""
    if lidar_camera_layout(path) == "opencalib":
        raise ValueError(f"{path} is an OpenCalib folder, which holds one frame; read it "
                         "with io.load_lidar_camera")
    kitti = open_kitti(path)
    return FrameSource(kitti.frame_ids, lambda i: _kitti_lidar_camera(kitti[i], path),
                       layout=_layout(kitti), report=kitti.report, left_out=kitti.left_out)


@dataclass(frozen=True)
class StereoFrame:
    """What the planar correction needs of one frame (numpy): the rectified RGB pair,
    the left camera's ``K`` ``(3, 3)``, the baseline (m), the planar scan in the left
    camera frame ``(N, 3)`` float32 with its ``(N,)`` mask, and a note (ring used)."""

    left: np.ndarray
    right: np.ndarray
    K: np.ndarray
    baseline: float
    scan_cam: np.ndarray
    scan_valid: np.ndarray
    note: str = ""


def _check_topics(topics) -> dict:
    if not topics:
        raise ValueError("a bag needs --topics " + ",".join(f"{n}=TOPIC" for n in STEREO_TOPICS))
    missing = [n for n in STEREO_TOPICS if n not in topics]
    unknown = sorted(set(topics) - set(STEREO_TOPICS))
    if missing or unknown:
        raise ValueError(f"--topics needs exactly {', '.join(STEREO_TOPICS)}"
                         + (f"; missing {', '.join(missing)}" if missing else "")
                         + (f"; unknown {', '.join(unknown)}" if unknown else ""))
    return dict(topics)


def open_stereo(path, *, scan_elevation: float = 0.0, topics: Mapping[str, str] | None = None,
                lidar_to_camera=None) -> FrameSource:
    """Stereo pairs with a planar scan; ``source[i] ->`` :class:`StereoFrame`.

    KITTI folders and raw drives: the planar scan is the velodyne ring whose median
    elevation is nearest ``scan_elevation`` degrees (:func:`~jaxfuse.io.ring_scan`). ROS
    bags:
    ``topics`` maps each of :data:`STEREO_TOPICS` to a topic: the rectified pair, both
    camera infos (``K`` from the left ``P``, the baseline from the right
    ``P[0, 3] = -fx·B``) and a LaserScan, mapped into the left camera by
    ``lidar_to_camera`` (a YAML file or a ``(4, 4)`` matrix); frames follow the left
    image, partners paired by nearest stamp.
    """
    path = Path(path)
    if not is_bag(path):
        if topics is not None or lidar_to_camera is not None:
            raise ValueError(f"--topics and --lidar-to-camera are for bag input, but {path} "
                             "is not a ROS bag")
        from ._kitti_planar import ring_scan

        kitti = open_kitti(path, need_right=True)

        def load_kitti(i):
            frame = kitti[i]
            scan, ring = ring_scan(frame.velodyne, frame.rings, frame.calib.T_cam_velo(),
                                   scan_elevation=scan_elevation)
            return StereoFrame(frame.left, frame.right, frame.calib.K, frame.calib.baseline,
                               scan, np.ones(len(scan), bool), f"ring {ring}")

        return FrameSource(kitti.frame_ids, load_kitti, layout=_layout(kitti),
                           report=kitti.report, left_out=kitti.left_out)
    from ._kitti_planar import to_camera
    from ._rosbag import RosbagSource
    from ._transform_yaml import read_transform_yaml

    names = _check_topics(topics)
    if lidar_to_camera is None:
        raise ValueError("a bag needs --lidar-to-camera YAML (the planar scanner -> left "
                         "camera transform)")
    T = (np.asarray(lidar_to_camera, np.float64) if isinstance(lidar_to_camera, np.ndarray)
         else read_transform_yaml(lidar_to_camera))
    source = RosbagSource(path, {n: names[n] for n in STEREO_TOPICS}, reference="left")

    def load_bag(i):
        frame = source[i]
        left_info, right_info = frame["left_info"], frame["right_info"]
        baseline = -float(right_info.P[0, 3]) / float(right_info.P[0, 0])
        if not baseline > 0:
            raise ValueError(f"{names['right_info']}: P[0, 3] = {right_info.P[0, 3]} gives no "
                             "positive baseline (expected -fx·B for the right camera)")
        scan = frame["scan"]
        xy = np.nan_to_num(scan.points, nan=0.0)
        scan_cam = to_camera(np.c_[xy, np.zeros(len(xy))].astype(np.float64), T)
        return StereoFrame(frame["left"], frame["right"], np.asarray(left_info.P[:, :3]),
                           baseline, scan_cam, np.asarray(scan.valid, bool))

    return FrameSource(_numbered(len(source)), load_bag, layout="bag", report=source.report,
                       serial=True)

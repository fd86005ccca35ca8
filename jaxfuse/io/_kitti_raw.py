"""KITTI raw-drive layout (the synced+rectified ``*_sync`` drives).

Layout::

    DATE/calib_cam_to_cam.txt, calib_velo_to_cam.txt
    DATE/DATE_drive_NNNN_sync/image_02/data/0000000000.png  (+ image_02/timestamps.txt)
                              image_03/data/...             (right colour camera)
                              velodyne_points/data/0000000000.bin (+ timestamps.txt)

The calibration is returned as a :class:`KittiCalib`, so ``T_cam_velo``, ``K`` and
``baseline`` mean the same as for the object-benchmark layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._common import (check_finite, check_rotation, data_files, read_image, read_key_values,
                      require_file)
from ._kitti import (KittiCalib, KittiFrame, check_image_calib, complete_frames,
                     load_kitti_frame, read_velodyne_bin, recover_rings, velo_to_cam)

__all__ = ["KittiRawDrive", "KittiRawFrame", "is_kitti_raw_drive", "kitti_frame",
           "read_kitti_raw_calib", "read_kitti_timestamps", "write_kitti_raw_calib"]

_TEXT_KEYS = ("calib_time",)
_STREAMS = {"left": "image_02", "right": "image_03", "velodyne": "velodyne_points"}


def _take(path: Path, values: dict, key: str, shape: tuple[int, int]) -> np.ndarray:
    if key not in values:
        raise ValueError(f"{path}: missing required key {key!r}")
    if values[key].size != shape[0] * shape[1]:
        raise ValueError(f"{path}: {key} has {values[key].size} values, expected "
                         f"{shape[0] * shape[1]}")
    return check_finite(values[key].reshape(shape), path, key)


def is_kitti_raw_drive(path) -> bool:
    """Whether ``path`` is laid out as a raw drive (``image_02/data/``)."""
    return (Path(path) / _STREAMS["left"] / "data").is_dir()


def stream_ids(drive: Path, name: str) -> set[str]:
    """The frame ids (numbered file names) of one stream of a raw drive: ``name`` is
    ``"left"``, ``"right"`` or ``"velodyne"``."""
    folder = drive / _STREAMS[name] / "data"
    if not folder.is_dir():
        raise FileNotFoundError(f"{drive}: missing {_STREAMS[name]}/data ({name} stream)")
    suffix = ".bin" if name == "velodyne" else ".png"
    # frames are numbered (0000000000.png ...): other names are not frames
    found = {p.stem for p in data_files(folder, f"*{suffix}") if p.stem.isdigit()}
    if name == "velodyne" and not found and any(folder.glob("*.txt")):
        raise ValueError(f"{folder}: holds .txt scans (unsynced 'extract' data); "
                         "use the '_sync' drive with .bin scans")
    return found


def read_kitti_raw_calib(cam_to_cam, velo_to_cam) -> KittiCalib:
    """Read a raw drive's ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``.

    ``P0..P3`` are ``P_rect_00..03``, ``R0_rect`` is ``R_rect_00`` and
    ``Tr_velo_to_cam`` is ``[R | T]`` of the velodyne file; every other entry
    (``K_xx``, ``D_xx``, ``S_rect_xx``, ...) is kept in ``extra``.
    """
    cam_path = require_file(cam_to_cam, "KITTI calib_cam_to_cam file")
    velo_path = require_file(velo_to_cam, "KITTI calib_velo_to_cam file")
    cam, velo = (read_key_values(p, text_keys=_TEXT_KEYS) for p in (cam_path, velo_path))
    fields = {f"P{i}": _take(cam_path, cam, f"P_rect_0{i}", (3, 4)) for i in range(4)}
    fields["R0_rect"] = check_rotation(_take(cam_path, cam, "R_rect_00", (3, 3)), cam_path,
                                       "R_rect_00")
    R = check_rotation(_take(velo_path, velo, "R", (3, 3)), velo_path, "R")
    T = _take(velo_path, velo, "T", (3, 1))
    fields["Tr_velo_to_cam"] = np.hstack([R, T])
    extra = {k: v for k, v in cam.items() if not k.startswith(("P_rect_0", "R_rect_00"))}
    extra.update({f"velo_{k}": v for k, v in velo.items()})
    return KittiCalib(**fields, extra=extra, source=str(cam_path))


def write_kitti_raw_calib(path, T_cam_velo, cam_to_cam, velo_to_cam_path) -> None:
    """Write ``velo_to_cam_path`` (a raw drive's ``calib_velo_to_cam.txt``) to ``path``
    with ``R`` and ``T`` replaced so that, read with ``cam_to_cam``, its
    :meth:`KittiCalib.T_cam_velo` (camera 2) equals ``T_cam_velo`` (``(4, 4)`` velodyne ->
    rectified left camera); every other line is copied as it is. Atomic. ``path`` must
    not be the template."""
    from .._atomic import write_text

    template = require_file(velo_to_cam_path, "KITTI calib_velo_to_cam file")
    if Path(path).resolve() == template.resolve():
        raise ValueError(f"{path} would overwrite the calibration it is written from; "
                         "choose another path")
    Tr = velo_to_cam(read_kitti_raw_calib(cam_to_cam, template), T_cam_velo)
    values = {"R": Tr[:, :3], "T": Tr[:, 3]}
    lines = []
    for line in template.read_text().splitlines(keepends=True):
        key = line.split(":", 1)[0].strip()
        if key in values:
            line = f"{key}: {' '.join(f'{v:.12e}' for v in values[key].ravel())}\n"
        lines.append(line)
    write_text(path, "".join(lines))


def read_kitti_timestamps(path) -> np.ndarray:
    """Read a KITTI ``timestamps.txt`` (``YYYY-MM-DD HH:MM:SS.fffffffff`` per line)
    as ``(N,)`` int64 nanoseconds since the Unix epoch."""
    path = require_file(path, "KITTI timestamps file")
    lines = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    try:
        stamps = np.array([np.datetime64(line.replace(" ", "T"), "ns") for line in lines])
    except ValueError as err:
        raise ValueError(f"{path}: bad timestamp ({err})") from None
    return stamps.astype(np.int64)


@dataclass(frozen=True)
class KittiRawFrame(KittiFrame):
    """A :class:`KittiFrame` of a raw drive, with its position and time stamps (ns)."""

    index: int
    stamp_ns: int
    velodyne_stamp_ns: int


class KittiRawDrive:
    """A KITTI raw ``*_sync`` drive as a sequence of frames.

    Args:
        drive: the drive folder (``..._drive_NNNN_sync``).
        calib_dir: folder with the two calib files; default: the drive folder if it
            holds them, else its parent (the date folder).
        need_right: require ``image_03`` for every frame.

    ``len(drive)`` counts the frames present in every required stream; frames
    missing from one of them are left out and listed in :attr:`report`.
    """

    def __init__(self, drive, *, calib_dir=None, need_right: bool = False):
        self.root = Path(drive)
        if not self.root.is_dir():
            raise FileNotFoundError(f"KITTI raw drive not found: {self.root}")
        if calib_dir is None:
            in_drive = (self.root / "calib_cam_to_cam.txt").is_file()
            calib_dir = self.root if in_drive else self.root.parent
        calib_dir = Path(calib_dir)
        self.calib = read_kitti_raw_calib(calib_dir / "calib_cam_to_cam.txt",
                                          calib_dir / "calib_velo_to_cam.txt")
        streams = ["left", "velodyne"] + (["right"] if need_right else [])
        # by folder name, as the report names them
        ids = {_STREAMS[name]: stream_ids(self.root, name) for name in streams}
        self.frame_ids, self.report, self.left_out = complete_frames(ids)
        if not self.frame_ids:
            raise ValueError(f"{self.root}: no frame has a file in each of "
                             + ", ".join(f"{folder}/data" for folder in ids)
                             + "; check the drive's data folders")
        self._stamps = {name: self._timestamps(name) for name in ("left", "velodyne")}

    def _timestamps(self, name: str) -> np.ndarray:
        path = self.root / _STREAMS[name] / "timestamps.txt"
        stamps = read_kitti_timestamps(path)
        last = max(self.frame_ids)
        if len(stamps) <= int(last):
            raise ValueError(f"{path}: {len(stamps)} timestamps, but frame {last} exists")
        return stamps

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for a drive of {len(self)} frames")
        return i % len(self)

    def scan(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``'s velodyne scan alone, without reading its images: ``(N, 4)``
        float32 (x, y, z, reflectance) and its ``(N,)`` ring ids (``recover_rings``)."""
        fid = self.frame_ids[self._index(i)]
        velodyne = read_velodyne_bin(self.root / "velodyne_points" / "data" / f"{fid}.bin")
        return velodyne, recover_rings(velodyne)

    def __getitem__(self, i: int) -> KittiRawFrame:
        i = self._index(i)
        fid = self.frame_ids[i]
        left = read_image(self.root / "image_02" / "data" / f"{fid}.png")
        check_image_calib(self.calib, left, self.root / "image_02" / "data" / f"{fid}.png")
        right_path = self.root / "image_03" / "data" / f"{fid}.png"
        right = read_image(right_path) if right_path.is_file() else None
        if right is not None and right.shape != left.shape:
            raise ValueError(f"{right_path}: shape {right.shape} differs from the left image "
                             f"{left.shape}")
        velodyne = read_velodyne_bin(self.root / "velodyne_points" / "data" / f"{fid}.bin")
        return KittiRawFrame(fid, left, right, velodyne, recover_rings(velodyne), self.calib,
                             i, int(self._stamps["left"][int(fid)]),
                             int(self._stamps["velodyne"][int(fid)]))


def kitti_frame(path, frame_id: str, *, need_right: bool = False):
    """Frame ``frame_id`` (as int or string) of a KITTI object folder or raw drive (a
    :class:`~jaxfuse.io.KittiFrame`; ``need_right``: its right image is required)."""
    if not is_kitti_raw_drive(path):
        return load_kitti_frame(path, frame_id, need_right=need_right)

    frame_id = f"{int(frame_id):010d}" if str(frame_id).isdigit() else str(frame_id)
    drive = KittiRawDrive(path, need_right=need_right)
    if frame_id not in drive.frame_ids:
        raise ValueError(f"{path}: no frame {frame_id} with an image_02 image and a velodyne "
                         f"scan{' and an image_03 image' if need_right else ''} (the drive "
                         f"has {drive.frame_ids[0]} to {drive.frame_ids[-1]})")
    return drive[drive.frame_ids.index(frame_id)]

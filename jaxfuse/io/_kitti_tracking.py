"""KITTI tracking-benchmark layout: ``ROOT/image_02/SEQ/FRAME.png`` (left colour),
``ROOT/image_03/SEQ/FRAME.png`` (right), ``ROOT/velodyne/SEQ/FRAME.bin`` and one
``ROOT/calib/SEQ.txt`` per sequence, whose ``R_rect`` and ``Tr_velo_cam`` lines carry no
colon. Its frames are named ``SEQ_FRAME`` (``0003_000010``), so that every sequence of
the benchmark reads as one folder of frames (:class:`~jaxfuse.io.KittiFolder`)."""

from __future__ import annotations

from pathlib import Path

from ._common import data_files

__all__ = ["TRACKING_KEYS", "is_kitti_tracking", "tracking_paths", "tracking_streams"]

TRACKING_KEYS = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam",
                 "Tr_imu_velo": "Tr_imu_to_velo"}
"""The tracking benchmark's calibration keys, by the object benchmark's names for them."""

_SUFFIX = {"image_02": ".png", "image_03": ".png", "velodyne": ".bin"}


def is_kitti_tracking(root) -> bool:
    """Whether ``root`` is laid out as KITTI's tracking benchmark (``image_02/SEQ/``
    beside ``calib/``), not as a raw drive (``image_02/data/``)."""
    left = Path(root) / "image_02"
    return left.is_dir() and not (left / "data").is_dir() and (Path(root) / "calib").is_dir()


def tracking_paths(root: Path, frame_id: str) -> tuple[Path, Path, Path, Path]:
    """``(calib, left image, right image, scan)`` of tracking frame ``SEQ_FRAME``."""
    seq, sep, frame = str(frame_id).partition("_")
    if not (sep and seq and frame):
        raise ValueError(f"{root}: a KITTI tracking frame is named SEQUENCE_FRAME, such as "
                         f"0003_000010; got {frame_id!r}")
    return (root / "calib" / f"{seq}.txt", root / "image_02" / seq / f"{frame}.png",
            root / "image_03" / seq / f"{frame}.png", root / "velodyne" / seq / f"{frame}.bin")


def tracking_streams(root: Path, need_right: bool) -> dict[str, set[str]]:
    """Stream name -> the ``SEQ_FRAME`` ids it holds: the left images, the scans, the
    right images with ``need_right``, and ``calib`` (the frames of every sequence that
    has its calibration file)."""
    streams = {}
    for name in ["image_02", "velodyne"] + ["image_03"] * need_right:
        folder = root / name
        sequences = sorted(p for p in folder.iterdir() if p.is_dir()
                           and not p.name.startswith(".")) if folder.is_dir() else []
        streams[name] = {f"{seq.name}_{p.stem}" for seq in sequences
                         for p in data_files(seq, f"*{_SUFFIX[name]}")}
    every = set.union(*streams.values())
    streams["calib"] = {fid for fid in every
                        if (root / "calib" / f"{fid.partition('_')[0]}.txt").is_file()}
    return streams

"""A KITTI raw-drive layout built from the shared data: what the sequence tests and
``benchmarks/sequence_speed.py`` run the CLIs on."""

from __future__ import annotations

from pathlib import Path

STREAMS = (("image_02", "image_2", "png"), ("image_03", "image_3", "png"),
           ("velodyne_points", "velodyne", "bin"))


def raw_drive(data: Path, folder: Path, frames: int) -> Path:
    """``folder/2011_09_26/2011_09_26_drive_0001_sync`` holding ``frames`` frames, each a
    symlink to the shared object-benchmark frame ``kitti/training/000000``, beside the
    real raw calibration files of that day; returns the drive folder."""
    data = Path(data).resolve()  # the links must not depend on the working directory
    kitti = data / "kitti" / "training"
    date = folder / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    date.mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        (date / name).symlink_to(data / "kitti" / "raw_calib_2011_09_26" / name)
    for stream, source, suffix in STREAMS:
        (drive / stream / "data").mkdir(parents=True)
        (drive / stream / "timestamps.txt").write_text("".join(
            f"2011-09-26 13:02:25.{i:09d}\n" for i in range(frames)))
        for i in range(frames):
            (drive / stream / "data" / f"{i:010d}.{suffix}").symlink_to(
                kitti / source / f"000000.{suffix}")
    return drive

"""The sequence modes of the real commands (`jaxfuse upsample`, `jaxfuse correct` with a
folder or bag as input): killed midway and resumed, KITTI raw drives, ROS bags. Each
sequence frame is compared with the one-frame command on the same input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _runs import done_frames, finish, read_results, wait_for

REPO = Path(__file__).resolve().parent.parent


# --- the real commands on a KITTI sequence (the shared frame, linked N times) ----------

def _kitti_sequence(kitti_root, folder, frames):
    for stream, suffix in (("image_2", "png"), ("image_3", "png"), ("velodyne", "bin"),
                           ("calib", "txt")):
        (folder / stream).mkdir(parents=True)
        for i in range(frames):
            (folder / stream / f"{i:06d}.{suffix}").symlink_to(
                kitti_root / stream / f"000000.{suffix}")
    return folder


def _cli(*args):
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen([sys.executable, "-m", "jaxfuse.cli", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


UPSAMPLE = ["--factor", "2", "--cols", "1024"]


@pytest.fixture(scope="module")
def single_scan_upsampled(kitti_root, tmp_path_factory):
    """`jaxfuse upsample` of the shared KITTI scan file (the one-frame command)."""
    single = tmp_path_factory.mktemp("single") / "single.npz"
    code, err = finish(_cli("upsample", kitti_root / "velodyne" / "000000.bin", "--out",
                             single, *UPSAMPLE))
    assert code == 0, err[-2000:]
    with np.load(single) as data:
        return dict(data)


def test_cli_upsample_sequence_killed_then_resumed(kitti_root, tmp_path, single_scan_upsampled):
    """Kill `jaxfuse upsample FOLDER` midway, resume: every frame (the same scan) equals
    the single-scan command's output, and nothing finished was recomputed."""
    frames = 12
    seq = _kitti_sequence(kitti_root, tmp_path / "seq", frames)
    out = tmp_path / "out"
    sequence = ["upsample", seq, "--out", out, *UPSAMPLE, "--batch-size", "1", "--devices", "2"]
    proc = _cli(*sequence)
    wait_for(out, proc, 2)
    proc.send_signal(signal.SIGKILL)
    finish(proc)
    before = done_frames(out)
    assert 2 <= len(before) < frames, "the run was not interrupted midway"
    stamps = {k: (out / v["file"]).stat().st_mtime_ns for k, v in before.items()}
    code, err = finish(_cli(*sequence))
    assert code == 2 and "pass --resume" in err  # refuses to start over silently
    code, err = finish(_cli(*sequence, "--resume"))
    assert code == 0, err[-2000:]
    assert f"({len(before)} already done, resuming)" in err and "ETA" in err
    for key, stamp in stamps.items():
        assert (out / before[key]["file"]).stat().st_mtime_ns == stamp
    results = read_results(out)
    assert len(results) == frames and not list(out.glob(".*"))
    ref = single_scan_upsampled
    for key, arrays in results.items():
        np.testing.assert_array_equal(arrays["points"], ref["points"], err_msg=key)
        np.testing.assert_array_equal(arrays["interpolated"], ref["interpolated"])


def _kitti_raw_drive(kitti_root, data_root, folder, frames):
    """A raw-drive layout (date folder with the real raw calib files) whose frames are
    the shared object-benchmark frame, linked ``frames`` times."""
    date = folder / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        (date / name).parent.mkdir(parents=True, exist_ok=True)
        (date / name).symlink_to(data_root / "kitti" / "raw_calib_2011_09_26" / name)
    for stream, source, suffix in (("image_02", "image_2", "png"), ("image_03", "image_3", "png"),
                                   ("velodyne_points", "velodyne", "bin")):
        (drive / stream / "data").mkdir(parents=True)
        (drive / stream / "timestamps.txt").write_text("".join(
            f"2011-09-26 13:02:25.{i:09d}\n" for i in range(frames)))
        for i in range(frames):
            (drive / stream / "data" / f"{i:010d}.{suffix}").symlink_to(
                kitti_root / source / f"000000.{suffix}")
    return drive


def test_cli_upsample_raw_drive_and_bag(kitti_root, data_root, tmp_path,
                                        single_scan_upsampled):
    """Sequence inputs besides KITTI object folders: a raw drive, and the real VLP-16
    packet bag (cut into full rotations). Each frame equals the single-scan command on
    the same scan (the rotation written to a PCD with its rings)."""
    from jaxfuse.io import read_vlp16_bag, write_pcd

    drive = _kitti_raw_drive(kitti_root, data_root, tmp_path / "raw", 2)
    code, err = finish(_cli("upsample", drive, "--out", tmp_path / "raw_out", *UPSAMPLE))
    assert code == 0, err[-2000:]
    raw = read_results(tmp_path / "raw_out")
    assert sorted(raw) == ["0000000000", "0000000001"]
    for key, arrays in raw.items():
        np.testing.assert_array_equal(arrays["points"], single_scan_upsampled["points"],
                                      err_msg=key)

    bag = data_root / "velodyne_vlp16" / "1673400471837873222"
    options = ["--factor", "4", "--cols", "1800"]
    code, err = finish(_cli("upsample", bag, "--out", tmp_path / "bag_out", *options))
    assert code == 0, err[-2000:]
    assert "full rotations" in err  # the decoder's report is passed on
    results = read_results(tmp_path / "bag_out")
    scans = read_vlp16_bag(bag).scans
    assert len(results) == len(scans) >= 2
    last = f"{len(scans) - 1:06d}"
    write_pcd(tmp_path / "last.pcd", scans[-1].points, fields={"ring": scans[-1].ring})
    code, err = finish(_cli("upsample", tmp_path / "last.pcd", "--out",
                             tmp_path / "last.npz", *options))
    assert code == 0, err[-2000:]
    with np.load(tmp_path / "last.npz") as ref:
        np.testing.assert_array_equal(results[last]["points"], ref["points"])
        np.testing.assert_array_equal(results[last]["interpolated"], ref["interpolated"])
        assert ref["interpolated"].sum() > len(scans[-1].points)  # x4: mostly new points

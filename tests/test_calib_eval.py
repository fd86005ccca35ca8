"""The calibration benchmark's choice of frames (benchmarks/calib_eval.py): every KITTI
frame of a folder and every OpenCalib folder given, so that it scores other recordings
the same way. No refinement runs here; the frames are empty files."""

import argparse
from pathlib import Path

import pytest

from benchmarks import calib_eval


def _kitti(root: Path, ids, right=()):
    for sub in ("calib", "image_2", "image_3", "velodyne"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for fid in ids:
        for sub, ext in (("calib", "txt"), ("image_2", "png"), ("velodyne", "bin")):
            (root / sub / f"{fid}.{ext}").touch()
    for fid in right:
        (root / "image_3" / f"{fid}.png").touch()
    return root


def _args(tmp_path, **kw):
    base = {"data": tmp_path, "kitti": None, "frames": None, "opencalib": None,
            "rigs": list(calib_eval.RIGS)}
    return argparse.Namespace(**{**base, **kw})


def test_every_kitti_frame_and_opencalib_folder_gets_a_named_row(tmp_path, capsys):
    kitti = _kitti(tmp_path / "k", ["000003", "000001"], right=["000001"])
    (kitti / "velodyne" / "000009.bin").touch()  # no calib or image: not a frame
    folders = [tmp_path / "rigA", tmp_path / "rigB"]
    found = [(rig, name) for rig, name, _ in
             calib_eval.rigs(_args(tmp_path, kitti=kitti, opencalib=folders))]
    assert found == [("kitti_stereo", "kitti_stereo 000001"),
                     ("kitti_left", "kitti_left 000001"), ("kitti_left", "kitti_left 000003"),
                     ("opencalib", "opencalib rigA"), ("opencalib", "opencalib rigB")]
    assert "frame 000003 has no right image, skipped" in capsys.readouterr().out


def test_one_frame_per_rig_keeps_the_plain_rig_names(tmp_path):
    _kitti(tmp_path / "kitti" / "training", ["000000"], right=["000000"])
    names = [name for _, name, _ in calib_eval.rigs(_args(tmp_path))]
    assert names == ["kitti_stereo", "kitti_left", "opencalib"]
    only = _args(tmp_path, frames=["000000"], rigs=["kitti_left"])
    assert [name for _, name, _ in calib_eval.rigs(only)] == ["kitti_left"]


def test_a_folder_without_kitti_frames_is_a_one_line_error(tmp_path):
    with pytest.raises(SystemExit, match="no KITTI frames in .*pass --kitti DIR"):
        list(calib_eval.rigs(_args(tmp_path, rigs=["kitti_left"])))
    # OpenCalib alone needs no KITTI folder
    assert [n for _, n, _ in calib_eval.rigs(_args(tmp_path, rigs=["opencalib"]))] == ["opencalib"]


def test_unknown_rig_names_are_refused():
    with pytest.raises(SystemExit):
        calib_eval.main(["--rigs", "kitti"])

"""Tests of the calibration benchmark itself (benchmarks/calib_eval.py): its choice of
frames (every KITTI frame of a folder and every OpenCalib folder given, so that it
scores other recordings the same way) and the agreement between frames that share a
calibration. They live beside the benchmark: the library's tests (tests/) import
only jaxfuse's public names. No refinement runs here; the frames are empty files or
stand-ins."""

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import calib_eval
from jaxfuse import io
from jaxfuse.geometry import PinholeCamera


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
             calib_eval.rigs(_args(tmp_path, kitti=[kitti], opencalib=folders))]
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


def test_agreement_splits_the_shared_offset_from_the_spread_between_views():
    same = calib_eval.agreement([[3.0, 3.0, 1.0], [3.0, 3.0, 1.0]])
    assert same["common_lidar_xyz_cm"] == [3.0, 3.0, 1.0] and same["spread_cm"] == 0.0
    assert same["common_cm"] == pytest.approx(19 ** 0.5, abs=0.01)
    apart = calib_eval.agreement([[1.0, 0.0, 2.0], [-1.0, 0.0, 2.0], [0.0, 3.0, 2.0],
                                  [0.0, -3.0, 2.0]])
    assert apart["common_lidar_xyz_cm"] == [0.0, 0.0, 2.0] and apart["views"] == 4
    assert apart["spread_cm"] == pytest.approx((20 / 4) ** 0.5, abs=0.01)
    with pytest.raises(ValueError, match="V >= 2"):
        calib_eval.agreement([[1.0, 2.0, 3.0]])


def test_frames_are_grouped_by_their_given_calibration():
    A, B = np.eye(4), np.eye(4)
    B[0, 3] = 0.01
    near_A = A.copy()
    near_A[1, 3] = 1e-12
    assert calib_eval.same_calibration([A, B, A, near_A]) == [[0, 2, 3], [1]]


def test_frames_sharing_a_calibration_get_an_agreement_line(tmp_path, monkeypatch, capsys):
    # three KITTI frames, the first two of one day (one calibration), the third of another
    A, B = np.eye(4), np.eye(4)
    B[2, 3] = 0.3
    refs = {"000001": A, "000002": A, "000003": B}
    offsets = {"000001": [3.0, 2.0, 1.0], "000002": [3.2, 2.4, 0.6], "000003": [-5.0, 0.0, 0.0]}

    def fake_rigs(args):
        for fid in refs:
            yield "kitti_left", f"kitti_left {fid}", lambda fid=fid: (fid, None, refs[fid])

    def fake_evaluate(name, frame, camera, T_ref, args, basin):
        return {"rot_median_deg": 0.1, "rot_worst_deg": 0.1, "trans_median_cm": 4.0,
                "trans_worst_cm": 4.0, "errors": [[0.1, 4.0]], "trusted": [True],
                "trans_mean_lidar_xyz_cm": offsets[frame],
                "trusted_mean_lidar_xyz_cm": offsets[frame],
                "trusted_mean_rotation_deg": [0.1, 0.0, 0.0]}

    monkeypatch.setattr(calib_eval, "rigs", fake_rigs)
    monkeypatch.setattr(calib_eval, "evaluate", fake_evaluate)
    out = tmp_path / "report.json"
    calib_eval.main(["--rigs", "kitti_left", "--json", str(out)])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "agreement" in ln]
    assert len(lines) == 1 and "(frames 000001 000002)" in lines[0]
    assert "+3.1/+2.2/+0.8 cm" in lines[0] and "spread 0.30 cm" in lines[0]
    report = json.loads(out.read_text())["kitti_left frames"]
    assert [g["frames"] for g in report["agreement"]] == [["kitti_left 000001",
                                                           "kitti_left 000002"]]


def test_shared_kitti_folders_include_the_fov_cropped_frame(tmp_path):
    _kitti(tmp_path / "kitti" / "training", ["000000"], right=["000000"])
    _kitti(tmp_path / "kitti" / "object_fov" / "testing", ["000002"])
    names = [name for _, name, _ in calib_eval.rigs(_args(tmp_path, rigs=["kitti_stereo",
                                                                         "kitti_left"]))]
    # the cropped frame has no right image: a left-image view only
    assert names == ["kitti_stereo 000000", "kitti_left 000000", "kitti_left 000002"]
    # --frames picks from whichever folder holds each frame, and names one held by none
    one = _args(tmp_path, frames=["000002"], rigs=["kitti_left"])
    assert [name for _, name, _ in calib_eval.rigs(one)] == ["kitti_left"]
    with pytest.raises(SystemExit, match="--frames 000007: in none of"):
        list(calib_eval.rigs(_args(tmp_path, frames=["000000", "000007"], rigs=["kitti_left"])))


def test_verdict_counts_separate_refusals_from_silent_failures():
    errs = np.array([[0.1, 4.0, 0, 0, 0], [0.2, 9.0, 0, 0, 0], [3.0, 40.0, 0, 0, 0],
                     [0.7, 2.0, 0, 0, 0]])
    counts = calib_eval.verdict_counts(errs, np.array([True, True, False, True]))
    assert (counts["trusted"], counts["refused"], counts["silent_failures"]) == (3, 1, 2)
    assert counts["trusted_accuracy"]["trans_worst_cm"] == 9.0
    assert calib_eval.verdict_counts(errs, np.zeros(4, bool))["trusted_accuracy"] is None


def test_failure_cases_keep_the_sensors_and_take_the_scene_away():
    from benchmarks import calib_failures
    from jaxfuse import calib

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2000, 3)) * [10, 10, 1]
    rings = rng.integers(0, 64, 2000)
    image = rng.integers(0, 255, (60, 80, 3)).astype(np.uint8)
    frame = calib.CalibFrame(points=pts, image=image, rings=rings,
                             disparity=np.ones((60, 80), np.float32), focal_baseline=100.0,
                             time=io.sweep_time(pts))  # a KITTI scan's: the seam ahead
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]  # the camera looks along lidar x
    camera = PinholeCamera(fx=40.0, fy=40.0, cx=40.0, cy=30.0, width=80, height=60)
    out = calib_failures.cases(frame, camera, T, other_image=image[::-1].copy())
    assert set(out) == {"tiled", "mirrored", "blurred", "distorted", "other image", "8 rings",
                        "ground", "sector", "camera view", "driving 10 m/s"}
    for case in ("tiled", "mirrored", "blurred", "distorted", "other image"):  # image changed
        assert out[case].disparity is None and not np.array_equal(out[case].image, image)
    np.testing.assert_array_equal(out["mirrored"].image, image[:, ::-1])
    assert out["8 rings"].rings.max() == 7
    assert len(out["ground"].points) < 0.2 * len(pts)
    az = np.degrees(np.arctan2(out["sector"].points[:, 1], out["sector"].points[:, 0]))
    assert np.abs(az).max() < 10.0 and len(az) > 0
    # in front of the camera and inside the image: -1 <= -y/x < 1, -0.75 <= -z/x < 0.75
    ahead = pts[:, 0] > 0
    u, v = -pts[:, 1] / np.where(ahead, pts[:, 0], 1), -pts[:, 2] / np.where(ahead, pts[:, 0], 1)
    seen = ahead & (u >= -1) & (u < 1) & (v >= -0.75) & (v < 0.75)
    np.testing.assert_array_equal(out["camera view"].points, pts[seen])
    np.testing.assert_array_equal(out["camera view"].rings, rings[seen])
    # a scan already cropped to the image is its own camera view: no such case
    assert "camera view" not in calib_failures.cases(out["camera view"], camera, T)
    # driving along the camera's axis (lidar x), KITTI's sweep starting straight ahead at
    # the exposure: a point 30 deg left was measured 1/12 of a turn (8.3 ms) after it, so
    # from 8.3 cm further on; one 30 deg right, 11/12 of a turn after (91.7 cm on)
    moved = out["driving 10 m/s"].points - pts
    az = np.arctan2(pts[:, 1], pts[:, 0])
    phase = np.mod(az, 2 * np.pi)
    np.testing.assert_allclose(moved[:, 0], -10.0 * phase / (2 * np.pi) * 0.1, atol=3e-3)
    np.testing.assert_allclose(moved[:, 1:], 0.0, atol=2e-5)
    with pytest.raises(ValueError, match="times"):
        calib_failures.driving(dataclasses.replace(frame, time=None), T[2, :3], 10.0)
    timed = dataclasses.replace(frame, time=0.1 * (np.pi - az) / (2 * np.pi))  # seam behind
    moved = calib_failures.driving(timed, np.array([1.0, 0.0, 0.0]), 10.0).points - pts
    np.testing.assert_allclose(moved[:, 0], 10.0 * (0.05 - timed.time), atol=2e-3)
    centred = PinholeCamera(fx=40.0, fy=40.0, cx=39.5, cy=29.5, width=80, height=60)
    other = calib_failures.camera_cases(frame, centred)
    assert set(other) == {"focal +3 %", "focal -3 %", "principal point +20 px",
                          "half size, K unscaled"}
    for case, (f, cam) in other.items():  # the scan kept, the image alone, its camera other
        np.testing.assert_array_equal(f.points, pts)
        assert f.disparity is None and f.image.shape[:2] == (cam.height, cam.width)
    longer = other["focal +3 %"][1]
    assert float(longer.fx) == float(longer.fy) == pytest.approx(41.2)
    assert float(other["principal point +20 px"][1].cx) == 59.5
    f, cam = other["half size, K unscaled"]
    assert (cam.width, cam.height, float(cam.fx), float(cam.cx)) == (40, 30, 40.0, 39.5)
    # where K's principal point falls outside the half image, the input check refuses it
    assert "half size, K unscaled" not in calib_failures.camera_cases(frame, camera)


def test_distorted_image_moves_points_as_the_lens_would():
    """Barrel distortion at the camera's intrinsics: a point at normalised radius 0.4
    appears at 0.4 (1 + k1 0.4^2); the principal point stays."""
    from benchmarks import calib_failures

    camera = PinholeCamera(fx=100.0, fy=100.0, cx=150.0, cy=100.0, width=300, height=200)
    image = np.zeros((200, 300), np.uint8)
    image[99:102, 149:152] = image[99:102, 189:192] = 255  # at the centre, at x = +0.4
    out = calib_failures.distorted_image(image, camera, k1=-0.37).astype(float)
    cols = np.arange(300)
    right, centre = out[95:106, 170:], out[95:106, 140:161]
    assert abs((right.sum(0) @ cols[170:]) / right.sum() - (150 + 40 * (1 - 0.37 * 0.16))) < 0.3
    assert abs((centre.sum(0) @ cols[140:161]) / centre.sum() - 150) < 0.1


def test_camera_view_reads_the_rings_again_from_the_cropped_scan():
    """As a cropped KITTI .bin is read: ring ids from the order of the points kept (each
    laser's sweep from straight ahead to +45 deg, then from -45 deg back to it)."""
    from benchmarks import calib_failures
    from jaxfuse import calib

    phase = np.radians(np.arange(0.0, 360.0, 0.5))
    pts = np.concatenate([10 * np.c_[np.cos(e) * np.cos(phase), np.cos(e) * np.sin(phase),
                                     np.full_like(phase, np.sin(e))]
                          for e in np.radians(np.linspace(2.0, -8.0, 8))])
    frame = calib.CalibFrame(points=pts, image=np.zeros((60, 80, 3), np.uint8),
                             rings=np.repeat(np.arange(8), len(phase)) + 3)  # ids to be replaced
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    camera = PinholeCamera(fx=40.0, fy=40.0, cx=40.0, cy=30.0, width=80, height=60)
    view, share = calib_failures.camera_view(frame, camera, T, scan_order=True)
    assert 0.2 < share < 0.3  # 90 of 360 degrees
    np.testing.assert_array_equal(view.rings, np.repeat(np.arange(8), 180))
    kept, _ = calib_failures.camera_view(frame, camera, T)  # the given ids, not recovered
    np.testing.assert_array_equal(kept.rings, view.rings + 3)


def test_joint_views_pair_the_frames_of_one_calibration():
    """--joint refines the frames of one given calibration together: each frame's stereo
    view where it has one (its left image otherwise), and the left images only."""
    A, B = np.eye(4), np.eye(4)
    B[0, 3] = 0.2

    class Cam:
        width, height = 10, 5

    loaded = {"kitti_stereo 000000": ("kitti_stereo", "S0", Cam, A),
              "kitti_left 000000": ("kitti_left", "L0", Cam, A),
              "kitti_left 000002": ("kitti_left", "L2", Cam, A),
              "kitti_left 000007": ("kitti_left", "L7", Cam, B)}  # another recording day
    views = list(calib_eval.joint_views(loaded))
    assert [(v[0], v[1], v[2]) for v in views] == [
        ("kitti joint (000000 + 000002)", ["kitti_stereo 000000", "kitti_left 000002"],
         ["S0", "L2"]),
        ("kitti_left joint (000000 + 000002)", ["kitti_left 000000", "kitti_left 000002"],
         ["L0", "L2"])]
    joint = {"trusted_mean_lidar_xyz_cm": [0.0, 3.0, 1.0], "trusted_mean_rotation_deg": [0, 0, 0]}
    single = {"trusted_mean_lidar_xyz_cm": [3.0, 3.0, 5.0],
              "trusted_mean_rotation_deg": [0.1, 0, 0]}
    apart = calib_eval.against_frames(joint, {"a": single, "b": {}})
    assert apart == {"a": {"cm": 5.0, "deg": 0.1}, "b": None}

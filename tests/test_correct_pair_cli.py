"""``jaxfuse correct --stereo-calib``: a user's own rig, end to end on a simulated pair."""

import dataclasses

import cv2
import numpy as np
import pytest

from jaxfuse import sim, stereo
from jaxfuse.cli import main


def _write_png(path, rgb):
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@pytest.fixture(scope="module")
def rig_files(tmp_path_factory):
    """A simulated rig with a +1 px disparity error, saved as a user would have it."""
    frame, = sim.simulate(1, seed=0, errors=sim.Errors(disparity_offset_px=1.0))
    h, w = frame.depth.shape
    d = tmp_path_factory.mktemp("rig")
    # The simulated pair is already rectified: its calibration is the identity rig.
    calib = stereo.stereo_rectify(frame.K, None, frame.K, None, np.eye(3),
                                  np.array([-frame.baseline, 0.0, 0.0]), (w, h))
    stereo.save_stereo_calibration(d / "calib.yaml", calib)
    _write_png(d / "left.png", frame.left)
    _write_png(d / "right.png", frame.right)
    scan = frame.planar
    lines = [f"{a:.6f} {r:.4f}" if v else f"{a:.6f} nan"
             for a, r, v in zip(scan.angles, scan.ranges, scan.valid)]
    (d / "scan.txt").write_text("# angle range\n" + "\n".join(lines) + "\n")
    rows = "\n".join(f"  - [{', '.join(f'{x:.9f}' for x in row)}]" for row in frame.T_cam_planar)
    (d / "T.yaml").write_text(f"T_cam_lidar:\n{rows}\n")
    return d, frame


def _argv(d, out, **over):
    args = {"--stereo-calib": d / "calib.yaml", "--left": d / "left.png",
            "--right": d / "right.png", "--scan": d / "scan.txt",
            "--lidar-to-camera": d / "T.yaml", "--num-disparities": "64"}
    args.update(over)
    argv = ["correct", "--out", str(out)]
    for k, v in args.items():
        if v is not None:
            argv += [k, str(v)]
    return argv


def test_pair_is_corrected(rig_files, tmp_path):
    d, frame = rig_files
    out = tmp_path / "pair.npz"
    assert main(_argv(d, out)) == 0
    res = np.load(out)
    assert res["depth"].shape == (1, *frame.depth.shape)
    assert int(res["status"][0]) == 0
    assert (np.isnan(res["depth"]) == np.isnan(res["depth_stereo"])).all()
    truth = frame.depth
    ok = np.isfinite(res["depth_stereo"][0]) & np.isfinite(truth) & (truth < 8)
    before = np.median(np.abs(res["depth_stereo"][0][ok] - truth[ok]))
    after = np.median(np.abs(res["depth"][0][ok] - truth[ok]))
    assert after < 0.3 * before  # the +1 px offset is mostly removed (0.46 -> 0.05 m)


def test_undetermined_calibration_file_warns(rig_files, tmp_path, capsys):
    """A calibration whose views left part of a rectified view undetermined (its file
    says so) still corrects, with a warning naming the camera and where."""
    d, _ = rig_files
    calib = stereo.load_stereo_calibration(d / "calib.yaml")
    shaky = dataclasses.replace(calib, ray_sigma=[0.5, 3.25],
                                ray_sigma_at=[[10.0, 12.0], [300.0, 7.0]])
    stereo.save_stereo_calibration(tmp_path / "shaky.yaml", shaky)
    out = tmp_path / "pair.npz"
    assert main(_argv(d, out, **{"--stereo-calib": tmp_path / "shaky.yaml"})) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "right rectified view is determined only to 3.25 px" in err
    assert "(300, 7)" in err and out.exists()
    assert main(_argv(d, tmp_path / "plain.npz")) == 0
    assert "warning:" not in capsys.readouterr().err


def test_pair_without_stereo_depth_says_it_is_not_corrected(rig_files, tmp_path, capsys):
    d, frame = rig_files
    black = np.zeros_like(frame.left)
    _write_png(tmp_path / "left.png", black)
    _write_png(tmp_path / "right.png", black)
    out = tmp_path / "pair.npz"
    assert main(_argv(d, out, **{"--left": tmp_path / "left.png",
                                 "--right": tmp_path / "right.png"})) == 0
    last = capsys.readouterr().err.splitlines()[-1]
    assert last.startswith("warning: the depth is not corrected, status TOO_FEW_PAIRS")
    assert np.load(out)["status"].tolist() == [1]
    assert main(_argv(d, tmp_path / "plain.npz")) == 0
    assert "not corrected" not in capsys.readouterr().err


@pytest.mark.parametrize("drop,message", [
    ("--scan", "needs --scan"),
    ("--lidar-to-camera", "needs --lidar-to-camera"),
])
def test_missing_option(rig_files, tmp_path, capsys, drop, message):
    d, _ = rig_files
    out = tmp_path / "x.npz"
    assert main(_argv(d, out, **{drop: None})) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_bad_scan_file(rig_files, tmp_path, capsys):
    d, _ = rig_files
    bad = tmp_path / "scan.txt"
    bad.write_text("0.1 2.0\nnot numbers\n")
    out = tmp_path / "x.npz"
    assert main(_argv(d, out, **{"--scan": bad})) == 2
    err = capsys.readouterr().err
    assert "scan.txt" in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_image_size_must_match_calibration(rig_files, tmp_path, capsys):
    d, frame = rig_files
    small = tmp_path / "small.png"
    _write_png(small, frame.left[::2, ::2])
    assert main(_argv(d, tmp_path / "x.npz", **{"--left": small})) == 2
    assert "calibration is for" in capsys.readouterr().err


def test_a_swapped_pair_is_refused(rig_files, tmp_path, capsys):
    """--left and --right exchanged gave exit 0 with a garbage depth map (11 % of the
    pixels, 0.7-81 m) and only the 'not corrected' warning."""
    d, _ = rig_files
    out = tmp_path / "x.npz"
    capsys.readouterr()
    assert main(_argv(d, out, **{"--left": d / "right.png", "--right": d / "left.png"})) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "look swapped: 11% of the pixels get a stereo depth as given, " \
        "89% with the two exchanged; swap them" in err[0], err
    assert not out.exists()


def test_out_that_names_an_input_is_refused(rig_files, tmp_path, capsys):
    """``--out`` naming the ``--scan`` .npz replaced the scan with the result, exit 0."""
    from jaxfuse.io import read_planar_scan

    d, _ = rig_files
    angles, ranges = read_planar_scan(d / "scan.txt")
    scan = tmp_path / "scan.npz"
    np.savez(scan, angles=angles, ranges=ranges)
    kept = scan.read_bytes()
    capsys.readouterr()
    assert main(_argv(d, scan, **{"--scan": scan})) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--out {scan} would overwrite the input" in err[0], err
    assert scan.read_bytes() == kept

"""The sequence modes of the real commands (`jaxfuse upsample`, `jaxfuse correct` with a
folder or bag as input): killed midway and resumed, KITTI raw drives, ROS bags. Each
sequence frame is compared with the one-frame command on the same input. A command that
is killed or interrupted runs in a process of its own; the others run in the test's."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _runs import done_frames, finish, read_results, run_cli, wait_for

from reference.kitti_drive import raw_drive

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
    """The command in a process of its own, for the tests that kill or interrupt it."""
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen([sys.executable, "-m", "jaxfuse.cli", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


UPSAMPLE = ["--factor", "2", "--cols", "1024"]


@pytest.fixture(scope="module")
def single_scan_upsampled(kitti_root, tmp_path_factory):
    """`jaxfuse upsample` of the shared KITTI scan file (the one-frame command)."""
    from jaxfuse.cli import main

    single = tmp_path_factory.mktemp("single") / "single.npz"
    assert main(["upsample", str(kitti_root / "velodyne" / "000000.bin"), "--out",
                 str(single), *UPSAMPLE]) == 0
    with np.load(single) as data:
        return dict(data)


def test_cli_upsample_sequence_killed_then_resumed(kitti_root, tmp_path, single_scan_upsampled):
    """Kill `jaxfuse upsample FOLDER` midway, resume: every frame (the same scan) equals
    the single-scan command's output, and nothing finished was recomputed. (Enough
    frames that the kill lands midway: with 12, the run finished before the kill in one
    of five runs here, the manifest being rewritten at most every 0.2 s.)"""
    frames = 40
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
    assert f"({len(before)} already done, resuming)" in err
    for key, stamp in stamps.items():
        assert (out / before[key]["file"]).stat().st_mtime_ns == stamp
    results = read_results(out)
    assert len(results) == frames and not list(out.glob(".*"))
    ref = single_scan_upsampled
    for key, arrays in results.items():
        np.testing.assert_array_equal(arrays["points"], ref["points"], err_msg=key)
        np.testing.assert_array_equal(arrays["interpolated"], ref["interpolated"])


def test_cli_damaged_frame_is_skipped_then_retried(capfd, kitti_root, tmp_path,
                                                   single_scan_upsampled):
    """One unreadable scan in a sequence: that frame is reported and skipped (exit 1),
    the others are stored; once the file is repaired, --resume computes just it."""
    seq = _kitti_sequence(kitti_root, tmp_path / "seq", 3)
    damaged = seq / "velodyne" / "000001.bin"
    damaged.unlink()
    damaged.write_bytes(b"\0" * 10)  # not a whole number of float32 x, y, z, r records
    out = tmp_path / "out"
    code, err = run_cli(capfd, "upsample", seq, "--out", out, *UPSAMPLE, "--batch-size", "2")
    assert code == 1, err[-2000:]
    assert "frame 000001 skipped" in err and "1 failed (first 000001)" in err
    assert sorted(read_results(out)) == ["000000", "000002"]
    damaged.unlink()
    damaged.symlink_to(kitti_root / "velodyne" / "000000.bin")
    code, err = run_cli(capfd, "upsample", seq, "--out", out, *UPSAMPLE, "--resume")
    assert code == 0, err[-2000:]
    assert "1 of 3 to compute" in err
    np.testing.assert_array_equal(read_results(out)["000001"]["points"],
                                  single_scan_upsampled["points"])


def test_cli_scan_that_forms_no_range_image_is_skipped(capfd, kitti_root, tmp_path):
    """A scan of two points in a sequence (and as the first frame): reported and
    skipped, the other frames go on, and the exit status says frames were skipped."""
    seq = _kitti_sequence(kitti_root, tmp_path / "seq", 3)
    for fid in ("000000", "000002"):
        bad = seq / "velodyne" / f"{fid}.bin"
        bad.unlink()
        np.array([[5.0, 0.0, 0.0, 0.1], [5.0, 1.0, -0.4, 0.1]], np.float32).tofile(bad)
    out = tmp_path / "out"
    code, err = run_cli(capfd, "upsample", seq, "--out", out, *UPSAMPLE)
    assert code == 1, err[-2000:]
    assert "frame 000000 skipped" in err and "range image needs at least two rings" in err, \
        err[-2000:]
    assert sorted(read_results(out)) == ["000001"]


def test_cli_correct_sequence_counts_the_frames_it_could_not_correct(capfd, kitti_root,
                                                                    tmp_path):
    """A frame of black images among good ones: every frame is written with its status,
    and the last line counts the frames whose depth is the stereo's, uncorrected."""
    import cv2

    seq = _kitti_sequence(kitti_root, tmp_path / "seq", 3)
    for sub in ("image_2", "image_3"):
        (seq / sub / "000001.png").unlink()
        cv2.imwrite(str(seq / sub / "000001.png"), np.zeros((375, 1242, 3), np.uint8))
    code, err = run_cli(capfd, "correct", seq, "--out", tmp_path / "out")
    assert code == 0, err[-2000:]
    assert err.splitlines()[-1] == ("warning: the depth is not corrected in 1 of 3 frames "
                                    "(1 TOO_FEW_PAIRS); each frame's status says why")
    results = read_results(tmp_path / "out")
    assert [int(results[k]["status"]) for k in sorted(results)] == [0, 1, 0]


def test_cli_correct_sequence_whose_first_frame_is_damaged_goes_on(capfd, kitti_root,
                                                                   tmp_path):
    """The first frame's calibration without P2: it is reported and skipped and the other
    frames are corrected, exit 1 (the run stopped at the first frame, exit 2: its image
    set the canvas before any frame could be skipped)."""
    seq = _kitti_sequence(kitti_root, tmp_path / "seq", 2)
    calib = seq / "calib" / "000000.txt"
    text = calib.read_text()
    calib.unlink()
    calib.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("P2:")))
    code, err = run_cli(capfd, "correct", seq, "--out", tmp_path / "out")
    assert code == 1, err[-2000:]
    assert "frame 000000 skipped" in err and "'P2'" in err, err[-2000:]
    assert sorted(read_results(tmp_path / "out")) == ["000001"]


def test_cli_correct_sequence_of_images_of_other_sizes(capfd, kitti_root, tmp_path):
    """A first frame whose pair was cropped to 800x300 (its principal point still inside),
    then full 1242x375 frames: each frame is corrected at its own size. The first frame
    used to set the run's canvas, and every larger frame after it was skipped."""
    import cv2

    seq = _kitti_sequence(kitti_root, tmp_path / "seq", 3)
    for sub in ("image_2", "image_3"):
        image = cv2.imread(str(seq / sub / "000000.png"))
        (seq / sub / "000000.png").unlink()
        cv2.imwrite(str(seq / sub / "000000.png"), image[:300, :800])
    code, err = run_cli(capfd, "correct", seq, "--out", tmp_path / "out", "--batch-size", "3")
    assert code == 0 and "skipped" not in err, err[-2000:]
    results = read_results(tmp_path / "out")
    assert results["000000"]["depth"].shape == (300, 800)  # (its status: the crop's fit)
    assert np.isfinite(results["000000"]["depth"]).mean() > 0.5
    for key in ("000001", "000002"):
        assert results[key]["depth"].shape == (375, 1242) and int(results[key]["status"]) == 0
    np.testing.assert_array_equal(results["000001"]["depth"], results["000002"]["depth"])


def test_cli_frames_missing_a_file_are_named_and_the_exit_status_says_so(capfd, data_root,
                                                                         tmp_path):
    """A raw drive whose frame 1 has no scan and frame 3 no right image: the other
    frames are computed, the missing ones named, and the run exits 1 (it exited 0, a
    script could not tell that frames of the drive have no output)."""
    drive = raw_drive(data_root, tmp_path / "raw", 4)
    (drive / "velodyne_points" / "data" / "0000000001.bin").unlink()
    (drive / "image_03" / "data" / "0000000003.png").unlink()
    for command, extra, done in (("upsample", UPSAMPLE, ["0000000000", "0000000002",
                                                         "0000000003"]),
                                 ("correct", [], ["0000000000", "0000000002"])):
        out = tmp_path / command
        code, err = run_cli(capfd, command, drive, "--out", out, *extra)
        assert code == 1, err[-2000:]
        assert "velodyne_points: 1 of 4 frames missing (first 0000000001)" in err
        left_out = 1 if command == "upsample" else 2
        assert f"; {left_out} more left out for a missing file (first 0000000001)" in err, err
        assert sorted(read_results(out)) == done
    code, err = run_cli(capfd, "correct", drive, "--frame", "0000000002", "--out",
                        tmp_path / "one")
    assert code == 0 and "left out" not in err, err[-2000:]  # only what was asked


def test_cli_upsample_reads_the_velodyne_folder_alone(capfd, kitti_root, tmp_path,
                                                      single_scan_upsampled):
    """KITTI's velodyne download without images or calibration (as detection datasets are
    often fetched), and a bare folder of .bin scans: upsampling reads only the scans
    (both were refused as "neither a KITTI object folder nor a raw drive")."""
    scans = tmp_path / "velodyne_only" / "velodyne"
    scans.mkdir(parents=True)
    for i in range(2):
        (scans / f"{i:06d}.bin").symlink_to(kitti_root / "velodyne" / "000000.bin")
    for name, source in (("folder", scans.parent), ("bins", scans)):
        code, err = run_cli(capfd, "upsample", source, "--out", tmp_path / f"out_{name}",
                            *UPSAMPLE)
        assert code == 0, (name, err[-2000:])
        results = read_results(tmp_path / f"out_{name}")
        assert sorted(results) == ["000000", "000001"], name
        np.testing.assert_array_equal(results["000001"]["points"],
                                      single_scan_upsampled["points"])


def test_cli_upsample_sequence_of_frames_with_other_ring_counts_and_sizes(
        capfd, kitti_root, shared_path, tmp_path, single_scan_upsampled):
    """A small scan with fewer rings first (the camera-view crop of another KITTI frame:
    46 rings, 17,694 points), then full scans (64 rings, 120,000 points): every frame is
    upsampled as the one-frame command does it. The first usable frame used to set the
    run's ring count and point capacity, and every full frame after it was skipped."""
    cropped = shared_path("kitti/object_fov/testing", "cropped KITTI scan") / "velodyne"
    scans = tmp_path / "mixed"
    scans.mkdir()
    (scans / "000000.bin").symlink_to(cropped / "000002.bin")
    for i in (1, 2):
        (scans / f"{i:06d}.bin").symlink_to(kitti_root / "velodyne" / "000000.bin")
    code, err = run_cli(capfd, "upsample", scans, "--out", tmp_path / "out", *UPSAMPLE,
                        "--batch-size", "2")
    assert code == 0 and "skipped" not in err, err[-2000:]
    code, err = run_cli(capfd, "upsample", cropped / "000002.bin", "--out",
                        tmp_path / "cropped.npz", *UPSAMPLE)
    assert code == 0, err[-2000:]
    results = read_results(tmp_path / "out")
    with np.load(tmp_path / "cropped.npz") as ref:
        for name in ("points", "ring", "interpolated"):
            np.testing.assert_array_equal(results["000000"][name], ref[name], err_msg=name)
    assert results["000000"]["ring"].max() + 1 < single_scan_upsampled["ring"].max() + 1
    for key in ("000001", "000002"):
        for name in ("points", "ring", "interpolated"):
            np.testing.assert_array_equal(results[key][name], single_scan_upsampled[name],
                                          err_msg=f"{key} {name}")


def test_cli_upsample_sequence_keeps_each_frames_intensity(capfd, shared_path, tmp_path):
    """A folder of PCD scans, the first without an intensity field and the second with
    one: each frame's file holds what the one-file command writes for it. The first
    usable frame used to decide for the run, and the second lost its intensity without
    a word. A KITTI .bin output skips, and names, the frame without intensity."""
    from jaxfuse.io import read_pcd, write_pcd

    pcd = shared_path("velodyne_vlp16", "VLP-16 scan") / "1673400472138016708.pcd"
    cloud = read_pcd(pcd)
    folder = tmp_path / "pcds"
    folder.mkdir()
    write_pcd(folder / "0.pcd", cloud.points, fields={"ring": cloud.ring})
    (folder / "1.pcd").symlink_to(pcd)
    options = ["--factor", "2", "--cols", "1800"]
    code, err = run_cli(capfd, "upsample", folder, "--out", tmp_path / "out", *options)
    assert code == 0, err[-2000:]
    results = read_results(tmp_path / "out")
    for key in ("0", "1"):
        code, err = run_cli(capfd, "upsample", folder / f"{key}.pcd", "--out",
                            tmp_path / f"{key}.npz", *options)
        assert code == 0, err[-2000:]
        with np.load(tmp_path / f"{key}.npz") as one:
            assert sorted(results[key]) == sorted(one.files), key
            for name in one.files:
                np.testing.assert_array_equal(results[key][name], one[name], err_msg=name)
    assert "intensity" in results["1"] and "intensity" not in results["0"]
    code, err = run_cli(capfd, "upsample", folder, "--out", tmp_path / "bins", *options,
                        "--format", "bin")
    assert code == 1, err[-2000:]
    assert "frame 0 skipped: ValueError: the scan has no intensity, which a KITTI .bin " \
        "output needs" in err, err[-2000:]
    assert sorted(p.name for p in (tmp_path / "bins").glob("*.bin")) == ["1.bin"]


@pytest.mark.parametrize("command, out", [("upsample", "dense.pcd"), ("correct", "depth.npz")])
def test_cli_of_a_folder_without_frames_names_the_folder(capfd, tmp_path, command, out):
    """A folder of images given to `upsample` or `correct` with a file as --out: the error
    is the folder (it was "--out must be a folder" and "give --frame ID"), and nothing is
    written."""
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "left01.jpg").write_bytes(b"not a scan")
    extra = ["--factor", "2"] if command == "upsample" else []
    code, err = run_cli(capfd, command, photos, *extra, "--out", tmp_path / out)
    assert code == 2 and "is neither a KITTI object folder" in err, err
    assert "--out" not in err and "--frame" not in err and not (tmp_path / out).exists()


def test_cli_upsample_raw_drive_and_bag(capfd, kitti_root, data_root, tmp_path,
                                        single_scan_upsampled):
    """Sequence inputs besides KITTI object folders: a raw drive, the real VLP-16
    packet bag (cut into full rotations) and its packets as a pcap. Each frame equals
    the single-scan command on the same scan (the rotation written to a PCD with its
    rings); the pcap's frames equal the bag's."""
    pytest.importorskip("velodyne_decoder")
    from jaxfuse.io import read_velodyne_bag, write_pcd

    drive = raw_drive(data_root, tmp_path / "raw", 2)
    code, err = run_cli(capfd, "upsample", drive, "--out", tmp_path / "raw_out", *UPSAMPLE)
    assert code == 0, err[-2000:]
    raw = read_results(tmp_path / "raw_out")
    assert sorted(raw) == ["0000000000", "0000000001"]
    for key, arrays in raw.items():
        np.testing.assert_array_equal(arrays["points"], single_scan_upsampled["points"],
                                      err_msg=key)

    bag = data_root / "velodyne_vlp16" / "1673400471837873222"
    options = ["--factor", "4", "--cols", "1800"]
    code, err = run_cli(capfd, "upsample", bag, "--out", tmp_path / "bag_out", *options)
    assert code == 0, err[-2000:]
    assert "full rotations" in err  # the decoder's report is passed on
    results = read_results(tmp_path / "bag_out")
    scans = list(read_velodyne_bag(bag))
    assert len(results) == len(scans) >= 2
    last = f"{len(scans) - 1:06d}"
    write_pcd(tmp_path / "last.pcd", scans[-1].points, fields={"ring": scans[-1].ring})
    code, err = run_cli(capfd, "upsample", tmp_path / "last.pcd", "--out",
                        tmp_path / "last.npz", *options)
    assert code == 0, err[-2000:]
    with np.load(tmp_path / "last.npz") as ref:
        np.testing.assert_array_equal(results[last]["points"], ref["points"])
        np.testing.assert_array_equal(results[last]["interpolated"], ref["interpolated"])
        assert ref["interpolated"].sum() > len(scans[-1].points)  # x4: mostly new points

    # the same packets as a Velodyne capture: the same frames
    from _bags import velodyne_messages, velodyne_packets, write_udp_pcap

    pcap = write_udp_pcap(tmp_path / "vlp16.pcap", *velodyne_packets(velodyne_messages(bag)))
    code, err = run_cli(capfd, "upsample", pcap, "--out", tmp_path / "pcap_out", *options)
    assert code == 0, err[-2000:]
    assert "603 VLP-16 packets, 4 full rotations" in err
    from_pcap = read_results(tmp_path / "pcap_out")
    assert sorted(from_pcap) == sorted(results)
    for key, arrays in results.items():
        np.testing.assert_array_equal(from_pcap[key]["points"], arrays["points"], err_msg=key)


def test_cli_upsample_ouster_pcap(capfd, data_root, tmp_path):
    """`jaxfuse upsample SCAN.pcap`: an Ouster capture with its metadata JSON beside it
    (or named by --metadata), one frame to a file or every frame to a folder; the
    frame's points are the reader's, and both ways give the same result."""
    pytest.importorskip("ouster.sdk")
    from jaxfuse.io import read_ouster_pcap

    folder, stem = data_root / "ouster_os1_32", "OS-1-32-G_v2.1.1_1024x10"
    pcap, meta = folder / f"{stem}.pcap", folder / f"{stem}.json"
    options = ["--factor", "2", "--cols", "1024"]
    code, err = run_cli(capfd, "upsample", pcap, "--out",
                        tmp_path / "one.npz", *options)
    assert code == 0, err[-2000:]
    alone = tmp_path / "scan.pcap"  # no JSON beside it: --metadata
    alone.symlink_to(pcap)
    code, err = run_cli(capfd, "upsample", alone, "--metadata", meta,
                        "--out", tmp_path / "seq", *options)
    assert code == 0, err[-2000:]
    assert "1 OS-1-32-G 1024x10 frame(s), 1 full" in err
    results = read_results(tmp_path / "seq")
    assert sorted(results) == ["000000"]
    cloud = read_ouster_pcap(pcap)[0]
    with np.load(tmp_path / "one.npz") as one:
        np.testing.assert_array_equal(results["000000"]["points"], one["points"])
        measured = one["points"][~one["interpolated"]]
        # measured points keep the reader's coordinates (pixels two returns share, and
        # returns the filter drops, leave out a part of them)
        rows = {tuple(p) for p in cloud.points.tolist()}
        assert len(measured) > 0.6 * len(cloud)
        assert all(tuple(p) in rows for p in measured.tolist())
    code, err = run_cli(capfd, "upsample", alone, "--out", tmp_path / "x.npz", *options)
    assert code == 2 and err.count("\n") == 1
    assert "no Velodyne data packets" in err and "scan.json" in err and "--metadata" in err
    code, err = run_cli(capfd, "upsample", meta, "--metadata",
                        meta, "--out", tmp_path / "y.npz", *options)
    assert code == 2 and "--metadata is for an Ouster .pcap" in err


def test_cli_correct_sequence_interrupted_then_resumed(capfd, kitti_root, tmp_path):
    """Ctrl-C `jaxfuse correct FOLDER --out DIR` midway (exit 130), resume: every frame
    (the same KITTI frame) is identical, and matches the one-frame command."""
    frames = 12  # enough that the run is still going when the signal lands (the frames
    # handed to the writers are still written: batch, queue, then exit)
    seq = _kitti_sequence(kitti_root, tmp_path / "seq", frames)
    out = tmp_path / "out"
    command = ["correct", seq, "--out", out, "--batch-size", "2", "--devices", "2",
               "--workers", "1"]
    proc = _cli(*command)
    wait_for(out, proc, 2)
    proc.send_signal(signal.SIGINT)
    code, err = finish(proc)
    assert code == 130 and "interrupted" in err, err[-2000:]
    before = done_frames(out)
    assert 2 <= len(before) < frames, "the run was not interrupted midway"
    assert not list(out.glob(".*"))  # Ctrl-C removes its temporary files
    code, err = finish(_cli(*command, "--resume"))
    assert code == 0, err[-2000:]
    assert f"({len(before)} already done, resuming)" in err
    results = read_results(out)
    assert len(results) == frames
    first = results["000000"]
    for key, arrays in results.items():
        for name in ("depth", "coeffs", "status", "n_pairs"):
            np.testing.assert_array_equal(arrays[name], first[name], err_msg=f"{key}/{name}")
    assert int(first["status"]) == 0 and int(first["n_pairs"]) > 100

    code, err = run_cli(capfd, "correct", kitti_root, "--frame", "000000", "--out",
                        tmp_path / "single.npz")
    assert code == 0, err[-2000:]
    # Another program, batched and padded: float32 rounding differs, and a pair that sits
    # on one of the matcher's thresholds (the rounded pixel of the edge gate) may flip
    # (171 vs 172 pairs): alpha moves by ~0.001, gamma by ~0.0002 /m (a tenth of their
    # standard errors).
    with np.load(tmp_path / "single.npz") as single:
        diff = np.abs(first["coeffs"] - single["coeffs"][0])
        assert np.all(diff <= [2e-3, 1e-4, 5e-4]), diff
        near = single["depth"][0] <= 60  # where 1e-4 /m of inverse depth is < 1 % of depth
        np.testing.assert_allclose(first["depth"][near], single["depth"][0][near], rtol=2e-2)


def _stereo_bag(path, frames, disparity_offset):
    """A ROS 2 bag of simulated frames: rectified pair, camera infos, planar LaserScan."""
    from rosbags.typesys import Stores, get_typestore

    from _bags import ros2_writer

    from jaxfuse import sim

    store = get_typestore(Stores.LATEST)
    t = store.types
    rig = sim.Rig(stereo=sim.StereoCamera(width=320, height=180, focal=190.0), multibeam=None)
    shots = sim.simulate(frames, rig=rig, errors=sim.Errors(disparity_offset_px=disparity_offset))

    def header(ns, frame):
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
            frame_id=frame)

    def image(ns, rgb):
        h, w = rgb.shape[:2]
        return t["sensor_msgs/msg/Image"](header=header(ns, "cam"), height=h, width=w,
                                          encoding="rgb8", is_bigendian=0, step=3 * w,
                                          data=rgb.reshape(-1))

    def info(ns, K, tx):
        P = np.c_[K, [tx, 0.0, 0.0]]
        roi = t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
        return t["sensor_msgs/msg/CameraInfo"](
            header=header(ns, "cam"), height=rig.stereo.height, width=rig.stereo.width,
            distortion_model="plumb_bob", d=np.zeros(5), k=K.ravel(), r=np.eye(3).ravel(),
            p=P.ravel(), binning_x=0, binning_y=0, roi=roi)

    def scan(ns, s):
        step = float(np.median(np.diff(s.angles)))
        ranges = np.where(s.valid, s.ranges, np.inf).astype(np.float32)
        return t["sensor_msgs/msg/LaserScan"](
            header=header(ns, "laser"), angle_min=float(s.angles[0]),
            angle_max=float(s.angles[-1]), angle_increment=step, time_increment=0.0,
            scan_time=0.1, range_min=0.05, range_max=100.0, ranges=ranges,
            intensities=np.zeros(0, np.float32))

    with ros2_writer(path) as writer:
        conns = {}
        for i, f in enumerate(shots):
            ns = 10**18 + i * 10**8
            for topic, msg in (("/left", image(ns, f.left)), ("/right", image(ns, f.right)),
                               ("/left_info", info(ns, f.K, 0.0)),
                               ("/right_info", info(ns, f.K, -f.focal * f.baseline)),
                               ("/scan", scan(ns, f.planar))):
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=store)
                writer.write(conns[topic], ns, store.serialize_cdr(msg, msg.__msgtype__))
    return shots


def test_cli_correct_stereo_bag_matches_in_process(capfd, tmp_path):
    """`jaxfuse correct BAG --topics ... --lidar-to-camera T.yaml --out DIR` gives, per
    frame, what correct_depth gives on the same simulated pair and scan."""
    from jaxfuse.planar import Status, correct_depth
    from jaxfuse.stereo import compute_disparity, disparity_to_depth

    shots = _stereo_bag(tmp_path / "bag", 3, disparity_offset=1.0)
    rows = "\n".join(f"  - [{', '.join(f'{v:.17g}' for v in row)}]"
                     for row in shots[0].T_cam_planar)
    (tmp_path / "T.yaml").write_text(f"T_cam_lidar:\n{rows}\n")
    topics = "left=/left,right=/right,left_info=/left_info,right_info=/right_info,scan=/scan"
    code, err = run_cli(capfd, "correct", tmp_path / "bag", "--topics", topics,
                        "--lidar-to-camera", tmp_path / "T.yaml", "--out",
                        tmp_path / "out", "--batch-size", "2", "--chunk-size", "2")
    assert code == 0, err[-2000:]
    results = read_results(tmp_path / "out")
    assert sorted(results) == ["000000", "000001", "000002"]
    for i, shot in enumerate(shots):
        depth, _ = disparity_to_depth(compute_disparity(shot.left, shot.right),
                                      focal=shot.focal, baseline=shot.baseline)
        T = shot.T_cam_planar
        scan = (shot.planar.points @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        ref = correct_depth(depth, shot.camera, scan, shot.planar.valid)
        got = results[f"{i:06d}"]
        # the simulated rig is noisy (f·B = 23 px·m): the guard may hold alpha or gamma
        assert int(got["status"]) == int(ref.model.status)
        assert bool(Status.corrects(ref.model.status))
        # the bag's LaserScan carries float32 ranges and angles as min + i * increment
        np.testing.assert_allclose(got["coeffs"], ref.model.coeffs, rtol=2e-3)


def test_cli_sequence_bad_chunk_size_is_one_line(capfd, tmp_path):
    shots = _stereo_bag(tmp_path / "bag", 1, disparity_offset=0.0)
    (tmp_path / "T.yaml").write_text("T_cam_lidar:\n" + "".join(
        f"  - [{', '.join(f'{v:.17g}' for v in row)}]\n" for row in shots[0].T_cam_planar))
    topics = "left=/left,right=/right,left_info=/left_info,right_info=/right_info,scan=/scan"
    code, err = run_cli(capfd, "correct", tmp_path / "bag", "--topics", topics,
                        "--lidar-to-camera", tmp_path / "T.yaml", "--out",
                        tmp_path / "out", "--chunk-size", "0")
    assert code == 2 and "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last == "jaxfuse correct: error: --chunk-size must be >= 1, got 0"


def test_cli_upsample_sequence_formats_and_compression(capfd, kitti_root, data_root, tmp_path,
                                                       single_scan_upsampled):
    """A raw drive whose images cannot be decoded, without its calibration files (KITTI
    serves them as a download of their own; upsampling reads only the scans, and was
    refused for the missing calib_cam_to_cam.txt) to npz (stored, not deflated, by
    default), npz --compress (deflated), --format pcd (binary PCD, --compress:
    binary_compressed) and --format bin (KITTI velodyne): every frame holds the single-scan command's points and intensity, and the last line says
    where the main thread's time went."""
    import zipfile

    from jaxfuse.io import read_pcd

    drive = raw_drive(data_root, tmp_path / "raw", 2)
    for image in drive.glob("image_0*/data/*.png"):
        image.unlink()
        image.write_bytes(b"not a png")
    for calib in drive.parent.glob("calib_*.txt"):
        calib.unlink()
    ref = single_scan_upsampled
    runs = {"npz": [], "deflated": ["--compress"], "pcd": ["--format", "pcd"],
            "pcd_lzf": ["--format", "pcd", "--compress"], "bin": ["--format", "bin"]}
    for name, extra in runs.items():
        code, err = run_cli(capfd, "upsample", drive, "--out", tmp_path / name, *UPSAMPLE,
                            "--batch-size", "1", *extra)
        assert code == 0, err[-2000:]
        assert re.search(r"upsample: [\d.]+ s for 2 frames, [\d.]+ frames/s after the first "
                         r"batch \([\d.]+ s, compiling\); the main thread waiting for frames "
                         r"[\d.]+ s, jax stage [\d.]+ s, waiting for writers [\d.]+ s", err), \
            err[-2000:]
    for name in ("npz", "deflated"):
        for key, arrays in read_results(tmp_path / name).items():
            np.testing.assert_array_equal(arrays["points"], ref["points"], err_msg=key)
            np.testing.assert_array_equal(arrays["interpolated"], ref["interpolated"])
            np.testing.assert_array_equal(arrays["intensity"], ref["intensity"])
            np.testing.assert_array_equal(arrays["ring"], ref["ring"])
        with zipfile.ZipFile(tmp_path / name / "0000000001.npz") as archive:
            kinds = {info.compress_type for info in archive.infolist()}
        assert kinds == {zipfile.ZIP_STORED if name == "npz" else zipfile.ZIP_DEFLATED}
    for name, encoding in (("pcd", b"DATA binary\n"), ("pcd_lzf", b"DATA binary_compressed\n")):
        files = sorted((tmp_path / name).glob("*.pcd"))
        assert [f.name for f in files] == ["0000000000.pcd", "0000000001.pcd"]
        assert not list((tmp_path / name).glob("*.npz"))
        for path in files:
            assert encoding in path.read_bytes()[:400]
            cloud = read_pcd(path)
            np.testing.assert_array_equal(cloud.points, ref["points"], err_msg=path.name)
            np.testing.assert_array_equal(cloud.fields["interpolated"],
                                          ref["interpolated"].astype(np.uint8))
            np.testing.assert_array_equal(cloud.intensity, ref["intensity"])
            np.testing.assert_array_equal(cloud.ring, ref["ring"])
    from jaxfuse.io import read_velodyne_bin

    files = sorted((tmp_path / "bin").glob("*.bin"))
    assert [f.name for f in files] == ["0000000000.bin", "0000000001.bin"]
    for path in files:
        scan = read_velodyne_bin(path)
        np.testing.assert_array_equal(scan[:, :3], ref["points"], err_msg=path.name)
        np.testing.assert_array_equal(scan[:, 3], ref["intensity"])
    code, err = run_cli(capfd, "upsample", drive, "--out", tmp_path / "pcd", *UPSAMPLE,
                        "--resume")  # npz asked for a folder of PCDs: refused
    assert code == 2 and "differs in: output" in err, err[-2000:]
    # a folder written before the frames held intensity and rings: not resumed into
    import json

    manifest = tmp_path / "npz" / "manifest.json"
    old = json.loads(manifest.read_text())
    del old["config"]["arrays"]
    manifest.write_text(json.dumps(old))
    code, err = run_cli(capfd, "upsample", drive, "--out", tmp_path / "npz", *UPSAMPLE,
                        "--resume")
    assert code == 2 and "differs in: arrays" in err, err[-2000:]


def test_cli_colorize_sequence_matches_the_one_frame_command(capfd, data_root, tmp_path):
    """`jaxfuse colorize DRIVE --out DIR`: one coloured cloud per frame, byte for byte the
    one-frame command's (upsampled first here); a damaged frame is named and skipped, the
    run exits 1, and --resume retries only it. The command took one frame only."""
    from jaxfuse.io import read_pcd, read_ply

    drive = raw_drive(data_root, tmp_path / "raw", 3)
    scan = drive / "velodyne_points" / "data" / "0000000001.bin"
    scan.unlink()
    scan.write_bytes(b"")
    args = ["--factor", "2", "--cols", "1024"]
    code, err = run_cli(capfd, "colorize", drive, "--out", tmp_path / "out", *args)
    assert code == 1 and "frame 0000000001 skipped" in err, err[-2000:]
    assert sorted(p.name for p in (tmp_path / "out").glob("*.ply")) == ["0000000000.ply",
                                                                        "0000000002.ply"]
    code, err = run_cli(capfd, "colorize", drive, "--frame", "0000000002", "--out",
                        tmp_path / "one.ply", *args)
    assert code == 0, err[-2000:]
    one = (tmp_path / "one.ply").read_bytes()
    assert (tmp_path / "out" / "0000000002.ply").read_bytes() == one
    assert (tmp_path / "out" / "0000000000.ply").read_bytes() == one  # (the same frame)
    code, err = run_cli(capfd, "colorize", drive, "--out", tmp_path / "out", "--resume", *args)
    assert code == 1 and "(0 computed now)" in err, err[-2000:]  # the damaged one again
    code, err = run_cli(capfd, "colorize", drive, "--out", tmp_path / "pcd", "--format", "pcd",
                        *args)
    assert code == 1, err[-2000:]
    ply, pcd = read_ply(tmp_path / "one.ply"), read_pcd(tmp_path / "pcd" / "0000000002.pcd")
    for a, b in (("x", "x"), ("intensity", "intensity")):
        np.testing.assert_array_equal(ply[a], pcd.fields[b])
    np.testing.assert_array_equal(np.c_[ply["red"], ply["green"], ply["blue"]], pcd.colors)
    assert len(ply["x"]) > 10_000


@pytest.mark.parametrize("extra, said", [
    (["--overlay", "o.png"], "--overlay is for one frame"),
    (["--frame", "000000"], "--frame is for one frame")])
def test_cli_colorize_sequence_refuses_one_frame_options(capfd, kitti_root, tmp_path, extra,
                                                         said):
    code, err = run_cli(capfd, "colorize", kitti_root, "--out", tmp_path / "out", *extra)
    assert code == 2 and said in err and not (tmp_path / "out").exists(), err


def test_cli_colorize_of_an_opencalib_folder_into_a_folder(capfd, data_root, tmp_path):
    code, err = run_cli(capfd, "colorize", data_root / "opencalib" / "auto_calib", "--out",
                        tmp_path / "out")
    assert code == 2 and "holds one frame; give --out a .ply or .pcd" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command, args", [("colorize", ["--format", "pcd"]),
                                           ("upsample", [*UPSAMPLE, "--format", "pcd"])])
def test_sequences_warn_of_returns_beyond_any_lidar(capfd, kitti_root, tmp_path, command,
                                                    args):
    """Every 500th return of one frame's scan pushed 1e5 times as far: the kernels leave
    them out, as the one-frame commands do, but the sequences said nothing of it; now one
    line at the end counts them and names the first frame."""
    from jaxfuse.io import read_pcd

    seq = _kitti_sequence(kitti_root, tmp_path / "seq", 3)
    scan = np.fromfile(kitti_root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    scan[::500, :3] *= 1e5
    (seq / "velodyne" / "000001.bin").unlink()
    scan.tofile(seq / "velodyne" / "000001.bin")
    code, err = run_cli(capfd, command, seq, "--out", tmp_path / "out", *args)
    assert code == 0, err[-2000:]
    far = int((np.linalg.norm(scan[:, :3], axis=1) > 1000).sum())
    line, = [ln for ln in err.splitlines() if "beyond 1000 m" in ln]
    assert f"in 1 of the frames ({far} in all, first " in line and "000001" in line, line
    assert np.linalg.norm(read_pcd(tmp_path / "out" / "000001.pcd").points, axis=1).max() < 200


def test_cli_colorize_sequence_says_when_the_camera_sees_no_point(capfd, kitti_root,
                                                                  tmp_path):
    """A calibration that puts the camera 500 m ahead of the lidar (every point behind
    it): every cloud is empty, and the run says so and exits 1 instead of 0."""
    seq = _kitti_sequence(kitti_root, tmp_path / "seq", 2)
    lines = (kitti_root / "calib" / "000000.txt").read_text().splitlines()
    for i, line in enumerate(lines):
        if line.startswith("Tr_velo_to_cam:"):
            T = np.array(line.split()[1:], float).reshape(3, 4)
            T[2, 3] -= 500.0
            lines[i] = "Tr_velo_to_cam: " + " ".join(f"{v:.12e}" for v in T.ravel())
    for i in range(2):
        (seq / "calib" / f"{i:06d}.txt").unlink()
        (seq / "calib" / f"{i:06d}.txt").write_text("\n".join(lines) + "\n")
    code, err = run_cli(capfd, "colorize", seq, "--out", tmp_path / "out")
    assert code == 1 and ("in 2 frames (first 000000) the camera sees none of the points"
                          in err), err[-2000:]

"""Resumable runs: kill a real sequence command midway, resume, compare with an
uninterrupted run. Plus the RunFolder rules (refusals, damaged files, temporaries)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxfuse.batch import RunFolder

REPO = Path(__file__).resolve().parent.parent
WORKER = REPO / "tests" / "_resume_worker.py"
FRAMES = 24


def _start(out, *extra, delay=0.0):
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen([sys.executable, str(WORKER), str(out), "--frames", str(FRAMES),
                             "--delay", str(delay), "--batch-size", "4", "--devices", "2",
                             *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc, timeout=240):
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def _done(out) -> dict:
    try:
        return json.loads((out / "manifest.json").read_text())["done"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return {}


def _wait_for(out, proc, count, timeout=120):
    start = time.monotonic()
    while len(_done(out)) < count:
        assert proc.poll() is None, "worker ended before it could be interrupted"
        assert time.monotonic() - start < timeout, "worker made no progress"
        time.sleep(0.02)


def _results(out) -> dict:
    results = {}
    for path in sorted(out.glob("*.npz")):
        with np.load(path) as data:  # every visible file must be a complete archive
            results[path.stem] = {k: data[k] for k in data.files}
    return results


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference") / "run"
    code, err = _finish(_start(out))
    assert code == 0, err[-2000:]
    results = _results(out)
    assert sorted(results) == [f"{i:06d}" for i in range(FRAMES)]
    return results


def _assert_same(results, reference):
    assert sorted(results) == sorted(reference)
    for key, arrays in reference.items():
        for name, value in arrays.items():
            np.testing.assert_array_equal(results[key][name], value, err_msg=f"{key}/{name}")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_interrupted_run_resumes_without_loss(tmp_path, reference, sig):
    out = tmp_path / "run"
    proc = _start(out, delay=0.08)
    _wait_for(out, proc, 8)
    proc.send_signal(sig)
    code, err = _finish(proc)
    assert code == (-signal.SIGKILL if sig == signal.SIGKILL else 130), err[-2000:]
    before = _done(out)
    assert 8 <= len(before) < FRAMES, "the run was not interrupted midway"
    _results(out)  # no half-written visible file
    if sig == signal.SIGINT:  # Ctrl-C cleans its temporaries itself
        assert not [p.name for p in out.glob(".*")]
    stamps = {k: (out / v["file"]).stat().st_mtime_ns for k, v in before.items()}

    code, err = _finish(_start(out, "--resume"))
    assert code == 0, err[-2000:]
    assert f"({len(before)} already done, resuming)" in err
    assert "frames/s" in err and "ETA" in err
    after = _done(out)
    assert len(after) == FRAMES
    for key, stamp in stamps.items():  # finished frames were kept, not recomputed
        assert (out / after[key]["file"]).stat().st_mtime_ns == stamp
    assert not [p.name for p in out.glob(".*")]
    _assert_same(_results(out), reference)


def test_without_resume_an_existing_run_is_refused(tmp_path, reference):
    out = tmp_path / "run"
    RunFolder(out, config={"frames": FRAMES, "batch_size": 4})
    code, err = _finish(_start(out))
    assert code != 0 and "pass --resume" in err


# --- RunFolder rules, in process ---------------------------------------------------------

def test_resume_with_other_settings_is_refused(tmp_path):
    RunFolder(tmp_path / "r", config={"method": "robust", "batch": 4})
    with pytest.raises(ValueError, match=r"other settings \(differs in: method\)"):
        RunFolder(tmp_path / "r", config={"method": "paper", "batch": 4}, resume=True)


def test_non_empty_folder_without_manifest_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty and holds no manifest.json"):
        RunFolder(tmp_path, config={})


def test_damaged_or_unrecorded_results_are_recomputed(tmp_path):
    run = RunFolder(tmp_path, config={"a": 1})
    run.save({"000000": {"x": np.arange(5)}, "000001": {"x": np.arange(6)}})
    (tmp_path / "000001.npz").write_bytes(b"trunc")  # damaged after the fact
    (tmp_path / "000002.npz").write_bytes(b"never recorded")
    (tmp_path / ".000003.npz.abc123.npz").write_bytes(b"temporary of a killed run")
    again = RunFolder(tmp_path, config={"a": 1}, resume=True)
    assert again.pending(["000000", "000001", "000002", "000003"]) == \
        ["000001", "000002", "000003"]
    np.testing.assert_array_equal(again.load("000000")["x"], np.arange(5))
    assert not list(tmp_path.glob(".*"))
    with pytest.raises(FileNotFoundError, match="000001"):
        again.load("000001")


@pytest.mark.parametrize("key", ["", "a/b", ".hidden", "manifest"])
def test_bad_frame_keys(tmp_path, key):
    with pytest.raises(ValueError, match="cannot be a file name"):
        RunFolder(tmp_path, config={}).path(key)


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
    code, err = _finish(_cli("upsample", kitti_root / "velodyne" / "000000.bin", "--out",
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
    _wait_for(out, proc, 2)
    proc.send_signal(signal.SIGKILL)
    _finish(proc)
    before = _done(out)
    assert 2 <= len(before) < frames, "the run was not interrupted midway"
    stamps = {k: (out / v["file"]).stat().st_mtime_ns for k, v in before.items()}
    code, err = _finish(_cli(*sequence))
    assert code == 2 and "pass --resume" in err  # refuses to start over silently
    code, err = _finish(_cli(*sequence, "--resume"))
    assert code == 0, err[-2000:]
    assert f"({len(before)} already done, resuming)" in err and "ETA" in err
    for key, stamp in stamps.items():
        assert (out / before[key]["file"]).stat().st_mtime_ns == stamp
    results = _results(out)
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
    code, err = _finish(_cli("upsample", drive, "--out", tmp_path / "raw_out", *UPSAMPLE))
    assert code == 0, err[-2000:]
    raw = _results(tmp_path / "raw_out")
    assert sorted(raw) == ["0000000000", "0000000001"]
    for key, arrays in raw.items():
        np.testing.assert_array_equal(arrays["points"], single_scan_upsampled["points"],
                                      err_msg=key)

    bag = data_root / "velodyne_vlp16" / "1673400471837873222"
    options = ["--factor", "4", "--cols", "1800"]
    code, err = _finish(_cli("upsample", bag, "--out", tmp_path / "bag_out", *options))
    assert code == 0, err[-2000:]
    assert "full rotations" in err  # the decoder's report is passed on
    results = _results(tmp_path / "bag_out")
    scans = read_vlp16_bag(bag).scans
    assert len(results) == len(scans) >= 2
    last = f"{len(scans) - 1:06d}"
    write_pcd(tmp_path / "last.pcd", scans[-1].points, fields={"ring": scans[-1].ring})
    code, err = _finish(_cli("upsample", tmp_path / "last.pcd", "--out",
                             tmp_path / "last.npz", *options))
    assert code == 0, err[-2000:]
    with np.load(tmp_path / "last.npz") as ref:
        np.testing.assert_array_equal(results[last]["points"], ref["points"])
        np.testing.assert_array_equal(results[last]["interpolated"], ref["interpolated"])
        assert ref["interpolated"].sum() > len(scans[-1].points)  # x4: mostly new points

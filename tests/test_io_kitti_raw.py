"""KITTI raw-drive layout: real calibration files, synthetic drive layout, bad input."""

import os

import cv2
import numpy as np
import pytest

from jaxfuse import geometry
from jaxfuse.io import KittiRawDrive, read_kitti_calib, read_kitti_raw_calib, read_kitti_timestamps


@pytest.fixture(scope="module")
def raw_calib_dir(shared_path):
    return shared_path("kitti/raw_calib_2011_09_26", "KITTI raw calibration")


def test_real_raw_calib_matches_object_benchmark(raw_calib_dir, kitti_root):
    raw = read_kitti_raw_calib(raw_calib_dir / "calib_cam_to_cam.txt",
                               raw_calib_dir / "calib_velo_to_cam.txt")
    # The shared object-benchmark frame was recorded on 2011-09-26 with this calibration.
    obj = read_kitti_calib(kitti_root / "calib" / "000000.txt")
    for key in ("P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam"):
        np.testing.assert_allclose(getattr(raw, key), getattr(obj, key), atol=1e-9, err_msg=key)
    assert raw.baseline == pytest.approx(0.5327, abs=1e-4)
    np.testing.assert_array_equal(raw.extra["S_rect_02"], [1242, 375])
    assert raw.extra["D_02"].shape == (5,) and raw.extra["velo_delta_f"].shape == (2,)
    T = raw.T_cam_velo(2)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)


def _timestamps(path, n, start="2011-09-26 13:02:25.000000000", step_ms=100):
    t0 = np.datetime64(start.replace(" ", "T"), "ns")
    lines = [str(t0 + np.timedelta64(step_ms * i, "ms")).replace("T", " ") for i in range(n)]
    path.write_text("\n".join(lines) + "\n")


def _drive(tmp_path, raw_calib_dir, n=3, skip_velodyne=(), image=None, scan=None):
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        os.symlink(raw_calib_dir / name, date.mkdir(parents=True, exist_ok=True) or date / name)
    rng = np.random.default_rng(0)
    for stream in ("image_02", "image_03", "velodyne_points"):
        (drive / stream / "data").mkdir(parents=True)
        _timestamps(drive / stream / "timestamps.txt", n)
    for i in range(n):
        fid = f"{i:010d}"
        for stream in ("image_02", "image_03"):
            target = drive / stream / "data" / f"{fid}.png"
            if image is not None:
                os.symlink(image[stream], target)
            else:
                # the calibration's image size (1242 x 375): its principal point lies inside
                cv2.imwrite(str(target), np.full((375, 1242, 3), rng.integers(0, 255), np.uint8))
        if i in skip_velodyne:
            continue
        target = drive / "velodyne_points" / "data" / f"{fid}.bin"
        if scan is not None:
            os.symlink(scan, target)
        else:
            az = np.linspace(0, 2 * np.pi, 50, endpoint=False)  # KITTI's order
            pts = np.concatenate([np.c_[np.cos(az), np.sin(az), np.full(50, -0.1 * r), np.ones(50)]
                                  for r in range(2)]).astype(np.float32)
            (pts * (i + 1)).tofile(target)
    return drive


def test_synthetic_drive_layout(tmp_path, raw_calib_dir):
    root = _drive(tmp_path, raw_calib_dir, n=4, skip_velodyne=(2,))
    (root / "velodyne_points" / "data" / "._0000000002.bin").write_bytes(b"\0" * 32)  # macOS
    (root / "image_02" / "data" / "frame_a.png").write_bytes(b"")  # int() failed on it
    drive = KittiRawDrive(root)
    assert len(drive) == 3 and drive.frame_ids == ["0000000000", "0000000001", "0000000003"]
    assert len(drive.report) == 1 and "velodyne_points: 1 of 4 frames missing" in drive.report[0]
    frame = drive[2]
    assert frame.frame_id == "0000000003" and frame.index == 2
    assert frame.left.shape == (375, 1242, 3) and frame.right.shape == (375, 1242, 3)
    assert frame.velodyne.shape == (100, 4) and frame.velodyne[0, 0] == pytest.approx(4.0)
    np.testing.assert_array_equal(frame.rings, np.repeat([0, 1], 50))
    assert frame.stamp_ns - drive[0].stamp_ns == 300_000_000
    assert drive[-1].frame_id == "0000000003"
    with pytest.raises(IndexError, match="out of range"):
        drive[3]


def test_timestamps(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.074898103\n")
    stamps = read_kitti_timestamps(path)
    assert stamps.dtype == np.int64 and stamps[1] - stamps[0] == 110_508_658
    assert stamps[0] == 1317042145964389445
    path.write_text("yesterday\n")
    with pytest.raises(ValueError, match="timestamps.txt: bad timestamp"):
        read_kitti_timestamps(path)


def test_real_frame_in_raw_layout_projects(tmp_path, raw_calib_dir, kitti_root):
    """The object-benchmark frame, linked into a raw drive, projects like it does there."""
    image = {"image_02": kitti_root / "image_2" / "000000.png",
             "image_03": kitti_root / "image_3" / "000000.png"}
    drive = KittiRawDrive(_drive(tmp_path, raw_calib_dir, n=1, image=image,
                                 scan=kitti_root / "velodyne" / "000000.bin"), need_right=True)
    frame = drive[0]
    assert frame.velodyne.shape == (103_344, 4) and frame.rings.max() == 63
    cam = geometry.PinholeCamera.from_matrix(frame.calib.K, width=1242, height=375)
    pts = geometry.transform_points(frame.calib.T_cam_velo(2), frame.velodyne[:, :3])
    n_in = int(np.asarray(geometry.project(pts, cam).valid).sum())
    assert 17_500 <= n_in <= 18_100, n_in


def test_bad_drives(tmp_path, raw_calib_dir):
    with pytest.raises(FileNotFoundError, match="drive not found"):
        KittiRawDrive(tmp_path / "nope")
    drive = _drive(tmp_path, raw_calib_dir, n=2)
    with pytest.raises(FileNotFoundError, match="calib_cam_to_cam.txt"):
        KittiRawDrive(drive, calib_dir=tmp_path)
    right = drive / "image_03" / "data"
    right.mkdir(parents=True, exist_ok=True)
    for p in right.iterdir():
        p.unlink()  # the right images missing, which the message blamed on the others
    with pytest.raises(ValueError, match="no frame has a file in each of image_02/data, "
                                         "velodyne_points/data, image_03/data"):
        KittiRawDrive(drive, need_right=True)
    (drive / "velodyne_points" / "timestamps.txt").write_text("2011-09-26 13:02:25.0\n")
    with pytest.raises(ValueError, match="1 timestamps, but frame 0000000001 exists"):
        KittiRawDrive(drive)
    for p in (drive / "velodyne_points" / "data").iterdir():
        p.rename(p.with_suffix(".txt"))
    with pytest.raises(ValueError, match="unsynced 'extract' data"):
        KittiRawDrive(drive)
    (drive / "image_02" / "data").rename(drive / "image_02" / "gone")
    with pytest.raises(FileNotFoundError, match="missing image_02/data"):
        KittiRawDrive(drive)


def test_raw_calib_missing_key(tmp_path, raw_calib_dir):
    cam = tmp_path / "calib_cam_to_cam.txt"
    cam.write_text("\n".join(line for line in (raw_calib_dir / "calib_cam_to_cam.txt")
                             .read_text().splitlines() if not line.startswith("P_rect_02")))
    with pytest.raises(ValueError) as e:
        read_kitti_raw_calib(cam, raw_calib_dir / "calib_velo_to_cam.txt")
    assert "calib_cam_to_cam.txt" in str(e.value) and "P_rect_02" in str(e.value)
    assert "\n" not in str(e.value)
    velo = tmp_path / "calib_velo_to_cam.txt"
    velo.write_text("R: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(ValueError, match="calib_velo_to_cam.txt: missing required key 'T'"):
        read_kitti_raw_calib(raw_calib_dir / "calib_cam_to_cam.txt", velo)
    velo.write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\nT: 1 0 0\n")
    with pytest.raises(ValueError, match="calib_velo_to_cam.txt:3: T is given twice"):
        read_kitti_raw_calib(raw_calib_dir / "calib_cam_to_cam.txt", velo)


def test_write_raw_calib_round_trips_and_copies_the_rest(tmp_path, raw_calib_dir):
    from jaxfuse.io import write_kitti_raw_calib

    cam, velo = raw_calib_dir / "calib_cam_to_cam.txt", raw_calib_dir / "calib_velo_to_cam.txt"
    T = read_kitti_raw_calib(cam, velo).T_cam_velo(2)
    moved = T.copy()
    moved[:3, 3] += [0.03, -0.02, 0.05]
    c, s = np.cos(0.01), np.sin(0.01)
    moved[:3, :3] = moved[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    out = tmp_path / "calib_velo_to_cam.txt"
    write_kitti_raw_calib(out, moved, cam, velo)
    np.testing.assert_allclose(read_kitti_raw_calib(cam, out).T_cam_velo(2), moved, atol=1e-9)
    src, new = velo.read_text().splitlines(), out.read_text().splitlines()
    assert len(src) == len(new)
    assert [a == b for a, b in zip(src, new)] == [not a.startswith(("R:", "T:")) for a in src]
    with pytest.raises(ValueError, match="would overwrite"):
        write_kitti_raw_calib(velo, moved, cam, velo)
    with pytest.raises(ValueError, match="finite"):
        write_kitti_raw_calib(out, np.full((4, 4), np.nan), cam, velo)


def test_kitti_frame_of_a_raw_drive(tmp_path, data_root, kitti_root):
    """`io.kitti_frame` reads a raw drive's frame by its id (any zero padding) as it reads
    an object folder's; a missing id is named with the drive's range."""
    from jaxfuse.io import kitti_frame
    from reference.kitti_drive import raw_drive

    drive = raw_drive(data_root, tmp_path, 2)
    raw, obj = kitti_frame(drive, 1), kitti_frame(kitti_root, "0")
    assert raw.frame_id == "0000000001" and kitti_frame(drive, "0000000001").frame_id == raw.frame_id
    np.testing.assert_array_equal(raw.velodyne, obj.velodyne)
    np.testing.assert_allclose(raw.calib.T_cam_velo(2), obj.calib.T_cam_velo(2), atol=1e-12)
    with pytest.raises(ValueError, match="no frame 0000000005 .* 0000000000 to 0000000001"):
        kitti_frame(drive, 5)

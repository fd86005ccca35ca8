"""KITTI object-layout reader: the shared frame, and bad input."""

import shutil

import numpy as np
import pytest

from _runs import kitti_frame
from jaxfuse import geometry
from jaxfuse.io import (load_kitti_frame, read_image, read_kitti_calib, read_velodyne_bin,
                        recover_rings, sweep_time)


@pytest.fixture(scope="module")
def frame(kitti_root):
    return load_kitti_frame(kitti_root, 0)


def test_shared_frame_shapes(frame):
    assert frame.frame_id == "000000"
    assert frame.velodyne.shape == (103_344, 4) and frame.velodyne.dtype == np.float32
    assert frame.left.shape == (375, 1242, 3) and frame.left.dtype == np.uint8
    assert frame.right is not None and frame.right.shape == frame.left.shape
    assert frame.calib.baseline == pytest.approx(0.533, abs=0.005)


def test_rings_fall_monotonically(frame):
    rings, xyz = frame.rings, frame.velodyne[:, :3]
    assert rings.min() == 0 and rings.max() == 63 and np.all(np.diff(rings) >= 0)
    elev = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    median = np.array([np.median(elev[rings == r]) for r in range(64)])
    assert np.all(np.diff(median) < 0)
    # HDL-64E spans about +2 to -24.8 degrees.
    assert np.degrees(median[0]) == pytest.approx(2.0, abs=1.5)
    assert np.degrees(median[-1]) == pytest.approx(-24.0, abs=1.5)


def test_projection_into_left_image(frame):
    calib = frame.calib
    points_cam = np.asarray(geometry.transform_points(calib.T_cam_velo(2), frame.velodyne[:, :3]))
    h, w = frame.left.shape[:2]
    camera = geometry.PinholeCamera.from_matrix(calib.K, width=w, height=h)
    proj = geometry.project(points_cam, camera)
    n_in = int(np.asarray(proj.valid).sum())
    assert 17_500 <= n_in <= 18_100, n_in
    # Same pixels as KITTI's own chain P2 @ R0_rect @ Tr_velo_to_cam.
    R0 = np.eye(4); R0[:3, :3] = calib.R0_rect
    Tr = np.eye(4); Tr[:3] = calib.Tr_velo_to_cam
    X = np.c_[frame.velodyne[:, :3], np.ones(len(frame.velodyne))].astype(np.float64)
    uvw = (calib.P2 @ R0 @ Tr @ X.T).T
    valid = np.asarray(proj.valid)
    np.testing.assert_allclose(np.asarray(proj.uv)[valid], uvw[valid, :2] / uvw[valid, 2:],
                               atol=0.05)


def test_rings_are_single_lasers_across_the_camera_view(frame):
    """Each ring is one laser: its elevation does not step where it passes straight
    ahead (splitting at the wrap at the back put two lasers' halves into each ring, a
    0.4-0.6 deg step at azimuth 0), and the scan holds exactly 64 of them."""
    rings, xyz = frame.rings, frame.velodyne[:, :3]
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    steps = []
    for r in range(64):
        right = (rings == r) & (az > -5) & (az < 0)
        left = (rings == r) & (az >= 0) & (az < 5)
        if right.sum() >= 5 and left.sum() >= 5:
            steps.append(np.median(elev[left]) - np.median(elev[right]))
    assert len(steps) >= 40
    assert np.max(np.abs(steps)) < 0.1, np.round(steps, 2)
    # exactly 64 lasers: with room for more rings none appears, so none was merged
    assert recover_rings(frame.velodyne, n_rings=1000).max() == 63


def test_recover_rings_synthetic():
    # KITTI's order: each laser from straight ahead round to straight ahead (0 .. 2 pi)
    az = np.linspace(0.01, 2 * np.pi - 0.01, 100)
    ring_pts = [np.c_[np.cos(az), np.sin(az), np.full_like(az, -0.01 * k)] for k in range(3)]
    rings = recover_rings(np.concatenate(ring_pts), n_rings=3)
    np.testing.assert_array_equal(rings, np.repeat([0, 1, 2], 100))
    # a laser with no returns over the front (sky) still starts a new ring
    gap = np.concatenate([ring_pts[0], ring_pts[1][20:80], ring_pts[2]])
    np.testing.assert_array_equal(recover_rings(gap, n_rings=3), np.repeat([0, 1, 2], [100, 60, 100]))
    # and so does one with returns on one side only (azimuth < 0, or >= 0)
    for half in (ring_pts[1][50:], ring_pts[1][:50]):
        one_side = np.concatenate([ring_pts[0], half, ring_pts[2]])
        np.testing.assert_array_equal(recover_rings(one_side, n_rings=3),
                                      np.repeat([0, 1, 2], [100, 50, 100]))
    with pytest.raises(ValueError, match="shape"):
        recover_rings(np.zeros((0, 4)))


def test_recover_rings_of_a_cropped_scan_synthetic():
    # cropped to the camera's view: each laser runs 0 .. +40 deg, then -40 .. 0 deg
    az = np.radians(np.r_[np.linspace(0.1, 40, 50), np.linspace(-40, -0.1, 50)])
    lasers = [np.c_[np.cos(az), np.sin(az), np.full_like(az, -0.02 * k)] for k in range(4)]
    np.testing.assert_array_equal(recover_rings(np.concatenate(lasers), n_rings=4),
                                  np.repeat([0, 1, 2, 3], 100))
    # fewer lasers than the scanner has (the lowest see below the image): ids stop short
    np.testing.assert_array_equal(recover_rings(np.concatenate(lasers[:3]), n_rings=4),
                                  np.repeat([0, 1, 2], 100))
    # a crop across the back (a rear camera): +150 .. 180, -180 .. -150 deg
    back = np.radians(np.r_[np.linspace(150, 179.9, 50), np.linspace(-179.9, -150, 50)])
    rear = [np.c_[np.cos(back), np.sin(back), np.full_like(back, -0.02 * k)] for k in range(3)]
    np.testing.assert_array_equal(recover_rings(np.concatenate(rear), n_rings=3),
                                  np.repeat([0, 1, 2], 100))


def test_sweep_time_is_the_turn_done_since_straight_ahead():
    # two lasers, each from straight ahead round to straight ahead, at 10 Hz
    az = np.linspace(0.01, 2 * np.pi - 0.01, 100)
    scan = np.concatenate([np.c_[np.cos(az), np.sin(az), np.full_like(az, -0.01 * k)]
                           for k in range(2)])
    time = sweep_time(scan)
    np.testing.assert_allclose(time, np.tile(az, 2) / (2 * np.pi) * 0.1, atol=1e-9)
    assert np.all(np.diff(time[:100]) > 0) and time.min() >= 0 and time.max() < 0.1
    # cropped to the camera's view: +40 deg fired a ninth of the turn after the start,
    # -40 deg a ninth before its end; a 20 Hz lidar halves both
    crop = np.radians([40.0, -40.0])
    ahead = np.c_[np.cos(crop), np.sin(crop), np.zeros(2)]
    np.testing.assert_allclose(sweep_time(ahead), [0.1 / 9, 0.8 / 9], rtol=1e-6)
    np.testing.assert_allclose(sweep_time(ahead, period=0.05), [0.05 / 9, 0.4 / 9], rtol=1e-6)
    # with rings, the seam goes where the scan opens: a 10 m cylinder swept from behind
    # (the exposure halfway, facing forward) by a lidar driving forward at 2 m/s
    az = np.linspace(0.0, 2 * np.pi, 1800, endpoint=False)
    wall = np.concatenate([np.c_[10 * np.cos(az), 10 * np.sin(az), np.full_like(az, -0.1 * k)]
                           for k in range(32)])  # one return a laser on each side of the seam
    rings = np.repeat(np.arange(32), len(az))
    behind = np.mod(sweep_time(wall) + 0.05, 0.1)
    moved = wall - (2.0 * (behind - 0.05))[:, None] * [1.0, 0.0, 0.0]
    np.testing.assert_allclose(sweep_time(moved, rings=rings),
                               np.mod(sweep_time(moved) + 0.05, 0.1))


def test_recover_rings_refuses_what_is_not_in_laser_order(frame):
    with pytest.raises(ValueError, match="more than the 64 lasers") as e:
        recover_rings(frame.velodyne[np.random.default_rng(0).permutation(len(frame.velodyne))])
    _one_line(e)
    # more sweeps than the scanner's lasers: refused, never merged into the last ring
    with pytest.raises(ValueError, match="65 laser sweeps"):
        recover_rings(np.concatenate([frame.velodyne, frame.velodyne[frame.rings == 63]]))
    # rings in the wrong order (bottom laser first)
    upside_down = np.concatenate([frame.velodyne[frame.rings == r] for r in range(63, -1, -1)])
    with pytest.raises(ValueError, match="lies above"):
        recover_rings(upside_down)
    # thinned to every 200th point, in order: lasers with returns on one side merge; the
    # message names thinning, not only a wrong order
    with pytest.raises(ValueError, match="lies above.*a thinned scan") as e:
        recover_rings(frame.velodyne[::200])
    _one_line(e)


def test_cropped_frame_rings_equal_the_full_scan(frame):
    """The full frame cut to the points in the left image (how 3D-detection toolchains
    store KITTI scans) keeps every point's laser id: each laser's sweep is cut at both
    edges of the view, and a rule that starts a ring at every backward azimuth step
    would find two rings per laser."""
    calib, xyz = frame.calib, frame.velodyne[:, :3]
    h, w = frame.left.shape[:2]
    camera = geometry.PinholeCamera.from_matrix(calib.K, width=w, height=h)
    proj = geometry.project(geometry.transform_points(calib.T_cam_velo(2), xyz), camera)
    keep = np.asarray(proj.valid)
    cropped = recover_rings(frame.velodyne[keep])
    # the lowest lasers see the ground below the image: the crop keeps the top ones
    assert cropped.max() == frame.rings[keep].max()
    np.testing.assert_array_equal(cropped, frame.rings[keep])


def test_rings_of_the_shared_cropped_frame(shared_path):
    root = shared_path("kitti/object_fov/testing", "FOV-cropped KITTI frame")
    scan = read_velodyne_bin(root / "velodyne" / "000002.bin")
    rings = recover_rings(scan)
    xyz = scan[:, :3]
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    # the 46 top lasers, each whole: no ring appears twice (at both crop edges)
    assert rings.max() == 45 and np.all(np.diff(rings) >= 0)
    median = np.array([np.median(elev[rings == r]) for r in range(46)])
    assert np.all(np.diff(median) < -0.1)
    for r in range(46):  # every ring spans the view, both sides of straight ahead
        assert az[rings == r].min() < -10 and az[rings == r].max() > 10, r


def _one_line(excinfo):
    message = str(excinfo.value)
    assert "\n" not in message
    return message


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError) as e:
        load_kitti_frame(tmp_path / "nope", 0)
    assert "nope" in _one_line(e)
    (tmp_path / "calib").mkdir()
    with pytest.raises(FileNotFoundError) as e:
        load_kitti_frame(tmp_path, 0)
    assert "000000.txt" in _one_line(e)


def test_bin_size_not_multiple_of_16(tmp_path):
    path = tmp_path / "scan.bin"
    np.zeros(10, np.float32).tofile(path)  # 40 bytes
    with pytest.raises(ValueError) as e:
        read_velodyne_bin(path)
    assert "scan.bin" in _one_line(e) and "multiple of 16" in str(e.value)
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        read_velodyne_bin(path)


def test_calib_missing_key(tmp_path, kitti_root):
    lines = (kitti_root / "calib" / "000000.txt").read_text().splitlines()
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(l for l in lines if not l.startswith("R0_rect")) + "\n")
    with pytest.raises(ValueError) as e:
        read_kitti_calib(path)
    assert "calib.txt" in _one_line(e) and "R0_rect" in str(e.value)
    path.write_text("P0: 1 2 three\n")
    with pytest.raises(ValueError, match="non-numeric"):
        read_kitti_calib(path)
    # a second Tr_velo_to_cam (appended by hand) silently replaced the first
    path.write_text("\n".join(lines) + "\nTr_velo_to_cam: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError) as e:
        read_kitti_calib(path)
    assert "Tr_velo_to_cam is given twice (first on line 6)" in _one_line(e)
    path.write_bytes((kitti_root / "image_2" / "000000.png").read_bytes())
    with pytest.raises(ValueError) as e:  # a UnicodeDecodeError without the path before
        read_kitti_calib(path)
    assert "calib.txt: not a text file" in _one_line(e)


def test_undecodable_image(tmp_path, kitti_root):
    root = tmp_path / "kitti"
    shutil.copytree(kitti_root / "calib", root / "calib")
    (root / "image_2").mkdir()
    (root / "image_2" / "000000.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ValueError) as e:
        load_kitti_frame(root, 0)
    assert "000000.png" in _one_line(e) and "before its IEND chunk" in str(e.value)
    (root / "image_2" / "000000.png").write_bytes(b"GIF89a garbage")  # left to OpenCV
    with pytest.raises(ValueError, match="cannot decode"):
        read_image(root / "image_2" / "000000.png")


def test_images_cut_short_are_refused_in_one_line(tmp_path, kitti_root):
    """A truncated PNG or JPEG is an error naming the file: OpenCV returns a truncated
    JPEG with its missing rows grey (a warning on stderr only), so stereo or colour would
    silently use them. Complete files, with bytes after their end too, read as before."""
    import cv2

    png = (kitti_root / "image_2" / "000000.png").read_bytes()
    rgb = read_image(kitti_root / "image_2" / "000000.png")
    ok, jpg = cv2.imencode(".jpg", rgb[:, :, ::-1])
    jpg = jpg.tobytes()
    cases = {"cut.png": (png[: len(png) // 2], "before its IEND chunk"),
             "cut_end.png": (png[:-2], "before its IEND chunk"),  # into its CRC
             "cut.jpg": (jpg[: len(jpg) // 2], "no end marker"),
             "empty.png": (b"", "0 bytes"),  # OpenCV 5 asserts on an empty buffer
             # bytes zeroed inside the image data: libpng's own line on stderr, before
             "damaged.png": (png[:5000] + bytes(300) + png[5300:], "IDAT chunk at byte")}
    for name, (data, why) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError) as e:
            read_image(tmp_path / name)
        assert name in _one_line(e) and "cut short or corrupt" in str(e.value) and why in str(e.value)
    (tmp_path / "tail.png").write_bytes(png + b"\0" * 16)
    (tmp_path / "whole.jpg").write_bytes(jpg + b"\0" * 16)
    np.testing.assert_array_equal(read_image(tmp_path / "tail.png"), rgb)
    decoded = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(read_image(tmp_path / "whole.jpg"), decoded)


def test_cli_image_cut_short_is_one_line_on_stderr(tmp_path, kitti_root, capfd):
    """Read by libpng, a truncated PNG also printed libpng's own line on stderr."""
    from jaxfuse.cli import main

    root = kitti_frame(kitti_root, tmp_path / "kitti", ("calib", "image_3", "velodyne"))
    (root / "image_2").mkdir()
    png = (kitti_root / "image_2" / "000000.png").read_bytes()
    (root / "image_2" / "000000.png").write_bytes(png[:30000])
    out = tmp_path / "c.npz"
    assert main(["correct", str(root), "--frame", "000000", "--out", str(out)]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "000000.png: image cut short or corrupt" in err[0], err
    assert not out.exists()


def _calib_with(kitti_root, tmp_path, drop=(), change=None):
    """The shared frame's calib file without the keys ``drop`` and with ``change``
    (``{key: values}``) written in."""
    lines = []
    for line in (kitti_root / "calib" / "000000.txt").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key in drop:
            continue
        if change and key in change:
            line = f"{key}: " + " ".join(str(v) for v in change[key])
        lines.append(line)
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_calib_needs_only_the_keys_a_command_uses(tmp_path, kitti_root):
    # as converted from a raw drive's calibration: no P0, P1 or Tr_imu_to_velo
    path = _calib_with(kitti_root, tmp_path, drop=("P0", "P1", "Tr_imu_to_velo"))
    calib = read_kitti_calib(path)
    full = read_kitti_calib(kitti_root / "calib" / "000000.txt")
    np.testing.assert_array_equal(calib.T_cam_velo(2), full.T_cam_velo(2))
    assert calib.P0 is None and calib.baseline == full.baseline
    with pytest.raises(ValueError) as e:
        calib.T_cam_velo(0)
    assert "no P0" in _one_line(e)
    # without P3 the left camera still works; the right one is named as missing
    no_right = read_kitti_calib(_calib_with(kitti_root, tmp_path, drop=("P3",)))
    np.testing.assert_array_equal(no_right.K, full.K)
    with pytest.raises(ValueError, match="no P3"):
        no_right.baseline


def test_a_frame_whose_calib_has_no_p3_loads_without_its_right_image(tmp_path, kitti_root,
                                                                     capsys):
    """A folder with image_3/ and a calib file without P3: the left camera's commands
    (colorize, calibrate on edges) refused the frame ("no P3"), though they never use the
    right image; a command that needs it still names the key."""
    from _runs import run_cli

    root = kitti_frame(kitti_root, tmp_path / "kitti", ("image_2", "image_3", "velodyne"))
    (root / "calib").mkdir()
    _calib_with(kitti_root, tmp_path, drop=("P3",)).rename(root / "calib" / "000000.txt")
    frame = load_kitti_frame(root, 0)
    assert frame.right is None and frame.left.shape == (375, 1242, 3)
    with pytest.raises(ValueError, match="no P3"):
        load_kitti_frame(root, 0, need_right=True)
    code, err = run_cli(capsys, "colorize", root, "--out", tmp_path / "c.ply")
    assert code == 0 and (tmp_path / "c.ply").is_file(), err
    code, err = run_cli(capsys, "correct", root, "--frame", "0", "--out", tmp_path / "d.npz")
    assert code == 2 and "no P3 (camera 3's projection)" in err, err


def test_a_baseline_that_is_not_positive_is_refused_naming_the_file(tmp_path, kitti_root,
                                                                   capfd):
    """P3 copied from P2 (or the two swapped) gives no depth: before, ``correct`` said
    "focal and baseline must be positive" without naming the file, and ``calibrate``
    dropped the stereo term without a word and refined from edges alone."""
    from jaxfuse.cli import main

    full = read_kitti_calib(kitti_root / "calib" / "000000.txt")
    p2, p3 = full.P2.ravel().tolist(), full.P3.ravel().tolist()
    for change, sign in (({"P3": p2}, "0 m"), ({"P2": p3, "P3": p2}, "-0.5")):
        calib = read_kitti_calib(_calib_with(kitti_root, tmp_path, change=change))
        with pytest.raises(ValueError) as e:
            calib.baseline
        assert "calib.txt: P2 and P3 give a stereo baseline of " + sign in _one_line(e)
    root = kitti_frame(kitti_root, tmp_path / "kitti", ("image_2", "image_3", "velodyne"))
    (root / "calib").mkdir()
    _calib_with(kitti_root, tmp_path, change={"P3": p2}).rename(root / "calib" / "000000.txt")
    for command, out in (("correct", "c.npz"), ("calibrate", "c.txt")):
        capfd.readouterr()
        assert main([command, str(root), "--frame", "000000", "--out",
                     str(tmp_path / out)]) == 2
        err = [l for l in capfd.readouterr().err.strip().splitlines()
               if not l.startswith("loading")]
        assert len(err) == 1 and "stereo baseline of 0 m" in err[0], err
        assert not (tmp_path / out).exists()


def test_calib_values_must_be_finite_and_rotations(tmp_path, kitti_root):
    full = read_kitti_calib(kitti_root / "calib" / "000000.txt")
    p2 = full.P2.ravel().tolist()
    p2[2] = "nan"
    with pytest.raises(ValueError) as e:
        read_kitti_calib(_calib_with(kitti_root, tmp_path, change={"P2": p2}))
    assert "P2 holds NaN" in _one_line(e)
    r0 = (2 * full.R0_rect).ravel().tolist()
    with pytest.raises(ValueError, match="R0_rect is not a rotation"):
        read_kitti_calib(_calib_with(kitti_root, tmp_path, change={"R0_rect": r0}))
    tr = full.Tr_velo_to_cam.copy()
    tr[:, :3] = tr[:, :3] @ np.diag([1.0, 1.0, -1.0])  # a reflection
    with pytest.raises(ValueError, match="Tr_velo_to_cam's rotation is not a rotation"):
        read_kitti_calib(_calib_with(kitti_root, tmp_path,
                                     change={"Tr_velo_to_cam": tr.ravel().tolist()}))
    p2 = full.P2.copy()
    p2[2] = 0.0  # "Singular matrix" from deep inside before
    with pytest.raises(ValueError, match=r"P2's third row starts \[0.0, 0.0, 0.0\], not 0 0 1"):
        read_kitti_calib(_calib_with(kitti_root, tmp_path, change={"P2": p2.ravel().tolist()}))


def _frame_with_left_image(kitti_root, root, edit):
    """A copy of the shared frame (links) whose left image is ``edit(image)``."""
    import cv2

    for sub in ("image_2", "velodyne", "calib"):
        (root / sub).mkdir(parents=True)
    for sub, ext in (("velodyne", ".bin"), ("calib", ".txt")):
        (root / sub / f"000000{ext}").symlink_to(kitti_root / sub / f"000000{ext}")
    left = cv2.imread(str(kitti_root / "image_2" / "000000.png"))
    cv2.imwrite(str(root / "image_2" / "000000.png"), edit(left))
    return root


def test_cropped_image_under_the_full_calibration_is_refused(tmp_path, kitti_root):
    """An image cut to 400x150 with P2 still putting the principal point at (609, 172):
    the calibration cannot belong to it, whatever command reads the frame."""
    root = _frame_with_left_image(kitti_root, tmp_path / "kitti", lambda im: im[:150, :400])
    with pytest.raises(ValueError) as e:
        load_kitti_frame(root, 0)
    message = _one_line(e)
    assert "principal point at (610, 173)" in message or "principal point at (609, 172)" in message
    assert "400x150" in message


def test_halved_image_under_the_full_calibration_is_said(tmp_path, kitti_root, capsys):
    """An image halved (621x188) under the full image's P2: the principal point still
    lies inside it, at 98 % across, so the frame loads, with one warning naming what is
    wrong (before, `correct` and `colorize` ran silently). Shared frames load without."""
    import warnings

    import cv2

    from jaxfuse.cli import main

    def halve(image):
        return cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2))

    root = _frame_with_left_image(kitti_root, tmp_path / "kitti", halve)
    with pytest.warns(UserWarning, match=r"P2 puts the principal point at \(610, 173\), 98% "
                      r"across and 92% down the 621x187 image.*scale or shift P2"):
        load_kitti_frame(root, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shared frame: no warning
        load_kitti_frame(kitti_root, 0)
    assert main(["colorize", str(root), "--out", str(tmp_path / "c.pcd")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxfuse colorize: warning: P2 puts"), err


def test_write_kitti_calib_round_trips_and_keeps_the_other_lines(tmp_path, kitti_root):
    from jaxfuse.io import write_kitti_calib

    template = kitti_root / "calib" / "000000.txt"
    calib = read_kitti_calib(template)
    T = geometry.se3_exp(np.array([0.05, -0.02, 0.01, 0.01, -0.02, 0.015], np.float32))
    T_new = np.asarray(T, np.float64) @ calib.T_cam_velo()
    out = tmp_path / "refined.txt"
    write_kitti_calib(out, T_new, template)
    np.testing.assert_allclose(read_kitti_calib(out).T_cam_velo(), T_new, atol=1e-9)
    old, new = template.read_text().splitlines(), out.read_text().splitlines()
    changed = [a.split(":")[0] for a, b in zip(old, new, strict=True) if a != b]
    assert changed == ["Tr_velo_to_cam"]
    with pytest.raises(ValueError, match="overwrite"):
        write_kitti_calib(template, T_new, template)
    with pytest.raises(ValueError, match="finite"):
        write_kitti_calib(out, np.full((4, 4), np.nan), template)


def _odometry_sequence(kitti_root, seq, frames=2):
    """A KITTI odometry sequence (``sequences/NN``: image_2/, image_3/, velodyne/, one
    calib.txt of P0-P3 and ``Tr``, velodyne -> rectified camera 0, and times.txt) whose
    frames are links to the shared object frame, its calibration rewritten so."""
    calib = read_kitti_calib(kitti_root / "calib" / "000000.txt")
    for sub, ext in (("image_2", "png"), ("image_3", "png"), ("velodyne", "bin")):
        (seq / sub).mkdir(parents=True)
        for i in range(frames):
            (seq / sub / f"{i:06d}.{ext}").symlink_to(kitti_root / sub / f"000000.{ext}")
    rect = np.eye(4)
    rect[:3, :3] = calib.R0_rect
    Tr = (rect @ np.vstack([calib.Tr_velo_to_cam, [0, 0, 0, 1]]))[:3]
    rows = [(f"P{k}", calib.projection(k)) for k in range(4)] + [("Tr", Tr)]
    (seq / "calib.txt").write_text("".join(
        f"{key}: {' '.join(f'{v:.12e}' for v in M.ravel())}\n" for key, M in rows))
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(frames)))
    return seq


def test_odometry_sequence_reads_as_the_object_frame(tmp_path, kitti_root, capsys):
    """An odometry sequence (SemanticKITTI's layout too) holding the shared frame: its
    frames, calibration and `colorize` output equal the object folder's, and a refined
    extrinsic is written back into calib.txt's Tr, the other lines kept (the layout was
    refused as "neither a KITTI object folder nor a raw drive"). With the grey cameras
    alone, they are the pair."""
    from jaxfuse import io
    from jaxfuse.cli import main
    from jaxfuse.io import write_kitti_calib

    seq = _odometry_sequence(kitti_root, tmp_path / "sequences" / "00")
    assert io.lidar_camera_layout(seq) == "kitti"
    folder = io.open_kitti(seq, need_right=True)
    assert folder.frame_ids == ["000000", "000001"] and not folder.report
    frame, alone = folder[1], load_kitti_frame(kitti_root, 0)
    np.testing.assert_array_equal(frame.velodyne, alone.velodyne)
    np.testing.assert_array_equal(frame.right, alone.right)
    for camera in (2, 3):
        np.testing.assert_allclose(frame.calib.T_cam_velo(camera),
                                   alone.calib.T_cam_velo(camera), atol=1e-9)
    assert frame.calib.baseline == pytest.approx(alone.calib.baseline, abs=1e-12)
    for name, source in (("seq", seq), ("object", kitti_root)):
        assert main(["colorize", str(source), "--out", str(tmp_path / f"{name}.ply")]) == 0
    assert (tmp_path / "seq.ply").read_bytes() == (tmp_path / "object.ply").read_bytes()

    T = np.asarray(geometry.se3_exp(np.array([0.05, -0.02, 0.01, 0.01, -0.02, 0.015],
                                             np.float32)), np.float64) @ frame.calib.T_cam_velo()
    write_kitti_calib(tmp_path / "refined.txt", T, seq / "calib.txt")
    np.testing.assert_allclose(read_kitti_calib(tmp_path / "refined.txt").T_cam_velo(), T,
                               atol=1e-9)
    old = (seq / "calib.txt").read_text().splitlines()
    new = (tmp_path / "refined.txt").read_text().splitlines()
    assert [a.split(":")[0] for a, b in zip(old, new, strict=True) if a != b] == ["Tr"]

    # the grey download alone (image_0/, image_1/, the images here stand in for it):
    # cameras 0 and 1 are the pair, P0 and P1 their projections
    for camera in ("image_2", "image_3"):
        (seq / camera).rename(seq / camera.replace("_2", "_0").replace("_3", "_1"))
    grey = io.open_kitti(seq, need_right=True)[0]
    assert grey.calib.left == 0 and grey.right is not None
    np.testing.assert_allclose(grey.calib.K, alone.calib.P0[:, :3])
    np.testing.assert_allclose(grey.calib.T_cam_velo(), alone.calib.T_cam_velo(0), atol=1e-9)
    assert grey.calib.baseline == pytest.approx(
        -alone.calib.P1[0, 3] / alone.calib.P1[0, 0], abs=1e-12)  # 0.54 m, not 2-3's 0.53
    write_kitti_calib(tmp_path / "grey.txt", T, seq / "calib.txt", left=0)
    back = read_kitti_calib(tmp_path / "grey.txt")
    np.testing.assert_allclose(back.T_cam_velo(0), T, atol=1e-9)
    assert main(["colorize", str(seq), "--out", str(tmp_path / "grey.ply")]) == 0
    lines = (seq / "calib.txt").read_text().splitlines()  # errors name the file's own key
    (seq / "calib.txt").write_text("\n".join(lines[:4] + [lines[4].rsplit(" ", 3)[0]]))
    with pytest.raises(ValueError, match=r"calib.txt: Tr has 9 values, expected 12"):
        io.open_kitti(seq)[0]


def _tracking_folder(kitti_root, root, seq="0003", frames=2):
    """KITTI's tracking layout (image_02/SEQ/, image_03/SEQ/, velodyne/SEQ/ and
    calib/SEQ.txt, whose R_rect, Tr_velo_cam and Tr_imu_velo lines carry no colon) with
    links to the shared object frame, its calibration rewritten so."""
    calib = read_kitti_calib(kitti_root / "calib" / "000000.txt")
    for sub, ext, source in (("image_02", "png", "image_2"), ("image_03", "png", "image_3"),
                             ("velodyne", "bin", "velodyne")):
        (root / sub / seq).mkdir(parents=True)
        for i in range(frames):
            (root / sub / seq / f"{i:06d}.{ext}").symlink_to(
                kitti_root / source / f"000000.{ext}")
    (root / "calib").mkdir()
    rows = [(f"P{k}:", calib.projection(k)) for k in range(4)]
    rows += [("R_rect", calib.R0_rect), ("Tr_velo_cam", calib.Tr_velo_to_cam),
             ("Tr_imu_velo", calib.extra["Tr_imu_to_velo"])]
    (root / "calib" / f"{seq}.txt").write_text("".join(
        f"{key} {' '.join(f'{v:.12e}' for v in np.ravel(M))}\n" for key, M in rows))
    return root


def test_tracking_benchmark_folder_reads_as_the_object_frame(tmp_path, kitti_root, capsys):
    """KITTI's tracking layout holding the shared frame as sequence 0003: its frames are
    named SEQ_FRAME, their calibration, `colorize` and `correct` outputs equal the object
    folder's, and a refined extrinsic is written back into Tr_velo_cam's line, still
    without a colon (the layout was refused, its calib lines "expected 'KEY: numbers'")."""
    from jaxfuse import io
    from jaxfuse.cli import main
    from jaxfuse.io import write_kitti_calib

    root = _tracking_folder(kitti_root, tmp_path / "training")
    folder = io.open_kitti(root, need_right=True)
    assert folder.frame_ids == ["0003_000000", "0003_000001"] and not folder.report
    assert io.open_scans(root).layout == "tracking"
    frame, alone = folder[1], load_kitti_frame(kitti_root, 0)
    np.testing.assert_array_equal(frame.velodyne, alone.velodyne)
    for camera in (2, 3):
        np.testing.assert_allclose(frame.calib.T_cam_velo(camera),
                                   alone.calib.T_cam_velo(camera), atol=1e-9)
    for name, source, fid in (("tracking", root, "0003_000001"), ("object", kitti_root, "0")):
        for command, out in (("colorize", f"{name}.ply"), ("correct", f"{name}.npz")):
            assert main([command, str(source), "--frame", fid, "--out",
                         str(tmp_path / out)]) == 0, command
    assert (tmp_path / "tracking.ply").read_bytes() == (tmp_path / "object.ply").read_bytes()
    with np.load(tmp_path / "tracking.npz") as ours, np.load(tmp_path / "object.npz") as ref:
        np.testing.assert_array_equal(ours["depth"], ref["depth"])

    T = np.asarray(geometry.se3_exp(np.array([0.05, -0.02, 0.01, 0.01, -0.02, 0.015],
                                             np.float32)), np.float64) @ frame.calib.T_cam_velo()
    write_kitti_calib(tmp_path / "refined.txt", T, root / "calib" / "0003.txt")
    np.testing.assert_allclose(read_kitti_calib(tmp_path / "refined.txt").T_cam_velo(), T,
                               atol=1e-9)
    old = (root / "calib" / "0003.txt").read_text().splitlines()
    new = (tmp_path / "refined.txt").read_text().splitlines()
    changed = [b for a, b in zip(old, new, strict=True) if a != b]
    assert len(changed) == 1 and changed[0].startswith("Tr_velo_cam ") and ":" not in changed[0]
    with pytest.raises(ValueError, match="a KITTI tracking frame is named SEQUENCE_FRAME"):
        load_kitti_frame(root, "000001")
    (root / "calib" / "0003.txt").write_text("\n".join(old[:5]) + "\nTr_velo_cam 1 0 0\n")
    with pytest.raises(ValueError, match=r"0003.txt: Tr_velo_cam has 3 values, expected 12"):
        folder[0]

"""Colouring: distortion vs OpenCV, z-buffer occlusion, bilinear sampling, jit/vmap, CLI."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _checks import assert_jit_matches_eager, assert_vmap_matches_loop, opencalib_with_cloud
from _runs import kitti_frame, run_cli
from jaxfuse import colorize as cz
from jaxfuse.geometry import PinholeCamera

K = np.array([[500.0, 0, 160], [0, 480.0, 120], [0, 0, 1]])
CAM = PinholeCamera.from_matrix(K, width=320, height=240)
DIST = np.array([-0.102933, -0.040925, 0.00057951, -0.00419933, 0.429959])  # OpenCalib's
T_CAM_LIDAR = np.array([[0.0, -1, 0, 0.05], [0, 0, -1, -0.1], [1, 0, 0, -0.2], [0, 0, 0, 1]])
_colorize = jax.jit(cz.colorize, static_argnames=("radius",))


def _image():
    y, x = np.mgrid[0:240, 0:320]
    return np.stack([x % 256, y % 256, (x + y) % 256], -1).astype(np.uint8)


def test_projection_matches_opencv_with_distortion():
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(2, 30, 2000), rng.uniform(-8, 8, 2000),
                    rng.uniform(-3, 3, 2000)], 1).astype(np.float32)
    proj = cz.project_points(pts, T_CAM_LIDAR, CAM, dist=DIST)
    v = np.asarray(proj.valid)
    assert 200 < v.sum() < 2000
    rvec, _ = cv2.Rodrigues(T_CAM_LIDAR[:3, :3])
    uv, _ = cv2.projectPoints(pts[v].astype(np.float64), rvec, T_CAM_LIDAR[:3, 3], K, DIST)
    np.testing.assert_allclose(np.asarray(proj.uv)[v], uv[:, 0], atol=2e-3)
    # without distortion: geometry.project's pinhole
    plain = cz.project_points(pts, T_CAM_LIDAR, CAM)
    uv0, _ = cv2.projectPoints(pts.astype(np.float64), rvec, T_CAM_LIDAR[:3, 3], K, None)
    pv = np.asarray(plain.valid)
    np.testing.assert_allclose(np.asarray(plain.uv)[pv], uv0[pv, 0], atol=2e-3)


def test_behind_camera_and_fold_back_points_are_invalid():
    # a point behind the camera whose pinhole projection lands inside the image
    pts = np.array([[-5.0, 0.0, 0.0], [5.0, 0.0, 0.0]], np.float32)
    proj = cz.project_points(pts, T_CAM_LIDAR, CAM, dist=DIST)
    assert np.asarray(proj.valid).tolist() == [False, True]
    # strong barrel distortion: far off-axis points fold back into the image; masked
    xy = jnp.array([[0.1, 0.0], [3.0, 0.0]])
    _, zone = cz.distort(xy, np.array([-0.5, 0.0, 0.0, 0.0, 0.0]))
    assert np.asarray(zone).tolist() == [True, False]


def test_occluded_points_are_not_coloured():
    # a near square patch in front of a far wall; the wall behind it is hidden
    ys, zs = np.meshgrid(np.linspace(-2, 2, 81), np.linspace(-1.5, 1.5, 61))
    wall = np.stack([np.full(ys.size, 20.0), ys.ravel() * 5, zs.ravel() * 5], 1)
    yp, zp = np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 41))
    patch = np.stack([np.full(yp.size, 5.0), yp.ravel(), zp.ravel()], 1)
    pts = np.concatenate([wall, patch]).astype(np.float32)
    T = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    out = _colorize(pts, _image(), T, CAM, radius=1)
    mask = np.asarray(out.mask)
    proj = cz.project_points(pts, T, CAM)
    uv = np.asarray(proj.uv)
    patch_uv = uv[len(wall):]
    lo, hi = patch_uv.min(0) + 2, patch_uv.max(0) - 2
    behind = np.all((uv[: len(wall)] > lo) & (uv[: len(wall)] < hi), axis=1)
    assert behind.sum() > 10
    assert not mask[: len(wall)][behind].any(), "wall points behind the patch got colour"
    assert mask[len(wall):].all(), "every patch point is visible"
    assert mask[: len(wall)][~behind & np.asarray(proj.valid)[: len(wall)]].mean() > 0.95


def test_bilinear_sampling_and_depth_image():
    img = _image().astype(np.float32)
    uv = jnp.array([[10.25, 20.5], [0.0, 0.0], [319.0, 239.0]])
    got = np.asarray(cz.sample_bilinear(img, uv))
    want = np.array([[10.25, 20.5, 30.75], img[0, 0], img[239, 319]])
    np.testing.assert_allclose(got, want, atol=1e-4)
    T = T_CAM_LIDAR.copy()
    T[:3, 3] = 0.0                                  # two points on one ray, one beside
    proj = cz.project_points(np.array([[6.0, 0, 0], [5.0, 0, 0], [7, 1, 0]], np.float32),
                             T, CAM)
    depth, mask = cz.depth_image(proj, CAM)
    assert np.asarray(mask).sum() == 2
    assert np.asarray(depth)[120, 160] == 5.0       # the nearer one wins the pixel


def test_jit_vmap_and_gradients():
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(3, 10, (2, 300)), rng.uniform(-3, 3, (2, 300)),
                    rng.uniform(-1, 1, (2, 300))], -1).astype(np.float32)
    img = _image()
    one = lambda p: cz.colorize(p, img, T_CAM_LIDAR, CAM, dist=DIST)  # noqa: E731
    assert_jit_matches_eager(one, pts[0], rtol=1e-5, atol=1e-3)
    assert_vmap_matches_loop(one, pts, rtol=1e-5, atol=1e-3)

    def loss(p):
        return jnp.sum(cz.colorize(p, img, T_CAM_LIDAR, CAM, dist=DIST).rgb)

    g = np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(pts[0])))
    assert np.isfinite(g).all() and np.abs(g).sum() > 0


def test_visible_hides_points_behind_nearer_ones():
    # camera-frame points (identity extrinsic), 100 px focal: a point 2 px beside a much
    # nearer one is hidden, one far apart is seen; min_gap spares a surface's own slope
    cam = PinholeCamera.from_matrix(np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]),
                                    width=100, height=80)
    pts = np.array([[0.0, 0, 5], [0.1, 0, 10.0], [0.5, 0, 5.2], [2.0, 0, 10], [0, 0, 5.28]],
                   np.float32)
    proj = cz.project_points(pts, np.eye(4), cam)
    np.testing.assert_array_equal(cz.visible(proj, cam, radius=3),
                                  [True, False, True, True, False])
    np.testing.assert_array_equal(cz.visible(proj, cam, radius=3, min_gap=0.3),
                                  [True, False, True, True, True])
    np.testing.assert_array_equal(cz.visible(proj, cam, radius=0),  # same pixel only
                                  [True, True, True, True, False])


def test_bad_input():
    pts = np.zeros((5, 3), np.float32)
    with pytest.raises(ValueError, match="points"):
        cz.project_points(pts[:, :2], T_CAM_LIDAR, CAM)
    with pytest.raises(ValueError, match="T_cam_lidar"):
        cz.project_points(pts, np.eye(3), CAM)
    with pytest.raises(ValueError, match="dist"):
        cz.project_points(pts, T_CAM_LIDAR, CAM, dist=np.zeros(3))
    with pytest.raises(ValueError, match="camera expects"):
        cz.colorize(pts, np.zeros((10, 10, 3), np.uint8), T_CAM_LIDAR, CAM)
    with pytest.raises(ValueError, match="camera must be a jaxfuse.PinholeCamera, got "
                                         "NoneType"):  # AttributeError before
        cz.colorize(pts, np.zeros((10, 10, 3), np.uint8), T_CAM_LIDAR, None)
    for image in ("left.png", None):  # a path instead of the pixels: JAX's message, not ours
        with pytest.raises(ValueError, match="image must be an array of pixel values"):
            cz.colorize(pts, image, T_CAM_LIDAR, CAM)
    with pytest.raises(ValueError, match="none of them 0"):  # an (H, W, 0) image passed
        cz.colorize(pts, np.zeros((CAM.height, CAM.width, 0), np.uint8), T_CAM_LIDAR, CAM)
    with pytest.raises(ValueError, match=r"uv must have shape \(N, 2\)"):  # (N, 3) passed
        cz.sample_bilinear(np.zeros((4, 4)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="must describe the same points"):  # IndexError
        cz.render_overlay(np.zeros((4, 4, 3), np.uint8), np.zeros((3, 2)), np.ones(3),
                          np.ones(5, bool))
    with pytest.raises(ValueError, match="T_cam_lidar holds NaN"):  # coloured nothing
        cz.project_points(pts, np.full((4, 4), np.nan), CAM)
    with pytest.raises(ValueError, match="dist holds NaN"):  # coloured nothing
        cz.project_points(pts, T_CAM_LIDAR, CAM, dist=np.full(5, np.nan))
    # int points took an int-rounded T_cam_lidar and coloured nothing; float16 a float16 T
    with pytest.raises(ValueError, match="points must be floating point, got dtype int32"):
        cz.project_points(pts.astype(np.int32), T_CAM_LIDAR, CAM)
    near = np.array([[10.0, 1.0, 0.5], [20.0, -2.0, 1.0]])
    half, full = (cz.project_points(near.astype(t), T_CAM_LIDAR, CAM) for t in (np.float16,
                                                                                np.float32))
    assert half.uv.dtype == jnp.float32
    np.testing.assert_allclose(half.uv, full.uv, atol=0.05)
    proj = cz.project_points(pts, T_CAM_LIDAR, CAM)
    with pytest.raises(ValueError, match="radius"):
        cz.visible(proj, CAM, radius=-1)
    for name in ("tolerance", "min_gap"):  # NaN coloured nothing, without a word
        with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0"):
            cz.visible(proj, CAM, **{name: float("nan")})
    # a window past the image's size is the image's size (10**6 px ran for minutes)
    np.testing.assert_array_equal(cz.visible(proj, CAM, radius=10**6),
                                  cz.visible(proj, CAM, radius=max(CAM.width, CAM.height)))


@pytest.mark.parametrize("folder", ["kitti/training", "kitti/object_fov/testing"])
def test_colorize_matches_a_numpy_opencv_reference_on_real_frames(shared_path, folder):
    """The robust kernel against ``reference/colorize_numpy.py`` (np.minimum.at z-buffer,
    cv2.erode window, numpy bilinear), written apart from it: the same points seen on
    the full and the cropped KITTI scan, the same colours to 0.05 of a grey level."""
    from jaxfuse import io
    from reference.colorize_numpy import colorize_frame

    frame = io.open_lidar_camera(shared_path(folder, "a KITTI folder"))[0]
    h, w = frame.image.shape[:2]
    camera = PinholeCamera.from_matrix(frame.K, width=w, height=h)
    ours = _colorize(frame.points, frame.image, frame.T_cam_lidar, camera)
    mask, rgb = colorize_frame(frame.points, frame.image, frame.T_cam_lidar, frame.K)
    assert mask.sum() > 10_000
    np.testing.assert_array_equal(np.asarray(ours.mask), mask)
    np.testing.assert_allclose(np.asarray(ours.rgb), rgb, atol=0.05)


def test_cli_colorize_opencalib_and_kitti(data_root, kitti_root, tmp_path, capsys):
    from jaxfuse.io import read_pcd

    folder = data_root / "opencalib" / "auto_calib"
    code, err = run_cli(capsys, "colorize", folder, "--out", tmp_path / "c.pcd",
                     "--overlay", tmp_path / "o.png")
    assert code == 0, err
    cloud = read_pcd(tmp_path / "c.pcd")
    assert len(cloud) > 5000 and {"rgb", "intensity"} <= set(cloud.fields)
    assert cloud.colors.shape == (len(cloud), 3) and cloud.colors.std() > 10
    source = read_pcd(folder / "calib.pcd")  # each coloured return keeps its intensity
    by_point = dict(zip(map(tuple, source.points), source.intensity))
    np.testing.assert_array_equal(cloud.intensity, [by_point[tuple(p)] for p in cloud.points])
    overlay = cv2.imread(str(tmp_path / "o.png"))
    assert overlay.shape == (1200, 1920, 3)
    assert "warning" not in err  # its sweep closes at the seam (0.4 cm)
    code, err = run_cli(capsys, "colorize", kitti_root, "--factor", 2, "--out", tmp_path / "k.ply")
    assert code == 0, err
    blob = (tmp_path / "k.ply").read_bytes()
    header, body = blob.split(b"end_header\n")
    assert header.startswith(b"ply") and b"property float intensity" in header
    vertices = np.frombuffer(body, [("xyz", "<f4", 3), ("rgb", "u1", 3), ("i", "<f4")])
    assert f"element vertex {len(vertices)}".encode() in header
    assert 0 <= vertices["i"].min() and 0.1 < np.median(vertices["i"]) < 0.9  # reflectance
    assert "warning" not in err  # its sweep, timed by its order, closes at 0.6 cm


def test_cli_colorize_from_a_grey_camera(kitti_root, tmp_path, capsys):
    """A grey image (KITTI's cameras 0 and 1, mono cameras) colours each point with its
    level in r, g and b; before, writing the cloud failed with an IndexError traceback."""
    from jaxfuse.io import read_pcd

    root = kitti_frame(kitti_root, tmp_path / "kitti", ("velodyne", "calib"))
    (root / "image_2").mkdir()
    colour = cv2.imread(str(kitti_root / "image_2" / "000000.png"))
    grey = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(root / "image_2" / "000000.png"), grey)
    code, err = run_cli(capsys, "colorize", root, "--out", tmp_path / "g.pcd",
                        "--overlay", tmp_path / "o.png")
    assert code == 0, err
    cloud = read_pcd(tmp_path / "g.pcd")
    r, g, b = cloud.colors.T
    assert len(r) > 10_000 and np.array_equal(r, g) and np.array_equal(g, b)
    assert 40 < r.mean() < 200  # the scene's levels, not zeros
    assert cv2.imread(str(tmp_path / "o.png")).shape == colour.shape


def test_cli_colorize_takes_the_folders_first_frame(kitti_root, tmp_path, capsys):
    """Without --frame a KITTI folder's first complete frame is coloured; before, the
    default was frame 0, so a folder holding only 000007 (as the shared object_fov folder
    holds only 000002) failed with "calib file not found: ...000000.txt"."""
    root = tmp_path / "kitti"
    for sub in ("image_2", "velodyne", "calib"):
        (root / sub).mkdir(parents=True)
        src = next((kitti_root / sub).glob("000000.*"))
        (root / sub / f"000007{src.suffix}").symlink_to(src)
    (root / "velodyne" / "000003.bin").symlink_to(kitti_root / "velodyne" / "000000.bin")
    from jaxfuse.cli import main

    capsys.readouterr()
    assert main(["colorize", str(root), "--out", str(tmp_path / "c.ply")]) == 0
    assert "frame 000007: coloured" in capsys.readouterr().out
    assert (tmp_path / "c.ply").read_bytes().startswith(b"ply")
    for sub in ("image_2", "velodyne", "calib"):
        (tmp_path / "empty_kitti" / sub).mkdir(parents=True)
    code, err = run_cli(capsys, "colorize", tmp_path / "empty_kitti", "--out", tmp_path / "e.ply")
    assert code == 2 and "no frame has both a velodyne/ scan and an image_2/ image" in err, err


def test_cli_colorize_a_raw_drive(data_root, tmp_path, capsys):
    """A KITTI raw drive: its first frame by default, as an object folder's."""
    from jaxfuse.cli import main
    from reference.kitti_drive import raw_drive

    drive = raw_drive(data_root, tmp_path, 2)
    capsys.readouterr()
    assert main(["colorize", str(drive), "--out", str(tmp_path / "c.pcd")]) == 0
    assert "frame 0000000000: coloured 17434 of 103344 points" in capsys.readouterr().out
    assert main(["colorize", str(drive), "--frame", "1", "--out", str(tmp_path / "c.pcd")]) == 0


def test_cli_colorize_refuses_a_scan_the_camera_does_not_see(kitti_root, tmp_path, capsys):
    """A scan of points at the origin (no returns) wrote an empty cloud with exit 0."""
    root = kitti_frame(kitti_root, tmp_path / "kitti", ("image_2", "calib"))
    (root / "velodyne").mkdir()
    scan = np.fromfile(kitti_root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    scan[:, :3] = 0.0  # every return at the sensor
    scan.tofile(root / "velodyne" / "000000.bin")
    code, err = run_cli(capsys, "colorize", root, "--out", tmp_path / "c.pcd")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "none of the 103344 points is seen by the camera" in err
    assert not (tmp_path / "c.pcd").exists()


@pytest.mark.parametrize("factor", [1, 2])
def test_cli_colorize_leaves_out_returns_beyond_any_lidar(kitti_root, tmp_path, capsys, factor):
    """Every 500th return of the shared scan pushed 1e5 times as far: they came out
    coloured at up to 3.9e6 m (exit 0); now left out, with a warning that counts them."""
    from jaxfuse.io import read_pcd

    root = kitti_frame(kitti_root, tmp_path / "kitti", ("image_2", "calib"))
    (root / "velodyne").mkdir()
    scan = np.fromfile(kitti_root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    scan[::500, :3] *= 1e5
    scan.tofile(root / "velodyne" / "000000.bin")
    code, err = run_cli(capsys, "colorize", root, "--factor", factor, "--out", tmp_path / "c.pcd")
    assert code == 0, err
    far = int((np.linalg.norm(scan[:, :3], axis=1) > 1000).sum())
    line, = [ln for ln in err.splitlines() if "warning" in ln]
    assert f"{far} of {len(scan)} returns lie beyond 1000 m" in line, line
    r = np.linalg.norm(read_pcd(tmp_path / "c.pcd").points, axis=1)
    assert r.max() < 100.0


def test_cli_colorize_never_writes_into_its_input_folder(kitti_root, tmp_path, capsys):
    """``--overlay`` naming the frame's own image replaced the image with the overlay, exit
    0; an ``--out`` cloud inside the folder is refused too (beside an OpenCalib folder's
    scan it would be read as a second one)."""
    import shutil

    root = kitti_frame(kitti_root, tmp_path / "kitti", ("velodyne", "calib"))
    (root / "image_2").mkdir()
    image = root / "image_2" / "000000.png"
    shutil.copy(kitti_root / "image_2" / "000000.png", image)
    kept = image.read_bytes()
    for outputs, flag in ((["--out", tmp_path / "c.ply", "--overlay", image], "--overlay"),
                          (["--out", root / "velodyne" / "c.pcd"], "--out")):
        code, err = run_cli(capsys, "colorize", root, *outputs)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert f"{flag} " in err and f"lies inside the input folder {root}" in err, err
    assert image.read_bytes() == kept and not (tmp_path / "c.ply").exists()
    assert sorted(p.name for p in root.rglob("*")) == sorted(
        ["image_2", "velodyne", "calib", "000000.png", "000000.bin", "000000.txt"])


def test_a_format_for_sequences_on_one_file_is_an_error(kitti_root, tmp_path, capsys):
    """``--format pcd`` with a one-file ``--out c.ply`` (or upsample's ``o.npz``) was
    ignored: the file came out as its suffix says, exit 0. Its own suffix is accepted."""
    scan = kitti_root / "velodyne" / "000000.bin"
    for command, args in (("colorize", [kitti_root, "--out", tmp_path / "c.ply"]),
                          ("upsample", [scan, "--factor", 2, "--out", tmp_path / "c.npz"])):
        code, err = run_cli(capsys, command, *args, "--format", "pcd")
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert "--format pcd is for a folder --out (one file per frame)" in err, err
    assert not any(tmp_path.iterdir())
    code, err = run_cli(capsys, "colorize", kitti_root, "--out", tmp_path / "c.ply",
                        "--format", "ply")
    assert code == 0, err
    # the other sequence flags are ignored for one file, and now said to be (silent before)
    code, err = run_cli(capsys, "upsample", scan, "--factor", 2, "--out", tmp_path / "u.npz",
                        "--resume", "--batch-size", 4)
    assert code == 0 and "jaxfuse upsample: warning: --batch-size, --resume are for a folder " \
        "--out (one file per frame); ignored for one file" in err, err


def test_cli_colorize_bad_input(tmp_path, capsys):
    for args in ([tmp_path / "nowhere", "--out", tmp_path / "c.ply"],
                 [tmp_path, "--out", tmp_path / "c.ply"],
                 [tmp_path, "--out", tmp_path / "c.txt"],
                 [tmp_path, "--max-std", -1, "--out", tmp_path / "c.ply"]):
        code, err = run_cli(capsys, "colorize", *args)
        assert code == 2, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "--max-std must be >= 0 metres" in err  # max_std, the Python name, before


def test_paper_method_takes_the_nearest_pixel_and_colours_occluded_points():
    # the scene of test_occluded_points_are_not_coloured: the paper's node paints the wall
    # behind the patch with the patch's colours
    ys, zs = np.meshgrid(np.linspace(-2, 2, 81), np.linspace(-1.5, 1.5, 61))
    wall = np.stack([np.full(ys.size, 20.0), ys.ravel() * 5, zs.ravel() * 5], 1)
    yp, zp = np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 41))
    patch = np.stack([np.full(yp.size, 5.0), yp.ravel(), zp.ravel()], 1)
    pts = np.concatenate([wall, patch, [[-5.0, 0.0, 0.0]]]).astype(np.float32)  # last: behind
    T = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    image = _image()
    paper = jax.jit(cz.colorize, static_argnames=("method",))(pts, image, T, CAM,
                                                               method="paper")
    robust = _colorize(pts, image, T, CAM)
    proj = cz.project_points(pts, T, CAM)
    valid = np.asarray(proj.valid)
    np.testing.assert_array_equal(np.asarray(paper.mask), valid)
    assert not valid[-1] and np.asarray(paper.mask).sum() > np.asarray(robust.mask).sum()
    u, v = (np.clip(np.rint(np.asarray(proj.uv)[:, i]), 0, n - 1).astype(int)
            for i, n in ((0, CAM.width), (1, CAM.height)))
    np.testing.assert_array_equal(np.asarray(paper.rgb)[valid], image[v, u][valid])
    with pytest.raises(ValueError, match="method must be"):
        cz.colorize(pts, image, T, CAM, method="nearest")


def test_cli_colorize_warns_of_a_scan_taken_while_moving(data_root, tmp_path, capsys):
    """The OpenCalib sample as a lidar driving forward at 3 m/s records it, not deskewed
    (each point where the sensor stood when it fired): its sweep's seam no longer closes."""
    from jaxfuse.io import read_pcd

    folder = data_root / "opencalib" / "auto_calib"
    cloud = read_pcd(folder / "calib.pcd")
    time = cloud.fields["timestamp"].astype(np.float64)
    points = cloud.points + (3.0 * (np.median(time) - time))[:, None] * np.array(
        [1.0, 0.0, 0.0], np.float32)
    moving = opencalib_with_cloud(folder, tmp_path / "moving", points, {
        "intensity": cloud.intensity, "ring": cloud.ring.astype(np.uint16), "timestamp": time})
    code, err = run_cli(capsys, "colorize", moving, "--out", tmp_path / "c.pcd")
    assert code == 0 and (tmp_path / "c.pcd").is_file()
    line, = [ln for ln in err.splitlines() if "warning" in ln]
    assert "moved during the sweep" in line and "deskew" in line



def test_cli_colorize_warns_of_a_kitti_scan_taken_while_moving(kitti_root, tmp_path, capsys):
    """A KITTI `.bin` has no point times; its order gives them (``io.sweep_time``): the
    shared scan as a lidar driving forward at 2 m/s records it is warned of. Each range
    shrinks by the travel along its ray (directions kept, so the scan keeps its order)."""
    from jaxfuse.io import sweep_time

    root = kitti_frame(kitti_root, tmp_path / "kitti", ("image_2", "calib"))
    (root / "velodyne").mkdir()
    scan = np.fromfile(kitti_root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    r = np.linalg.norm(scan[:, :3], axis=1)
    along = 2.0 * sweep_time(scan) * scan[:, 0] / np.hypot(scan[:, 0], scan[:, 1])
    scan[:, :3] *= (np.maximum(r - along, 0.5 * r) / r)[:, None]  # 20 cm over the turn
    scan.tofile(root / "velodyne" / "000000.bin")
    code, err = run_cli(capsys, "colorize", root, "--out", tmp_path / "c.pcd")
    assert code == 0 and (tmp_path / "c.pcd").is_file()
    line, = [ln for ln in err.splitlines() if "warning" in ln]
    assert "moved during the sweep" in line
    code, err = run_cli(capsys, "colorize", root, "--out", tmp_path / "all")  # a sequence
    assert code == 0 and (tmp_path / "all" / "000000.ply").is_file()
    line, = [ln for ln in err.splitlines() if "warning" in ln]
    assert "the sweeps of 1 frame differ" in line and "moved during the sweep" in line

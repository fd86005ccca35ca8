"""Chessboard stereo calibration: real OpenCV chessboard set, synthetic rigs, files, CLI."""

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxfuse import Status, stereo
from jaxfuse.cli import main

BOARD = stereo.Chessboard(9, 6, square=1.0)


# ---------------------------------------------------------------- real data fixtures

@pytest.fixture(scope="module")
def board_dir(shared_path) -> Path:
    return shared_path("chessboard_stereo", "chessboard_stereo")


def _pairs(board_dir):
    lefts = sorted((board_dir / "left").glob("*.jpg"))
    rights = sorted((board_dir / "right").glob("*.jpg"))
    return lefts, rights


@pytest.fixture(scope="module")
def detections(board_dir):
    return stereo.detect_chessboard_pairs(*_pairs(board_dir), BOARD)


@pytest.fixture(scope="module")
def calib(detections):
    return stereo.calibrate_stereo(detections, BOARD)


def _rectified_corners(detections, calib):
    left = [stereo.rectify_points(d.corners_left, calib, side="left") for d in detections]
    right = [stereo.rectify_points(d.corners_right, calib, side="right") for d in detections]
    return np.concatenate(left), np.concatenate(right)


# ---------------------------------------------------------------- the checks

def test_every_image_yields_corners(detections):
    assert len(detections) == 13
    assert [d.reason for d in detections] == [""] * 13
    for d in detections:
        assert d.corners_left.shape == d.corners_right.shape == (54, 2)
        assert d.image_size == (640, 480)


def test_pairs_whose_images_are_not_partners_are_rejected(detections, calib, board_dir,
                                                          tmp_path, capsys):
    """Two right images swapped (globs that sort differently on each side): each such
    pair implies a left -> right pose 81 deg and 210 mm from the others', and the fit
    through them put the right camera to the left ("swap the cameras or rotate the
    images"). Both are rejected by name; the rest calibrate as the clean set does."""
    swapped = [dataclasses.replace(d, corners_right=detections[1 - i].corners_right)
               if i < 2 else d for i, d in enumerate(detections)]
    checked = stereo.reject_unpaired_views(swapped, BOARD)
    assert [bool(d.reason) for d in checked] == [True, True] + [False] * 11
    assert "left-right pose lies 8" in checked[0].reason and "not partners" in checked[0].reason
    assert stereo.reject_unpaired_views(detections, BOARD) == list(detections)  # all partners
    fit = stereo.calibrate_stereo(swapped, BOARD)
    assert abs(fit.baseline - calib.baseline) < 0.002 * calib.baseline
    lefts, rights = _pairs(board_dir)
    for i, path in enumerate(rights):
        (tmp_path / f"r{i:02d}.jpg").symlink_to(rights[(1 - i) if i < 2 else i])
    code = main(["calibrate-stereo", str(board_dir / "left" / "*.jpg"),
                 str(tmp_path / "r*.jpg"), "--board", "9x6", "--square", "0.025",
                 "--out", str(tmp_path / "rig.yaml")])
    out = capsys.readouterr().out
    assert code == 0 and "11 of 13 pairs usable" in out and out.count("not partners") == 2


def test_reprojection_rms(calib):
    # The issue expects 0.4-0.5 px per camera with OpenCV's sample settings; the
    # adaptive sub-pixel window does better (about 0.18-0.2 px), see the next test.
    assert 0.05 < calib.rms_left < 0.5
    assert 0.05 < calib.rms_right < 0.5
    assert 0.05 < calib.rms_stereo < 0.6
    assert calib.view_rms.shape == (13, 2) and calib.view_rms.max() < 0.6


def test_fixed_opencv_window_reproduces_classic_rms_and_adaptive_beats_it(board_dir, calib):
    fixed = stereo.calibrate_stereo(
        stereo.detect_chessboard_pairs(*_pairs(board_dir), BOARD, subpix_window=11), BOARD)
    assert 0.35 < fixed.rms_left < 0.5 and 0.35 < fixed.rms_right < 0.5
    assert 0.35 < fixed.rms_stereo < 0.6
    assert calib.rms_stereo < 0.7 * fixed.rms_stereo
    assert fixed.baseline == pytest.approx(calib.baseline, rel=0.01)


def test_baseline_in_squares(calib):
    assert calib.baseline / BOARD.square == pytest.approx(3.3, abs=0.1)
    assert calib.baseline == pytest.approx(np.linalg.norm(calib.t_right_left), rel=1e-9)
    # The right camera sits to the right: negative x in OpenCV's T.
    assert calib.t_right_left[0] < 0


def test_rectified_corners_share_rows(detections, calib):
    left, right = _rectified_corners(detections, calib)
    dy = np.abs(left[:, 1] - right[:, 1])
    assert np.median(dy) < 0.5
    assert np.percentile(dy, 95) < 1.0
    # Before rectification the rows disagree by several pixels.
    raw = np.abs(np.concatenate([d.corners_left[:, 1] - d.corners_right[:, 1]
                                 for d in detections]))
    assert np.median(raw) > 3 * np.median(dy)


def test_rectify_pair_images_align_rows(board_dir, calib):
    """Corners found again in the remapped images lie on the same rows."""
    maps = stereo.rectification_maps(calib)
    lefts, rights = _pairs(board_dir)
    dys = []
    for i in (0, 5, 12):
        left = cv2.imread(str(lefts[i]), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(rights[i]), cv2.IMREAD_GRAYSCALE)
        rect_l, rect_r = stereo.rectify_pair(left, right, calib, maps=maps)
        assert rect_l.shape == left.shape and rect_l.dtype == np.uint8
        cl, cr = (stereo.find_chessboard(im, BOARD) for im in (rect_l, rect_r))
        assert cl is not None and cr is not None
        dys.append(np.abs(cl[:, 1] - cr[:, 1]))
        # The same result without precomputed maps, and per channel for colour images.
        np.testing.assert_array_equal(stereo.rectify_pair(left, right, calib)[0], rect_l)
        colour = np.dstack([left, left // 2, right])
        rect_colour = stereo.rectify_pair(colour, colour, calib, maps=maps)[0]
        assert rect_colour.shape == colour.shape
        np.testing.assert_array_equal(rect_colour[..., 0], rect_l)
    assert np.median(np.concatenate(dys)) < 0.5


def test_rectified_focal_and_baseline_give_board_depth(detections, calib):
    """Depth from disparity (f·B/d) against the board's pose seen by the left camera."""
    left, right = _rectified_corners(detections, calib)
    disparity = (left[:, 0] - right[:, 0]).astype(np.float32)
    depth, valid = stereo.disparity_to_depth(disparity, focal=calib.focal,
                                             baseline=calib.baseline)
    assert valid.all()
    board_depth = []
    for d in detections:
        ok, rvec, tvec = cv2.solvePnP(BOARD.object_points(), d.corners_left,
                                      calib.K_left, calib.dist_left)
        assert ok
        R, _ = cv2.Rodrigues(rvec)
        points_cam = BOARD.object_points() @ R.T + tvec.ravel()
        board_depth.append((points_cam @ calib.rect_left.T)[:, 2])
    board_depth = np.concatenate(board_depth)
    relative = np.abs(depth - board_depth) / board_depth
    assert np.median(relative) < 0.01
    assert relative.max() < 0.05
    # Q (cv2.reprojectImageTo3D's matrix) gives the same depth.
    homog = np.stack([left[:, 0], left[:, 1], disparity, np.ones_like(disparity)], 1) @ calib.Q.T
    np.testing.assert_allclose(homog[:, 2] / homog[:, 3], depth, rtol=1e-4)
    camera = calib.rectified_camera()
    assert float(camera.fx) == pytest.approx(calib.focal)
    assert camera.width == 640 and camera.height == 480


def test_dense_sgbm_depth_on_a_rectified_pair(board_dir, detections, calib):
    """SGBM on a real rectified pair, depth with the rectified focal and baseline."""
    lefts, rights = _pairs(board_dir)
    i = 5
    left, right = (cv2.imread(str(p[i]), cv2.IMREAD_GRAYSCALE) for p in (lefts, rights))
    rect_l, rect_r = stereo.rectify_pair(left, right, calib)
    disparity = stereo.compute_disparity(rect_l, rect_r, stereo.SGBMParams(num_disparities=256))
    depth, valid = stereo.disparity_to_depth(disparity, focal=calib.focal,
                                             baseline=calib.baseline)
    corners = stereo.rectify_points(detections[i].corners_left, calib, side="left")
    u, v = np.round(corners).astype(int).T
    _, rvec, tvec = cv2.solvePnP(BOARD.object_points(), detections[i].corners_left,
                                 calib.K_left, calib.dist_left)
    points_cam = BOARD.object_points() @ cv2.Rodrigues(rvec)[0].T + tvec.ravel()
    board_depth = (points_cam @ calib.rect_left.T)[:, 2]
    hit = valid[v, u]
    assert hit.mean() > 0.8
    assert np.median(np.abs(depth[v, u][hit] - board_depth[hit]) / board_depth[hit]) < 0.01


def test_q_matches_opencv(calib):
    *_, Q, _, _ = cv2.stereoRectify(calib.K_left, calib.dist_left, calib.K_right,
                                    calib.dist_right, calib.image_size, calib.R_right_left,
                                    calib.t_right_left.reshape(3, 1),
                                    flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    np.testing.assert_allclose(calib.Q, Q, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- synthetic rigs

def _central(detections, k):
    """The ``k`` pairs whose left board sits nearest the image centre (a thinned set)."""
    offset = [np.abs(d.corners_left.mean(axis=0) - [320, 240]).sum() for d in detections]
    return [detections[i] for i in np.argsort(offset)[:k]]


def test_ray_sigma_says_where_the_views_leave_the_rectified_view_undetermined(detections,
                                                                               calib):
    """The sample set's boards never reach the left image's corners: with the sixth-order
    term free, where a rectified pixel lands there is known to several pixels only; the
    same number from the five most central pairs is far worse, and holding k3 at 0
    (which the views do not need: same RMS) brings it to a few pixels."""
    assert calib.ray_sigma.shape == (2,) and calib.ray_sigma_at.shape == (2, 2)
    left, right = calib.ray_sigma
    assert left > 5 * stereo.RAY_SIGMA_WARNING and 1.0 < right < left / 2
    u, v = calib.ray_sigma_at[0]
    assert min(u, 640 - u) < 80 and min(v, 480 - v) < 80  # at a corner of the image
    central = stereo.calibrate_stereo(_central(detections, 5), BOARD)
    assert central.ray_sigma[0] > 5 * left
    assert calib.status == Status.VIEW_UNDETERMINED == central.status
    fixed = stereo.calibrate_stereo(detections, BOARD, fix_k3=True)
    assert fixed.dist_left[4] == fixed.dist_right[4] == 0.0
    assert fixed.rms_stereo == pytest.approx(calib.rms_stereo, rel=0.01)
    assert fixed.ray_sigma.max() < left / 2
    # too few views to leave one out and still fit a camera: the worst case, said so
    few = stereo.calibrate_stereo(detections[:3], BOARD, min_pairs=3)
    assert few.ray_sigma.min() > 3 * stereo.RAY_SIGMA_WARNING
    assert few.status == Status.VIEW_UNDETERMINED


def _desynchronised_set(board_dir, folder, pair=4, shift_px=4.0):
    """The shared set with one right image moved down by ``shift_px`` (as if the board
    moved between the two exposures): ``(left paths, right paths)``."""
    lefts, rights = _pairs(board_dir)
    image = cv2.imread(str(rights[pair]), cv2.IMREAD_GRAYSCALE)
    moved = cv2.warpAffine(image, np.float32([[1, 0, 0], [0, 1, shift_px]]),
                           image.shape[::-1], borderMode=cv2.BORDER_REPLICATE)
    (folder / "left").mkdir()
    (folder / "right").mkdir()
    for i, (left, right) in enumerate(zip(lefts, rights)):
        (folder / "left" / left.name).write_bytes(left.read_bytes())
        if i == pair:
            cv2.imwrite(str(folder / "right" / right.name), moved)
        else:
            (folder / "right" / right.name).write_bytes(right.read_bytes())
    return _pairs(folder)


def test_outlier_views_name_a_pair_whose_board_moved(board_dir, calib, tmp_path):
    assert len(calib.outlier_views()) == 0  # the shared set: worst pair 1.6x the median
    moved = stereo.calibrate_stereo(
        stereo.detect_chessboard_pairs(*_desynchronised_set(board_dir, tmp_path), BOARD),
        BOARD)
    assert list(moved.outlier_views()) == [4]
    assert moved.view_rms[4].max() > 1.0 > moved.view_rms[np.arange(13) != 4].max()


def _synthetic_rig():
    K = np.array([[600.0, 0, 330], [0, 605.0, 235], [0, 0, 1]])
    dist = np.array([-0.2, 0.05, 0.001, -0.0005, 0.0])
    R, _ = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))
    T = np.array([-0.12, 0.003, 0.002])
    return K, dist, R, T


def _synthetic_calibration():
    K, dist, R, T = _synthetic_rig()
    K2 = K + np.array([[4.0, 0, -6], [0, 3, 5], [0, 0, 0]])
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K, dist, K2, dist * 0.9, (640, 480), R,
                                           T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
                                           alpha=0.0)
    return stereo.StereoCalibration(
        image_size=(640, 480), K_left=K, dist_left=dist, K_right=K2, dist_right=dist * 0.9,
        R_right_left=R, t_right_left=T, rect_left=R1, rect_right=R2, P_left=P1,
        P_right=P2, rms_left=0.21, rms_right=0.23, rms_stereo=0.25)


def test_calibrate_recovers_a_known_rig_from_projected_corners():
    """Exact corners of a board at 12 known poses (plus 0.1 px noise): rig comes back."""
    K, dist, R, T = _synthetic_rig()
    board = stereo.Chessboard(9, 6, square=0.04)
    rng = np.random.default_rng(0)
    detections = []
    for i in range(12):
        rvec = rng.uniform(-0.5, 0.5, 3)
        tvec = np.array([rng.uniform(-0.25, 0.05), rng.uniform(-0.15, 0.0),
                         rng.uniform(0.6, 1.2)])
        # The board in the right camera: x_right = R (R_board x + t_board) + T.
        rvec_r = cv2.Rodrigues(R @ cv2.Rodrigues(rvec)[0])[0]
        tvec_r = R @ tvec + T
        corners = []
        for rv, tv in ((rvec, tvec), (rvec_r, tvec_r)):
            uv, _ = cv2.projectPoints(board.object_points(), rv, tv, K, dist)
            corners.append((uv.reshape(-1, 2) + rng.normal(0, 0.1, (54, 2))).astype(np.float32))
        detections.append(stereo.PairDetection(f"l{i}", f"r{i}", *corners,
                                               image_size=(640, 480)))
    calib = stereo.calibrate_stereo(detections, board)
    assert calib.rms_stereo < 0.2
    assert calib.baseline == pytest.approx(np.linalg.norm(T), rel=0.01)
    np.testing.assert_allclose(calib.t_right_left, T, atol=0.001)
    np.testing.assert_allclose(calib.K_left, K, rtol=0.01, atol=2.0)
    angle = np.linalg.norm(cv2.Rodrigues(calib.R_right_left @ R.T)[0])
    assert np.degrees(angle) < 0.2
    # Keeping the per-camera intrinsics fixed can only fit the pair worse.
    fixed = stereo.calibrate_stereo(detections, board, fix_intrinsics=True)
    assert fixed.rms_stereo >= calib.rms_stereo - 1e-9
    assert fixed.rms_left == calib.rms_left


def _board_views(rng, targets, noise=0.2):
    """Noisy corners of a 9x6 board (4 cm squares) centred at each target pixel of the
    synthetic rig's left camera, randomly tilted, 0.55-0.8 m away, seen whole by both
    cameras."""
    K, dist, R, T = _synthetic_rig()
    board = stereo.Chessboard(9, 6, square=0.04)
    centre = np.array([4 * 0.04, 2.5 * 0.04, 0.0])
    views = []
    for target in targets:
        for _ in range(200):
            R_board = cv2.Rodrigues(rng.uniform(-0.4, 0.4, 3))[0]
            t_board = rng.uniform(0.55, 0.8) * np.linalg.solve(K, [*target, 1.0]) \
                - R_board @ centre
            corners = [cv2.projectPoints(board.object_points(), cv2.Rodrigues(Rb)[0], tb, K,
                                         dist)[0].reshape(-1, 2)
                       for Rb, tb in ((R_board, t_board), (R @ R_board, R @ t_board + T))]
            if all(((c >= 3) & (c <= [636, 476])).all() for c in corners):
                break
        else:
            raise AssertionError(f"no board pose centred at {target} is seen whole")
        views.append(stereo.PairDetection(
            "l", "r", *[(c + rng.normal(0, noise, c.shape)).astype(np.float32)
                        for c in corners], image_size=(640, 480)))
    return board, views


def test_ray_sigma_predicts_the_error_of_a_known_rig():
    """Against the true lens, with independent corner noise: the error at the point
    ``ray_sigma`` calls worst is never much above what it predicts (RMS ratio over seeds
    below 2; above 0.3 where the boards cover the view), and boards spread over the
    image determine the view far better than boards at its centre."""
    K, dist, _, _ = _synthetic_rig()
    spread = [(u, v) for u in (200, 320, 440) for v in (150, 240, 330)]
    sigmas = {}
    for name, targets in (("spread", spread), ("centre", [(320, 240)] * 9)):
        ratios, sigmas[name] = [], []
        for seed in range(5):
            board, views = _board_views(np.random.default_rng(seed), targets)
            calib = stereo.calibrate_stereo(views, board)
            u, v = calib.ray_sigma_at[0]
            ray = cv2.undistortPoints(np.array([[[u, v]]]), calib.K_left,
                                      calib.dist_left).reshape(2)
            truth = cv2.projectPoints(np.array([[*ray, 1.0]]), np.zeros(3), np.zeros(3), K,
                                      dist)[0].reshape(2)
            ratios.append(np.linalg.norm(truth - [u, v]) / calib.ray_sigma[0])
            sigmas[name].append(calib.ray_sigma[0])
        rms = np.sqrt(np.mean(np.square(ratios)))
        # never an underestimate; where the boards cover the view, close to the error
        assert rms < 2.0 and (name == "centre" or rms > 0.3), (name, ratios)
    assert np.median(sigmas["centre"]) > 5 * np.median(sigmas["spread"])


def test_status_follows_ray_sigma():
    c = _synthetic_calibration()  # built from matrices: ray_sigma unknown
    assert c.ray_sigma is None and c.status == Status.OK
    at = np.zeros((2, 2))
    within = dataclasses.replace(c, ray_sigma=[0.4, 0.9], ray_sigma_at=at)
    assert within.status == Status.OK and within.undetermined_cameras() == []
    beyond = dataclasses.replace(c, ray_sigma=[0.4, 1.2], ray_sigma_at=[[1, 2], [3, 4]])
    assert beyond.status == Status.VIEW_UNDETERMINED and beyond.status.dtype == np.int32
    [(side, sigma, where)] = beyond.undetermined_cameras()
    assert (side, sigma, list(where)) == ("right", 1.2, [3, 4])
    assert stereo.describe_ray_sigma(sigma, where) == \
        "determined only to 1.20 px (1 sigma) near raw pixel (3, 4)"
    # NaN: no pixel of the rectified view lands in the raw image; inf: too few views
    for bad, words in ((np.nan, "lands inside the raw image"), (np.inf, "too few views")):
        broken = dataclasses.replace(c, ray_sigma=[bad, 0.4], ray_sigma_at=[[np.nan] * 2, [1, 2]])
        assert broken.status == Status.VIEW_UNDETERMINED
        [(side, sigma, where)] = broken.undetermined_cameras()
        assert side == "left" and words in stereo.describe_ray_sigma(sigma, where)


def test_chessboard_object_points_and_parse():
    board = stereo.Chessboard.parse("9x6", square=0.025)
    points = board.object_points()
    assert points.shape == (54, 3) and points.dtype == np.float32
    np.testing.assert_allclose(points[1], [0.025, 0, 0])
    np.testing.assert_allclose(points[9], [0, 0.025, 0])
    for text in ("9by6", "9x", "x6", "9x6x2"):
        with pytest.raises(ValueError, match="COLSxROWS"):
            stereo.Chessboard.parse(text)
    with pytest.raises(ValueError, match="rotated"):
        stereo.Chessboard(7, 7)
    with pytest.raises(ValueError, match="positive"):
        stereo.Chessboard(9, 6, square=0.0)
    with pytest.raises(ValueError, match="2x2"):
        stereo.Chessboard(1, 6)


def test_calibration_rejects_vertical_or_unequal_rectification():
    c = _synthetic_calibration()
    fields = {k: getattr(c, k) for k in ("image_size", "K_left", "dist_left", "K_right",
                                         "dist_right", "R_right_left", "t_right_left",
                                         "rect_left", "rect_right", "P_left", "P_right")}
    vertical = fields["P_right"].copy()
    vertical[0, 3], vertical[1, 3] = 0.0, -50.0
    with pytest.raises(ValueError, match="horizontal"):
        stereo.StereoCalibration(**{**fields, "P_right": vertical})
    shifted = fields["P_right"].copy()
    shifted[0, 2] += 10.0
    with pytest.raises(ValueError, match="ZERO_DISPARITY"):
        stereo.StereoCalibration(**{**fields, "P_right": shifted})
    with pytest.raises(ValueError, match="K_left"):
        stereo.StereoCalibration(**{**fields, "K_left": np.eye(2)})
    with pytest.raises(ValueError, match="ray_sigma must have shape"):
        stereo.StereoCalibration(**fields, ray_sigma=np.ones(3))


def test_rectify_bad_input():
    c = _synthetic_calibration()
    image = np.zeros((480, 640), np.uint8)
    with pytest.raises(ValueError, match="640x480"):
        stereo.rectify_pair(image[:, :320], image, c)
    with pytest.raises(ValueError, match="side"):
        stereo.rectify_points(np.zeros((3, 2)), c, side="middle")
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        stereo.rectify_points(np.zeros((3, 3)), c)


# ---------------------------------------------------------------- files

def _assert_same_rig(a, b, *, rms=True, atol=0.0):
    assert a.image_size == b.image_size
    for name in ("K_left", "dist_left", "K_right", "dist_right", "rect_left", "rect_right",
                 "P_left", "P_right", "R_right_left", "t_right_left"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol,
                                   err_msg=name)
    if rms:
        assert (a.rms_left, a.rms_right, a.rms_stereo) == (b.rms_left, b.rms_right,
                                                           b.rms_stereo)


def test_opencv_yaml_round_trip(tmp_path):
    c = _synthetic_calibration()
    path = tmp_path / "calib.yaml"
    stereo.save_stereo_calibration(path, c)
    loaded = stereo.load_stereo_calibration(path)
    _assert_same_rig(c, loaded)
    assert loaded.baseline == c.baseline and loaded.focal == c.focal
    # Plain OpenCV reads the file with the names of its stereo_calib sample.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("M1").mat(), c.K_left)
    np.testing.assert_array_equal(fs.getNode("T").mat().ravel(), c.t_right_left)
    np.testing.assert_array_equal(fs.getNode("Q").mat(), c.Q)
    assert fs.getNode("image_width").real() == 640
    fs.release()
    assert [p.name for p in tmp_path.iterdir()] == ["calib.yaml"]  # no temporary left
    assert loaded.ray_sigma is None  # not known for this rig, not written


def test_yaml_with_bad_matrices_is_one_line(tmp_path):
    path = tmp_path / "calib.yaml"
    stereo.save_stereo_calibration(path, _synthetic_calibration())
    text = path.read_text()
    for entry, old, new, match in (
            ("T", "rows: 3", "rows: .inf", "rows and cols must be whole numbers"),
            ("M1", "cols: 3", "cols: 2.5", "rows and cols must be whole numbers"),
            ("D1", "rows: 1", "rows: 0", "1 row (1x5) or 1 column (5x1)"),
            ("M1", "data: [ 600.", "data: [ 0.", "not a camera matrix"),  # accepted before
            ("R1", "data: [ ", "data: [ 4", "not a rotation")):  # its first entry 40.99
        at = text.index(f"\n{entry}: ")
        path.write_text(text[:at] + text[at:].replace(old, new, 1))
        with pytest.raises(ValueError) as e:
            stereo.load_stereo_calibration(path)
        message = str(e.value)
        assert match in message and entry in message and "\n" not in message, message


def test_ray_sigma_survives_the_yaml_file(calib, tmp_path):
    path = tmp_path / "calib.yaml"
    stereo.save_stereo_calibration(path, calib)
    loaded = stereo.load_stereo_calibration(path)
    np.testing.assert_array_equal(loaded.ray_sigma, calib.ray_sigma)
    np.testing.assert_array_equal(loaded.ray_sigma_at, calib.ray_sigma_at)
    assert loaded.status == calib.status == Status.VIEW_UNDETERMINED
    text = path.read_text()
    path.write_text(text[:text.index("ray_sigma_at")])  # one of the two entries only
    with pytest.raises(ValueError, match="missing 'ray_sigma_at'"):
        stereo.load_stereo_calibration(path)
    # a view calibrate_stereo could not determine (NaN: outside the raw image; inf: too
    # few views) is written so and read back so, still undetermined
    for bad in (np.nan, np.inf):
        broken = dataclasses.replace(calib, ray_sigma=[bad, 0.4],
                                     ray_sigma_at=[[np.nan] * 2, [1, 2]])
        stereo.save_stereo_calibration(path, broken)
        loaded = stereo.load_stereo_calibration(path)
        np.testing.assert_array_equal(loaded.ray_sigma, broken.ray_sigma)
        assert loaded.status == Status.VIEW_UNDETERMINED
    stereo.save_stereo_calibration(path, dataclasses.replace(calib, ray_sigma=[-1.0, 0.4]))
    with pytest.raises(ValueError, match="ray_sigma must be non-negative"):
        stereo.load_stereo_calibration(path)


def test_ros_camera_info_round_trip(tmp_path):
    c = _synthetic_calibration()
    left, right = tmp_path / "left.yaml", tmp_path / "right.yaml"
    stereo.save_ros_camera_info(c, left, right, right_name="stereo/right")
    text = right.read_text()
    assert "camera_name: stereo/right" in text and "distortion_model: plumb_bob" in text
    loaded = stereo.load_ros_camera_info(left, right)
    _assert_same_rig(c, loaded, rms=False, atol=1e-12)
    assert np.isnan(loaded.rms_stereo)
    # The ROS files alone rebuild the rig; rectifying with either gives the same image.
    image = (np.indices((480, 640)).sum(0) % 255).astype(np.uint8)
    np.testing.assert_array_equal(stereo.rectify_pair(image, image, c)[1],
                                  stereo.rectify_pair(image, image, loaded)[1])
    with pytest.raises(ValueError, match="load_ros_camera_info"):
        stereo.load_stereo_calibration(left)
    at = text.index("rectification_matrix:")  # its first entry 40.99: not a rotation
    right.write_text(text[:at] + text[at:].replace("data: [", "data: [4", 1))
    with pytest.raises(ValueError, match="rectification_matrix is not a rotation"):
        stereo.load_ros_camera_info(left, right)


def test_reads_ros_file_in_the_ros_tools_layout(tmp_path):
    """A hand-written file laid out as ROS's camera_calibration writes it."""
    c = _synthetic_calibration()

    def block(name, m):
        return (f"{name}:\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  data: ["
                + ", ".join(f"{v:.12f}" for v in m.ravel()) + "]\n")

    for side, K, D, R, P in (("left", c.K_left, c.dist_left, c.rect_left, c.P_left),
                             ("right", c.K_right, c.dist_right, c.rect_right, c.P_right)):
        (tmp_path / f"{side}.yaml").write_text(
            "image_width: 640\nimage_height: 480\n"
            f"camera_name: narrow_stereo/{side}\n" + block("camera_matrix", K)
            + "distortion_model: plumb_bob\n" + block("distortion_coefficients", D[None])
            + block("rectification_matrix", R) + block("projection_matrix", P))
    loaded = stereo.load_ros_camera_info(tmp_path / "left.yaml", tmp_path / "right.yaml")
    _assert_same_rig(c, loaded, rms=False, atol=1e-9)
    with pytest.raises(ValueError, match="right camera's file second"):
        stereo.load_ros_camera_info(tmp_path / "left.yaml", tmp_path / "left.yaml")


@pytest.mark.parametrize("text, match", [
    ("image_width: 640\nimage_height: 480\n", "missing 'M1'"),
    ("this is not: [yaml\n", "cannot parse"),
    ("- 1\n- 2\n", "YAML map"),
])
def test_load_stereo_calibration_bad_files(tmp_path, text, match):
    path = tmp_path / "calib.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        stereo.load_stereo_calibration(path)


def test_load_stereo_calibration_bad_entries(tmp_path):
    c = _synthetic_calibration()
    path = tmp_path / "calib.yaml"
    stereo.save_stereo_calibration(path, c)
    good = path.read_text()
    path.write_text(good.replace("image_width: 640", "image_width: -640"))
    with pytest.raises(ValueError, match="image_width"):
        stereo.load_stereo_calibration(path)
    path.write_text(good.replace("rows: 1\n   cols: 5", "rows: 1\n   cols: 4", 1))
    with pytest.raises(ValueError, match="D1"):
        stereo.load_stereo_calibration(path)
    with pytest.raises(FileNotFoundError, match="stereo calibration"):
        stereo.load_stereo_calibration(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match=r"\*\.yaml"):
        stereo.save_stereo_calibration(tmp_path / "calib.txt", c)


# ---------------------------------------------------------------- detection bad input

def test_detection_bad_input(tmp_path):
    with pytest.raises(ValueError, match="2 left images but 1 right"):
        stereo.detect_chessboard_pairs(["a.png", "b.png"], ["c.png"], BOARD)
    with pytest.raises(ValueError, match="no image pairs"):
        stereo.detect_chessboard_pairs([], [], BOARD)
    garbage = tmp_path / "broken.jpg"
    garbage.write_bytes(b"not a jpeg")
    blank = np.full((480, 640), 128, np.uint8)
    small = np.zeros((240, 320), np.uint8)
    found = stereo.detect_chessboard_pairs(
        [garbage, tmp_path / "missing.jpg", blank, blank],
        [garbage, blank, small, blank], BOARD)
    assert "left image unreadable" in found[0].reason
    assert "right image unreadable" in found[0].reason
    assert "not found" in found[1].reason
    assert "320x240" in found[2].reason
    assert "no 9x6 chessboard found in left and right image" == found[3].reason
    assert not any(d.ok for d in found)
    with pytest.raises(ValueError, match="only 0 of 4 image pairs"):
        stereo.calibrate_stereo(found, BOARD)
    with pytest.raises(ValueError, match="uint8"):
        stereo.find_chessboard(blank.astype(np.float32), BOARD)


def test_a_corner_window_larger_than_the_image_is_refused(board_dir):
    left, _ = _pairs(board_dir)
    image = cv2.imread(str(left[0]), cv2.IMREAD_GRAYSCALE)  # 640x480
    with pytest.raises(ValueError, match=r"238 px does not fit a 640x480 image \(at most 237\)"):
        stereo.find_chessboard(image, BOARD, subpix_window=238)
    assert stereo.find_chessboard(image, BOARD, subpix_window=237) is not None


def test_detection_refuses_a_view_cut_short(board_dir, tmp_path):
    """OpenCV decodes a truncated JPEG with its missing rows grey: the view is refused
    as unreadable, not searched for a board in half an image."""
    left, right = _pairs(board_dir)
    data = left[0].read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) * 2 // 3])
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")  # OpenCV 5's imdecode asserts on an empty buffer
    found = stereo.detect_chessboard_pairs([cut, left[0], empty], [right[0]] * 3, BOARD)
    assert "left image unreadable (cut short or corrupt" in found[0].reason, found[0].reason
    assert not found[0].ok and found[1].ok
    assert "0 bytes" in found[2].reason and not found[2].ok


def test_too_few_boards(detections):
    with pytest.raises(ValueError, match="only 4 of 4 .* need at least 5"):
        stereo.calibrate_stereo(detections[:4], BOARD)
    # Zhang's method needs three views whatever min_pairs says.
    with pytest.raises(ValueError, match="need at least 3"):
        stereo.calibrate_stereo(detections[:2], BOARD, min_pairs=1)


def test_mismatched_image_sizes_between_pairs(board_dir, detections):
    lefts, rights = _pairs(board_dir)
    left = cv2.imread(str(lefts[1]), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(rights[1]), cv2.IMREAD_GRAYSCALE)
    half = [cv2.resize(im, (320, 240)) for im in (left, right)]
    found = stereo.detect_chessboard_pairs([lefts[0], half[0]], [rights[0], half[1]], BOARD)
    assert found[0].ok and "the first usable pair 640x480" in found[1].reason


# ---------------------------------------------------------------- CLI

def _cli(capsys, *argv):
    code = main(["calibrate-stereo", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_calibrates_the_real_set(board_dir, calib, tmp_path, capsys):
    out_file = tmp_path / "calib.yaml"
    code, out, err = _cli(capsys, board_dir / "left" / "*.jpg", board_dir / "right" / "*.jpg",
                          "--board", "9x6", "--square", "1", "--out", out_file,
                          "--ros-out", tmp_path / "ros")
    assert code == 0, err
    assert out.count("  ok") == 13
    assert f"stereo {calib.rms_stereo:.3f} px" in out
    assert f"{calib.baseline:.4f} m" in out
    assert f"determined to {calib.ray_sigma[0]:.2f} px (left)" in out
    # the left camera's corners are undetermined: a warning naming where, file still written
    assert err.count("warning:") == 1 + (calib.ray_sigma[1] > stereo.RAY_SIGMA_WARNING)
    assert "warning: the left camera's rectified view is determined only to" in err
    assert "may have moved" not in err
    _assert_same_rig(stereo.load_stereo_calibration(out_file), calib, atol=1e-12)
    _assert_same_rig(stereo.load_ros_camera_info(tmp_path / "ros" / "left.yaml",
                                                 tmp_path / "ros" / "right.yaml"),
                     calib, rms=False, atol=1e-9)


def test_cli_warns_of_a_pair_whose_board_moved(board_dir, tmp_path, capsys):
    lefts, rights = _desynchronised_set(board_dir, tmp_path)
    out_file = tmp_path / "calib.yaml"
    code, out, err = _cli(capsys, tmp_path / "left" / "*.jpg", tmp_path / "right" / "*.jpg",
                          "--board", "9x6", "--square", "1", "--out", out_file)
    assert code == 0 and out_file.exists()
    lines = [line for line in err.splitlines() if "may have moved" in line]
    assert len(lines) == 1 and f"pair {lefts[4].name} fits 1." in lines[0]


def _assert_one_line_error(code, err, match, out_file):
    assert code == 2
    lines = err.strip().splitlines()
    assert lines[-1].startswith("jaxfuse calibrate-stereo: error:") and match in lines[-1]
    assert "Traceback" not in err
    assert not out_file.exists()


def test_cli_too_few_boards(board_dir, tmp_path, capsys):
    out_file = tmp_path / "calib.yaml"
    code, out, err = _cli(capsys, board_dir / "left" / "left0[1-3].jpg",
                          board_dir / "right" / "right0[1-3].jpg", "--board", "9x6",
                          "--square", "0.025", "--out", out_file)
    _assert_one_line_error(code, err, "only 3 of 3 image pairs", out_file)
    assert out.count("  ok") == 3


def test_cli_wrong_board_size_reports_rejections(board_dir, tmp_path, capsys):
    out_file = tmp_path / "calib.yaml"
    code, out, err = _cli(capsys, board_dir / "left" / "left0[1-2].jpg",
                          board_dir / "right" / "right0[1-2].jpg", "--board", "10x7",
                          "--square", "0.025", "--out", out_file)
    _assert_one_line_error(code, err, "no 10x7 chessboard found", out_file)
    assert out.count("rejected: no 10x7 chessboard") == 2


def test_cli_unreadable_images(tmp_path, capsys):
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        for i in range(6):
            (tmp_path / side / f"{side}{i}.jpg").write_bytes(b"\x00broken")
    out_file = tmp_path / "calib.yaml"
    code, out, err = _cli(capsys, tmp_path / "left" / "*.jpg", tmp_path / "right" / "*.jpg",
                          "--board", "9x6", "--square", "0.025", "--out", out_file)
    _assert_one_line_error(code, err, "unreadable", out_file)


def test_cli_mismatched_counts_and_globs(board_dir, tmp_path, capsys):
    out_file = tmp_path / "calib.yaml"
    common = ("--board", "9x6", "--square", "0.025", "--out", out_file)
    code, _, err = _cli(capsys, board_dir / "left" / "*.jpg",
                        board_dir / "right" / "right0*.jpg", *common)
    _assert_one_line_error(code, err, "13 left images but 9 right images", out_file)
    code, _, err = _cli(capsys, board_dir / "left" / "*.png", board_dir / "right" / "*.jpg",
                        *common)
    _assert_one_line_error(code, err, "no left images match", out_file)
    code, _, err = _cli(capsys, *sorted((board_dir / "left").glob("*.jpg"))[:3], *common)
    _assert_one_line_error(code, err, "quote the patterns", out_file)
    code, _, err = _cli(capsys, "l/*.jpg", "r/*.jpg", "--board", "9x6", "--square", "1",
                        "--out", tmp_path / "calib.txt")
    _assert_one_line_error(code, err, "*.yaml", tmp_path / "calib.txt")
    (tmp_path / "afile").write_text("")  # the calibration was written, then this failed
    code, _, err = _cli(capsys, "l/*.jpg", "r/*.jpg", *common, "--ros-out", tmp_path / "afile")
    _assert_one_line_error(code, err, "--ros-out", out_file)

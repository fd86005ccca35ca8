"""OpenCalib calibration JSON and sample folder: real data, round trip, bad input."""

import json
import shutil

import cv2
import numpy as np
import pytest

from jaxfuse.io import (load_opencalib, read_opencalib_extrinsic, read_opencalib_intrinsic,
                        write_opencalib_extrinsic)


@pytest.fixture(scope="module")
def auto_calib(shared_path):
    return shared_path("opencalib/auto_calib", "OpenCalib sample")


def _brown_conrady(xn, dist):
    """numpy reference of OpenCV's 5-coefficient model on normalised coordinates."""
    k1, k2, p1, p2, k3 = dist
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    return np.c_[x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                 y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y]


def test_real_folder_loads_and_projects(auto_calib):
    frame = load_opencalib(auto_calib)
    assert frame.points.shape == (85_546, 3) and frame.ring.shape == (85_546,)
    assert frame.image.shape == (1200, 1920, 3) and frame.image_size == (1920, 1200)
    assert frame.K[0, 0] == pytest.approx(2117.31) and frame.K[1, 2] == pytest.approx(656.457)
    np.testing.assert_allclose(frame.dist,
                               [-0.102933, -0.040925, 0.00057951, -0.00419933, 0.429959])
    assert frame.T_cam_lidar[2, 0] == pytest.approx(0.999905)  # lidar x = camera forward

    T = frame.T_cam_lidar
    cam = frame.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    front = cam[:, 2] > 0.5
    uv_cv, _ = cv2.projectPoints(cam[front], np.zeros(3), np.zeros(3), frame.K, frame.dist)
    uv_cv = uv_cv[:, 0]
    xn = _brown_conrady(cam[front, :2] / cam[front, 2:], frame.dist)
    uv_np = xn * [frame.K[0, 0], frame.K[1, 1]] + frame.K[:2, 2]
    np.testing.assert_allclose(uv_np, uv_cv, atol=1e-6 * np.abs(uv_cv).max())
    w, h = frame.image_size
    inside = (uv_cv[:, 0] >= 0) & (uv_cv[:, 0] < w) & (uv_cv[:, 1] >= 0) & (uv_cv[:, 1] < h)
    # About 10,500 of the 85,546 points fall into the 1920x1200 image (10,523 measured).
    assert 9_500 <= inside.sum() <= 11_500, inside.sum()
    # Every ring that crosses the field of view shows up in the image.
    assert np.unique(frame.ring[front][inside]).size >= 30


def test_extrinsic_round_trip(auto_calib, tmp_path):
    src = next(auto_calib.glob("*-extrinsic.json"))
    T = read_opencalib_extrinsic(src)
    T_new = T.copy()
    T_new[:3, 3] += [0.01, -0.02, 0.03]
    out = tmp_path / "refined-extrinsic.json"
    write_opencalib_extrinsic(out, T_new, src)
    np.testing.assert_array_equal(read_opencalib_extrinsic(out), T_new)
    before, after = json.loads(src.read_text()), json.loads(out.read_text())
    assert before.keys() == after.keys()
    (key,) = before
    assert before[key]["sensor_name"] == after[key]["sensor_name"]
    assert after[key]["param"]["time_lag"] == before[key]["param"]["time_lag"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["refined-extrinsic.json"]


def _intrinsic(tmp_path, drop=None):
    param = {"img_dist_w": 640, "img_dist_h": 480,
             "cam_K": {"data": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]},
             "cam_dist": {"data": [[0.1, -0.01, 0.0, 0.0]]}}
    param.pop(drop, None)
    path = tmp_path / "cam-intrinsic.json"
    path.write_text(json.dumps({"cam-intrinsic": {"param": param}}))
    return path


def _error(fn, path, match, exc=ValueError):
    with pytest.raises(exc) as e:
        fn(path)
    message = str(e.value)
    assert "\n" not in message and path.name in message and match in message, message


def test_intrinsic_synthetic_and_missing_keys(tmp_path):
    K, dist, size = read_opencalib_intrinsic(_intrinsic(tmp_path))
    assert size == (640, 480) and K[0, 2] == 320
    np.testing.assert_array_equal(dist, [0.1, -0.01, 0, 0, 0])  # 4 coefficients padded
    for key in ("cam_K", "cam_dist", "img_dist_w"):
        _error(read_opencalib_intrinsic, _intrinsic(tmp_path, drop=key), key)
    bad = tmp_path / "bad-intrinsic.json"
    bad.write_text("{not json")
    _error(read_opencalib_intrinsic, bad, "not valid JSON")
    doc = json.loads(_intrinsic(tmp_path).read_text())
    K = doc["cam-intrinsic"]["param"]["cam_K"]["data"]
    doc["cam-intrinsic"]["param"]["cam_K"]["data"] = np.transpose(K).tolist()
    bad.write_text(json.dumps(doc))  # ran 4 stages on 0-2 points before
    _error(read_opencalib_intrinsic, bad, "cam_K is not a camera matrix")
    doc["cam-intrinsic"]["param"]["cam_K"]["data"] = [[500, 2, 320], [0, 500, 240], [0, 0, 1]]
    bad.write_text(json.dumps(doc))  # PinholeCamera's own message, without the file, came later
    _error(read_opencalib_intrinsic, bad, "bad-intrinsic.json: cam_K has a skew term (2)")
    doc["cam-intrinsic"]["param"]["cam_K"]["data"] = [[1000, 0, 640], [0, 1000, 480], [0, 0, 2]]
    bad.write_text(json.dumps(doc))  # a K scaled as a whole is the same camera
    np.testing.assert_array_equal(read_opencalib_intrinsic(bad)[0], K)
    bad.write_text("[" * 100_000)  # nested past Python's recursion limit
    _error(read_opencalib_intrinsic, bad, "not valid JSON")
    doc = json.loads(_intrinsic(tmp_path).read_text())
    doc["cam-intrinsic"]["param"]["img_dist_w"] = float("inf")  # json writes Infinity
    bad.write_text(json.dumps(doc))
    _error(read_opencalib_intrinsic, bad, "'param.img_dist_w' is not an integer")
    _error(read_opencalib_intrinsic, tmp_path / "gone.json", "not found", FileNotFoundError)


def test_extrinsic_bad_input(tmp_path):
    path = tmp_path / "l-to-c-extrinsic.json"
    path.write_text(json.dumps({"l-to-c-extrinsic": {"param": {"time_lag": 0}}}))
    _error(read_opencalib_extrinsic, path, "sensor_calib")
    path.write_text(json.dumps({"l-to-c-extrinsic": {"param": {"sensor_calib": {
        "data": np.diag([2.0, 2.0, 2.0, 1.0]).tolist()}}}}))
    _error(read_opencalib_extrinsic, path, "sensor_calib.data' is not a rotation")
    bottom = np.eye(4)
    bottom[3, 2] = 1.0
    path.write_text(json.dumps({"l-to-c-extrinsic": {"param": {"sensor_calib": {
        "data": bottom.tolist()}}}}))
    _error(read_opencalib_extrinsic, path, "last row of 'param.sensor_calib.data'")
    path.write_text(json.dumps({"l-to-c-extrinsic": {"param": {"sensor_calib": {
        "data": np.eye(3).tolist()}}}}))
    _error(read_opencalib_extrinsic, path, "expected (4, 4)")


def test_folder_bad_input(auto_calib, tmp_path):
    folder = tmp_path / "sample"
    shutil.copytree(auto_calib, folder, ignore=shutil.ignore_patterns("*.pcd", "*.png"))
    with pytest.raises(ValueError, match=r"exactly one point cloud.*found 0"):
        load_opencalib(folder)
    (folder / "calib.pcd").write_bytes((auto_calib / "calib.pcd").read_bytes()[:2000])
    (folder / "calib.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    _error(load_opencalib, folder, "calib.png", ValueError)  # undecodable image
    shutil.copy(auto_calib / "calib.png", folder / "calib.png")
    with pytest.raises(ValueError, match=r"calib\.pcd.*truncated"):  # truncated PCD
        load_opencalib(folder)


def _sample_with_intrinsic(auto_calib, tmp_path, edit):
    folder = tmp_path / "sample"
    folder.mkdir()
    for f in auto_calib.iterdir():
        if not f.name.endswith("-intrinsic.json"):
            (folder / f.name).symlink_to(f)
    src = next(auto_calib.glob("*-intrinsic.json"))
    doc = json.loads(src.read_text())
    edit(next(iter(doc.values()))["param"])
    (folder / src.name).write_text(json.dumps(doc))
    return folder


def test_stated_image_size_may_differ_where_k_fits_the_image(auto_calib, tmp_path, capsys):
    """OpenCalib's manual_calib sample states img_dist_w/h 1920x1080 for a 1920x1200
    image; its tools use K and the distortion only: loaded, with one warning (a command
    prints it as one line, not Python's two with the source line)."""
    from jaxfuse.cli import main

    def shorter(param):
        param["img_dist_h"] = 1080

    folder = _sample_with_intrinsic(auto_calib, tmp_path, shorter)
    with pytest.warns(UserWarning, match="1920x1080 but calib.png is 1920x1200"):
        frame = load_opencalib(folder)
    assert frame.image_size == (1920, 1200)
    np.testing.assert_array_equal(frame.K, load_opencalib(auto_calib).K)
    assert main(["colorize", str(folder), "--out", str(tmp_path / "c.pcd")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxfuse colorize: warning: ") and \
        "1920x1080 but calib.png is 1920x1200" in err[0], err


def test_k_that_cannot_belong_to_the_image_is_refused(auto_calib, tmp_path):
    def off_image(param):
        param["cam_K"]["data"][0][2] = 2500.0  # cx beyond the 1920 px width

    _error(load_opencalib, _sample_with_intrinsic(auto_calib, tmp_path, off_image),
           "outside the 1920x1200 image")

    def not_finite(param):
        param["cam_K"]["data"][1][1] = float("nan")

    folder = tmp_path / "nan"
    folder.mkdir()
    with pytest.raises(ValueError, match="'param.cam_K.data' holds NaN or infinite values"):
        load_opencalib(_sample_with_intrinsic(auto_calib, folder, not_finite))

    def distortion_not_finite(param):  # was "has 5 values, expected 5 ... or 4"
        param["cam_dist"]["data"][0][0] = float("nan")

    folder = tmp_path / "nan_dist"
    folder.mkdir()
    with pytest.raises(ValueError, match="'param.cam_dist.data' holds NaN or infinite values"):
        load_opencalib(_sample_with_intrinsic(auto_calib, folder, distortion_not_finite))

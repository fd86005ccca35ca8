"""Planar scan files (text, .npz) and rigid-transform YAML files, for `correct` users."""

import cv2
import numpy as np
import pytest

from jaxfuse.io import read_planar_scan, read_transform_yaml

T_EXAMPLE = np.array([[0.0, -1.0, 0.0, 0.10],
                      [0.0, 0.0, -1.0, -0.05],
                      [1.0, 0.0, 0.0, -0.20],
                      [0.0, 0.0, 0.0, 1.0]])


# ---------------------------------------------------------------- planar scans

def test_text_scan(tmp_path):
    path = tmp_path / "scan.txt"
    path.write_text("# angle [rad]  range [m]\n"
                    "-0.7854  3.215\n"
                    "\n"
                    "-0.7767,3.198   # comma separated\n"
                    "\t-0.7679\tinf\n"
                    "-0.7592 nan\n"
                    "-0.7505 0\n"
                    "-0.7418 -1\n"
                    "1e-1 2.5e1\n")
    angles, ranges = read_planar_scan(path)
    assert angles.dtype == ranges.dtype == np.float32
    np.testing.assert_allclose(angles, [-0.7854, -0.7767, -0.7679, -0.7592, -0.7505,
                                        -0.7418, 0.1], rtol=1e-6)
    assert np.isfinite(ranges).tolist() == [True, True, False, False, False, False, True]
    np.testing.assert_allclose(ranges[[0, 1, 6]], [3.215, 3.198, 25.0], rtol=1e-6)


def test_ranges_beyond_any_lidar_are_left_out_with_a_warning(tmp_path):
    """A range of 1e6 m was a valid return (the correction then found too few pairs, with
    no word about why); now it is NaN, as no return, and counted."""
    path = tmp_path / "scan.txt"
    path.write_text("-0.1 3.2\n0.0 1e6\n0.1 999\n0.2 1000.5\n")
    with pytest.warns(UserWarning, match="2 of 4 ranges lie beyond 1000 m"):
        _, ranges = read_planar_scan(path)
    assert np.isfinite(ranges).tolist() == [True, False, True, False]


def test_npz_scan_matches_text(tmp_path):
    rng = np.random.default_rng(0)
    angles = np.sort(rng.uniform(-np.pi, np.pi, 50))
    ranges = rng.uniform(0.5, 30.0, 50)
    ranges[[3, 7]] = [np.inf, 0.0]
    np.savez(tmp_path / "scan.npz", angles=angles, ranges=ranges)
    (tmp_path / "scan.txt").write_text(
        "".join(f"{float(a)!r} {float(r)!r}\n" for a, r in zip(angles, ranges)))
    from_npz = read_planar_scan(tmp_path / "scan.npz")
    from_text = read_planar_scan(tmp_path / "scan.txt")
    for a, b in zip(from_npz, from_text):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(from_npz[0], angles.astype(np.float32))
    assert np.isnan(from_npz[1][[3, 7]]).all() and np.isfinite(from_npz[1]).sum() == 48
    # An integer range array is fine too.
    np.savez(tmp_path / "int.npz", angles=np.zeros(3), ranges=np.array([1, 2, 3]))
    np.testing.assert_array_equal(read_planar_scan(tmp_path / "int.npz")[1], [1, 2, 3])


@pytest.mark.parametrize("text, match", [
    ("0.1 2.0 7\n", r"scan.txt:1: expected 'angle range'"),
    ("0.1 2.0\n0.2\n", r"scan.txt:2: expected 'angle range'"),
    ("0.1 far\n", "not two numbers"),
    ("# only a comment\n\n", "no points"),
    ("nan 2.0\n", "not finite"),
    ("-45 2.0\n45 2.1\n", "degrees"),
])
def test_text_scan_errors(tmp_path, text, match):
    path = tmp_path / "scan.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_planar_scan(path)


def test_scan_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="planar scan file"):
        read_planar_scan(tmp_path / "missing.txt")
    np.savez(tmp_path / "keys.npz", angle=np.zeros(3), ranges=np.ones(3))
    with pytest.raises(ValueError, match="missing array.*angles.*found angle, ranges"):
        read_planar_scan(tmp_path / "keys.npz")
    np.savez(tmp_path / "obj.npz", angles=np.array([0.0, "a"], object), ranges=np.ones(2))
    with pytest.raises(ValueError, match=r"obj.npz: 'angles' and 'ranges' must be numeric"):
        read_planar_scan(tmp_path / "obj.npz")  # numpy's pickle message, without the file
    np.savez(tmp_path / "len.npz", angles=np.zeros(3), ranges=np.ones(4))
    with pytest.raises(ValueError, match="differ in length"):
        read_planar_scan(tmp_path / "len.npz")
    np.savez(tmp_path / "dims.npz", angles=np.zeros((3, 2)), ranges=np.ones(3))
    with pytest.raises(ValueError, match="1-D numeric"):
        read_planar_scan(tmp_path / "dims.npz")
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        read_planar_scan(tmp_path / "broken.npz")
    (tmp_path / "binary.bin").write_bytes(bytes(range(256)))
    with pytest.raises(ValueError, match="not a text scan file"):
        read_planar_scan(tmp_path / "binary.bin")


# ---------------------------------------------------------------- transforms

def _nested(T):
    return "".join(f"  - [{', '.join(repr(float(v)) for v in row)}]\n" for row in T)


def test_transform_nested_rows(tmp_path):
    path = tmp_path / "T.yaml"
    path.write_text("# lidar -> camera\nT_cam_lidar:\n" + _nested(T_EXAMPLE))
    T = read_transform_yaml(path)
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_array_equal(T, T_EXAMPLE)


def test_transform_opencv_filestorage(tmp_path):
    path = tmp_path / "T.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("T_cam_lidar", T_EXAMPLE)
    fs.write("note", "written by OpenCV")
    fs.release()
    np.testing.assert_array_equal(read_transform_yaml(path), T_EXAMPLE)


def test_transform_ros_style_3x4_and_flat_and_other_key(tmp_path):
    data = ", ".join(repr(float(v)) for v in T_EXAMPLE[:3].ravel())
    path = tmp_path / "a.yaml"
    path.write_text(f"T_cam_lidar:\n  rows: 3\n  cols: 4\n  data: [{data}]\n")
    np.testing.assert_array_equal(read_transform_yaml(path), T_EXAMPLE)
    flat = ", ".join(repr(float(v)) for v in T_EXAMPLE.ravel())
    path.write_text(f"lidar_to_camera: [{flat}]\n")  # a single entry may have any name
    np.testing.assert_array_equal(read_transform_yaml(path), T_EXAMPLE)
    path.write_text(f"extrinsic: [{flat}]\nsensor: vlp16\n")
    np.testing.assert_array_equal(read_transform_yaml(path, key="extrinsic"), T_EXAMPLE)


def test_transform_maps_lidar_points_into_the_camera(tmp_path):
    """Lidar +x (forward) lands on camera +z (forward), offset by the translation."""
    path = tmp_path / "T.yaml"
    path.write_text("T_cam_lidar:\n" + _nested(T_EXAMPLE))
    T = read_transform_yaml(path)
    forward = T @ np.array([5.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(forward[:3], [0.10, -0.05, 4.80])


@pytest.mark.parametrize("body, match", [
    ("T_cam_lidar:\n" + _nested(np.vstack([T_EXAMPLE[:3] * 1.1, [0, 0, 0, 1]])),
     "not a rotation"),
    ("T_cam_lidar:\n" + _nested(np.diag([1.0, 1.0, -1.0, 1.0])), "not a rotation"),
    ("T_cam_lidar:\n" + _nested(np.vstack([T_EXAMPLE[:3], [0, 0, 1, 1]])), "last row"),
    ("T_cam_lidar: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n", "has 9 numbers, expected 12"),
    ("T_cam_lidar:\n  - [1, 0, 0]\n  - [0, 1, 0]\n  - [0, 0, 1]\n", "3 rows of 4"),
    ("T_cam_lidar: [1, 0, zero]\n", "list of 12 numbers"),
    ("T_cam_lidar:\n  rows: 4\n  cols: 4\n  data: [1, 0]\n", "has 2 numbers"),
    ("T_cam_lidar:\n  rows: 2\n  cols: 4\n  data: [1, 0]\n", "is 2x4, expected 3x4"),
    ("a: 1\nb: 2\n", "no 'T_cam_lidar' entry \\(found a, b\\)"),
    ("T_cam_lidar: [1, 2\n", "cannot parse"),
])
def test_transform_errors(tmp_path, body, match):
    path = tmp_path / "T.yaml"
    path.write_text(body)
    with pytest.raises(ValueError, match=match):
        read_transform_yaml(path)


def test_transform_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="transform file"):
        read_transform_yaml(tmp_path / "T.yaml")


# ------------------------------------------- which library reads which YAML file

def test_plain_yaml_is_read_by_pyyaml_opencv_files_by_opencv(tmp_path, monkeypatch):
    """A file OpenCV wrote (``%YAML:1.0`` first) goes to cv2.FileStorage, any other to
    PyYAML; each path is checked by making the other library unusable."""
    import yaml

    written = tmp_path / "cv.yaml"
    fs = cv2.FileStorage(str(written), cv2.FILE_STORAGE_WRITE)
    fs.write("T_cam_lidar", T_EXAMPLE)
    fs.release()
    plain = tmp_path / "plain.yaml"  # hand-written, with OpenCV's tag but not its header
    flat = ", ".join(repr(float(v)) for v in T_EXAMPLE.ravel())
    plain.write_text(f"T_cam_lidar: !!opencv-matrix\n  rows: 4\n  cols: 4\n  dt: d\n"
                     f"  data: [{flat}]\n")
    with monkeypatch.context() as m:
        m.setattr(cv2, "FileStorage", None)  # OpenCV unusable: plain files still read
        np.testing.assert_array_equal(read_transform_yaml(plain), T_EXAMPLE)
    with monkeypatch.context() as m:
        m.setattr(yaml, "load", None)  # PyYAML unusable: OpenCV's files still read
        np.testing.assert_array_equal(read_transform_yaml(written), T_EXAMPLE)


def test_yaml_that_filestorage_could_not_read(tmp_path):
    """Anchors and aliases (FileStorage refuses them) work; a repeated key, which PyYAML
    alone would silently overwrite, is a one-line error with its line."""
    path = tmp_path / "T.yaml"
    path.write_text("calibrated: &T\n" + _nested(T_EXAMPLE) + "T_cam_lidar: *T\n")
    np.testing.assert_array_equal(read_transform_yaml(path), T_EXAMPLE)
    path.write_text("T_cam_lidar:\n" + _nested(T_EXAMPLE) + "T_cam_lidar: [1, 2]\n")
    with pytest.raises(ValueError) as e:
        read_transform_yaml(path)
    assert "T.yaml: the transform file repeats a key (line 1)" in str(e.value)
    assert "\n" not in str(e.value)
    path.write_text("T_cam_lidar: [1, 2\n")
    with pytest.raises(ValueError) as e:
        read_transform_yaml(path)
    assert "cannot parse the transform file as YAML (line 2:" in str(e.value)
    assert "\n" not in str(e.value)

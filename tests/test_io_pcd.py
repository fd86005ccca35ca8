"""PCD reader/writer and PLY writer: encodings, round trips, real files, bad input."""

import sys
import warnings

import numpy as np
import pytest

from jaxfuse.io import PointCloud, read_pcd, read_ply, write_pcd, write_ply

pypcd4 = pytest.importorskip("pypcd4")


def _cloud(n=40, seed=0):
    """Few distinct values, so that LZF compresses them (pypcd4 silently writes
    ``binary`` when compression does not pay)."""
    rng = np.random.default_rng(seed)
    return (rng.integers(-8, 8, (n, 3)) / 4).astype(np.float32), \
        rng.integers(0, 4, n).astype(np.float32) * 10, rng.integers(0, 16, n).astype(np.uint16)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_reads_pypcd4_files_in_every_encoding(tmp_path, encoding):
    xyz, intensity, ring = _cloud()
    cloud = pypcd4.PointCloud.from_points([xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity, ring],
                                          ("x", "y", "z", "intensity", "ring"),
                                          (*[np.float32] * 4, np.uint16))
    path = tmp_path / f"{encoding}.pcd"
    cloud.save(path, encoding=pypcd4.Encoding(encoding))
    assert f"DATA {encoding}\n".encode() in path.read_bytes()
    pc = read_pcd(path)
    np.testing.assert_allclose(pc.points, xyz, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(pc.intensity, intensity, rtol=1e-6)
    np.testing.assert_array_equal(pc.ring, ring)
    assert pc.ring.dtype == np.int32 and pc.fields["ring"].dtype == np.uint16
    assert pc.shape == (1, 40) and len(pc) == 40


def test_write_pcd_round_trip_and_pypcd4_agrees(tmp_path):
    xyz, intensity, ring = _cloud(seed=1)
    normals = np.random.default_rng(2).normal(size=(len(xyz), 3)).astype(np.float64)
    path = tmp_path / "out.pcd"
    write_pcd(path, xyz, fields={"intensity": intensity, "channel": ring, "normal": normals})
    pc = read_pcd(path)
    np.testing.assert_array_equal(pc.points, xyz)
    np.testing.assert_array_equal(pc.ring, ring)
    np.testing.assert_array_equal(pc.fields["normal"], normals)
    assert pc.fields["normal"].shape == (len(xyz), 3)
    ref = pypcd4.PointCloud.from_path(path).pc_data
    np.testing.assert_array_equal(ref["x"], xyz[:, 0])
    np.testing.assert_array_equal(ref["channel"], ring)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_write_pcd_binary_compressed_round_trip_and_pypcd4_agrees(tmp_path):
    """``compress=True`` writes PCL's LZF ``binary_compressed`` (one block of columns),
    read back by our reader (a multi-count field too) and by pypcd4; bool as uint8."""
    xyz, intensity, ring = _cloud(n=500, seed=3)
    flag = np.arange(len(xyz)) % 3 == 0
    normals = np.random.default_rng(4).normal(size=(len(xyz), 3)).astype(np.float32)
    path = tmp_path / "lzf.pcd"
    write_pcd(path, xyz, fields={"intensity": intensity, "ring": ring, "flag": flag},
              compress=True)
    blob = path.read_bytes()
    assert b"DATA binary_compressed\n" in blob
    assert len(blob) < 500 * (3 * 4 + 4 + 2 + 1)  # the few distinct values compress
    pc = read_pcd(path)
    np.testing.assert_array_equal(pc.points, xyz)
    np.testing.assert_array_equal(pc.intensity, intensity)
    np.testing.assert_array_equal(pc.ring, ring)
    np.testing.assert_array_equal(pc.fields["flag"], flag.astype(np.uint8))
    ref = pypcd4.PointCloud.from_path(path).pc_data
    for axis, values in zip("xyz", xyz.T):
        np.testing.assert_array_equal(ref[axis], values)
    np.testing.assert_array_equal(ref["ring"], ring)
    np.testing.assert_array_equal(ref["flag"], flag.astype(np.uint8))
    write_pcd(tmp_path / "normals.pcd", xyz, fields={"normal": normals}, compress=True)
    np.testing.assert_array_equal(read_pcd(tmp_path / "normals.pcd").fields["normal"], normals)
    write_pcd(tmp_path / "empty.pcd", np.zeros((0, 3), np.float32), compress=True)
    assert len(read_pcd(tmp_path / "empty.pcd")) == 0


def test_organized_cloud_drops_nan_points(tmp_path):
    grid = np.arange(2 * 3 * 3, dtype=np.float32).reshape(6, 3)
    grid[[1, 4]] = np.nan
    body = "\n".join(" ".join(f"{v}" for v in row) for row in grid)
    path = tmp_path / "organized.pcd"
    path.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                    "WIDTH 3\nHEIGHT 2\nPOINTS 6\nDATA ascii\n" + body + "\n")
    pc = read_pcd(path)
    assert pc.shape == (2, 3) and len(pc) == 4
    np.testing.assert_array_equal(pc.index, [0, 2, 3, 5])
    np.testing.assert_array_equal(pc.points, grid[[0, 2, 3, 5]])
    assert pc.ring is None and pc.intensity is None


def test_pcd_colour_is_pcls_packed_rgb_both_ways(tmp_path):
    """Colours go in one packed ``rgb`` float (bytes blue, green, red, 0), the field PCL,
    Open3D and RViz read: pypcd4 decodes ours, and we decode a file pypcd4 wrote with
    its own packing; separate r, g, b fields are shown by none of those tools."""
    xyz, intensity, _ = _cloud(seed=5)
    colors = np.random.default_rng(6).integers(0, 256, (len(xyz), 3)).astype(np.uint8)
    colors[0] = (1, 2, 3)
    path = tmp_path / "rgb.pcd"
    write_pcd(path, xyz, fields={"intensity": intensity}, colors=colors)
    assert b"FIELDS x y z rgb intensity\nSIZE 4 4 4 4 4\nTYPE F F F F F\n" in path.read_bytes()
    ref = pypcd4.PointCloud.from_path(path).pc_data
    np.testing.assert_array_equal(pypcd4.PointCloud.decode_rgb(ref["rgb"]), colors)
    assert ref["rgb"][:1].view(np.uint8).tolist() == [3, 2, 1, 0]
    pc = read_pcd(path)
    np.testing.assert_array_equal(pc.colors, colors)
    np.testing.assert_array_equal(pc.intensity, intensity)
    theirs = tmp_path / "theirs.pcd"
    pypcd4.PointCloud.from_xyzrgb_points(
        np.c_[xyz, pypcd4.PointCloud.encode_rgb(colors)]).save(theirs)
    np.testing.assert_array_equal(read_pcd(theirs).colors, colors)
    write_pcd(path, xyz, colors=colors / 255.0)  # floats in [0, 1], as for PLY
    np.testing.assert_array_equal(read_pcd(path).colors, colors)
    assert read_pcd(theirs).intensity is None and read_pcd(tmp_path / "rgb.pcd").ring is None
    with pytest.raises(ValueError, match=r"colors must have shape \(40, 3\)"):
        write_pcd(path, xyz, colors=colors[:5])
    write_pcd(path, xyz, fields={"rgb": np.zeros(len(xyz), np.uint16)})
    with pytest.raises(ValueError, match="field 'rgb' has 2 bytes a point; a packed colour"):
        read_pcd(path)


def test_write_ply_binary_little_endian(tmp_path):
    xyz, _, _ = _cloud(seed=3)
    colors = np.random.default_rng(4).integers(0, 256, (len(xyz), 3)).astype(np.uint8)
    path = tmp_path / "cloud.ply"
    write_ply(path, xyz, colors)
    blob = path.read_bytes()
    head, body = blob.split(b"end_header\n", 1)
    assert b"format binary_little_endian 1.0" in head
    assert f"element vertex {len(xyz)}".encode() in head
    assert head.count(b"property uchar") == 3
    rec = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                     ("r", "u1"), ("g", "u1"), ("b", "u1")])
    np.testing.assert_array_equal(np.c_[rec["x"], rec["y"], rec["z"]], xyz)
    np.testing.assert_array_equal(np.c_[rec["r"], rec["g"], rec["b"]], colors)
    write_ply(path, xyz)
    assert len(path.read_bytes().split(b"end_header\n", 1)[1]) == 12 * len(xyz)
    inten = np.linspace(0, 1, len(xyz), dtype=np.float32)
    write_ply(path, xyz, colors, intensity=inten)
    head, body = path.read_bytes().split(b"end_header\n", 1)
    assert head.endswith(b"property uchar blue\nproperty float intensity\n")
    rec = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3), ("i", "<f4")])
    np.testing.assert_array_equal(rec["i"], inten)
    with pytest.raises(ValueError, match="intensity"):
        write_ply(path, xyz, intensity=inten[:-1])
    with pytest.raises(ValueError, match="colors"):
        write_ply(path, xyz, colors[:3])


def test_real_opencalib_pcd(data_root):
    pc = read_pcd(data_root / "opencalib" / "auto_calib" / "calib.pcd")
    assert pc.points.shape == (85_546, 3) and pc.points.dtype == np.float32
    assert set(pc.fields) == {"x", "y", "z", "intensity", "ring", "timestamp"}
    np.testing.assert_array_equal(np.unique(pc.ring), np.arange(64))
    assert pc.intensity.shape == (85_546,)
    ref = pypcd4.PointCloud.from_path(data_root / "opencalib" / "auto_calib" / "calib.pcd").pc_data
    np.testing.assert_array_equal(ref["ring"], pc.fields["ring"])
    np.testing.assert_array_equal(ref["z"], pc.points[:, 2])


def test_real_vlp16_pcd(data_root):
    pc = read_pcd(data_root / "velodyne_vlp16" / "1673400472138016708.pcd")
    assert len(pc) == 14_831
    assert pc.ring.min() >= 0 and pc.ring.max() == 15
    # The file numbers channels by elevation: channel c sits at -15 + 2c degrees.
    elev = np.degrees(np.arcsin(pc.points[:, 2] / pc.fields["distance"]))
    for c in np.unique(pc.ring):
        assert np.median(elev[pc.ring == c]) == pytest.approx(-15 + 2 * c, abs=0.05)


def _one_line_error(path, match, exc=ValueError):
    with pytest.raises(exc) as e:
        read_pcd(path)
    message = str(e.value)
    assert "\n" not in message and path.name in message and match in message, message


def _binary_pcd(tmp_path, encoding="binary"):
    path = tmp_path / "good.pcd"
    xyz, intensity, ring = _cloud()
    write_pcd(path, xyz, fields={"intensity": intensity})
    if encoding != "binary":
        path = tmp_path / f"good_{encoding}.pcd"
        cloud = pypcd4.PointCloud.from_path(tmp_path / "good.pcd")
        cloud.save(path, encoding=pypcd4.Encoding(encoding))
    blob = path.read_bytes()
    assert f"DATA {encoding}\n".encode() in blob
    return blob


def test_bad_pcd_files(tmp_path):
    _one_line_error(tmp_path / "missing.pcd", "not found", FileNotFoundError)
    good = _binary_pcd(tmp_path)
    (tmp_path / "short.pcd").write_bytes(good[:-7])
    _one_line_error(tmp_path / "short.pcd", "truncated")
    (tmp_path / "enc.pcd").write_bytes(good.replace(b"DATA binary", b"DATA binary_lz4"))
    _one_line_error(tmp_path / "enc.pcd", "unknown PCD encoding")
    (tmp_path / "junk.pcd").write_bytes(b"\x00\x01garbage" * 100)
    _one_line_error(tmp_path / "junk.pcd", "not a PCD file")
    (tmp_path / "nox.pcd").write_text("FIELDS a y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                      "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3\n")
    _one_line_error(tmp_path / "nox.pcd", "no 'x' field")
    for name, fields, count, match in (("dup", "x y x", "1 1 1", "names field 'x' twice"),
                                       ("wide", "x y z", "2 1 1", "'x' has COUNT above 1")):
        (tmp_path / f"{name}.pcd").write_text(  # numpy's errors, without the file, before
            f"FIELDS {fields}\nSIZE 4 4 4\nTYPE F F F\nCOUNT {count}\nWIDTH 1\nHEIGHT 1\n"
            "POINTS 1\nDATA ascii\n1 2 3 4\n")
        _one_line_error(tmp_path / f"{name}.pcd", match)
    (tmp_path / "asc.pcd").write_text("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                                      "WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n1 2 3\n4 5 6\n")
    _one_line_error(tmp_path / "asc.pcd", "truncated")
    negative = good.replace(b"WIDTH 40", b"WIDTH -40").replace(b"POINTS 40", b"POINTS -40")
    assert negative != good
    (tmp_path / "neg.pcd").write_bytes(negative)  # numpy read a count of -40 as "all"
    _one_line_error(tmp_path / "neg.pcd", "negative WIDTH/HEIGHT/POINTS")
    head = "FIELDS x y z ring\nSIZE 4 4 4 4\nTYPE F F F {}\nCOUNT 1 1 1 {}\nWIDTH 2\nHEIGHT 1\n" \
           "POINTS 2\nDATA ascii\n"
    (tmp_path / "count.pcd").write_text(head.format("U", 2) + "1 2 3 0 1\n4 5 6 1 2\n")
    _one_line_error(tmp_path / "count.pcd", "field 'ring' has COUNT 2")
    (tmp_path / "nan_ring.pcd").write_text(head.format("F", 1) + "1 2 3 nan\n4 5 6 1\n")
    _one_line_error(tmp_path / "nan_ring.pcd", "NaN or infinite laser ids")
    head = head.replace("ring", "intensity").replace("2", "3").format("F", 1)
    (tmp_path / "inf_i.pcd").write_text(head + "1 2 3 inf\n4 5 6 1\n7 8 9 2\n")
    _one_line_error(tmp_path / "inf_i.pcd", "'intensity' holds NaN or infinite values at 1")
    (tmp_path / "hole.pcd").write_text(head + "nan nan nan nan\n4 5 6 1\n7 8 9 2\n")
    np.testing.assert_array_equal(read_pcd(tmp_path / "hole.pcd").intensity, [1, 2])


def test_a_header_that_undercounts_its_points_is_read_with_a_warning(tmp_path):
    """POINTS/WIDTH smaller than the binary data holds: its first POINTS points were read
    without a word; now with a warning that counts the rest. A newline after the data is
    no point and says nothing."""
    good = _binary_pcd(tmp_path)
    less = good.replace(b"WIDTH 40", b"WIDTH 30").replace(b"POINTS 40", b"POINTS 30")
    (tmp_path / "less.pcd").write_bytes(less)
    with pytest.warns(UserWarning, match="holds 10 points more than its header's 30; read 30"):
        assert len(read_pcd(tmp_path / "less.pcd")) == 30
    (tmp_path / "newline.pcd").write_bytes(good + b"\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_pcd(tmp_path / "newline.pcd")) == 40


def test_bad_compressed_pcd(tmp_path):
    good = _binary_pcd(tmp_path, "binary_compressed")
    (tmp_path / "short.pcd").write_bytes(good[:-10])
    _one_line_error(tmp_path / "short.pcd", "truncated")
    head, body = good.split(b"DATA binary_compressed\n", 1)
    corrupt = body[:8] + bytes([255]) * (len(body) - 8)
    (tmp_path / "corrupt.pcd").write_bytes(head + b"DATA binary_compressed\n" + corrupt)
    _one_line_error(tmp_path / "corrupt.pcd", "corrupt")


def test_compressed_multi_count_field_uses_pcl_layout(tmp_path):
    """PCL stores one plane per field, each point's ``count`` values together
    (pypcd4 splits such fields per element; we follow PCL)."""
    lzf = pytest.importorskip("lzf")
    xyz = np.zeros((4, 3), np.float32)
    normal = np.arange(12, dtype=np.float32).reshape(4, 3)
    raw = b"".join(np.ascontiguousarray(a).tobytes() for a in (*xyz.T, normal))
    packed = lzf.compress(raw)
    head = ("FIELDS x y z normal\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 3\nWIDTH 4\nHEIGHT 1\n"
            "POINTS 4\nDATA binary_compressed\n").encode()
    path = tmp_path / "normals.pcd"
    path.write_bytes(head + np.array([len(packed), len(raw)], "<u4").tobytes() + packed)
    np.testing.assert_array_equal(read_pcd(path).fields["normal"], normal)


def test_pointcloud_defaults():
    pc = PointCloud(np.zeros((3, 3), np.float32), {})
    np.testing.assert_array_equal(pc.index, [0, 1, 2])
    assert pc.shape == (1, 3) and pc.ring is None and len(pc) == 3


def test_missing_lzf_is_a_one_line_install_hint(tmp_path, monkeypatch):
    xyz, _, _ = _cloud()
    path = tmp_path / "c.pcd"
    pypcd4.PointCloud.from_xyz_points(xyz).save(path, encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    monkeypatch.setitem(sys.modules, "lzf", None)
    with pytest.raises(ImportError, match=r'c\.pcd: .*pip install "jaxfuse\[io\]"'):
        read_pcd(path)


def test_read_ply_gives_back_what_write_ply_wrote(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    inten = rng.random(50).astype(np.float32)
    write_ply(tmp_path / "c.ply", xyz, colors, intensity=inten)
    v = read_ply(tmp_path / "c.ply")
    assert list(v) == ["x", "y", "z", "red", "green", "blue", "intensity"]
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], axis=1), xyz)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], axis=1), colors)
    np.testing.assert_array_equal(v["intensity"], inten)
    with pytest.raises(FileNotFoundError, match="PLY file not found: .*nowhere.ply"):
        read_ply(tmp_path / "nowhere.ply")  # (as read_pcd: named, not a bare OSError)


@pytest.mark.parametrize("text, said", [
    (b"not a ply", "not a PLY file"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1.0\n",
     "only binary little-endian"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\n"
     b"end_header\n\0\0\0\0", "4 bytes of vertices, expected 2 x 4"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
     b"element face 0\nproperty list uchar int vertex_indices\nend_header\n\0\0\0\0",
     "expected one 'element vertex'")])
def test_read_ply_refuses_what_it_cannot_read_in_one_line(tmp_path, text, said):
    (tmp_path / "bad.ply").write_bytes(text)
    with pytest.raises(ValueError, match=said):
        read_ply(tmp_path / "bad.ply")

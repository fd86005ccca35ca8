"""ROS 1 / ROS 2 bags: message conversion, nearest-stamp frame assembly, drop reports,
missing topics and damaged recordings. The bags are written with rosbags in tmp_path."""

import sys

import cv2
import numpy as np
import pytest

from jaxfuse.io import (RosbagSource, compressed_image_to_numpy, image_to_numpy, match_nearest,
                        pointcloud2_to_numpy)

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from _bags import ros2_writer  # noqa: E402

T0 = 1_700_000_000 * 10**9
MS = 10**6


class Msgs:
    """Builds sensor_msgs for one ROS version."""

    def __init__(self, ros1: bool):
        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
        self.t = self.store.types

    def header(self, stamp, frame="base"):
        Time = self.t["builtin_interfaces/msg/Time"]
        kw = {"seq": 0} if self.ros1 else {}
        time = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
        return self.t["std_msgs/msg/Header"](**kw, stamp=time, frame_id=frame)

    def scan(self, stamp, ranges):
        return self.t["sensor_msgs/msg/LaserScan"](
            header=self.header(stamp, "laser"), angle_min=-1.0, angle_max=1.0,
            angle_increment=0.5, time_increment=0.0, scan_time=0.1, range_min=0.1,
            range_max=20.0, ranges=np.asarray(ranges, np.float32),
            intensities=np.arange(len(ranges), dtype=np.float32))

    def image(self, stamp, rgb, encoding="rgb8", pad=0):
        h, w = rgb.shape[:2]
        data = rgb if encoding == "rgb8" else rgb[:, :, ::-1]
        rows = np.concatenate([data.reshape(h, -1), np.zeros((h, pad), np.uint8)], axis=1)
        return self.t["sensor_msgs/msg/Image"](header=self.header(stamp, "cam"), height=h,
                                               width=w, encoding=encoding, is_bigendian=0,
                                               step=w * 3 + pad, data=rows.reshape(-1))

    def compressed(self, stamp, rgb):
        ok, buf = cv2.imencode(".png", rgb[:, :, ::-1])
        return self.t["sensor_msgs/msg/CompressedImage"](header=self.header(stamp, "cam"),
                                                         format="png", data=buf.reshape(-1))

    def camera_info(self, stamp):
        K = [500.0, 0, 6, 0, 500.0, 4, 0, 0, 1]
        P = [500.0, 0, 6, 0, 0, 500.0, 4, 0, 0, 0, 1, 0]
        vals = dict(D=np.array([0.1, -0.2, 0, 0, 0.01]), K=np.array(K), R=np.eye(3).ravel(),
                    P=np.array(P))
        if not self.ros1:
            vals = {k.lower(): v for k, v in vals.items()}
        roi = self.t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                         width=0, do_rectify=False)
        return self.t["sensor_msgs/msg/CameraInfo"](header=self.header(stamp, "cam"), height=8,
                                                    width=12, distortion_model="plumb_bob",
                                                    binning_x=0, binning_y=0, roi=roi, **vals)

    def cloud(self, stamp, xyz, ring, height=1):
        PF = self.t["sensor_msgs/msg/PointField"]
        fields = [PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
        fields += [PF(name="intensity", offset=12, datatype=7, count=1),
                   PF(name="ring", offset=16, datatype=4, count=1)]
        rec = np.zeros(len(xyz), dtype={"names": ["x", "y", "z", "intensity", "ring"],
                                        "formats": ["<f4"] * 4 + ["<u2"],
                                        "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
        rec["x"], rec["y"], rec["z"] = np.asarray(xyz, np.float32).T
        rec["intensity"], rec["ring"] = 5.0, ring
        width = len(xyz) // height
        return self.t["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp, "lidar"), height=height, width=width, fields=fields,
            is_bigendian=False, point_step=20, row_step=20 * width,
            data=rec.view(np.uint8).reshape(-1), is_dense=False)

    def serialize(self, msg):
        if self.ros1:
            return self.store.serialize_ros1(msg, msg.__msgtype__)
        return self.store.serialize_cdr(msg, msg.__msgtype__)


def write_bag(path, ros1, messages, *, compression=None, chunk_bytes=None):
    """``messages``: list of ``(topic, bag_time_ns, msg)``."""
    m = Msgs(ros1)
    writer = Writer1(path) if ros1 else ros2_writer(path)
    if compression:
        writer.set_compression(getattr(Writer1.CompressionFormat, compression))
    if chunk_bytes:
        writer.chunk_threshold = chunk_bytes
    with writer as w:
        conns = {}
        for topic, t, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=m.store)
            w.write(conns[topic], t, m.serialize(msg))
    return path


def _rgb(i, h=8, w=12):
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _recording(ros1, n=10, missing_images=(3, 7)):
    """Scans at 10 Hz; raw images 5 ms later (two missing); PNG images 20 ms later,
    received 1 s late; one camera_info; point clouds with rings 2 ms earlier."""
    m = Msgs(ros1)
    out = [("/cam/info", T0, m.camera_info(T0))]
    for i in range(n):
        t = T0 + i * 100 * MS
        out.append(("/scan", t, m.scan(t, [1.0 + i, 2.0, np.inf, 0.05, 3.0])))
        if i not in missing_images:
            out.append(("/cam/image", t + 5 * MS, m.image(t + 5 * MS, _rgb(i), "bgr8", pad=4)))
        out.append(("/cam/png", t + 1000 * MS, m.compressed(t + 20 * MS, _rgb(100 + i))))
        xyz = np.c_[np.arange(6.0), np.full(6, i), np.zeros(6)]
        out.append(("/points", t - 2 * MS, m.cloud(t - 2 * MS, xyz, np.arange(6) % 3)))
    return sorted(out, key=lambda x: x[1])


TOPICS = {"scan": "/scan", "image": "/cam/image", "png": "/cam/png", "info": "/cam/info",
          "points": "/points"}


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_frames_assembled_with_drops_reported(tmp_path, ros1):
    bag = write_bag(tmp_path / ("rec.bag" if ros1 else "rec"), ros1, _recording(ros1))
    with RosbagSource(bag, TOPICS, tolerance=0.03) as src:
        assert len(src) == 8
        lines = src.report
        assert lines[0] == "8 of 10 'scan' frames assembled (2 dropped)"
        assert "'image': 2 of 10 frames have no message within 30 ms" in lines[1]
        assert len(lines) == 2 and src.sync.problem is None
        frame = src[3]  # scan 4: frames 3 and 7 lack an image
        assert frame.stamp_ns == T0 + 400 * MS
        scan = frame["scan"]
        np.testing.assert_allclose(scan.angles, [-1.0, -0.5, 0.0, 0.5, 1.0])
        np.testing.assert_array_equal(scan.valid, [True, True, False, False, True])
        assert scan.ranges[0] == 5.0 and np.isnan(scan.ranges[2])
        np.testing.assert_allclose(scan.points[1], [2 * np.cos(-0.5), 2 * np.sin(-0.5)], rtol=1e-6)
        np.testing.assert_array_equal(frame["image"], _rgb(4))  # bgr8 with row padding
        np.testing.assert_array_equal(frame["png"], _rgb(104))
        info = frame["info"]
        assert info.K[0, 0] == 500 and info.D.shape == (5,) and (info.width, info.height) == (12, 8)
        cloud = frame["points"]
        assert cloud.points.shape == (6, 3) and np.all(cloud.points[:, 1] == 4)
        np.testing.assert_array_equal(cloud.ring, [0, 1, 2, 0, 1, 2])
        assert [f.index for f in src] == list(range(8))


def test_bag_clock_pairs_by_receive_time(tmp_path):
    bag = write_bag(tmp_path / "rec.bag", True, _recording(True, missing_images=()))
    # The PNG images reach the recorder 1 s late, after the last scan: by receive time
    # none pairs, by header stamp all do.
    with pytest.raises(ValueError, match="'png': 10 of 10 frames have no message within 30 ms"):
        RosbagSource(bag, {"scan": "/scan", "png": "/cam/png"}, clock="bag", tolerance=0.03)
    with RosbagSource(bag, {"scan": "/scan", "png": "/cam/png"}, tolerance=0.03) as src:
        assert len(src) == 10


def test_missing_topic_and_no_frames(tmp_path):
    bag = write_bag(tmp_path / "rec", False, _recording(False))
    with pytest.raises(ValueError) as e:
        RosbagSource(bag, {"scan": "/scan", "depth": "/cam/depth"})
    message = str(e.value)
    assert "'/cam/depth' ('depth') is not in the bag" in message and "/cam/png (sensor_msgs/msg/"\
        "CompressedImage)" in message and "\n" not in message
    with pytest.raises(ValueError, match=r"no frame could be assembled: 0 of 10 'scan' frames .*"
                                         r"'image': 10 of 10 frames"):
        RosbagSource(bag, {"scan": "/scan", "image": "/cam/image"}, tolerance=0.001)
    with pytest.raises(FileNotFoundError, match="bag not found"):
        RosbagSource(tmp_path / "nope.bag", {"scan": "/scan"})


@pytest.mark.parametrize("compression,chunk_bytes", [(None, None), ("BZ2", 4000),
                                                     ("LZ4", 4000)])
def test_truncated_ros1_bag_keeps_good_frames(tmp_path, compression, chunk_bytes):
    messages = _recording(True, n=60, missing_images=())
    bag = write_bag(tmp_path / "full.bag", True, messages, compression=compression,
                    chunk_bytes=chunk_bytes)
    with RosbagSource(bag, TOPICS) as src:
        assert len(src) == 60
    cut = tmp_path / "cut.bag"
    blob = bag.read_bytes()
    cut.write_bytes(blob[: int(len(blob) * 0.6)])  # index and last messages lost
    with RosbagSource(cut, TOPICS) as src:
        assert 20 < len(src) < 60
        assert "damaged ROS 1 bag" in src.sync.problem and "file ends inside" in src.report[-1]
        np.testing.assert_array_equal(src[5]["image"], _rgb(5))
        assert src[-1]["scan"].stamp_ns == T0 + (len(src) - 1) * 100 * MS


def test_truncated_ros2_bag_is_a_clear_error(tmp_path):
    bag = write_bag(tmp_path / "rec", False, _recording(False))
    db = next(bag.glob("*.db3"))
    db.write_bytes(db.read_bytes()[:5000])
    with pytest.raises(ValueError, match=r"rec\.db3: cannot read ROS 2 sqlite file \(.*malformed"):
        RosbagSource(bag, TOPICS)


def test_match_nearest_against_brute_force():
    rng = np.random.default_rng(0)
    ref = np.sort(rng.integers(0, 10**6, 50))
    other = rng.integers(0, 10**6, 37)
    idx, ok = match_nearest(ref, other, 5000)
    best = np.abs(other[None, :] - ref[:, None]).min(axis=1)
    np.testing.assert_array_equal(np.abs(other[idx] - ref), best)
    np.testing.assert_array_equal(ok, best <= 5000)
    idx, ok = match_nearest(ref, [], 5000)
    assert not ok.any()


def test_image_encodings():
    m = Msgs(False)
    rgb = _rgb(1, 6, 8)
    np.testing.assert_array_equal(image_to_numpy(m.image(0, rgb, "rgb8")), rgb)
    mono = m.t["sensor_msgs/msg/Image"](header=m.header(0), height=2, width=3, encoding="mono16",
                                        is_bigendian=0, step=6,
                                        data=np.arange(6, dtype="<u2").view(np.uint8))
    np.testing.assert_array_equal(image_to_numpy(mono), [[0, 1, 2], [3, 4, 5]])
    # Bayer RGGB of a flat colour demosaics back to that colour (away from borders).
    mosaic = np.zeros((8, 8), np.uint8)
    mosaic[0::2, 0::2], mosaic[1::2, 1::2] = 200, 30  # R, B
    mosaic[0::2, 1::2] = mosaic[1::2, 0::2] = 100  # G
    bayer = m.t["sensor_msgs/msg/Image"](header=m.header(0), height=8, width=8,
                                         encoding="bayer_rggb8", is_bigendian=0, step=8,
                                         data=mosaic.reshape(-1))
    np.testing.assert_array_equal(image_to_numpy(bayer)[3, 3], [200, 100, 30])
    bad = m.t["sensor_msgs/msg/Image"](header=m.header(0), height=2, width=3, encoding="yuv422",
                                       is_bigendian=0, step=6, data=np.zeros(12, np.uint8))
    with pytest.raises(ValueError, match="unsupported image encoding 'yuv422'"):
        image_to_numpy(bad)
    short = m.image(0, rgb, "rgb8")
    short.data = short.data[:-10]
    with pytest.raises(ValueError, match="truncated message"):
        image_to_numpy(short)
    broken = m.compressed(0, rgb)
    broken.data = broken.data[:20]
    with pytest.raises(ValueError, match="cut short or corrupt"):
        compressed_image_to_numpy(broken)
    broken.format, broken.data = "jpeg", np.frombuffer(b"\xff\xd8 not a jpeg", np.uint8)
    with pytest.raises(ValueError, match="cannot be decoded"):
        compressed_image_to_numpy(broken)


def test_organized_pointcloud2_drops_nan():
    m = Msgs(True)
    xyz = np.arange(18, dtype=np.float32).reshape(6, 3)
    xyz[[1, 4], 2] = np.nan
    cloud = pointcloud2_to_numpy(m.cloud(0, xyz, np.arange(6), height=2))
    assert cloud.shape == (2, 3) and len(cloud) == 4
    np.testing.assert_array_equal(cloud.index, [0, 2, 3, 5])
    np.testing.assert_array_equal(cloud.ring, [0, 2, 3, 5])
    np.testing.assert_array_equal(cloud.intensity, 5.0)


def test_ros2_bag_without_metadata_is_read_directly(tmp_path):
    bag = write_bag(tmp_path / "rec", False, _recording(False))
    (bag / "metadata.yaml").unlink()  # what a killed recorder leaves behind
    (bag / "._rec_0.db3").write_bytes(b"\0\5\26\7" * 8)  # macOS's AppleDouble copy
    with RosbagSource(bag, TOPICS, tolerance=0.03) as src:
        assert len(src) == 8 and "without metadata.yaml" in src.sync.problem
        np.testing.assert_array_equal(src[0]["png"], _rgb(100))


def test_ros2_bag_with_metadata_cut_short_is_read_directly(tmp_path):
    """A metadata.yaml cut mid-write, short of a key or of valid YAML: read from the
    .db3 as without one (the second gave rosbags' five-line YAML parser error, which the
    CLI printed as its 'one line')."""
    bag = write_bag(tmp_path / "rec", False, _recording(False))
    text = (bag / "metadata.yaml").read_text()
    for cut, why in ((text[: len(text) // 2], "A metadata key is missing"),
                     (text[: len(text) // 2] + "\n  [", "Could not load YAML"),
                     ("", "not the rosbag2_bagfile_information map"),  # TypeError before
                     ("- a\n- b\n", "not the rosbag2_bagfile_information map")):
        (bag / "metadata.yaml").write_text(cut)
        with RosbagSource(bag, TOPICS, tolerance=0.03) as src:
            problem = src.sync.problem
            assert len(src) == 8 and "whose metadata.yaml cannot be read" in problem
            assert why in problem and "\n" not in problem, problem
            np.testing.assert_array_equal(src[0]["png"], _rgb(100))


def test_missing_rosbags_is_a_one_line_install_hint(tmp_path, monkeypatch):
    bag = write_bag(tmp_path / "rec.bag", True, _recording(True, n=2))
    for name in ("rosbags", "rosbags.highlevel", "rosbags.typesys"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"needs the rosbags package: pip install"):
        RosbagSource(bag, {"scan": "/scan"})

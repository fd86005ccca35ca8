"""Velodyne packets through velodyne-decoder: the real VLP-16 bag against the PCD that
TIER IV's nebula driver made of it, the same packets as a pcap, relabelled as another
model, in ROS 1 and ROS 2 bags, and bad input (wrong topic, damaged packets and files,
bad calibration, the extra missing)."""

import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree  # scipy comes with jax

from jaxfuse.io import (RosbagSource, VelodyneScans, read_pcd, read_velodyne_bag,
                        read_velodyne_calibration, read_velodyne_pcap)

vd = pytest.importorskip("velodyne_decoder")
rosbags = pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from _bags import (VELODYNE_SCAN, ros2_writer, velodyne_messages,  # noqa: E402
                   velodyne_packets, velodyne_typestore, write_udp_pcap)

BAG = "velodyne_vlp16/1673400471837873222"
PCD = "velodyne_vlp16/1673400472138016708.pcd"
CALIB = "velodyne_vlp16/VLP16_calibration.yaml"
SCAN = VELODYNE_SCAN


@pytest.fixture(scope="module")
def vlp16_bag(shared_path):
    return shared_path(BAG, "VLP-16 bag")


@pytest.fixture(scope="module")
def messages(vlp16_bag):
    """The shared bag's VelodyneScan messages, ``[(bag_ns, msg)]``."""
    return velodyne_messages(vlp16_bag)


def _write_bag(path, messages, *, ros1=False, product=None, topic="/velodyne_packets"):
    """The messages into a new bag (ROS 1 ``.bag`` or ROS 2 folder), each packet's
    product byte replaced by ``product`` if given."""
    from rosbags.rosbag1 import Writer as Writer1

    store = velodyne_typestore(ros1)
    T = store.types
    with (Writer1(path) if ros1 else ros2_writer(path)) as writer:
        conn = writer.add_connection(topic, SCAN, typestore=store)
        for t, msg in messages:
            packets = []
            for p in msg.packets:
                data = np.array(p.data, np.uint8)
                if product is not None:
                    data[1205] = product
                stamp = T["builtin_interfaces/msg/Time"](sec=p.stamp.sec, nanosec=p.stamp.nanosec)
                packets.append(T["velodyne_msgs/msg/VelodynePacket"](stamp=stamp, data=data))
            h = msg.header
            header = T["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=T[
                "builtin_interfaces/msg/Time"](sec=h.stamp.sec, nanosec=h.stamp.nanosec),
                frame_id=h.frame_id)
            out = T[SCAN](header=header, packets=packets)
            raw = store.serialize_ros1(out, SCAN) if ros1 else store.serialize_cdr(out, SCAN)
            writer.write(conn, t, raw)
    return path


def test_real_bag_matches_the_drivers_pcd(data_root, vlp16_bag):
    """The bag's 603 packets (4 messages of 150-151) give 4 full rotations, cut where
    the packet azimuth wraps at 0. The PCD, named after the last message, is nebula's
    cloud of the last one: measured 95.9 % of its points within 1 cm of ours (our own
    VLP-16 decoder, removed, gave 95.8 %). nebula's calibration file has no vertical
    offsets, so it is passed; the library's own VLP-16 table has the manual's."""
    scans = read_velodyne_bag(vlp16_bag, calibration=data_root / CALIB)
    assert isinstance(scans, VelodyneScans) and len(scans) == 4
    assert scans.model == "VLP-16" and scans.report == ["603 VLP-16 packets, 4 full rotations"]
    ref = read_pcd(data_root / PCD)
    last = scans[-1]
    assert set(last.fields) == {"x", "y", "z", "intensity", "ring", "time"}
    assert abs(len(last) - len(ref)) < 0.01 * len(ref)
    err, _ = cKDTree(last.points).query(ref.points)
    assert np.mean(err < 0.01) >= 0.95  # measured 0.959
    for other in list(scans)[:-1]:  # the earlier rotations are other clouds
        err, _ = cKDTree(other.points).query(ref.points)
        assert np.mean(err < 0.01) < 0.8
    # ring: laser id by elevation, 0 = lowest, as the PCD's channel
    np.testing.assert_array_equal(np.unique(last.ring), np.unique(ref.ring))
    elev = np.degrees(np.arctan2(last.points[:, 2], np.hypot(*last.points[:, :2].T)))
    for ring in np.unique(last.ring):
        assert np.median(elev[last.ring == ring]) == pytest.approx(-15 + 2 * ring, abs=0.1)
    # time: seconds since the rotation's first packet; rotations 0.1 s apart (10 Hz)
    assert 0 <= last.fields["time"].min() and last.fields["time"].max() < 0.101
    np.testing.assert_allclose(np.diff(scans.stamps_ns), 1e8, rtol=0.01)
    assert scans.stamps_ns[-1] == 1673400472037683248  # the first packet of message 4


def test_default_calibration_is_the_library_table(vlp16_bag, data_root):
    """Without calibration= the library's VLP-16 table applies, with the vertical
    offsets of the VLP-16 manual (+-11 mm), which nebula's file leaves at zero: each
    point moves up or down by its laser's offset."""
    default = read_velodyne_bag(vlp16_bag)[-1]
    nebula = read_velodyne_bag(vlp16_bag, calibration=data_root / CALIB)[-1]
    assert len(default) == len(nebula)
    dz = default.points[:, 2] - nebula.points[:, 2]
    offsets = np.array([11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1,
                        2.2, -9.7, 0.7, -11.2]) * 1e-3  # by laser id (manual, table 9-2)
    by_ring = offsets[np.argsort([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13,
                                  -1, 15])]  # ring r = r-th laser from the bottom
    np.testing.assert_allclose(dz, by_ring[default.ring] * np.cos(np.radians(
        -15 + 2 * default.ring)), atol=5e-4)


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_other_models_are_detected_from_the_packets(tmp_path, messages, ros1):
    """The old decoder refused these packets ("product 0x28, not a VLP-16"). Relabelled
    as a VLP-32C (0x28), the same bytes decode with the VLP-32C's 32 lasers, rings by
    elevation, from ROS 1 and ROS 2 bags alike."""
    bag = _write_bag(tmp_path / ("c.bag" if ros1 else "c"), messages, ros1=ros1, product=0x28)
    scans = read_velodyne_bag(bag)
    assert scans.model == "VLP-32C" and len(scans) == 4
    cloud = scans[0]
    rings = np.unique(cloud.ring)
    assert len(rings) == 30 and rings.max() == 31  # ring 0 (-25 deg) and 7 see nothing here
    elev = np.degrees(np.arctan2(cloud.points[:, 2], np.hypot(*cloud.points[:, :2].T)))
    medians = np.array([np.median(elev[cloud.ring == r]) for r in rings])
    assert np.all(np.diff(medians) > 0)  # ring 0 lowest, as the ROS driver numbers them
    # the VLP-32C's table: ring 1 at -15.64 deg, ring 31 at +15 (the VLP-16's: -15, +15
    # on rings 0 and 15)
    assert medians[0] == pytest.approx(-15.64, abs=0.3) and medians[-1] == pytest.approx(
        15.0, abs=0.3)


def test_pcap_gives_the_bags_rotations(tmp_path, messages, vlp16_bag):
    data, stamps = velodyne_packets(messages)
    pcap = write_udp_pcap(tmp_path / "vlp16.pcap", data, stamps)
    from_pcap = read_velodyne_pcap(pcap)
    from_bag = read_velodyne_bag(vlp16_bag)
    assert from_pcap.report == from_bag.report and len(from_pcap) == 4
    np.testing.assert_allclose(from_pcap.stamps_ns, from_bag.stamps_ns, atol=1000)  # pcap: us
    for a, b in zip(from_pcap, from_bag):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.ring, b.ring)


def test_partial_rotations_and_gaps_are_reported(tmp_path, messages):
    data, stamps = velodyne_packets(messages)
    # from mid-rotation 1 to mid-rotation 4: rotations 2 and 3 are full
    scans = VelodyneScans(data[75:530], stamps[75:530])
    assert len(scans) == 2
    assert "2 partial rotation(s) at the ends dropped" in scans.report[0]
    keep = np.r_[0:300, 340:603]  # 40 packets lost in rotation 2
    scans = VelodyneScans(data[keep], stamps[keep])
    assert "1 gap(s) in the packet stream" in scans.report[1] and "about 40 packets" in \
        scans.report[1]
    with pytest.raises(ValueError, match="no full rotation in 100 packets"):
        VelodyneScans(data[200:300], stamps[200:300], source="x")


def _one_line(exc_info, *words):
    message = str(exc_info.value)
    assert "\n" not in message, message
    for word in words:
        assert word in message, message


def test_bad_bags(tmp_path, messages, vlp16_bag):
    store = get_typestore(Stores.LATEST)
    with ros2_writer(tmp_path / "empty") as w:
        w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
    with pytest.raises(ValueError) as e:
        read_velodyne_bag(tmp_path / "empty")
    _one_line(e, "expected one velodyne_msgs/msg/VelodyneScan topic, found 0")
    with pytest.raises(ValueError) as e:
        read_velodyne_bag(vlp16_bag, topic="/points")
    _one_line(e, "'/points' is not a velodyne_msgs/msg/VelodyneScan topic",
              "/velodyne_packets (velodyne_msgs/msg/VelodyneScan)")
    with pytest.raises(ValueError) as e:
        read_velodyne_bag(_write_bag(tmp_path / "odd", messages, product=0x77))
    _one_line(e, "odd /velodyne_packets: Data from an unsupported Velodyne model")
    data, stamps = velodyne_packets(messages)
    data[3, 100:102] = 0  # block 1's flag
    with pytest.raises(ValueError) as e:
        VelodyneScans(data, stamps, source="stream")
    _one_line(e, "stream: packet 3 is not a Velodyne data packet")
    data, _ = velodyne_packets(messages)
    data[:, 1204] = 0x99
    with pytest.raises(ValueError, match="unknown return mode byte"):
        VelodyneScans(data, stamps)


def test_bad_pcaps(tmp_path, messages):
    data, stamps = velodyne_packets(messages)
    good = write_udp_pcap(tmp_path / "good.pcap", data, stamps, extra=False).read_bytes()
    record = 16 + 14 + 20 + 8 + 1206  # pcap record header, Ethernet, IPv4, UDP, packet
    assert len(good) == 24 + len(data) * record
    (tmp_path / "cut.pcap").write_bytes(good[:24 + 453 * record + 600])  # in packet 453
    cut = read_velodyne_pcap(tmp_path / "cut.pcap")
    # rotation 4 starts at packet 452 (the messages were cut a packet later)
    assert len(cut) == 3 and cut.report[0] == ("453 VLP-16 packets, 3 full rotations, "
                                               "1 partial rotation(s) at the ends dropped")
    assert cut.report[1] == (f"capture ends inside a record at byte {24 + 453 * record}; "
                             "the 453 Velodyne packets before it are used")
    (tmp_path / "cut.pcap").write_bytes(good[:24 + 300 * record])  # rotation 2 lacks its end
    cut = read_velodyne_pcap(tmp_path / "cut.pcap")
    assert len(cut) == 1 and "1 partial rotation(s) at the ends dropped" in cut.report[0]
    (tmp_path / "junk.pcap").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ValueError) as e:
        read_velodyne_pcap(tmp_path / "junk.pcap")
    _one_line(e, "junk.pcap: not a pcap capture")
    write_udp_pcap(tmp_path / "other.pcap", data[:, :512], stamps, extra=False)
    with pytest.raises(ValueError) as e:
        read_velodyne_pcap(tmp_path / "other.pcap")
    _one_line(e, "other.pcap: no Velodyne data packets")
    with pytest.raises(FileNotFoundError, match="pcap file not found"):
        read_velodyne_pcap(tmp_path / "none.pcap")


def test_calibration_files(tmp_path, data_root, monkeypatch):
    """Read with PyYAML (ruamel.yaml, which only came with rosbags, is not needed)."""
    with pytest.raises(FileNotFoundError, match="Velodyne calibration file not found"):
        read_velodyne_bag(data_root / BAG, calibration=tmp_path / "none.yaml")
    monkeypatch.setitem(sys.modules, "ruamel", None)
    monkeypatch.setitem(sys.modules, "ruamel.yaml", None)
    calib = read_velodyne_calibration(data_root / CALIB)
    assert "vert_correction: -0.261799" in calib.to_string()
    text = (data_root / CALIB).read_text()
    path = tmp_path / "c.yaml"
    path.write_text(text.replace("num_lasers: 16\n", ""))  # the library needs it: we add it
    assert read_velodyne_calibration(path).to_string() == calib.to_string()
    for body, match in (("lasers: [\n", "not valid YAML"), ("a: 1\n", "a 'lasers' list"),
                        ("lasers:\n  - {laser_id: 1}\n", "laser_id 0..0")):
        path.write_text(body)
        with pytest.raises(ValueError) as e:
            read_velodyne_calibration(path)
        _one_line(e, "c.yaml", match)


def test_real_bag_as_frame_source(vlp16_bag):
    with RosbagSource(vlp16_bag, {"lidar": "/velodyne_packets"}) as src:
        assert len(src) == 4 and src.report == ["4 of 4 'lidar' frames assembled"]
        frame = src[3]
        # One cloud per message (not cut at azimuth 0): the header stamp is its first packet.
        assert frame.stamp_ns == 1673400472038354158
        assert 14_000 < len(frame["lidar"]) < 15_500 and frame["lidar"].ring.max() == 15


def test_missing_extra_is_a_one_line_install_hint(vlp16_bag, monkeypatch):
    monkeypatch.setitem(sys.modules, "velodyne_decoder", None)
    with pytest.raises(ImportError) as e:
        read_velodyne_bag(vlp16_bag)
    _one_line(e, 'pip install "jaxfuse[velodyne]"')


def test_frame_source_with_calibration(vlp16_bag, data_root):
    """RosbagSource decodes a VelodyneScan message with the given calibration file."""
    with RosbagSource(vlp16_bag, {"lidar": "/velodyne_packets"},
                      velodyne_calibration=data_root / CALIB) as src:
        nebula = src[3]["lidar"]
    with RosbagSource(vlp16_bag, {"lidar": "/velodyne_packets"}) as src:
        default = src[3]["lidar"]
    dz = np.abs(default.points[:, 2] - nebula.points[:, 2])
    assert len(default) == len(nebula) and 0.005 < dz.max() < 0.0115  # the vertical offsets


def test_hdl64e_without_calibration_in_its_status_bytes(messages):
    """An HDL-64E's packets end in status bytes that change from packet to packet (other
    models: a constant return mode and product id); its calibration comes from them, and
    a stream without one asks for calibration= in one line."""
    data, stamps = velodyne_packets(messages)
    data[:, 1204] = np.arange(len(data)) % 7 + ord("H")  # status type ...
    data[:, 1205] = np.arange(len(data)) % 251  # ... and value, no calibration block
    with pytest.raises(ValueError) as e:
        VelodyneScans(data, stamps, source="hdl")
    _one_line(e, "hdl: HDL-64E packets, but their status bytes hold no", "pass calibration=")

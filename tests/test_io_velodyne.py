"""VLP-16 packet decoding: synthetic packets with known geometry, and the real bag
against the PCD that TIER IV's nebula driver made of its last rotation."""

import numpy as np
import pytest
from scipy.spatial import cKDTree  # scipy comes with jax

from jaxfuse.io import (Vlp16Calibration, decode_vlp16_packets, read_pcd, read_vlp16_bag,
                        read_vlp16_calibration, split_rotations)


def _packet(azimuths_cdeg, raw_distance, reflectivity=7, mode=0x37):
    """One packet: 12 block azimuths, one raw distance for all 32 slots of each block."""
    buf = bytearray(1206)
    for b, az in enumerate(azimuths_cdeg):
        o = 100 * b
        buf[o:o + 4] = bytes([0xFF, 0xEE, az & 0xFF, az >> 8])
        d = raw_distance[b] if np.ndim(raw_distance) else raw_distance
        for s in range(32):
            buf[o + 4 + 3 * s:o + 7 + 3 * s] = bytes([d & 0xFF, d >> 8, reflectivity])
    buf[1200:1204] = (123456).to_bytes(4, "little")
    buf[1204], buf[1205] = mode, 0x22
    return np.frombuffer(bytes(buf), np.uint8)


def test_single_return_geometry():
    az = [1000 + 40 * b for b in range(12)]  # 10.00 deg, 0.40 deg per block
    cloud = decode_vlp16_packets(_packet(az, 2500)[None])  # 2500 * 2 mm = 5 m
    assert len(cloud) == 12 * 32
    np.testing.assert_allclose(cloud.fields["distance"], 5.0)
    calib = Vlp16Calibration.default()
    laser = cloud.fields["laser_id"]
    np.testing.assert_allclose(np.degrees(cloud.fields["elevation"]),
                               np.degrees(calib.vert_correction[laser]), atol=1e-5)
    # Block 0, second sequence, laser 0 fires 55.296 us after the block start: half a gap.
    a = np.degrees(cloud.fields["azimuth"][16])
    assert a == pytest.approx(10.0 + 0.4 * 55.296 / 110.592, abs=1e-4)
    # Last block reuses the previous gap.
    assert np.degrees(cloud.fields["azimuth"][-1]) == pytest.approx(
        10.0 + 11 * 0.4 + 0.4 * (55.296 + 15 * 2.304) / 110.592, abs=1e-4)
    x, y, z = cloud.points.T
    e, r = cloud.fields["elevation"], cloud.fields["azimuth"]
    np.testing.assert_allclose(x, 5 * np.cos(e) * np.cos(r), atol=1e-5)
    np.testing.assert_allclose(y, -5 * np.cos(e) * np.sin(r), atol=1e-5)  # clockwise azimuth
    np.testing.assert_allclose(z, 5 * np.sin(e), atol=1e-5)
    # channel sorts lasers by elevation: laser 0 (-15 deg) -> 0, laser 1 (+1 deg) -> 8.
    np.testing.assert_array_equal(calib.channel[[0, 1, 14, 15]], [0, 8, 7, 15])
    assert cloud.ring is not None and cloud.ring.max() == 15


def test_dual_return_keeps_identical_returns_once():
    az = [500 + 40 * (b // 2) for b in range(12)]
    raw = [1000 if b % 2 == 0 else (1000 if b < 6 else 1500) for b in range(12)]
    cloud = decode_vlp16_packets(_packet(az, raw, mode=0x39)[None])
    # 6 "last" blocks, plus the 3 "strongest" blocks that differ from their partner.
    assert len(cloud) == 9 * 32
    kinds = np.bincount(cloud.fields["return_type"], minlength=3)
    np.testing.assert_array_equal(kinds, [3 * 32, 3 * 32, 3 * 32])
    # The two blocks of a pair fire together: same azimuths and times.
    pair = cloud.index // 32
    a = cloud.fields["azimuth"]
    np.testing.assert_allclose(a[pair == 7], a[pair == 6])


def test_range_filter_and_bad_packets():
    packet = _packet([0] * 12, 100)  # 0.2 m
    assert len(decode_vlp16_packets(packet[None], min_range=0.3)) == 0
    assert len(decode_vlp16_packets(packet[None], min_range=0.1)) == 384
    with pytest.raises(ValueError, match="shape"):
        decode_vlp16_packets(packet[None, :1000])
    bad = packet.copy()
    bad[300] = 0
    with pytest.raises(ValueError, match="packet 0 is not a Velodyne data packet"):
        decode_vlp16_packets(bad[None])
    bad = packet.copy()
    bad[1205] = 0x21
    with pytest.raises(ValueError, match="not a VLP-16"):
        decode_vlp16_packets(bad[None])


def test_split_rotations_synthetic():
    # 30 deg per packet from 100 deg: 1300 deg = partial, 2 full rotations, partial.
    packets = np.stack([_packet([(10000 + 3000 * p + 250 * b) % 36000 for b in range(12)], 2000)
                        for p in range(40)])
    rotations, n_partial = split_rotations(decode_vlp16_packets(packets))
    assert len(rotations) == 2 and n_partial == 2
    assert len(rotations[0]) == len(rotations[1]) == 12 * 12 * 32
    for rot in rotations:
        a = np.degrees(rot.fields["azimuth"])
        assert a[0] < 0.5 and a[-1] > 359 and np.all(np.diff(a) > -180)


@pytest.fixture(scope="module")
def vlp16(data_root):
    path = data_root / "velodyne_vlp16"
    if not (path / "1673400471837873222").is_dir():
        pytest.skip(f"VLP-16 bag not found under {data_root}")
    pytest.importorskip("rosbags")
    calib = read_vlp16_calibration(path / "VLP16_calibration.yaml")
    # The recording's driver dropped returns at or below 0.5 m (its PCD has min distance 0.5).
    rec = read_vlp16_bag(path / "1673400471837873222", calibration=calib, min_range=0.5)
    return rec, read_pcd(path / "1673400472138016708.pcd")


def test_real_calibration_file(data_root):
    calib = read_vlp16_calibration(data_root / "velodyne_vlp16" / "VLP16_calibration.yaml")
    np.testing.assert_allclose(calib.vert_correction, Vlp16Calibration.default().vert_correction)
    assert calib.distance_resolution == 0.002


def test_real_bag_last_rotation_matches_pcd(vlp16):
    """The bag's 4 messages (bag stamps ...1837 to ...2138 ms) hold 603 packets; cut at
    azimuth 0 they give 3 full rotations. The PCD is named after the last message's bag
    stamp but, like the driver's cut, starts at azimuth 0: it is the last *full*
    rotation (the tail of message 3 plus message 4 up to its wrap)."""
    rec, ref = vlp16
    assert len(rec.scans) == 3 and "2 partial rotation(s)" in rec.report[0]
    scan = rec.scans[-1]
    assert abs(len(scan) - len(ref)) < 0.01 * len(ref)
    err, _ = cKDTree(scan.points).query(ref.points)
    assert np.mean(err < 0.01) >= 0.95  # measured 0.958
    back, _ = cKDTree(ref.points).query(scan.points)
    # The remaining misses are nebula's dual-return shortcut: it skips the azimuth
    # interpolation in the second-to-last block of each packet (and shifts the
    # strongest-return blocks by one block). Everywhere else the two decoders agree.
    blk = (scan.index // 32) % 12
    clean = (blk % 2 == 0) & (blk < 10)
    assert np.mean(back[clean] < 0.01) > 0.995  # measured 0.998
    assert np.mean(back < 0.01) > 0.93  # measured 0.948
    np.testing.assert_array_equal(np.unique(scan.ring), np.unique(ref.ring))
    # Absolute times: rotation at 10 Hz, packets 1.33 ms apart.
    assert np.diff(rec.stamps_ns) == pytest.approx(1e8, rel=0.01)
    assert scan.fields["time"][0] == rec.stamps_ns[-1]


def test_bag_without_velodyne_topic(tmp_path):
    rosbags = pytest.importorskip("rosbags.rosbag2")
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.LATEST)
    with rosbags.Writer(tmp_path / "bag", version=9) as w:
        w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
    with pytest.raises(ValueError, match="expected one velodyne_msgs/msg/VelodyneScan topic, "
                                         "found 0"):
        read_vlp16_bag(tmp_path / "bag")


def test_real_bag_as_frame_source(data_root):
    from jaxfuse.io import RosbagSource

    bag = data_root / "velodyne_vlp16" / "1673400471837873222"
    with RosbagSource(bag, {"lidar": "/velodyne_packets"}) as src:
        assert len(src) == 4 and src.report == ["4 of 4 'lidar' frames assembled"]
        frame = src[3]
        # One cloud per message (not cut at azimuth 0): the header stamp is its first packet.
        assert frame.stamp_ns == 1673400472038354158
        assert 14_000 < len(frame["lidar"]) < 15_500 and frame["lidar"].ring.max() == 15

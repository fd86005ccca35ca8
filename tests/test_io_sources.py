"""Recordings as sources of frames (``jaxfuse.io.open_kitti / open_scans / open_stereo``):
each frame equals what the single-frame readers give, on the shared real data."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from jaxfuse import io


@pytest.fixture()
def thinned_kitti(kitti_root, tmp_path):
    """The shared KITTI folder as three frames (000000 under three ids), one of them
    without its velodyne scan."""
    for name, suffix in {"image_2": ".png", "image_3": ".png", "velodyne": ".bin",
                         "calib": ".txt"}.items():
        (tmp_path / name).mkdir()
        for fid in ("000000", "000001", "000002"):
            if not (name == "velodyne" and fid == "000001"):
                (tmp_path / name / f"{fid}{suffix}").symlink_to(kitti_root / name /
                                                                f"000000{suffix}")
    return tmp_path


class TestKitti:
    def test_folder_frames_are_the_single_frame_reader(self, kitti_root):
        folder = io.open_kitti(kitti_root)
        assert isinstance(folder, io.KittiFolder)
        assert folder.frame_ids[0] == "000000" and len(folder) == len(folder.frame_ids)
        frame, alone = folder[0], io.load_kitti_frame(kitti_root, "000000")
        np.testing.assert_array_equal(frame.velodyne, alone.velodyne)
        np.testing.assert_array_equal(frame.left, alone.left)
        velodyne, rings = folder.scan(0)
        np.testing.assert_array_equal(velodyne, alone.velodyne)
        np.testing.assert_array_equal(rings, alone.rings)
        np.testing.assert_array_equal(folder[-1].velodyne, folder[len(folder) - 1].velodyne)
        with pytest.raises(IndexError, match="out of range"):
            folder[len(folder)]

    def test_missing_stream_is_reported_and_left_out(self, thinned_kitti):
        folder = io.open_kitti(thinned_kitti)
        assert folder.frame_ids == ["000000", "000002"]
        assert folder.report == ["velodyne: 1 of 3 frames missing (first 000001); those "
                                 "frames are skipped"]

    def test_hidden_files_are_not_frames(self, thinned_kitti):
        """macOS writes an AppleDouble ``._<name>`` beside each file it copies to a foreign
        disk; pathlib's glob matches them, and ``._000000`` was taken for a frame (then
        refused as a frame key, the whole run with it)."""
        for sub, suffix in (("velodyne", ".bin"), ("image_2", ".png"), ("calib", ".txt")):
            (thinned_kitti / sub / f"._000000{suffix}").write_bytes(b"\0\5\26\7" * 8)
        assert io.open_kitti(thinned_kitti).frame_ids == ["000000", "000002"]
        assert io.open_scans(thinned_kitti).keys == ["000000", "000002"]
        assert io.open_scans(thinned_kitti / "velodyne").keys == ["000000", "000002"]

    def test_raw_drive_and_unknown_layout(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="not found"):
            io.open_kitti(tmp_path / "nowhere")
        with pytest.raises(ValueError, match="neither a KITTI object folder"):
            io.open_kitti(tmp_path)
        (tmp_path / "image_02" / "data").mkdir(parents=True)
        with pytest.raises(FileNotFoundError, match="calib_cam_to_cam"):
            io.open_kitti(tmp_path)  # taken as a raw drive, which needs its calibration


class TestScans:
    def test_kitti_scans_are_read_scan_of_each_bin(self, thinned_kitti, kitti_root):
        scans = io.open_scans(thinned_kitti)
        assert scans.keys == ["000000", "000002"] and scans.layout == "object"
        assert scans.report == ["velodyne: 1 of 3 frames missing (first 000001); those "
                                "frames are skipped"] and scans.left_out == ["000001"]
        # a scan needs no image or calibration (it was left out without them)
        for name in ("image_2/000002.png", "calib/000002.txt", "image_3/000002.png"):
            (thinned_kitti / name).unlink()
        scans = io.open_scans(thinned_kitti)
        assert scans.keys == ["000000", "000002"] and scans.left_out == ["000001"]
        points, ring = scans[1]
        want_points, want_ring = io.read_scan(kitti_root / "velodyne" / "000000.bin")
        assert points.dtype == np.float32 and points.shape == want_points.shape
        np.testing.assert_array_equal(points, want_points)
        np.testing.assert_array_equal(ring, want_ring)

    def test_bag_rotations_are_the_decoder_output(self, data_root):
        pytest.importorskip("velodyne_decoder")
        pytest.importorskip("rosbags")
        bag = data_root / "velodyne_vlp16" / "1673400471837873222"
        scans, rotations = io.open_scans(bag), io.read_velodyne_bag(bag)
        assert scans.layout == "bag" and len(scans) == len(rotations) > 0
        assert scans.keys[:2] == ["000000", "000001"]
        points, ring = scans[0]
        assert points.dtype == np.float32
        np.testing.assert_array_equal(points, rotations[0].points.astype(np.float32))
        np.testing.assert_array_equal(ring, rotations[0].ring)

    def test_nuscenes_lidar_files(self, kitti_root, tmp_path, capsys):
        """A nuScenes ``.pcd.bin`` (x y z intensity ring, five float32) holding the shared
        KITTI scan, its lasers numbered bottom first: one file or a LIDAR_TOP folder reads
        as the KITTI file does, and upsamples to the same points."""
        from _runs import run_cli

        scan = io.read_velodyne_bin(kitti_root / "velodyne" / "000000.bin")
        ring = io.recover_rings(scan)
        folder = tmp_path / "samples" / "LIDAR_TOP"
        folder.mkdir(parents=True)
        rows = np.c_[scan[:, :3], scan[:, 3] * 255, 63 - ring].astype(np.float32)
        for stamp in ("1533151603547590", "1533151604048025"):
            rows.tofile(folder / f"n008-2018-08-01__LIDAR_TOP__{stamp}.pcd.bin")
        one = folder / "n008-2018-08-01__LIDAR_TOP__1533151603547590.pcd.bin"
        points, laser, intensity = io.read_scan(one, return_intensity=True)
        np.testing.assert_array_equal(points, scan[:, :3])
        np.testing.assert_array_equal(laser, 63 - ring)
        np.testing.assert_array_equal(intensity, rows[:, 3])
        scans = io.open_scans(folder)
        assert scans.layout == "nuscenes" and len(scans) == 2
        assert scans.keys[0] == "n008-2018-08-01__LIDAR_TOP__1533151603547590"
        np.testing.assert_array_equal(scans[1][0], points)
        kitti_bin = kitti_root / "velodyne" / "000000.bin"
        for name, source in (("nuscenes", one), ("kitti", kitti_bin)):
            code, err = run_cli(capsys, "upsample", source, "--factor", 2, "--out",
                                tmp_path / f"{name}.npz")
            assert code == 0, err
        ours, kitti = np.load(tmp_path / "nuscenes.npz"), np.load(tmp_path / "kitti.npz")
        np.testing.assert_array_equal(ours["points"], kitti["points"])
        np.testing.assert_array_equal(ours["ring"], kitti["ring"])
        np.testing.assert_allclose(ours["intensity"], 255 * kitti["intensity"], rtol=1e-6)
        (folder / "cut.pcd.bin").write_bytes(one.read_bytes()[:-4])
        with pytest.raises(ValueError, match="not a multiple of 20"):
            io.read_scan(folder / "cut.pcd.bin")
        rows[7, 4] = 0.5
        rows.tofile(folder / "odd.pcd.bin")
        with pytest.raises(ValueError, match="fifth column holds 0.5, not a ring index"):
            io.read_scan(folder / "odd.pcd.bin")

    def test_kitti_scans_without_ring_ids(self, kitti_root, tmp_path, capsys):
        """The shared KITTI scan stored without ring ids, in its own order: a PCD of x y z
        intensity, and a ROS 1 bag of PointCloud2 messages as kitti2bag writes them
        (topic /kitti/velo/pointcloud, the same fields). Its lasers cannot be told apart
        by elevation, so both were refused; the rings now come from the scan order and
        upsampling gives what the .bin gives. A shuffled cloud is still refused."""
        from _runs import read_results, run_cli

        pytest.importorskip("rosbags")
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_typestore

        kitti_bin = kitti_root / "velodyne" / "000000.bin"
        scan = io.read_velodyne_bin(kitti_bin)
        io.write_pcd(tmp_path / "scan.pcd", scan[:, :3], fields={"intensity": scan[:, 3]})
        points, ring, intensity = io.read_scan(tmp_path / "scan.pcd", return_intensity=True)
        np.testing.assert_array_equal(ring, io.recover_rings(scan))
        np.testing.assert_array_equal(intensity, scan[:, 3])
        shuffled = scan[np.random.default_rng(0).permutation(len(scan)), :3]
        io.write_pcd(tmp_path / "shuffled.pcd", shuffled)
        with pytest.raises(ValueError, match=r"shuffled.pcd: no ring field, and neither the "
                           r"elevations nor the order of its points tell the lasers apart"):
            io.read_scan(tmp_path / "shuffled.pcd")

        store = get_typestore(Stores.ROS1_NOETIC)
        t = store.types
        fields = [t["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
                  for i, n in enumerate(("x", "y", "z", "intensity"))]
        bag = tmp_path / "kitti.bag"
        with Writer(bag) as writer:
            topic = writer.add_connection("/kitti/velo/pointcloud",
                                          "sensor_msgs/msg/PointCloud2", typestore=store)
            for i in range(2):
                stamp = t["builtin_interfaces/msg/Time"](sec=1317000000 + i, nanosec=0)
                header = t["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="velo_link")
                msg = t["sensor_msgs/msg/PointCloud2"](
                    header=header, height=1, width=len(scan), fields=fields,
                    is_bigendian=False, point_step=16, row_step=16 * len(scan),
                    data=np.ascontiguousarray(scan).view(np.uint8).reshape(-1), is_dense=True)
                writer.write(topic, (1317000000 + i) * 10**9,
                             store.serialize_ros1(msg, msg.__msgtype__))
        scans = io.open_scans(bag, topic="/kitti/velo/pointcloud")
        assert len(scans) == 2
        np.testing.assert_array_equal(scans[1][1], io.recover_rings(scan))
        for name, source in (("bag", bag), ("pcd", tmp_path / "scan.pcd"), ("bin", kitti_bin)):
            extra = ["--topic", "/kitti/velo/pointcloud"] if name == "bag" else []
            out = tmp_path / (name if name == "bag" else f"{name}.npz")
            code, err = run_cli(capsys, "upsample", source, "--factor", 2, "--out", out, *extra)
            assert code == 0, err
        with np.load(tmp_path / "bin.npz") as ref:
            for result in (*read_results(tmp_path / "bag").values(),
                           dict(np.load(tmp_path / "pcd.npz"))):
                for key in ("points", "ring", "intensity"):
                    np.testing.assert_array_equal(result[key], ref[key], err_msg=key)

    def test_folder_of_pcd_scans(self, data_root, tmp_path, capsys):
        """A folder of PCD scans, one per frame (as pcl_ros's bag_to_pcd writes a bag):
        frames in the order their numbers run, each the file's read_scan, upsampled
        as the one-file command does (it was "neither a KITTI object folder nor a raw
        drive"). A folder holding a capture names the file to give instead."""
        from _runs import read_results, run_cli

        pcd = data_root / "velodyne_vlp16" / "1673400472138016708.pcd"
        folder = tmp_path / "pcds"
        folder.mkdir()
        for name in ("scan_2", "scan_10", "scan_1"):
            (folder / f"{name}.pcd").symlink_to(pcd)
        scans = io.open_scans(folder, return_intensity=True)
        assert scans.layout == "pcd" and scans.keys == ["scan_1", "scan_2", "scan_10"]
        for got, want in zip(scans[2], io.read_scan(pcd, return_intensity=True), strict=True):
            np.testing.assert_array_equal(got, want)
        options = ["--factor", 2, "--cols", 1800]
        for source, out in ((folder, tmp_path / "out"), (pcd, tmp_path / "one.npz")):
            code, err = run_cli(capsys, "upsample", source, "--out", out, *options)
            assert code == 0, err
        results = read_results(tmp_path / "out")
        assert sorted(results) == ["scan_1", "scan_10", "scan_2"]
        with np.load(tmp_path / "one.npz") as one:
            for key in ("points", "ring", "intensity", "interpolated"):
                np.testing.assert_array_equal(results["scan_10"][key], one[key], err_msg=key)
        capture = tmp_path / "capture"
        capture.mkdir()
        (capture / "drive.pcap").write_bytes(b"")
        with pytest.raises(ValueError, match=r"capture: a folder holding drive.pcap: give the "
                           "capture itself as the input"):
            io.open_scans(capture)
        (folder / "000000.bin").write_bytes(b"\0" * 64)  # the .pcd scans were dropped, exit 0
        code, err = run_cli(capsys, "upsample", folder, "--out", tmp_path / "mixed", *options)
        assert code == 2 and "holds both KITTI .bin scans (1) and .pcd scans (3); put each" in err
        assert not (tmp_path / "mixed").exists()

    def test_options_for_the_wrong_input(self, kitti_root, tmp_path):
        with pytest.raises(ValueError, match="--topic is for bag input.*not a ROS bag"):
            io.open_scans(kitti_root, topic="/points")
        with pytest.raises(ValueError, match="--metadata is for an Ouster .pcap"):
            io.open_scans(kitti_root, metadata=tmp_path / "m.json")
        with pytest.raises(ValueError, match="unsupported input '.txt'"):
            (tmp_path / "scan.txt").write_text("1 2 3\n")
            io.read_scan(tmp_path / "scan.txt")

    def test_serial_sources_read_one_frame_at_a_time(self):
        inside, most = [0], [0]
        guard = threading.Lock()

        def load(i):
            with guard:
                inside[0] += 1
                most[0] = max(most[0], inside[0])
            time.sleep(0.01)
            with guard:
                inside[0] -= 1
            return i

        source = io.FrameSource([f"{i:06d}" for i in range(8)], load, layout="bag",
                                serial=True)
        threads = [threading.Thread(target=lambda i=i: source[i]) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert most[0] == 1
        assert list(source) == list(range(8))
        assert source.load("000005") == 5
        with pytest.raises(KeyError, match="no frame '000009'"):
            source.load("000009")


class TestStereo:
    def test_kitti_stereo_frame_is_the_planar_inputs_scan(self, kitti_root):
        frames = io.open_stereo(kitti_root, scan_elevation=-1.0)
        frame = frames[frames.keys.index("000000")]
        want = io.kitti_planar_inputs(kitti_root, "000000", scan_elevation=-1.0)
        np.testing.assert_array_equal(frame.scan_cam, want.scan_cam)
        assert frame.note == f"ring {want.ring}" and frame.scan_valid.all()
        np.testing.assert_array_equal(frame.K, want.K)
        assert frame.baseline == want.baseline
        assert frame.right.shape == frame.left.shape

    def test_bag_options_are_checked(self, kitti_root, tmp_path):
        with pytest.raises(ValueError, match="are for bag input"):
            io.open_stereo(kitti_root, topics={"left": "/l"})
        bag = tmp_path / "rig"
        bag.mkdir()
        (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        with pytest.raises(ValueError, match="a bag needs --topics"):
            io.open_stereo(bag)
        with pytest.raises(ValueError, match="missing right_info, scan; unknown depth"):
            io.open_stereo(bag, topics={"left": "/l", "right": "/r", "left_info": "/li",
                                        "depth": "/d"})
        topics = dict.fromkeys(io.STEREO_TOPICS, "/t")
        with pytest.raises(ValueError, match="a bag needs --lidar-to-camera"):
            io.open_stereo(bag, topics=topics)


class TestLidarCamera:
    def test_kitti_frame(self, kitti_root):
        assert io.lidar_camera_layout(kitti_root) == "kitti"
        frame, alone = io.load_lidar_camera(kitti_root, frame_id="000000"), io.load_kitti_frame(
            kitti_root, "000000")
        np.testing.assert_array_equal(frame.points, alone.velodyne[:, :3])
        np.testing.assert_array_equal(frame.ring, alone.rings)
        np.testing.assert_array_equal(frame.T_cam_lidar, alone.calib.T_cam_velo(2))
        assert frame.dist is None and frame.image.shape == alone.left.shape
        with pytest.raises(ValueError, match="needs a frame id"):
            io.load_lidar_camera(kitti_root)

    def test_opencalib_folder_gets_laser_ids(self, data_root):
        folder = data_root / "opencalib" / "auto_calib"
        assert io.lidar_camera_layout(folder) == "opencalib"
        frame, raw = io.load_lidar_camera(folder), io.load_opencalib(folder)
        np.testing.assert_array_equal(frame.points, raw.points)
        assert frame.ring.shape == (len(raw.points),) and frame.ring.dtype.kind in "iu"
        np.testing.assert_array_equal(frame.dist, raw.dist)
        with pytest.raises(ValueError, match="holds one frame"):
            io.load_lidar_camera(folder, frame_id="000000")
        with pytest.raises(ValueError, match="holds one frame; read it with io.load_lidar_c"):
            io.open_lidar_camera(folder)

    def test_neither_layout(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="folder not found"):
            io.lidar_camera_layout(tmp_path / "nowhere")
        with pytest.raises(ValueError, match="neither a KITTI folder"):
            io.load_lidar_camera(tmp_path, frame_id="0")

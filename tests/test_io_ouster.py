"""Ouster captures through ouster-sdk: the shared OS1-32 pcap against its decoded .npz,
the beam angles of its metadata, and bad input (no metadata beside it, wrong or broken
metadata, truncated capture, the extra missing)."""

import json
import shutil
import sys

import numpy as np
import pytest

from jaxfuse.io import OusterFrames, read_ouster_pcap

pytest.importorskip("ouster.sdk")

STEM = "ouster_os1_32/OS-1-32-G_v2.1.1_1024x10"


@pytest.fixture(scope="module")
def capture(shared_path):
    pcap = shared_path(f"{STEM}.pcap", "Ouster capture")
    return pcap, pcap.with_suffix(".json"), np.load(pcap.with_suffix(".npz"))


def test_frame_matches_the_decoded_npz(capture):
    """One full frame; every return (range > 0) within 1 mm of the .npz's ``xyz``
    (measured: 0, both from ouster-sdk 1.0.1's XYZLut in the sensor frame)."""
    pcap, meta, ref = capture
    frames = read_ouster_pcap(pcap, meta)
    assert isinstance(frames, OusterFrames) and len(frames) == 1
    assert frames.report == ["1 OS-1-32-G 1024x10 frame(s), 1 full"]
    cloud = frames[0]
    valid = ref["range_mm"] > 0
    assert len(cloud) == int(valid.sum()) == 27_310 and cloud.shape == (32, 1024)
    assert set(cloud.fields) == {"x", "y", "z", "intensity", "ring", "time"}
    np.testing.assert_array_equal(cloud.index, np.flatnonzero(valid))
    err = np.abs(cloud.points - ref["xyz"].reshape(-1, 3)[cloud.index]).max()
    assert err < 1e-3
    # ring: the beam index, top first (the staggered image's row)
    np.testing.assert_array_equal(cloud.ring, cloud.index // 1024)
    # time: one column every 1/10240 s, all of a column's pixels together
    column = cloud.index % 1024
    assert cloud.fields["time"].min() == 0 and cloud.fields["time"].max() < 0.1
    np.testing.assert_allclose(cloud.fields["time"], column / 10240, atol=2e-4)
    assert frames.stamps_ns[0] == 1624323701543631000  # the first packet's capture time


def test_the_sensors_true_beam_angles(capture):
    """Not a nominal table: the metadata's altitudes (12.75 deg ... -15.32, unevenly
    spaced) and azimuth offsets (+-4.2 deg) place each beam's points."""
    pcap, meta, ref = capture
    frames = read_ouster_pcap(pcap, meta)
    np.testing.assert_allclose(np.degrees(frames.beam_altitude), ref["beam_altitude_deg"])
    np.testing.assert_allclose(np.degrees(frames.beam_azimuth), ref["beam_azimuth_deg"])
    cloud = frames[0]
    # far points: the beam origin (15.8 mm off axis) and the 36.2 mm lidar-to-sensor
    # offset change the angle by < 0.01 deg beyond 10 m
    p = cloud.points.astype(np.float64) - [0, 0, 0.03618]
    r = np.linalg.norm(p, axis=1)
    far = r > 10
    elev = np.degrees(np.arcsin(p[:, 2] / r))
    for ring in np.unique(cloud.ring[far]):
        pick = far & (cloud.ring == ring)
        assert np.median(elev[pick]) == pytest.approx(ref["beam_altitude_deg"][ring], abs=0.02)


def test_metadata_beside_the_pcap_or_given(tmp_path, capture):
    pcap, meta, ref = capture
    by_default = read_ouster_pcap(pcap)[0]  # SCAN.json beside SCAN.pcap
    alone = tmp_path / "scan.pcap"
    shutil.copy(pcap, alone)
    with pytest.raises(FileNotFoundError) as e:
        read_ouster_pcap(alone)
    message = str(e.value)
    assert "\n" not in message and "scan.json" in message and "--metadata" in message
    given = read_ouster_pcap(alone, meta)[0]
    np.testing.assert_array_equal(given.points, by_default.points)


def _one_line_value_error(call, *words):
    with pytest.raises(ValueError) as e:
        call()
    message = str(e.value)
    assert "\n" not in message, message
    for word in words:
        assert word in message, message


def test_bad_metadata_and_captures(tmp_path, capture):
    pcap, meta, _ = capture
    (tmp_path / "broken.json").write_text('{"beam_altitude_angles": [')
    _one_line_value_error(lambda: read_ouster_pcap(pcap, tmp_path / "broken.json"),
                          "broken.json: not usable Ouster sensor metadata")
    (tmp_path / "other.json").write_text('{"hello": 1}')
    _one_line_value_error(lambda: read_ouster_pcap(pcap, tmp_path / "other.json"),
                          "other.json: not usable Ouster sensor metadata", "columns_per_frame")
    doc = json.loads(meta.read_text())  # another mode than the capture's
    doc.update(lidar_mode="2048x10")
    doc["data_format"].update(columns_per_frame=2048, column_window=[0, 2047])
    (tmp_path / "2048.json").write_text(json.dumps(doc))
    _one_line_value_error(lambda: read_ouster_pcap(pcap, tmp_path / "2048.json"),
                          "no full frame in 1 frame(s)", "2048.json (lidar_mode 2048x10)")
    (tmp_path / "cut.pcap").write_bytes(pcap.read_bytes()[:200_000])
    _one_line_value_error(lambda: read_ouster_pcap(tmp_path / "cut.pcap", meta),
                          "cut.pcap: no full frame in 1 frame(s): the capture is truncated")
    (tmp_path / "junk.pcap").write_bytes(b"\0junk" * 100)
    _one_line_value_error(lambda: read_ouster_pcap(tmp_path / "junk.pcap", meta),
                          "junk.pcap: cannot read it as an Ouster capture")
    with pytest.raises(FileNotFoundError, match="Ouster metadata JSON not found"):
        read_ouster_pcap(pcap, tmp_path / "none.json")
    with pytest.raises(FileNotFoundError, match="Ouster pcap not found"):
        read_ouster_pcap(tmp_path / "none.pcap", meta)


def test_missing_extra_is_a_one_line_install_hint(capture, monkeypatch):
    pcap, meta, _ = capture
    monkeypatch.setitem(sys.modules, "ouster.sdk", None)
    with pytest.raises(ImportError) as e:
        read_ouster_pcap(pcap, meta)
    assert "\n" not in str(e.value) and 'pip install "jaxfuse[ouster]"' in str(e.value)

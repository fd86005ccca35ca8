"""Raw Velodyne VLP-16 packets (1206-byte UDP payloads) decoded in numpy.

A packet holds 12 blocks of 100 bytes (flag ``0xFFEE``, azimuth in 0.01 degree, then
two firing sequences of 16 lasers, each a uint16 distance and a uint8 reflectivity),
a uint32 timestamp (microseconds past the hour) and two factory bytes (return mode
``0x37`` strongest, ``0x38`` last, ``0x39`` dual; product ``0x22`` = VLP-16).

Output frame as in the ROS velodyne driver: x forward, y left, z up; azimuth runs
clockwise seen from above, so ``x = d cos(e) cos(a)``, ``y = -d cos(e) sin(a)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._common import require_file
from ._pcd import PointCloud

__all__ = ["Vlp16Calibration", "decode_vlp16_packets", "read_vlp16_calibration",
           "split_rotations", "take_points"]

PACKET_BYTES = 1206
_BLOCK_FLAG = 0xEEFF  # bytes FF EE read as little-endian uint16
_FIRING_US = 2.304  # between two lasers of one sequence
_SEQUENCE_US = 55.296  # between the two sequences of a block
_BLOCK_US = 2 * _SEQUENCE_US
_RETURN_MODES = {0x37: "strongest", 0x38: "last", 0x39: "dual"}
_VLP16 = 0x22


@dataclass(frozen=True)
class Vlp16Calibration:
    """Per-laser table of a VLP-16 (radians, metres), indexed by laser id 0..15.

    ``vert_correction`` is each laser's elevation, ``rot_correction`` an azimuth
    offset, ``dist_correction`` an additive range offset, ``vert_offset`` /
    ``horiz_offset`` the laser's displacement from the rotation axis.
    """

    vert_correction: np.ndarray
    rot_correction: np.ndarray
    dist_correction: np.ndarray
    vert_offset: np.ndarray
    horiz_offset: np.ndarray
    distance_resolution: float = 0.002

    @classmethod
    def default(cls) -> "Vlp16Calibration":
        """The nominal VLP-16 table: elevations -15, 1, -13, 3, ... 15 degrees."""
        elev = np.radians(np.where(np.arange(16) % 2 == 0, -15 + np.arange(16), np.arange(16)))
        zero = np.zeros(16)
        return cls(elev, zero, zero, zero, zero)

    @property
    def channel(self) -> np.ndarray:
        """``(16,)`` rank of each laser by elevation (0 = lowest), the usual ring id."""
        return np.argsort(np.argsort(self.vert_correction, kind="stable"), kind="stable")


def read_vlp16_calibration(path) -> Vlp16Calibration:
    """Read a ROS velodyne_pointcloud calibration YAML (``lasers:`` list, 16 entries).

    Two-point distance corrections (``dist_correction_x/_y``, ``focal_*``, used by
    the HDL-64) must be zero, since they are not applied.
    """
    path = require_file(path, "Velodyne calibration file")
    try:
        from ruamel.yaml import YAML, YAMLError
    except ImportError:
        raise ImportError(f"{path}: reading the calibration needs ruamel.yaml: "
                          'pip install "jaxfuse[io]"') from None
    try:
        doc = YAML(typ="safe").load(path.read_text())
    except YAMLError as err:
        raise ValueError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    lasers = doc.get("lasers") if isinstance(doc, dict) else None
    if not isinstance(lasers, list) or len(lasers) != 16:
        raise ValueError(f"{path}: expected a 'lasers' list of 16 entries for a VLP-16, got "
                         f"{len(lasers) if isinstance(lasers, list) else 'none'}")
    table = {k: np.zeros(16) for k in ("vert_correction", "rot_correction", "dist_correction",
                                       "vert_offset_correction", "horiz_offset_correction")}
    for entry in lasers:
        if not isinstance(entry, dict) or entry.get("laser_id") not in range(16):
            raise ValueError(f"{path}: laser entry without a laser_id in 0..15: {entry!r:.60}")
        for key in table:
            table[key][entry["laser_id"]] = float(entry.get(key, 0.0))
        for key in ("dist_correction_x", "dist_correction_y", "focal_distance", "focal_slope"):
            if float(entry.get(key, 0.0)) != 0.0:
                raise ValueError(f"{path}: laser {entry['laser_id']} has {key} != 0; two-point "
                                 "distance corrections are not supported (HDL-64 tables)")
    return Vlp16Calibration(table["vert_correction"], table["rot_correction"],
                            table["dist_correction"], table["vert_offset_correction"],
                            table["horiz_offset_correction"],
                            float(doc.get("distance_resolution", 0.002)))


def _check_packets(packets) -> np.ndarray:
    packets = np.asarray(packets, dtype=np.uint8)
    if packets.ndim != 2 or packets.shape[1] != PACKET_BYTES:
        raise ValueError(f"packets must have shape (P, {PACKET_BYTES}), got {packets.shape}")
    blocks = packets[:, :1200].reshape(-1, 12, 100)
    flags = blocks[:, :, 0].astype(np.uint16) | blocks[:, :, 1].astype(np.uint16) << 8
    if len(packets) and np.any(flags != _BLOCK_FLAG):
        bad = int(np.flatnonzero((flags != _BLOCK_FLAG).any(axis=1))[0])
        raise ValueError(f"packet {bad} is not a Velodyne data packet (block flag != 0xFFEE)")
    if len(packets) and np.any(packets[:, 1205] != _VLP16):
        raise ValueError(f"packets come from product 0x{int(packets[0, 1205]):02X}, not a "
                         "VLP-16 (0x22)")
    modes = set(np.unique(packets[:, 1204]).tolist())
    if not modes <= set(_RETURN_MODES) or len(modes) > 1:
        raise ValueError(f"unknown or mixed return modes {sorted(modes)} (expected one of "
                         "0x37, 0x38, 0x39)")
    return packets


def decode_vlp16_packets(packets, calibration: Vlp16Calibration | None = None, *,
                         min_range: float = 0.3, max_range: float = 200.0,
                         packet_stamps_ns=None) -> PointCloud:
    """Decode VLP-16 data packets into a point cloud.

    Args:
        packets: ``(P, 1206)`` uint8 packet payloads, in time order.
        calibration: per-laser table; the nominal one when None.
        min_range, max_range: keep returns with ``min_range < distance < max_range``
            (metres); a zero distance means no return.
        packet_stamps_ns: optional ``(P,)`` int receive time of each packet; then
            the ``time`` field is absolute (ns), else relative to each packet's start.

    Returns:
        A :class:`PointCloud` in firing order, with fields ``x y z intensity distance
        azimuth elevation`` (float32; angles in radians, azimuth clockwise in
        [0, 2 pi)), ``laser_id`` and ``channel`` (uint16; ``channel`` sorts lasers by
        elevation, 0 = lowest, and becomes ``ring``), ``return_type`` (uint8: 0 the only
        return, or both dual returns identical; 1 the last return; 2 the other dual
        return) and ``time`` (int64 ns). ``index`` points into the ``(12 P, 32)`` grid
        of (block, firing) slots.

    Each firing's azimuth is interpolated between its block's azimuth and the next
    block's, by firing time (VLP-16 manual). TIER IV's nebula driver skips this for
    the second-to-last block of each dual-return packet and gives the strongest-return
    blocks the next pair's azimuth; its clouds differ from ours there by up to 0.4 deg.
    """
    calib = calibration if calibration is not None else Vlp16Calibration.default()
    packets = _check_packets(packets)
    n_packets = len(packets)
    dual = n_packets > 0 and packets[0, 1204] == 0x39
    blocks = packets[:, :1200].reshape(n_packets, 12, 100)
    azimuth = (blocks[:, :, 2].astype(np.int64) | blocks[:, :, 3].astype(np.int64) << 8)
    data = blocks[:, :, 4:].reshape(n_packets, 12, 32, 3)
    raw = data[..., 0].astype(np.int64) | data[..., 1].astype(np.int64) << 8
    reflectivity = data[..., 2]

    # Azimuth gap of each block to the next block that fires later in the same
    # packet (dual mode: block pairs share an azimuth); the packet's final block(s)
    # reuse the gap before them, as the Velodyne driver does.
    step = 2 if dual else 1
    gap = np.zeros_like(azimuth)
    gap[:, :-step] = (azimuth[:, step:] - azimuth[:, :-step]) % 36000
    gap[:, -step:] = gap[:, -2 * step:-step]
    az, gap = azimuth.reshape(-1), gap.reshape(-1)
    firing_us = (np.arange(32) // 16) * _SEQUENCE_US + (np.arange(32) % 16) * _FIRING_US
    slot_az = az[:, None] + gap[:, None] * firing_us[None, :] / _BLOCK_US  # 0.01 degree
    laser = np.tile(np.arange(16), 2)
    rot = np.radians(slot_az / 100.0) - calib.rot_correction[laser][None, :]
    rot = np.mod(rot, 2 * np.pi)

    block_in_packet = np.tile(np.arange(12), n_packets)
    block_us = (block_in_packet // step) * _BLOCK_US
    time_ns = np.rint((block_us[:, None] + firing_us[None, :]) * 1e3).astype(np.int64)
    if packet_stamps_ns is not None:
        stamps = np.asarray(packet_stamps_ns, dtype=np.int64).reshape(-1)
        if stamps.shape != (n_packets,):
            raise ValueError(f"packet_stamps_ns must have shape ({n_packets},), got "
                             f"{stamps.shape}")
        time_ns = time_ns + np.repeat(stamps, 12)[:, None]

    raw = raw.reshape(-1, 32)
    reflectivity = reflectivity.reshape(-1, 32)
    distance = raw * calib.distance_resolution + calib.dist_correction[laser][None, :]
    return_type = np.zeros(raw.shape, np.uint8)
    keep = (raw > 0) & (distance > min_range) & (distance < max_range)
    if dual:
        last, other = raw[0::2], raw[1::2]  # even blocks: last return; odd: strongest/second
        same = last == other
        return_type[0::2] = np.where(same, 0, 1)
        return_type[1::2] = np.where(same, 0, 2)
        keep[1::2] &= ~same  # identical returns are kept once
    index = np.flatnonzero(keep.reshape(-1))
    slot = index % 32
    elev = calib.vert_correction[laser[slot]]
    d = distance.reshape(-1)[index]
    r = rot.reshape(-1)[index]
    v_off, h_off = calib.vert_offset[laser[slot]], calib.horiz_offset[laser[slot]]
    xy = d * np.cos(elev) - v_off * np.sin(elev)
    x = xy * np.cos(r) + h_off * np.sin(r)
    y = -xy * np.sin(r) + h_off * np.cos(r)
    z = d * np.sin(elev) + v_off * np.cos(elev)
    points = np.stack([x, y, z], axis=1).astype(np.float32)
    channel = calib.channel[laser[slot]].astype(np.uint16)
    fields = {
        "x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
        "intensity": reflectivity.reshape(-1)[index].astype(np.float32),
        "distance": d.astype(np.float32), "azimuth": r.astype(np.float32),
        "elevation": elev.astype(np.float32),
        "laser_id": laser[slot].astype(np.uint16), "channel": channel,
        "return_type": return_type.reshape(-1)[index],
        "time": time_ns.reshape(-1)[index],
    }
    return PointCloud(points, fields, channel.astype(np.int32), fields["intensity"], index,
                      (12 * n_packets, 32))


def take_points(cloud: PointCloud, select) -> PointCloud:
    """The sub-cloud of ``cloud`` at ``select`` (indices or boolean mask)."""
    fields = {k: v[select] for k, v in cloud.fields.items()}
    return PointCloud(cloud.points[select], fields,
                      None if cloud.ring is None else cloud.ring[select],
                      None if cloud.intensity is None else cloud.intensity[select],
                      cloud.index[select], cloud.shape)


def split_rotations(cloud: PointCloud, *, cut_azimuth: float = 0.0
                    ) -> tuple[list[PointCloud], int]:
    """Cut a decoded packet stream into full rotations.

    A rotation ends where the azimuth, measured from ``cut_azimuth`` (radians,
    clockwise as in the ``azimuth`` field), wraps around. Only rotations with a cut
    at both ends are returned; the partial pieces before the first cut and after
    the last are dropped and counted.

    Returns:
        ``(rotations, n_partial)``: complete rotations in time order, and the number
        of partial pieces dropped (0, 1 or 2).
    """
    if "azimuth" not in cloud.fields:
        raise ValueError("cloud has no 'azimuth' field; decode it with decode_vlp16_packets")
    rel = np.mod(cloud.fields["azimuth"].astype(np.float64) - cut_azimuth, 2 * np.pi)
    cuts = np.flatnonzero(np.diff(rel) < -np.pi) + 1
    if len(cuts) == 0:
        return [], int(len(rel) > 0)
    pieces = [take_points(cloud, slice(a, b)) for a, b in zip(cuts[:-1], cuts[1:])]
    n_partial = int(cuts[0] > 0) + int(cuts[-1] < len(rel))
    return pieces, n_partial

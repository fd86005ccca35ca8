"""Velodyne lidar packets of every spinning model, decoded by ``velodyne-decoder``.

The library detects the model (VLP-16, Puck Hi-Res, VLP-32A/B/C, HDL-32E, HDL-64E
S1-S3, VLS-128) and the rotation rate from the packets, and applies each model's
firing timing and calibration. jaxfuse reads the packets (ROS bags through
``rosbags``, pcap captures through ``dpkt``), checks them, and groups them into
rotations: a rotation ends at the packet whose azimuth passes ``cut_azimuth``, as
the ROS driver cuts them (the packet that spans the cut belongs to the rotation it
ends). Output frame as in the ROS driver: x forward, y left, z up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._common import require_file
from ._pcd import PointCloud

__all__ = ["VelodyneScans", "decode_velodyne_packets", "read_velodyne_calibration",
           "read_velodyne_pcap"]

PACKET_BYTES = 1206
_RETURN_MODES = range(0x37, 0x3D)  # strongest, last, dual, and the VLS-128 variants
_INSTALL = 'pip install "jaxfuse[velodyne]"'


def velodyne_decoder():
    """The ``velodyne_decoder`` module, or a one-line ImportError naming the extra."""
    try:
        import velodyne_decoder
    except ImportError:
        raise ImportError(f"decoding Velodyne packets needs velodyne-decoder: {_INSTALL}"
                          ) from None
    return velodyne_decoder


def read_velodyne_calibration(path):
    """A ROS ``velodyne_pointcloud`` / VeloView calibration YAML as a
    ``velodyne_decoder.Calibration`` (a ``lasers:`` list with ``laser_id``,
    ``vert_correction``, ... in radians and metres; ``num_lasers`` and
    ``distance_resolution`` default to the list's length and 0.002 m)."""
    import yaml

    vd = velodyne_decoder()
    path = require_file(path, "Velodyne calibration file")
    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    lasers = doc.get("lasers") if isinstance(doc, dict) else None
    if not isinstance(lasers, list) or not lasers:
        raise ValueError(f"{path}: expected a Velodyne calibration with a 'lasers' list")
    ids = [entry.get("laser_id") if isinstance(entry, dict) else None for entry in lasers]
    if not all(isinstance(i, int) for i in ids) or sorted(ids) != list(range(len(lasers))):
        raise ValueError(f"{path}: the 'lasers' entries must have laser_id 0..{len(lasers) - 1}, "
                         "each once")
    doc = {"distance_resolution": 0.002, **doc, "num_lasers": len(lasers)}
    try:
        return vd.Calibration.from_string(yaml.safe_dump(doc))
    except RuntimeError as err:
        raise ValueError(f"{path}: not a usable Velodyne calibration ({err})") from None


def _calibration(calibration):
    if calibration is None or type(calibration).__name__ == "Calibration":
        return calibration
    return read_velodyne_calibration(calibration)


def check_packets(packets, *, where: str) -> np.ndarray:
    """``(P, 1206)`` uint8 data packets, or a one-line ``ValueError``."""
    packets = np.asarray(packets, dtype=np.uint8)
    if packets.ndim != 2 or packets.shape[1] != PACKET_BYTES:
        raise ValueError(f"{where}: packets must have shape (P, {PACKET_BYTES}), got "
                         f"{packets.shape}")
    flags = packets[:, :1200].reshape(len(packets), 12, 100)[:, :, :2]
    bad = ~((flags[..., 0] == 0xFF) & np.isin(flags[..., 1], (0xEE, 0xDD, 0xCC, 0xBB)))
    if bad.any():
        raise ValueError(f"{where}: packet {int(np.flatnonzero(bad.any(axis=1))[0])} is not a "
                         "Velodyne data packet (a block flag is not 0xFFEE/DD/CC/BB)")
    if len(packets) and not _is_hdl64e(packets):  # HDL-64E: these two bytes are status
        modes = np.unique(packets[:, 1204])
        if not np.isin(modes, _RETURN_MODES).all():
            raise ValueError(f"{where}: unknown return mode byte(s) "
                             f"{', '.join(f'0x{m:02X}' for m in modes)} (expected 0x37-0x3C)")
    return packets


def _is_hdl64e(packets: np.ndarray) -> bool:
    """HDL-64E packets end in status bytes that change from packet to packet; the
    other models end in a constant return mode and product id (velodyne-decoder's test)."""
    tail = packets[:5, 1204:]
    return len(tail) == 5 and bool(np.any(tail != tail[0]))


def _hdl64e_calibration(packets: np.ndarray, where: str):
    """An HDL-64E's model and calibration from the status bytes of its packets."""
    import yaml

    vd = velodyne_decoder()
    try:
        status = vd.hdl64e.read_status_info(p.tobytes() for p in packets)
        calib = vd.hdl64e.status_info_to_calib_dict(status)
    except (ValueError, KeyError) as err:
        raise ValueError(f"{where}: HDL-64E packets, but their status bytes hold no calibration "
                         f"({err}); pass calibration=YAML") from None
    if calib["status"]["Calibration Time"] is None or \
            [laser["laser_id"] for laser in calib["lasers"]] != list(range(64)):
        raise ValueError(f"{where}: HDL-64E packets, but their status bytes hold no complete "
                         "calibration; pass calibration=YAML")
    model = vd.Model.HDL64E_S2 if calib["status"]["Model"] == "S2" else vd.Model.HDL64E_S3
    return model, vd.Calibration.from_string(yaml.dump(calib))


def decode_velodyne_packets(packets, stamps_ns, *, calibration=None, model=None,
                            min_range: float = 0.1, max_range: float = 200.0,
                            where: str = "packets") -> PointCloud:
    """Decode Velodyne data packets (any spinning model) into one cloud.

    Args:
        packets: ``(P, 1206)`` uint8 UDP payloads in time order, P >= 1.
        stamps_ns: ``(P,)`` int receive time of each packet (ns).
        calibration: a calibration YAML path or ``velodyne_decoder.Calibration``;
            None: the library's table for the detected model (for an HDL-64E, the
            one its packets carry).
        model: a ``velodyne_decoder.Model``; None: detected from the packets.
        min_range, max_range: returns kept, in metres.
        where: names the source in error messages.

    Returns:
        A :class:`PointCloud` with fields ``x y z intensity`` (float32), ``ring``
        (uint16: laser id ordered by elevation, 0 = lowest, as the ROS driver numbers
        it) and ``time`` (float32 s since the first packet).
    """
    return _decode(packets, stamps_ns, calibration=calibration, model=model,
                   min_range=min_range, max_range=max_range, where=where)[0]


def _decode(packets, stamps_ns, *, calibration, model, min_range, max_range, where):
    """:func:`decode_velodyne_packets`, and the model the library decoded."""
    vd = velodyne_decoder()
    packets = check_packets(packets, where=where)
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if len(packets) == 0 or stamps.shape != (len(packets),):
        raise ValueError(f"{where}: need P >= 1 packets and P stamps, got {len(packets)} "
                         f"packets and {stamps.shape[0]} stamps")
    calibration = _calibration(calibration)
    if calibration is None and model is None and _is_hdl64e(packets):
        model, calibration = _hdl64e_calibration(packets, where)
    config = vd.Config(model=model, calibration=calibration, min_range=min_range,
                       max_range=max_range, timestamp_first_packet=True)
    vector = vd.PacketVector([vd.VelodynePacket(int(t) * 1e-9, p.tobytes())
                              for t, p in zip(stamps, packets)])
    decoder = vd.ScanDecoder(config)
    try:
        _, cloud = decoder.decode(vector, True)
    except RuntimeError as err:  # e.g. "Data from an unsupported Velodyne model"
        raise ValueError(f"{where}: {err}") from None
    points = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float32)
    fields = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
              "intensity": cloud["intensity"].astype(np.float32),
              "ring": cloud["ring"].astype(np.uint16),
              "time": cloud["time"].astype(np.float32)}
    cloud = PointCloud(points, fields, fields["ring"].astype(np.int32), fields["intensity"])
    return cloud, decoder.model_id


def _model_name(model) -> str:
    """``Model.VLP32C`` -> ``"VLP-32C"``."""
    name = getattr(model, "name", str(model))
    for prefix in ("HDL", "VLP", "VLS"):
        if name.startswith(prefix) and not name.startswith(prefix + "-"):
            name = f"{prefix}-{name[len(prefix):]}"
    return name.replace("_", " ").replace("PuckHiRes", "Puck Hi-Res")


class VelodyneScans:
    """Full rotations of a Velodyne packet stream, decoded one at a time.

    ``scans[i]`` is a :class:`PointCloud` (fields ``x y z intensity ring time``, see
    :func:`decode_velodyne_packets`); iterating yields them in time order.
    ``stamps_ns`` ``(S,)``: receive time of each rotation's first packet; ``model``:
    the sensor, from the packets; ``report``: lines about dropped partial rotations,
    gaps in the stream and damage. Made by :func:`read_velodyne_bag` and
    :func:`read_velodyne_pcap`.
    """

    def __init__(self, packets, stamps_ns, *, calibration=None, cut_azimuth: float = 0.0,
                 min_range: float = 0.1, max_range: float = 200.0, source: str = "packets",
                 problem: str | None = None):
        velodyne_decoder()  # the missing extra is said here, not at the first rotation
        self.source = source
        packets = check_packets(packets, where=source)
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        if len(packets) == 0:
            raise ValueError(f"{source}: no Velodyne data packets")
        self._packets, self._stamps = packets, stamps
        self._options = {"calibration": _calibration(calibration), "model": None,
                         "min_range": min_range, "max_range": max_range}
        if self._options["calibration"] is None and _is_hdl64e(packets):
            self._options["model"], self._options["calibration"] = \
                _hdl64e_calibration(packets, source)
        # a few packets decoded now: an unsupported model is an error here, not later
        # (16, so that an HDL-64E's changing status bytes are seen as such)
        _, model = _decode(packets[:16], stamps[:16], where=source, **self._options)
        self.model = _model_name(model)
        self._groups, n_partial = _rotations(packets, cut_azimuth)
        self.stamps_ns = np.array([stamps[a] for a, _ in self._groups], np.int64)
        self.report = [f"{len(packets)} {self.model} packets, {len(self._groups)} full "
                       "rotations" + (f", {n_partial} partial rotation(s) at the ends dropped"
                                      if n_partial else "")]
        gaps = np.diff(stamps)
        if len(gaps) > 2:
            typical = np.median(gaps)
            big = gaps > 3 * typical
            if big.any():
                lost = int(np.sum(np.round(gaps[big] / typical) - 1))
                self.report.append(f"{int(big.sum())} gap(s) in the packet stream (largest "
                                   f"{gaps.max() / 1e6:.1f} ms, about {lost} packets lost); "
                                   "the rotations around them are incomplete")
        if problem:
            self.report.append(problem)
        if not self._groups:
            raise ValueError(f"{source}: no full rotation in {len(packets)} packets")

    def __len__(self) -> int:
        return len(self._groups)

    def __getitem__(self, i: int) -> PointCloud:
        if not -len(self) <= i < len(self):
            raise IndexError(f"rotation {i} out of range for {len(self)} rotations")
        a, b = self._groups[i % len(self)]
        return decode_velodyne_packets(self._packets[a:b], self._stamps[a:b],
                                       where=f"{self.source}: rotation {i % len(self)}",
                                       **self._options)

    def __iter__(self):
        return (self[i] for i in range(len(self)))


def _rotations(packets: np.ndarray, cut_azimuth: float) -> tuple[list[tuple[int, int]], int]:
    """``[(first, end)]`` packet ranges of the full rotations, and the number of
    partial pieces dropped. A rotation ends with the packet after which the azimuth
    (first block, 0.01 deg, from ``cut_azimuth`` radians) wraps. The first and the last
    piece count as full when they start (end) within 1.25 packets of the cut."""
    azimuth = packets[:, 2].astype(np.int64) | packets[:, 3].astype(np.int64) << 8
    cut = int(round(np.degrees(cut_azimuth) * 100)) % 36000
    rel = (azimuth - cut) % 36000
    advance = np.diff(rel)
    ends = list(np.flatnonzero(advance < -18000) + 1)
    bounds = [0] + ends + [len(packets)]
    pieces = list(zip(bounds[:-1], bounds[1:]))
    full = [True] * len(pieces)
    if len(rel) > 1:
        first_step, last_step = rel[1] - rel[0], rel[-1] - rel[-2]
        full[0] = full[0] and 0 < first_step and rel[0] < first_step
        full[-1] = full[-1] and 0 < last_step and rel[-1] + last_step >= 36000
    else:
        full = [False]
    return [p for p, ok in zip(pieces, full) if ok], full.count(False)


def read_velodyne_pcap(path, *, calibration=None, cut_azimuth: float = 0.0,
                       min_range: float = 0.1, max_range: float = 200.0) -> VelodyneScans:
    """The full rotations of a Velodyne ``.pcap`` capture (libpcap format).

    Every UDP payload of 1206 bytes is taken as a data packet (position and
    telemetry packets are smaller); the capture's time stamps become ``stamps_ns``.
    A capture that ends inside a record keeps what came before (``report`` says so).
    ``calibration``, ``cut_azimuth`` (radians, clockwise from x as the sensor counts
    azimuth), ``min_range``/``max_range`` (m): as for :func:`read_velodyne_bag`.
    """
    velodyne_decoder()
    path = require_file(path, "pcap file")
    packets, stamps, problem = [], [], None
    try:
        for stamp, frame in _pcap_records(path):
            payload = _udp_payload(frame)
            if payload is not None and len(payload) == PACKET_BYTES:
                packets.append(np.frombuffer(payload, np.uint8))
                stamps.append(stamp)
    except _Truncated as err:
        problem = f"{err}; the {len(packets)} Velodyne packets before it are used"
    if not packets:
        raise ValueError(f"{path}: no Velodyne data packets (UDP payloads of {PACKET_BYTES} "
                         "bytes) in the capture" + (f"; {problem}" if problem else ""))
    return VelodyneScans(np.stack(packets), np.asarray(stamps, np.int64),
                         calibration=calibration, cut_azimuth=cut_azimuth,
                         min_range=min_range, max_range=max_range, source=str(path),
                         problem=problem)


class _Truncated(Exception):
    pass


_PCAP_MAGIC = {b"\xd4\xc3\xb2\xa1": ("<", 1000), b"\xa1\xb2\xc3\xd4": (">", 1000),
               b"\x4d\x3c\xb2\xa1": ("<", 1), b"\xa1\xb2\x3c\x4d": (">", 1)}


def _pcap_records(path: Path):
    """``(stamp_ns, frame bytes)`` of each record of a libpcap file (micro- or
    nanosecond stamps, either byte order); raises ``_Truncated`` where it ends early."""
    import struct

    blob = path.read_bytes()
    if blob[:4] not in _PCAP_MAGIC:
        hint = " (pcapng: convert it with editcap -F pcap)" if blob[:4] == b"\x0a\x0d\x0d\x0a" \
            else ""
        raise ValueError(f"{path}: not a pcap capture (no libpcap magic number){hint}")
    order, to_ns = _PCAP_MAGIC[blob[:4]]
    pos = 24
    while pos < len(blob):
        if pos + 16 > len(blob):
            raise _Truncated(f"capture ends inside a record header at byte {pos}")
        sec, frac, size, _ = struct.unpack_from(order + "IIII", blob, pos)
        if pos + 16 + size > len(blob):
            raise _Truncated(f"capture ends inside a record at byte {pos}")
        yield sec * 1_000_000_000 + frac * to_ns, blob[pos + 16:pos + 16 + size]
        pos += 16 + size


def _udp_payload(frame: bytes) -> bytes | None:
    """The UDP payload of an Ethernet (or Linux cooked) frame, else None."""
    import dpkt

    for kind in (dpkt.ethernet.Ethernet, dpkt.sll.SLL):
        try:
            ip = kind(frame).data
        except (dpkt.dpkt.UnpackError, IndexError):
            continue
        udp = getattr(ip, "data", None)
        if isinstance(udp, dpkt.udp.UDP):
            return bytes(udp.data)
    return None


def velodyne_scans_of_bag(bag, topic: str, msgtype: str, **options) -> VelodyneScans:
    """All packets of ``topic`` in an open bag (``_rosbag._Bag``) as rotations."""
    packets, stamps = [], []
    for _, _, raw in bag.iter_raw({topic}):
        msg = bag.deserialize(raw, msgtype)
        for p in msg.packets:
            packets.append(np.asarray(p.data, np.uint8))
            stamps.append(int(p.stamp.sec) * 1_000_000_000 + int(p.stamp.nanosec))
    if not packets:
        raise ValueError(f"{bag.path}: topic {topic!r} has no packets")
    return VelodyneScans(np.stack(packets), np.asarray(stamps, np.int64),
                         source=f"{Path(bag.path)} {topic}", problem=bag.problem, **options)

"""ROS 1 and ROS 2 bags (via ``rosbags``): synchronised frames and Velodyne recordings.

:class:`RosbagSource` is a dataset adapter: give it the topics you want under short
names, it indexes the bag once (time stamps only), pairs every message of the
reference topic with the nearest message of each other topic within a tolerance,
and decodes one frame per ``source[i]``. What could not be paired, and where a
damaged bag ends, is listed in ``source.report`` (lines of text, as for the other
sources; the numbers are in ``source.sync``).

A ROS 1 bag whose index is missing (recording killed, file truncated) is read by a
sequential scan of its records, so the messages before the damage are still used; a
ROS 2 sqlite bag without ``metadata.yaml`` is read from its ``.db3`` files directly.
A physically truncated ``.db3`` cannot be read (sqlite refuses it): a one-line error.
"""

from __future__ import annotations

import bz2
import sqlite3
import struct
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._common import data_files
from ._pcd import PointCloud
from ._rosmsg import (camera_info_to_numpy, compressed_image_to_numpy, image_to_numpy,
                      laserscan_to_numpy, pointcloud2_to_numpy)
from ._velodyne import VelodyneScans, decode_velodyne_packets, velodyne_scans_of_bag
from ._velodyne import _calibration as velodyne_calibration_of

__all__ = ["BagFrame", "RosbagSource", "SyncReport", "match_nearest", "read_velodyne_bag"]

_VELODYNE_DEFS = {
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    "velodyne_msgs/msg/VelodyneScan": ("std_msgs/Header header\n"
                                       "velodyne_msgs/VelodynePacket[] packets\n"),
}
LASERSCAN = "sensor_msgs/msg/LaserScan"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
_SUPPORTED = (LASERSCAN, POINTCLOUD2, IMAGE, COMPRESSED_IMAGE, CAMERA_INFO, VELODYNE_SCAN)


def _rosbags():
    try:
        import rosbags.highlevel
        import rosbags.typesys
    except ImportError:
        raise ImportError('reading ROS bags needs the rosbags package: pip install "jaxfuse[io]"'
                          ) from None
    return rosbags


def _typestore(ros1: bool):
    typesys = _rosbags().typesys
    store = typesys.get_typestore(typesys.Stores.ROS1_NOETIC if ros1 else typesys.Stores.LATEST)
    types = {}
    for name, text in _VELODYNE_DEFS.items():
        types.update(typesys.get_types_from_msg(text, name))
    store.register(types)
    return store


def _normalise_type(msgtype: str) -> str:
    """``pkg/Type`` (ROS 1 spelling) -> ``pkg/msg/Type``."""
    pkg, _, name = msgtype.rpartition("/")
    return msgtype if pkg.endswith("/msg") else f"{pkg}/msg/{name}"


class _Ros1Salvage:
    """Sequential reader of a ROS 1 bag without a usable index (v2.0 record format)."""

    def __init__(self, path: Path):
        blob = path.read_bytes()
        if not blob.startswith(b"#ROSBAG V2.0\n"):
            raise ValueError(f"{path}: not a ROS 1 bag (no '#ROSBAG V2.0' magic)")
        self.connections: dict[int, tuple[str, str, str]] = {}
        self.messages: list[tuple[int, int, bytes]] = []
        self.problem = None
        try:
            self._records(memoryview(blob)[13:], base=13)
        except _Truncated as err:
            self.problem = str(err)
        if self.problem is None:
            self.problem = "bag index missing"

    def _records(self, buf: memoryview, *, base: int) -> None:
        """Parse the records in ``buf`` (which starts at file byte ``base``)."""
        pos = 0
        while pos < len(buf):
            if pos + 4 > len(buf):
                raise _Truncated(f"file ends inside a record header at byte {base + pos}")
            (hlen,) = struct.unpack_from("<I", buf, pos)
            if pos + 8 + hlen > len(buf):
                raise _Truncated(f"file ends inside a record header at byte {base + pos}")
            header = self._header(buf[pos + 4:pos + 4 + hlen])
            (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
            start = pos + 8 + hlen
            data = buf[start:start + dlen]
            complete = start + dlen <= len(buf)
            op = header.get("op", b"\x00")[0]
            if op == 0x05:  # chunk
                self._chunk(header, data, complete, base=base + start)
            elif op == 0x07 and complete:  # connection
                fields = self._header(data)
                (conn,) = struct.unpack("<I", header["conn"])
                self.connections[conn] = (header["topic"].decode(),
                                          _normalise_type(fields["type"].decode()),
                                          fields.get("message_definition", b"").decode())
            elif op == 0x02 and complete:  # message
                (conn,) = struct.unpack("<I", header["conn"])
                sec, nsec = struct.unpack("<II", header["time"])
                self.messages.append((conn, sec * 1_000_000_000 + nsec, bytes(data)))
            if not complete:
                raise _Truncated(f"file ends inside a {'chunk' if op == 5 else 'record'} "
                                 f"starting at byte {base + pos}")
            pos = start + dlen

    def _chunk(self, header: dict, data: memoryview, complete: bool, *, base: int) -> None:
        """Parse a chunk's records; a truncated last chunk yields what it holds."""
        kind = header.get("compression", b"none").decode()
        try:
            if kind == "none":
                body = data
            elif kind == "bz2":
                body = memoryview(bz2.BZ2Decompressor().decompress(bytes(data)))
            elif kind == "lz4":
                import lz4.frame

                body = memoryview(lz4.frame.LZ4FrameDecompressor().decompress(bytes(data)))
            else:
                raise _Truncated(f"unknown chunk compression {kind!r} at byte {base}")
        except (OSError, EOFError, RuntimeError, ValueError):
            raise _Truncated(f"{kind} chunk at byte {base} does not decompress") from None
        try:
            self._records(body, base=base)
        except _Truncated:
            if complete:
                raise

    @staticmethod
    def _header(buf: memoryview) -> dict[str, bytes]:
        fields, pos = {}, 0
        while pos + 4 <= len(buf):
            (n,) = struct.unpack_from("<I", buf, pos)
            name, _, value = bytes(buf[pos + 4:pos + 4 + n]).partition(b"=")
            fields[name.decode(errors="replace")] = value
            pos += 4 + n
        return fields


class _Truncated(Exception):
    pass


class _Ros2Sqlite:
    """Direct reader of ROS 2 sqlite3 files whose ``metadata.yaml`` is missing or cannot
    be read (a recorder that was killed before closing the bag)."""

    def __init__(self, path: Path, why: str = "without metadata.yaml"):
        files = [path] if path.is_file() else data_files(path, "*.db3")
        self.connections: dict[str, tuple[str, str, str]] = {}
        self.messages: list[tuple[str, int, bytes]] = []
        for db in files:
            try:
                con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
                try:
                    names = {}
                    for tid, name, msgtype in con.execute("SELECT id, name, type FROM topics"):
                        names[tid] = name
                        self.connections[name] = (name, msgtype, "")
                    rows = con.execute("SELECT topic_id, timestamp, data FROM messages")
                    self.messages += [(names[tid], t, bytes(raw)) for tid, t, raw in rows]
                finally:
                    con.close()
            except sqlite3.Error as err:
                raise ValueError(f"{db}: cannot read ROS 2 sqlite file ({err})") from None
        self.problem = (f"ROS 2 bag {why} (recording not closed cleanly); read "
                        f"{len(self.messages)} messages from {len(files)} .db3 file(s) directly")


class _Bag:
    """One open bag: topic table, raw iteration, raw random access, deserialisation."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"bag not found: {self.path}")
        if self.path.is_file() and self.path.suffix in (".db3", ".mcap") and \
                (self.path.parent / "metadata.yaml").is_file():
            self.path = self.path.parent
        self.problem: str | None = None
        self._salvage = None
        highlevel = _rosbags().highlevel
        try:
            self._reader = highlevel.AnyReader([self.path], default_typestore=_typestore(False))
            self._reader.open()
        except (highlevel.AnyReaderError, FileNotFoundError, sqlite3.DatabaseError,
                TypeError, KeyError, AttributeError) as err:
            # (rosbags 0.9.23 lets sqlite's own error out of a damaged .db3, and Python's
            # out of a metadata.yaml that is YAML but not a bag's map)
            self._salvage = self._fallback(err)
            self.problem = self._salvage.problem
        if self._salvage is None:
            self.ros1 = not self._reader.is2
            self.topics = {c.topic: c.msgtype for c in self._reader.connections}
        else:
            self.ros1 = isinstance(self._salvage, _Ros1Salvage)
            self.typestore = _typestore(self.ros1)
            self.topics = {t: m for t, m, _ in self._salvage.connections.values()}
            typesys = _rosbags().typesys
            for _, msgtype, msgdef in self._salvage.connections.values():
                if msgtype not in self.typestore.types and msgdef:
                    self.typestore.register(typesys.get_types_from_msg(msgdef, msgtype))
            conns = self._salvage.connections
            self._salvage.messages.sort(key=lambda m: m[1])
            self._by_time: dict[tuple[str, int], list[bytes]] = {}
            for conn, t, raw in self._salvage.messages:
                self._by_time.setdefault((conns[conn][0], t), []).append(raw)

    def _fallback(self, err):
        """A reader for the bags rosbags refuses: ROS 1 without index, ROS 2 whose
        metadata.yaml is missing or cannot be read; anything else is a one-line error."""
        path = self.path
        if path.is_file():
            with path.open("rb") as f:
                if f.read(13) == b"#ROSBAG V2.0\n":
                    salvage = _Ros1Salvage(path)
                    salvage.problem = (f"damaged ROS 1 bag ({salvage.problem}); read "
                                       f"{len(salvage.messages)} messages sequentially")
                    return salvage
        folder = path if path.is_dir() else path.parent
        has_db3 = path.suffix == ".db3" or (path.is_dir() and bool(data_files(path, "*.db3")))
        reason = " ".join(str(err).split())  # rosbags quotes YAML errors over lines
        if isinstance(err, (TypeError, KeyError, AttributeError)):
            reason = "YAML, but not the rosbag2_bagfile_information map a ROS 2 bag writes"
        if has_db3:
            why = (f"whose metadata.yaml cannot be read ({reason})"
                   if (folder / "metadata.yaml").exists() else "without metadata.yaml")
            return _Ros2Sqlite(path, why)
        raise ValueError(f"{path}: cannot open bag ({reason})") from None

    def close(self) -> None:
        if self._salvage is None:
            self._reader.close()

    def iter_raw(self, topics):
        """Yield ``(topic, bag_time_ns, raw)`` in bag-time order; stops (and records
        ``self.problem``) at the first unreadable message."""
        if self._salvage is not None:
            conns = self._salvage.connections
            for conn, t, raw in self._salvage.messages:
                if conns[conn][0] in topics:
                    yield conns[conn][0], t, raw
            return
        wanted = [c for c in self._reader.connections if c.topic in topics]
        count = 0
        try:
            for conn, t, raw in self._reader.messages(connections=wanted):
                count += 1
                yield conn.topic, t, raw
        except Exception as err:  # noqa: BLE001 - rosbags raises several kinds on damage
            self.problem = (f"bag unreadable after {count} messages "
                            f"({type(err).__name__}: {str(err).splitlines()[0][:80]})")

    def read_raw(self, topic: str, bag_ns: int, ordinal: int) -> bytes:
        if self._salvage is not None:
            hits = self._by_time[(topic, bag_ns)]
        else:
            wanted = [c for c in self._reader.connections if c.topic == topic]
            hits = [raw for _, _, raw in self._reader.messages(wanted, start=bag_ns,
                                                               stop=bag_ns + 1)]
        return hits[ordinal]

    def deserialize(self, raw: bytes, msgtype: str):
        if self._salvage is None:
            return self._reader.deserialize(raw, msgtype)
        if self.ros1:
            return self.typestore.deserialize_ros1(raw, msgtype)
        return self.typestore.deserialize_cdr(raw, msgtype)

    def header_stamp(self, raw: bytes) -> int:
        """Stamp of the ``std_msgs/Header`` that starts every supported message."""
        if self.ros1:  # uint32 seq, uint32 sec, uint32 nsec
            sec, nsec = struct.unpack_from("<II", raw, 4)
        else:  # 4-byte CDR encapsulation (byte 1: 1 = little endian), int32 sec, uint32 nsec
            sec, nsec = struct.unpack_from("<iI" if raw[1] == 1 else ">iI", raw, 4)
        return sec * 1_000_000_000 + nsec


def match_nearest(reference_ns, other_ns, tolerance_ns: float) -> tuple[np.ndarray, np.ndarray]:
    """For each reference stamp the index of the nearest ``other`` stamp.

    Args:
        reference_ns: ``(N,)`` int stamps.
        other_ns: ``(M,)`` int stamps, any order.
        tolerance_ns: largest accepted ``|other - reference|``; ``inf`` for none.

    Returns:
        ``(index (N,) int64 into other_ns, ok (N,) bool)``; ``ok`` is False where no
        stamp lies within the tolerance (or ``other_ns`` is empty).
    """
    ref = np.asarray(reference_ns, dtype=np.int64)
    other = np.asarray(other_ns, dtype=np.int64)
    if len(other) == 0:
        return np.zeros(len(ref), np.int64), np.zeros(len(ref), bool)
    order = np.argsort(other, kind="stable")
    sorted_other = other[order]
    right = np.clip(np.searchsorted(sorted_other, ref), 0, len(other) - 1)
    left = np.clip(right - 1, 0, len(other) - 1)
    pick = np.where(np.abs(sorted_other[left] - ref) <= np.abs(sorted_other[right] - ref),
                    left, right)
    ok = np.abs(sorted_other[pick] - ref) <= tolerance_ns
    return order[pick], ok


@dataclass(frozen=True)
class SyncReport:
    """What :class:`RosbagSource` could and could not assemble.

    ``unpaired[name]``: reference messages without a ``name`` message within the
    tolerance (those frames are dropped); ``messages[name]``: messages indexed per
    stream; ``problem``: why reading stopped early (damaged bag), else None.
    """

    reference: str
    n_frames: int
    messages: dict[str, int]
    unpaired: dict[str, int]
    tolerance_s: float
    problem: str | None = None

    def lines(self) -> list[str]:
        n_ref = self.messages[self.reference]
        out = [f"{self.n_frames} of {n_ref} '{self.reference}' frames assembled"
               + (f" ({n_ref - self.n_frames} dropped)" if n_ref > self.n_frames else "")]
        out += [f"'{name}': {n} of {n_ref} frames have no message within "
                f"{self.tolerance_s * 1e3:g} ms ({self.messages[name]} messages on the topic)"
                for name, n in self.unpaired.items() if n]
        if self.problem:
            out.append(self.problem)
        return out

    def __str__(self) -> str:
        return "; ".join(self.lines())


@dataclass(frozen=True)
class BagFrame:
    """One assembled frame: the reference stamp and the decoded item of every stream
    (``PlanarScan``, ``PointCloud``, RGB ``np.ndarray``, ``CameraInfo``), by name."""

    index: int
    stamp_ns: int
    data: dict = field(default_factory=dict)

    def __getitem__(self, name: str):
        return self.data[name]


class RosbagSource:
    """Frames of a ROS 1 (``.bag``) or ROS 2 (folder, sqlite3 or mcap) recording.

    Args:
        path: the bag.
        topics: ``{name: topic}``, e.g. ``{"scan": "/scan", "left": "/cam/image_raw"}``.
            Supported types: LaserScan, PointCloud2, Image, CompressedImage,
            CameraInfo, velodyne_msgs/VelodyneScan (decoded as one cloud per message,
            any Velodyne model, by velodyne-decoder; :func:`read_velodyne_bag` cuts
            the packets into full rotations instead).
        reference: the name whose messages define the frames (default: the first).
        tolerance: largest time difference in seconds for pairing a message with a
            reference message. CameraInfo streams are paired with no limit (the
            calibration is assumed static).
        clock: ``"header"`` pairs by ``header.stamp`` (sensor time), ``"bag"`` by
            the time the recorder received the message.
        velodyne_calibration: calibration YAML for VelodyneScan topics (default:
            the library's table for the model the packets name).

    Attributes: ``report`` (list of lines: frames assembled, frames dropped per
    topic, damage), ``sync`` (:class:`SyncReport`, the same as numbers). Raises a
    one-line ``ValueError`` for a topic missing from the bag (listing the topics it
    has) or when no frame can be assembled. Use as a context manager or call
    :meth:`close`.
    """

    def __init__(self, path, topics: dict[str, str], *, reference: str | None = None,
                 tolerance: float = 0.05, clock: str = "header",
                 velodyne_calibration=None):
        if not topics:
            raise ValueError("topics must name at least one topic, e.g. {'scan': '/scan'}")
        if clock not in ("header", "bag"):
            raise ValueError(f"clock must be 'header' or 'bag', got {clock!r}")
        self.reference = next(iter(topics)) if reference is None else reference
        if self.reference not in topics:
            raise ValueError(f"reference {self.reference!r} is not one of the names {list(topics)}")
        # Every file access happens on one thread of our own: a ROS 2 sqlite bag may only
        # be used by the thread that opened it (rosbags 0.9.23, which ouster-sdk pins),
        # and frames are loaded from worker threads.
        self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rosbag")
        try:
            self._bag = self._io.submit(_Bag, path).result()
        except BaseException:
            self._io.shutdown()
            raise
        try:
            self._io.submit(self._setup, topics, tolerance, clock,
                            velodyne_calibration).result()
        except BaseException:
            self.close()
            raise

    def _setup(self, topics, tolerance, clock, velodyne_calibration):
        bag = self._bag
        self.topics = dict(topics)
        self.msgtypes = {}
        for name, topic in topics.items():
            if topic not in bag.topics:
                have = ", ".join(f"{t} ({m})" for t, m in sorted(bag.topics.items())) or "none"
                raise ValueError(f"{bag.path}: topic {topic!r} ('{name}') is not in the bag; "
                                 f"it has: {have}")
            if bag.topics[topic] not in _SUPPORTED:
                raise ValueError(f"{bag.path}: topic {topic!r} has unsupported type "
                                 f"{bag.topics[topic]} (supported: {', '.join(_SUPPORTED)})")
            self.msgtypes[name] = bag.topics[topic]
        if velodyne_calibration is not None and VELODYNE_SCAN in self.msgtypes.values():
            velodyne_calibration = velodyne_calibration_of(velodyne_calibration)  # read once
        self._velodyne_calibration = velodyne_calibration
        by_topic = {t: n for n, t in topics.items()}
        index = {n: ([], [], []) for n in topics}  # stamp, bag time, ordinal at that bag time
        last: dict[tuple[str, int], int] = {}
        for topic, bag_ns, raw in bag.iter_raw(set(topics.values())):
            name = by_topic[topic]
            stamp = bag_ns if clock == "bag" else bag.header_stamp(raw)
            ordinal = last.get((topic, bag_ns), -1) + 1
            last[(topic, bag_ns)] = ordinal
            for column, value in zip(index[name], (stamp, bag_ns, ordinal)):
                column.append(value)
        self._index = {n: tuple(np.asarray(c, dtype=np.int64) for c in cols)
                       for n, cols in index.items()}
        counts = {n: len(self._index[n][0]) for n in topics}
        ref_stamps = self._index[self.reference][0]
        ok = np.ones(len(ref_stamps), bool)
        self._partner, unpaired = {}, {}
        for name in topics:
            if name == self.reference:
                continue
            tol = np.inf if self.msgtypes[name] == CAMERA_INFO else tolerance * 1e9
            pick, good = match_nearest(ref_stamps, self._index[name][0], tol)
            self._partner[name] = pick
            unpaired[name] = int((~good).sum())
            ok &= good
        self._frames = np.flatnonzero(ok)
        self.sync = SyncReport(self.reference, len(self._frames), counts, unpaired, tolerance,
                               bag.problem)
        self.report = self.sync.lines()
        if len(self._frames) == 0:
            raise ValueError(f"{bag.path}: no frame could be assembled: " + str(self.sync))

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, i: int) -> BagFrame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for a source of {len(self)} frames")
        i = i % len(self)
        r = int(self._frames[i])
        data = {}
        for name, topic in self.topics.items():
            j = r if name == self.reference else int(self._partner[name][r])
            _, bag_ns, ordinal = (col[j] for col in self._index[name])
            raw = self._io.submit(self._bag.read_raw, topic, int(bag_ns), int(ordinal)).result()
            try:
                data[name] = self._decode(self._bag.deserialize(raw, self.msgtypes[name]),
                                          self.msgtypes[name])
            except (ValueError, KeyError, IndexError, struct.error) as err:
                raise ValueError(f"{self._bag.path}: frame {i}: cannot decode {topic!r} message "
                                 f"at {int(bag_ns)} ns ({err})") from None
        return BagFrame(i, int(self._index[self.reference][0][r]), data)

    def _decode(self, msg, msgtype: str):
        if msgtype == VELODYNE_SCAN:
            packets = np.stack([np.asarray(p.data, np.uint8) for p in msg.packets])
            stamps = [int(p.stamp.sec) * 1_000_000_000 + int(p.stamp.nanosec)
                      for p in msg.packets]
            return decode_velodyne_packets(packets, stamps, where=str(self._bag.path),
                                           calibration=self._velodyne_calibration)
        return {LASERSCAN: laserscan_to_numpy, POINTCLOUD2: pointcloud2_to_numpy,
                IMAGE: image_to_numpy, COMPRESSED_IMAGE: compressed_image_to_numpy,
                CAMERA_INFO: camera_info_to_numpy}[msgtype](msg)

    def close(self) -> None:
        if self._io is not None:
            self._io.submit(self._bag.close).result()
            self._io.shutdown()
            self._io = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_velodyne_bag(path, *, topic: str | None = None, calibration=None,
                      cut_azimuth: float = 0.0, min_range: float = 0.1,
                      max_range: float = 200.0) -> VelodyneScans:
    """The full rotations of a bag's ``velodyne_msgs/VelodyneScan`` packets (ROS 1 or
    ROS 2), any spinning Velodyne model, decoded by velodyne-decoder.

    Args:
        path: the bag (``.bag`` file, ROS 2 folder, ``.db3`` or ``.mcap``).
        topic: the VelodyneScan topic; may be omitted when the bag has exactly one.
        calibration: calibration YAML (ROS ``velodyne_pointcloud`` / VeloView format)
            or ``velodyne_decoder.Calibration``; None: the library's table for the
            model the packets name (for an HDL-64E, the one its packets carry).
        cut_azimuth: where rotations are cut, radians clockwise from x as the sensor
            counts azimuth (ROS driver's ``cut_angle``).
        min_range, max_range: returns kept, in metres.

    Returns:
        :class:`VelodyneScans`: ``len()``, ``[i]`` and iteration give one
        :class:`PointCloud` per full rotation, fields ``x y z intensity ring time``.
    """
    bag = _Bag(path)
    try:
        if topic is None:
            found = [t for t, m in bag.topics.items() if m == VELODYNE_SCAN]
            if len(found) != 1:
                raise ValueError(f"{bag.path}: expected one {VELODYNE_SCAN} topic, found "
                                 f"{len(found)} ({', '.join(found) or 'none'}); pass topic= "
                                 "(--topic on the command line)")
            topic = found[0]
        elif bag.topics.get(topic) != VELODYNE_SCAN:
            have = ", ".join(f"{t} ({m})" for t, m in sorted(bag.topics.items())) or "none"
            raise ValueError(f"{bag.path}: topic {topic!r} is not a {VELODYNE_SCAN} topic in "
                             f"this bag (it has: {have})")
        return velodyne_scans_of_bag(bag, topic, VELODYNE_SCAN, calibration=calibration,
                                     cut_azimuth=cut_azimuth, min_range=min_range,
                                     max_range=max_range)
    finally:
        bag.close()

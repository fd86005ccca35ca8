"""Bag writing for tests, across the rosbags versions jaxfuse supports."""

from __future__ import annotations

import inspect


def ros2_writer(path):
    """rosbags' ROS 2 writer. rosbags 0.10+ requires ``version=`` (we write 9); 0.9.23,
    which ouster-sdk 1.0.1 pins, has no such argument and writes version 8."""
    from rosbags.rosbag2 import Writer

    if "version" in inspect.signature(Writer.__init__).parameters:
        return Writer(path, version=9)
    return Writer(path)


VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
_VELODYNE_DEFS = {
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    VELODYNE_SCAN: "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n"}


def velodyne_typestore(ros1=False):
    """A rosbags typestore that knows velodyne_msgs."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
    for name, text in _VELODYNE_DEFS.items():
        store.register(get_types_from_msg(text, name))
    return store


def velodyne_messages(bag):
    """A bag's VelodyneScan messages, ``[(bag_ns, msg)]``."""
    from rosbags.highlevel import AnyReader

    with AnyReader([bag], default_typestore=velodyne_typestore()) as reader:
        return [(t, reader.deserialize(raw, c.msgtype))
                for c, t, raw in reader.messages(connections=reader.connections)]


def velodyne_packets(messages):
    """``(P, 1206)`` uint8 packets and ``(P,)`` int64 stamps (ns) of the messages."""
    import numpy as np

    data = np.stack([np.asarray(p.data, np.uint8) for _, m in messages for p in m.packets])
    stamps = np.array([p.stamp.sec * 10**9 + p.stamp.nanosec
                       for _, m in messages for p in m.packets], np.int64)
    return data, stamps


def write_udp_pcap(path, packets, stamps_ns, *, extra=True):
    """Packets as Ethernet/IPv4/UDP frames to port 2368 (a Velodyne's data port) in a
    libpcap file; with ``extra``, a 512-byte position packet (port 8308) and an
    unrelated UDP frame after every 50th."""
    import dpkt

    def frame(payload, port):
        udp = dpkt.udp.UDP(sport=port, dport=port, data=payload)
        udp.ulen = len(udp)
        ip = dpkt.ip.IP(src=b"\xc0\xa8\x01\xc9", dst=b"\xff\xff\xff\xff", p=17, data=udp)
        ip.len = len(ip)
        return bytes(dpkt.ethernet.Ethernet(dst=b"\xff" * 6, src=b"\x60\x76\x88\x00\x00\x01",
                                            type=0x0800, data=ip))

    with open(path, "wb") as f:
        writer = dpkt.pcap.Writer(f)
        for i, (p, t) in enumerate(zip(packets, stamps_ns)):
            writer.writepkt(frame(p.tobytes(), 2368), ts=t * 1e-9)
            if extra and i % 50 == 0:
                writer.writepkt(frame(bytes(512), 8308), ts=t * 1e-9)
                writer.writepkt(frame(b"hello", 9999), ts=t * 1e-9)
    return path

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

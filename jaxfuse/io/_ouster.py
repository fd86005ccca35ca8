"""Ouster lidar captures (``.pcap`` + the sensor's metadata ``.json``), decoded by
``ouster-sdk``.

The SDK parses the packets of every Ouster model and data profile the metadata
describes, assembles frames, and turns ranges into points with the sensor's own
beam angles (``beam_altitude_angles``, ``beam_azimuth_angles``) and beam origin
offset: coordinates in the *sensor frame* of the Ouster documentation (metres).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from ._common import require_file
from ._pcd import PointCloud

__all__ = ["OusterFrames", "ouster_metadata_for", "read_ouster_pcap"]


def _ouster():
    try:
        from ouster.sdk import core, pcap
    except ImportError:
        raise ImportError('reading Ouster captures needs ouster-sdk: pip install '
                          '"jaxfuse[ouster]"') from None
    return core, pcap


def ouster_metadata_for(pcap) -> Path:
    """The metadata JSON that belongs to ``pcap``: ``SCAN.json`` beside ``SCAN.pcap``."""
    pcap = Path(pcap)
    beside = pcap.with_suffix(".json")
    if not beside.is_file():
        raise FileNotFoundError(f"{pcap}: no Ouster metadata JSON beside it ({beside.name}); "
                                "pass the sensor's metadata file (--metadata JSON)")
    return beside


class OusterFrames:
    """The full frames of an Ouster capture, decoded one at a time.

    ``frames[i]`` is a :class:`PointCloud` of the frame's returns (range > 0), in
    row-major order of the sensor's staggered ``(beams, columns)`` image (``index``
    and ``shape`` rebuild it), with fields ``x y z intensity ring time``: ``ring``
    is the beam index, 0 = the top beam, ``intensity`` the signal photon count
    (reflectivity for profiles without signal) and ``time`` float32 seconds since
    the frame's first column. Attributes: ``stamps_ns`` ``(F,)`` capture time of
    each frame's first packet, ``beam_altitude``/``beam_azimuth`` ``(beams,)``
    radians from the metadata, ``model`` and ``report`` (partial frames dropped,
    packets that did not match the metadata). Made by :func:`read_ouster_pcap`.
    """

    def __init__(self, pcap, metadata_json=None):
        core, opcap = _ouster()
        self.pcap = require_file(pcap, "Ouster pcap")
        meta = ouster_metadata_for(self.pcap) if metadata_json is None else metadata_json
        self.metadata = require_file(meta, "Ouster metadata JSON")
        try:
            self._source = opcap.PcapFrameSetSource(str(self.pcap), meta=[str(self.metadata)],
                                                    index=True)
        except RuntimeError as err:
            text = " ".join(str(err).split())
            if "metadata" in text.lower() or "line" in text.lower():
                raise ValueError(f"{self.metadata}: not usable Ouster sensor metadata "
                                 f"({text[:200]})") from None
            raise ValueError(f"{self.pcap}: cannot read it as an Ouster capture ({text[:200]})"
                             ) from None
        self._lock = threading.Lock()  # one file handle: one frame at a time
        info = self._source.sensor_info[0]
        self._lut = core.XYZLut(info)
        self.model = f"{info.prod_line} {info.config.lidar_mode}".strip()
        self.beam_altitude = np.radians(np.asarray(info.beam_altitude_angles, np.float64))
        self.beam_azimuth = np.radians(np.asarray(info.beam_azimuth_angles, np.float64))
        full, stamps, total = [], [], 0
        for i in range(len(self._source)):
            frame = self._source[i][0]
            total += 1
            if frame is not None and frame.complete():
                full.append(i)
                stamps.append(int(frame.get_first_valid_packet_timestamp()))
        self._frames = full
        self.stamps_ns = np.asarray(stamps, np.int64)
        partial = total - len(full)
        self.report = [f"{total} {self.model} frame(s), {len(full)} full"
                       + (f", {partial} partial frame(s) dropped" if partial else "")]
        mismatched = int(self._source.size_error_count) + int(self._source.id_error_count)
        if mismatched:
            self.report.append(f"{mismatched} packet(s) do not match the metadata "
                               f"{self.metadata.name} (size or init id) and were skipped")
        if not full:
            raise ValueError(f"{self.pcap}: no full frame in {total} frame(s): the capture is "
                             f"truncated, or {self.metadata.name} (lidar_mode "
                             f"{info.config.lidar_mode}) is not this sensor's metadata")

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, i: int) -> PointCloud:
        core, _ = _ouster()
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} full frames")
        with self._lock:
            frame = self._source[self._frames[i % len(self)]][0]
        rng = frame.field(core.ChanField.RANGE)
        xyz = self._lut(frame)
        name = core.ChanField.SIGNAL if frame.has_field(core.ChanField.SIGNAL) else \
            core.ChanField.REFLECTIVITY
        signal = frame.field(name)
        h, w = rng.shape
        index = np.flatnonzero(rng.reshape(-1) > 0)
        rows, cols = np.divmod(index, w)
        stamp = np.asarray(frame.timestamp, np.int64)
        t0 = stamp[frame.get_first_valid_column()]
        points = xyz.reshape(-1, 3)[index].astype(np.float32)
        fields = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
                  "intensity": signal.reshape(-1)[index].astype(np.float32),
                  "ring": rows.astype(np.uint16),
                  "time": ((stamp[cols] - t0) * 1e-9).astype(np.float32)}
        return PointCloud(points, fields, rows.astype(np.int32), fields["intensity"], index,
                          (h, w))

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def close(self) -> None:
        self._source.close()


def read_ouster_pcap(pcap, metadata_json=None) -> OusterFrames:
    """The full frames of an Ouster ``.pcap`` as :class:`OusterFrames` (``len()``,
    ``[i]``, iteration: one :class:`PointCloud` per full frame).

    ``metadata_json``: the sensor's metadata file (``ouster-cli`` / the sensor's
    ``/api/v1/sensor/metadata``); default ``SCAN.json`` beside ``SCAN.pcap``.
    """
    return OusterFrames(pcap, metadata_json)

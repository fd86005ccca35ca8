"""Shared machinery of the sequence commands (``correct``, ``upsample`` on many frames):
the batch flags, device selection, a resumable output folder with one result per
frame, and the progress line. A command supplies ``produce`` (host work for one
frame) and ``consume`` (the batched JAX stage) and calls :func:`run_frames`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Hashable, Sequence

import numpy as np

from ._progress import Progress

__all__ = ["KittiSequence", "ScanSequence", "StereoFrame", "add_compress_argument",
           "add_sequence_arguments", "frame_mesh_for", "is_pcap", "is_sequence_input",
           "open_kitti_sequence", "open_pcap", "open_scan_sequence", "open_stereo_sequence",
           "output_for", "request_devices", "run_frames"]

_FORCE_CPU = "--xla_force_host_platform_device_count"


def add_sequence_arguments(parser, *, bags: str | None = None,
                           formats: Sequence[str] = ("npz",)) -> None:
    """The batch and output flags, plus the bag-input flags for ``bags="scan"``
    (``--topic``, a multi-beam cloud) or ``bags="stereo"`` (``--topics``,
    ``--lidar-to-camera``); ``--format`` where ``formats`` offers more than npz."""
    group = parser.add_argument_group("sequences")
    if bags == "scan":
        group.add_argument("--topic", default=None,
                           help="bag input: the PointCloud2 (with a ring/channel field) or "
                                "velodyne_msgs/VelodyneScan topic (default: the bag's only "
                                "VelodyneScan topic, any Velodyne model, cut into full "
                                "rotations)")
    elif bags == "stereo":
        group.add_argument("--topics", default=None, metavar="NAME=TOPIC,...",
                           help="bag input: topics of the rectified pair, their camera "
                                "infos and the planar scan, e.g. left=/stereo/left/image,"
                                "right=/stereo/right/image,left_info=/stereo/left/info,"
                                "right_info=/stereo/right/info,scan=/scan")
        group.add_argument("--lidar-to-camera", type=Path, default=None, metavar="YAML",
                           help="T_cam_lidar as a YAML matrix: planar scanner -> left "
                                "camera (rectified for bag input, raw with --stereo-calib)")
    group.add_argument("--batch-size", type=int, default=8, metavar="N",
                       help="frames per batched JAX call (default 8)")
    group.add_argument("--chunk-size", type=int, default=None, metavar="N",
                       help="frames per device in one compiled step (default on a CPU: "
                            "the fastest measured, 4 for correct and 1 for upsample; "
                            "elsewhere a batch's share of each device)")
    group.add_argument("--devices", type=int, default=None, metavar="N",
                       help="split batches over N devices (default: all); on a CPU-only "
                            "machine the host is split into N XLA devices")
    group.add_argument("--workers", type=int, default=2, metavar="N",
                       help="threads loading frames and running stereo ahead of the JAX "
                            "stage (default 2)")
    group.add_argument("--writers", type=int, default=2, metavar="N",
                       help="threads writing results while the next batch is computed "
                            "(default 2; at most 2N frames wait for them)")
    group.add_argument("--resume", action="store_true",
                       help="continue an interrupted run in the same output folder, "
                            "skipping finished frames")
    if len(formats) > 1:
        group.add_argument("--format", choices=tuple(formats), default=formats[0],
                           help="one file per frame: npz (every array), or pcd (binary PCD: "
                                "x y z and the other arrays as fields, for PCL, Open3D and "
                                f"ROS tools); default {formats[0]}")


def request_devices(count: int | None) -> None:
    """Ask XLA for ``count`` CPU devices; call before JAX's first computation.

    XLA reads the flag once, when its CPU backend starts, so this only works early
    in a process (the CLI calls it first thing). It affects only the CPU platform:
    on a GPU machine ``jax.devices()`` still lists the GPUs.
    """
    if count is None:
        return
    if count < 1:
        raise ValueError(f"--devices must be >= 1, got {count}")
    flags = os.environ.get("XLA_FLAGS", "")
    if _FORCE_CPU not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_FORCE_CPU}={count}".strip()


def frame_mesh_for(count: int | None):
    """The frames mesh over the first ``count`` devices (all when None)."""
    import jax

    from ..batch import frame_mesh

    devices = jax.devices()
    if count is not None and count > len(devices):
        raise ValueError(f"--devices {count} asked for, but JAX sees {len(devices)} "
                         f"({devices[0].platform}); use --devices {len(devices)} or fewer")
    return frame_mesh(devices=devices[:count])


def chunk_size_for(args, mesh, *, cpu: int) -> int:
    """``--chunk-size``, or its default: ``cpu`` on a CPU, else a batch's share per device.

    On a CPU the best chunk depends on the kernel: ``benchmarks/batch_speed.py``
    measured planar correction at 1,856, 2,643 and 1,952 frames/s with 1, 4 and 16
    frames a step, and x10 upsampling (4.4 MB of output a frame) at 302, 247 and 192.
    """
    if args.chunk_size is not None:
        if args.chunk_size < 1:
            raise ValueError(f"--chunk-size must be >= 1, got {args.chunk_size}")
        return args.chunk_size
    if mesh.devices.flat[0].platform == "cpu":
        return cpu
    return -(-args.batch_size // mesh.devices.size)


@dataclass(frozen=True)
class KittiSequence:
    """The frames of a KITTI folder: ``keys`` (frame ids, in order), ``load(key)`` ->
    :class:`jaxfuse.io.KittiFrame`, ``report``: lines about frames left out, and
    ``load_scan(key)`` -> the velodyne scan ``(N, 4)`` and its ring ids alone (no
    image read)."""

    keys: list
    load: Callable
    layout: str
    report: list = field(default_factory=list)
    load_scan: Callable | None = None


def open_kitti_sequence(path, *, need_right: bool = False) -> KittiSequence:
    """A KITTI object-layout folder (``image_2/``, ``velodyne/``, ``calib/``) or a raw
    ``*_sync`` drive (``image_02/data/``, ...) as a sequence of frames."""
    from .. import io

    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"input folder not found: {path}")
    if (path / "image_2").is_dir():
        streams = {"image_2": ".png", "velodyne": ".bin", "calib": ".txt"}
        if need_right:
            streams["image_3"] = ".png"
        ids = {name: {p.stem for p in (path / name).glob(f"*{suffix}")}
               for name, suffix in streams.items()}
        every = set.union(*ids.values())
        keys = sorted(set.intersection(*ids.values()))
        report = [f"{name}: {len(every - have)} of {len(every)} frames missing (first "
                  f"{min(every - have)}); those frames are skipped"
                  for name, have in ids.items() if every - have]
        def load_scan(key):
            velodyne = io.read_velodyne_bin(path / "velodyne" / f"{key}.bin")
            return velodyne, io.recover_rings(velodyne)

        return KittiSequence(keys, lambda key: io.load_kitti_frame(path, key,
                                                                   need_right=need_right),
                             "object", report, load_scan)
    if (path / "image_02" / "data").is_dir():
        if not hasattr(io, "KittiRawDrive"):
            raise ValueError(f"{path} is a KITTI raw drive, but this jaxfuse has no raw-drive "
                             "reader (jaxfuse.io.KittiRawDrive)")
        drive = io.KittiRawDrive(path, need_right=need_right)
        position = {fid: i for i, fid in enumerate(drive.frame_ids)}
        return KittiSequence(list(drive.frame_ids), lambda key: drive[position[key]], "raw",
                             list(drive.report), lambda key: drive.scan(position[key]))
    raise ValueError(f"{path} is neither a KITTI object folder (image_2/, velodyne/, calib/) "
                     "nor a raw drive (image_02/data/, velodyne_points/data/)")


def is_pcap(path) -> bool:
    """A packet capture: ``.pcap`` / ``.pcapng`` (Velodyne, or Ouster with its JSON)."""
    return Path(path).suffix.lower() in (".pcap", ".pcapng")


def open_pcap(path, *, metadata=None):
    """The frames of a capture: an Ouster one (``metadata`` given, or ``SCAN.json``
    beside ``SCAN.pcap``) as :class:`jaxfuse.io.OusterFrames`, else a Velodyne one as
    :class:`jaxfuse.io.VelodyneScans`."""
    from .. import io

    path = Path(path)
    if metadata is not None or path.with_suffix(".json").is_file():
        return io.read_ouster_pcap(path, metadata)
    try:
        return io.read_velodyne_pcap(path)
    except ValueError as err:
        if "no Velodyne data packets" not in str(err):
            raise
        raise ValueError(f"{err}; for an Ouster capture put its metadata JSON beside it "
                         f"({path.with_suffix('.json').name}) or pass --metadata JSON") from None


def _is_bag(path: Path) -> bool:
    return (path.suffix == ".bag" and path.is_file()) or (path.is_dir() and (
        (path / "metadata.yaml").is_file() or any(path.glob("*.db3"))
        or any(path.glob("*.mcap"))))


def is_sequence_input(path) -> bool:
    """True for inputs of many frames: a folder (KITTI layout, ROS 2 bag), a ROS 1 bag
    or a packet capture."""
    path = Path(path)
    return path.is_dir() or _is_bag(path) or is_pcap(path)


@dataclass(frozen=True)
class ScanSequence:
    """Lidar scans of a sequence: ``keys``, ``load(key) -> (points (N, 3) float32,
    ring (N,) int)``, and ``report`` lines (frames dropped, damage)."""

    keys: list
    load: Callable
    layout: str
    report: list = field(default_factory=list)


def open_scan_sequence(path, *, topic: str | None = None, metadata=None) -> ScanSequence:
    """The multi-beam scans of a KITTI folder / raw drive (rings from scan order), of
    a packet capture (:func:`open_pcap`: Velodyne rotations or Ouster frames;
    ``metadata`` the Ouster JSON) or of a ROS bag: ``topic=None`` decodes the bag's
    VelodyneScan packets into full rotations; a named topic is read per message
    (PointCloud2 with ``ring`` or ``channel``, else laser ids from elevation; or
    VelodyneScan)."""
    import threading

    from .. import io
    from ..range_image import laser_ids

    path = Path(path)
    if metadata is not None and not is_pcap(path):
        raise ValueError(f"--metadata is for an Ouster .pcap, but {path} is not a capture")
    if is_pcap(path):
        if topic is not None:
            raise ValueError(f"--topic is for bag input, but {path} is a packet capture")
        frames = open_pcap(path, metadata=metadata)
        lock = threading.Lock()

        def load_frame(key):
            with lock:
                cloud = frames[int(key)]
            return cloud.points.astype(np.float32), cloud.ring

        return ScanSequence([f"{i:06d}" for i in range(len(frames))], load_frame, "pcap",
                            list(frames.report))
    if not _is_bag(path):
        if topic is not None:
            raise ValueError(f"--topic is for bag input, but {path} is not a ROS bag")
        kitti = open_kitti_sequence(path)

        def load_kitti(key):  # the scan alone: upsampling needs no image
            velodyne, rings = kitti.load_scan(key)
            return np.ascontiguousarray(velodyne[:, :3], np.float32), rings

        return ScanSequence(kitti.keys, load_kitti, kitti.layout, kitti.report)
    if topic is None:
        rotations = io.read_velodyne_bag(path)
        lock = threading.Lock()

        def load_rotation(key):
            with lock:
                cloud = rotations[int(key)]
            return cloud.points.astype(np.float32), cloud.ring

        return ScanSequence([f"{i:06d}" for i in range(len(rotations))], load_rotation, "bag",
                            list(rotations.report))
    source = io.RosbagSource(path, {"cloud": topic})
    lock = threading.Lock()  # a bag reader is one file handle: one frame at a time

    def load_message(key):
        with lock:
            cloud = source[int(key)]["cloud"]
        points = cloud.points.astype(np.float32)
        return points, laser_ids(points, cloud.ring, source=f"topic {topic}")

    return ScanSequence([f"{i:06d}" for i in range(len(source))], load_message, "bag",
                        list(source.report))


@dataclass(frozen=True)
class StereoFrame:
    """What the planar correction needs of one frame (numpy): the rectified RGB pair,
    the left camera's ``K`` ``(3, 3)``, the baseline (m), the planar scan in the left
    camera frame ``(N, 3)`` float32 with its ``(N,)`` mask, and a note (ring used)."""

    left: np.ndarray
    right: np.ndarray
    K: np.ndarray
    baseline: float
    scan_cam: np.ndarray
    scan_valid: np.ndarray
    note: str = ""


_STEREO_TOPICS = ("left", "right", "left_info", "right_info", "scan")


def _parse_topics(text: str | None) -> dict:
    if not text:
        raise ValueError("a bag needs --topics " + ",".join(f"{n}=TOPIC" for n in _STEREO_TOPICS))
    topics = {}
    for item in text.split(","):
        name, sep, topic = item.partition("=")
        if not sep or not topic:
            raise ValueError(f"--topics: expected NAME=TOPIC, got {item!r}")
        topics[name.strip()] = topic.strip()
    missing = [n for n in _STEREO_TOPICS if n not in topics]
    unknown = sorted(set(topics) - set(_STEREO_TOPICS))
    if missing or unknown:
        raise ValueError(f"--topics needs exactly {', '.join(_STEREO_TOPICS)}"
                         + (f"; missing {', '.join(missing)}" if missing else "")
                         + (f"; unknown {', '.join(unknown)}" if unknown else ""))
    return topics


def _to_camera(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return (points @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def open_stereo_sequence(path, *, scan_elevation: float = 0.0, topics: str | None = None,
                         lidar_to_camera=None) -> KittiSequence:
    """Stereo pairs + planar scans of a sequence; ``load(key) ->`` :class:`StereoFrame`.

    KITTI folders and raw drives: the planar scan is the velodyne ring whose median
    elevation is nearest ``scan_elevation`` degrees. ROS bags: ``topics`` names the
    pair, both camera infos (``K`` from the left ``P``, the baseline from the right
    ``P[0, 3] = -fx·B``) and a LaserScan mapped with the ``lidar_to_camera`` YAML;
    frames follow the left image, partners paired by nearest stamp.
    """
    import threading

    from .. import io

    path = Path(path)
    if not _is_bag(path):
        if topics is not None or lidar_to_camera is not None:
            raise ValueError(f"--topics and --lidar-to-camera are for bag input, but {path} "
                             "is not a ROS bag")
        kitti = open_kitti_sequence(path, need_right=True)

        def load_kitti(key):
            frame = kitti.load(key)
            xyz = frame.velodyne[:, :3].astype(np.float64)
            ring = io.ring_nearest(xyz, frame.rings, scan_elevation)
            scan = _to_camera(xyz[frame.rings == ring], frame.calib.T_cam_velo())
            return StereoFrame(frame.left, frame.right, frame.calib.K, frame.calib.baseline,
                               scan, np.ones(len(scan), bool), f"ring {ring}")

        return KittiSequence(kitti.keys, load_kitti, kitti.layout, kitti.report)
    names = _parse_topics(topics)
    if lidar_to_camera is None:
        raise ValueError("a bag needs --lidar-to-camera YAML (the planar scanner -> left "
                         "camera transform)")
    T = io.read_transform_yaml(lidar_to_camera)
    source = io.RosbagSource(path, {n: names[n] for n in _STEREO_TOPICS}, reference="left")
    lock = threading.Lock()  # a bag reader is one file handle: one frame at a time

    def load_bag(key):
        with lock:
            frame = source[int(key)]
        left_info, right_info = frame["left_info"], frame["right_info"]
        baseline = -float(right_info.P[0, 3]) / float(right_info.P[0, 0])
        if not baseline > 0:
            raise ValueError(f"{names['right_info']}: P[0, 3] = {right_info.P[0, 3]} gives no "
                             "positive baseline (expected -fx·B for the right camera)")
        scan = frame["scan"]
        xy = np.nan_to_num(scan.points, nan=0.0)
        scan_cam = _to_camera(np.c_[xy, np.zeros(len(xy))].astype(np.float64), T)
        return StereoFrame(frame["left"], frame["right"], np.asarray(left_info.P[:, :3]),
                           baseline, scan_cam, np.asarray(scan.valid, bool))

    return KittiSequence([f"{i:06d}" for i in range(len(source))], load_bag, "bag",
                         list(source.report))


def add_compress_argument(parser) -> None:
    """``--compress``: deflate ``.npz`` (LZF for PCD) output, for one file or a folder."""
    parser.add_argument("--compress", action="store_true",
                        help="compress the output (npz: deflate, pcd: binary_compressed); "
                             "off by default: a lidar cloud shrinks by 1-18 %% for 3-25x "
                             "the write time")


def _check_batch_flags(args) -> None:
    for flag in ("batch_size", "workers", "writers"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1, got "
                             f"{getattr(args, flag)}")


def output_for(args):
    """The run folder's output format from ``--format`` and ``--compress``."""
    from ..batch import output_format

    return output_format(getattr(args, "format", "npz"),
                         compress=getattr(args, "compress", False))


def run_frames(args, *, out: Path, keys: Sequence[Hashable], config: dict,
               produce: Callable, consume: Callable[[list], list],
               finish: Callable | None = None, label: str = "frames", stream=None) -> int:
    """Compute every frame of ``keys`` not yet in ``out`` and store one file each
    (``--format``, ``--compress``), written by ``--writers`` threads.

    ``produce`` is the per-frame host stage (``--workers`` threads), ``consume`` the
    batched JAX stage (this thread), ``finish`` per-frame host work after it (in the
    writer threads). A frame whose input cannot be read or processed on the host is
    reported (one line) and skipped; the others go on. Returns the exit status: 0, or
    1 when some frames failed (run again with ``--resume`` to retry just those).
    Interrupting (Ctrl-C) loses at most the batch in flight. The last line says where
    this thread's time went (waiting for the loaders, the JAX stage, waiting for the
    writers): the slowest stage is the one the others wait for.
    """
    import sys

    from ..batch import RunFolder, run_sequence

    _check_batch_flags(args)
    if not keys:
        raise ValueError("the input holds no frames")
    stream = sys.stderr if stream is None else stream
    run = RunFolder(out, config=config, resume=args.resume, output=output_for(args))
    progress = Progress(label=label, stream=stream)
    progress.start(len(keys) - len(run.pending(keys)), len(keys))
    timings: dict = {}
    try:
        computed = run_sequence(
            run, keys, produce=produce, consume=consume, finish=finish,
            batch_size=args.batch_size, workers=args.workers, writers=args.writers,
            skip_failed=True, on_batch=progress.update, timings=timings,
            on_failure=lambda key, why: print(f"{label}: frame {key} skipped: {why}",
                                              file=stream, flush=True))
    finally:
        progress.close()
    failed = [k for k in keys if str(k) in run.failed]
    print(f"{label}: {len(keys) - len(run.pending(keys))} of {len(keys)} frames in {out}/ "
          f"({computed} computed now)"
          + (f"; {len(failed)} failed (first {failed[0]}), see {out}/manifest.json, retry "
             "with --resume" if failed else ""), file=stream, flush=True)
    if computed:
        after = computed - timings["first batch frames"]
        rate = (f", {after / max(timings['total'] - timings['first batch'], 1e-9):.1f} "
                f"frames/s after the first batch ({timings['first batch']:.1f} s, compiling)"
                if after > 0 else "")
        print(f"{label}: {timings['total']:.1f} s for {computed} frames{rate}; the main "
              "thread " + ", ".join(f"{name} {timings[name]:.1f} s" for name in
                                    ("waiting for frames", "jax stage",
                                     "waiting for writers")), file=stream, flush=True)
    return 1 if failed else 0

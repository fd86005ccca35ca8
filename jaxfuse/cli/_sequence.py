"""Shared machinery of the sequence commands (``correct``, ``upsample`` on many frames):
the batch flags, device selection, a resumable output folder with one result per
frame, and the progress line. A command supplies ``produce`` (host work for one
frame) and ``consume`` (the batched JAX stage) and calls :func:`run_frames`."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Callable, Hashable, Iterator, Sequence

from ._progress import Progress

__all__ = ["FarReturns", "add_compress_argument", "add_sequence_arguments", "by_shape",
           "frame_mesh_for", "output_for", "parse_topics", "request_devices", "run_frames"]

_FORCE_CPU = "--xla_force_host_platform_device_count"


# the sequence flags' defaults; a one-file run names those given otherwise (ignored there)
_DEFAULTS = {"batch_size": 8, "chunk_size": None, "devices": None, "workers": 2, "writers": 2,
             "resume": False}


def add_sequence_arguments(parser, *, bags: str | None = None,
                           formats: Sequence[str] = ("npz",), devices: bool = True) -> None:
    """The batch and output flags, plus the bag-input flags for ``bags="scan"``
    (``--topic``, a multi-beam cloud) or ``bags="stereo"`` (``--topics``,
    ``--lidar-to-camera``); ``--format`` where ``formats`` offers more than one;
    ``--chunk-size`` and ``--devices`` where ``devices``."""
    group = parser.add_argument_group("sequences")
    if bags == "scan":
        group.add_argument("--topic", default=None,
                           help="bag input: the PointCloud2 (laser ids as for a .pcd) or "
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
    group.add_argument("--batch-size", type=int, default=_DEFAULTS["batch_size"], metavar="N",
                       help="frames per batched JAX call (default 8)")
    if devices:
        group.add_argument("--chunk-size", type=int, default=_DEFAULTS["chunk_size"],
                           metavar="N",
                           help="frames per device in one compiled step (default on a CPU: "
                                "the fastest measured, 4 for correct and 1 for upsample; "
                                "elsewhere a batch's share of each device)")
        group.add_argument("--devices", type=int, default=_DEFAULTS["devices"], metavar="N",
                           help="split batches over N devices (default: all); on a "
                                "CPU-only machine the host is split into N XLA devices")
    group.add_argument("--workers", type=int, default=_DEFAULTS["workers"], metavar="N",
                       help="threads loading frames and running stereo ahead of the JAX "
                            "stage (default 2)")
    group.add_argument("--writers", type=int, default=_DEFAULTS["writers"], metavar="N",
                       help="threads writing results while the next batch is computed "
                            "(default 2; at most N + 1 frames wait for them)")
    group.add_argument("--resume", action="store_true",
                       help="continue an interrupted run in the same output folder, "
                            "skipping finished frames")
    if len(formats) > 1:
        kinds = {"npz": "npz (every array)", "pcd": "pcd (binary PCD: x y z and the other "
                 "arrays as fields, for PCL, Open3D and ROS tools)", "ply": "ply (binary PLY: "
                 "x y z red green blue intensity, for Open3D, CloudCompare and MeshLab)",
                 "bin": "bin (KITTI velodyne: float32 x y z intensity, for KITTI's "
                 "3D-detection toolchains)"}
        group.add_argument("--format", choices=tuple(formats), default=None,
                           help=f"one file per frame: {', '.join(kinds[f] for f in formats)}; "
                                f"default {formats[0]}")
        parser.set_defaults(_default_format=formats[0])


def check_one_file_run(args) -> None:
    """The sequence flags given to a run whose ``--out`` is one file: a ``--format`` other
    than the file's own suffix is an error (the name sets the format; it was ignored), and
    the other flags, which such a run ignores, are named in one warning line (``--resume``
    there resumed nothing, without a word)."""
    given, suffix = getattr(args, "format", None), args.out.suffix.lower()[1:]
    if given is not None and given != suffix:
        raise ValueError(f"--format {given} is for a folder --out (one file per frame); "
                         f"--out {args.out} is one .{suffix} file, whose name sets its format")
    ignored = [f"--{name.replace('_', '-')}" for name, default in _DEFAULTS.items()
               if getattr(args, name, default) != default]
    if ignored:
        print(f"jaxfuse {args.command}: warning: {', '.join(ignored)} "
              f"{'is' if len(ignored) == 1 else 'are'} for a folder --out (one file per "
              "frame); ignored for one file", file=sys.stderr)


def frames(count: int) -> str:
    """``"1 frame"``, ``"3 frames"``: a count of frames for a message."""
    return f"{count} frame" + ("" if count == 1 else "s")


class FarReturns:
    """The frames whose scans hold returns beyond :data:`~jaxfuse._checks.MAX_RANGE`
    (which the kernels leave out), counted in the loader threads and reported in one
    line at the end of a run, as the one-frame commands warn of them."""

    def __init__(self):
        self.frames = []  # (source, count); list.append is atomic across threads

    def check(self, points, source: str) -> None:
        from .._checks import far_returns

        count = int(far_returns(points, source, warn=False).sum())
        if count:
            self.frames.append((source, count))

    def report(self, label: str) -> None:
        from .._checks import MAX_RANGE

        if self.frames:
            print(f"jaxfuse {label}: warning: returns beyond {MAX_RANGE:g} m, further than a "
                  f"lidar measures (corrupt returns?), in {len(self.frames)} of the frames "
                  f"({sum(n for _, n in self.frames)} in all, first {self.frames[0][0]}); "
                  "left out", file=sys.stderr)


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


def parse_topics(text: str | None) -> dict | None:
    """``--topics NAME=TOPIC,...`` as a dict (None when not given); the names are
    checked by :func:`jaxfuse.io.open_stereo`."""
    if not text:
        return None
    topics = {}
    for item in text.split(","):
        name, sep, topic = item.partition("=")
        if not sep or not topic:
            raise ValueError(f"--topics: expected NAME=TOPIC, got {item!r}")
        topics[name.strip()] = topic.strip()
    return topics


def add_compress_argument(parser) -> None:
    """``--compress``: deflate ``.npz`` (LZF for PCD) output, for one file or a folder."""
    parser.add_argument("--compress", action="store_true",
                        help="compress the output (npz: deflate, pcd: binary_compressed); "
                             "off by default: a lidar cloud shrinks by 1-18 %% for 3-25x "
                             "the write time")


def by_shape(frames, compute) -> Iterator:
    """Each frame's result, in order, for a batch whose frames need not share one compiled
    shape: ``frames`` is ``[(shape, frame), ...]`` and ``compute(shape, [frame, ...])``
    returns (or yields) the results of that shape's frames (one call per shape in the
    batch). A result is yielded as soon as it and those of the frames before it are
    computed: a batch of one shape streams through, frame by frame."""
    waiting, next_index = {}, 0
    for shape in dict.fromkeys(shape for shape, _ in frames):
        index = [i for i, (s, _) in enumerate(frames) if s == shape]
        for i, result in zip(index, compute(shape, [frames[i][1] for i in index])):
            waiting[i] = result
            del result  # (not held while the next one is computed)
            while next_index in waiting:
                yield waiting.pop(next_index)
                next_index += 1


def _check_batch_flags(args) -> None:
    for flag in ("batch_size", "workers", "writers"):
        if getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= 1, got "
                             f"{getattr(args, flag)}")


def output_for(args):
    """The run folder's output format from ``--format`` and ``--compress``."""
    from ..batch import output_format

    name = getattr(args, "format", None) or getattr(args, "_default_format", "npz")
    return output_format(name, compress=getattr(args, "compress", False))


def run_frames(args, *, out: Path, keys: Sequence[Hashable], config: dict,
               produce: Callable, consume: Callable[[list], list],
               finish: Callable | None = None, label: str = "frames", stream=None,
               left_out: Sequence[Hashable] = ()) -> int:
    """Compute every frame of ``keys`` not yet in ``out`` and store one file each
    (``--format``, ``--compress``), written by ``--writers`` threads.

    ``produce`` is the per-frame host stage (``--workers`` threads), ``consume`` the
    batched JAX stage (this thread), ``finish`` per-frame host work after it (in the
    writer threads). A frame whose input cannot be read or processed on the host is
    reported (one line) and skipped; the others go on. ``left_out``: frames of the
    recording not in ``keys`` because a file they need is missing (the source said
    which). Returns the exit status: 0, or 1 when some frames failed (run again with
    ``--resume`` to retry just those) or were left out.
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
    print(f"{label}: {len(keys) - len(run.pending(keys))} of {frames(len(keys))} in {out}/ "
          f"({computed} computed now)"
          + (f"; {len(failed)} failed (first {failed[0]}), see {out}/manifest.json, retry "
             "with --resume" if failed else "")
          + (f"; {len(left_out)} more left out for a missing file (first {left_out[0]})"
             if left_out else ""), file=stream, flush=True)
    if computed:
        after = computed - timings["first batch frames"]
        rate = (f", {after / max(timings['total'] - timings['first batch'], 1e-9):.1f} "
                f"frames/s after the first batch ({timings['first batch']:.1f} s, compiling)"
                if after > 0 else "")
        print(f"{label}: {timings['total']:.1f} s for {frames(computed)}{rate}; the main "
              "thread " + ", ".join(f"{name} {timings[name]:.1f} s" for name in
                                    ("waiting for frames", "jax stage",
                                     "waiting for writers")), file=stream, flush=True)
    return 1 if failed or left_out else 0

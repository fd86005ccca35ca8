"""Shared machinery of the sequence commands (``correct``, ``upsample`` on many frames):
the batch flags, device selection, a resumable output folder with one result per
frame, and the progress line. A command supplies ``produce`` (host work for one
frame) and ``consume`` (the batched JAX stage) and calls :func:`run_frames`."""

from __future__ import annotations

import os
from pathlib import Path
from dataclasses import dataclass, field
from typing import Callable, Hashable, Sequence

from ._progress import Progress

__all__ = ["KittiSequence", "add_sequence_arguments", "frame_mesh_for", "open_kitti_sequence",
           "request_devices", "run_frames"]

_FORCE_CPU = "--xla_force_host_platform_device_count"


def add_sequence_arguments(parser) -> None:
    group = parser.add_argument_group("sequences")
    group.add_argument("--batch-size", type=int, default=8, metavar="N",
                       help="frames per batched JAX call (default 8)")
    group.add_argument("--devices", type=int, default=None, metavar="N",
                       help="split batches over N devices (default: all); on a CPU-only "
                            "machine the host is split into N XLA devices")
    group.add_argument("--workers", type=int, default=2, metavar="N",
                       help="threads loading frames and running stereo ahead of the JAX "
                            "stage (default 2)")
    group.add_argument("--resume", action="store_true",
                       help="continue an interrupted run in the same output folder, "
                            "skipping finished frames")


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
    return frame_mesh(devices[:count])


@dataclass(frozen=True)
class KittiSequence:
    """The frames of a KITTI folder: ``keys`` (frame ids, in order), ``load(key)`` ->
    :class:`jaxfuse.io.KittiFrame`, and ``report``: lines about frames left out."""

    keys: list
    load: Callable
    layout: str
    report: list = field(default_factory=list)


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
        return KittiSequence(keys, lambda key: io.load_kitti_frame(path, key,
                                                                   need_right=need_right),
                             "object", report)
    if (path / "image_02" / "data").is_dir():
        if not hasattr(io, "KittiRawDrive"):
            raise ValueError(f"{path} is a KITTI raw drive, but this jaxfuse has no raw-drive "
                             "reader (jaxfuse.io.KittiRawDrive)")
        drive = io.KittiRawDrive(path, need_right=need_right)
        position = {fid: i for i, fid in enumerate(drive.frame_ids)}
        return KittiSequence(list(drive.frame_ids), lambda key: drive[position[key]], "raw",
                             list(drive.report))
    raise ValueError(f"{path} is neither a KITTI object folder (image_2/, velodyne/, calib/) "
                     "nor a raw drive (image_02/data/, velodyne_points/data/)")


def _check_batch_flags(args) -> None:
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")


def run_frames(args, *, out: Path, keys: Sequence[Hashable], config: dict,
               produce: Callable, consume: Callable[[list], list],
               label: str = "frames", stream=None) -> int:
    """Compute every frame of ``keys`` not yet in ``out`` and store one ``.npz`` each.

    Returns the number of frames computed now. Interrupting (Ctrl-C, kill) loses
    at most the batch in flight; run again with ``--resume`` to continue.
    """
    from ..batch import RunFolder, run_sequence

    _check_batch_flags(args)
    if not keys:
        raise ValueError("the input holds no frames")
    run = RunFolder(out, config=config, resume=args.resume)
    progress = Progress(label=label, stream=stream)
    progress.start(len(keys) - len(run.pending(keys)), len(keys))
    return run_sequence(run, keys, produce=produce, consume=consume,
                        batch_size=args.batch_size, workers=args.workers,
                        on_batch=progress.update)

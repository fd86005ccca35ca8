"""``jaxfuse correct`` on a whole sequence: a KITTI object folder, raw drive or ROS bag in, one
``<frame>.npz`` per frame out (corrected depth, coefficients, status), batched over
devices and resumable. Called by :mod:`jaxfuse.cli.correct` when ``--out`` is a folder.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from . import _sequence

__all__ = ["correct_kernel", "run_correct_sequence"]

_CANVAS = 32  # depth maps are padded (NaN) to a multiple of this, so that slightly
# different image sizes (KITTI object frames: 1224-1242 x 370-376) share one compiled shape


def _canvas(h: int, w: int) -> tuple[int, int]:
    return math.ceil(h / _CANVAS) * _CANVAS, math.ceil(w / _CANVAS) * _CANVAS


def correct_kernel(*, canvas: tuple[int, int], method: str, model, max_depth: float):
    """The sequence's one-frame JAX kernel: a stereo depth map on the ``canvas``
    (``(H, W)``, NaN-padded), ``fx, fy, cx, cy``, the scan in the camera and its mask ->
    corrected depth, coefficients, status, pairs used, pixels put beyond range."""
    from .. import PinholeCamera
    from ..planar import correct_depth

    height, width = canvas

    def kernel(depth, intrinsics, scan, valid):
        camera = PinholeCamera(fx=intrinsics[0], fy=intrinsics[1], cx=intrinsics[2],
                               cy=intrinsics[3], width=width, height=height)
        res = correct_depth(depth, camera, scan, valid, method=method, model=model,
                            max_depth=max_depth)
        return res.depth, res.model.coeffs, res.model.far_depth, res.model.status, \
            res.model.n_pairs, res.beyond_range

    return kernel


def _selected_frames(args):
    """The stereo source of ``args.root`` and the keys to correct (``--frame``, else
    all); prints the source's report."""
    from .. import io

    seq = io.open_stereo(args.root, scan_elevation=args.scan_elevation,
                         topics=_sequence.parse_topics(args.topics),
                         lidar_to_camera=args.lidar_to_camera)
    keys = seq.keys
    if args.frame:
        unknown = sorted(set(args.frame) - set(keys))
        if unknown:
            raise ValueError(f"frame(s) {', '.join(unknown[:5])} not in {args.root} "
                             f"(it has {len(keys)} complete frames)")
        keys = [k for k in keys if k in set(args.frame)]
    for line in seq.report:
        print(f"jaxfuse correct: {line}", file=sys.stderr)
    if not keys:
        raise ValueError(f"{args.root}: no frame has left and right images, a scan and "
                         "calibration")
    return seq, keys


def _kernel_inputs(frame):
    """One frame's host stage (a loader thread): its canvas, and SGBM depth on that
    NaN-padded canvas, ``fx, fy, cx, cy``, the scan and its mask, the image size and the
    frame's note."""
    from ..stereo import compute_disparity, disparity_to_depth

    h, w = frame.left.shape[:2]
    canvas = _canvas(h, w)
    K = frame.K
    depth, _ = disparity_to_depth(compute_disparity(frame.left, frame.right),
                                  focal=float(K[0, 0]), baseline=frame.baseline)
    padded = np.full(canvas, np.nan, np.float32)
    padded[:h, :w] = depth
    intrinsics = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float32)
    return canvas, (padded, intrinsics, frame.scan_cam, frame.scan_valid, (h, w), frame.note)


def run_correct_sequence(args, *, scan_capacity: int = 4096) -> int:
    """Correct every frame of ``args.root`` (frames ``args.frame`` if given) into the
    folder ``args.out``; uses ``args.method``, ``args.scan_elevation`` and the
    sequence flags of :func:`jaxfuse.cli._sequence.add_sequence_arguments`."""
    _sequence.request_devices(args.devices)
    import jax

    from ..batch import pad_points, sharded_map
    from ..planar import describe_uncorrected, error_model

    seq, keys = _selected_frames(args)
    mesh = _sequence.frame_mesh_for(args.devices)
    chunk_size = _sequence.chunk_size_for(args, mesh, cpu=4)
    runs = {}  # canvas -> its compiled step (frames of other sizes need no first frame's)
    beyond, statuses = [], []  # per frame computed in this run

    def compute(canvas, frames):
        if canvas not in runs:
            runs[canvas] = sharded_map(correct_kernel(
                canvas=canvas, method=args.method, model=error_model(args.model),
                max_depth=args.max_depth), chunk_size=chunk_size, mesh=mesh)
        depth, intrinsics, scans, valids, sizes, notes = zip(*frames)
        scan = pad_points(scans, capacity=scan_capacity, overflow="truncate")
        valid = pad_points(valids, capacity=scan_capacity, overflow="truncate").values
        steps = runs[canvas].steps(np.stack(depth), np.stack(intrinsics), scan.values,
                                   scan.mask & valid)
        outputs = [frame for step in steps for frame in zip(*step)]  # one tuple per frame
        return [{"depth": d[:h, :w], "coeffs": coeffs, "far_depth": far, "status": status,
                 "n_pairs": n_pairs, "beyond_range": n_beyond, "scan": np.array(note),
                 "scan_dropped": np.int64(dropped), "method": np.array(args.method)}
                for (d, coeffs, far, status, n_pairs, n_beyond), (h, w), note, dropped
                in zip(outputs, sizes, notes, scan.dropped)]

    def consume(frames):
        results = list(_sequence.by_shape(frames, compute))
        beyond.extend(int(r["beyond_range"]) for r in results)
        statuses.extend(int(r["status"]) for r in results)
        return results

    config = {"command": "correct", "input": str(Path(args.root).resolve()),
              "method": args.method, "scan_elevation": args.scan_elevation,
              "max_depth": args.max_depth,
              "topics": args.topics, "lidar_to_camera": str(args.lidar_to_camera),
              "scan_capacity": scan_capacity, "frames": keys}
    print(f"correct: {mesh.devices.size} {jax.devices()[0].platform} device(s), batches of "
          f"{args.batch_size}, {args.workers} host thread(s)", file=sys.stderr)
    status = _sequence.run_frames(
        args, out=args.out, keys=keys, config=config, consume=consume, label="correct",
        produce=lambda key: _kernel_inputs(seq.load(key)),
        left_out=() if args.frame else seq.left_out)
    if beyond:
        print(f"correct: {sum(beyond)} pixels put beyond {args.max_depth:g} m (NaN) over "
              f"{_sequence.frames(len(beyond))} (each frame's count: beyond_range in its .npz)",
              file=sys.stderr)
    uncorrected = describe_uncorrected(statuses) if statuses else None
    if uncorrected:
        print(uncorrected, file=sys.stderr)
    return status

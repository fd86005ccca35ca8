"""``jaxfuse colorize`` on a whole KITTI folder or raw drive: one coloured cloud per frame
(``<frame>.ply``: x y z, red green blue and the scan's intensity; or ``<frame>.pcd`` with
``--format pcd``), batched and resumable as the other sequence commands. Called by
:mod:`jaxfuse.cli.colorize` when ``--out`` is a folder; its checks of a frame
(:func:`checked_view`) are the one-frame command's too.

Where the work runs: reading a frame, its rings' rows and the scan checks in the
``--workers`` loader threads; the upsampling (``--factor``) and the colouring in the JAX
stage (this thread); keeping the points the camera sees and writing in the ``--writers``
threads.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from . import _sequence

__all__ = ["checked_view", "colorize_kernel", "run_colorize_sequence"]


def checked_view(frame, source: str):
    """A frame's image as RGB (a grey camera's level in r, g and b) and its seam gap in
    cm where it is above :data:`~jaxfuse.io.SEAM_TOLERANCE_CM` (else None: no motion
    seen, or no seam to measure); refuses an empty scan and one not in metres, naming
    ``source``."""
    from jaxfuse._checks import check_metres
    from jaxfuse.io import SEAM_TOLERANCE_CM, seam_gap

    if len(frame.points) == 0:
        raise ValueError(f"{source}: the scan holds no points")
    check_metres(frame.points, source)
    gap = None
    if frame.time is not None:
        gap_m, _ = seam_gap(frame.points, frame.ring, frame.time)
        if 100 * abs(gap_m) > SEAM_TOLERANCE_CM:  # NaN (no seam to measure) says nothing
            gap = 100 * abs(gap_m)
    image = frame.image
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return image, gap


def colorize_kernel(*, rows: int, width: int, height: int, with_intensity: bool, cols: int,
                    factor: int, max_std, method: str, radius: int):
    """One frame's JAX kernel: padded points ``(C, 3)``, their rows ``(C,)``, padding mask,
    optionally intensity ``(C,)``, then the ``(height, width, 3)`` image, ``T_cam_lidar``
    ``(4, 4)`` and ``fx, fy, cx, cy`` -> points (upsampled x ``factor`` first when it is
    above 1), the mask of those the camera sees, their RGB (0-255 floats) and, given
    one, their intensity. Returns beyond :data:`~jaxfuse._checks.MAX_RANGE` are left out."""
    import jax.numpy as jnp

    from jaxfuse._checks import MAX_RANGE
    from jaxfuse.colorize import colorize
    from jaxfuse.geometry import PinholeCamera

    from ._upsample_sequence import upsample_kernel

    densify = (upsample_kernel(rows=rows, cols=cols, factor=factor, max_std=max_std,
                               method=method) if factor > 1 else None)

    def kernel(points, row, valid, *rest):
        intensity, (image, T, intrinsics) = ((rest[0], rest[1:]) if with_intensity
                                             else (None, rest))
        valid = valid & (jnp.sum(points * points, axis=1) <= MAX_RANGE ** 2)
        if densify is not None:
            points, valid, _, *dense = densify(points, row, valid, intensity)
            intensity = dense[0] if dense else None
        fx, fy, cx, cy = intrinsics
        camera = PinholeCamera(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height)
        colors = colorize(points, image, T, camera, method=method, valid=valid, radius=radius)
        out = (points, colors.mask, colors.rgb)
        return out if intensity is None else (*out, intensity)

    return kernel


def rgb_bytes(rgb) -> np.ndarray:
    """``(N, 3)`` colours in 0-255 (``Colors.rgb`` of a uint8 image) as uint8, rounded."""
    return np.clip(np.round(np.asarray(rgb)), 0, 255).astype(np.uint8)


def _finish(result) -> dict:
    """What is stored of one frame (a writer thread): the points the camera sees, their
    colour as ``rgb`` ``(N, 3)`` uint8 and their intensity."""
    from ._upsample_sequence import rows_where

    points, mask, rgb, *intensity = result
    stored = {"points": rows_where(points, mask), "rgb": rgb_bytes(rows_where(rgb, mask))}
    if intensity:
        stored["intensity"] = intensity[0][mask]
    return stored


def _produce(frame, *, cols: int, factor: int, moved: list, far):
    """One frame's host stage (a loader thread): its shape key and the kernel's inputs."""
    import jaxfuse.range_image as ri
    from jaxfuse.geometry import PinholeCamera

    from ._upsample_sequence import check_dense_size

    points = frame.points
    image, gap = checked_view(frame, frame.source)
    if gap is not None:
        moved.append(frame.source)
    far.check(points, frame.source)
    h, w = image.shape[:2]
    cam = PinholeCamera.from_matrix(frame.K, width=w, height=h)  # (checks K)
    rows = 0
    row = np.zeros(len(points), np.int32)
    if factor > 1:
        row, rows = ri.sort_rings(points, frame.ring)
        ri.check_scan(points, row, cols=cols, source="scan")
        check_dense_size(rows=rows, cols=cols, factor=factor)
    intensity = frame.intensity
    parts = (points, row) if intensity is None else (points, row, intensity)
    extra = (image, np.asarray(frame.T_cam_lidar, np.float32),
             np.array([cam.fx, cam.fy, cam.cx, cam.cy], np.float32))
    return (rows, h, w, intensity is not None), (parts, extra)


def run_colorize_sequence(args) -> int:
    """Colour every frame of the KITTI folder or drive ``args.source`` into the folder
    ``args.out``; uses ``args.factor``, ``args.method``, ``args.max_std``, ``args.cols``,
    ``args.radius`` and the sequence flags of
    :func:`jaxfuse.cli._sequence.add_sequence_arguments`."""
    import functools

    import jax

    from .. import io
    from ..batch import frame_mesh, sharded_map
    from ._upsample_sequence import PaddedSteps

    if io.lidar_camera_layout(args.source) == "opencalib":
        raise ValueError(f"{args.source} is an OpenCalib folder, which holds one frame; give "
                         "--out a .ply or .pcd file")
    source = io.open_lidar_camera(args.source)
    for line in source.report:
        print(f"jaxfuse colorize: {line}", file=sys.stderr)
    if not source.keys:
        raise ValueError(f"{args.source}: no frame has a scan, an image_2/ image and "
                         "calibration")
    mesh = frame_mesh(devices=jax.devices()[:1])
    steps = PaddedSteps(lambda shape: sharded_map(colorize_kernel(
        rows=shape[0], height=shape[1], width=shape[2], with_intensity=shape[3],
        cols=args.cols, factor=args.factor, max_std=args.max_std, method=args.method,
        radius=args.radius), chunk_size=1, mesh=mesh))
    unseen, moved, far = [], [], _sequence.FarReturns()

    def consume(keyed):  # [(key, frame), ...]: the key names a frame that sees no point
        keys, frames = zip(*keyed)
        for key, result in zip(keys, steps(list(frames))):
            if not result[1].any():
                unseen.append(key)
            yield result
            del result  # (not held while the next frame is computed)

    config = {"command": "colorize", "input": str(Path(args.source).resolve()),
              "factor": args.factor, "method": args.method, "max_std": args.max_std,
              "cols": args.cols, "radius": args.radius, "frames": source.keys}
    produce = functools.partial(_produce, cols=args.cols, factor=args.factor, moved=moved,
                                far=far)
    status = _sequence.run_frames(args, out=args.out, keys=source.keys, config=config,
                                  produce=lambda key: (key, produce(source.load(key))),
                                  consume=consume, finish=_finish, label="colorize",
                                  left_out=source.left_out)
    far.report("colorize")
    if moved:
        print(f"jaxfuse colorize: warning: the sweeps of {_sequence.frames(len(moved))} differ "
              f"in range at their seam by more than {io.SEAM_TOLERANCE_CM} cm (first "
              f"{moved[0]}): the lidar moved during the sweep; deskew the scans "
              "(jaxfuse.io.deskew)",
              file=sys.stderr)
    if unseen:
        print(f"colorize: in {_sequence.frames(len(unseen))} (first {unseen[0]}) the camera sees "
              "none of the points (their clouds are empty); check the scans and the extrinsic",
              file=sys.stderr)
        return 1
    return status

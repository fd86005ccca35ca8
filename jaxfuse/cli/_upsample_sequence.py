"""``jaxfuse upsample`` on a whole sequence: a KITTI object folder, raw drive, ROS bag or
packet capture (Velodyne, Ouster) in, one ``<frame>.npz`` per frame out (``points (M, 3)``
float32, ``interpolated (M,)`` bool, ``ring (M,)`` uint16 and, where the scans have one,
``intensity (M,)`` float32, as the single-scan command writes; or a binary ``<frame>.pcd``
or KITTI ``<frame>.bin`` with ``--format``), batched over devices and resumable. Called by
:mod:`jaxfuse.cli.upsample` when the input is a folder, a bag or a capture.

Where the work runs: reading a scan, its ring ids (KITTI: from scan order), the
rings' rows and the range-image checks in the ``--workers`` loader threads; the range
image and the upsampling in the JAX stage (this thread); dropping the empty pixels
and writing in the ``--writers`` threads.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np

from . import _sequence

__all__ = ["PaddedSteps", "check_intensity", "densify_scan", "finish_frame", "rows_where",
           "run_upsample_sequence", "upsample_kernel"]


_BYTES_A_PIXEL = 32  # peak memory a dense pixel adds to `jaxfuse upsample`: 30-31 measured
#                      (KITTI, x10 -> x40 -> x80: 351 -> 468 -> 615 MiB)
_MAX_ROWS = 65535     # the outputs' ring field is uint16


def check_dense_size(*, rows: int, cols: int, factor: int, frames: int = 1) -> None:
    """A ``ValueError`` naming the fix where ``rows`` rings x ``factor`` cannot be made:
    more rows than the outputs' uint16 ``ring`` holds, or more memory than is available for
    ``frames`` dense images at once (:func:`~jaxfuse._host_memory.available_memory`)."""
    from .._host_memory import available_memory

    dense = (rows - 1) * factor + 1
    if dense > _MAX_ROWS:
        raise ValueError(f"--factor {factor} makes {dense} rows of {rows} rings, more than "
                         f"the {_MAX_ROWS} the outputs' ring field holds; use --factor "
                         f"{(_MAX_ROWS - 1) // max(rows - 1, 1)} or less")
    need, free = dense * cols * _BYTES_A_PIXEL * frames, available_memory()
    if free is not None and need > free:
        batch = f" each, {frames} at once" if frames > 1 else ""
        raise ValueError(f"--factor {factor} makes a {dense} x {cols} range image{batch}: "
                         f"about {need / 2**30:.1f} GiB, more than the {free / 2**30:.1f} GiB "
                         "available; use a smaller --factor or --cols"
                         + (" or --batch-size" if frames > 1 else ""))


def upsample_kernel(*, rows: int, cols: int, factor: int, max_std, method: str):
    """The sequence's one-frame JAX kernel: padded points ``(C, 3)``, their rows
    ``(C,)``, padding mask and optionally intensity ``(C,)`` -> every pixel of the
    upsampled image as points ``(R * cols, 3)``, its mask, which pixels were measured
    and, given an intensity, each pixel's."""
    import jaxfuse.range_image as ri
    from jaxfuse._checks import MAX_RANGE

    def kernel(points, row, valid, intensity=None):  # (returns beyond MAX_RANGE: none)
        image = ri.from_points(points, ring=row, valid=valid, rows=rows, cols=cols,
                               sorted_rings=True, intensity=intensity, max_range=MAX_RANGE)
        dense = ri.upsample(image, factor=factor, max_std=max_std, method=method)
        out, mask = ri.to_points(dense)
        result = out, mask, dense.measured.reshape(-1)
        return result if intensity is None else (*result, dense.intensity.reshape(-1))

    return kernel


def densify_scan(points, ring, intensity, *, cols: int, factor: int, max_std, method: str,
                 source: str):
    """One scan through :func:`upsample_kernel` (the one-scan commands): its number of
    rows, and the kernel's outputs as numpy. ``source`` names the scan in errors."""
    import jax

    import jaxfuse.range_image as ri

    from jaxfuse._checks import far_returns

    row, rows = ri.sort_rings(points, ring)
    ri.check_scan(points, row, cols=cols, source=source)
    check_dense_size(rows=rows, cols=cols, factor=factor)
    kernel = jax.jit(upsample_kernel(rows=rows, cols=cols, factor=factor, max_std=max_std,
                                     method=method))
    valid = ~far_returns(points, source)  # (the kernel leaves them out; this says so)
    return rows, [np.asarray(a) for a in kernel(points, row, valid, intensity)]


def finish_frame(result, *, cols: int) -> dict:
    """What is stored of one frame (in a writer thread): the pixels that hold a point,
    with the row of the upsampled image each lies in (``ring``, 0 = the top row)."""
    out, mask, measured, *intensity = result
    per_row = np.count_nonzero(mask.reshape(-1, cols), axis=1)  # (no int64 index array)
    ring = np.repeat(np.arange(len(per_row), dtype=np.uint16), per_row)
    stored = {"points": rows_where(out, mask), "interpolated": ~measured[mask], "ring": ring}
    if intensity:
        stored["intensity"] = intensity[0][mask]
    return stored


def check_intensity(output, intensity, source: str) -> None:
    """A KITTI ``.bin`` output needs the scan's intensity: refuse before computing."""
    if output.suffix == ".bin" and intensity is None:
        raise ValueError(f"{source} has no intensity, which a KITTI .bin output needs "
                         "(x y z intensity); write .npz or .pcd")


def rows_where(values, mask):
    """``values[mask]`` for ``(M, k)`` rows, by moving each row as one opaque item: 3.2
    against 16 ms for the 1.3 million rows of a KITTI scan x10 (numpy copies a row of
    a 2-D boolean selection element by element)."""
    values = np.ascontiguousarray(values)
    rows = values.view(np.dtype((np.void, values.dtype.itemsize * values.shape[1])))
    return rows[:, 0][mask].view(values.dtype).reshape(-1, values.shape[1])


class PaddedSteps:
    """The JAX stage of a run whose frames may differ in ring count, size and whether
    they carry an intensity: one compiled step per frame shape (``make_run(shape)``;
    for upsampling the ring count, as a laser that sees nothing in a frame, such as a
    VLP-16's top laser under open sky, leaves one row fewer, and the intensity), all
    padded to one point capacity that grows, in steps of 4096, when a larger frame comes
    (a recompilation; it never shrinks, so a run compiles a few shapes at most)."""

    def __init__(self, make_run):
        self._make_run, self._runs, self.capacity = make_run, {}, 0

    def __call__(self, frames):
        """``[(shape, ((points, row[, intensity]), extra)), ...]`` -> each frame's kernel
        outputs, in order; ``extra`` holds arrays of one shape in every frame of that
        ``shape`` (stacked, passed after the padded ones). Yielded as each step ends: a
        frame goes to the writers without waiting for the rest of its batch (over a
        500-frame drive, 50-100 MiB less peak memory than handing the batch over whole;
        ``benchmarks/range_speed.md``)."""
        from ..batch import choose_capacity, pad_points

        largest = max(len(parts[0]) for _, (parts, _) in frames)
        if largest > self.capacity:  # 25 % headroom, so that frames near it share it
            self.capacity = choose_capacity([int(largest * 1.25)], multiple=4096)

        def compute(shape, group):
            if shape not in self._runs:
                self._runs[shape] = self._make_run(shape)
            parts, extra = zip(*group)
            padded = [pad_points(part, capacity=self.capacity) for part in zip(*parts)]
            arrays = [padded[0].values, padded[1].values, padded[0].mask,
                      *(p.values for p in padded[2:]), *(np.stack(e) for e in zip(*extra))]
            for step in self._runs[shape].steps(*arrays):
                yield from (tuple(a[t] for a in step) for t in range(len(step[0])))
                del step  # (not held while the next step is computed)

        return _sequence.by_shape(frames, compute)


def _open_scans(args):
    """``args.input``'s scans with their intensity; its report printed. Refuses a file
    ``--out`` and an input without frames."""
    from .. import io

    if args.out.suffix:
        # a folder that holds no scans is the error to name first (a bag would be decoded)
        if Path(args.input).is_dir() and not io.is_bag(args.input):
            io.open_scans(args.input)
        raise ValueError(f"with a sequence as input, --out must be a folder, got {args.out}")
    scans = io.open_scans(args.input, topic=args.topic, metadata=args.metadata,
                          return_intensity=True)
    for line in scans.report:
        print(f"jaxfuse upsample: {line}", file=sys.stderr)
    if not scans.keys:
        raise ValueError("the input holds no frames")
    return scans


def run_upsample_sequence(args) -> int:
    """Upsample every scan of ``args.input`` (folder or bag) into the folder ``args.out``;
    uses ``args.factor``, ``args.method``, ``args.max_std``, ``args.cols``, ``args.topic``,
    ``args.metadata`` and the
    sequence flags of :func:`jaxfuse.cli._sequence.add_sequence_arguments`."""
    _sequence.request_devices(args.devices)
    import jax

    import jaxfuse.range_image as ri

    from ..batch import sharded_map

    scans = _open_scans(args)
    keys = scans.keys
    output = _sequence.output_for(args)
    mesh = _sequence.frame_mesh_for(args.devices)
    chunk_size = _sequence.chunk_size_for(args, mesh, cpu=1)
    consume = PaddedSteps(lambda shape: sharded_map(
        upsample_kernel(rows=shape[0], cols=args.cols, factor=args.factor, max_std=args.max_std,
                        method=args.method), chunk_size=chunk_size, mesh=mesh))

    far = _sequence.FarReturns()

    def produce(key):  # each frame keeps its intensity where it has one
        points, rings, intensity = scans.load(key)
        check_intensity(output, intensity, "the scan")
        far.check(points, f"frame {key}")
        row, rows = ri.sort_rings(points, rings)
        ri.check_scan(points, row, cols=args.cols, source="scan")
        check_dense_size(rows=rows, cols=args.cols, factor=args.factor,
                         frames=args.batch_size)
        parts = (points, row) if intensity is None else (points, row, intensity)
        return (rows, intensity is not None), (parts, ())

    config = {"command": "upsample", "input": str(Path(args.input).resolve()),
              "factor": args.factor, "method": args.method, "max_std": args.max_std,
              "cols": args.cols, "topic": args.topic, "frames": keys,
              "arrays": ["points", "interpolated", "ring", "intensity where the scan has one"],
              "metadata": None if args.metadata is None else str(Path(args.metadata).resolve())}
    print(f"upsample: {mesh.devices.size} {jax.devices()[0].platform} device(s), batches of "
          f"{args.batch_size}, {args.workers} host thread(s)", file=sys.stderr)
    finish = functools.partial(finish_frame, cols=args.cols)
    status = _sequence.run_frames(args, out=args.out, keys=keys, config=config,
                                  produce=produce, consume=consume, finish=finish,
                                  label="upsample", left_out=scans.left_out)
    far.report("upsample")
    return status

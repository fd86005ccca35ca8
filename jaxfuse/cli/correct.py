"""``jaxfuse correct``: planar-lidar correction of KITTI stereo depth.

The planar scan is one velodyne ring (the one whose median elevation is nearest
``--scan-elevation``), mapped into the left rectified camera with the frame's
calibration; stereo depth is SGBM on ``image_2``/``image_3``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from .._options import ERROR_MODEL_NAMES
from . import CLIError, check_outputs_apart
from ._sequence import add_compress_argument, add_sequence_arguments, check_one_file_run

__all__ = ["add_arguments", "run"]


def add_arguments(parser) -> None:
    parser.add_argument("root", type=Path, nargs="?", help="KITTI object-layout folder (e.g. "
                        "../shared/data/kitti/training), odometry sequence, tracking "
                        "folder (frames SEQ_FRAME) or raw drive; with a folder --out also "
                        "a ROS bag; omit it with --stereo-calib")
    parser.add_argument("--frame", action="append", metavar="ID",
                        help="frame id (repeatable), e.g. 000000 (a raw drive's 0000000000, "
                             "or 0); with a folder --out the default is every frame")
    parser.add_argument("--out", type=Path, required=True,
                        help="output .npz, or a folder for one FRAME.npz per frame")
    add_compress_argument(parser)
    parser.add_argument("--method", choices=("robust", "paper"), default="robust")
    parser.add_argument("--model", choices=ERROR_MODEL_NAMES, default=None,
                        help="error model (default: the method's own: affine-inverse-column "
                        "for robust, quadratic for paper); affine-inverse drops the column "
                        "term, offset = disparity offset only")
    parser.add_argument("--scan-elevation", type=float, default=0.0, metavar="DEG",
                        help="use the velodyne ring whose median elevation is nearest DEG "
                        "(default 0)")
    parser.add_argument("--max-depth", type=float, default=1000.0, metavar="M",
                        help="pixels the correction puts at or beyond M metres come back "
                             "invalid (NaN) and are counted (default 1000: 0.39 px of "
                             "disparity on KITTI)")
    add_sequence_arguments(parser, bags="stereo")  # --batch-size, --devices, --resume, ...
    pair = parser.add_argument_group(
        "your own rig", "one unrectified pair: --stereo-calib CALIB.yaml (from `jaxfuse "
        "calibrate-stereo`) --left L --right R --scan SCAN --lidar-to-camera T.yaml, where T "
        "maps the scanner into the raw left camera")
    pair.add_argument("--stereo-calib", type=Path, default=None, metavar="CALIB.yaml")
    pair.add_argument("--left", type=Path, default=None, help="raw left image")
    pair.add_argument("--right", type=Path, default=None, help="raw right image")
    pair.add_argument("--scan", type=Path, default=None, metavar="SCAN",
                      help="planar scan: text with one 'angle range' pair per line (radians, "
                           "metres) or .npz with 'angles' and 'ranges'")
    pair.add_argument("--num-disparities", type=int, default=128, metavar="N",
                      help="SGBM disparity range for --stereo-calib (multiple of 16, "
                           "default 128)")


def run(args) -> int:
    if not np.isfinite(args.max_depth) or args.max_depth <= 0:
        raise ValueError(f"--max-depth must be a positive number of metres, got {args.max_depth}")
    if args.stereo_calib is not None:  # a user's own rig: one unrectified pair
        from ._correct_pair import run_correct_pair
        return run_correct_pair(args)
    if args.root is None:
        raise ValueError("give a KITTI ROOT folder, or --stereo-calib with --left/--right/"
                         "--scan/--lidar-to-camera")
    if args.out.is_dir() or not args.out.suffix:  # a folder: batched, resumable
        from ._correct_sequence import run_correct_sequence
        return run_correct_sequence(args)
    if args.out.suffix.lower() != ".npz":
        raise ValueError(f"--out must end in .npz (one file) or name a folder, got {args.out}")
    check_outputs_apart({"--out": args.out}, [args.root])
    check_one_file_run(args)
    if not args.frame:
        from ..io import open_kitti

        open_kitti(args.root)  # a folder that is no KITTI layout is the error to name first
        raise ValueError("give --frame ID with an .npz --out (or a folder --out for every "
                         "frame)")
    import jax

    from .. import PinholeCamera, planar
    from .._atomic import write_npz
    from ..io import kitti_planar_inputs

    if not args.root.is_dir():
        raise FileNotFoundError(f"KITTI folder not found: {args.root}")
    model = planar.error_model(args.model)
    fn = jax.jit(lambda d, cam, s, v: planar.correct_depth(d, cam, s, v, method=args.method,
                                                           model=model,
                                                           max_depth=args.max_depth))
    frames, stereo, corrected, coeffs, far, status, beyond = [], [], [], [], [], [], []
    for i, fid in enumerate(args.frame, 1):
        inp = kitti_planar_inputs(args.root, fid, scan_elevation=args.scan_elevation)
        h, w = inp.depth.shape
        camera = PinholeCamera.from_matrix(inp.K, width=w, height=h)
        if stereo and stereo[0].shape != inp.depth.shape:
            raise CLIError(f"frame {fid}: image size {w}x{h} differs from the first frame's")
        res = fn(inp.depth, camera, inp.scan_cam, np.ones(len(inp.scan_cam), bool))
        frames.append(inp.frame_id)
        stereo.append(inp.depth)
        corrected.append(np.asarray(res.depth, dtype=np.float32))
        coeffs.append(np.asarray(res.model.coeffs, dtype=np.float64))
        far.append(float(res.model.far_depth))
        status.append(int(res.model.status))
        beyond.append(int(res.beyond_range))
        print(f"[{i}/{len(args.frame)}] frame {inp.frame_id}: ring {inp.ring}, "
              f"{planar.describe(res, max_depth=args.max_depth)}", file=sys.stderr)
    write_npz(args.out, compress=args.compress, frames=np.array(frames),
              depth_stereo=np.stack(stereo), depth=np.stack(corrected),
              coeffs=np.stack(coeffs), far_depth=np.array(far), status=np.array(status),
              beyond_range=np.array(beyond), method=np.array(args.method))
    print(f"wrote {args.out}", file=sys.stderr)
    uncorrected = planar.describe_uncorrected(status)
    if uncorrected:
        print(uncorrected, file=sys.stderr)
    return 0

"""``jaxfuse calibrate-stereo LEFT_GLOB RIGHT_GLOB --board 9x6 --square SIZE --out CALIB.yaml``.

Pairs the sorted matches of the two globs (``left01.jpg`` with ``right01.jpg``, ...),
finds the chessboard in each pair, calibrates the rig and writes an OpenCV YAML file
(optionally ROS ``camera_info`` files too). Prints each pair's status, the RMS values,
the baseline and how well the views determine each rectified view, with a warning on
stderr where that is worse than :data:`jaxfuse.stereo.RAY_SIGMA_WARNING` pixels.
"""

from __future__ import annotations

import glob
import re
import sys
from pathlib import Path

import numpy as np

from jaxfuse.cli import CLIError


def add_arguments(parser) -> None:
    parser.add_argument("globs", nargs="+", metavar="GLOB",
                        help="two quoted glob patterns, LEFT_GLOB then RIGHT_GLOB "
                             "(e.g. 'left/*.jpg' 'right/*.jpg')")
    parser.add_argument("--board", required=True, metavar="COLSxROWS",
                        help="inner corners of the chessboard, e.g. 9x6")
    parser.add_argument("--square", required=True, type=float, metavar="SIZE",
                        help="edge length of one square in metres (sets the unit of the "
                             "baseline and of every translation)")
    parser.add_argument("--out", required=True, type=Path, metavar="CALIB.yaml",
                        help="output OpenCV FileStorage YAML file")
    parser.add_argument("--ros-out", type=Path, metavar="DIR",
                        help="also write ROS camera_info files DIR/left.yaml, DIR/right.yaml")
    parser.add_argument("--min-pairs", type=int, default=5,
                        help="fewest usable pairs to calibrate from (default 5)")
    parser.add_argument("--alpha", type=float, default=0.0,
                        help="rectification scaling: 0 keeps only valid pixels (default), "
                             "1 keeps all source pixels")
    parser.add_argument("--fix-k3", action="store_true",
                        help="hold the sixth-order radial distortion term at 0 (lenses "
                             "of mild distortion; the term few views determine least)")
    parser.add_argument("--subpix-window", type=int, default=None, metavar="PX",
                        help="half window of the sub-pixel corner refinement (default: "
                             "adapted to the board's size in each image)")


def _natural_key(path: str):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path)]


def _expand(pattern: str, side: str) -> list[str]:
    paths = sorted(glob.glob(str(Path(pattern).expanduser()), recursive=True),
                   key=_natural_key)
    paths = [p for p in paths if Path(p).is_file()]
    if not paths:
        raise FileNotFoundError(f"no {side} images match {pattern!r}")
    return paths


def _check_arguments(args) -> None:
    """The globs and outputs, before any image is read or anything written."""
    if len(args.globs) != 2:
        raise CLIError(f"expected LEFT_GLOB RIGHT_GLOB, got {len(args.globs)} arguments; "
                       f"quote the patterns so the shell does not expand them: "
                       f"'left/*.jpg' 'right/*.jpg'")
    if args.out.suffix.lower() not in (".yaml", ".yml"):
        raise CLIError(f"--out {args.out}: the calibration is written as YAML; name it "
                       f"*.yaml or *.yml")
    if args.ros_out is not None and args.ros_out.exists() and not args.ros_out.is_dir():
        raise CLIError(f"--ros-out {args.ros_out} is a file; it names the folder for "
                       "left.yaml and right.yaml")


def run(args) -> int:
    from jaxfuse import Status
    from jaxfuse.stereo import (RAY_SIGMA_WARNING, Chessboard, calibrate_stereo,
                                describe_ray_sigma, detect_chessboard_pairs,
                                reject_unpaired_views, save_ros_camera_info,
                                save_stereo_calibration)

    _check_arguments(args)
    board = Chessboard.parse(args.board, square=args.square)
    lefts, rights = _expand(args.globs[0], "left"), _expand(args.globs[1], "right")
    if len(lefts) != len(rights):
        raise CLIError(f"{len(lefts)} left images but {len(rights)} right images: each "
                       f"left image needs its right partner (pairs are matched in sorted "
                       f"order)")
    print(f"finding {board.cols}x{board.rows} chessboards in {len(lefts)} image pairs ...",
          file=sys.stderr)
    detections = reject_unpaired_views(
        detect_chessboard_pairs(lefts, rights, board, subpix_window=args.subpix_window),
        board, k3=args.fix_k3)
    width = max(len(d.left) for d in detections)
    for d in detections:
        print(f"{d.left:<{width}}  {d.right:<{width}}  "
              + ("ok" if d.ok else f"rejected: {d.reason}"))
    used = [d for d in detections if d.ok]
    print(f"{len(used)} of {len(detections)} pairs usable")
    calib = calibrate_stereo(detections, board, min_pairs=args.min_pairs, alpha=args.alpha,
                             fix_k3=args.fix_k3)
    view_rms = calib.view_rms.max(axis=1)  # each pair's worse camera
    worst = int(view_rms.argmax())
    print(f"RMS reprojection error: left {calib.rms_left:.3f} px, right "
          f"{calib.rms_right:.3f} px, stereo {calib.rms_stereo:.3f} px "
          f"(worst pair {used[worst].left}: {view_rms[worst]:.3f} px)")
    for i in calib.outlier_views():
        print(f"warning: pair {used[i].left} fits {view_rms[i]:.2f} px, "
              f"{view_rms[i] / np.median(view_rms):.1f}x the median pair: its board may have "
              f"moved between the two exposures or been misdetected; check it or leave it out",
              file=sys.stderr)
    print(f"baseline {calib.baseline:.4f} m ({calib.baseline / board.square:.3f} squares), "
          f"rectified focal {calib.focal:.1f} px")
    print(f"rectified views determined to {calib.ray_sigma[0]:.2f} px (left), "
          f"{calib.ray_sigma[1]:.2f} px (right): the largest 1-sigma error of a pixel's ray "
          f"(status {Status.name(calib.status)})")
    for side, sigma, at in calib.undetermined_cameras():
        print(f"warning: the {side} camera's rectified view is "
              f"{describe_ray_sigma(sigma, at)}, not within "
              f"{RAY_SIGMA_WARNING:g} px: add views with the board there"
              + ("" if args.fix_k3 else ", or --fix-k3 for a lens of mild distortion"),
              file=sys.stderr)
    save_stereo_calibration(args.out, calib)
    print(f"wrote {args.out}")
    if args.ros_out is not None:
        left_path, right_path = args.ros_out / "left.yaml", args.ros_out / "right.yaml"
        save_ros_camera_info(calib, left_path, right_path)
        print(f"wrote {left_path} and {right_path}")
    return 0

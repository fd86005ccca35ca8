"""``jaxfuse correct --stereo-calib``: one unrectified pair from a user's own rig.

The pair is rectified with the saved chessboard calibration, SGBM depth is computed
in the rectified left camera, and the planar scan (a text or ``.npz`` file of
angles and ranges) is mapped into that camera with ``--lidar-to-camera``, which
maps the scanner's frame into the *raw* left camera.
"""

from __future__ import annotations

import sys

import numpy as np

from . import CLIError, check_outputs_apart
from ._sequence import check_one_file_run

_REQUIRED = ("left", "right", "scan", "lidar_to_camera")


def _check_not_swapped(args, depth, swapped_depth) -> None:
    """A :class:`CLIError` when the pair gives few pixels a depth and the pair swapped
    gives many: SGBM finds almost no match with the cameras exchanged (on KITTI 000000 66 %
    of the pixels as recorded, 9 % swapped; on the simulated rig 89 and 11 %)."""
    given = float(np.isfinite(depth).mean())
    if given >= 0.25:
        return
    other = float(np.isfinite(swapped_depth()).mean())
    if other > max(2 * given, 0.3):
        raise CLIError(f"--left {args.left} and --right {args.right} look swapped: "
                       f"{given:.0%} of the pixels get a stereo depth as given, {other:.0%} "
                       "with the two exchanged; swap them")


def run_correct_pair(args) -> int:
    import jax

    from .. import geometry, io, planar, stereo
    from .._atomic import write_npz

    missing = [f"--{name.replace('_', '-')}" for name in _REQUIRED if getattr(args, name) is None]
    if missing:
        raise CLIError(f"--stereo-calib needs {', '.join(missing)} as well")
    if args.root is not None:
        raise CLIError("give either a KITTI ROOT or --stereo-calib with --left/--right, not both")
    if args.out.suffix.lower() != ".npz":
        raise CLIError(f"--out must end in .npz for one pair, got {args.out}")
    check_outputs_apart({"--out": args.out}, [args.stereo_calib, args.left, args.right,
                                              args.scan, args.lidar_to_camera])
    check_one_file_run(args)
    calib = stereo.load_stereo_calibration(args.stereo_calib)
    undetermined = calib.undetermined_cameras()
    if undetermined:  # the worse camera
        side, sigma, at = max(undetermined, key=lambda cam: np.nan_to_num(cam[1], nan=np.inf))
        print(f"warning: {args.stereo_calib}: the {side} rectified view is "
              f"{stereo.describe_ray_sigma(sigma, at)}; depth there may be wrong",
              file=sys.stderr)
    left, right = io.read_image(args.left), io.read_image(args.right)
    if left.shape[:2][::-1] != tuple(calib.image_size):
        raise CLIError(f"{args.left}: image is {left.shape[1]}x{left.shape[0]}, the calibration "
                       f"is for {calib.image_size[0]}x{calib.image_size[1]}")
    params = stereo.SGBMParams(num_disparities=args.num_disparities)
    depth, _ = stereo.rectified_depth(left, right, calib, params=params)
    _check_not_swapped(args, depth, lambda: stereo.rectified_depth(right, left, calib,
                                                                   params=params)[0])
    angles, ranges = io.read_planar_scan(args.scan)
    T_rect_lidar = calib.T_rect_left @ io.read_transform_yaml(args.lidar_to_camera)

    camera = calib.rectified_camera()
    points, valid = planar.scan_from_polar(angles, ranges)
    points_cam = geometry.transform_points(np.asarray(T_rect_lidar, np.float32), points)
    model = planar.error_model(args.model)
    res = jax.jit(lambda d, s, v: planar.correct_depth(d, camera, s, v, method=args.method,
                                                       model=model, max_depth=args.max_depth))(
        depth, points_cam, valid)
    coeffs, far = np.asarray(res.model.coeffs, dtype=np.float64), float(res.model.far_depth)
    print(f"{int(valid.sum())} scan points, {planar.describe(res, max_depth=args.max_depth)}",
          file=sys.stderr)
    write_npz(args.out, compress=args.compress, frames=np.array([0]), depth_stereo=depth[None],
              depth=np.asarray(res.depth, dtype=np.float32)[None], coeffs=coeffs[None],
              far_depth=np.array([far]),
              status=np.array([int(res.model.status)]),
              beyond_range=np.array([int(res.beyond_range)]), method=np.array(args.method))
    print(f"wrote {args.out}", file=sys.stderr)
    uncorrected = planar.describe_uncorrected(res.model.status)
    if uncorrected:
        print(uncorrected, file=sys.stderr)
    return 0

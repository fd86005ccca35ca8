"""``jaxfuse colorize SOURCE --out CLOUD.ply|.pcd [--overlay OVERLAY.png]``: colour a scan
(a folder ``--out`` for every frame of a KITTI folder or drive)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from . import CLIError, check_outputs_apart
from ._sequence import add_sequence_arguments, check_one_file_run


def add_arguments(parser) -> None:
    parser.add_argument("source", type=Path,
                        help="a KITTI object-layout folder (velodyne/, image_2/, calib/), "
                             "odometry sequence (calib.txt in place of calib/) or tracking "
                             "folder (image_02/SEQ/, frames SEQ_FRAME such as 0003_000010), "
                             "a KITTI raw drive (image_02/data/, velodyne_points/data/) or "
                             "an OpenCalib sample folder (.pcd, image, two JSON files)")
    parser.add_argument("--frame", default=None,
                        help="KITTI frame id (default: the folder's first complete frame)")
    parser.add_argument("--out", type=Path, required=True,
                        help="coloured cloud: .ply (binary, RGB) or .pcd (x y z and PCL's "
                             "packed rgb), with the scan's intensity where it has one; a "
                             "folder (no suffix) for every frame of a KITTI folder or "
                             "drive, FRAME.ply each")
    parser.add_argument("--overlay", type=Path, default=None,
                        help="PNG of the coloured points on the image, coloured by depth")
    parser.add_argument("--factor", type=int, default=1,
                        help="upsample the scan x K on its range image first (default 1: no)")
    parser.add_argument("--method", choices=("robust", "paper"), default="robust",
                        help="robust (default): edge-aware upsampling, occlusion-tested "
                             "bilinear colours; paper: the published bilinear upsampling "
                             "and nearest-pixel colours without an occlusion test")
    parser.add_argument("--max-std", type=float, default=None,
                        help="upsampling filter threshold in metres (see jaxfuse upsample)")
    parser.add_argument("--cols", type=int, default=2048, help="range-image columns")
    parser.add_argument("--radius", type=int, default=1,
                        help="z-buffer neighbourhood in pixels (default 1: 3x3)")
    add_sequence_arguments(parser, formats=("ply", "pcd"), devices=False)  # --resume, ...


def _is_sequence(args) -> bool:
    """A folder ``--out`` (no suffix, or an existing folder): every frame of the source;
    ``--frame`` and ``--overlay`` are for one frame."""
    if args.out.suffix and not args.out.is_dir():
        return False
    for flag in ("frame", "overlay"):
        if getattr(args, flag) is not None:
            raise CLIError(f"--{flag} is for one frame; give --out a .ply or .pcd file, or "
                           f"leave --{flag} out to colour every frame into {args.out}/")
    return True


def _check_options(args, *, sequence: bool) -> None:
    """The outputs' formats and the numeric options, before anything is read."""
    if args.out.suffix.lower() not in (".ply", ".pcd") and not sequence:
        raise CLIError(f"--out must end in .ply or .pcd, got {args.out.name!r}")
    if not sequence:
        check_one_file_run(args)
    if args.overlay is not None and args.overlay.suffix.lower() != ".png":
        raise CLIError(f"--overlay must end in .png, got {args.overlay.name!r}")
    if args.factor < 1 or args.radius < 0 or args.cols < 8:
        raise CLIError("--factor must be >= 1, --radius >= 0 and --cols >= 8")
    if args.max_std is not None and not args.max_std >= 0:
        raise CLIError(f"--max-std must be >= 0 metres, got {args.max_std}")


def run(args) -> int:
    import jax

    from jaxfuse._atomic import write_png
    from jaxfuse._checks import far_returns
    from jaxfuse.colorize import colorize, render_overlay
    from jaxfuse.geometry import PinholeCamera
    from jaxfuse.io import lidar_camera_layout, load_lidar_camera, open_kitti

    from ._colorize_sequence import checked_view, rgb_bytes

    sequence = _is_sequence(args)
    _check_options(args, sequence=sequence)
    if sequence:
        from ._colorize_sequence import run_colorize_sequence

        return run_colorize_sequence(args)
    check_outputs_apart({"--out": args.out, "--overlay": args.overlay}, [args.source])
    frame_id = args.frame
    if lidar_camera_layout(args.source) != "opencalib" and frame_id is None:
        ids = open_kitti(args.source).frame_ids
        if not ids:
            raise CLIError(f"{args.source}: no frame has both a velodyne/ scan and an image_2/ "
                           "image (and a calib/ file where the folder has calib/)")
        frame_id = ids[0]
    frame = load_lidar_camera(args.source, frame_id=frame_id)
    points, ring, dist, T = frame.points, frame.ring, frame.dist, frame.T_cam_lidar
    image, gap = checked_view(frame, str(args.source))
    if gap is not None:
        print(f"jaxfuse colorize: warning: {frame.source}: the sweep's start and end differ "
              f"in range by {gap:.0f} cm at its seam: the lidar moved during the sweep, and "
              "points not deskewed take colours from where the camera saw something else; "
              "deskew the scan (jaxfuse.io.deskew)", file=sys.stderr)
    h, w = image.shape[:2]
    camera = PinholeCamera.from_matrix(frame.K, width=w, height=h)
    intensity = frame.intensity
    if args.factor > 1:  # (densifying leaves out returns beyond MAX_RANGE too)
        points, valid, intensity = _densified(args, points, ring, intensity)
    else:
        valid = ~far_returns(points, str(args.source))
    colors = jax.jit(lambda p, m: colorize(p, image, T, camera, method=args.method, dist=dist,
                                           valid=m, radius=args.radius))(points, valid)
    mask = np.asarray(colors.mask)
    if not mask.any():
        raise CLIError(f"{args.source}: none of the {int(valid.sum())} points is seen by the "
                       "camera (in front of it, inside the image, not hidden); check the "
                       "scan and the extrinsic")
    pts = points[mask]
    rgb = rgb_bytes(np.asarray(colors.rgb)[mask])
    _write_cloud(args.out, pts, rgb, None if intensity is None else intensity[mask])
    if args.overlay is not None:
        write_png(args.overlay, render_overlay(image, colors.uv, colors.depth, mask))
    print(f"{frame.source}: coloured {len(pts)} of {int(valid.sum())} points -> {args.out}"
          + (f", overlay {args.overlay}" if args.overlay else ""))
    return 0


def _densified(args, points, ring, intensity):
    """The scan upsampled x ``args.factor``: every pixel's point, the mask of those that
    hold one, and their intensity (None without one)."""
    from ._upsample_sequence import densify_scan

    _, (out, mask, _, *dense) = densify_scan(
        points, ring, intensity, cols=args.cols, factor=args.factor, max_std=args.max_std,
        method=args.method, source=str(args.source))
    return out, mask, dense[0] if dense else None


def _write_cloud(path, points, rgb, intensity) -> None:
    """``.ply`` or ``.pcd`` by the suffix: x y z, the colour and, if given, the intensity."""
    from jaxfuse.io import write_pcd, write_ply

    intensity = None if intensity is None else np.asarray(intensity, np.float32)
    if path.suffix.lower() == ".ply":
        write_ply(path, points, rgb, intensity=intensity)
        return
    fields = {} if intensity is None else {"intensity": intensity}
    write_pcd(path, points, fields=fields, colors=rgb)

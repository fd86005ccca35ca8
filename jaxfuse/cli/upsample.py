"""``jaxfuse upsample INPUT --factor K --out OUT.npz|.pcd|.bin``: densify a lidar scan
(a folder ``--out`` for a sequence: KITTI folder or drive, ROS bag, packet capture)."""

from __future__ import annotations

from pathlib import Path

from . import CLIError, check_outputs_apart
from ._sequence import add_compress_argument, add_sequence_arguments, check_one_file_run

_SUFFIXES = (".npz", ".pcd", ".bin")


def add_arguments(parser) -> None:
    parser.add_argument("input", type=Path,
                        help="KITTI velodyne .bin (rings from scan order), a nuScenes "
                             ".pcd.bin, a .pcd (laser ids from its 'ring' or 'channel' "
                             "field, else its elevations or KITTI's scan order), or a .pcap "
                             "of one frame (Velodyne, or Ouster with its metadata JSON); or "
                             "a KITTI object folder (velodyne/ alone will do) / folder of "
                             ".bin or .pcd scans / raw drive / nuScenes LIDAR_TOP folder / "
                             "ROS bag / .pcap for every scan in it")
    parser.add_argument("--factor", type=int, required=True,
                        help="new rows per ring gap: (rings - 1) * K + 1 rows out")
    parser.add_argument("--out", type=Path, required=True,
                        help="OUT.npz (points (M, 3) float32, interpolated (M,) bool, ring "
                             "(M,) uint16: the row, and intensity (M,) float32 where the "
                             "scan has one), OUT.pcd (x y z + those fields) or OUT.bin "
                             "(KITTI velodyne: x y z intensity); with a folder input, a "
                             "folder of FRAME.npz (or FRAME.pcd / FRAME.bin with --format)")
    add_compress_argument(parser)
    parser.add_argument("--method", choices=("robust", "paper"), default="robust",
                        help="robust (default): planar-exact, edge-aware; paper: the "
                             "published bilinear + std filter")
    parser.add_argument("--max-std", type=float, default=None,
                        help="filter threshold in metres (paper default: no filter; "
                             "robust default: 1)")
    parser.add_argument("--cols", type=int, default=2048,
                        help="range-image columns (azimuth bins over 360 degrees)")
    parser.add_argument("--metadata", type=Path, default=None, metavar="JSON",
                        help="Ouster .pcap input: the sensor's metadata JSON (default: "
                             "SCAN.json beside SCAN.pcap)")
    add_sequence_arguments(parser, bags="scan", formats=("npz", "pcd", "bin"))  # --resume, ...


def run(args) -> int:
    if args.factor < 1:
        raise CLIError(f"--factor must be >= 1, got {args.factor}")
    if args.cols < 8:
        raise CLIError(f"--cols must be >= 8, got {args.cols}")
    if args.max_std is not None and not args.max_std >= 0:
        raise CLIError(f"--max-std must be >= 0 metres, got {args.max_std}")
    from jaxfuse import io

    one_frame_capture = io.is_capture(args.input) and args.out.suffix.lower() in _SUFFIXES
    if io.is_sequence(args.input) and not one_frame_capture:  # one .npz per frame
        from ._upsample_sequence import run_upsample_sequence
        return run_upsample_sequence(args)
    from jaxfuse.batch import output_format

    from ._upsample_sequence import check_intensity, densify_scan, finish_frame

    out_suffix = args.out.suffix.lower()
    if out_suffix not in _SUFFIXES:
        raise CLIError(f"--out must end in .npz, .pcd or .bin, got {args.out.name!r}")
    output = output_format(out_suffix[1:], compress=args.compress)
    check_one_file_run(args)
    check_outputs_apart({"--out": args.out}, [args.input, args.metadata])
    points, ring, intensity = io.read_scan(args.input, metadata=args.metadata,
                                           return_intensity=True)
    check_intensity(output, intensity, str(args.input))
    rows, result = densify_scan(points, ring, intensity, cols=args.cols, factor=args.factor,
                                max_std=args.max_std, method=args.method,
                                source=str(args.input))
    stored = finish_frame(result, cols=args.cols)
    output.write(args.out, stored)
    pts, interpolated = stored["points"], stored["interpolated"]
    print(f"{args.input.name}: {len(points)} points, {rows} rings -> {len(pts)} points "
          f"({int(interpolated.sum())} interpolated, x{args.factor}, {args.method}) "
          f"-> {args.out}")
    return 0

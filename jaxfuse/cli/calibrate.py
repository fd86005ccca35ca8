"""``jaxfuse calibrate``: refine a lidar -> camera extrinsic from recorded frames.

    jaxfuse calibrate KITTI_ROOT --frame 0 [--frame 1 ...] --out OUT.txt
    jaxfuse calibrate KITTI_RAW_DRIVE --frame 0 [--frame 50 ...] --out calib_velo_to_cam.txt
    jaxfuse calibrate OPENCALIB_DIR --out OUT.json

Exit status: 0 with OUT written, a result the verdict trusts; 3 when the verdict does
not trust it (one line names the failed checks; OUT is written only with
``--write-untrusted``); 2 for bad input.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from .._options import CALIB_OBJECTIVES
from . import CLIError, check_outputs_apart


def add_arguments(parser) -> None:
    parser.add_argument("root", type=Path,
                        help="KITTI object-layout folder (calib/, velodyne/, image_2/, "
                             "optional image_3/), odometry sequence (calib.txt in place of "
                             "calib/) or tracking folder (frames SEQ_FRAME), KITTI raw drive "
                             "(*_sync: image_02/data/, velodyne_points/data/, optional "
                             "image_03/data/; calibration "
                             "files beside it or in its date folder) or an OpenCalib folder "
                             "(.pcd, image, *-intrinsic.json, *-extrinsic.json)")
    parser.add_argument("--frame", action="append", default=[], metavar="[DIR:]ID",
                        help="KITTI frame id (repeat for several frames, refined as one "
                             "extrinsic; DIR:ID takes the frame from another KITTI folder "
                             "or drive of the same rig; KITTI only)")
    parser.add_argument("--out", type=Path, required=True,
                        help="KITTI: calib .txt identical to the first frame's except "
                             "Tr_velo_to_cam; raw drive: calib_velo_to_cam.txt identical to "
                             "the drive's except R and T; OpenCalib: extrinsic .json")
    parser.add_argument("--objective", choices=CALIB_OBJECTIVES, default="auto",
                        help="auto (default): stereo+edges when a frame has image_3 (frames "
                             "without add their edges), "
                             "else edges; mi = mutual information of reflectance and grey")
    parser.add_argument("--rotation-only", action="store_true",
                        help="keep the starting translation and refine the rotation alone "
                             "(on single frames translation is weakly observed and can drift "
                             "further than it started; see the README)")
    parser.add_argument("--scan-elevation", type=float, default=None, metavar="DEG",
                        help="calibrate a planar (2D) lidar: use the KITTI ring nearest DEG "
                             "degrees as its scan, against the stereo depth (objective "
                             "stereo); axes one plane does not determine are held at the "
                             "start and reported")
    parser.add_argument("--prior", type=_prior, default=_DEFAULT, metavar="DEG,CM",
                        help="the drift you expect from the starting extrinsic (degrees, "
                             "centimetres): a larger change is not trusted (default 6,40: "
                             "the starts refinements are measured to recover from; 'none': "
                             "not checked)")
    parser.add_argument("--write-untrusted", action="store_true",
                        help="write OUT even when the verdict does not trust the result "
                             "(the exit status is still 3)")
    parser.add_argument("--spread", action="store_true",
                        help="also refine on the left, centre and right two-thirds of the "
                             "image, from the result, and print how far those land: the part "
                             "of the error the scene decides, which the Gauss-Newton sigmas "
                             "do not count (three more refinements)")


EXIT_UNTRUSTED = 3


_DEFAULT = object()  # --prior not given: calib.Checks() decides (a string would be parsed)


def _prior(text: str) -> tuple[float, float] | None:
    import argparse

    if text.strip().lower() == "none":
        return None
    try:
        deg, cm = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DEG,CM such as 2,10, got {text!r}") from None
    if not (np.isfinite(deg) and np.isfinite(cm) and deg >= 0 and cm >= 0 and deg + cm > 0):
        raise argparse.ArgumentTypeError(f"DEG and CM must be >= 0 and not both 0, got {text!r}")
    return deg, cm


def _frame_source(root: Path, text: str) -> tuple[Path, str]:
    """``(folder, id)`` of a ``--frame`` value: ``ID`` in ``root``, or ``DIR:ID``."""
    from jaxfuse.io import lidar_camera_layout

    folder, sep, fid = text.rpartition(":")
    folder = Path(folder) if sep else root
    try:
        layout = lidar_camera_layout(folder)
    except (OSError, ValueError) as err:
        raise CLIError(f"--frame {text}: {err}") from None
    if layout == "opencalib":
        raise CLIError(f"--frame {text}: {folder} is an OpenCalib folder, which holds one "
                       "frame; calibrate it without --frame")
    return folder, f"{int(fid):06d}" if fid.isdigit() else fid


def _kitti_frames(args):
    from jaxfuse import calib

    if not args.frame:
        raise CLIError("a KITTI folder needs at least one --frame ID")
    sources = [_frame_source(args.root, f) for f in args.frame]
    # auto, stereo+edges: each frame's right image where it has one (frames without add
    # their edges); stereo: every frame's; edges, mi: none
    stereo = {"auto": None, "stereo+edges": None, "edges": False, "mi": False}.get(
        args.objective, True)

    def loading(i, n):
        print(f"loading frame {args.frame[i]} ({i + 1}/{n})", file=sys.stderr)

    frames, camera, T0, first = calib.from_kitti_frames(
        sources, stereo=stereo, scan_elevation=args.scan_elevation, on_load=loading)
    return frames, camera, T0, (sources[0][0], first)


def _frames(args, layout: str):
    """``(frames, camera, T0, first)`` of a KITTI or OpenCalib folder; ``first`` is what
    :func:`_write` needs to write the result in the input's own format."""
    from jaxfuse import calib

    if layout in ("kitti", "kitti_raw"):
        return _kitti_frames(args)
    if args.frame:
        raise CLIError("--frame is for KITTI folders; an OpenCalib folder holds one frame")
    if args.scan_elevation is not None:
        raise CLIError("--scan-elevation calibrates a planar lidar against stereo depth: "
                       "it needs KITTI frames with a right image")
    if args.objective in ("stereo", "stereo+edges"):
        raise CLIError(f"objective {args.objective!r} needs a stereo pair; an OpenCalib "
                       "folder has one camera: use auto, edges or mi")
    cf, camera, T0, first = calib.from_opencalib(args.root)
    return [cf], camera, T0, first


def _print_result(fit, frames, T0) -> None:
    """The refinement's numbers on stdout: change, cost, sigmas, each check's verdict."""
    from jaxfuse import calib

    result, used = fit.result, fit.objective
    deg, cm = calib.pose_change(T0, fit.T_cam_lidar)
    std = np.asarray(result.stddev, np.float64)
    unit = "nats of -MI" if used == "mi" else "mean robust loss, px^2"
    print(f"objective {used}: {len(frames)} frame(s), {int(result.num_points)} points, "
          f"solver {calib.status_message(result.status)}")
    print(f"change: rotation {deg:.3f} deg, translation {cm:.2f} cm")
    print(f"cost: {float(result.cost_initial):.4f} -> {float(result.cost):.4f} ({unit})")
    how = "MI Hessian; inf: no maximum along that axis" if used == "mi" else "Gauss-Newton"
    print(f"uncertainty (1 sigma, {how}, lidar axes): translation "
          + " ".join(f"{a}={100 * s:.2f}" for a, s in zip("xyz", std[:3])) + " cm, rotation "
          + " ".join(f"{a}={np.degrees(s):.3f}" for a, s in zip(("rx", "ry", "rz"), std[3:]))
          + " deg")


def _print_spread(fit, frames, camera, stages) -> None:
    from jaxfuse import calib

    sp = calib.scene_spread(fit.T_cam_lidar, frames, camera, objective=fit.objective,
                            stages=stages)
    print(f"scene spread (refined again on each 2/3-wide window): rotation "
          f"{sp.rotation_deg:.3f} deg, translation {sp.translation_cm:.2f} cm ("
          + ", ".join(f"{k} {c:.2f}" for k, (_, c) in sp.windows.items()) + " cm): how "
          "far the answer moves when a third of the scene is left out; the sigmas above "
          "count noise only")


def run(args) -> int:
    from jaxfuse import calib, io

    start = time.perf_counter()
    layout = io.lidar_camera_layout(args.root)
    if args.scan_elevation is not None and args.objective in ("edges", "mi"):
        raise CLIError(f"--scan-elevation refines a planar lidar against the stereo depth; "
                       f"objective {args.objective} does not use it (give auto or stereo)")
    suffix = ".json" if layout == "opencalib" else ".txt"
    if args.out.suffix.lower() != suffix:
        raise CLIError(f"--out must end in {suffix}: the result is written as the input's own "
                       f"{'OpenCalib extrinsic JSON' if suffix == '.json' else 'KITTI calib text'}"
                       f", got {args.out.name!r}")
    frames, camera, T0, first = _frames(args, layout)
    folders = [_frame_source(args.root, text)[0] for text in args.frame]
    check_outputs_apart({"--out": args.out},  # before the solve, not after it
                        [_template(layout, first), args.root, *folders])

    def progress(i, r):
        print(f"stage {i + 1}: cost {float(r.cost):.4f}, {int(r.num_points)} points, "
              f"{int(r.num_steps)} steps", file=sys.stderr)

    stages = None
    objective = args.objective
    if args.scan_elevation is not None and objective == "auto":
        objective = "stereo"  # one ring: few edges, and no edges across rings
    if args.rotation_only:
        objective = calib.resolve_objective(objective, frames)
        stages = tuple(dataclasses.replace(st, free=calib.ROTATION_AXES)
                       for st in calib.default_stages(objective))
    fit = calib.calibrate(T0, frames, camera, objective=objective, stages=stages,
                          checks=calib.Checks() if args.prior is _DEFAULT
                          else calib.Checks(prior=args.prior),
                          hold_undetermined=args.scan_elevation is not None,
                          progress=progress)
    if int(fit.status) == calib.Status.TOO_FEW_POINTS:
        raise CLIError(f"too few lidar points project into the image "
                       f"({int(fit.result.num_points)}); check the starting extrinsic and "
                       "the frames")
    _print_result(fit, frames, T0)
    if args.spread:
        _print_spread(fit, frames, camera, stages)
    for check in fit.verdict.checks:
        print(f"check {check.name}: {'ok' if check.passed else 'FAILED'}: {check.message}")
    for line in fit.verdict.unmeasured:
        name, _, why = line.partition(": ")
        print(f"check {name}: not measured: {why}")
    if fit.verdict.held:
        print(f"held at the start (not refined): {'/'.join(fit.verdict.held)}")
    if fit.trusted or args.write_untrusted:
        _write(args, layout, first, fit.T_cam_lidar)
    if not fit.trusted:
        kept = f"wrote {args.out} anyway" if args.write_untrusted else f"{args.out} not written"
        print(f"jaxfuse calibrate: untrusted: {'; '.join(fit.reasons)} ({kept})",
              file=sys.stderr)
        return EXIT_UNTRUSTED
    print(f"trusted; wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


def _template(layout, first) -> Path:
    """The calibration file the result is written in the form of: a KITTI frame's
    calib/ID.txt (or an odometry sequence's calib.txt), a raw drive's
    calib_velo_to_cam.txt (beside its calib_cam_to_cam.txt), an OpenCalib extrinsic."""
    if layout == "kitti":
        return Path(first[1].calib.source)
    if layout == "kitti_raw":
        return Path(first[1].calib.source).parent / "calib_velo_to_cam.txt"
    return first.extrinsic_path


def _write(args, layout, first, T1) -> None:
    from jaxfuse.io import write_kitti_calib, write_kitti_raw_calib, write_opencalib_extrinsic

    template = _template(layout, first)
    if layout == "kitti":
        write_kitti_calib(args.out, T1, template, left=first[1].calib.left)
    elif layout == "kitti_raw":
        write_kitti_raw_calib(args.out, T1, Path(first[1].calib.source), template)
    else:
        write_opencalib_extrinsic(args.out, T1, template)

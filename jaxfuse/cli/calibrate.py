"""``jaxfuse calibrate``: refine a lidar -> camera extrinsic from recorded frames.

    jaxfuse calibrate KITTI_ROOT --frame 0 [--frame 1 ...] --out OUT.txt
    jaxfuse calibrate OPENCALIB_DIR --out OUT.json
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from . import CLIError

OBJECTIVES = ("auto", "stereo", "edges", "stereo+edges", "mi")


def add_arguments(parser) -> None:
    parser.add_argument("root", type=Path,
                        help="KITTI object-layout folder (calib/, velodyne/, image_2/, "
                             "optional image_3/) or an OpenCalib folder (.pcd, image, "
                             "*-intrinsic.json, *-extrinsic.json)")
    parser.add_argument("--frame", action="append", default=[], metavar="ID",
                        help="KITTI frame id (repeat for several frames; KITTI only)")
    parser.add_argument("--out", type=Path, required=True,
                        help="KITTI: calib .txt identical to the first frame's except "
                             "Tr_velo_to_cam; OpenCalib: extrinsic .json")
    parser.add_argument("--objective", choices=OBJECTIVES, default="auto",
                        help="auto (default): stereo+edges when image_3 has every frame, "
                             "else edges; mi = mutual information of reflectance and grey")
    parser.add_argument("--rotation-only", action="store_true",
                        help="keep the starting translation and refine the rotation alone "
                             "(on single frames translation is weakly observed and can drift "
                             "further than it started; see the README)")
    parser.add_argument("--spread", action="store_true",
                        help="also refine on the left, centre and right two-thirds of the "
                             "image, from the result, and print how far those land: the part "
                             "of the error the scene decides, which the Gauss-Newton sigmas "
                             "do not count (three more refinements)")


def _layout(root: Path) -> str:
    if not root.is_dir():
        raise FileNotFoundError(f"folder not found: {root}")
    if (root / "calib").is_dir() and (root / "velodyne").is_dir():
        return "kitti"
    if any(root.glob("*.pcd")):
        return "opencalib"
    raise CLIError(f"{root}: neither a KITTI folder (calib/ and velodyne/) nor an OpenCalib "
                   "folder (a .pcd with image and JSON calibration)")


def _kitti_frames(args):
    from jaxfuse import calib

    if not args.frame:
        raise CLIError("a KITTI folder needs at least one --frame ID")
    stereo = None if args.objective in ("auto", "edges", "mi") else True
    if args.objective == "auto":
        ids = [f"{int(f):06d}" if f.isdigit() else f for f in args.frame]
        stereo = all((args.root / "image_3" / f"{i}.png").is_file() for i in ids)
    if args.objective in ("edges", "mi"):
        stereo = False
    frames, camera, T0, first = [], None, None, None
    for n, fid in enumerate(args.frame, 1):
        print(f"loading frame {fid} ({n}/{len(args.frame)})", file=sys.stderr)
        cf, cam, T, raw = calib.from_kitti(args.root, fid, stereo=stereo)
        if camera is None:
            camera, T0, first = cam, T, raw
        elif (cam.width, cam.height) != (camera.width, camera.height):
            raise CLIError(f"frame {fid}: image size differs from frame {args.frame[0]}")
        elif not _same_calibration(cf, cam, T, frames[0], camera, T0):
            raise CLIError(f"frame {fid}: its calibration (P2, P3, R0_rect or Tr_velo_to_cam) "
                           f"differs from frame {args.frame[0]}'s; frames refined together "
                           "must share one (KITTI frames of one recording day): refine the "
                           "others in a separate call")
        frames.append(cf)
    return frames, camera, T0, first


def _same_calibration(frame, camera, T, frame0, camera0, T0) -> bool:
    """Whether two KITTI frames share intrinsics, extrinsic and stereo baseline."""
    def values(f, c):
        return np.array([c.fx, c.fy, c.cx, c.cy, f.focal_baseline or 0.0], np.float64)

    a, b = values(frame, camera), values(frame0, camera0)
    return (np.allclose(T, T0, rtol=0.0, atol=1e-9)
            and bool(np.all(np.abs(a - b) <= 1e-6 * np.maximum(1.0, np.abs(b)))))


def _write_kitti(args, first, T_new):
    c = first.calib
    offset = np.linalg.solve(c.P2[:, :3], c.P2[:, 3])
    T_cam2_cam0 = np.eye(4)
    T_cam2_cam0[:3, 3] = offset
    R0 = np.eye(4)
    R0[:3, :3] = c.R0_rect
    Tr = np.linalg.solve(T_cam2_cam0 @ R0, np.asarray(T_new, np.float64))[:3]
    src = args.root / "calib" / f"{first.frame_id}.txt"
    if args.out.resolve() == src.resolve():
        raise CLIError(f"--out {args.out} would overwrite the input calibration; choose "
                       "another path")
    lines = src.read_text().splitlines(keepends=True)
    value = " ".join(f"{v:.12e}" for v in Tr.ravel())
    out = [f"Tr_velo_to_cam: {value}\n" if ln.split(":", 1)[0].strip() == "Tr_velo_to_cam"
           else ln for ln in lines]
    from jaxfuse._atomic import write_text

    write_text(args.out, "".join(out))


def run(args) -> int:
    from jaxfuse import calib

    start = time.perf_counter()
    layout = _layout(args.root)
    if layout == "kitti":
        frames, camera, T0, first = _kitti_frames(args)
    else:
        if args.frame:
            raise CLIError("--frame is for KITTI folders; an OpenCalib folder holds one frame")
        if args.objective in ("stereo", "stereo+edges"):
            raise CLIError(f"objective {args.objective!r} needs a stereo pair; an OpenCalib "
                           "folder has one camera: use auto, edges or mi")
        cf, camera, T0, first = calib.from_opencalib(args.root)
        frames = [cf]
        if args.out.resolve() == first.extrinsic_path.resolve():
            raise CLIError(f"--out {args.out} would overwrite the input extrinsic; choose "
                           "another path")

    def progress(i, r):
        print(f"stage {i + 1}: cost {float(r.cost):.4f}, {int(r.num_points)} points, "
              f"{int(r.num_steps)} steps", file=sys.stderr)

    stages = None
    if args.rotation_only:
        objective = calib.resolve_objective(args.objective, frames)
        stages = tuple(dataclasses.replace(st, free=calib.ROTATION_AXES)
                       for st in calib.default_stages(objective))
    result, used = calib.calibrate(T0, frames, camera, objective=args.objective,
                                   stages=stages, progress=progress)
    if int(result.status) == 3:
        raise CLIError(f"too few lidar points project into the image ({int(result.num_points)}); "
                       "check the starting extrinsic and the frames")
    T1 = np.asarray(result.T_cam_lidar, np.float64)
    if layout == "kitti":
        _write_kitti(args, first, T1)
    else:
        from jaxfuse.io import write_opencalib_extrinsic

        write_opencalib_extrinsic(args.out, T1, first.extrinsic_path)
    deg, cm = calib.pose_change(T0, T1)
    std = np.asarray(result.stddev, np.float64)
    unit = "nats of -MI" if used == "mi" else "mean robust loss, px^2"
    print(f"objective {used}: {len(frames)} frame(s), {int(result.num_points)} points, "
          f"{calib.status_message(result.status)}")
    print(f"change: rotation {deg:.3f} deg, translation {cm:.2f} cm")
    print(f"cost: {float(result.cost_initial):.4f} -> {float(result.cost):.4f} ({unit})")
    how = "MI Hessian; inf: no maximum along that axis" if used == "mi" else "Gauss-Newton"
    print(f"uncertainty (1 sigma, {how}, lidar axes): translation "
          + " ".join(f"{a}={100 * s:.2f}" for a, s in zip("xyz", std[:3])) + " cm, rotation "
          + " ".join(f"{a}={np.degrees(s):.3f}" for a, s in zip(("rx", "ry", "rz"), std[3:]))
          + " deg")
    if args.spread:
        sp = calib.scene_spread(T1, frames, camera, objective=used, stages=stages)
        print(f"scene spread (refined again on each 2/3-wide window): rotation "
              f"{sp.rotation_deg:.3f} deg, translation {sp.translation_cm:.2f} cm ("
              + ", ".join(f"{k} {c:.2f}" for k, (_, c) in sp.windows.items()) + " cm): how "
              "far the answer moves when a third of the scene is left out; the sigmas above "
              "count noise only")
    else:
        print("  (noise only; a bias the scene causes can be larger: --spread measures it)")
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0

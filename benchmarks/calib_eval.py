"""Extrinsic refinement on real data: error after refining from random perturbations.

For each rig (KITTI stereo, KITTI left image only, OpenCalib), perturb the given
calibration by a random rotation of ``--deg`` degrees about a random axis and a
translation of ``--cm`` centimetres in a random direction, refine, and report the
rotation (deg) and translation (cm) error of the result against the given
calibration: median and worst over ``--seeds`` seeds. ``--basin`` also reports the
largest perturbation on a ladder still recovered in 9 of 10 seeds, within 0.6 deg and
6 cm, and within 0.6 deg alone (rotation only). Timing: the first refinement includes
compilation, the rest are warm.
``--ring-step K`` keeps every K-th laser ring (a sparser lidar on the same scene).
``--windows`` also refines on three sub-windows of each frame (two thirds of its width:
left, centre, right; the same sensors seeing less of the scene), a stand-in for frames
this repository does not have: the spread over windows shows how much a result depends
on the scene. ``--spread`` reports ``calib.scene_spread`` (the same idea, inside the
library: refine again on the windows, starting at the result) around seed 0's result of
each view, next to that seed's error, to check that the trust number tracks the error.

Frames: every frame of ``DATA/kitti/training`` (or ``--kitti DIR``, ``--frames ID ...``;
the stereo rig where the frame has a right image) and ``DATA/opencalib/auto_calib`` (or
``--opencalib DIR ...``). With several frames of a rig, each frame gets its row and
the rig a pooled row over all its frames' seeds: the same score on your own recordings.
Frames that share a given calibration (and, with ``--windows``, the windows of a frame)
also get an agreement line: the translation offset they all share against the spread
between them (:func:`agreement`). The score above cannot tell an error of the given
calibration from one of the refinement; frames that agree with each other far better
than with the given calibration point at the calibration.

    python benchmarks/calib_eval.py --data ../shared/data --seeds 10 [--basin] [--windows]
        [--spread] [--ring-step K]
    python benchmarks/calib_eval.py --kitti KITTI/training --frames 000000 000001 \
        --opencalib DIR1 DIR2 --seeds 10
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxfuse import calib  # noqa: E402

try:
    from . import calib_failures as failures  # noqa: E402
except ImportError:  # run as a script
    import calib_failures as failures  # noqa: E402

WINDOW_LABELS = tuple(f" {name} 2/3" for name in calib.WINDOWS)
RIGS = ("kitti_stereo", "kitti_left", "opencalib")
LADDER = [(1.0, 5.0), (2.0, 10.0), (3.0, 15.0), (4.0, 20.0), (5.0, 30.0)]


def perturb(T, rng, deg, cm):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    P = np.eye(4)
    P[:3, :3] = cv2_rodrigues(axis * np.deg2rad(deg))
    P[:3, 3] = direction * cm / 100.0
    return P @ T


def cv2_rodrigues(w):
    import cv2

    return cv2.Rodrigues(np.asarray(w, np.float64))[0]


def errors(T, T_ref):
    """Rotation error (deg), translation error (cm) and its ``(x, y, z)`` in the lidar
    frame (cm), of ``T`` against ``T_ref``."""
    D = np.linalg.solve(T_ref, np.asarray(T, np.float64))
    return (*calib.pose_change(T_ref, T), *(100 * D[:3, 3]).tolist())


def rotation_error(T, T_ref) -> np.ndarray:
    """``(3,)`` rotation vector (degrees) of ``T_ref^-1 T``."""
    import cv2

    D = np.linalg.solve(T_ref, np.asarray(T, np.float64))
    return np.degrees(cv2.Rodrigues(D[:3, :3])[0].ravel())


def stats(errs) -> dict:
    """Median and worst of the rotation (deg) and translation (cm) columns of ``errs``."""
    errs = np.asarray(errs)
    return {"rot_median_deg": float(np.median(errs[:, 0])),
            "rot_worst_deg": float(errs[:, 0].max()),
            "trans_median_cm": float(np.median(errs[:, 1])),
            "trans_worst_cm": float(errs[:, 1].max())}


def agreement(offsets, rotations=None) -> dict:
    """How well views sharing one given calibration (frames of a rig, or the windows of
    a frame) agree with each other, next to how far they all sit from that calibration.
    ``offsets`` ``(V, 3)``: each view's mean signed translation error over its seeds
    (lidar x/y/z, cm). ``common_cm``: the length of their mean, the offset every view
    shares (an error of the given calibration, or a bias of the objective that no scene
    changes); ``spread_cm``: the RMS distance of the views from that mean, the part the
    scene decides; ``max_pair_cm``: the largest distance between two views. A spread
    well below the common offset says the frames agree with each other better than
    with the given calibration. ``rotations`` ``(V, 3)``, if given: each view's mean
    rotation error vector (degrees), giving ``max_pair_deg`` likewise."""
    o = np.asarray(offsets, np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or len(o) < 2:
        raise ValueError(f"agreement needs (V >= 2, 3) offsets, got shape {o.shape}")
    common = o.mean(axis=0)
    spread = np.sqrt(np.mean(np.sum((o - common) ** 2, axis=1)))
    pair = np.linalg.norm(o[:, None] - o[None], axis=-1).max()
    out = {"views": len(o), "common_lidar_xyz_cm": common.round(2).tolist(),
           "common_cm": round(float(np.linalg.norm(common)), 2),
           "spread_cm": round(float(spread), 2), "max_pair_cm": round(float(pair), 2)}
    if rotations is not None:
        w = np.asarray(rotations, np.float64)
        out["max_pair_deg"] = round(float(np.linalg.norm(w[:, None] - w[None], axis=-1).max()), 3)
    return out


def same_calibration(refs) -> list[list[int]]:
    """Indices of ``refs`` (given ``(4, 4)`` calibrations) grouped where they are equal
    (to 1e-9): KITTI frames of one recording day share one, other days have their own."""
    groups: list[list[int]] = []
    for i, T in enumerate(refs):
        for g in groups:
            if np.allclose(refs[g[0]], T, rtol=0.0, atol=1e-9):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def print_agreement(name, a, frames=()):
    which = f" (frames {' '.join(frames)})" if frames else ""
    rot = f", {a['max_pair_deg']:.3f} deg" if "max_pair_deg" in a else ""
    print(f"{name:23s} agreement of {a['views']}: common offset lidar x/y/z "
          f"{'/'.join(f'{v:+.1f}' for v in a['common_lidar_xyz_cm'])} cm "
          f"({a['common_cm']:.2f} cm), spread {a['spread_cm']:.2f} cm, views at most "
          f"{a['max_pair_cm']:.2f} cm{rot} apart{which}", flush=True)


def kitti_ids(root: Path, ids) -> list[str]:
    """The frames of the KITTI object-layout folder ``root`` that have a scan, a calib file
    and a left image: all of them, or those of ``ids`` (in their order)."""
    found = sorted(p.stem for p in (root / "velodyne").glob("*.bin")
                   if (root / "calib" / f"{p.stem}.txt").is_file()
                   and (root / "image_2" / f"{p.stem}.png").is_file())
    return [i for i in ids if i in found] if ids else found


def kitti_folders(args) -> list[Path]:
    """``--kitti`` folders, or the shared ones: ``DATA/kitti/training`` and the
    FOV-cropped ``DATA/kitti/object_fov/testing`` (left image only) where present."""
    if args.kitti:
        return list(args.kitti)
    shared = [args.data / "kitti" / "training", args.data / "kitti" / "object_fov" / "testing"]
    return [shared[0]] + [d for d in shared[1:] if d.is_dir()]


def rigs(args):
    """``(rig, name, load)`` for each rig and frame asked for; ``load()`` gives
    ``(frame, camera, T_ref)``. Names carry the frame (KITTI id, OpenCalib folder name)
    only where a rig has more than one."""
    folders = args.opencalib or [args.data / "opencalib" / "auto_calib"]
    wants_kitti = bool({"kitti_stereo", "kitti_left"} & set(args.rigs))
    frames = []
    roots = kitti_folders(args) if wants_kitti else []
    for root in roots:
        ids = kitti_ids(root, args.frames) if root.is_dir() else []
        if not ids and not args.frames:
            raise SystemExit(f"no KITTI frames in {root} (velodyne/ID.bin with calib/ID.txt "
                             "and image_2/ID.png): pass --kitti DIR, or --rigs opencalib")
        frames += [(root, fid) for fid in ids]
    ids = [fid for _, fid in frames]
    missing = [fid for fid in (args.frames or []) if fid not in ids]
    if roots and missing:
        raise SystemExit(f"--frames {' '.join(missing)}: in none of "
                         f"{', '.join(str(r) for r in roots)} (velodyne/ID.bin with calib/ID.txt "
                         "and image_2/ID.png)")
    for rig, stereo in (("kitti_stereo", True), ("kitti_left", False)):
        if rig not in args.rigs:
            continue
        for root, fid in frames:
            if stereo and not (root / "image_3" / f"{fid}.png").is_file():
                print(f"{rig}: frame {fid} has no right image, skipped", flush=True)
                continue
            label = fid if ids.count(fid) == 1 else f"{root.parent.name}/{fid}"
            name = rig if len(frames) == 1 else f"{rig} {label}"
            yield rig, name, (lambda root=root, fid=fid, stereo=stereo:
                              calib.from_kitti(root, fid, stereo=stereo)[:3])
    if "opencalib" in args.rigs:
        for folder in folders:
            name = "opencalib" if len(folders) == 1 else f"opencalib {Path(folder).name}"
            yield "opencalib", name, lambda folder=folder: calib.from_opencalib(folder)[:3]


def thin_rings(frame, step: int):
    """``frame`` with every ``step``-th ring kept (renumbered 0, 1, ...): a sparser lidar
    seeing the same scene (``step`` 2 and 4 turn the 64-beam scans into 32 and 16 beams)."""
    if step == 1:
        return frame
    rings = np.asarray(frame.rings)
    keep = rings % step == 0
    return dataclasses.replace(frame.subset(keep), rings=rings[keep] // step)


def views(frame, camera, windows: bool):
    """``[(label, frame, camera)]``: the whole frame, then (``windows``) its left, centre
    and right two-thirds-wide windows."""
    out = [("", frame, camera)]
    if windows:
        for label, (x0, w) in zip(WINDOW_LABELS,
                                  calib.window_columns(camera.width, 2 / 3).values()):
            out.append((label, *calib.crop_columns(frame, camera, x0, w)))
    return out


SILENT = (0.6, 8.0)
"""A trusted result further than this (degrees, cm) from the reference is a silent failure."""


def run_seeds(frame, camera, T_ref, deg, cm, seeds, options):
    """Refine from ``seeds`` random perturbations of ``T_ref``: the errors ``(S, 5)``
    (see :func:`errors`), seconds per refinement, the refined poses, whether each was
    trusted, the reasons of those that were not, and every check's outcome per seed."""
    errs, times, poses, trusted, reasons, checks = [], [], [], [], [], []
    for seed in range(seeds):
        T0 = perturb(T_ref, np.random.default_rng(seed), deg, cm)
        start = time.perf_counter()
        fit = calib.calibrate(T0, frame if isinstance(frame, list) else [frame], camera,
                              **options)
        times.append(time.perf_counter() - start)
        errs.append(errors(fit.T_cam_lidar, T_ref))
        poses.append(fit.T_cam_lidar)
        trusted.append(fit.trusted)
        reasons.append(list(fit.reasons))
        checks.append({c.name: [bool(c.passed), round(float(c.value), 4), c.message]
                       for c in fit.verdict.checks})
    return np.array(errs), times, poses, np.array(trusted, bool), reasons, checks


def verdict_counts(errs, trusted) -> dict:
    """Trusted, refused and silent-failure counts of one view's seeds, and the accuracy
    of the trusted ones (``None`` when none is trusted)."""
    errs = np.asarray(errs)
    off = (errs[:, 0] > SILENT[0]) | (errs[:, 1] > SILENT[1])
    return {"trusted": int(trusted.sum()), "refused": int((~trusted).sum()),
            "silent_failures": int((trusted & off).sum()),
            "trusted_accuracy": stats(errs[trusted]) if trusted.any() else None}


def _verdict_text(row) -> str:
    v = row["verdict"]
    text = f"trusted {v['trusted']}/{v['trusted'] + v['refused']}, silent failures {v['silent_failures']}"
    if v["trusted_accuracy"]:
        a = v["trusted_accuracy"]
        text += (f" (trusted: rot {a['rot_median_deg']:.3f}/{a['rot_worst_deg']:.3f} deg, "
                 f"trans {a['trans_median_cm']:.2f}/{a['trans_worst_cm']:.2f} cm)")
    return text


def evaluate(name, frame, camera, T_ref, args, basin: bool):
    """The seeds' errors, verdicts and timings (and, with ``basin``, the ladder) of one
    view."""
    options = {"objective": args.objective, "edge_angle_deg": args.edge_angle,
               "stereo_points": args.stereo_points,
               "checks": calib.Checks(restarts=args.restarts, windows=not args.no_windows_check)}
    errs, times, poses, trusted, reasons, checks = run_seeds(frame, camera, T_ref, args.deg,
                                                             args.cm, args.seeds, options)
    row = {**stats(errs), "seconds_first_incl_compile": round(times[0], 2),
           "seconds_warm_median": round(float(np.median(times[1:] or times)), 2),
           "trans_mean_lidar_xyz_cm": errs[:, 2:].mean(0).round(2).tolist(),
           "errors": errs[:, :2].round(3).tolist(), "trusted": trusted.tolist(),
           "reasons": reasons, "checks": checks, "verdict": verdict_counts(errs, trusted)}
    if trusted.any():
        row["trusted_mean_lidar_xyz_cm"] = errs[trusted, 2:].mean(0).round(2).tolist()
        rotation = [rotation_error(T, T_ref) for T, ok in zip(poses, trusted) if ok]
        row["trusted_mean_rotation_deg"] = np.mean(rotation, axis=0).round(4).tolist()
    print(f"{name:23s} from {args.deg:g} deg/{args.cm:g} cm over {args.seeds} seeds: "
          f"rot median {row['rot_median_deg']:.3f} worst {row['rot_worst_deg']:.3f} deg | "
          f"trans median {row['trans_median_cm']:.2f} worst {row['trans_worst_cm']:.2f} cm "
          f"(mean lidar x/y/z {'/'.join(f'{v:+.1f}' for v in row['trans_mean_lidar_xyz_cm'])}) | "
          f"{_verdict_text(row)} | first {row['seconds_first_incl_compile']:.1f} s, warm "
          f"{row['seconds_warm_median']:.2f} s", flush=True)
    if args.spread:
        # The trust number calibrate users get (scene_spread around their result), next
        # to the error it should warn of: seed 0's, against the given calibration.
        start = time.perf_counter()
        sp = calib.scene_spread(poses[0], [frame], camera,
                                **{k: v for k, v in options.items() if k != "checks"})
        row["spread"] = {"rotation_deg": sp.rotation_deg, "translation_cm": sp.translation_cm,
                         "seed0_error": errs[0, :2].round(3).tolist(),
                         "seconds": round(time.perf_counter() - start, 2)}
        print(f"{name:23s}   scene spread {sp.rotation_deg:.3f} deg, {sp.translation_cm:.2f} cm "
              f"(" + ", ".join(f"{k} {c:.1f}" for k, (_, c) in sp.windows.items())
              + f" cm) | seed 0 error {errs[0, 0]:.3f} deg, {errs[0, 1]:.2f} cm | "
              f"{row['spread']['seconds']:.1f} s", flush=True)
    if basin:
        # Two criteria: the full one (0.6 deg and 6 cm) and rotation only (0.6 deg).
        basin, basin_rot, full_holds = None, None, True
        for deg, cm in LADDER:
            if (deg, cm) == (args.deg, args.cm) and args.seeds == 10:
                e = errs  # the same ten starts as the main run
            else:
                e = run_seeds(frame, camera, T_ref, deg, cm, 10, options)[0]
            ok = int(np.sum((e[:, 0] <= 0.6) & (e[:, 1] <= 6.0)))
            ok_rot = int(np.sum(e[:, 0] <= 0.6))
            print(f"{name:23s}   basin {deg:g} deg/{cm:g} cm: {ok}/10 within 0.6 deg and "
                  f"6 cm, {ok_rot}/10 within 0.6 deg", flush=True)
            full_holds = full_holds and ok >= 9
            if full_holds:
                basin = [deg, cm]
            if ok_rot < 9:
                break
            basin_rot = [deg, cm]
        row["basin"], row["basin_rotation_only"] = basin, basin_rot
    return row


def pool(rows) -> dict:
    """The seeds of several views pooled: accuracy over all, verdict counts, and the
    agreement of the views' trusted results (None below two views with one)."""
    e = np.concatenate([np.asarray(row["errors"]) for row in rows])
    trusted = np.concatenate([np.asarray(row["trusted"], bool) for row in rows])
    return {**stats(e), "refinements": len(e), "verdict": verdict_counts(e, trusted),
            "agreement": agreement_of(rows)}


def agreement_of(rows) -> dict | None:
    """:func:`agreement` of the views (rows of :func:`evaluate`) with a trusted result,
    on their trusted seeds' mean offsets; None when fewer than two views have one."""
    kept = [row for row in rows if "trusted_mean_lidar_xyz_cm" in row]
    if len(kept) < 2:
        return None
    return agreement([row["trusted_mean_lidar_xyz_cm"] for row in kept],
                     [row["trusted_mean_rotation_deg"] for row in kept])


def joint_views(loaded):
    """``(name, view names, frames, camera, T_ref)``: the KITTI frames of one given calibration refined
    together, as ``kitti joint`` (each frame's stereo view where it has one, its left
    image otherwise) and ``kitti_left joint`` (left images only). ``loaded``: view name
    -> ``(rig, frame, camera, T_ref)`` of every single-frame view evaluated."""
    left = {n.removeprefix("kitti_left").strip(): v for n, v in loaded.items()
            if v[0] == "kitti_left"}
    stereo = {n.removeprefix("kitti_stereo").strip(): v for n, v in loaded.items()
              if v[0] == "kitti_stereo"}
    ids = list(left)
    for group in same_calibration([left[i][3] for i in ids]):
        if len(group) < 2:
            continue
        members = [ids[i] for i in group]
        _, _, camera, T_ref = left[members[0]]
        if any((left[m][2].width, left[m][2].height) != (camera.width, camera.height)
               for m in members):
            print(f"joint: frames {' '.join(members)} differ in image size, skipped", flush=True)
            continue
        label = " + ".join(m or "frame" for m in members)
        if stereo:
            views = [f"kitti_stereo {m}".strip() if m in stereo else f"kitti_left {m}".strip()
                     for m in members]
            yield (f"kitti joint ({label})", views, [stereo[m][1] if m in stereo
                                                     else left[m][1] for m in members],
                   camera, T_ref)
        yield (f"kitti_left joint ({label})", [f"kitti_left {m}".strip() for m in members],
               [left[m][1] for m in members], camera, T_ref)


def against_frames(joint, singles) -> dict:
    """For each single-frame view: how far its trusted results' mean pose lies from the
    joint view's (cm, deg), or None where either has no trusted result."""
    out = {}
    for name, row in singles.items():
        if "trusted_mean_lidar_xyz_cm" not in row or "trusted_mean_lidar_xyz_cm" not in joint:
            out[name] = None
            continue
        cm = np.linalg.norm(np.subtract(row["trusted_mean_lidar_xyz_cm"],
                                        joint["trusted_mean_lidar_xyz_cm"]))
        deg = np.linalg.norm(np.subtract(row["trusted_mean_rotation_deg"],
                                         joint["trusted_mean_rotation_deg"]))
        out[name] = {"cm": round(float(cm), 2), "deg": round(float(deg), 3)}
    return out


def print_pooled(name, pooled):
    text = _verdict_text(pooled)
    print(f"{name:23s} all {pooled['refinements']} refinements: rot median "
          f"{pooled['rot_median_deg']:.3f} worst {pooled['rot_worst_deg']:.3f} deg | trans "
          f"median {pooled['trans_median_cm']:.2f} worst {pooled['trans_worst_cm']:.2f} cm | "
          f"{text}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path,
                    default=Path(os.environ.get("JAXFUSE_DATA", "../shared/data")),
                    help="shared data folder (default: $JAXFUSE_DATA or ../shared/data)")
    ap.add_argument("--kitti", type=Path, nargs="+", metavar="DIR",
                    help="KITTI object-layout folders (default: DATA/kitti/training and "
                         "DATA/kitti/object_fov/testing)")
    ap.add_argument("--frames", nargs="+", metavar="ID",
                    help="KITTI frame ids (default: every frame of each KITTI folder)")
    ap.add_argument("--opencalib", type=Path, nargs="+", metavar="DIR",
                    help="OpenCalib-style folders (default: DATA/opencalib/auto_calib)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--deg", type=float, default=2.0)
    ap.add_argument("--cm", type=float, default=10.0)
    ap.add_argument("--rigs", nargs="+", choices=RIGS, default=list(RIGS))
    ap.add_argument("--objective", default="auto", choices=calib.OBJECTIVES)
    ap.add_argument("--edge-angle", type=float, default=20.0,
                    help="calibrate's edge_angle_deg (0: any lidar edge matches any image edge)")
    ap.add_argument("--stereo-points", type=int, default=8192,
                    help="calibrate's stereo_points (the most stereo points fitted per frame)")
    ap.add_argument("--basin", action="store_true", help="also climb the perturbation ladder")
    ap.add_argument("--windows", action="store_true",
                    help="also refine on the left, centre and right 2/3 of each image")
    ap.add_argument("--spread", action="store_true",
                    help="also report calib.scene_spread around seed 0's result")
    ap.add_argument("--restarts", type=int, default=4,
                    help="the verdict's restarts (0: it skips its restart check)")
    ap.add_argument("--no-windows-check", action="store_true",
                    help="the verdict skips its windows check")
    ap.add_argument("--failures", action="store_true",
                    help="also refine the failure cases built from each frame "
                         "(calib_failures.py: tiled, mirrored, blurred or distorted image, another "
                         "scene's image, 8 rings, ground only, a 20 deg sector, the camera's "
                         "view only, a scan skewed by driving at 10 m/s (KITTI: its seam ahead or "
                         "behind); other intrinsics: focal length, principal point, a "
                         "resized image), which a trusted result must not come from")
    ap.add_argument("--cases", type=lambda text: text.split(","), metavar="NAME,...",
                    help="with --failures, only these cases (their names as printed, e.g. "
                         "'driving 10 m/s,8 rings')")
    ap.add_argument("--joint", action="store_true",
                    help="also refine the KITTI frames that share a calibration together "
                         "(one extrinsic from all of them: stereo where a frame has a right "
                         "image, its edges otherwise; and left images only), next to each "
                         "frame alone")
    ap.add_argument("--ring-step", type=int, default=1,
                    help="keep every K-th laser ring only (2, 4: the 64-beam scans as 32, 16 beams)")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    args = ap.parse_args(argv)
    if args.ring_step < 1:
        ap.error(f"--ring-step must be >= 1, got {args.ring_step}")
    report, by_rig, images, loaded = {}, {}, {}, {}
    for rig, frame_name, load in rigs(args):
        full, full_camera, T_ref = load()
        full = thin_rings(full, args.ring_step)
        loaded[frame_name] = (rig, full, full_camera, T_ref)
        if args.failures:
            images[frame_name] = full.image
        for label, frame, camera in views(full, full_camera, args.windows):
            name = frame_name + label
            report[name] = evaluate(name, frame, camera, T_ref, args,
                                    basin=args.basin and not label)
            if not label:
                by_rig.setdefault(rig, []).append((frame_name, report[name], T_ref))
        if args.windows:
            rows = [report[frame_name + label] for label in WINDOW_LABELS]
            report[frame_name + " windows"] = pooled = pool(rows)
            print_pooled(f"{frame_name} windows", pooled)
            if pooled.get("agreement"):
                print_agreement(f"{frame_name} windows", pooled["agreement"])
        if args.failures:
            other = next((img for img in images.values() if img.shape == full.image.shape
                          and not np.array_equal(img, full.image)), None)
            for case, frame in failures.cases(full, full_camera, T_ref, other,
                                               scan_order=rig != "opencalib").items():
                if args.cases and case not in args.cases:
                    continue
                name = f"{frame_name} [{case}]"
                report[name] = evaluate(name, frame, full_camera, T_ref, args, basin=False)
            for case, (frame, camera) in failures.camera_cases(full, full_camera).items():
                if args.cases and case not in args.cases:
                    continue
                name = f"{frame_name} [{case}]"
                report[name] = evaluate(name, frame, camera, T_ref, args, basin=False)
    if args.joint:
        for name, members, frames, camera, T_ref in joint_views(loaded):
            report[name] = row = evaluate(name, frames, camera, T_ref, args, basin=False)
            singles = {m: report[m] for m in members if m in report}
            row["vs_frames"] = against_frames(row, singles)
            for m, d in row["vs_frames"].items():
                print(f"{name:23s}   vs {m} alone: " + ("no trusted result to compare"
                      if d is None else f"{d['cm']:.2f} cm, {d['deg']:.3f} deg apart"),
                      flush=True)
    for rig, frames in by_rig.items():
        if len(frames) > 1:  # several frames of one rig: the whole frames' seeds pooled
            report[f"{rig} frames"] = pooled = {**pool([row for _, row, _ in frames]),
                                                "frames": len(frames)}
            print_pooled(f"{rig} {len(frames)} frames", pooled)
            groups = same_calibration([T for _, _, T in frames])
            pooled["agreement"] = []
            for g in (g for g in groups if len(g) > 1):  # frames sharing a calibration
                a = agreement_of([frames[i][1] for i in g])
                if a is None:
                    continue
                ids = ([frames[i][0].removeprefix(f"{rig} ") for i in g]
                       if len(groups) > 1 else [])
                pooled["agreement"].append({"frames": [frames[i][0] for i in g], **a})
                print_agreement(f"{rig} frames", a, ids)
    if args.json:
        from jaxfuse._atomic import write_json

        write_json(args.json, report)


if __name__ == "__main__":
    main()

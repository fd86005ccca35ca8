"""Calibrating a planar (2D) lidar against stereo depth, per axis (the first seed's rig).

One plane does not constrain every axis: a horizontal scan of upright surfaces fixes
the lateral and forward offsets and the yaw, but barely the height, pitch and roll.
``calibrate(..., objective="stereo", hold_undetermined=True)`` holds the axes its
restarts find undetermined at the start and refines the rest; this reports, over
random 2 deg / 10 cm perturbations of the reference, the error of each axis (lidar
frame: x forward, y left, z up; rotations about them), which axes were held and how
often the result was trusted.

Two rigs:

- ``kitti``: the shared stereo frame, the ring nearest ``--scan-elevation`` as the
  planar scan (as ``jaxfuse correct`` takes it); the reference is KITTI's
  ``Tr_velo_to_cam`` (itself a few cm off, see calib_eval.md).
- ``sim``: the simulated rig (``jaxfuse.sim``: a planar lidar and a stereo pair in the
  indoor scene), ``--frames`` frames along its trajectory, the reported extrinsic
  perturbed by the seed's offset; the truth is exact.

    python benchmarks/planar_calib_eval.py [--rigs kitti sim] [--seeds 10]
        [--scan-elevation 0] [--frames 3] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from jaxfuse import calib, sim  # noqa: E402
from jaxfuse.calib import AXES  # noqa: E402
from jaxfuse.stereo import compute_disparity  # noqa: E402

try:
    from .calib_eval import perturb, rotation_error  # noqa: E402
except ImportError:  # run as a script
    from calib_eval import perturb, rotation_error  # noqa: E402


def axis_errors(T, T_ref) -> np.ndarray:
    """``(6,)`` signed error per axis of ``T`` against ``T_ref``: ``T_ref^-1 T`` as lidar
    x/y/z (cm) and its rotation vector (degrees)."""
    D = np.linalg.solve(T_ref, np.asarray(T, np.float64))
    return np.r_[100 * D[:3, 3], rotation_error(T, T_ref)]


def kitti_frames(data: Path, elevation: float):
    frame, camera, T_ref, _ = calib.from_kitti(data / "kitti" / "training", "000000",
                                               stereo=True, scan_elevation=elevation)
    return [frame], camera, T_ref


def sim_frames(count: int, seed: int = 0):
    frames = sim.simulate(count, seed=seed, rig=sim.Rig(multibeam=None))
    out = []
    for f in frames:
        valid = np.asarray(f.planar.valid, bool)
        points = np.asarray(f.planar.points, np.float32)[valid]
        out.append(calib.CalibFrame(points=points, image=f.left,
                                    rings=np.zeros(len(points), np.int32),
                                    disparity=compute_disparity(f.left, f.right),
                                    focal_baseline=f.focal * f.baseline))
    return out, frames[0].camera, frames[0].truth.T_cam_planar


def evaluate(name, frames, camera, T_ref, seeds, deg, cm):
    rows = []
    for seed in range(seeds):
        T0 = perturb(T_ref, np.random.default_rng(seed), deg, cm)
        start = time.perf_counter()
        fit = calib.calibrate(T0, frames, camera, objective="stereo", hold_undetermined=True)
        seconds = time.perf_counter() - start
        rows.append({"errors": axis_errors(fit.T_cam_lidar, T_ref).round(3).tolist(),
                     "start_errors": axis_errors(T0, T_ref).round(3).tolist(),
                     "held": list(fit.verdict.held), "trusted": fit.trusted,
                     "reasons": list(fit.reasons), "seconds": round(seconds, 2)})
        print(f"{name} seed {seed}: held {'/'.join(fit.verdict.held) or 'none'}, "
              f"{'trusted' if fit.trusted else 'refused'}, errors "
              + " ".join(f"{a}={e:+.2f}" for a, e in zip(AXES, rows[-1]["errors"]))
              + f" (cm, deg) | {seconds:.1f} s", flush=True)
    return rows


def summary(name, rows) -> dict:
    """Per axis: how often refined (not held), and the median / worst absolute error of
    the refined ones (trusted results only); then, over every result, the median
    absolute error at the start and at the end, and the worst at the end."""
    trusted = [r for r in rows if r["trusted"]]
    out = {"trusted": len(trusted), "refused": len(rows) - len(trusted), "axes": {}}
    for i, a in enumerate(AXES):
        refined = [abs(r["errors"][i]) for r in trusted if a not in r["held"]]
        out["axes"][a] = {"refined": len(refined),
                          "median": float(np.median(refined)) if refined else None,
                          "worst": float(np.max(refined)) if refined else None}
    cells = []
    for a, v in out["axes"].items():
        unit = "cm" if a in ("x", "y", "z") else "deg"
        cells.append(f"{a}: held {len(trusted) - v['refined']}/{len(trusted)}" if not v["refined"]
                     else f"{a}: {v['median']:.2f}/{v['worst']:.2f} {unit} "
                          f"(refined {v['refined']}/{len(trusted)})")
    print(f"{name}: trusted {out['trusted']}/{len(rows)}; " + "; ".join(cells), flush=True)
    # every result, trusted or not: does the refinement improve on its start per axis?
    start = np.abs([r["start_errors"] for r in rows])
    end = np.abs([r["errors"] for r in rows])
    out["all"] = {a: {"start_median": float(np.median(start[:, i])),
                      "median": float(np.median(end[:, i])), "worst": float(end[:, i].max())}
                  for i, a in enumerate(AXES)}
    print(f"{name}: every result, |error| median start -> end (worst end): "
          + "; ".join(f"{a} {v['start_median']:.2f} -> {v['median']:.2f} ({v['worst']:.2f})"
                      for a, v in out["all"].items()) + " (cm, deg)", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path,
                    default=Path(os.environ.get("JAXFUSE_DATA", REPO.parent / "shared" / "data")))
    ap.add_argument("--rigs", nargs="+", choices=("kitti", "sim"), default=["kitti", "sim"])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--deg", type=float, default=2.0)
    ap.add_argument("--cm", type=float, default=10.0)
    ap.add_argument("--scan-elevation", type=float, default=0.0, metavar="DEG")
    ap.add_argument("--frames", type=int, default=3, help="simulated frames refined together")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    report = {}
    for rig in args.rigs:
        frames, camera, T_ref = (kitti_frames(args.data, args.scan_elevation) if rig == "kitti"
                                 else sim_frames(args.frames))
        rows = evaluate(rig, frames, camera, T_ref, args.seeds, args.deg, args.cm)
        report[rig] = {"seeds": rows, "summary": summary(rig, rows)}
    if args.json:
        from jaxfuse._atomic import write_json

        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())

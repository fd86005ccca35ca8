"""Real-data evaluation of the planar lidar + stereo correction (KITTI).

Scores the SGBM stereo depth and its corrections (``method="paper"`` and
``"robust"``) against the full 64-beam cloud projected into the left image
(0-60 m, nearest pixel): median and mean absolute depth error over the lidar points
that land on a valid stereo pixel. Cases: clean stereo, the right image shifted by
±1 px (a disparity offset), the calibrated baseline scaled by 0.95 and 1.05.

    python benchmarks/planar_eval.py [--root ../shared/data/kitti/training]
        [--frame 000000] [--scan-elevation 0 [DEG ...] | --all-rings] [--model offset]
        [--json OUT.json]

Several ``--scan-elevation`` values evaluate other rings as the planar scan, one table
each (a check of generality on the one shared frame); ``--all-rings`` runs both
methods with every ring from +2° to -7.8° as the scan, one line per ring, and counts the
rings where all targets are met (see :func:`meets_targets` and :func:`meets_range_targets`).
``--model`` swaps the robust method's error model (``affine-inverse-column`` default,
``affine-inverse``, ``offset``, ``quadratic``); ``--max-depth`` is the corrections'
(pixels put beyond it come back NaN: counted as lost, with the smallest stereo depth
among them).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from jaxfuse import PinholeCamera  # noqa: E402
from jaxfuse import planar  # noqa: E402
from jaxfuse.io import kitti_planar_inputs, load_kitti_frame, ring_elevations  # noqa: E402
from jaxfuse.planar import correct_depth  # noqa: E402

ALL_RINGS = (-7.8, 2.2)  # --all-rings elevation window (deg): rings 3-31 on frame 000000
CASES = [("clean", 0.0, 1.0), ("right +1 px", 1.0, 1.0), ("right -1 px", -1.0, 1.0),
         ("baseline x0.95", 0.0, 0.95), ("baseline x1.05", 0.0, 1.05)]


def lidar_truth(cloud_cam, K, shape, *, max_depth=60.0):
    """Pixel rows/cols and depths of the cloud points in the image, 0 < z <= max_depth."""
    z = cloud_cam[:, 2]
    front = (z > 0.1) & (z <= max_depth)
    uv = cloud_cam[front] @ K.T
    u = np.rint(uv[:, 0] / uv[:, 2]).astype(int)
    v = np.rint(uv[:, 1] / uv[:, 2]).astype(int)
    inside = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    return v[inside], u[inside], z[front][inside]


def score(depth, truth):
    v, u, z = truth
    d = depth[v, u]
    ok = np.isfinite(d)
    err = np.abs(d[ok] - z[ok])
    return {"median": float(np.median(err)), "mean": float(np.mean(err)), "n": int(ok.sum())}


def case_inputs(root, frame, *, scan_elevation=0.0):
    """``[(case name, KittiPlanarInputs)]``, one SGBM run per case."""
    return [(name, kitti_planar_inputs(root, frame, scan_elevation=scan_elevation,
                                       right_shift_px=shift, baseline_scale=scale))
            for name, shift, scale in CASES]


def correctors(model=None, methods=("paper", "robust"), max_depth=planar.DEFAULT_MAX_DEPTH):
    robust_model = planar.error_model(model)
    fns = {"paper": jax.jit(lambda d, c, s, v: correct_depth(d, c, s, v, method="paper",
                                                             max_depth=max_depth)),
           "robust": jax.jit(lambda d, c, s, v: correct_depth(d, c, s, v, method="robust",
                                                              model=robust_model,
                                                              max_depth=max_depth))}
    return {m: fns[m] for m in methods}


def evaluate(cases, fns, *, ring=None):
    """One row per case; ``ring``: use that velodyne ring as the scan instead."""
    rows = []
    for name, inp in cases:
        scan = inp.scan_cam if ring is None else inp.cloud_cam[inp.cloud_rings == ring]
        h, w = inp.depth.shape
        camera = PinholeCamera.from_matrix(inp.K, width=w, height=h)
        truth = lidar_truth(inp.cloud_cam, inp.K, (h, w))
        row = {"case": name, "ring": inp.ring if ring is None else ring,
               "stereo": score(inp.depth, truth)}
        valid = np.isfinite(inp.depth)
        for method, fn in fns.items():
            res = fn(inp.depth, camera, scan, np.ones(len(scan), bool))
            out = np.asarray(res.depth)
            lost = valid & ~np.isfinite(out)
            row[method] = score(out, truth) | {
                "status": int(res.model.status), "pairs": int(res.model.n_pairs),
                "coeffs": np.asarray(res.model.coeffs).round(6).tolist(),
                "lost_pixels": int(lost.sum()), "beyond_range": int(res.beyond_range),
                "lost_fraction": float(lost.sum() / max(valid.sum(), 1)),
                "lost_min_stereo_depth": float(inp.depth[lost].min()) if lost.any() else None,
                "new_pixels": int((~valid & np.isfinite(out)).sum())}
        rows.append(row)
    return rows


def meets_targets(rows, method="robust"):
    """The accuracy targets: every injected case's corrected median within 10 % of the
    clean stereo median, clean corrected no worse than stereo (within 2 %), no valid
    pixel gained, none lost but to :func:`meets_range_targets`'s rule."""
    clean = rows[0]["stereo"]["median"]
    return (rows[0][method]["median"] <= 1.02 * clean
            and all(r[method]["median"] <= 1.10 * clean for r in rows[1:])
            and all(r[method]["new_pixels"] == 0 for r in rows)
            and meets_range_targets(rows, method))


def meets_range_targets(rows, method="robust", truth_range=60.0):
    """The physical-output targets, in every case: the corrected mean error at most the
    stereo input's, at most 1 % of the valid pixels lost, and those only where the
    stereo put the pixel beyond the truth's range (``truth_range`` metres)."""
    return all(r[method]["mean"] <= r["stereo"]["mean"]
               and r[method]["lost_fraction"] <= 0.01
               and (r[method]["lost_min_stereo_depth"] or np.inf) > truth_range
               for r in rows)


def ring_table(per_ring, method="robust") -> str:
    """One line per ring: corrected median of each case over clean stereo, pass/fail."""
    lines = ["| ring | elev (deg) | pairs | status | stereo clean (m) | "
             + " | ".join(name for name, *_ in CASES) + " | worst mean / stereo mean | "
             "lost | targets | range targets |",
             "|---" * (len(CASES) + 9) + "|"]
    for ring, elev, rows in per_ring:
        clean = rows[0]["stereo"]["median"]
        cells = [f"{r[method]['median'] / clean:.2f}" for r in rows]
        verdict = "pass" if meets_targets(rows, method) else "FAIL"
        physical = "pass" if meets_range_targets(rows, method) else "FAIL"
        mean_ratio = max(r[method]["mean"] / r["stereo"]["mean"] for r in rows)
        lost = max(r[method]["lost_fraction"] for r in rows)
        lines.append(f"| {ring} | {elev:+.2f} | {rows[0][method]['pairs']} | "
                     f"{'/'.join(str(r[method]['status']) for r in rows)} | {clean:.3f} | "
                     + " | ".join(cells) + f" | {mean_ratio:.2f} | {100 * lost:.2f} % | "
                     f"{verdict} | {physical} |")
    return "\n".join(lines)


def table(rows) -> str:
    clean = rows[0]["stereo"]["median"]
    lines = ["| case | stereo median / mean (m) | paper median / mean | robust median / mean |"
             " robust median vs clean stereo | robust pairs |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        cells = [f"{r[k]['median']:.3f} / {r[k]['mean']:.3f}" for k in ("stereo", "paper",
                                                                         "robust")]
        ratio = r["robust"]["median"] / clean
        lines.append(f"| {r['case']} | " + " | ".join(cells)
                     + f" | {100 * (ratio - 1):+.1f} % | {r['robust']['pairs']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    default_root = Path(os.environ.get("JAXFUSE_DATA", REPO.parent / "shared" / "data"))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=default_root / "kitti" / "training")
    p.add_argument("--frame", default="000000")
    p.add_argument("--scan-elevation", type=float, nargs="+", default=[0.0], metavar="DEG")
    p.add_argument("--all-rings", action="store_true",
                   help="both methods with every ring of median elevation in "
                   f"[{ALL_RINGS[0]:g}, {ALL_RINGS[1]:+g}] deg as the scan: one line per ring "
                   "and the count of rings meeting the targets")
    p.add_argument("--model", choices=tuple(planar.ERROR_MODELS), default=None)
    p.add_argument("--max-depth", type=float, default=planar.DEFAULT_MAX_DEPTH, metavar="M",
                   help="the corrections' max_depth, metres (default %(default)g)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    everything = {}
    model_name = args.model or "affine-inverse-column"
    if args.all_rings:
        cases = case_inputs(args.root, args.frame)
        fns = correctors(args.model, max_depth=args.max_depth)
        frame = load_kitti_frame(args.root, args.frame)
        ids, elevations = ring_elevations(frame.velodyne[:, :3], frame.rings)
        per_ring = [(int(r), float(e), evaluate(cases, fns, ring=int(r)))
                    for r, e in zip(ids, elevations) if ALL_RINGS[0] <= e <= ALL_RINGS[1]]
        everything = {str(r): rows for r, _, rows in per_ring}
        for method in ("robust", "paper"):
            label = f"robust model {model_name}" if method == "robust" else "paper"
            print(f"\nframe {args.frame}, {label}: corrected median / clean stereo median "
                  "per case; status per case (0 = OK)")
            print(ring_table(per_ring, method))
            n_pass = sum(meets_targets(rows, method) for _, _, rows in per_ring)
            n_range = sum(meets_range_targets(rows, method) for _, _, rows in per_ring)
            print(f"{method}: rings meeting all targets: {n_pass} of {len(per_ring)}; the "
                  f"range targets (mean <= stereo mean, <= 1 % lost, lost only beyond 60 m): "
                  f"{n_range} of {len(per_ring)}")
    else:
        fns = correctors(args.model, max_depth=args.max_depth)
        for elevation in args.scan_elevation:
            rows = evaluate(case_inputs(args.root, args.frame, scan_elevation=elevation), fns)
            everything[str(elevation)] = rows
            print(f"\nframe {args.frame}, scan = ring {rows[0]['ring']} (elevation nearest "
                  f"{elevation:g} deg), robust model: {model_name}")
            print(table(rows))
            for r in rows:
                for m in ("paper", "robust"):
                    if r[m]["lost_pixels"] or r[m]["new_pixels"]:
                        print(f"{r['case']} {m}: {r[m]['lost_pixels']} valid pixels put beyond "
                              f"{args.max_depth:g} m ({100 * r[m]['lost_fraction']:.2f} %, "
                              f"stereo depth >= {r[m]['lost_min_stereo_depth']:.0f} m), gained "
                              f"{r[m]['new_pixels']}")
            for m in ("paper", "robust"):
                print(f"range targets ({m}): "
                      + ("pass" if meets_range_targets(rows, m) else "FAIL"))
    if args.json:
        from jaxfuse._atomic import write_json
        write_json(args.json, everything)
    return 0


if __name__ == "__main__":
    sys.exit(main())

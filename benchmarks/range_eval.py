"""Held-out-ring evaluation of range-image upsampling on the shared real scans.

Keep every ``n``-th ring of a scan (rings sorted by elevation), upsample x``n`` on the
range image, and score against the real points of the removed rings: for each
held-out point, the output point nearest in direction (within 0.25 degrees) gives
the range error. Reported: MAE, median, p90 (metres) and coverage (share of held-out
points that got a prediction), for copying the nearest ring, linear interpolation,
the paper's method (no filter, and its std filter at 1 m), and the robust method;
then the accuracy/coverage curve over the threshold for paper and robust.

Scans: KITTI HDL-64 ``.bin`` (rings from scan order), the FOV-cropped KITTI scan of
``kitti/object_fov`` (its 46 lasers in the camera's view) and the OpenCalib 64-beam
``.pcd``: every 4th ring, x4; Ouster OS1-32: 32 -> 16 -> x2; VLP-16 ``.pcd`` and each full
rotation of the VLP-16 bag (raw packets, 4 rotations): 16 -> 8 -> x2.

``--curve`` scores each method as a curve of MAE against coverage over its threshold
(paper: std 0.25-4 m and no filter; robust: its own ``max_std``) for every choice of
kept rings, and compares them at matched coverage (:func:`matched`): the largest ratio
of robust's MAE to paper's over the coverages both reach, the default's coverage
against paper at 1 m, and robust's reach against plain bilinear's coverage.

``--intensity`` scores the intensity the new points carry instead: against the held-out
returns' own intensity (each scan's units: KITTI reflectance 0-1, Velodyne and OpenCalib
0-255), for every scan with one and every ring phase, beside copying the nearer ring's.

Columns: ``native`` (the default) gives each scan one column per firing of a laser,
the smallest power of two at least the largest number of returns of any ring (KITTI,
OpenCalib and VLP-16: 2048; this Ouster, 1024 per turn: 1024). Fewer columns put two
firings in one pixel and the z-buffer keeps one; ``--cols 1024,native`` scores both.

    python benchmarks/range_eval.py [--data ../shared/data] [--cols native] [--phases]
                                    [--curve] [--intensity] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jaxfuse.range_image as ri  # noqa: E402
from reference.held_out_rings import (  # noqa: E402
    hold_out, kept, load_scans, native_cols, score, score_intensity)

THRESHOLDS = (0.1, 0.3, 1.0, 3.0, 10.0, 100.0)
# (label, method, max_std); robust's default threshold is ROBUST_MAX_STD (1 m)
TABLE = (("nearest ring", "nearest", None), ("linear", "linear", None),
         ("paper, no filter", "paper", None), ("paper, std 1 m", "paper", 1.0),
         ("robust (default)", "robust", None), ("robust, std 1 m", "robust", 1.0))


def _resolve(cols: str, ring) -> int:
    return native_cols(ring) if cols == "native" else int(cols)


def evaluate(points, ring, every: int, cols: int, *, thresholds=THRESHOLDS,
             phase: int = 0, table=TABLE) -> dict:
    kept, row, rows, held = hold_out(points, ring, every, phase=phase)
    image = jax.jit(lambda p, r: ri.from_points(p, ring=r, rows=rows, cols=cols))(kept, row)
    run = jax.jit(lambda im, method, max_std: ri.to_points(
        ri.upsample(im, factor=every, max_std=max_std, method=method)), static_argnums=(1, 2))
    scores = {label: score(*run(image, m, s), held) for label, m, s in table}
    curves = {m: [dict(max_std=s, **score(*run(image, m, s), held)) for s in thresholds]
              for m in ("paper", "robust")}
    return {"table": scores, "curves": curves, "kept_rings": rows, "factor": every,
            "cols": cols}


def phases(scans: dict, cols: str) -> list[str]:
    """Robust (default) against paper (std 1 m) for every choice of kept rings."""
    pair = (("paper, std 1 m", "paper", 1.0), ("robust (default)", "robust", None))
    lines = [f"\nevery ring phase, {cols} columns: MAE ratio robust/paper(std 1 m), "
             "coverage robust vs paper"]
    for name, (points, ring, every) in scans.items():
        n = _resolve(cols, ring)
        for phase in range(every):
            t = evaluate(points, ring, every, n, thresholds=(), phase=phase,
                         table=pair)["table"]
            p, r = t["paper, std 1 m"], t["robust (default)"]
            lines.append(f"{name} phase {phase} ({n} columns): paper {p['mae']:.3f} m / {p['coverage']:.3f}"
                         f", robust {r['mae']:.3f} m / {r['coverage']:.3f}, ratio "
                         f"{r['mae'] / p['mae']:.2f}")
    return lines


PAPER_CURVE = (0.25, 0.5, 1.0, 2.0, 4.0, None)     # std (m); None: no filter
ROBUST_CURVE = (0.1, 0.2, 0.3, 0.6, 1.0, 2.0, 4.0, 10.0, 100.0)


def curves(points, ring, every: int, cols: int, *, phase: int = 0) -> dict:
    """MAE and coverage of paper and robust over their thresholds, of the robust default
    and of plain bilinear (``linear``), for one choice of kept rings."""
    kept, row, rows, held = hold_out(points, ring, every, phase=phase)
    image = jax.jit(lambda p, r: ri.from_points(p, ring=r, rows=rows, cols=cols))(kept, row)
    run = jax.jit(lambda im, method, max_std: ri.to_points(
        ri.upsample(im, factor=every, max_std=max_std, method=method)), static_argnums=(1, 2))
    return {"paper": [dict(max_std=t, **score(*run(image, "paper", t), held))
                      for t in PAPER_CURVE],
            "robust": [dict(max_std=t, **score(*run(image, "robust", t), held))
                       for t in ROBUST_CURVE],
            "default": score(*run(image, "robust", None), held),
            "paper_1m": score(*run(image, "paper", 1.0), held),
            "linear": score(*run(image, "linear", None), held)}


def _mae_at(curve, coverage):
    """MAE of a curve (points ``{coverage, mae}``) at ``coverage``, linear between its
    points in coverage; None outside the coverages it reaches."""
    pts = sorted((c["coverage"], c["mae"]) for c in curve if np.isfinite(c["mae"]))
    cov = np.array([p[0] for p in pts])
    if len(cov) == 0 or not cov[0] <= coverage <= cov[-1]:
        return None
    return float(np.interp(coverage, cov, [p[1] for p in pts]))


def matched(c: dict, *, samples: int = 50) -> dict:
    """Robust against paper at matched coverage: ``worst_ratio`` (the largest ratio of
    robust's MAE to paper's over the coverages both curves reach), the default's
    coverage minus paper's at 1 m, and the reach (robust's highest coverage minus
    bilinear's, and whether robust's MAE there is below the paper curve's, or below
    paper's at its own highest coverage where paper does not reach that far)."""
    def span(curve):
        cov = [p["coverage"] for p in curve if np.isfinite(p["mae"])]
        return min(cov), max(cov)

    (p_lo, p_hi), (r_lo, r_hi) = span(c["paper"]), span(c["robust"])
    lo, hi = max(p_lo, r_lo), min(p_hi, r_hi)
    ratios = [(_mae_at(c["robust"], x) / _mae_at(c["paper"], x), x)
              for x in np.linspace(lo, hi, samples)] if lo <= hi else []
    worst = max(ratios) if ratios else (None, None)
    top = max((p for p in c["robust"] if np.isfinite(p["mae"])), key=lambda p: p["coverage"])
    paper_there = _mae_at(c["paper"], top["coverage"])
    if paper_there is None:  # beyond paper's reach: its most covering point
        paper_there = max(c["paper"], key=lambda p: p["coverage"])["mae"]
    return {"worst_ratio": worst[0], "worst_at_coverage": worst[1],
            "overlap": [lo, hi] if lo <= hi else None,
            "default_coverage": c["default"]["coverage"],
            "default_vs_paper_1m": c["default"]["coverage"] - c["paper_1m"]["coverage"],
            "reach": top["coverage"], "reach_vs_linear": top["coverage"] - c["linear"]["coverage"],
            "reach_mae": top["mae"], "paper_mae_at_reach": paper_there}


def curve_report(scans: dict, cols: str) -> tuple[list[str], dict]:
    """One line per scan and phase, and a summary per scan (worst over phases)."""
    lines = [f"\nMAE vs coverage, {cols} columns: worst robust/paper MAE ratio at matched "
             "coverage | default coverage - paper(1 m) | reach - bilinear (robust MAE vs paper "
             "there)"]
    out = {}
    for name, (points, ring, every) in scans.items():
        n = _resolve(cols, ring)
        per = []
        for phase in range(every):
            c = curves(points, ring, every, n, phase=phase)
            m = matched(c)
            per.append({"curves": c, **m})
            ratio = "n/a" if m["worst_ratio"] is None else f"{m['worst_ratio']:.2f}"
            lines.append(f"{name} phase {phase}: ratio {ratio} (at {m['worst_at_coverage'] or 0:.3f})"
                         f" | default {m['default_coverage']:.3f} ({m['default_vs_paper_1m']:+.3f})"
                         f" | reach {m['reach']:.3f} ({m['reach_vs_linear']:+.3f}; MAE "
                         f"{m['reach_mae']:.3f} vs paper {m['paper_mae_at_reach']:.3f})")
        ratios = [p["worst_ratio"] for p in per if p["worst_ratio"] is not None]
        out[name] = {"phases": per, "worst_ratio": max(ratios) if ratios else None,
                     "worst_default_vs_paper_1m": min(p["default_vs_paper_1m"] for p in per),
                     "worst_reach_vs_linear": min(p["reach_vs_linear"] for p in per),
                     "reach_below_paper": all(p["reach_mae"] <= p["paper_mae_at_reach"]
                                              for p in per)}
        s = out[name]
        lines.append(f"{name}: worst over phases: ratio "
                     + ("n/a" if s["worst_ratio"] is None else f"{s['worst_ratio']:.2f}")
                     + f", default - paper(1 m) {s['worst_default_vs_paper_1m']:+.3f}, reach - "
                     f"bilinear {s['worst_reach_vs_linear']:+.3f}, reach below paper: "
                     f"{s['reach_below_paper']}")
    return lines, out


INTENSITY_METHODS = (("nearest ring", "nearest", None), ("linear", "linear", None),
                     ("paper, std 1 m", "paper", 1.0), ("robust (default)", "robust", None))


def intensity_report(scans: dict) -> tuple[list[str], dict]:
    """Intensity MAE of each method's new points on the held-out rings, every phase."""
    lines = ["\nintensity of the new points against the held-out returns' (MAE in the scan's "
             "units, matched share in brackets; the scan's own mean |intensity - median|)"]
    out = {}
    for name, (points, ring, every, inten) in scans.items():
        if inten is None:
            continue
        inten = np.asarray(inten, np.float32)
        spread = float(np.mean(np.abs(inten - np.median(inten))))
        per = {label: [] for label, _, _ in INTENSITY_METHODS}
        for phase in range(every):
            keep = kept(points, ring, every, phase=phase)
            k_pts, row, rows, held = hold_out(points, ring, every, phase=phase)
            cols = native_cols(ring)
            image = jax.jit(lambda p, r, i: ri.from_points(
                p, ring=r, rows=rows, cols=cols, sorted_rings=True, intensity=i))(
                k_pts, row, inten[keep])
            run = jax.jit(lambda im, method, max_std: ri.upsample(
                im, factor=every, max_std=max_std, method=method), static_argnums=(1, 2))
            for label, method, max_std in INTENSITY_METHODS:
                up = run(image, method, max_std)
                pts, mask = ri.to_points(up)
                per[label].append(score_intensity(pts, mask, up.intensity.reshape(-1), held,
                                                  inten[~keep]))
        out[name] = per
        cells = "; ".join(f"{label} " + ", ".join(f"{s['mae']:.3g} ({s['coverage']:.2f})"
                                                  for s in scores)
                          for label, scores in per.items())
        lines.append(f"{name} (spread {spread:.3g}), phases 0-{every - 1}: {cells}")
    return lines, out


def _fmt_table(name, res) -> str:
    lines = [f"\n{name}: keep every {res['factor']}th ring ({res['kept_rings']} rings), "
             f"x{res['factor']}, {res['cols']} columns, "
             f"{next(iter(res['table'].values()))['held_out']} held-out points",
             "| method | MAE m | median m | p90 m | coverage |", "|---|---|---|---|---|"]
    for label, s in res["table"].items():
        lines.append(f"| {label} | {s['mae']:.3f} | {s['median']:.3f} | {s['p90']:.3f} | "
                     f"{s['coverage']:.3f} |")
    paper, robust = res["table"]["paper, std 1 m"], res["table"]["robust (default)"]
    lines.append(f"robust/paper(std 1 m) MAE ratio {robust['mae'] / paper['mae']:.2f} at "
                 f"coverage {robust['coverage']:.3f} vs {paper['coverage']:.3f}")
    lines.append("threshold curve (max_std m: MAE / coverage): " + "; ".join(
        f"{m} " + ", ".join(f"{c['max_std']:g}: {c['mae']:.3f}/{c['coverage']:.3f}"
                            for c in res["curves"][m]) for m in ("paper", "robust")))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path,
                    default=Path(os.environ.get("JAXFUSE_DATA", "../shared/data")))
    ap.add_argument("--cols", default="native",
                    help="range-image columns, comma-separated numbers or 'native' "
                         "(one column per firing, per scan)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--intensity", action="store_true",
                    help="score the new points' intensity (replaces the tables)")
    ap.add_argument("--phases", action="store_true",
                    help="also score every choice of kept rings (1st, 2nd, ... of each n)")
    ap.add_argument("--curve", action="store_true",
                    help="MAE against coverage over the thresholds, every ring phase, and "
                         "robust against paper at matched coverage (replaces the tables)")
    args = ap.parse_args(argv)
    bad = [c for c in args.cols.split(",") if c != "native" and not c.isdigit()]
    if bad:
        ap.error(f"--cols takes numbers or 'native', got {bad[0]!r}")
    scans = load_scans(args.data, intensity=args.intensity)
    if not scans:
        print(f"no scans found under {args.data}", file=sys.stderr)
        return 2
    results = {}
    if args.intensity:
        lines, results = intensity_report(scans)
        print("\n".join(lines), flush=True)
        if args.json:
            from jaxfuse._atomic import write_json
            write_json(args.json, results)
        return 0
    if args.curve:
        for cols in args.cols.split(","):
            lines, results[cols] = curve_report(scans, cols)
            print("\n".join(lines), flush=True)
        if args.json:
            from jaxfuse._atomic import write_json
            write_json(args.json, results)
        return 0
    for cols in args.cols.split(","):
        for name, (points, ring, every) in scans.items():
            res = evaluate(points, ring, every, _resolve(cols, ring))
            results[f"{name} @ {cols}"] = res
            print(_fmt_table(name, res), flush=True)
        if args.phases:
            print("\n".join(phases(scans, cols)), flush=True)
    if args.json:
        from jaxfuse._atomic import write_json
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())

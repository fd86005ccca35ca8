"""Demo section: a synthetic VLP-16 scan upsampled x10 and coloured, scored against the
scene's exact geometry."""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import numpy as np

from .. import range_image as ri
from .. import sim
from .._atomic import write_png
from ..colorize import colorize, render_overlay

_FACTOR = 10
_MAX_RANGE = 10.0  # metres: colour scale of the range images
_SCORED = 50_000   # new points scored against the exact scene (a fixed random subset)
# A half-size camera keeps the section fast (the scene section renders full size).
_RIG = sim.Rig(stereo=sim.StereoCamera(width=320, height=180, focal=190.0))


def _range_figure(image: ri.RangeImage, label: str, *, rows_px: int) -> np.ndarray:
    """Range image coloured by range (near = red), empty black, resized for display."""
    r = np.asarray(image.range)
    m = np.asarray(image.mask)
    level = np.clip(255 * (1 - r / _MAX_RANGE), 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(level, cv2.COLORMAP_TURBO)[..., ::-1]
    rgb = np.where(m[..., None], rgb, 0).astype(np.uint8)
    rgb = cv2.resize(rgb, (rgb.shape[1] // 2, rows_px), interpolation=cv2.INTER_NEAREST)
    cv2.putText(rgb, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    return rgb


def _errors(scene, T_world_lidar, points, interpolated) -> dict:
    new = points[interpolated]
    pick = np.random.default_rng(0).permutation(len(new))[:_SCORED]
    true = scene.true_ranges(T_world_lidar, new[pick])
    ok = np.isfinite(true)
    err = np.abs(np.linalg.norm(new[pick], axis=1) - true)[ok]
    return {"mae_m": round(float(err.mean()), 4), "median_m": round(float(np.median(err)), 4),
            "p90_m": round(float(np.percentile(err, 90)), 4), "points": int(interpolated.sum())}


def run(out: Path) -> dict:
    scene = sim.indoor_scene(0)
    frame = sim.render_frame(scene, sim.trajectory(1)[0], rig=_RIG, seed=0)
    scan = frame.multibeam
    rows, cols = len(scan.elevations), len(scan.azimuths)
    T_world_lidar = frame.truth.T_world_multibeam

    @jax.jit
    def dense(points, ring):
        image = ri.from_points(points, ring=ring, rows=rows, cols=cols)
        paper = ri.upsample(image, factor=_FACTOR, max_std=1.0, method="paper")
        robust = ri.upsample(image, factor=_FACTOR)
        return image, paper, robust

    image, paper, robust = dense(scan.points, scan.ring)
    metrics = {"rings": rows, "columns": cols, "factor": _FACTOR,
               "measured_points": int(np.asarray(image.mask).sum())}
    possible = (rows - 1) * (_FACTOR - 1) * cols
    for name, up in (("paper_std_1m", paper), ("robust", robust)):
        pts, mask = (np.asarray(a) for a in ri.to_points(up))
        inter = mask & ~np.asarray(up.measured).reshape(-1)
        metrics[name] = _errors(scene, T_world_lidar, pts, inter)
        metrics[name]["coverage"] = round(float(inter.sum() / possible), 4)

    pts, mask = (np.asarray(a) for a in ri.to_points(robust))
    colour = jax.jit(colorize, static_argnames=("radius", "tolerance"))
    colors = colour(pts, frame.left, frame.T_cam_multibeam, frame.camera, valid=mask)
    seen = np.asarray(colors.mask)
    # z-buffer check against the exact depth image: a coloured point must be the
    # surface the camera sees at its pixel.
    uv = np.round(np.asarray(colors.uv)[seen]).astype(int)
    exact = frame.depth[uv[:, 1], uv[:, 0]]
    depth = np.asarray(colors.depth)[seen]
    wrong = ~(np.abs(depth - exact) <= 0.05 * exact + 0.02)
    in_view = np.asarray(colour(pts, frame.left, frame.T_cam_multibeam, frame.camera,
                                valid=mask, radius=0, tolerance=1e9).mask)
    metrics["colour"] = {"coloured": int(seen.sum()), "in_view": int(in_view.sum()),
                         "coloured_but_hidden_share": round(float(wrong.mean()), 4)}

    height = 16 * 6
    write_png(out / "upsampling_range_images.png", np.concatenate([
        _range_figure(image, "VLP-16 range image (16 rings)", rows_px=height),
        _range_figure(paper, f"paper x{_FACTOR}, std 1 m", rows_px=height * 2),
        _range_figure(robust, f"robust x{_FACTOR}", rows_px=height * 2)], axis=0))
    write_png(out / "upsampling_coloured.png",
              render_overlay(frame.left, colors.uv, colors.depth, seen, max_depth=_MAX_RANGE))
    p, r = metrics["paper_std_1m"], metrics["robust"]
    metrics["summary"] = [
        f"VLP-16 {rows}x{cols} -> x{_FACTOR}: range error of new points vs exact geometry "
        f"MAE/median/p90 robust {r['mae_m']:.3f}/{r['median_m']:.3f}/{r['p90_m']:.3f} m "
        f"(coverage {r['coverage']:.2f}), paper std 1 m {p['mae_m']:.3f}/{p['median_m']:.3f}/"
        f"{p['p90_m']:.3f} m (coverage {p['coverage']:.2f})",
        f"coloured {metrics['colour']['coloured']} of {metrics['colour']['in_view']} points "
        f"in view; z-buffer leaves {100 * metrics['colour']['coloured_but_hidden_share']:.1f}"
        " % coloured points off the visible surface",
    ]
    return metrics

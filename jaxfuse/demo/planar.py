"""Demo section: the paper's table example on the synthetic room.

A planar lidar below the table top sees only the table's legs; the stereo pair has a
systematic error (disparity offset and a wrong baseline). Fitting the stereo depth to
the lidar and applying the fit to every pixel places the table top, which the lidar
never sees, at the right depth. Errors are against the scene's exact depth.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .. import sim
from .._atomic import write_png
from ..geometry import pixel_rays, project
from ..planar import correct_depth, scan_to_camera
from ..stereo import SGBMParams, compute_disparity, disparity_to_depth

ERRORS = sim.Errors(disparity_offset_px=1.0, baseline_scale=0.95)
SGBM = SGBMParams(num_disparities=64)
_MAX_DEPTH = 8.0


def _colour(depth, mask=None):
    ok = np.isfinite(depth)
    scaled = np.clip(1.0 - np.where(ok, depth, 0.0) / _MAX_DEPTH, 0.0, 1.0)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    rgb = np.where(ok[..., None], rgb, 0).astype(np.uint8)
    if mask is not None:  # outline the table top
        edge = mask ^ cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        rgb[edge] = 255
    return np.ascontiguousarray(rgb)


def _label(image, text):
    for colour, width in (((255, 255, 255), 2), ((0, 0, 0), 1)):
        cv2.putText(image, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, width,
                    cv2.LINE_AA)
    return image


def _err(depth, truth, mask):
    ok = mask & np.isfinite(depth) & np.isfinite(truth)
    e = np.abs(depth - truth)[ok]
    return {"median_m": round(float(np.median(e)), 4), "mean_m": round(float(e.mean()), 4),
            "pixels": int(ok.sum())}


def _table_masks(scene, frame, shape):
    """From the exact geometry: ``(H, W)`` pixels that see the table top, and the planar
    beams that hit a leg and that hit the top."""
    T_world_cam = frame.truth.T_world_cam
    rays = np.asarray(pixel_rays(frame.camera), np.float64).reshape(-1, 3)
    hit = scene.raycast(T_world_cam[:3, 3], rays @ T_world_cam[:3, :3].T).box
    top = (hit == scene.index("table_top")).reshape(shape)
    legs = [scene.index(f"table_leg_{i}") for i in range(4)]
    a = frame.planar.angles.astype(np.float64)
    T_wp = frame.truth.T_world_planar
    beams = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1) @ T_wp[:3, :3].T
    on_leg = np.isin(scene.raycast(T_wp[:3, 3], beams).box, legs) & frame.planar.valid
    top_points = scene.raycast(T_wp[:3, 3], beams).box == scene.index("table_top")
    return top, on_leg, top_points


def _summary(metrics: dict) -> list[str]:
    t, image = metrics["table_top"], metrics["image"]
    return [
        f"injected: disparity +{ERRORS.disparity_offset_px:g} px, baseline x"
        f"{ERRORS.baseline_scale:g}; planar lidar: {metrics['planar_points_on_table_legs']} "
        f"points on the table legs, {metrics['planar_points_on_table_top']} on its top",
        f"table top median abs depth error: stereo {t['stereo']['median_m']:.3f} m -> "
        f"robust {t['robust']['median_m']:.3f} m; paper method {t['paper']['median_m']:.3f} m "
        f"(360-degree scan), {t['paper_in_view']['median_m']:.3f} m (scan cut to the view)",
        f"whole image median: stereo {image['stereo']['median_m']:.3f} m -> robust "
        f"{image['robust']['median_m']:.3f} m, paper {image['paper']['median_m']:.3f} m / "
        f"{image['paper_in_view']['median_m']:.3f} m",
    ]


def run(out: Path) -> dict:
    scene = sim.indoor_scene(0)
    rig = sim.Rig(multibeam=None)
    frame = sim.render_frame(scene, sim.trajectory(1)[0], rig=rig, errors=ERRORS, seed=0)
    disparity = compute_disparity(frame.left, frame.right, SGBM)
    stereo, _ = disparity_to_depth(disparity, focal=frame.focal, baseline=frame.baseline)
    top, on_leg, top_points = _table_masks(scene, frame, stereo.shape)

    scan = scan_to_camera(jnp.asarray(frame.planar.points, jnp.float32),
                          jnp.asarray(frame.planar.valid), jnp.asarray(frame.T_cam_planar,
                                                                        jnp.float32))
    fn = jax.jit(correct_depth, static_argnames="method")
    results = {m: fn(jnp.asarray(stereo), frame.camera, scan.points, scan.valid, method=m)
               for m in ("robust", "paper")}
    # the paper's lidar looks forward: its method again with the scan cut to the view
    in_view = project(scan.points, frame.camera).valid & scan.valid
    results["paper_in_view"] = fn(jnp.asarray(stereo), frame.camera, scan.points, in_view,
                                  method="paper")
    truth = frame.depth
    everywhere = np.isfinite(truth)
    metrics = {"injected": {"disparity_offset_px": ERRORS.disparity_offset_px,
                            "baseline_scale": ERRORS.baseline_scale},
               "planar_points": int(frame.planar.valid.sum()),
               "planar_points_on_table_legs": int(on_leg.sum()),
               "planar_points_on_table_top": int(top_points.sum()),
               "table_top": {"stereo": _err(stereo, truth, top)},
               "image": {"stereo": _err(stereo, truth, everywhere)}}
    for m, res in results.items():
        depth = np.asarray(res.depth)
        metrics["table_top"][m] = _err(depth, truth, top)
        metrics["image"][m] = _err(depth, truth, everywhere)
        metrics[f"{m}_model"] = {"coeffs": np.asarray(res.model.coeffs).round(6).tolist(),
                                 "pairs": int(res.model.n_pairs),
                                 "status": int(res.status),
                                 "leg_points_matched": int((np.asarray(res.matched)
                                                            & on_leg).sum())}
    write_png(out / "planar_table.png", np.concatenate([
        _label(_colour(stereo, top), "stereo (injected error)"),
        _label(_colour(np.asarray(results["robust"].depth), top), "corrected (robust)"),
        _label(_colour(np.where(np.isfinite(truth), truth, np.nan), top), "exact depth")],
        axis=1))
    metrics["summary"] = _summary(metrics)
    return metrics

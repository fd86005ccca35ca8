"""Demo section: the synthetic scene, its sensors, stereo depth and lidar in the image."""

from __future__ import annotations

from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .. import sim
from .._atomic import write_png
from ..geometry import project, transform_points
from ..stereo import SGBMParams, compute_disparity, disparity_to_depth

_MAX_DEPTH = 10.0  # metres: colour scale of the depth figures
# 64 disparities cover depths from f·B/64 = 0.7 m and leave fewer invalid columns at the
# left edge of a 640-pixel image than the KITTI-sized default of 128.
SGBM = SGBMParams(num_disparities=64)


def _colour_depth(depth: np.ndarray) -> np.ndarray:
    """Turbo colour map of depth in [0, _MAX_DEPTH] m (near = red); NaN/inf black."""
    ok = np.isfinite(depth)
    scaled = np.clip(1.0 - np.where(ok, depth, 0.0) / _MAX_DEPTH, 0.0, 1.0)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where(ok[..., None], rgb, 0).astype(np.uint8)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    image = np.ascontiguousarray(image)
    cv2.putText(image, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2,
                cv2.LINE_AA)
    cv2.putText(image, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return image


def _top_view(scene: sim.Scene, frame: sim.Frame, *, px_per_m: float = 50.0) -> np.ndarray:
    """Plan view (forward = up): boxes cut by the lidar plane filled, boxes above or
    below it outlined, planar scan points in red, the lidar as a blue dot."""
    lo, hi = scene.lo, scene.hi
    x0, x1, y0, y1 = lo[:, 0].min(), hi[:, 0].max(), lo[:, 1].min(), hi[:, 1].max()
    h, w = int((x1 - x0) * px_per_m), int((y1 - y0) * px_per_m)
    img = np.full((h, w, 3), 255, np.uint8)

    def to_px(x, y):
        return (np.rint((y1 - y) * px_per_m).astype(int), np.rint((x1 - x) * px_per_m).astype(int))

    z = frame.truth.T_world_planar[2, 3]
    for b in scene.boxes:
        if b.name in ("floor", "ceiling"):
            continue
        c0, r0 = to_px(b.hi[0], b.hi[1])
        c1, r1 = to_px(b.lo[0], b.lo[1])
        crosses = b.lo[2] <= z <= b.hi[2]
        cv2.rectangle(img, (int(c0), int(r0)), (int(c1), int(r1)),
                      (90, 90, 90) if crosses else (170, 170, 170), -1 if crosses else 1)
    scan = frame.planar
    T = frame.truth.T_world_planar
    world = scan.points[scan.valid] @ T[:3, :3].T + T[:3, 3]
    cols, rows = to_px(world[:, 0], world[:, 1])
    for c, r in zip(cols, rows):
        cv2.circle(img, (int(c), int(r)), 2, (220, 30, 30), -1)
    c, r = to_px(frame.truth.T_world_planar[0, 3], frame.truth.T_world_planar[1, 3])
    cv2.circle(img, (int(c), int(r)), 5, (30, 60, 220), -1)
    return img


@jax.jit
def _lidar_to_pixels(T_cam_lidar, points_lidar, camera):
    return project(transform_points(T_cam_lidar, points_lidar), camera)


def _overlay(frame: sim.Frame, points_lidar: np.ndarray, T_cam_lidar: np.ndarray,
             image: np.ndarray, *, radius: int, colour=None) -> tuple[np.ndarray, int]:
    """Draw lidar points (coloured by depth unless ``colour`` is given) into
    ``image``; returns it and the number of points in view."""
    proj = _lidar_to_pixels(jnp.asarray(T_cam_lidar, jnp.float32), jnp.asarray(points_lidar),
                            frame.camera)
    uv, depth, valid = (np.asarray(a) for a in proj)
    colours = (_colour_depth(depth[valid][None, :])[0] if colour is None
               else np.tile(colour, (int(valid.sum()), 1)))
    for (u, v), col in zip(np.rint(uv[valid]).astype(int), colours):
        cv2.circle(image, (int(u), int(v)), radius, tuple(int(c) for c in col), -1)
    return image, int(valid.sum())


def run(out: Path) -> dict:
    scene = sim.indoor_scene(0)
    frame = sim.render_frame(scene, sim.trajectory(1)[0], seed=0)

    disparity = compute_disparity(frame.left, frame.right, SGBM)
    stereo_depth, valid = disparity_to_depth(disparity, focal=frame.focal,
                                             baseline=frame.baseline)
    both = valid & np.isfinite(frame.depth)
    err = np.abs(stereo_depth - frame.depth)[both]

    write_png(out / "scene_left.png", frame.left)
    write_png(out / "scene_depth.png", np.concatenate(
        [_label(_colour_depth(stereo_depth), "SGBM depth"),
         _label(_colour_depth(frame.depth), "exact depth")], axis=1))
    write_png(out / "scene_planar_top.png", _top_view(scene, frame))
    overlay, n_multibeam = _overlay(frame, frame.multibeam.points, frame.T_cam_multibeam,
                                    frame.left.copy() // 2, radius=1)
    overlay, n_planar = _overlay(frame, frame.planar.points[frame.planar.valid],
                                 frame.T_cam_planar, overlay, radius=2,
                                 colour=(255, 0, 255))
    write_png(out / "scene_lidar_in_image.png",
              _label(overlay, "VLP-16 coloured by depth, planar lidar magenta"))

    legs = [scene.index(f"table_leg_{i}") for i in range(4)]
    a = frame.planar.angles.astype(np.float64)
    beams = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    T = frame.truth.T_world_planar
    hit_box = scene.raycast(T[:3, 3], beams @ T[:3, :3].T).box
    leg_hits = int(np.isin(hit_box, legs).sum())
    metrics = {
        "sgbm_median_abs_error_m": round(float(np.median(err)), 4),
        "sgbm_mean_abs_error_m": round(float(err.mean()), 4),
        "sgbm_valid_fraction": round(float(both.mean()), 4),
        "planar_points": int(frame.planar.valid.sum()),
        "planar_points_in_image": n_planar,
        "planar_points_on_table_legs": leg_hits,
        "multibeam_points": int(len(frame.multibeam.points)),
        "multibeam_points_in_image": n_multibeam,
    }
    metrics["summary"] = [
        f"{frame.camera.width}x{frame.camera.height} stereo pair: SGBM depth median abs "
        f"error {metrics['sgbm_median_abs_error_m']:.3f} m vs exact depth "
        f"({100 * metrics['sgbm_valid_fraction']:.0f}% of pixels valid)",
        f"planar lidar: {metrics['planar_points']} returns, {n_planar} in the image, "
        f"{leg_hits} on the table legs",
        f"VLP-16: {metrics['multibeam_points']} returns, {n_multibeam} in the image",
    ]
    return metrics

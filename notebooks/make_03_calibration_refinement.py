"""Writes 03_calibration_refinement.ipynb (without outputs). Run: python notebooks/make_03_calibration_refinement.py"""

from pathlib import Path

import nbformat as nbf

cells = []


def md(text):
    cells.append(nbf.v4.new_markdown_cell(text.strip()))


def code(text):
    cells.append(nbf.v4.new_code_cell(text.strip()))


md("""
# 03 · Calibration refinement: lidar -> camera extrinsic from one recorded frame

`jaxfuse.calib` refines an extrinsic `T_cam_lidar` on the SE(3) tangent,
`T = T0 @ se3_exp(delta)`, by Levenberg-Marquardt (optimistix) on robust residuals:

* **stereo**: disparity of each projected lidar point minus the SGBM disparity sampled there (pixels);
* **edges**: distance from each projected lidar depth or reflectance edge to the nearest image edge of its orientation (pixels);
* **mi**: mutual information of lidar reflectance and image grey level (maximised with BFGS).

This notebook uses the shared KITTI frame: the cost landscape around the given calibration, a
refinement from a perturbed start, the projected cloud before/after, and errors over a few seeds.
The full evaluation (three rigs, 10 seeds, basin) is `benchmarks/calib_eval.py`.
""")

code("""
import os, time
from pathlib import Path
import numpy as np
import jax.numpy as jnp
import matplotlib.pyplot as plt
from jaxfuse import calib
from jaxfuse.geometry import se3_exp

data = Path(os.environ.get("JAXFUSE_DATA", "../../shared/data"))
if not data.is_dir():
    data = Path("../shared/data")
frame, camera, T_ref, raw = calib.from_kitti(data / "kitti" / "training", 0, stereo=True)
print(frame.points.shape, "lidar points;", camera.width, "x", camera.height, "image")
""")

md("""
## Cost landscape along each tangent axis around the given calibration

The fine-stage terms, built with the public pieces: `fill_disparity`, `edge_distance`,
`lidar_edges`, `StereoData`/`EdgeData`, `Term` (the edge term measures each lidar edge on
the image edges of its orientation, as `calibrate` does). Axes are those of the lidar frame
(x forward, y left, z up). The stereo term profiles out a disparity bias
`b0 + b2 x^2` (`STEREO_BIAS` "offset", "column2": a rectification yaw) at every pose.
""")

code("""
points = jnp.asarray(frame.points, jnp.float32)
bias = jnp.asarray([float(n in ("offset", "column2")) for n in calib.STEREO_BIAS], jnp.float32)
stereo = calib.StereoData(points, jnp.ones(len(points), bool),
                          jnp.asarray(calib.fill_disparity(frame.disparity)[0]),
                          jnp.float32(frame.focal_baseline), bias, jnp.float32(0.5))
print("stereo bias at the given calibration (px):",
      np.round(np.asarray(calib.stereo_bias(jnp.asarray(T_ref, jnp.float32), stereo, camera)), 2))
# lidar edges found along rings are measured on the upright image edges, those across
# rings on the level ones: one distance map per orientation, a channel per point
edges = calib.edge_data(frame.points, frame.rings, frame.image, intensity=frame.intensity,
                        sigma=1.0, max_distance=8.0)
terms = {"stereo": [calib.Term(calib.stereo_residuals, stereo, calib.GemanMcClure(0.5), outside=2.0)],
         "edges": [calib.Term(calib.edge_residuals, edges, calib.GemanMcClure(1.0), outside=8.0)]}

import jax
# each objective's cost at a batch of poses: one compiled call per axis
costs = {k: jax.jit(jax.vmap(lambda T, t=t: calib.cost(T, t, camera)[0])) for k, t in terms.items()}
steps = np.linspace(-1, 1, 11)
span = [0.2] * 3 + [np.deg2rad(1.0)] * 3
fig, axes = plt.subplots(1, 6, figsize=(16, 2.6), sharey=False)
T0 = jnp.asarray(T_ref, jnp.float32)
for i, ax in enumerate(axes):
    poses = T0 @ jax.vmap(se3_exp)(jnp.asarray(np.outer(steps * span[i], np.eye(6)[i]), jnp.float32))
    for name, f in costs.items():
        vals = np.asarray(f(poses))
        ax.plot(steps * (100 if i < 3 else 1), vals / vals[5], label=name)
    ax.set_title(calib.AXES[i] + (" (cm)" if i < 3 else " (deg)"))
axes[0].legend(); axes[0].set_ylabel("cost / cost at given T")
plt.tight_layout(); plt.show()
""")

md("""
Rotation is sharply constrained by both objectives. Forward translation (x) is the weakest
axis: the road and the long side walls of this street map onto themselves when the sensor
moves forward, so only surfaces facing the camera (car backs, house fronts) constrain it.
""")

md("## Refinement from a 2° / 10 cm perturbation")

code("""
def perturb(T, seed, deg=2.0, cm=10.0):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=3), rng.normal(size=3)
    P = np.asarray(se3_exp(jnp.asarray(np.r_[b / np.linalg.norm(b) * cm / 100,
                                             a / np.linalg.norm(a) * np.deg2rad(deg)], jnp.float32)))
    return P @ T

def errors(T, T_ref):
    return calib.pose_change(T_ref, T)  # (degrees, centimetres) of T against T_ref

T_start = perturb(T_ref, 0)
trace = [errors(T_start, T_ref)]
t = time.perf_counter()
fit = calib.calibrate(T_start, [frame], camera,
                      progress=lambda i, r: trace.append(errors(r.T_cam_lidar, T_ref)))
result = fit.result  # the last stage: costs, Gauss-Newton sigmas, solver status
print(f"{fit.objective}: {time.perf_counter() - t:.1f} s (includes compilation and the checks), "
      f"solver {calib.status_message(fit.status)}, cost {float(result.cost_initial):.3f} -> {float(result.cost):.3f}")
for i, (deg, cm) in enumerate(trace):
    print(f"{'start' if i == 0 else 'stage %d' % i}: rotation error {deg:.3f} deg, translation error {cm:.2f} cm")
print("answer: rotation error %.3f deg, translation error %.2f cm" % errors(fit.T_cam_lidar, T_ref))
std = np.asarray(result.stddev)
print("Gauss-Newton 1-sigma (noise only, a lower bound):", np.round(100 * std[:3], 2), "cm",
      np.round(np.degrees(std[3:]), 3), "deg")
print("trusted:", fit.trusted)
for check in fit.verdict.checks:
    print(f"  {check.name}: {'ok' if check.passed else 'FAILED'}: {check.message}")
""")

md("""
Every refinement carries a verdict. `fit.trusted` is true only when every check passed:
the solver gave an answer (`fit.status`, a `jaxfuse.Status` code); the answer fits the image significantly better than the start
(a z-score of the cost gain over a jackknife of image tiles); restarts 0.5° / 5 cm around
the answer come back within 0.2° / 3 cm from starts that fit worse; two whole refinements
from the start moved 1° / 5 cm land within 0.2° / 6 cm of the answer; the left, centre and
right two-thirds of the scene, refined alone, stay within 0.3° / 15 cm; and, when given
(`calib.Checks(prior=(deg, cm))`), the change stays within the drift the user expects.
`fit.reasons` holds the messages of the checks that failed; `jaxfuse calibrate` then exits
3 without writing its output.
""")

md("## Lidar points over the image, before and after")

code("""
def overlay(ax, T, title):
    p = frame.points @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    z = p[:, 2]; front = z > 1
    u = camera.fx * p[front, 0] / z[front] + camera.cx
    v = camera.fy * p[front, 1] / z[front] + camera.cy
    ok = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    ax.imshow(frame.image); ax.scatter(u[ok], v[ok], c=1 / z[front][ok], s=0.3, cmap="jet")
    ax.set_title(title); ax.axis("off")

fig, axes = plt.subplots(2, 1, figsize=(12, 7.5))
overlay(axes[0], T_start, "start: %.2f deg / %.1f cm from the given calibration" % errors(T_start, T_ref))
overlay(axes[1], fit.T_cam_lidar, "refined: %.2f deg / %.1f cm" % errors(fit.T_cam_lidar, T_ref))
plt.tight_layout(); plt.show()
""")

md("""
## Errors over seeds

A stereo refinement with its checks (four restarts, two whole refinements and three
windows) takes about 6 s on a 2-core CPU once compiled (about 26 s with compilation), so the
statistics here use the same frame's left image alone (the edge objective, about 3 s with
its checks once compiled); the
10-seed statistics of every rig, stereo included, come from `benchmarks/calib_eval.py`.
""")

code("""
import dataclasses
left = dataclasses.replace(frame, disparity=None, focal_baseline=None)  # no right image
errs, times, trusted = [], [], 0
for seed in range(4):
    t = time.perf_counter()
    r = calib.calibrate(perturb(T_ref, seed), [left], camera)
    times.append(time.perf_counter() - t)
    errs.append(errors(r.T_cam_lidar, T_ref))
    trusted += r.trusted
errs = np.array(errs)
print(f"{r.objective}, {len(errs)} seeds from 2 deg / 10 cm: {trusted} trusted")
print("rotation error deg: median %.3f worst %.3f" % (np.median(errs[:, 0]), errs[:, 0].max()))
print("translation error cm: median %.2f worst %.2f" % (np.median(errs[:, 1]), errs[:, 1].max()))
print("seconds per refinement with its checks: first %.1f (includes compilation), then median %.2f"
      % (times[0], np.median(times[1:])))
""")

md("""
The image-only objective (lidar depth and reflectance edges) brings the rotation back to
about 0.3°, and its translation minimum on this frame lies about 6-7 cm from the given
calibration (forward, lateral and height), short of what stereo gives: on a scene with few
edges near the camera, refine the rotation only (`--rotation-only`).
""")

md("""
## How far to trust the translation

The Gauss-Newton sigmas above count measurement noise; on real frames the translation
error is mostly bias that moves with the scene. The verdict's `windows` check measures
that part: the left, centre and right two-thirds of the scene, refined alone from the
answer, must land within 15 cm of it (its message gives each distance; `jaxfuse
calibrate --spread` prints the same as `calib.scene_spread`). It cannot see a bias the
whole frame shares: on this frame every objective puts the lidar 3-5 cm forward of the
given calibration (`benchmarks/calib_eval.md`).
""")

nb = nbf.v4.new_notebook()
nb["cells"] = cells
nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
nbf.write(nb, Path(__file__).with_name("03_calibration_refinement.ipynb"))

"""Write notebooks/04_sequences.ipynb (without outputs): ``python notebooks/make_04_sequences.py``."""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

CELLS = [
    ("md", """# Sequences: many frames, batched, sharded, resumable

A planar lidar + stereo rig records a sequence; each frame's stereo depth is corrected with
the lidar scan (`jaxfuse.planar.correct_depth`, one frame per call). `jaxfuse.batch` runs
it over the sequence:

* `pipeline` / `run_sequence`: a thread pool does the host work (rendering or reading,
  OpenCV SGBM) while the JAX stage corrects the previous batch;
* `sharded_map`: the batch is split over the devices (a 1-D mesh `"frames"`), each device
  runs its frames `chunk_size` at a time (one compiled `vmap` step per chunk);
* `RunFolder`: one result file per frame plus a manifest, so an interrupted run resumes.

Then: do the fitted error-curve coefficients follow a stereo bias that drifts over time?
And how does throughput depend on the chunk size?"""),
    ("code", """import os
import tempfile
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np

from jaxfuse import batch, sim
from jaxfuse.planar import correct_depth
from jaxfuse.stereo import compute_disparity, disparity_to_depth

print(jax.devices())"""),
    ("md", """## A synthetic sequence whose stereo bias drifts

12 frames along the simulator's trajectory (320x180 images to keep this quick). The right
camera's disparity offset drifts linearly from 0 to 1.5 px, as a rig warming up might.
A disparity offset δ makes stereo report `1/D = 1/Z + δ/(f·B)`; the robust model
`1/Z = α/D + β` undoes it exactly with `α = 1` and `β = −δ/(f·B)`, so `−β·f·B` is the
offset the fit has found, in pixels."""),
    ("code", """T = 12
rig = sim.Rig(stereo=sim.StereoCamera(width=320, height=180, focal=190.0), multibeam=None)
scene = sim.indoor_scene(0)
poses = sim.trajectory(T)
offsets = np.linspace(0.0, 1.5, T)  # injected disparity offset per frame (px)
camera = rig.stereo.camera
focal, baseline = float(rig.stereo.focal), float(rig.stereo.baseline)


def produce(index):
    \"\"\"Host stage of one frame: render it, SGBM stereo, the scan in the camera frame.\"\"\"
    frame = sim.render_frame(scene, poses[index], rig=rig, index=index,
                             errors=sim.Errors(disparity_offset_px=offsets[index]))
    disparity = compute_disparity(frame.left, frame.right)
    depth, _ = disparity_to_depth(disparity, focal=focal, baseline=frame.baseline)
    T_cam = frame.T_cam_planar
    scan = (frame.planar.points @ T_cam[:3, :3].T + T_cam[:3, 3]).astype(np.float32)
    return depth, scan, frame.planar.valid, frame.depth


def kernel(depth, scan, valid):
    result = correct_depth(depth, camera, scan, valid)
    return result.depth, result.model.coeffs, result.model.status


run = batch.sharded_map(kernel, chunk_size=2)


def median_error(depth, truth):
    ok = np.isfinite(depth) & np.isfinite(truth)
    return float(np.median(np.abs(depth[ok] - truth[ok])))


def consume(frames):
    \"\"\"JAX stage of one batch, then per-frame results to store.\"\"\"
    depth, scan, valid, truth = (np.stack(x) for x in zip(*frames))
    corrected, coeffs, status = run(depth, scan, valid)
    return [{"coeffs": coeffs[t], "status": status[t],
             "error_before": median_error(depth[t], truth[t]),
             "error_after": median_error(corrected[t], truth[t])} for t in range(len(frames))]


out = Path(tempfile.mkdtemp()) / "run"
config = {"frames": T, "offsets": offsets.tolist()}
folder = batch.RunFolder(out, config=config)
start = time.perf_counter()
computed = batch.run_sequence(folder, list(range(T)), produce=produce, consume=consume,
                              batch_size=4, workers=2)
print(f"{computed} frames in {time.perf_counter() - start:.1f} s (compile included) -> {out}")"""),
    ("md", """Run it again with `resume=True`: every frame is already in the manifest, nothing is
recomputed. (The CLI's `--resume` does the same.)"""),
    ("code", """again = batch.RunFolder(out, config=config, resume=True)
print("frames still to compute:", again.pending(range(T)))
results = [again.load(t) for t in range(T)]
coeffs = np.stack([r["coeffs"] for r in results])
status = np.array([int(r["status"]) for r in results])
found = -coeffs[:, 1] * focal * baseline
print("status per frame:", status.tolist())
print("injected offset (px):", [round(float(x), 2) for x in offsets])
print("found offset (px):   ", [round(float(x), 2) for x in found])"""),
    ("code", """fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
axes[0].plot(offsets, "k--", label="injected")
axes[0].plot(found, "o-", label="fitted −β·f·B")
axes[0].set(xlabel="frame", ylabel="disparity offset (px)", title="stereo bias over time")
axes[0].legend()
axes[1].plot(coeffs[:, 0], "o-")
axes[1].axhline(1.0, color="k", ls="--")
axes[1].set(xlabel="frame", ylabel="α", title="scale term (true: 1)")
axes[2].plot([r["error_before"] for r in results], "o-", label="SGBM")
axes[2].plot([r["error_after"] for r in results], "o-", label="corrected")
axes[2].set(xlabel="frame", ylabel="median |error| (m)", title="depth error vs ground truth")
axes[2].legend()
fig.tight_layout()"""),
    ("md", """## The real KITTI frame, with a drifting offset injected

The shared data holds one KITTI frame, so the "sequence" is that frame with its right
image shifted right by 0, 1, 2, 3 whole pixels (disparity offsets of 0, −1, −2, −3 px that
we control; whole pixels avoid resampling blur). The planar scan is the velodyne ring
nearest 0° elevation, mapped into the left camera. Here `β·f·B` should grow by one pixel
per frame on top of whatever the unshifted frame needs."""),
    ("code", """import cv2

from jaxfuse import PinholeCamera
from jaxfuse.io import load_kitti_frame

root = Path(os.environ.get("JAXFUSE_DATA", "../../shared/data")) / "kitti" / "training"
kitti = load_kitti_frame(root, "000000", need_right=True)
xyz = kitti.velodyne[:, :3]
elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
ring = min(np.unique(kitti.rings), key=lambda r: abs(np.median(elevation[kitti.rings == r])))
T_cam = kitti.calib.T_cam_velo()
scan = (xyz[kitti.rings == ring] @ T_cam[:3, :3].T + T_cam[:3, 3]).astype(np.float32)
h, w = kitti.left.shape[:2]
kitti_camera = PinholeCamera.from_matrix(kitti.calib.K, width=w, height=h)
kitti_focal, kitti_baseline = float(kitti.calib.K[0, 0]), kitti.calib.baseline
shifts = np.arange(4.0)


def produce_kitti(shift):
    right = cv2.warpAffine(kitti.right, np.float32([[1, 0, shift], [0, 1, 0]]), (w, h),
                           borderMode=cv2.BORDER_REPLICATE)
    depth, _ = disparity_to_depth(compute_disparity(kitti.left, right), focal=kitti_focal,
                                  baseline=kitti_baseline)
    return depth


run_kitti = batch.sharded_map(
    lambda d, s, v: correct_depth(d, kitti_camera, s, v).model.coeffs, chunk_size=2)
depths = np.stack(list(batch.prefetch(produce_kitti, shifts, workers=2)))
kitti_coeffs = run_kitti(depths, np.broadcast_to(scan, (len(shifts), *scan.shape)),
                         np.ones((len(shifts), len(scan)), bool))
print(f"ring {ring}: {len(scan)} points")
print("right image shifted by (px):", shifts.round(2).tolist())
fitted = kitti_coeffs[:, 1] * kitti_focal * kitti_baseline
print("fitted β·f·B (px):          ", [round(float(x), 2) for x in fitted])
print("change from frame 0 (px):   ", [round(float(x), 2) for x in fitted - fitted[0]])"""),
    ("md", """## Throughput against chunk size

The JAX stage alone on the synthetic frames above (host work done), 48 frames per
measurement (best of 3), against a Python loop over the jitted one-frame kernel.
`chunk_size` is how many frames one `vmap` step holds on each device (memory grows with
it; the sequence length does not matter); results are read step by step
(`runner.steps`), as the CLI writes them. Timings are from whatever machine runs this
notebook, including everything else it is doing; the benchmark
`benchmarks/batch_speed.py` measures properly."""),
    ("code", """frames = [produce(t) for t in range(4)]
depth, scan_t, valid_t, _ = (np.stack(x) for x in zip(*frames))
N = 48
cycle = np.arange(N) % len(frames)
stack = (depth[cycle], scan_t[cycle], valid_t[cycle])


def best_rate(step, repeats=3):
    # frames/s of the fastest of `repeats` runs of step() over the N frames
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return N / min(times)


single = jax.jit(kernel)
jax.block_until_ready(single(depth[0], scan_t[0], valid_t[0]))  # compile
loop_fps = best_rate(lambda: [jax.block_until_ready(single(*(x[t] for x in stack)))
                              for t in range(N)])
chunk_sizes, rates = [1, 4, 16], []
for chunk in chunk_sizes:
    runner = batch.sharded_map(kernel, chunk_size=chunk)
    runner(*stack)  # compile
    rates.append(best_rate(lambda: sum(1 for _ in runner.steps(*stack))))
print(f"loop: {loop_fps:.1f} frames/s")
for chunk, rate in zip(chunk_sizes, rates):
    print(f"chunk_size {chunk:2d}: {rate:.1f} frames/s ({rate / loop_fps:.1f}x the loop)")"""),
    ("code", """fig, ax = plt.subplots(figsize=(5, 3.2))
ax.plot(chunk_sizes, rates, "o-", label="sharded_map")
ax.axhline(loop_fps, color="k", ls="--", label="Python loop, jitted kernel")
ax.set(xscale="log", xlabel="chunk_size (frames per vmap step)", ylabel="frames/s",
       title=f"JAX stage, {len(jax.devices())} device(s)")
ax.legend()
fig.tight_layout()"""),
]


def build() -> nbformat.NotebookNode:
    cells = [new_markdown_cell(src) if kind == "md" else new_code_cell(src)
             for kind, src in CELLS]
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    return nb


if __name__ == "__main__":
    path = Path(__file__).with_name("04_sequences.ipynb")
    nbformat.write(build(), path)
    print(f"wrote {path}")

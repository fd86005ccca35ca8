"""Speed: points -> range image (16 x 2048) -> upsample xK with the filter -> points.

One process, side by side, on the shared KITTI scan reduced to 16 rings (every 4th):
jaxfuse under one ``jax.jit`` (compile time reported separately), the same steps in
vectorised numpy (``reference/range_image_numpy.py``), and a ``jax.vmap``-ed batch.

The batch is timed twice: ``fresh`` (the plain call, new output arrays each call) and
``reuse`` (the previous call's outputs donated back, ``donate_argnums`` with
``keep_unused=True``, so XLA writes into the same memory). On Linux/glibc an array
above 32 MiB (glibc's largest mmap threshold) is mapped fresh from the kernel on every
call and page-faulted while written (about one fault per 4 KiB); ``faults`` is the
minor page faults per call. At x20 one frame's points are 7.4 MB, so batches of 5 and
more pay this; the kernels themselves batch well (see ``reuse``). After the first
pass the script calls :func:`jaxfuse.batch.keep_host_buffers` and times the plain
batched call again as ``kept``: no donation, the
allocator keeps the freed pages instead.

    python benchmarks/range_speed.py [--data ../shared/data] [--repeat 30] [--batch 2,4,8]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jaxfuse.range_image as ri  # noqa: E402
from reference import range_image_numpy as nref  # noqa: E402
from jaxfuse.batch import keep_host_buffers  # noqa: E402
from jaxfuse.io import read_velodyne_bin, recover_rings  # noqa: E402

ROWS, COLS = 16, 2048


def _time(fn, repeat):
    best = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best.append(time.perf_counter() - t)
    return float(np.median(best))


def _time_batch(fn, args, repeat):
    """Median seconds per call and minor page faults per call."""
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t = _time(lambda: jax.block_until_ready(fn(*args)), repeat)
    return t, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / repeat


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path,
                    default=Path(os.environ.get("JAXFUSE_DATA", "../shared/data")))
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--batch", default="2,4,8", help="vmapped batch sizes, comma-separated")
    ap.add_argument("--method", default="paper", choices=("paper", "robust"))
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args(argv)

    scan = read_velodyne_bin(args.data / "kitti/training/velodyne/000000.bin")
    ring64 = recover_rings(scan)
    keep = ring64 % 4 == 0
    xyz = np.ascontiguousarray(scan[keep, :3])
    ring, rows = ri.sort_rings(xyz, ring64[keep])
    assert rows == ROWS
    print(f"# KITTI 000000 reduced to {rows} rings: {len(xyz)} points; image {ROWS}x{COLS}; "
          f"method={args.method}, max_std=1.0; device {jax.devices()[0].platform}, "
          f"{os.cpu_count()} CPUs; median of {args.repeat}")
    results, batched = [], []
    for k in (5, 10, 20):
        def pipeline(p, r, k=k):
            image = ri.from_points(p, ring=r, rows=ROWS, cols=COLS)
            dense = ri.upsample(image, factor=k, max_std=1.0, method=args.method)
            return ri.to_points(dense)

        f = jax.jit(pipeline)
        t0 = time.perf_counter()
        jax.block_until_ready(f(xyz, ring))
        compile_s = time.perf_counter() - t0
        t_jax = _time(lambda: jax.block_until_ready(f(xyz, ring)), args.repeat)

        up = nref.upsample_paper if args.method == "paper" else nref.upsample_robust

        def numpy_pipeline():
            return nref.to_points(up(nref.from_points(xyz, ring, ROWS, COLS), k, 1.0))

        t_np = _time(numpy_pipeline, max(3, args.repeat // 3))
        pts_np, mask_np = numpy_pipeline()
        pts_jx, mask_jx = (np.asarray(a) for a in f(xyz, ring))
        agree = float((mask_np == mask_jx).mean())

        rng = np.random.default_rng(0)
        batch = {}
        fb = jax.jit(jax.vmap(pipeline))
        fb_reuse = jax.jit(lambda p, r, out_p, out_m: jax.vmap(pipeline)(p, r),
                           donate_argnums=(2, 3), keep_unused=True)
        for b in (int(x) for x in args.batch.split(",")):
            P = jax.device_put(np.stack([xyz + rng.normal(0, 0.005, xyz.shape).astype(
                np.float32) for _ in range(b)]))
            R = jax.device_put(np.ascontiguousarray(np.broadcast_to(ring, (b, len(ring)))))
            n = max(5, args.repeat // 3)
            jax.block_until_ready(fb(P, R))
            t_fresh, faults = _time_batch(fb, (P, R), n)
            state = [fb(P, R)]

            def reuse():
                state[0] = fb_reuse(P, R, *state[0])
                return state[0]

            reuse()
            t_reuse, faults_reuse = _time_batch(reuse, (), n)
            out_mb = sum(a.nbytes for a in state[0]) / 1e6
            batched.append((batch, b, fb, P, R))
            batch[b] = {"fresh_ms_per_frame": 1e3 * t_fresh / b, "faults_per_call": faults,
                        "reuse_ms_per_frame": 1e3 * t_reuse / b,
                        "reuse_faults_per_call": faults_reuse, "output_mb": out_mb}
        row = {"factor": k, "rows_out": (ROWS - 1) * k + 1, "points_out": int(mask_jx.sum()),
               "jax_ms": 1e3 * t_jax, "jax_fps": 1 / t_jax, "compile_s": compile_s,
               "numpy_ms": 1e3 * t_np, "speedup_vs_numpy": t_np / t_jax,
               "vmap": batch, "mask_agreement_with_numpy": agree}
        results.append(row)
        print(f"x{k:<3d} rows {row['rows_out']:4d}  jax {row['jax_ms']:6.2f} ms "
              f"({row['jax_fps']:6.1f} fps, compile {compile_s:4.1f} s)  numpy "
              f"{row['numpy_ms']:6.2f} ms  numpy/jax {row['speedup_vs_numpy']:5.2f}x  "
              f"mask agreement {agree:.4f}")

    kept = keep_host_buffers()
    for batch, b, fb, P, R in batched:
        t_kept, faults_kept = _time_batch(fb, (P, R), max(5, args.repeat // 3))
        batch[b].update(kept_ms_per_frame=1e3 * t_kept / b, kept_faults_per_call=faults_kept)
    print(f"# vmap ms/frame (faults/call): fresh = plain call; reuse = outputs donated back; "
          f"kept = plain call after keep_host_buffers() ({'applied' if kept else 'not glibc'})")
    for row in results:
        for b, v in row["vmap"].items():
            print(f"x{row['factor']:<3d} vmap B={b}: output {v['output_mb']:5.1f} MB/call  "
                  f"fresh {v['fresh_ms_per_frame']:5.2f} ({v['faults_per_call']:6.0f})  "
                  f"reuse {v['reuse_ms_per_frame']:5.2f} ({v['reuse_faults_per_call']:4.0f})  "
                  f"kept {v['kept_ms_per_frame']:5.2f} ({v['kept_faults_per_call']:4.0f})")
    if args.json:
        from jaxfuse._atomic import write_json
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())

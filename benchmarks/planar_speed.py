"""Speed of the planar correction alone (stereo matching excluded), one process.

On the real KITTI frame with its planar ring: jitted ``jaxfuse.planar.correct_depth``
against the vectorized numpy implementation of the same steps
(``reference/planar_numpy.py``), for both methods; then a ``jax.vmap`` batch of
frames. Compile time is reported separately; times are medians over repeats (200 by
default: a sub-millisecond call needs that many for a stable median on a shared CPU).

    python benchmarks/planar_speed.py [--root ../shared/data/kitti/training]
        [--batch 32] [--repeats 200]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from reference import planar_numpy as ref  # noqa: E402
from jaxfuse import PinholeCamera  # noqa: E402
from jaxfuse.io import kitti_planar_inputs  # noqa: E402
from jaxfuse.planar import correct_depth  # noqa: E402


def median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main(argv=None) -> int:
    default_root = Path(os.environ.get("JAXFUSE_DATA", REPO.parent / "shared" / "data"))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=default_root / "kitti" / "training")
    p.add_argument("--frame", default="000000")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--repeats", type=int, default=200)
    args = p.parse_args(argv)

    inp = kitti_planar_inputs(args.root, args.frame, baseline_scale=0.95)
    h, w = inp.depth.shape
    camera = PinholeCamera.from_matrix(inp.K, width=w, height=h)
    cam = (inp.K[0, 0], inp.K[1, 1], inp.K[0, 2], inp.K[1, 2])
    valid = np.ones(len(inp.scan_cam), bool)
    depth, scan = jnp.asarray(inp.depth), jnp.asarray(inp.scan_cam)
    print(f"frame {args.frame}: depth {w}x{h}, scan ring {inp.ring} with {len(scan)} points; "
          f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} (shared machine: times are pessimistic)")

    for method in ("robust", "paper"):
        t_np = median_time(lambda: ref.correct_depth(inp.depth, cam, inp.scan_cam, valid,
                                                     method=method), args.repeats)
        fn = jax.jit(lambda d, s, v, m=method: correct_depth(d, camera, s, v, method=m).depth)
        start = time.perf_counter()
        fn(depth, scan, valid).block_until_ready()
        compile_s = time.perf_counter() - start
        t_jax = median_time(lambda: fn(depth, scan, valid).block_until_ready(), args.repeats)
        print(f"{method:6s}: numpy {1e3 * t_np:7.2f} ms   jax jit {1e3 * t_jax:6.2f} ms   "
              f"speed-up {t_np / t_jax:5.1f}x   (compile {compile_s:.2f} s)")

    b = args.batch
    rng = np.random.default_rng(0)
    # a batch of distinct frames: the real frame with per-frame disparity offsets
    fb = inp.K[0, 0] * inp.baseline
    offsets = rng.uniform(-1, 1, b).astype(np.float32)
    depths = jnp.asarray(fb / (fb / inp.depth[None] + offsets[:, None, None]))
    scans = jnp.broadcast_to(scan, (b,) + scan.shape)
    valids = jnp.ones((b, len(scan)), bool)
    batched = jax.jit(jax.vmap(lambda d, s, v: correct_depth(d, camera, s, v).depth))
    start = time.perf_counter()
    batched(depths, scans, valids).block_until_ready()
    compile_s = time.perf_counter() - start
    t_batch = median_time(lambda: batched(depths, scans, valids).block_until_ready(),
                          max(3, args.repeats // 5))
    print(f"robust vmap batch of {b}: {1e3 * t_batch:.1f} ms = {b / t_batch:.0f} frames/s "
          f"(compile {compile_s:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

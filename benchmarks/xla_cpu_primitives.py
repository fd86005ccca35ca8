"""Speed of two primitives on XLA's CPU backend, on a scan's worth of points.

One process, each under its own ``jax.jit``, on the shared KITTI 64-beam scan tiled to
131072 points (float32):

- ``atan2``: ``jnp.arctan2`` against ``jaxfuse.geometry``'s polynomial arctangent (the
  one ``azimuth`` and ``elevation`` use), with the largest difference between them;
- ``sum over xyz``: ``jnp.sum(p * p, axis=-1)`` over the short last axis against
  ``jaxfuse._fusion.sum_small_axis`` (elementwise adds).

    python benchmarks/xla_cpu_primitives.py [--data ../shared/data] [--repeat 200]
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

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxfuse import geometry  # noqa: E402
from jaxfuse._fusion import sum_small_axis  # noqa: E402
from jaxfuse.io import read_velodyne_bin  # noqa: E402

N = 131072


def _median_ms(f, x, repeat):
    jax.block_until_ready(f(x))
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(f(x))
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path,
                    default=Path(os.environ.get("JAXFUSE_DATA", "../shared/data")))
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args(argv)
    scan = read_velodyne_bin(args.data / "kitti/training/velodyne/000000.bin")[:, :3]
    p = jax.device_put(np.resize(scan, (N, 3)).astype(np.float32))
    print(f"# {N} points of KITTI 000000 (float32); device {jax.devices()[0].platform}, "
          f"{os.cpu_count()} CPUs; median of {args.repeat} calls, ms")
    pairs = {
        "atan2": (jax.jit(lambda q: jnp.arctan2(q[:, 1], q[:, 0])),
                  jax.jit(lambda q: geometry.azimuth(q))),
        "sum over xyz": (jax.jit(lambda q: jnp.sum(q * q, axis=-1)),
                         jax.jit(lambda q: sum_small_axis(q * q))),
    }
    for name, (xla, ours) in pairs.items():
        t_xla, t_ours = _median_ms(xla, p, args.repeat), _median_ms(ours, p, args.repeat)
        a, b = np.asarray(xla(p), np.float64), np.asarray(ours(p), np.float64)
        diff = float((np.abs(a - b) / np.maximum(np.abs(a), 1.0)).max())
        print(f"{name:13s} XLA {t_xla:6.3f}  ours {t_ours:6.3f}  ratio {t_xla / t_ours:5.1f}x  "
              f"max difference {diff:.1e} (relative above 1)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Run by tests/test_batch.py in a subprocess with two forced CPU devices (XLA flags
must be set before JAX starts). Saves the one-frame-at-a-time, chunked and sharded
results of a real kernel to the .npz named on the command line."""

import sys

import jax
import numpy as np

from jaxfuse.batch import map_chunked, pad_points, sharded_map
from jaxfuse.geometry import PinholeCamera, project

CAMERA = PinholeCamera(fx=721.5, fy=721.5, cx=609.6, cy=172.9, width=1242, height=375)


def kernel(points, mask):
    """Project a padded scan; padding rows come back invalid."""
    proj = project(points, CAMERA)
    return {"uv": proj.uv, "depth": proj.depth, "valid": proj.valid & mask}


def sequence():
    """7 padded scans (odd, so two devices need a padding frame): values, mask."""
    rng = np.random.default_rng(3)
    scans = [(rng.normal(size=(int(n), 3)) * [8, 2, 8] + [0, 0, 12]).astype(np.float32)
             for n in rng.integers(40, 200, size=7)]
    padded = pad_points(scans, multiple=64)
    return padded.values, padded.mask


def main(out_path):
    values, mask = sequence()
    single = jax.jit(kernel)
    loop = [single(values[t], mask[t]) for t in range(len(values))]
    loop = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *loop)
    chunked = jax.jit(lambda p, m: map_chunked(kernel, p, m, chunk_size=3))(
        values, mask)
    sharded = sharded_map(kernel, chunk_size=2)(values, mask)
    short = sharded_map(kernel, chunk_size=3)(values[:5], mask[:5])
    one = sharded_map(kernel, chunk_size=1)(values, mask)
    steps = list(sharded_map(kernel, chunk_size=2).steps(values, mask))
    arrays = {"devices": np.array(len(jax.devices())),
              "step_sizes": np.array([len(step["valid"]) for step in steps])}
    stepped = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *steps)
    for name, tree in {"loop": loop, "chunked": chunked, "sharded": sharded,
                       "short": short, "one": one, "stepped": stepped}.items():
        for key, value in tree.items():
            arrays[f"{name}_{key}"] = np.asarray(value)
    np.savez(out_path, **arrays)


if __name__ == "__main__":
    main(sys.argv[1])

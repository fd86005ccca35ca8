"""Shard the frame axis of a sequence over devices with ``jax.sharding``.

One machine
    ``sharded_map(kernel, chunk_size=8)(frames)`` splits the frames over every local
    device (a 1-D mesh with axis ``"frames"``), and each device runs its share in
    chunks with :func:`map_chunked`. On CPU, test with two devices by setting
    ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` before JAX starts.

Many machines (multi-host JAX)
    Start one process per host and call ``jax.distributed.initialize()`` first (on
    a cluster manager such as SLURM it finds its peers by itself; elsewhere pass
    ``coordinator_address="host0:1234", num_processes=P, process_id=i``). Then
    ``jax.devices()`` lists every device of every host, the mesh spans them all, and
    the same ``sharded_map`` call runs unchanged. The inputs each process passes
    are *its own* frames (e.g. frames ``i::P`` or a contiguous block): they become
    its slice of one global array via ``jax.make_array_from_process_local_data``,
    and each process gets back the results of the frames it passed. Every process
    must pass the same number of frames (pad the last share by repeating a frame).
    No collective is needed, since frames are independent.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._chunked import frame_count, map_chunked, pad_frames_to

__all__ = ["FRAMES", "frame_mesh", "sharded_map"]

FRAMES = "frames"
"""Name of the mesh axis that frames are split over."""


def frame_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``"frames"`` over ``devices`` (default: every device, all hosts)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("no devices given: pass a non-empty list (e.g. jax.devices()[:2])")
    return Mesh(np.array(devices), (FRAMES,))


def _local_devices(mesh: Mesh) -> int:
    return sum(d.process_index == jax.process_index() for d in mesh.devices.flat)


def sharded_map(fn, *, chunk_size: int, mesh: Mesh | None = None, pad_to: int | None = None):
    """Return ``run(*args)``: ``jax.vmap(fn)(*args)`` with frames split over ``mesh``.

    ``fn`` is a pure one-frame kernel (pytrees in and out); every array leaf of
    ``args`` has the frame axis first. The frame count is padded (by repeating the
    last frame) to a multiple of this process's device count and the padding is
    cut from the result, so any count works. Each device processes its frames
    ``chunk_size`` at a time, so memory per device follows ``chunk_size``.
    Results come back as numpy arrays, the frames this process passed, in order.
    Build ``run`` once and call it per batch: it compiles once per input shape;
    ``pad_to`` pads shorter calls (the last batch of a sequence) up to that many
    frames, so they reuse the same compiled shape.
    """
    mesh = frame_mesh() if mesh is None else mesh
    if mesh.axis_names != (FRAMES,):
        raise ValueError(f"mesh must be 1-D with axis {FRAMES!r}, got axes {mesh.axis_names}; "
                         "build it with jaxfuse.batch.frame_mesh")
    sharding = NamedSharding(mesh, PartitionSpec(FRAMES))
    local_devices = _local_devices(mesh)
    if local_devices == 0:
        raise ValueError("the mesh has no device of this process; include jax.local_devices()")

    def per_device(*shard):
        return map_chunked(fn, *shard, chunk_size=chunk_size)

    # check_vma=False: kernels are written for one frame and may start a loop carry
    # from a constant (lax.fori_loop); under the varying-axis check that would be a
    # type error. Frames never communicate, so there is nothing for it to check.
    compiled = jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=PartitionSpec(FRAMES),
                                     out_specs=PartitionSpec(FRAMES), check_vma=False))

    def run(*args):
        n = frame_count(*args)
        length = max(n, pad_to or 0)
        padded = pad_frames_to(jax.tree_util.tree_map(np.asarray, args),
                               -(-length // local_devices) * local_devices)
        global_args = jax.tree_util.tree_map(lambda leaf: _to_global(leaf, sharding), padded)
        out = compiled(*global_args)
        return jax.tree_util.tree_map(lambda leaf: _process_local(leaf)[:n], out)

    return run


def _to_global(local: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """This process's frames as its part of one frame-sharded global array."""
    if jax.process_count() == 1:  # about 4x faster than the general path on CPU
        return jax.device_put(local, sharding)
    return jax.make_array_from_process_local_data(sharding, np.asarray(local))


def _process_local(array: jax.Array) -> np.ndarray:
    """This process's frames of a frame-sharded global array, in order, as numpy."""
    if jax.process_count() == 1:
        return np.asarray(array)
    shards = sorted(array.addressable_shards, key=lambda s: s.index[0].start or 0)
    seen, parts = set(), []
    for shard in shards:
        start = shard.index[0].start or 0
        if start not in seen:  # replicated copies on several local devices: keep one
            seen.add(start)
            parts.append(np.asarray(shard.data))
    return np.concatenate(parts, axis=0)

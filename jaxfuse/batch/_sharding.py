"""Shard the frame axis of a sequence over devices with ``jax.sharding``.

One machine
    ``sharded_map(kernel, chunk_size=8)(frames)`` splits the frames over every local
    device (a 1-D mesh with axis ``"frames"``), and each device runs its share
    ``chunk_size`` frames at a time. On CPU, test with two devices by setting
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

from ._chunked import check_chunk_size, frame_count, pad_frames_to

__all__ = ["FRAMES", "ShardedMap", "frame_mesh", "sharded_map"]

FRAMES = "frames"
"""Name of the mesh axis that frames are split over."""


def frame_mesh(*, devices=None) -> Mesh:
    """A 1-D mesh named ``"frames"`` over ``devices`` (default: every device, all hosts)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("no devices given: pass a non-empty list (e.g. jax.devices()[:2])")
    return Mesh(np.array(devices), (FRAMES,))


def _local_devices(mesh: Mesh) -> int:
    return sum(d.process_index == jax.process_index() for d in mesh.devices.flat)


def sharded_map(fn, *, chunk_size: int, mesh: Mesh | None = None) -> "ShardedMap":
    """Return ``run(*args)``: ``jax.vmap(fn)(*args)`` with frames split over ``mesh``.

    ``fn`` is a pure one-frame kernel (pytrees in and out); every array leaf of
    ``args`` has the frame axis first. ``run`` walks the frames in steps of
    ``chunk_size`` frames per device: each step is one compiled program, ``vmap``
    over ``chunk_size`` frames on every device at once, and each step is dispatched
    before the results of the one before are read, so the devices do not wait on the
    host. Memory per device follows ``chunk_size``; the call's results come back
    stacked, as numpy arrays, the frames this process passed, in order.

    The last step is padded (by repeating the last frame) and the padding is cut
    from the result, so any frame count works. Build ``run`` once (a
    :class:`ShardedMap`) and call it per batch: it compiles once, for the step's
    shape, whatever the number of frames per call.

    Why steps on the host rather than one program with a loop inside
    (:func:`map_chunked`): on XLA:CPU a large per-frame result written into the
    stacked output from inside a loop costs about as much as the kernel itself
    (x10 upsampling, paper method: 5.8 against 2.4 ms a frame), while a step's own
    outputs are written where they are computed.
    """
    chunk_size = check_chunk_size(chunk_size)
    mesh = frame_mesh() if mesh is None else mesh
    if mesh.axis_names != (FRAMES,):
        raise ValueError(f"mesh must be 1-D with axis {FRAMES!r}, got axes {mesh.axis_names}; "
                         "build it with jaxfuse.batch.frame_mesh")
    sharding = NamedSharding(mesh, PartitionSpec(FRAMES))
    local_devices = _local_devices(mesh)
    if local_devices == 0:
        raise ValueError("the mesh has no device of this process; include jax.local_devices()")
    step_frames = chunk_size * local_devices

    # check_vma=False: kernels are written for one frame and may start a loop carry
    # from a constant (lax.fori_loop); under the varying-axis check that would be a
    # type error. Frames never communicate, so there is nothing for it to check.
    step = jax.jit(jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=PartitionSpec(FRAMES),
                                 out_specs=PartitionSpec(FRAMES), check_vma=False),
                   in_shardings=sharding, out_shardings=sharding)

    return ShardedMap(step, sharding=sharding, step_frames=step_frames)


class ShardedMap:
    """A one-frame kernel mapped over frame-sharded steps; made by :func:`sharded_map`.

    ``run(*args)`` returns every frame's results stacked; ``run.steps(*args)``
    yields them one step at a time (at most ``chunk_size`` frames per local device
    each, in order, padding cut), which saves the copy into one stacked array: for
    large per-frame results (upsampled clouds) that copy costs a noticeable part of
    the kernel's own time on a CPU.
    """

    def __init__(self, step, *, sharding: NamedSharding, step_frames: int):
        self._step, self._sharding, self.step_frames = step, sharding, step_frames

    def steps(self, *args):
        """Yield each step's results (numpy pytrees, frame axis first) in frame order.

        The next step is dispatched before a step's results are handed over, so the
        devices work while the caller stores them; no more than that is queued: on a
        CPU, steps queued all at once ran about 1.3x slower than one at a time (their
        outputs could no longer reuse the memory of the step before).
        """
        n = frame_count(*args)
        size = self.step_frames
        args = jax.tree_util.tree_map(np.asarray, args)

        def dispatch(start):  # only a short last step is padded (a copy of that step)
            block = pad_frames_to(
                jax.tree_util.tree_map(lambda leaf: leaf[start:start + size], args), size)
            return self._step(*jax.tree_util.tree_map(
                lambda leaf: _to_global(leaf, self._sharding), block))

        pending = dispatch(0)
        for start in range(0, n, size):
            out, pending = pending, dispatch(start + size) if start + size < n else None
            keep = min(size, n - start)
            yield jax.tree_util.tree_map(lambda leaf: _process_local(leaf)[:keep], out)

    def __call__(self, *args):
        """Every frame's results, stacked (numpy pytrees, frame axis first)."""
        parts = list(self.steps(*args))
        if len(parts) == 1:
            return parts[0]
        return jax.tree_util.tree_map(lambda *leaves: np.concatenate(leaves), *parts)


def _to_global(local: np.ndarray, sharding: NamedSharding):
    """This process's frames as its part of one frame-sharded global array. With one
    process, the numpy array itself: ``jit`` places it by its input sharding, where
    ``jax.device_put`` cost 0.1-0.25 ms per leaf and step on a 2-core CPU (a planar
    correction takes about 0.7 ms)."""
    if jax.process_count() == 1:
        return local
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

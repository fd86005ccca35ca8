"""Whole sequences: padding ragged frames, chunked vmap, device sharding, pipelining,
and resumable output folders written by a pool of writer threads (``.npz``, PCD, PLY or
a KITTI velodyne ``.bin``).

Kernels in jaxfuse take one frame; this module runs them over many::

    padded = pad_points(scans)                         # (T, C, 3) + (T, C) mask
    run = sharded_map(kernel, chunk_size=16)           # all local devices
    out = run(padded.values, padded.mask)              # numpy, frames in order
    for part in run.steps(padded.values, padded.mask):  # or step by step (no copy)
        ...

See :mod:`jaxfuse.batch._sharding` for running the same code on many hosts, and
:func:`keep_host_buffers` for large batched outputs on Linux, :func:`limit_malloc_arenas`
for a process that runs sequences from several threads.
"""

from ._chunked import map_chunked as map_chunked
from .._host_memory import keep_host_buffers as keep_host_buffers
from .._host_memory import limit_malloc_arenas as limit_malloc_arenas
from ._padding import Padded as Padded
from ._padding import choose_capacity as choose_capacity
from ._padding import pad_points as pad_points
from ._pipeline import FrameError as FrameError
from ._pipeline import pipeline as pipeline
from ._pipeline import prefetch as prefetch
from ._output import BinOutput as BinOutput
from ._output import NpzOutput as NpzOutput
from ._output import PcdOutput as PcdOutput
from ._output import PlyOutput as PlyOutput
from ._output import output_format as output_format
from ._resume import FrameWriter as FrameWriter
from ._resume import RunFolder as RunFolder
from ._resume import run_sequence as run_sequence
from ._sharding import FRAMES as FRAMES
from ._sharding import ShardedMap as ShardedMap
from ._sharding import frame_mesh as frame_mesh
from ._sharding import sharded_map as sharded_map

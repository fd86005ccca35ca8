"""Map a one-frame kernel over a sequence in fixed-size chunks.

``vmap`` over a whole sequence materialises every intermediate for every frame at
once; ``lax.map`` over chunks of ``vmap`` keeps only one chunk's intermediates
alive, so peak memory follows ``chunk_size``, not the sequence length.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["check_chunk_size", "frame_count", "map_chunked", "pad_frames_to"]


def frame_count(*args) -> int:
    """The common leading (frame) axis length of every array leaf in ``args``."""
    lengths = {jnp.shape(leaf)[0] if jnp.ndim(leaf) else None
               for leaf in jax.tree_util.tree_leaves(args)}
    if not lengths:
        raise ValueError("no arrays given: pass per-frame inputs stacked on a leading axis")
    if None in lengths or len(lengths) != 1:
        raise ValueError(f"every input leaf needs the same leading frame axis; got lengths "
                         f"{sorted(map(str, lengths))}")
    n = lengths.pop()
    if n == 0:
        raise ValueError("no frames: the inputs' leading frame axis has length 0")
    return n


def check_chunk_size(chunk_size) -> int:
    """``chunk_size`` as an int, or a ValueError if it is below 1 or not whole."""
    if isinstance(chunk_size, bool) or int(chunk_size) != chunk_size:
        raise ValueError(f"chunk_size must be a whole number of frames, got {chunk_size!r}")
    chunk_size = int(chunk_size)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    return chunk_size


def pad_frames_to(tree, length: int):
    """Pad every leaf's leading axis to ``length`` by repeating its last frame.

    Repeating a real frame (rather than zeros) keeps padded frames valid input, so a
    kernel never sees a degenerate frame (and never produces NaN in its gradients).
    """
    def pad(leaf):
        missing = length - leaf.shape[0]
        if missing == 0:
            return leaf
        xp = np if isinstance(leaf, np.ndarray) else jnp  # numpy stays on the host
        tail = xp.broadcast_to(leaf[-1:], (missing, *leaf.shape[1:]))
        return xp.concatenate([leaf, tail], axis=0)

    return jax.tree_util.tree_map(pad, tree)


def map_chunked(fn, *args, chunk_size: int):
    """``jax.vmap(fn)(*args)``, computed ``chunk_size`` frames at a time.

    ``fn`` is a pure one-frame kernel taking and returning pytrees; every array leaf
    of ``args`` has the frame axis first (length ``T``). Bind per-sequence constants
    (a camera, a calibration) with a closure or ``functools.partial``. ``T`` need
    not divide by ``chunk_size``: the last chunk is moved back to end at frame ``T``
    and recomputes a few frames of the one before (same inputs, same results).

    Memory: a loop over chunks reads each chunk straight from the inputs and writes
    its results in place into the output, so besides the inputs and outputs
    themselves only one chunk's intermediates are alive; nothing is copied per
    sequence. ``chunk_size=1`` runs the kernel unbatched, frame after frame, in one
    program. Traceable: use it inside ``jit`` or ``grad`` (a loss over a sequence).
    To run a kernel over a recorded sequence, prefer :func:`sharded_map`: on XLA:CPU
    writing large per-frame results from inside this loop costs about as much as
    the kernel itself (x10 upsampling, paper method, 32 frames: 5.8 against 2.4 ms
    a frame).
    """
    chunk_size = check_chunk_size(chunk_size)
    n = frame_count(*args)
    chunk = min(chunk_size, n)
    starts = jnp.asarray([min(i * chunk, n - chunk) for i in range(-(-n // chunk))], jnp.int32)

    def step(start):
        if chunk == 1:  # the kernel as written, no batch dimension
            frame = jax.tree_util.tree_map(
                lambda leaf: jax.lax.dynamic_index_in_dim(leaf, start, 0, keepdims=False), args)
            return jax.tree_util.tree_map(lambda r: r[None], fn(*frame))
        block = jax.tree_util.tree_map(
            lambda leaf: jax.lax.dynamic_slice_in_dim(leaf, start, chunk, 0), args)
        return jax.vmap(fn)(*block)

    shapes = jax.eval_shape(step, starts[0])
    out = jax.tree_util.tree_map(lambda s: jnp.zeros((n, *s.shape[1:]), s.dtype), shapes)

    def body(i, out):
        start = starts[i]
        return jax.tree_util.tree_map(
            lambda o, r: jax.lax.dynamic_update_slice_in_dim(o, r, start, 0), out, step(start))

    return jax.lax.fori_loop(0, len(starts), body, out)

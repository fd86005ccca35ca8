"""Shaping what XLA's CPU backend emits: an intermediate computed once instead of inside
every consumer, a sum over a short axis that vectorises."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["materialize", "sum_small_axis"]


def materialize(tree):
    """Each array of ``tree`` unchanged, but computed once into memory.

    XLA's CPU fusion copies cheap elementwise producers into each consumer, however
    many times that consumer reads each element: an image of 64 rings feeding ten new
    rows per ring gap is then recomputed ten times per output pixel, and
    ``jax.lax.optimization_barrier`` does not stop it (XLA removes barriers before
    fusing). A gather is not copied into its consumers, so each array is passed
    through an identity gather along its first axis, which also holds under ``vmap``
    and keeps gradients (a scatter-add back). Values are bit-for-bit the same.
    """
    def one(x):
        x = jnp.asarray(x)
        if x.ndim == 0:
            return x
        index = jnp.arange(x.shape[0], dtype=jnp.int32)
        return jnp.take(x, index, axis=0, unique_indices=True, indices_are_sorted=True,
                        mode="clip")
    return jax.tree_util.tree_map(one, tree)


def sum_small_axis(x: jax.Array, *, axis: int = -1) -> jax.Array:
    """``jnp.sum(x, axis=axis)``, written as elementwise adds when the axis holds 1 to 4
    entries (the x, y, z of points): XLA's CPU reduction over a short minor axis runs
    element by element, several times slower than the adds on a scan's 10^5 points (see
    ``benchmarks/range_speed.md``). Same values up to the order of the additions."""
    k = x.shape[axis]
    if not 1 <= k <= 4:
        return jnp.sum(x, axis=axis)
    total = jnp.take(x, 0, axis=axis)
    for i in range(1, k):
        total = total + jnp.take(x, i, axis=axis)
    return total

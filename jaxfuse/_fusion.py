"""Keep XLA from recomputing a cheap intermediate inside every consumer."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["materialize"]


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

"""The checks every kernel test makes, written once: jit against eager, vmap against a
loop, gradients against central finite differences."""

from __future__ import annotations

import jax
import numpy as np


def assert_trees_close(actual, expected, *, rtol: float = 1e-5, atol: float = 0.0) -> None:
    """Leaf by leaf: boolean and integer leaves equal, floating ones within tolerance."""
    a_leaves, a_tree = jax.tree_util.tree_flatten(actual)
    e_leaves, e_tree = jax.tree_util.tree_flatten(expected)
    assert a_tree == e_tree, (a_tree, e_tree)
    for a, e in zip(a_leaves, e_leaves):
        a, e = np.asarray(a), np.asarray(e)
        if np.issubdtype(e.dtype, np.floating):
            np.testing.assert_allclose(a, e, rtol=rtol, atol=atol)
        else:
            np.testing.assert_array_equal(a, e)


def assert_jit_matches_eager(fn, *args, rtol: float = 1e-5, atol: float = 0.0):
    """``fn(*args)`` under ``jax.jit`` against the same call eagerly; returns the eager
    result. Bind ``fn``'s static options before (a lambda or ``functools.partial``)."""
    eager = fn(*args)
    assert_trees_close(jax.jit(fn)(*args), eager, rtol=rtol, atol=atol)
    return eager


def assert_vmap_matches_loop(fn, *batched, rtol: float = 1e-5, atol: float = 0.0):
    """``jax.vmap(fn)`` over the leading axis of every argument against ``fn`` (jitted) on
    each slice; returns the batched result."""
    out = jax.jit(jax.vmap(fn))(*batched)
    one = jax.jit(fn)
    for i in range(len(batched[0])):
        assert_trees_close(jax.tree_util.tree_map(lambda leaf: leaf[i], out),
                           one(*(b[i] for b in batched)), rtol=rtol, atol=atol)
    return out


def finite_differences(f, x, directions, eps: float) -> np.ndarray:
    """``(K,)`` central differences of the scalar ``f`` at ``x`` along each of the ``K``
    ``directions`` (arrays shaped like ``x``), step ``eps``."""
    return np.array([(float(f(x + eps * d)) - float(f(x - eps * d))) / (2 * eps)
                     for d in directions])


def opencalib_with_cloud(folder, dest, points, fields: dict):
    """The OpenCalib sample ``folder`` as ``dest`` with another cloud: its image and JSON
    files linked, ``points`` and ``fields`` written as its ``calib.pcd``; returns ``dest``."""
    from jaxfuse.io import write_pcd

    dest.mkdir()
    for path in folder.iterdir():
        if path.suffix != ".pcd":
            (dest / path.name).symlink_to(path)
    write_pcd(dest / "calib.pcd", points, fields)
    return dest

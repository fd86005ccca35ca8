"""``jaxfuse._fusion.materialize``: an identity that XLA computes once into memory, and
what it buys the robust upsampling (its support is not recomputed per new row)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxfuse._fusion import materialize


def test_materialize_is_the_identity_eagerly_jitted_vmapped_and_differentiated():
    rng = np.random.default_rng(0)
    tree = {"x": rng.normal(size=(5, 4, 3)).astype(np.float32),
            "m": rng.normal(size=(5, 4)) > 0, "i": np.arange(7, dtype=np.int32),
            "s": np.float32(2.5)}
    for fn in (materialize, jax.jit(materialize)):
        out = fn(tree)
        for key, value in tree.items():
            np.testing.assert_array_equal(np.asarray(out[key]), value, err_msg=key)
            assert out[key].dtype == np.asarray(value).dtype
    batched = jax.vmap(materialize)(tree["x"])
    np.testing.assert_array_equal(np.asarray(batched), tree["x"])
    weights = jnp.asarray(rng.normal(size=(5, 4, 3)), jnp.float32)
    grad = jax.grad(lambda x: jnp.sum(materialize(x) * weights))(jnp.asarray(tree["x"]))
    np.testing.assert_array_equal(np.asarray(grad), np.asarray(weights))


def _scan(rows=16, cols=256):
    rng = np.random.default_rng(1)
    el, az = np.meshgrid(np.linspace(0.1, -0.3, rows),
                         np.linspace(np.pi, -np.pi, cols, endpoint=False), indexing="ij")
    r = 10 + rng.normal(size=el.shape)
    points = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                       r * np.sin(el)], -1).reshape(-1, 3).astype(np.float32)
    return points, np.repeat(np.arange(rows), cols).astype(np.int32)


def _robust_x10(rows=16, cols=256):
    import jaxfuse.range_image as ri

    points, ring = _scan(rows, cols)
    fn = jax.jit(jax.vmap(lambda p, g: ri.upsample(
        ri.from_points(p, ring=g, rows=rows, cols=cols), factor=10).points))
    compiled = fn.lower(points[None], ring[None]).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return cost["flops"], np.asarray(compiled(points[None], ring[None]))


def test_robust_upsampling_computes_its_support_once(monkeypatch):
    """Without materialize, XLA:CPU fused the gap-filled support into every new row
    (x10: ten times per ring pair) and the compiled program did about twice the
    arithmetic (the KITTI scan x10: 154 against 86 MFLOP, 55-68 against 18-20 ms of
    CPU a frame); the points are the same bit for bit."""
    from jaxfuse.range_image import _image, _upsample

    flops, points = _robust_x10()
    monkeypatch.setattr(_upsample, "materialize", lambda tree: tree)
    monkeypatch.setattr(_image, "materialize", lambda tree: tree)
    flops_fused, points_fused = _robust_x10()
    np.testing.assert_array_equal(points, points_fused)
    # equal counts would mean XLA no longer copies cheap producers: materialize can go
    assert flops < 0.75 * flops_fused, (flops, flops_fused)

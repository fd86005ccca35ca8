"""Bilinear sampling of images at sub-pixel positions, pure JAX and NaN-safe.

Pixel centres are at integer coordinates (``u`` right, ``v`` down), as in
:func:`jaxfuse.geometry.project`. Missing image values are NaN; a sample is valid
only when its four neighbours are finite and inside the image, and an invalid
sample returns 0 with a zero (not NaN) gradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["bilinear"]


def bilinear(image: jax.Array, uv: jax.Array, *, of=None) -> tuple[jax.Array, jax.Array]:
    """Sample ``image`` ``(H, W)`` or ``(H, W, C)`` at ``uv`` ``(N, 2)`` pixels.

    Returns ``values`` ``(N,)`` or ``(N, C)`` and ``valid`` ``(N,)`` bool. Values are
    differentiable in ``uv`` (piecewise linear) and in ``image``. ``of``: a function
    applied to the four neighbours' values before they are interpolated (inverse depth,
    say), reading only those; a neighbour it maps to a non-finite value is missing.
    One image; batch with ``jax.vmap``.
    """
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    if uv.ndim != 2 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (N, 2), got {uv.shape}")
    h, w = image.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & jnp.isfinite(u) & jnp.isfinite(v)
    u = jnp.where(inside, u, 0.0)
    v = jnp.where(inside, v, 0.0)
    # The last column/row uses the cell to its left/above, so x0 + 1 stays inside.
    x0 = jnp.clip(jnp.floor(u), 0, max(w - 2, 0))
    y0 = jnp.clip(jnp.floor(v), 0, max(h - 2, 0))
    ax, ay = u - x0, v - y0
    xi, yi = x0.astype(jnp.int32), y0.astype(jnp.int32)
    x1, y1 = jnp.minimum(xi + 1, w - 1), jnp.minimum(yi + 1, h - 1)
    corners = jnp.stack([image[yi, xi], image[yi, x1], image[y1, xi], image[y1, x1]])
    if of is not None:
        corners = of(corners)
    finite = jnp.isfinite(corners)
    if image.ndim == 3:
        finite = jnp.all(finite, axis=-1)
        ax, ay = ax[:, None], ay[:, None]
    valid = inside & jnp.all(finite, axis=0)
    c = jnp.where(jnp.isfinite(corners), corners, 0.0)
    top = c[0] * (1 - ax) + c[1] * ax
    bottom = c[2] * (1 - ax) + c[3] * ax
    out = top * (1 - ay) + bottom * ay
    mask = valid[:, None] if image.ndim == 3 else valid
    return jnp.where(mask, out, 0.0), valid

"""Robust losses for least squares, as small immutable pytrees.

A loss ``rho(r)`` enters a least-squares solver through its *square-root residual*
``robust(r) = sign(r) * sqrt(2 rho(r))``, so that ``sum robust(r)^2 / 2 = sum rho(r)``.
All three share ``rho(r) ~ r^2 / 2`` near zero; ``scale`` is in the residual's units.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["Cauchy", "GemanMcClure", "Huber", "L2"]


class L2(eqx.Module):
    """Plain squared loss ``rho(r) = r^2 / 2``."""

    def rho(self, r: jax.Array) -> jax.Array:
        return 0.5 * r * r

    def robust(self, r: jax.Array) -> jax.Array:
        return r


class Huber(eqx.Module):
    """Quadratic within ``scale``, linear beyond."""

    scale: jax.Array

    def __init__(self, scale=1.0):
        self.scale = jnp.asarray(scale, dtype=jnp.float32)

    def rho(self, r: jax.Array) -> jax.Array:
        a, c = jnp.abs(r), self.scale
        return jnp.where(a <= c, 0.5 * r * r, c * (a - 0.5 * c))

    def robust(self, r: jax.Array) -> jax.Array:
        a, c = jnp.abs(r), self.scale
        outer = a > c
        lin = jnp.sqrt(jnp.where(outer, c * (2.0 * a - c), 1.0))
        return jnp.where(outer, jnp.sign(r) * lin, r)


class Cauchy(eqx.Module):
    """``rho(r) = scale^2 / 2 * log(1 + (r / scale)^2)``: outliers weigh ~ log |r|."""

    scale: jax.Array

    def __init__(self, scale=1.0):
        self.scale = jnp.asarray(scale, dtype=jnp.float32)

    def rho(self, r: jax.Array) -> jax.Array:
        return 0.5 * self.scale**2 * jnp.log1p((r / self.scale) ** 2)

    def robust(self, r: jax.Array) -> jax.Array:
        x = (r / self.scale) ** 2
        small = x < 1e-4
        ratio = jnp.where(small, 1.0 - 0.5 * x, jnp.log1p(x) / jnp.where(small, 1.0, x))
        return r * jnp.sqrt(ratio)


class GemanMcClure(eqx.Module):
    """``rho(r) = r^2 / 2 / (1 + (r / scale)^2)``: bounded by ``scale^2 / 2``, so gross
    outliers (depth-edge mixing, occlusions) pull with an influence falling as ``1/r^3``."""

    scale: jax.Array

    def __init__(self, scale=1.0):
        self.scale = jnp.asarray(scale, dtype=jnp.float32)

    def rho(self, r: jax.Array) -> jax.Array:
        return 0.5 * r * r / (1.0 + (r / self.scale) ** 2)

    def robust(self, r: jax.Array) -> jax.Array:
        return r / jnp.sqrt(1.0 + (r / self.scale) ** 2)


class CauchyOrGemanMcClure(eqx.Module):
    """:class:`Cauchy`, or :class:`GemanMcClure` where ``redescending`` (a traced bool):
    one pytree for both, so coarse-to-fine stages that switch losses share one compile
    of the solver (about 4 s of a single-camera refinement's first call)."""

    scale: jax.Array
    redescending: jax.Array

    def __init__(self, scale=1.0, redescending=False):
        self.scale = jnp.asarray(scale, dtype=jnp.float32)
        self.redescending = jnp.asarray(redescending, dtype=bool)

    def rho(self, r: jax.Array) -> jax.Array:
        return jnp.where(self.redescending, GemanMcClure(self.scale).rho(r),
                         Cauchy(self.scale).rho(r))

    def robust(self, r: jax.Array) -> jax.Array:
        return jnp.where(self.redescending, GemanMcClure(self.scale).robust(r),
                         Cauchy(self.scale).robust(r))

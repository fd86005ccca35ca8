"""Robust losses for least squares, as small immutable pytrees.

A loss ``rho(r)`` enters a least-squares solver through its *square-root residual*
``robust(r) = sign(r) * sqrt(2 rho(r))``, so that ``sum robust(r)^2 / 2 = sum rho(r)``.
All three share ``rho(r) ~ r^2 / 2`` near zero; ``scale`` is in the residual's units.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._losses import (cauchy_rho, cauchy_robust, geman_mcclure_rho, geman_mcclure_robust,
                       huber_rho, huber_robust)

__all__ = ["Cauchy", "CauchyOrGemanMcClure", "GemanMcClure", "Huber", "L2"]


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
        return huber_rho(r, self.scale)

    def robust(self, r: jax.Array) -> jax.Array:
        return huber_robust(r, self.scale)


class Cauchy(eqx.Module):
    """``rho(r) = scale^2 / 2 * log(1 + (r / scale)^2)``: outliers weigh ~ log |r|."""

    scale: jax.Array

    def __init__(self, scale=1.0):
        self.scale = jnp.asarray(scale, dtype=jnp.float32)

    def rho(self, r: jax.Array) -> jax.Array:
        return cauchy_rho(r, self.scale)

    def robust(self, r: jax.Array) -> jax.Array:
        return cauchy_robust(r, self.scale)


class GemanMcClure(eqx.Module):
    """``rho(r) = r^2 / 2 / (1 + (r / scale)^2)``: bounded by ``scale^2 / 2``, so gross
    outliers (depth-edge mixing, occlusions) pull with an influence falling as ``1/r^3``."""

    scale: jax.Array

    def __init__(self, scale=1.0):
        self.scale = jnp.asarray(scale, dtype=jnp.float32)

    def rho(self, r: jax.Array) -> jax.Array:
        return geman_mcclure_rho(r, self.scale)

    def robust(self, r: jax.Array) -> jax.Array:
        return geman_mcclure_robust(r, self.scale)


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

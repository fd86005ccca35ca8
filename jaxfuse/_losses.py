"""The robust loss functions, written once: ``rho(u)`` (the loss), ``weight(u)`` (its
IRLS weight ``rho'(u) / u``) and ``robust(u)`` (the square-root residual
``sign(u) sqrt(2 rho(u))``, for least-squares solvers) of a residual ``u`` in the units
of ``scale``'s. :mod:`jaxfuse.planar` (static scales, in units of the residual scale)
and :mod:`jaxfuse.calib` (traced scales, in the residual's units) wrap them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["cauchy_rho", "cauchy_robust", "cauchy_weight", "geman_mcclure_rho",
           "geman_mcclure_robust", "huber_rho", "huber_robust", "huber_weight"]


def huber_rho(u: jax.Array, k) -> jax.Array:
    """Quadratic within ``k``, linear beyond."""
    a = jnp.abs(u)
    return jnp.where(a <= k, 0.5 * u * u, k * (a - 0.5 * k))


def huber_weight(u: jax.Array, k) -> jax.Array:
    a = jnp.abs(u)
    return jnp.where(a <= k, 1.0, k / jnp.where(a <= k, 1.0, a))


def huber_robust(u: jax.Array, k) -> jax.Array:
    a = jnp.abs(u)
    outer = a > k
    lin = jnp.sqrt(jnp.where(outer, k * (2.0 * a - k), 1.0))
    return jnp.where(outer, jnp.sign(u) * lin, u)


def cauchy_rho(u: jax.Array, c) -> jax.Array:
    """``c^2 / 2 * log(1 + (u / c)^2)``: outliers weigh ~ log |u|."""
    return 0.5 * c**2 * jnp.log1p((u / c) ** 2)


def cauchy_weight(u: jax.Array, c) -> jax.Array:
    return 1.0 / (1.0 + (u / c) ** 2)


def cauchy_robust(u: jax.Array, c) -> jax.Array:
    x = (u / c) ** 2
    small = x < 1e-4
    ratio = jnp.where(small, 1.0 - 0.5 * x, jnp.log1p(x) / jnp.where(small, 1.0, x))
    return u * jnp.sqrt(ratio)


def geman_mcclure_rho(u: jax.Array, c) -> jax.Array:
    """``u^2 / 2 / (1 + (u / c)^2)``: bounded by ``c^2 / 2``."""
    return 0.5 * u * u / (1.0 + (u / c) ** 2)


def geman_mcclure_robust(u: jax.Array, c) -> jax.Array:
    return u / jnp.sqrt(1.0 + (u / c) ** 2)

"""Refinement of an extrinsic on the SE(3) tangent, ``T = T0 @ se3_exp(delta)``.

``delta = (v, w)`` is a perturbation in the lidar frame (translation in metres, then
rotation axis-angle in radians). Least-squares objectives are solved with an
optimistix least-squares solver (Levenberg-Marquardt by default) on robust
square-root residuals; the mutual-information objective is maximised with BFGS.
"""

from __future__ import annotations

from typing import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from ..geometry import PinholeCamera, se3_exp
from ._losses import Cauchy, L2
from ._objectives import MIData, mutual_information

__all__ = ["AXES", "STATUS", "CalibResult", "Term", "cost", "refine",
           "refine_mutual_information", "status_message"]

AXES = ("x", "y", "z", "rx", "ry", "rz")
"""Names of the tangent components (lidar frame)."""

STATUS = ("converged", "stopped at max_steps", "solver failed (non-finite or singular)",
          "too few points")
"""``CalibResult.status`` codes, in order."""


def status_message(status) -> str:
    """Human-readable text of a ``CalibResult.status`` code."""
    return STATUS[int(status)]


class Term(eqx.Module):
    """One objective in a refinement: ``objective(T, data, camera) -> (residuals, valid)``.

    ``data`` holds one frame, or several stacked on a leading axis (``frames=True``),
    whose residuals are pooled. ``weight`` scales the term's squared residuals.
    """

    objective: Callable = eqx.field(static=True)
    data: eqx.Module
    loss: eqx.Module = L2()
    weight: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(1.0, jnp.float32))
    frames: bool = eqx.field(static=True, default=False)


class CalibResult(eqx.Module):
    """Result of a refinement.

    T_cam_lidar: ``(4, 4)`` refined extrinsic. tangent: ``(6,)`` ``delta`` from the start.
    cost_initial / cost: mean robust loss per valid point at the start / the end.
    num_points: valid residuals at the end. covariance: ``(6, 6)`` Gauss-Newton
    covariance of ``delta`` (zero rows/columns for fixed axes); stddev: its diagonal's
    square root (metres, radians). status: index into :data:`STATUS`. num_steps: solver steps.
    """

    T_cam_lidar: jax.Array
    tangent: jax.Array
    cost_initial: jax.Array
    cost: jax.Array
    num_points: jax.Array
    covariance: jax.Array
    stddev: jax.Array
    status: jax.Array
    num_steps: jax.Array


def _free_mask(free) -> jax.Array:
    """``(6,)`` float mask of the refined axes (an array, so changing it never recompiles)."""
    if free is None:
        return jnp.ones(6, jnp.float32)
    names = [free] if isinstance(free, str) else list(free)
    bad = [n for n in names if n not in AXES]
    if bad or not names:
        raise ValueError(f"free must name tangent axes from {AXES}, got {free!r}")
    return jnp.asarray([float(a in names) for a in AXES], jnp.float32)


def _gn_covariance(J, r, n, free):
    """``sigma^2 (J^T J)^+`` over the free axes, zero elsewhere; ``sigma^2 = |r|^2 / dof``."""
    outer = free[:, None] * free[None, :]
    H = J.T @ J * outer + jnp.diag(1.0 - free)
    dof = jnp.maximum(n - jnp.sum(free), 1.0)
    cov = jnp.sum(r * r) / dof * jnp.linalg.inv(H) * outer
    return cov, jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0))


def _status(result, finite, n, min_points):
    status = jnp.where(result == optx.RESULTS.successful, 0,
                       jnp.where(result == optx.RESULTS.nonlinear_max_steps_reached, 1, 2))
    status = jnp.where(finite, status, 2)
    return jnp.where(n < min_points, 3, status).astype(jnp.int32)


def _term_residuals(term: Term, T: jax.Array, camera: PinholeCamera):
    fn = term.objective
    if term.frames:
        r, v = jax.vmap(fn, in_axes=(None, 0, None))(T, term.data, camera)
    else:
        r, v = fn(T, term.data, camera)
    r, v = r.ravel(), v.ravel()
    robust = jnp.sqrt(term.weight) * term.loss.robust(r)
    return jnp.where(v, robust, 0.0), v


def _all_residuals(T, terms, camera):
    parts = [_term_residuals(t, T, camera) for t in terms]
    return jnp.concatenate([p[0] for p in parts]), jnp.concatenate([p[1] for p in parts])


def cost(T_cam_lidar: jax.Array, terms: Sequence[Term], camera: PinholeCamera):
    """Mean robust loss per valid residual of ``terms`` at ``T_cam_lidar``, and the count."""
    r, v = _all_residuals(T_cam_lidar, terms, camera)
    n = jnp.sum(v)
    return 0.5 * jnp.sum(r * r) / jnp.maximum(n, 1), n


@eqx.filter_jit
def _solve(T0, terms, camera, solver, free, max_steps, min_points):
    def fn(y, args):
        return _all_residuals(T0 @ se3_exp(y * free), terms, camera)[0]

    y0 = jnp.zeros(6, jnp.float32)
    sol = optx.least_squares(fn, solver, y0, max_steps=max_steps, throw=False)
    finite = jnp.all(jnp.isfinite(sol.value))
    y = jnp.where(finite, sol.value, y0) * free
    T = T0 @ se3_exp(y)
    c0, _ = cost(T0, terms, camera)
    c1, n = cost(T, terms, camera)
    cov, std = _gn_covariance(jax.jacfwd(fn)(y, None), fn(y, None), n, free)
    status = _status(sol.result, finite & jnp.isfinite(c1), n, min_points)
    return CalibResult(T, y, c0, c1, n, cov, std, status, sol.stats["num_steps"])


def refine(T0, terms: Sequence[Term], camera: PinholeCamera, *, free=None, solver=None,
           max_steps: int = 50, min_points: int = 30) -> CalibResult:
    """Refine ``T0`` (``(4, 4)`` lidar -> camera) by robust least squares over ``terms``.

    ``free``: tangent axes to refine (names from :data:`AXES`, e.g. ``("y", "rx",
    "rz")``); the others stay at ``T0``'s value. ``solver``: an optimistix
    least-squares solver (default ``LevenbergMarquardt(rtol=1e-5, atol=1e-7)``).
    Fewer than ``min_points`` valid residuals at the end gives status 3. Compiles once
    per shapes of ``terms``; reuse it across coarse-to-fine stages of equal shapes.
    """
    T0 = jnp.asarray(T0, jnp.float32)
    if T0.shape != (4, 4):
        raise ValueError(f"T0 must have shape (4, 4), got {T0.shape}")
    if not terms:
        raise ValueError("refine needs at least one Term")
    solver = solver if solver is not None else optx.LevenbergMarquardt(rtol=1e-5, atol=1e-7)
    return _solve(T0, tuple(terms), camera, solver, _free_mask(free), int(max_steps),
                  int(min_points))


@eqx.filter_jit
def _solve_mi(T0, data, camera, solver, free, max_steps, bins, bandwidth, min_points):
    def neg_mi(y, args):
        T = T0 @ se3_exp(y * free)
        return -mutual_information(T, data, camera, bins=bins, bandwidth=bandwidth)[0]

    y0 = jnp.zeros(6, jnp.float32)
    sol = optx.minimise(neg_mi, solver, y0, max_steps=max_steps, throw=False)
    finite = jnp.all(jnp.isfinite(sol.value))
    y = jnp.where(finite, sol.value, y0) * free
    T = T0 @ se3_exp(y)
    c0, c1 = neg_mi(y0, None), neg_mi(y, None)
    _, n = mutual_information(T, data, camera, bins=bins, bandwidth=bandwidth)
    # -N * MI is, up to a constant, a negative log-likelihood: covariance = inv(N * Hessian).
    outer = free[:, None] * free[None, :]
    H = n * jax.hessian(neg_mi)(y, None) * outer + jnp.diag(1.0 - free)
    cov = jnp.linalg.inv(H) * outer
    std = jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0))
    status = _status(sol.result, finite & jnp.isfinite(c1), n, min_points)
    return CalibResult(T, y, c0, c1, n, cov, std, status, sol.stats["num_steps"])


def refine_mutual_information(T0, data: MIData, camera: PinholeCamera, *, free=None,
                              solver=None, max_steps: int = 100, bins: int = 16,
                              bandwidth: float = 1.0, min_points: int = 30) -> CalibResult:
    """Maximise :func:`mutual_information` over ``delta`` (BFGS by default).

    ``cost`` in the result is ``-MI`` (nats); the covariance is ``inv(N * Hessian)``.
    """
    T0 = jnp.asarray(T0, jnp.float32)
    if T0.shape != (4, 4):
        raise ValueError(f"T0 must have shape (4, 4), got {T0.shape}")
    solver = solver if solver is not None else optx.BFGS(rtol=1e-5, atol=1e-7)
    return _solve_mi(T0, data, camera, solver, _free_mask(free), int(max_steps), int(bins),
                     float(bandwidth), int(min_points))

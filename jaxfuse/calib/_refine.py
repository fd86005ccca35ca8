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
import numpy as np
import lineax as lx
import optimistix as optx

from .._checks import check_shape
from .._program_store import stored_jit
from .._status import Status
from ..geometry import PinholeCamera, se3_exp
from ._losses import L2
from ._objectives import MIData, mutual_information

__all__ = ["AXES", "CalibResult", "Term", "cost", "default_solver", "refine",
           "refine_mutual_information", "search_rotation"]

AXES = ("x", "y", "z", "rx", "ry", "rz")
"""Names of the tangent components (lidar frame)."""

class Term(eqx.Module):
    """One objective in a refinement: ``objective(T, data, camera) -> (residuals, valid)``.

    ``data`` (with a ``mask`` field) holds one frame, or several stacked on a leading
    axis (``frames=True``), whose residuals are pooled. ``weight`` scales the term's
    squared residuals. ``outside`` is the residual charged to a masked-in point that is
    not valid at the candidate pose (out of view, on a hole of the map): without it a
    solver lowers the cost by pushing points out of view. Set it to about the largest
    residual that still counts as an inlier.
    """

    objective: Callable = eqx.field(static=True)
    data: eqx.Module
    loss: eqx.Module = L2()
    weight: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(1.0, jnp.float32))
    outside: jax.Array = eqx.field(default_factory=lambda: jnp.asarray(0.0, jnp.float32))
    frames: bool = eqx.field(static=True, default=False)


class CalibResult(eqx.Module):
    """Result of a refinement.

    T_cam_lidar: ``(4, 4)`` refined extrinsic. tangent: ``(6,)`` ``delta`` from the start.
    cost_initial / cost: mean robust loss per point at the start / the end.
    num_points: valid residuals at the end. covariance: ``(6, 6)`` Gauss-Newton
    covariance of ``delta`` (zero rows/columns for fixed axes); stddev: its diagonal's
    square root (metres, radians). status: a :class:`~jaxfuse.Status` code (``OK``,
    ``MAX_STEPS``, ``SOLVER_FAILED``, ``TOO_FEW_POINTS``). num_steps: solver steps.
    held: ``(6,)`` per axis, the share (0-1) of it in directions held at the start as
    unobservable (``degenerate``); their uncertainty is not in ``covariance``.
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
    held: jax.Array


def _free_mask(free) -> jax.Array:
    """``(6,)`` float mask of the refined axes (an array, so changing it never recompiles)."""
    if free is None:
        return jnp.ones(6, jnp.float32)
    names = [free] if isinstance(free, str) else list(free)
    bad = [n for n in names if n not in AXES]
    if bad or not names:
        raise ValueError(f"free must name tangent axes from {AXES}, got {free!r}")
    return jnp.asarray([float(a in names) for a in AXES], jnp.float32)


def _status(result, finite, n, min_points):
    status = jnp.where(result == optx.RESULTS.successful, Status.OK,
                       jnp.where(result == optx.RESULTS.nonlinear_max_steps_reached,
                                 Status.MAX_STEPS, Status.SOLVER_FAILED))
    status = jnp.where(finite, status, Status.SOLVER_FAILED)
    return jnp.where(n < min_points, Status.TOO_FEW_POINTS, status).astype(jnp.int32)


def _term_residuals(term: Term, T: jax.Array, camera: PinholeCamera):
    fn = term.objective
    if term.frames:
        r, v = jax.vmap(fn, in_axes=(None, 0, None))(T, term.data, camera)
    else:
        r, v = fn(T, term.data, camera)
    r, v, m = r.ravel(), v.ravel(), term.data.mask.ravel()
    robust = jnp.where(v, term.loss.robust(r), jnp.where(m, term.loss.robust(term.outside), 0.0))
    return jnp.sqrt(term.weight) * robust, v, m


def _all_residuals(T, terms, camera):
    parts = [_term_residuals(t, T, camera) for t in terms]
    return tuple(jnp.concatenate([p[i] for p in parts]) for i in range(3))


@eqx.filter_jit
def cost(T_cam_lidar: jax.Array, terms: Sequence[Term], camera: PinholeCamera):
    """Mean robust loss per point of ``terms`` at ``T_cam_lidar`` (points out of view
    charged ``Term.outside``), and the number of valid points. Compiled (per shapes of
    ``terms``): run eagerly, its dozens of small operations each compiled on their
    own, 5 s on KITTI's first call."""
    r, v, m = _all_residuals(T_cam_lidar, terms, camera)
    return 0.5 * jnp.sum(r * r) / jnp.maximum(jnp.sum(m), 1), jnp.sum(v)


# Solver units: 1 cm and 0.1 degree, so that the tangent's components are comparable
# (for LM's damping, BFGS's first steps and the observability test).
_UNITS = jnp.asarray([0.01] * 3 + [0.1 * jnp.pi / 180] * 3, jnp.float32)


@stored_jit
def _solve(T0, terms, camera, solver, free, max_steps, min_points, degenerate):
    def residuals(delta):
        return _all_residuals(T0 @ se3_exp(delta), terms, camera)[0]

    # Observability at the start: directions (in solver units) whose Gauss-Newton
    # information is below `degenerate` times the best one are held at the start.
    D = jnp.diag(free * _UNITS)
    J0 = jax.jacfwd(residuals)(jnp.zeros(6, jnp.float32)) @ D
    w, V = jnp.linalg.eigh(J0.T @ J0)
    keep = (w >= jnp.maximum(degenerate, 1e-9) * jnp.max(w)).astype(jnp.float32)
    basis = D @ (V * keep) @ V.T

    def fn(y, args):
        return residuals(basis @ y)

    y0 = jnp.zeros(6, jnp.float32)
    sol = optx.least_squares(fn, solver, y0, max_steps=max_steps, throw=False)
    finite = jnp.all(jnp.isfinite(sol.value))
    y = jnp.where(finite, sol.value, y0)
    delta = basis @ y
    T = T0 @ se3_exp(delta)
    c0, _ = cost(T0, terms, camera)
    c1, n = cost(T, terms, camera)
    J, r = jax.jacfwd(lambda d: (residuals(d),) * 2, has_aux=True)(delta)  # one trace
    J = J @ basis
    dof = jnp.maximum(n - jnp.sum(keep), 1.0)
    cov = basis @ (jnp.sum(r * r) / dof * jnp.linalg.pinv(J.T @ J)) @ basis.T
    std = jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0))
    held = jnp.diag((V * (1.0 - keep)) @ V.T) * (free > 0)
    status = _status(sol.result, finite & jnp.isfinite(c1), n, min_points)
    return T, delta, c0, c1, n, cov, std, status, sol.stats["num_steps"], held


class _StallingLevenbergMarquardt(optx.LevenbergMarquardt):
    """optimistix's Levenberg-Marquardt that also stops, converged, after ``patience``
    rejected steps in a row. Each rejection shrinks the trust region 4x, so the eighth
    proposes a step 16,000 times shorter than the first: when none of them lowers the
    cost, the solve has reached the noise of a robust cost sampled bilinearly. optimistix
    judges convergence on accepted steps only, and here the per-residual Cauchy test
    rarely passes, so a plain solve goes on proposing steps until ``max_steps``: on a
    KITTI stereo refinement 35 of its 100, its answer unchanged to 1e-6; on the test's
    synthetic scene 55 steps against 23, the answer within 0.001 deg / 0.4 mm and the
    cost within 3e-4 of its value."""

    patience: int = eqx.field(static=True)

    def __init__(self, rtol: float, atol: float, patience: int = 8, **kwargs):
        super().__init__(rtol, atol, **kwargs)
        self.patience = int(patience)

    def terminate(self, fn, y, args, options, state, tags):
        stalled = state.num_steps_since_acceptance >= self.patience
        return state.terminate | stalled, state.result


def default_solver():
    """Levenberg-Marquardt (``rtol=1e-5, atol=1e-7``, stopping after 8 rejected steps in
    a row: :class:`_StallingLevenbergMarquardt`) solving each damped step by Cholesky
    on the 6x6 normal equations instead of QR of the Jacobian: the same answers, about
    12 % faster with stereo. (Dogleg is faster still, but along a direction the scene
    does not determine it strides metres where the damped steps stay put, and the
    verdict's restarts name those directions by how far they move.)"""
    return _StallingLevenbergMarquardt(rtol=1e-5, atol=1e-7,
                                       linear_solver=lx.Normal(lx.Cholesky()))


def refine(T0, terms: Sequence[Term], camera: PinholeCamera, *, free=None, solver=None,
           max_steps: int = 50, min_points: int = 30, degenerate: float = 0.0) -> CalibResult:
    """Refine ``T0`` (``(4, 4)`` lidar -> camera) by robust least squares over ``terms``.

    ``free``: tangent axes to refine (names from :data:`AXES`, e.g. ``("y", "rx",
    "rz")``); the others stay at ``T0``'s value. ``solver``: an optimistix
    least-squares solver (default :func:`default_solver`).
    Fewer than ``min_points`` valid residuals at the end gives ``Status.TOO_FEW_POINTS``.
    ``degenerate`` > 0 holds at ``T0`` every direction of the tangent (in units of 1 cm
    and 0.1 degree) whose Gauss-Newton information at the start is below
    ``degenerate`` times the best-observed one (a degeneracy-aware update: a flat
    direction is where a biased objective drifts furthest); see ``CalibResult.held``.
    Compiles once
    per shapes of ``terms``; reuse it across coarse-to-fine stages of equal shapes.
    """
    T0 = jnp.asarray(T0, jnp.float32)
    check_shape(T0, (4, 4), "T0")
    if not terms:
        raise ValueError("refine needs at least one Term")
    solver = solver if solver is not None else default_solver()
    return CalibResult(*_solve(T0, tuple(terms), camera, solver, _free_mask(free),
                               int(max_steps), int(min_points), jnp.float32(degenerate)))


@stored_jit
def _solve_mi(T0, data, camera, solver, free, max_steps, bins, bandwidth, min_points):
    free = free * _UNITS

    def neg_mi(y, args):
        T = T0 @ se3_exp(y * free)
        return -mutual_information(T, data, camera, bins=bins, bandwidth=bandwidth)[0]

    y0 = jnp.zeros(6, jnp.float32)
    sol = optx.minimise(neg_mi, solver, y0, max_steps=max_steps, throw=False)
    finite = jnp.all(jnp.isfinite(sol.value))
    y = jnp.where(finite, sol.value, y0)
    T = T0 @ se3_exp(y * free)
    c0, c1 = neg_mi(y0, None), neg_mi(y, None)
    _, n = mutual_information(T, data, camera, bins=bins, bandwidth=bandwidth)
    # -N * MI is, up to a constant, a negative log-likelihood: covariance = inv(N * Hessian).
    on = (free != 0).astype(jnp.float32)
    outer = on[:, None] * on[None, :]
    H = n * jax.hessian(neg_mi)(y, None) * outer + jnp.diag(1.0 - on)
    cov = jnp.linalg.inv(H) * outer * (free[:, None] * free[None, :])
    std = _mi_stddev(cov, on)
    status = _status(sol.result, finite & jnp.isfinite(c1), n, min_points)
    return (T, y * free, c0, c1, n, cov, std, status, sol.stats["num_steps"],
            jnp.zeros(6, jnp.float32))


def _mi_stddev(cov, on):
    """``(6,)`` square roots of ``cov``'s diagonal on the free axes (``on`` 1), 0 on the
    fixed ones, and ``inf`` where the variance is not positive: -MI's Hessian is not
    positive definite there, so the answer is no maximum along that axis and its spread
    is unknown (BFGS stops on a flat or saddle-shaped MI too)."""
    var = jnp.diag(cov)
    std = jnp.where(var > 0, jnp.sqrt(jnp.where(var > 0, var, 1.0)), jnp.inf)
    return jnp.where(on > 0, std, 0.0)


def refine_mutual_information(T0, data: MIData, camera: PinholeCamera, *, free=None,
                              solver=None, max_steps: int = 100, bins: int = 16,
                              bandwidth: float = 1.0, min_points: int = 30) -> CalibResult:
    """Maximise :func:`mutual_information` over ``delta`` (BFGS by default).

    ``cost`` in the result is ``-MI`` (nats); the covariance is ``inv(N * Hessian)``,
    and ``stddev`` is ``inf`` on an axis along which that Hessian is not positive (no
    maximum there: unknown, not exact).
    """
    T0 = jnp.asarray(T0, jnp.float32)
    check_shape(T0, (4, 4), "T0")
    solver = solver if solver is not None else optx.BFGS(rtol=1e-5, atol=1e-7)
    return CalibResult(*_solve_mi(T0, data, camera, solver, _free_mask(free), int(max_steps),
                                  int(bins), float(bandwidth), int(min_points)))


def search_rotation(T0, score: Callable, *, span_deg: float = 3.0, step_deg: float = 0.75,
                    chunk: int = 64, axes=("rx", "ry", "rz")):
    """Best rotation on a grid around ``T0``: a coarse global step before local refinement.

    Evaluates ``score(T) -> scalar`` (lower is better; pure JAX) at
    ``T0 @ se3_exp((0, 0, 0, w))`` for every ``w`` on a grid of ``+-span_deg`` in steps of
    ``step_deg`` over the rotation ``axes`` (the others 0; all three: ``(2 span/step +
    1)^3`` poses, ``chunk`` at a time), and returns ``(T_best, score_best)``. Rotation
    errors of a few degrees move projected points by tens of pixels, beyond the basin of
    a local solver; translation errors of centimetres do not, and are left to the local
    refinement.
    """
    bad = [a for a in axes if a not in AXES[3:]]
    if bad or not axes:
        raise ValueError(f"axes must name rotation axes from {AXES[3:]}, got {axes!r}")
    half = int(round(span_deg / step_deg))
    steps = np.arange(-half, half + 1) * np.deg2rad(step_deg)
    grid = np.stack(np.meshgrid(*[steps if a in axes else np.zeros(1) for a in AXES[3:]],
                                indexing="ij"), -1).reshape(-1, 3)
    # Batches of equal size, the last pose repeated to fill them: a grid that is not a
    # multiple of the batch makes lax.map trace and compile the score a second time
    # for the remainder (KITTI stereo, 729 poses in batches of 64: 0.77 s of tracing and
    # 3.9 s of compilation, against 0.35 s and 1.7 s in 12 batches of 61). argmin keeps
    # the first of equal scores, so the copies change nothing.
    batches = -(-len(grid) // int(chunk))
    size = -(-len(grid) // batches)
    grid = np.concatenate([grid, np.repeat(grid[-1:], batches * size - len(grid), axis=0)])
    return _search(jnp.asarray(T0, jnp.float32), score, jnp.asarray(grid, jnp.float32), size)


@stored_jit
def _search(T0, score, grid, chunk):
    def one(w):
        return score(T0 @ se3_exp(jnp.concatenate([jnp.zeros(3, w.dtype), w])))

    values = jax.lax.map(one, grid, batch_size=chunk)
    values = jnp.where(jnp.isfinite(values), values, jnp.inf)
    best = jnp.argmin(values)
    return T0 @ se3_exp(jnp.concatenate([jnp.zeros(3, grid.dtype), grid[best]])), values[best]

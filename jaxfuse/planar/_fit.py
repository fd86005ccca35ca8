"""Depth-error models, robust losses and the closed-form (IRLS) fit of one to pairs.

A *pair* is the stereo depth ``D`` of a camera point and the lidar depth ``Z`` of the
lidar point it was matched to (metres, camera z). An error model maps ``D`` to a
corrected depth; it is fitted by weighted linear least squares in its own target space,
iterated with the weights of a robust loss (iteratively reweighted least squares).
Each solve is closed form, so the whole fit is jit/vmap/grad-safe.

A model may also use the pair's normalized image column ``x = (u - cx)/fx`` (``x/z``
in the camera frame): :class:`AffineInverseDepthColumn` does, to model the disparity
error of a slightly mis-rectified rig, which grows with ``x²``.

Models and losses are small immutable pytrees: swap ``QuadraticDepth`` for
``AffineInverseDepth`` or ``Cauchy`` for ``Huber`` without changing other code.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = [
    "AffineInverseDepth", "AffineInverseDepthColumn", "Cauchy", "DepthCorrection", "Huber",
    "InverseDepthOffset", "LeastSquares",
    "QuadraticDepth", "Status", "apply_correction", "fit_depth_error",
]


class Status:
    """Values of :attr:`DepthCorrection.status`."""

    OK = 0
    TOO_FEW_PAIRS = 1  # fewer than ``min_pairs`` pairs: depth returned unchanged
    ILL_CONDITIONED = 2  # the pairs do not determine the model (e.g. one depth): unchanged


# --------------------------------------------------------------------------- models


class QuadraticDepth(eqx.Module):
    """The paper's model ``Z = c·D² + d·D + e``; coefficients ``(c, d, e)``.

    Fitted in the centred variable ``t = D/ref - 1`` (``ref`` the mean pair depth)
    for conditioning in float32, then converted to ``(c, d, e)``.
    """

    min_depth: float = eqx.field(static=True, default=1e-3)  # output floor (metres)

    n_coeffs = 3
    uses_column = False

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([0.0, 1.0, 0.0], dtype=dtype)

    def target(self, z):
        return z

    def features(self, d, ref, x=None):
        t = d / ref - 1.0
        return jnp.stack([t * t, t, jnp.ones_like(t)], axis=-1)

    def physical(self, a, ref):
        """``(c, d, e)`` from the coefficients of :meth:`features`."""
        return jnp.stack([a[0] / ref**2, (a[1] - 2.0 * a[0]) / ref, a[0] - a[1] + a[2]])

    def base(self, d):
        return jnp.zeros_like(d)

    def predict(self, coeffs, d, x=None):
        """Corrected depth of positive depths ``d`` (any shape)."""
        z = (coeffs[0] * d + coeffs[1]) * d + coeffs[2]
        return jnp.maximum(z, self.min_depth)


class AffineInverseDepth(eqx.Module):
    """``1/Z = α/D + β``; coefficients ``(α, β)``.

    Exact for a disparity offset δ (``α = 1``, ``β = δ/(f·B)``) and for a baseline
    scale ``s`` (``α = s``, ``β = 0``); residuals are in inverse depth (1/m), where
    stereo noise is roughly uniform.
    """

    min_inverse_depth: float = eqx.field(static=True, default=1e-6)  # output cap 1e6 m

    n_coeffs = 2
    uses_column = False

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([1.0, 0.0], dtype=dtype)

    def target(self, z):
        return 1.0 / z

    def features(self, d, ref, x=None):
        t = ref / d - 1.0
        return jnp.stack([t, jnp.ones_like(t)], axis=-1)

    def physical(self, a, ref):
        return jnp.stack([a[0] * ref, a[1] - a[0]])

    def base(self, d):
        return jnp.zeros_like(d)

    def predict(self, coeffs, d, x=None):
        inv = jnp.maximum(coeffs[0] / d + coeffs[1], self.min_inverse_depth)
        return 1.0 / inv


class AffineInverseDepthColumn(eqx.Module):
    """``1/Z = α/D + β + γ·x²``, ``x = (u - cx)/fx`` the pixel's normalized column;
    coefficients ``(α, β, γ)``.

    :class:`AffineInverseDepth` plus the disparity error of a rig whose rectification
    is off by a small rotation about the vertical axis: it shifts disparity by
    ``f·θ·(1 + x²)``, so inverse depth by ``(θ/B)·(1 + x²)`` (``B`` the baseline);
    ``β`` takes the constant part. A planar scan spans the image columns, so ``γ`` is
    measurable, and without it a slope ``α`` absorbs it wherever a scan sees near
    surfaces at the image sides and far ones in the middle (measured on KITTI:
    ``γ ≈ 0.0045 /m``, about 1.2 px of disparity at the image border).
    """

    min_inverse_depth: float = eqx.field(static=True, default=1e-6)

    n_coeffs = 3
    uses_column = True

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([1.0, 0.0, 0.0], dtype=dtype)

    def target(self, z):
        return 1.0 / z

    def features(self, d, ref, x=None):
        t = ref / d - 1.0
        return jnp.stack([t, jnp.ones_like(t), x * x], axis=-1)

    def physical(self, a, ref):
        return jnp.stack([a[0] * ref, a[1] - a[0], a[2]])

    def base(self, d):
        return jnp.zeros_like(d)

    def predict(self, coeffs, d, x=None):
        # d / (α + (β + γ·x²)·d) = 1 / (α/d + β + γ·x²) for d > 0, with one division
        # per entry (the full-map apply is bound by it); x is broadcast, e.g. (W,)
        den = coeffs[0] + (coeffs[1] + coeffs[2] * x * x) * d
        return d / jnp.maximum(den, self.min_inverse_depth * d)


class InverseDepthOffset(eqx.Module):
    """``1/Z = 1/D + β`` (a pure disparity offset, ``β = δ/(f·B)``); coefficients ``(β,)``.

    One parameter: the safest model when the pairs span a narrow depth range, but a
    baseline error is only approximated.
    """

    min_inverse_depth: float = eqx.field(static=True, default=1e-6)

    n_coeffs = 1
    uses_column = False

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([0.0], dtype=dtype)

    def target(self, z):
        return 1.0 / z

    def features(self, d, ref, x=None):
        return jnp.ones_like(d)[..., None]

    def physical(self, a, ref):
        return a

    def base(self, d):
        return 1.0 / d

    def predict(self, coeffs, d, x=None):
        return 1.0 / jnp.maximum(1.0 / d + coeffs[0], self.min_inverse_depth)


# --------------------------------------------------------------------------- losses


class LeastSquares(eqx.Module):
    """Plain squared loss: every pair has weight 1 (the paper's fit)."""

    def weight(self, u):
        return jnp.ones_like(u)


class Huber(eqx.Module):
    """Huber loss; ``k`` in units of the residual scale (1.345: 95 % efficiency)."""

    k: float = eqx.field(static=True, default=1.345)

    def weight(self, u):
        a = jnp.abs(u)
        return jnp.where(a <= self.k, 1.0, self.k / jnp.where(a <= self.k, 1.0, a))


class Cauchy(eqx.Module):
    """Cauchy (Lorentzian) loss; ``c`` in units of the residual scale."""

    c: float = eqx.field(static=True, default=2.3849)

    def weight(self, u):
        return 1.0 / (1.0 + (u / self.c) ** 2)


# --------------------------------------------------------------------------- fit


class DepthCorrection(eqx.Module):
    """A fitted depth-error model (one frame, or pooled over frames).

    form: the error model (e.g. ``QuadraticDepth``, ``AffineInverseDepthColumn``).
    coeffs: ``(k,)`` its coefficients (identity when ``status != OK``).
    n_pairs: int32, pairs that entered the fit.
    n_inliers: int32, pairs with ``|residual| <= 3·residual_scale``.
    residual_scale: robust scale (1.4826·median |residual|) in the model's target
        units: metres for ``QuadraticDepth``, 1/m for ``AffineInverseDepth``.
    status: int32, a :class:`Status` value.
    """

    form: eqx.Module
    coeffs: jax.Array
    n_pairs: jax.Array
    n_inliers: jax.Array
    residual_scale: jax.Array
    status: jax.Array

    def __call__(self, depth: jax.Array, camera=None, *, column=None) -> jax.Array:
        """Corrected depth for an array of depths; see :func:`apply_correction`."""
        return apply_correction(depth, self, camera, column=column)


def _masked_median(x, mask, *, count=None, bins: int = 32, decades: float = 8.0):
    """Lower median of the non-negative ``x[mask]`` to about 2 % (0 when empty).

    Two passes of a log-spaced histogram (``decades`` below the maximum, ``bins``
    bins each) instead of a sort: XLA's CPU sort costs more than the whole rest of an
    IRLS step. Its value moves with ``max(x)`` (the bin edges do), and so does its
    gradient. ``count``: ``sum(mask)`` when the caller has it.
    """
    n = jnp.sum(mask) if count is None else count
    k = (n - 1) // 2 + 1  # rank of the lower median
    top = jnp.max(jnp.where(mask, x, 0.0))
    top = jnp.where(top > 0, top, 1.0)
    # masked-out entries at +inf never count as below an edge
    log_x = jnp.where(mask, jnp.log(jnp.maximum(x, top * 10.0 ** (-decades))), jnp.inf)
    hi = jnp.log(top)
    lo = hi - decades * jnp.log(10.0)
    steps = jnp.arange(1, bins + 1, dtype=x.dtype) / bins
    for _ in range(2):
        edges = lo + (hi - lo) * steps
        # counts as a (bins, N) @ (N,) product: one kernel where XLA's CPU reduction
        # takes three (exact: integer counts far below 2^24)
        below = (log_x[None, :] <= edges[:, None]).astype(x.dtype) @ jnp.ones_like(x)
        j = jnp.argmax(below >= k)
        lo, hi = jnp.where(j > 0, edges[jnp.maximum(j - 1, 0)], lo), edges[j]
    return jnp.where(n > 0, jnp.exp(hi), 0.0)


def _det(A):
    """Determinant of a 1x1 to 3x3 matrix given as nested lists of scalars."""
    k = len(A)
    if k == 1:
        return A[0][0]
    if k == 2:
        return A[0][0] * A[1][1] - A[0][1] * A[1][0]
    return (A[0][0] * (A[1][1] * A[2][2] - A[1][2] * A[2][1])
            - A[0][1] * (A[1][0] * A[2][2] - A[1][2] * A[2][0])
            + A[0][2] * (A[1][0] * A[2][1] - A[1][1] * A[2][0]))


def _solve_weighted(F, y, w, k):
    """Weighted least squares ``min Σ w (y - F a)²`` via normal equations; returns
    ``(a, ok)``, ``a`` a list of ``k`` scalars (unstacked, so that XLA fuses them into
    the residual pass), ``ok`` False (and ``a`` = zeros) when the system is singular.

    One matmul gives the normal equations and ``Σ w`` together; the 1x1 to 3x3 system
    is solved by Cramer's rule on scalars with a single division (no LAPACK call,
    no array updates): at this size every separate pass or division is a kernel
    launch, which dominates on CPU. The columns of ``F`` are of order one (see the
    models' ``features``), so the Hadamard ratio ``det(A) / Π diag(A)`` (1 for
    orthogonal columns, 0 for dependent ones) is a scale-free conditioning test;
    with ``A`` the normal matrix over ``Σ w`` (the tests are written without
    dividing: Cramer's rule does not need the normalization).
    """
    ones = jnp.ones_like(y)[:, None]
    lhs = jnp.concatenate([F, ones], axis=1) * w[:, None]
    M = lhs.T @ jnp.concatenate([F, y[:, None], ones], axis=1)  # (k + 1, k + 2)
    A = [[M[i, j] for j in range(k)] for i in range(k)]
    b = [M[i, k] for i in range(k)]
    sw = M[k, k + 1]
    diag = A[0][0]
    for i in range(1, k):
        diag = diag * A[i][i]
    det = _det(A)
    ok = (sw > 0) & (diag > 1e-20 * sw ** k) & (jax.lax.stop_gradient(det) > 1e-6 * diag)
    dets = [_det([[b[r] if c == i else A[r][c] for c in range(k)] for r in range(k)])
            for i in range(k)]
    inv_det = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
    return [di * inv_det for di in dets], ok


def fit_depth_error(camera_depth: jax.Array, lidar_depth: jax.Array, mask: jax.Array, *,
                    column: jax.Array | None = None, model: eqx.Module | None = None,
                    loss: eqx.Module | None = None, iterations: int = 8,
                    min_pairs: int = 20) -> DepthCorrection:
    """Fit ``lidar_depth ≈ model(camera_depth)`` over the pairs where ``mask`` is True.

    camera_depth, lidar_depth: ``(N,)`` metres (entries outside ``mask`` are ignored and
        may be anything, NaN included). mask: ``(N,)`` bool.
    column: ``(N,)`` normalized image column ``x = (u - cx)/fx`` of each pair; needed by
        models with ``uses_column`` (:class:`AffineInverseDepthColumn`), ignored by others.
    model: error model (default :class:`AffineInverseDepth`). loss: robust loss
        (default :class:`Cauchy`); the residual scale (1.4826·median |residual|) is
        re-estimated for the first three solves, then held.
    iterations: static number of reweighting rounds (1 = a single least-squares fit).
    min_pairs: fewer pairs give ``Status.TOO_FEW_PAIRS`` and identity coefficients.

    One set of pairs; pool frames by flattening their pairs, or ``jax.vmap`` per frame.
    """
    model = AffineInverseDepth() if model is None else model
    loss = Cauchy() if loss is None else loss
    if camera_depth.ndim != 1 or camera_depth.shape != lidar_depth.shape \
            or mask.shape != camera_depth.shape:
        raise ValueError(f"camera_depth, lidar_depth and mask must be (N,) arrays of one shape; "
                         f"got {camera_depth.shape}, {lidar_depth.shape}, {mask.shape}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if model.uses_column and (column is None or column.shape != camera_depth.shape):
        raise ValueError(f"{type(model).__name__} needs column=, the (N,) normalized image "
                         f"column (u - cx)/fx of each pair")
    mask = mask & jnp.isfinite(camera_depth) & jnp.isfinite(lidar_depth) \
        & (camera_depth > 0) & (lidar_depth > 0)
    if model.uses_column:
        mask = mask & jnp.isfinite(column)
        column = jnp.where(mask, column, 0.0)
    d = jnp.where(mask, camera_depth, 1.0)
    z = jnp.where(mask, lidar_depth, 1.0)
    y = model.target(z) - model.base(d)
    maskf = mask.astype(d.dtype)
    # the pair count, Σ d and Σ |y| in one matvec (one kernel instead of three passes)
    n, sum_d, sum_abs_y = jnp.stack([maskf, d * maskf, jnp.abs(y) * maskf]) @ jnp.ones_like(d)
    n_safe = jnp.maximum(n, 1.0)
    ref = jax.lax.stop_gradient(sum_d / n_safe)
    ref = jnp.where(n > 0, ref, 1.0)
    F = model.features(d, ref, column)
    k = model.n_coeffs
    # scale floor, relative to the size of the targets (units differ between models)
    floor = 1e-4 * jax.lax.stop_gradient(sum_abs_y / n_safe) + 1e-12

    def scale_of(r):
        return jnp.maximum(1.4826 * _masked_median(jnp.abs(r), mask, count=n), floor)

    def solve(r, scale):
        w = maskf * loss.weight(r / scale)
        a, ok = _solve_weighted(F, y, w, k)
        # elementwise, not a matvec: one fused pass with the solve's scalars
        return y - sum(a[i] * F[:, i] for i in range(k)), jnp.stack(a), ok

    # The first weights come from the residuals of "no correction" (Z = D), so gross
    # outliers never get the pull they would have in an unweighted first fit. The
    # scale is re-estimated for the first three solves, then held (a median per step
    # would cost more than the rest of the fit). The loop is unrolled (``iterations``
    # is static): on CPU a rolled loop's per-step overhead exceeds its small body.
    r = y - (model.target(d) - model.base(d))
    for it in range(iterations):
        if it < 3:
            scale = scale_of(r)
        r, a, ok = solve(r, scale)
    s = scale_of(r)
    status = jnp.where(n < min_pairs, Status.TOO_FEW_PAIRS,
                       jnp.where(ok, Status.OK, Status.ILL_CONDITIONED)).astype(jnp.int32)
    good = status == Status.OK
    coeffs = jnp.where(good, model.physical(a, ref), model.identity(F.dtype))
    n_inliers = jnp.sum(mask & (jnp.abs(r) <= 3.0 * s)).astype(jnp.int32)
    return DepthCorrection(model, coeffs, n.astype(jnp.int32), n_inliers,
                           jnp.where(n > 0, s, 0.0), status)


def apply_correction(depth: jax.Array, correction: DepthCorrection, camera=None, *,
                     column=None) -> jax.Array:
    """Correct every valid (finite, positive) entry of ``depth`` (any shape, metres).

    Invalid entries stay NaN; nothing valid is lost (model outputs are floored to a
    positive depth). Entries are returned unchanged when ``correction.status != OK``.
    Models with ``uses_column`` need the entries' normalized image columns: from
    ``camera`` (the :class:`~jaxfuse.PinholeCamera` of an ``(H, W)`` depth map), or
    ``column`` (broadcast against ``depth``, e.g. ``0.0`` for the image centre).
    """
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(valid, depth, 1.0)
    x = column
    if correction.form.uses_column and column is None:
        if camera is None or depth.shape[-2:] != (camera.height, camera.width):
            raise ValueError(f"{type(correction.form).__name__} needs the pixels' columns: "
                             f"pass the camera of the (H, W) depth map, or column= (got depth "
                             f"of shape {depth.shape})")
        x = (jnp.arange(camera.width, dtype=d.dtype) - camera.cx) / camera.fx
    corrected = correction.form.predict(correction.coeffs, d, x)
    corrected = jnp.where(correction.status == Status.OK, corrected, d)
    return jnp.where(valid, corrected, jnp.nan)

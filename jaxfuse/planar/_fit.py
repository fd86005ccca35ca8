"""Depth-error models, robust losses and the closed-form (IRLS) fit of one to pairs.

A *pair* is the stereo depth ``D`` of a camera point and the lidar depth ``Z`` of the
lidar point it was matched to (metres, camera z). An error model maps ``D`` to a
corrected depth; it is fitted by weighted linear least squares in its own target space,
iterated with the weights of a robust loss (iteratively reweighted least squares).
Each solve is closed form, so the whole fit is jit/vmap/grad-safe.

A model may also use the pair's normalized image column ``x = (u - cx)/fx`` (``x/z``
in the camera frame): :class:`AffineInverseDepthColumn` does, to model the disparity
error of a slightly mis-rectified rig, which grows with ``x²``.

The robust fit is guarded (``fallback=True``): coefficients the pairs determine poorly
are held at their identity values, and a fit that does not beat "no correction" on the
pairs is not applied; :class:`Status` says which happened.

Models and losses are small immutable pytrees: swap ``QuadraticDepth`` for
``AffineInverseDepth`` or ``Cauchy`` for ``Huber`` without changing other code.
"""

from __future__ import annotations

import functools
import numbers

import equinox as eqx
import jax
import jax.numpy as jnp

from .._losses import cauchy_rho, cauchy_weight, huber_rho, huber_weight
from .._status import Status

__all__ = [
    "AffineInverseDepth", "AffineInverseDepthColumn", "Cauchy", "DepthCorrection", "Huber",
    "InverseDepthOffset", "LeastSquares",
    "QuadraticDepth", "DEFAULT_MAX_DEPTH", "ERROR_MODELS", "apply_correction",
    "error_model", "fit_depth_error",
]


DEFAULT_MAX_DEPTH = 1000.0
"""Metres beyond which a corrected pixel is returned invalid (NaN): a disparity of
0.39 px on KITTI (f·B = 387 m·px), beyond any trustworthy stereo depth there. For a
rig of your own, ``f·B / d_min`` with ``d_min`` its smallest trustworthy disparity."""


# --------------------------------------------------------------------------- models


class QuadraticDepth(eqx.Module):
    """The paper's model ``Z = c·D² + d·D + e``; coefficients ``(c, d, e)``.

    Fitted in the centred variable ``t = D/ref - 1`` (``ref`` the mean pair depth)
    for conditioning in float32, then converted to ``(c, d, e)``.
    """

    n_coeffs = 3
    uses_column = False
    offset_index = 2  # the constant term (the first IRLS solve fits only it)

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([0.0, 1.0, 0.0], dtype=dtype)

    def identity_features(self, ref):
        """The identity in the coefficients of :meth:`features`."""
        return [0.0 * ref, ref, ref]

    def guards(self, ref):
        return {}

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

    def predict(self, coeffs, d, x=None, *, max_depth=DEFAULT_MAX_DEPTH, far_depth=None):
        """Corrected depth of positive depths ``d`` (any shape); NaN where the
        quadratic is not positive or at least ``max_depth`` (metres). ``far_depth`` is
        not used: the quadratic is applied as fitted, everywhere."""
        z = (coeffs[0] * d + coeffs[1]) * d + coeffs[2]
        return jnp.where((z > 0) & (z < max_depth), z, jnp.nan)


def _scale_guard(max_scale_se, ref) -> dict:
    """The guard on ``α`` (coefficient 0, in feature units ``α = a₀·ref``), if any."""
    return {} if max_scale_se is None else {"scale": (0, max_scale_se / ref)}


class AffineInverseDepth(eqx.Module):
    """``1/Z = α/D + β``; coefficients ``(α, β)``.

    Exact for a disparity offset δ (``α = 1``, ``β = δ/(f·B)``) and for a baseline
    scale ``s`` (``α = s``, ``β = 0``); residuals are in inverse depth (1/m), where
    stereo noise is roughly uniform.

    max_scale_se: when the standard error of ``α`` (from the weighted normal
    equations, residual scale as σ) exceeds it, e.g. for pairs of a narrow depth
    range, ``α`` is fixed to 1 (None: never).
    """

    max_scale_se: float | None = eqx.field(static=True, default=0.02)

    n_coeffs = 2
    uses_column = False
    offset_index = 1

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([1.0, 0.0], dtype=dtype)

    def identity_features(self, ref):
        return [1.0 / ref, 1.0 / ref]

    def guards(self, ref):
        """``{name: (coefficient index, largest standard error)}`` in the units of
        :meth:`features` (``α = a₀·ref``): a coefficient with a larger standard error
        is held at its identity value instead (:attr:`Status.SCALE_FIXED`)."""
        return _scale_guard(self.max_scale_se, ref)

    def target(self, z):
        return 1.0 / z

    def features(self, d, ref, x=None):
        t = ref / d - 1.0
        return jnp.stack([t, jnp.ones_like(t)], axis=-1)

    def physical(self, a, ref):
        return jnp.stack([a[0] * ref, a[1] - a[0]])

    def base(self, d):
        return jnp.zeros_like(d)

    def predict(self, coeffs, d, x=None, *, max_depth=DEFAULT_MAX_DEPTH, far_depth=None):
        """Corrected depth of positive depths ``d``; NaN where the corrected inverse
        depth is at most ``1/max_depth``. Beyond ``far_depth`` (metres, None: nowhere)
        the correction is the relative one at ``far_depth``: ``β`` enters as
        ``β·min(D, far_depth)/D``, so the inverse-depth shift tapers to 0 at infinity."""
        return _from_denominator(d, coeffs[0] + coeffs[1] * _upto(d, far_depth), max_depth)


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

    max_scale_se, max_column_se: standard errors above which ``α`` is fixed to 1 and
    ``γ`` to 0 (pairs of a narrow depth range, or from one side of the image only);
    the default γ limit, 0.003 /m, is about 0.7 px of disparity at a KITTI image border.
    """

    max_scale_se: float | None = eqx.field(static=True, default=0.02)
    max_column_se: float | None = eqx.field(static=True, default=0.003)  # 1/m

    n_coeffs = 3
    uses_column = True
    offset_index = 1

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([1.0, 0.0, 0.0], dtype=dtype)

    def identity_features(self, ref):
        return [1.0 / ref, 1.0 / ref, 0.0 * ref]

    def guards(self, ref):
        """As :meth:`AffineInverseDepth.guards`, plus ``γ`` (:attr:`Status.COLUMN_DROPPED`,
        both: :attr:`Status.OFFSET_ONLY`)."""
        out = _scale_guard(self.max_scale_se, ref)
        if self.max_column_se is not None:
            out["column"] = (2, self.max_column_se + 0.0 * ref)
        return out

    def target(self, z):
        return 1.0 / z

    def features(self, d, ref, x=None):
        t = ref / d - 1.0
        return jnp.stack([t, jnp.ones_like(t), x * x], axis=-1)

    def physical(self, a, ref):
        return jnp.stack([a[0] * ref, a[1] - a[0], a[2]])

    def base(self, d):
        return jnp.zeros_like(d)

    def predict(self, coeffs, d, x=None, *, max_depth=DEFAULT_MAX_DEPTH, far_depth=None):
        """As :meth:`AffineInverseDepth.predict`; ``x`` is broadcast, e.g. ``(W,)``."""
        return _from_denominator(d, coeffs[0] + (coeffs[1] + coeffs[2] * x * x)
                                 * _upto(d, far_depth), max_depth)


class InverseDepthOffset(eqx.Module):
    """``1/Z = 1/D + β`` (a pure disparity offset, ``β = δ/(f·B)``); coefficients ``(β,)``.

    One parameter: the safest model when the pairs span a narrow depth range, but a
    baseline error is only approximated.
    """

    n_coeffs = 1
    uses_column = False
    offset_index = 0

    def identity(self, dtype=jnp.float32) -> jax.Array:
        return jnp.array([0.0], dtype=dtype)

    def identity_features(self, ref):
        return [0.0 * ref]

    def guards(self, ref):
        return {}

    def target(self, z):
        return 1.0 / z

    def features(self, d, ref, x=None):
        return jnp.ones_like(d)[..., None]

    def physical(self, a, ref):
        return a

    def base(self, d):
        return 1.0 / d

    def predict(self, coeffs, d, x=None, *, max_depth=DEFAULT_MAX_DEPTH, far_depth=None):
        """As :meth:`AffineInverseDepth.predict`."""
        return _from_denominator(d, 1.0 + coeffs[0] * _upto(d, far_depth), max_depth)


ERROR_MODELS = {"affine-inverse-column": AffineInverseDepthColumn,
                "affine-inverse": AffineInverseDepth, "offset": InverseDepthOffset,
                "quadratic": QuadraticDepth}
"""The error models by name (the names ``jaxfuse correct --model`` takes)."""


def error_model(name: str | None):
    """A fresh error model with its default settings for a name of :data:`ERROR_MODELS`
    (``"affine-inverse-column"``, ...), or None for ``None`` (the method's own model).
    An unknown name raises ``ValueError`` listing the known ones."""
    if name is None:
        return None
    if name not in ERROR_MODELS:
        raise ValueError(f"unknown error model {name!r}; choose one of "
                         f"{', '.join(ERROR_MODELS)}")
    return ERROR_MODELS[name]()


def _upto(d, far_depth):
    """``d`` capped at ``far_depth`` (None: not capped)."""
    return d if far_depth is None else jnp.minimum(d, far_depth)


def _from_denominator(d, den, max_depth):
    """``d / den`` (the corrected depth, ``den = d · corrected inverse depth``) with one
    division per entry (the full-map apply is bound by it); NaN where the corrected
    inverse depth is at most ``1/max_depth`` (beyond range, at infinity or behind)."""
    beyond = den * max_depth <= d
    return jnp.where(beyond, jnp.nan, d / jnp.where(beyond, 1.0, den))


# --------------------------------------------------------------------------- losses


class LeastSquares(eqx.Module):
    """Plain squared loss: every pair has weight 1 (the paper's fit)."""

    def weight(self, u):
        return jnp.ones_like(u)

    def rho(self, u):
        return 0.5 * u * u


class Huber(eqx.Module):
    """Huber loss; ``k`` in units of the residual scale (1.345: 95 % efficiency)."""

    k: float = eqx.field(static=True, default=1.345)

    def weight(self, u):
        return huber_weight(u, self.k)

    def rho(self, u):
        return huber_rho(u, self.k)


class Cauchy(eqx.Module):
    """Cauchy (Lorentzian) loss; ``c`` in units of the residual scale."""

    c: float = eqx.field(static=True, default=2.3849)

    def weight(self, u):
        return cauchy_weight(u, self.c)

    def rho(self, u):
        return cauchy_rho(u, self.c)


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
    far_depth: metres; beyond it an inverse-depth model applies the relative correction
        it has at ``far_depth`` (see :meth:`AffineInverseDepth.predict`): the 95th
        percentile of the pairs' stereo depths in the guarded fit, so the correction is
        not extrapolated past what the pairs saw; ``inf`` (never) in the plain fit.
    """

    form: eqx.Module
    coeffs: jax.Array
    n_pairs: jax.Array
    n_inliers: jax.Array
    residual_scale: jax.Array
    status: jax.Array
    far_depth: jax.Array = float("inf")

    def __call__(self, depth: jax.Array, *, camera=None, column=None,
                 max_depth: float = None) -> jax.Array:
        """Corrected depth for an array of depths; see :func:`apply_correction`."""
        return apply_correction(depth, self, camera=camera, column=column,
                                max_depth=DEFAULT_MAX_DEPTH if max_depth is None else max_depth)


def _masked_median(x, mask, *, count=None):
    """Lower median of the non-negative ``x[mask]`` to about 2 % (0 when empty); see
    :func:`_masked_quantile`."""
    return _masked_quantile(x, mask, 0.5, count=count)


def _masked_quantile(x, mask, q: float, *, count=None, passes: int = 2, bins: int = 32,
                     decades: float = 8.0):
    """The lower ``q`` quantile (``sorted[floor(q·(n-1))]``) of the non-negative
    ``x[mask]``, to about 2 % with 2 ``passes`` (0.06 % with 3); 0 when empty.

    Passes of a log-spaced histogram (``decades`` below the maximum, ``bins`` bins
    each) instead of a sort: XLA's CPU sort costs more than the whole rest of an IRLS
    step. Its value moves with ``max(x)`` (the bin edges do), and so does its
    gradient. ``count``: ``sum(mask)`` when the caller has it.
    """
    n = jnp.sum(mask) if count is None else count
    k = jnp.floor(q * (n - 1)) + 1  # rank of the lower quantile
    top = jnp.max(jnp.where(mask, x, 0.0))
    top = jnp.where(top > 0, top, 1.0)
    # masked-out entries at +inf never count as below an edge
    log_x = jnp.where(mask, jnp.log(jnp.maximum(x, top * 10.0 ** (-decades))), jnp.inf)
    hi = jnp.log(top)
    lo = hi - decades * jnp.log(10.0)
    steps = jnp.arange(1, bins + 1, dtype=x.dtype) / bins
    for _ in range(passes):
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


def _gram(F, y, w):
    """``M = [F, 1]ᵀ W [F, y, 1]``, ``(k + 1, k + 2)``: the normal equations and ``Σ w``
    in one matmul (at this size every separate pass is a kernel launch, which
    dominates on CPU)."""
    ones = jnp.ones_like(y)[:, None]
    lhs = jnp.concatenate([F, ones], axis=1) * w[:, None]
    return lhs.T @ jnp.concatenate([F, y[:, None], ones], axis=1)


def _select(p, x, y):
    """``x`` where ``p`` else ``y``; ``p`` a Python bool (decided when tracing) or traced."""
    if isinstance(p, bool):
        return x if p else y
    return jnp.where(p, x, y)


def _solve(M, k, fixed, pinned):
    """Weighted least squares from the normal equations ``M`` (see :func:`_gram`), the
    coefficients with ``pinned[i]`` (Python or traced bools) held at ``fixed[i]``;
    returns ``(a, ok)``, ``a`` a list of ``k`` scalars (unstacked, so that XLA fuses
    them into the residual pass), ``ok`` False (and ``a`` = ``fixed``) when singular.

    A pinned coefficient's equation is replaced by ``Σw·aᵢ = Σw·fixedᵢ`` (its column
    moved to the right-hand side), so one 3x3 solve serves every choice of pins, and
    a traced choice costs no extra solve. The system is solved by Cramer's rule on
    scalars with a single division (no LAPACK call, no array updates). The columns of
    ``F`` are of order one (see the models' ``features``), so the Hadamard ratio
    ``det(A) / Π diag(A)`` (1 for orthogonal columns, 0 for dependent ones) is a
    scale-free conditioning test, with ``A`` the normal matrix over ``Σ w`` (written
    without dividing: Cramer's rule does not need the normalization).
    """
    sw = M[k, k + 1]
    A = [[_select(pinned[i], sw, M[i, i]) if i == j
          else _select(pinned[i] | pinned[j], 0.0 * sw, M[i, j]) for j in range(k)]
         for i in range(k)]
    b = [_select(pinned[i], sw * fixed[i],
                 M[i, k] - sum(_select(pinned[j], M[i, j] * fixed[j], 0.0 * sw)
                               for j in range(k) if j != i)) for i in range(k)]
    diag = A[0][0]
    for i in range(1, k):
        diag = diag * A[i][i]
    det = _det(A)
    ok = (sw > 0) & (diag > 1e-20 * sw ** k) & (jax.lax.stop_gradient(det) > 1e-6 * diag)
    inv_det = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
    a = []
    for i in range(k):
        d_i = _det([[b[r] if c == i else A[r][c] for c in range(k)] for r in range(k)])
        a.append(_select(pinned[i], fixed[i], jnp.where(ok, d_i * inv_det, fixed[i])))
    return a, ok


def _standard_errors(M, k, ok, sigma, indices):
    """Standard errors of the coefficients ``indices`` of a weighted least-squares fit
    with normal matrix ``M[:k, :k]`` and residual scale ``sigma``: ``σ·sqrt((A⁻¹)ᵢᵢ)``
    (a cofactor over the determinant); +inf where the fit is singular."""
    A = [[M[i, j] for j in range(k)] for i in range(k)]
    det = _det(A)
    safe = ok & (det > 0)
    out = {}
    for i in indices:
        minor = [[A[r][c] for c in range(k) if c != i] for r in range(k) if r != i]
        cof = _det(minor) if k > 1 else jnp.ones_like(det)
        var = jnp.where(safe, cof / jnp.where(safe, det, 1.0), jnp.inf)
        out[i] = sigma * jnp.sqrt(jnp.maximum(var, 0.0))
    return out


def _computed_once(x):
    """The vector ``x`` unchanged, through a reduction. XLA (CPU) fuses the long chain
    of scalar ops behind a fit's coefficients and status into the full-map apply and
    repeats it for every pixel (a vmapped batch of KITTI frames ran 30-50 % slower); a
    reduction over a real axis ends a fusion (XLA drops an optimization barrier
    before fusing, and simplifies reductions over one element)."""
    return jnp.sum(jnp.diag(x), axis=1)


def fit_depth_error(camera_depth: jax.Array, lidar_depth: jax.Array, mask: jax.Array, *,
                    column: jax.Array | None = None, model: eqx.Module | None = None,
                    loss: eqx.Module | None = None, iterations: int = 8,
                    min_pairs: int = 20, fallback: bool = True) -> DepthCorrection:
    """Fit ``lidar_depth ≈ model(camera_depth)`` over the pairs where ``mask`` is True.

    camera_depth, lidar_depth: ``(N,)`` metres (entries outside ``mask`` are ignored and
        may be anything, NaN included). mask: ``(N,)`` bool.
    column: ``(N,)`` normalized image column ``x = (u - cx)/fx`` of each pair; needed by
        models with ``uses_column`` (:class:`AffineInverseDepthColumn`), ignored by others.
    model: error model (default :class:`AffineInverseDepth`). loss: robust loss
        (default :class:`Cauchy`); the residual scale (1.4826·median |residual|) is
        re-estimated for the first three solves, then held. With more than one
        iteration the first solve fits only the model's constant term (a robust
        location start: an injected offset does not inflate the first scale).
    iterations: static number of reweighting rounds (1 = a single least-squares fit).
    min_pairs: fewer pairs give ``Status.TOO_FEW_PAIRS`` and identity coefficients.
    fallback: guard the fit (robust method): a coefficient the pairs determine poorly
        (standard error above the model's ``guards`` limit, e.g. ``α`` from a narrow
        depth range) is held at its identity value, the status says which
        (``SCALE_FIXED``, ``COLUMN_DROPPED``, ``OFFSET_ONLY``); and when the fitted
        model's robust loss on the pairs, plus one per free coefficient (as AIC), is
        not below that of "no correction", identity with ``Status.NO_GAIN``.
        Also, beyond the 95th percentile of the pairs' stereo depths the guarded
        correction is not extrapolated: it applies the relative correction it has there
        (``DepthCorrection.far_depth``), so a fit to a narrow band of depths cannot
        move far pixels by more than it moves the farthest pairs.
        False: the plain fit (the paper's), applied as fitted at every depth.

    One set of pairs; pool frames by flattening their pairs, or ``jax.vmap`` per frame.
    """
    model = AffineInverseDepth() if model is None else model
    loss = Cauchy() if loss is None else loss
    for name, part in (("model", model), ("loss", loss)):  # e.g. P.Cauchy(), not "cauchy"
        if not isinstance(part, eqx.Module):
            raise ValueError(f"{name} must be a jaxfuse.planar model or loss instance, got "
                             f"{part!r}")
    camera_depth, lidar_depth, mask = (jnp.asarray(a) for a in (camera_depth, lidar_depth, mask))
    column = None if column is None else jnp.asarray(column)
    _check_fit_inputs(camera_depth, lidar_depth, mask, column, model, iterations)
    if not isinstance(min_pairs, numbers.Integral) or isinstance(min_pairs, bool) \
            or min_pairs < 1:
        raise ValueError(f"min_pairs must be an int >= 1, got {min_pairs!r}")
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
    a_id = model.identity_features(ref)
    # scale floor, relative to the size of the targets (units differ between models)
    floor = 1e-4 * jax.lax.stop_gradient(sum_abs_y / n_safe) + 1e-12

    def scale_of(r):
        return jnp.maximum(1.4826 * _masked_median(jnp.abs(r), mask, count=n), floor)

    def residual(a):  # elementwise, not a matvec: one fused pass with the solve's scalars
        return y - sum(a[i] * F[:, i] for i in range(k))

    r_id = residual(a_id)
    a, r, M, ok, scale = _irls(F, y, maskf, model, loss, a_id, r_id, residual, scale_of,
                               iterations)
    code = jnp.where(ok, Status.OK, Status.ILL_CONDITIONED)
    n_free = k
    guards = model.guards(ref) if fallback else {}
    if guards:
        a, code, n_free = _guard(M, k, ok, scale, a, a_id, guards, code)
        r = residual(a)
    if fallback:
        code = _no_gain(loss, r, r_id, scale, maskf, n_free, code)
    status = jnp.where(n < min_pairs, Status.TOO_FEW_PAIRS, code).astype(jnp.int32)
    s = scale_of(r)
    coeffs = jnp.where(Status.corrects(status), model.physical(jnp.stack(a), ref),
                       model.identity(F.dtype))
    n_inliers = jnp.sum(mask & (jnp.abs(r) <= 3.0 * s)).astype(jnp.int32)
    packed = _computed_once(jnp.concatenate([coeffs, status.astype(coeffs.dtype)[None]]))
    coeffs, status = packed[:-1], packed[-1].astype(jnp.int32)
    far_depth = _far_depth(d, mask, n) if fallback else jnp.asarray(jnp.inf, d.dtype)
    return DepthCorrection(model, coeffs, n.astype(jnp.int32), n_inliers,
                           jnp.where(n > 0, s, 0.0), status, far_depth)


def _far_depth(d, mask, n, quantile: float = 0.95):
    """The ``quantile`` of the masked depths ``d`` (``n`` of them) to 0.06 %; ``inf``
    when none."""
    far = _masked_quantile(jax.lax.stop_gradient(d), mask, quantile, count=n, passes=3)
    return jnp.where(n > 0, far, jnp.inf)


def _check_fit_inputs(camera_depth, lidar_depth, mask, column, model, iterations) -> None:
    if camera_depth.ndim != 1 or camera_depth.shape != lidar_depth.shape \
            or mask.shape != camera_depth.shape:
        raise ValueError(f"camera_depth, lidar_depth and mask must be (N,) arrays of one shape; "
                         f"got {camera_depth.shape}, {lidar_depth.shape}, {mask.shape}")
    if camera_depth.size == 0:  # (numpy's "zero-size array to reduction operation max")
        raise ValueError("no pairs to fit (N = 0); pad with mask False to a fixed length")
    if not isinstance(iterations, numbers.Integral) or isinstance(iterations, bool) \
            or iterations < 1:
        raise ValueError(f"iterations must be an int >= 1 (static), got {iterations!r}")
    if model.uses_column and (column is None or column.shape != camera_depth.shape):
        raise ValueError(f"{type(model).__name__} needs column=, the (N,) normalized image "
                         f"column (u - cx)/fx of each pair")


def _irls(F, y, maskf, model, loss, a_id, r_id, residual, scale_of, iterations: int):
    """Iteratively reweighted least squares: ``(coefficients, their residuals, last
    normal equations, last solve ok, residual scale)``.

    The first weights come from the residuals of "no correction" (Z = D), so gross
    outliers never get the pull they would have in an unweighted first fit; the first
    solve then fits the constant term alone. The scale is re-estimated for the first
    three solves, then held (a median per step would cost more than the rest of the
    fit). The loop is unrolled (``iterations`` is static): on CPU a rolled loop's
    per-step overhead exceeds its small body.
    """
    k = model.n_coeffs
    r, a = r_id, list(a_id)
    for it in range(iterations):
        if it < 3:
            scale = scale_of(r)
        M = _gram(F, y, maskf * loss.weight(r / scale))
        start = it == 0 and iterations > 1
        a_new, ok = _solve(M, k, a_id, [start and i != model.offset_index for i in range(k)])
        a = [jnp.where(ok, an, ao) for an, ao in zip(a_new, a)] if it else a_new
        r = residual(a)
    return a, r, M, ok, scale


def _guard(M, k: int, ok, scale, a, a_id, guards: dict, code):
    """Hold every guarded coefficient whose standard error in the full fit is above its
    limit (holding one only sharpens the others) and refit from the same normal
    equations: ``(coefficients, status, number of free coefficients)``; the status
    says which were held."""
    se = _standard_errors(jax.lax.stop_gradient(M), k, ok, scale,
                          [i for i, _ in guards.values()])
    drop = {name: se[i] > limit for name, (i, limit) in guards.items()}
    held = {i: drop[name] for name, (i, _) in guards.items()}
    a_red, ok_red = _solve(M, k, a_id, [held.get(i, False) for i in range(k)])
    reduced = functools.reduce(jnp.logical_or, drop.values())
    a = [jnp.where(reduced, x, ao) for x, ao in zip(a_red, a)]
    which = sum(jnp.where(drop[name], bit, 0) for name, bit in _GUARD_BITS.items()
                if name in drop)
    code = jnp.where(reduced, jnp.where(ok_red, jnp.asarray(_REDUCED)[which],
                                              Status.ILL_CONDITIONED),
                     code)
    n_free = k - sum(d.astype(jnp.int32) for d in drop.values())
    return a, code, n_free


def _no_gain(loss, r, r_id, scale, maskf, n_free, code):
    """"Do no harm": ``Status.NO_GAIN`` when the fit's robust loss on the pairs, plus one
    per free coefficient (as AIC), is not below that of no correction (at the fit's
    scale)."""
    loss_fit, loss_id = jnp.stack([loss.rho(r / scale), loss.rho(r_id / scale)]) @ maskf
    return jnp.where((code != Status.ILL_CONDITIONED) & (loss_fit + n_free >= loss_id),
                     Status.NO_GAIN, code)


# held coefficients (sum of guard bits) -> status
_GUARD_BITS = {"scale": 1, "column": 2}
_REDUCED = (Status.OK, Status.SCALE_FIXED, Status.COLUMN_DROPPED, Status.OFFSET_ONLY)


def apply_correction(depth: jax.Array, correction: DepthCorrection, *, camera=None,
                     column=None, max_depth: float = DEFAULT_MAX_DEPTH) -> jax.Array:
    """Correct every valid (finite, positive) entry of ``depth`` (any shape, metres),
    beyond ``correction.far_depth`` with the relative correction at that depth.

    Invalid entries stay NaN, and so do entries the correction puts beyond range: at or
    beyond ``max_depth`` metres, at infinity or behind the camera (corrected inverse
    depth at most ``1/max_depth``); nothing else valid is lost and no sentinel depth is
    returned. Unless ``Status.corrects(correction.status)`` entries are returned as they
    are, those at or beyond ``max_depth`` NaN as well (a stereo depth of kilometres
    passes uncorrected no more than corrected).
    Models with ``uses_column`` need the entries' normalized image columns: from
    ``camera`` (the :class:`~jaxfuse.PinholeCamera` of an ``(H, W)`` depth map), or
    ``column`` (broadcast against ``depth``, e.g. ``0.0`` for the image centre).
    """
    if isinstance(max_depth, (int, float)) and not max_depth > 0:  # may also be traced
        raise ValueError(f"max_depth must be > 0 metres, got {max_depth}")
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(valid, depth, 1.0)
    x = column
    if correction.form.uses_column and column is None:
        if camera is None or depth.shape[-2:] != (camera.height, camera.width):
            raise ValueError(f"{type(correction.form).__name__} needs the pixels' columns: "
                             f"pass the camera of the (H, W) depth map, or column= (got depth "
                             f"of shape {depth.shape})")
        x = (jnp.arange(camera.width, dtype=d.dtype) - camera.cx) / camera.fx
    corrected = correction.form.predict(correction.coeffs, d, x, max_depth=max_depth,
                                        far_depth=correction.far_depth)
    kept = jnp.where(d < max_depth, d, jnp.nan)
    corrected = jnp.where(Status.corrects(correction.status), corrected, kept)
    return jnp.where(valid, corrected, jnp.nan)

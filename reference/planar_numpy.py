"""Vectorized numpy implementation of the planar correction steps.

The reference for the tests (``tests/test_planar*.py``) and the baseline of the speed
benchmark (``benchmarks/planar_speed.py``). It follows the same rules as
``jaxfuse.planar`` (same windows, candidates, fallbacks, IRLS schedule) in float64
numpy, written independently of the JAX code.
"""

from __future__ import annotations

import numpy as np


def unproject(depth, fx, fy, cx, cy):
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    valid = np.isfinite(depth) & (depth > 0)
    d = np.where(valid, depth, 0.0)
    return np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], axis=-1), valid


def fit_plane(points, valid):
    p = points[valid]
    c = p.mean(axis=0)
    _, vecs = np.linalg.eigh((p - c).T @ (p - c) / len(p))
    n = vecs[:, 0]
    n = -n if n[1] > 0 else n
    return n, float(n @ c)


def angular_step(points, valid):
    b = np.sort(np.arctan2(points[valid, 0], points[valid, 2]))
    g = np.diff(b)
    g = np.sort(g[g > 0])
    return float(g[(len(g) - 1) // 2]) if len(g) else 0.0


def window_match(depth, cam, points, valid, *, band=0.1, step=None, max_candidates=64):
    """The paper's step (a). Returns camera_x, camera_depth, matched (N,)."""
    cloud, cvalid = unproject(depth, *cam)
    n, off = fit_plane(points, valid)
    sl = cvalid & (np.abs(cloud @ n - off) <= band)
    sp = cloud[sl]
    order = np.argsort(sp[:, 0], kind="stable")
    sx, sz = sp[order, 0], sp[order, 2]
    a, b = points[:, 0], points[:, 2]
    step = angular_step(points, valid) if step is None else step
    half = np.hypot(a, b) * step
    lo = np.searchsorted(sx, a - half, side="left")
    hi = np.searchsorted(sx, a + half, side="right")
    k = max_candidates
    stride = np.maximum(1, -(-(hi - lo) // k))
    cand = lo[:, None] + stride[:, None] * np.arange(k)
    ok = cand < hi[:, None]
    cand = np.minimum(cand, max(len(sx) - 1, 0))
    if len(sx) == 0:
        return np.zeros(len(a)), np.zeros(len(a)), np.zeros(len(a), bool)
    d2 = np.where(ok, (sx[cand] - a[:, None]) ** 2 + (sz[cand] - b[:, None]) ** 2, np.inf)
    best = np.argmin(d2, axis=1)
    rows = np.arange(len(a))
    matched = valid & ok[:, 0]
    return (np.where(matched, sx[cand][rows, best], 0.0),
            np.where(matched, sz[cand][rows, best], 0.0), matched)


def fill_missing(lidar_x, lidar_depth, camera_x, camera_depth, matched, valid, *,
                 min_separation=1e-3):
    """The paper's step (b). Returns filled camera_x, camera_depth and filled mask."""
    idx = np.flatnonzero(matched)
    filled = valid & ~matched & (len(idx) >= 3)
    cx, cz = camera_x.copy(), camera_depth.copy()
    if not filled.any():
        return cx, cz, filled
    q = np.flatnonzero(filled)
    # three nearest matched depths: brute force over the matched set, vectorized
    gap = np.abs(lidar_depth[idx][None, :] - lidar_depth[q][:, None])
    near = idx[np.argsort(gap, axis=1, kind="stable")[:, :3]]
    xs, zs, x = camera_x[near], camera_depth[near], lidar_x[q]
    sep = np.abs(xs[:, [0, 0, 1]] - xs[:, [1, 2, 2]]).min(axis=1)
    distinct = sep >= min_separation
    parabola = np.zeros(len(q))
    for k in range(3):  # Lagrange form
        i, j = [m for m in range(3) if m != k]
        den = np.where(distinct, (xs[:, k] - xs[:, i]) * (xs[:, k] - xs[:, j]), 1.0)
        parabola += zs[:, k] * (x - xs[:, i]) * (x - xs[:, j]) / den
    span = zs.max(axis=1) - zs.min(axis=1)
    sane = distinct & (parabola >= zs.min(axis=1) - span) & (parabola <= zs.max(axis=1) + span)
    value = np.where(sane, parabola, zs.mean(axis=1))
    cx[q], cz[q] = x, value
    return cx, cz, filled


def sample_depth(depth, uv):
    h, w = depth.shape
    # the last column / row is inside, sampled from the cell to its left / above
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    j0 = np.clip(np.floor(uv[:, 0]), 0, w - 2).astype(int)
    i0 = np.clip(np.floor(uv[:, 1]), 0, h - 2).astype(int)
    fu, fv = uv[:, 0] - j0, uv[:, 1] - i0
    c = np.stack([depth[i0, j0], depth[i0, j0 + 1], depth[i0 + 1, j0], depth[i0 + 1, j0 + 1]], 1)
    good = np.isfinite(c) & (c > 0)
    inv = np.where(good, 1.0 / np.where(good, c, 1.0), 0.0)
    s = (inv[:, 0] * (1 - fu) + inv[:, 1] * fu) * (1 - fv) \
        + (inv[:, 2] * (1 - fu) + inv[:, 3] * fu) * fv
    ok = inside & good.all(axis=1) & (s > 0)
    return 1.0 / np.where(ok, s, 1.0), ok


def local_depth_ratio(depth, uv, *, radius=2):
    """max/min depth in the (2r+1)^2 window around each rounded pixel; inf if one is
    invalid or outside the image."""
    h, w = depth.shape
    off = np.arange(-radius, radius + 1)
    rows = np.rint(uv[:, 1]).astype(int)[:, None] + off
    cols = np.rint(uv[:, 0]).astype(int)[:, None] + off
    inside = (((rows >= 0) & (rows < h))[:, :, None]
              & ((cols >= 0) & (cols < w))[:, None, :]).reshape(len(uv), -1)
    win = depth[np.clip(rows, 0, h - 1)[:, :, None],
                np.clip(cols, 0, w - 1)[:, None, :]].reshape(len(uv), -1)
    good = inside & np.isfinite(win) & (win > 0)
    win = np.where(good, win, 1.0)
    return np.where(good.all(axis=1), win.max(axis=1) / win.min(axis=1), np.inf)


def projection_match(depth, cam, points, valid, *, max_rel_diff=0.3, min_depth=1.0,
                     max_depth=80.0, max_edge=0.05, edge_radius=2):
    fx, fy, cx, cy = cam
    h, w = depth.shape
    z = points[:, 2]
    front = z > 0.05
    zs = np.where(front, z, 1.0)
    uv = np.stack([fx * points[:, 0] / zs + cx, fy * points[:, 1] / zs + cy], axis=1)
    in_img = front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) \
        & (uv[:, 1] <= h - 0.5)
    d, ok = sample_depth(depth, uv)
    if max_edge is not None:  # not at a stereo depth edge
        ok &= local_depth_ratio(depth, uv, radius=edge_radius) <= 1.0 + max_edge
    matched = valid & in_img & ok & (z >= min_depth) & (z <= max_depth) \
        & (np.abs(d / zs - 1) <= max_rel_diff)
    return d, z, matched


# ----------------------------------------------------------------------------- fit

MODELS = {
    # name: (features(d, x), target(z), base(d), identity coefficients, index of the
    # constant term, guarded coefficients {name: (index, largest standard error)});
    # x: the pair's normalized image column (u - cx)/fx
    "quadratic": (lambda d, x: np.stack([d * d, d, np.ones_like(d)], 1), lambda z: z,
                  lambda d: 0.0 * d, np.array([0.0, 1.0, 0.0]), 2, {}),
    "affine_inverse": (lambda d, x: np.stack([1 / d, np.ones_like(d)], 1), lambda z: 1 / z,
                       lambda d: 0.0 * d, np.array([1.0, 0.0]), 1, {"scale": (0, 0.02)}),
    "affine_inverse_column": (lambda d, x: np.stack([1 / d, np.ones_like(d), x * x], 1),
                              lambda z: 1 / z, lambda d: 0.0 * d, np.array([1.0, 0.0, 0.0]),
                              1, {"scale": (0, 0.02), "column": (2, 0.003)}),
    "inverse_offset": (lambda d, x: np.ones_like(d)[:, None], lambda z: 1 / z,
                       lambda d: 1 / d, np.array([0.0]), 0, {}),
}
# status codes (jaxfuse.planar.Status)
OK, TOO_FEW_PAIRS, ILL_CONDITIONED, NO_GAIN = 0, 1, 2, 6
REDUCED = {frozenset(["scale"]): 3, frozenset(["column"]): 4,
           frozenset(["scale", "column"]): 5}


def _weight(loss, u):
    if loss == "l2":
        return np.ones_like(u)
    if loss == "cauchy":
        return 1.0 / (1.0 + (u / 2.3849) ** 2)
    if loss == "huber":
        a = np.abs(u)
        return np.where(a <= 1.345, 1.0, 1.345 / np.maximum(a, 1.345))
    raise ValueError(loss)


def _rho(loss, u):
    if loss == "l2":
        return 0.5 * u * u
    if loss == "cauchy":
        return 0.5 * 2.3849**2 * np.log1p((u / 2.3849) ** 2)
    a = np.abs(u)
    return np.where(a <= 1.345, 0.5 * u * u, 1.345 * (a - 0.5 * 1.345))


def _solve(F, y, w, a_fixed, free):
    """Weighted least squares over the columns ``free``, the others at ``a_fixed``."""
    a = a_fixed.copy()
    held = [j for j in range(len(a)) if j not in free]
    rhs = y - F[:, held] @ a_fixed[held]
    Fw = F[:, free] * w[:, None]
    A = Fw.T @ F[:, free]
    if np.linalg.cond(A) > 1e8:
        return a_fixed.copy(), False
    a[free] = np.linalg.solve(A, Fw.T @ rhs)
    return a, True


def fit(camera_depth, lidar_depth, mask, *, column=None, model="affine_inverse",
        loss="cauchy", iterations=8, min_pairs=20, fallback=True):
    """IRLS as in ``jaxfuse.planar.fit_depth_error``: returns (coeffs, status, scale).
    column: (N,) normalized image column of each pair (for ``affine_inverse_column``)."""
    features, target, base, identity, offset_index, guards = MODELS[model]
    column = np.zeros_like(camera_depth) if column is None else column
    m = mask & np.isfinite(camera_depth) & np.isfinite(lidar_depth) & (camera_depth > 0) \
        & (lidar_depth > 0) & np.isfinite(column)
    d, z = camera_depth[m].astype(np.float64), lidar_depth[m].astype(np.float64)
    if len(d) < min_pairs:
        return identity, TOO_FEW_PAIRS, 0.0
    F, y = features(d, column[m].astype(np.float64)), target(z) - base(d)
    k = F.shape[1]
    floor = 1e-4 * np.abs(y).mean() + 1e-12

    def scale(r):
        return max(1.4826 * np.median(np.abs(r)), floor)

    r_id = y - F @ identity  # = y - (target(d) - base(d))
    r, a = r_id, identity.copy()
    for it in range(iterations):
        if it < 3:  # re-estimated for the first three solves, then held
            s = scale(r)
        w = _weight(loss, r / s)
        # the first solve: the constant term alone (a robust location start)
        free = [offset_index] if it == 0 and iterations > 1 else list(range(k))
        a_new, ok = _solve(F, y, w, identity, free)
        a = a_new if ok or it == 0 else a
        r = y - F @ a
    status, n_free = (OK if ok else ILL_CONDITIONED), k
    if fallback and guards:
        # standard errors of the full fit: held scale x sqrt(diag((F^T W F)^-1))
        A = (F * w[:, None]).T @ F
        se = s * np.sqrt(np.diag(np.linalg.inv(A))) if ok else np.full(k, np.inf)
        dropped = frozenset(g for g, (i, limit) in guards.items() if se[i] > limit)
        if dropped:
            held = {guards[g][0] for g in dropped}
            a, ok = _solve(F, y, w, identity, [i for i in range(k) if i not in held])
            status, n_free = (REDUCED[dropped] if ok else ILL_CONDITIONED), k - len(held)
            r = y - F @ a
    if fallback and status != ILL_CONDITIONED:  # do no harm (robust AIC, the fit's scale)
        if _rho(loss, r / s).sum() + n_free >= _rho(loss, r_id / s).sum():
            status = NO_GAIN
    s_final = scale(r)
    if status not in (OK, 3, 4, 5):
        return identity, status, s_final
    return a, status, s_final


def far_depth(camera_depth, mask, quantile=0.95):
    """The guarded fit's ``far_depth``: the lower ``quantile`` of the pairs' stereo depths."""
    m = mask & np.isfinite(camera_depth) & (camera_depth > 0)
    return float(np.quantile(camera_depth[m], quantile, method="lower")) if m.any() else np.inf


def apply(depth, coeffs, *, model="affine_inverse", cam=None, max_depth=1000.0,
          far_depth=np.inf):
    """Correct the whole (H, W) map; ``cam`` (fx, fy, cx, cy) for the column model.
    Pixels the correction puts at or beyond ``max_depth`` (inverse depth at most
    ``1/max_depth``, or a quadratic depth not positive) come back NaN. Beyond
    ``far_depth`` an inverse-depth model's shift shrinks in proportion to 1/D."""
    valid = np.isfinite(depth) & (depth > 0)
    d = np.where(valid, depth, 1.0)
    taper = np.minimum(d, far_depth) / d  # 1 up to far_depth, then far_depth / D
    with np.errstate(divide="ignore"):
        if model == "quadratic":
            z = coeffs[0] * d * d + coeffs[1] * d + coeffs[2]
            inv = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), -1.0)
        elif model == "affine_inverse":
            inv = coeffs[0] / d + coeffs[1] * taper
        elif model == "affine_inverse_column":
            x = (np.arange(depth.shape[1]) - cam[2]) / cam[0]
            inv = coeffs[0] / d + (coeffs[1] + coeffs[2] * x * x) * taper
        else:
            inv = 1.0 / d + coeffs[0] * taper
    ok = valid & (inv > 1.0 / max_depth)
    return np.where(ok, 1.0 / np.where(ok, inv, 1.0), np.nan)


def correct_depth(depth, cam, points, valid, *, method="robust", max_depth=1000.0):
    """The composed correction (numpy). Returns (corrected depth, coeffs, status)."""
    if method == "robust":
        d, z, matched = projection_match(depth, cam, points, valid)
        column = points[:, 0] / np.where(points[:, 2] > 0.05, points[:, 2], 1.0)
        model = "affine_inverse_column"
        coeffs, status, _ = fit(d, z, matched, column=column, model=model)
        far = far_depth(d, matched & np.isfinite(z) & (z > 0) & np.isfinite(column))
    else:
        cx, cz, matched = window_match(depth, cam, points, valid)
        cx, cz, filled = fill_missing(points[:, 0], points[:, 2], cx, cz, matched, valid)
        coeffs, status, _ = fit(cz, points[:, 2], matched | filled, model="quadratic",
                                loss="l2", iterations=1, min_pairs=3, fallback=False)
        model, far = "quadratic", np.inf
    out = apply(depth, coeffs, model=model, cam=cam, max_depth=max_depth, far_depth=far) \
        if status in (0, 3, 4, 5) else depth.copy()
    return out, coeffs, status

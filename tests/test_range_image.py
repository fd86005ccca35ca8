"""Range-image kernels: numpy reference, jit/vmap, gradients, exactness, bad input, CLI."""

from __future__ import annotations

import dataclasses
import functools
import math
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _checks import assert_jit_matches_eager, assert_vmap_matches_loop
from _runs import kitti_frame, run_cli
import jaxfuse.range_image as ri
from jaxfuse import io
from reference import held_out_rings
from reference import range_image_numpy as nref

VLP16_DEG = np.arange(-15.0, 16.0, 2.0)

# Jitted entry points: eager op-by-op dispatch is slow; jit == eager is tested below.
_from_points = jax.jit(ri.from_points, static_argnames=("rows", "cols"))
_upsample = jax.jit(ri.upsample, static_argnames=("factor", "max_std", "method"))


def _scan(elev_deg=VLP16_DEG, n_az=360, *, planes, seed=0, noise=0.0, jitter=True):
    """Multi-beam scan of a set of planes ``(normal, d)`` (``n . p = d``), nearest hit.

    Returns points (N, 3) float32, ring ids (N,) (0 = lowest beam, like VLP-16 pcds).
    """
    rng = np.random.default_rng(seed)
    el = np.radians(np.asarray(elev_deg))[:, None]
    az = np.linspace(math.pi, -math.pi, n_az, endpoint=False)[None, :]
    if jitter:
        az = az - rng.uniform(0.1, 0.9, size=(len(el), 1)) * (2 * math.pi / n_az)
    u = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                     np.sin(el)), -1)
    best = np.full(u.shape[:2], np.inf)
    for normal, d in planes:
        normal = np.asarray(normal, float) / np.linalg.norm(normal)
        den = u @ normal
        with np.errstate(divide="ignore"):
            t = np.where(den * d > 1e-9, d / den, np.inf)
        best = np.minimum(best, t)
    hit = np.isfinite(best) & (best < 200)
    r = best + noise * rng.standard_normal(best.shape)
    pts = (u * r[..., None])[hit].astype(np.float32)
    ring = np.broadcast_to(np.arange(len(el))[:, None], hit.shape)[hit].astype(np.int32)
    return pts, ring


GROUND = ((0.0, 0.0, -1.0), 1.7)                 # z = -1.7
WALL = ((1.0, 0.3, 0.0), 9.0)                    # a wall in front
SLAB = ((0.4, -0.2, 1.0), 6.0)                   # a tilted ceiling


@pytest.fixture(scope="module")
def scene_scan():
    return _scan(planes=[GROUND, WALL, SLAB], noise=0.01, seed=1)


# --------------------------------------------------------------------------- from_points


def test_from_points_matches_numpy_and_zbuffer(scene_scan):
    pts, ring = scene_scan
    # add a farther duplicate behind every 7th point: the z-buffer must keep the nearer
    extra = pts[::7] * 1.5
    allp = np.concatenate([pts, extra])
    allr = np.concatenate([ring, ring[::7]])
    img = _from_points(allp, ring=allr, rows=16, cols=256)
    ref = nref.from_points(allp, allr, 16, 256)
    np.testing.assert_array_equal(np.asarray(img.mask), ref["mask"])
    np.testing.assert_array_equal(np.asarray(img.points), ref["points"])
    kept = np.asarray(img.points)[np.asarray(img.mask)]
    far = {tuple(p) for p in extra}
    assert not any(tuple(p) in far for p in kept)
    assert np.asarray(img.measured).sum() == np.asarray(img.mask).sum()


def test_rows_sorted_by_elevation_for_any_ring_numbering(scene_scan):
    pts, ring = scene_scan
    perm = np.random.default_rng(3).permutation(16)   # VLP-16-like firing order ids
    a = _from_points(pts, ring=ring, rows=16, cols=128)
    b = _from_points(pts, ring=perm[ring], rows=16, cols=128)
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    el = np.asarray(a.elevation)
    mean = np.array([el[i][np.asarray(a.mask)[i]].mean() for i in range(16)])
    assert np.all(np.diff(mean) < 0), "row 0 must be the highest beam"
    # the same from an elevation table instead of ring ids
    c = _from_points(pts, elevations=np.radians(VLP16_DEG), rows=16, cols=128)
    np.testing.assert_array_equal(np.asarray(a.mask), np.asarray(c.mask))
    # and sort_rings renumbers a subset of rings to 0..n-1, highest first
    row, n = ri.sort_rings(pts, perm[ring])
    assert n == 16 and np.array_equal(row, 15 - ring)


def test_sorted_rings_takes_each_id_as_its_row(scene_scan):
    pts, ring = scene_scan
    perm = np.random.default_rng(3).permutation(16)
    row, n = ri.sort_rings(pts, perm[ring])
    f = jax.jit(lambda p, r: ri.from_points(p, ring=r, rows=n, cols=128, sorted_rings=True))
    given, resorted = f(pts, row), _from_points(pts, ring=row, rows=n, cols=128)
    for a, b in zip(jax.tree_util.tree_leaves(given), jax.tree_util.tree_leaves(resorted)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # ids that are not in elevation order stay where they are: id k fills row k
    raw = f(pts, perm[ring])
    for k in range(n):
        sorted_row = row[perm[ring] == k][0]
        assert np.asarray(raw.mask)[k].sum() == np.asarray(given.mask)[sorted_row].sum()
    assert not np.array_equal(np.asarray(raw.mask), np.asarray(given.mask))
    bad = row.copy()
    bad[:10] = 99  # out-of-range ids are ignored, as without sorted_rings
    assert np.asarray(f(pts, bad).mask).sum() < np.asarray(given.mask).sum()


def test_rings_from_elevation_groups_exact_beam_angles(scene_scan):
    """A cloud without laser ids: each laser's returns share one elevation (noise is
    along the ray), so grouping elevations gives sort_rings' rows in any point order."""
    pts, ring = scene_scan
    shuffle = np.random.default_rng(5).permutation(len(pts))
    row, n = ri.rings_from_elevation(pts[shuffle])
    assert n == 16 and np.array_equal(row, 15 - ring[shuffle])
    assert ri.laser_ids(pts).tolist() == ri.sort_rings(pts, ring)[0].tolist()
    assert ri.laser_ids(pts, ring) is ring  # a ring field is used as given
    # lasers whose elevation wanders by half their 2 deg spacing cannot be told apart
    el = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    wobble = el + np.radians(1.0) * np.sin(np.arange(len(pts)))
    r, rho = np.linalg.norm(pts, axis=1), np.hypot(pts[:, 0], pts[:, 1])
    smeared = np.c_[pts[:, :2] / rho[:, None] * (r * np.cos(wobble))[:, None], r * np.sin(wobble)]
    with pytest.raises(ValueError, match="cannot tell the lasers apart by elevation"):
        ri.rings_from_elevation(smeared)
    with pytest.raises(ValueError, match="scan.pcd: no ring field, and cannot tell"):
        ri.laser_ids(smeared, source="scan.pcd")
    for bad, msg in ((np.zeros((0, 3)), "empty"), (np.full((4, 3), np.nan), "NaN"),
                     (np.ones((4, 2)), "shape")):
        with pytest.raises(ValueError, match=msg):
            ri.rings_from_elevation(bad)


def test_rings_from_elevation_on_real_scans(data_root):
    """On the shared clouds with exact beam angles the ids from elevation equal the
    sensor's ring field point for point; an HDL-64 scan (laser offsets smear each
    laser over degrees) is refused in one line."""
    from jaxfuse.io import read_pcd, read_velodyne_bin

    for path in ("opencalib/auto_calib/calib.pcd", "velodyne_vlp16/1673400472138016708.pcd"):
        if not (data_root / path).exists():
            pytest.skip(f"{path} not found")
        cloud = read_pcd(data_root / path)
        row, n = ri.rings_from_elevation(cloud.points)
        truth, m = ri.sort_rings(cloud.points, cloud.ring)
        assert n == m and np.array_equal(row, truth), path
    scan = read_velodyne_bin(data_root / "kitti/training/velodyne/000000.bin")
    with pytest.raises(ValueError, match="cannot tell the lasers apart") as err:
        ri.rings_from_elevation(scan[:, :3])
    assert "\n" not in str(err.value)


def test_to_points_keeps_measured_coordinates(scene_scan):
    pts, ring = scene_scan
    img = _from_points(pts, ring=ring, rows=16, cols=1024)
    for method in ri.METHODS:
        up = _upsample(img, factor=3, method=method, max_std=1.0)
        out, mask = ri.to_points(up)
        meas = np.asarray(up.measured).reshape(-1)
        got = {tuple(p) for p in np.asarray(out)[meas]}
        assert got <= {tuple(p) for p in pts}
        assert np.asarray(mask)[meas].all()


# --------------------------------------------------------------------------- upsample


@pytest.mark.parametrize("max_std", [None, 1.0])
@pytest.mark.parametrize("k", [1, 4])
def test_paper_matches_numpy_reference(scene_scan, k, max_std):
    pts, ring = scene_scan
    img = _from_points(pts, ring=ring, rows=16, cols=200)
    ref = nref.upsample_paper(nref.from_points(pts, ring, 16, 200), k, max_std)
    up = _upsample(img, factor=k, max_std=max_std, method="paper")
    assert up.shape == (15 * k + 1, 200)
    np.testing.assert_array_equal(np.asarray(up.mask), ref["mask"])
    np.testing.assert_allclose(np.asarray(up.points), ref["points"], atol=2e-5)


@pytest.mark.parametrize("max_std", [0.0, 0.3, 5.0])
def test_robust_matches_numpy_reference(scene_scan, max_std):
    pts, ring = scene_scan
    img = _from_points(pts, ring=ring, rows=16, cols=200)
    ref = nref.upsample_robust(nref.from_points(pts, ring, 16, 200), 5, max_std)
    up = _upsample(img, factor=5, max_std=max_std, method="robust")
    np.testing.assert_array_equal(np.asarray(up.mask), ref["mask"])
    np.testing.assert_allclose(np.asarray(up.points), ref["points"], atol=2e-5)


def _paper_loops(R, mask, k, max_std):
    """The paper's node as literal loops (small images only), for the semantics test."""
    rows, cols = R.shape
    n = (rows - 1) * k + 1
    R0 = np.where(mask, R, 0.0)
    ZI = np.zeros((n, cols))
    for i in range(n):
        j, s = min(i // k, rows - 2), i - min(i // k, rows - 2) * k
        ZI[i] = (1 - s / k) * R0[j] + (s / k) * R0[j + 1]
    out = ZI.copy()
    for i in range(n):
        for c in range(cols):
            if ZI[i, c] == 0:
                for d in range(1, k + 1):
                    if i + d < n:
                        out[i + d, c] = 0
                    if i - d >= 0:
                        out[i - d, c] = 0
    ZI = out.copy()
    if max_std is not None:
        for b in range(rows - 1):
            for c in range(cols):
                block = ZI[b * k:b * k + k, c]
                if np.sqrt(np.mean((block - block.mean()) ** 2)) > max_std:
                    out[b * k:b * k + k, c] = 0
    return out


def test_paper_semantics_by_literal_loops():
    rng = np.random.default_rng(0)
    rows, cols, k = 5, 6, 3
    R = rng.uniform(5, 15, (rows, cols)).astype(np.float32)
    R[:, 0] = [10, 10, 30, 10, 10]                      # a step: std filter drops blocks
    mask = np.ones((rows, cols), bool)
    mask[2, 3] = False                                  # an empty pixel zeroes +-k rows
    mask[0, 5] = False
    el = np.radians(np.linspace(4, -4, rows))[:, None]
    az = ri.column_azimuths(cols)[None, :]
    u = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                     np.sin(el)), -1)
    pts = (u * R[..., None]).astype(np.float32)
    img = ri.RangeImage(points=jnp.where(mask[..., None], pts, 0), range=jnp.where(mask, R, 0),
                        mask=jnp.asarray(mask), measured=jnp.asarray(mask))
    for max_std in (None, 2.0):
        want = _paper_loops(R, mask, k, max_std)
        up = _upsample(img, factor=k, max_std=max_std, method="paper")
        np.testing.assert_array_equal(np.asarray(up.mask), want != 0)
        np.testing.assert_allclose(np.asarray(up.range), want, rtol=1e-5)
    assert not np.asarray(up.mask)[3:9, 0].any(), "the measured ring of a dropped block goes"
    assert np.asarray(up.mask)[0:3, 0].all() and np.asarray(up.mask)[9, 0]


def test_robust_is_exact_on_planes():
    # Two planes seen by all beams of one half; blocks spanning one plane are exact.
    for plane in (GROUND, SLAB, WALL):
        pts, ring = _scan(planes=[plane], n_az=720, jitter=True)
        img = _from_points(pts, ring=ring, rows=16, cols=720)
        up = _upsample(img, factor=10, method="robust", max_std=0.0)
        out, mask = (np.asarray(a) for a in ri.to_points(up))
        normal = np.asarray(plane[0]) / np.linalg.norm(plane[0])
        inter = mask & ~np.asarray(up.measured).reshape(-1)
        assert inter.sum() > 0.5 * 9 * np.asarray(img.mask).sum() / 1.5
        resid = np.abs(out[inter] @ normal - plane[1])
        assert resid.max() < 2e-5 * np.linalg.norm(out[inter], axis=1).max()
        # linear-in-range interpolation is not exact on the same planes
        lin = _upsample(img, factor=10, method="linear")
        lo, lm = (np.asarray(a) for a in ri.to_points(lin))
        li = lm & ~np.asarray(lin.measured).reshape(-1)
        assert np.abs(lo[li] @ normal - plane[1]).max() > 10 * resid.max()


def test_target_beam_layout_lands_on_target_elevations():
    pts, ring = _scan(planes=[GROUND, WALL], n_az=360)
    img = _from_points(pts, ring=ring, rows=16, cols=360)
    target = np.radians(np.linspace(-14.5, 14.5, 64))
    up = _upsample(img, elevations=target, method="robust", max_std=1.0)
    assert up.shape == (64, 360)
    el, m = np.asarray(up.elevation), np.asarray(up.mask)
    assert m.sum() > 0.3 * m.size
    want = np.sort(target)[::-1][:, None] * np.ones((1, 360))
    assert np.abs(el - want)[m].max() < np.radians(0.01)
    assert not np.asarray(up.measured).any()
    pts, mask = (np.asarray(a) for a in ri.to_points(up))
    assert (np.linalg.norm(pts[mask], axis=1) > 0.1).all()
    # beams that coincide with the rings themselves (w = 0): the ring's own points
    same = _upsample(img, elevations=np.radians(VLP16_DEG), method="robust")
    p2, m2 = (np.asarray(a) for a in ri.to_points(same))
    assert m2.sum() >= 0.9 * np.asarray(img.mask).sum()
    assert (np.linalg.norm(p2[m2], axis=1) > 0.1).all()
    with pytest.raises(ValueError, match="uniform factor"):
        ri.upsample(img, elevations=target, method="paper")


def test_robust_keeps_more_than_paper_on_grazing_ground():
    pts, ring = _scan(elev_deg=np.arange(-15.0, -1.0, 1.0), planes=[GROUND], n_az=360)
    img = _from_points(pts, ring=ring, rows=14, cols=360)
    paper = _upsample(img, factor=5, max_std=1.0, method="paper")
    robust = _upsample(img, factor=5, max_std=1.0, method="robust")
    assert np.asarray(robust.mask).sum() == robust.mask.size      # continuous: all kept
    assert np.asarray(paper.mask).sum() < 0.9 * paper.mask.size     # far ground dropped


def _two_ring_step(r0, r1, n_az=90):
    """Two rings (0 and -2 degrees) at constant ranges ``r0`` (upper) and ``r1``: one
    step between them that no plane through three rings can explain."""
    az = np.linspace(math.pi, -math.pi, n_az, endpoint=False)
    pts, ring = [], []
    for j, (el, r) in enumerate(((0.0, r0), (math.radians(-2.0), r1))):
        pts.append(np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                             np.full(n_az, r * np.sin(el))], -1))
        ring.append(np.full(n_az, 1 - j))
    return _from_points(jnp.asarray(np.concatenate(pts), jnp.float32),
                        ring=jnp.asarray(np.concatenate(ring), jnp.int32), rows=2, cols=n_az)


@pytest.mark.parametrize("r1, max_std, filled", [
    (4.5, 0.6, False),    # 1.5 m at 3 m: 50 % > 30 %, an edge up to max_std 0.6 m
    (4.6, None, False),   # 53 %: above the default's (1 m) cap of 50 %
    (4.4, None, True),    # 47 %: within it
    (4.5, 1.2, True),     # max_std 1.2 m: the relative cap 60 %
    (3.6, 0.6, True),     # 20 %: a small step
    (7.0, 100.0, False),  # 133 %: beyond the cap of 100 % whatever max_std
])
def test_robust_relative_step_cap_grows_with_max_std(r1, max_std, filled):
    img = _two_ring_step(3.0, r1)
    up = _upsample(img, factor=4, max_std=max_std, method="robust")
    new = np.asarray(up.mask)[1:4][:, np.asarray(img.mask).all(axis=0)]
    assert new.size and (new.all() if filled else not new.any())


def test_robust_bridges_one_column_gaps_of_staggered_rings():
    # Ouster-like: 360 shots per ring on a 720-column image, odd rings half a shot
    # later, so no two neighbouring rings share a column. The robust method pairs each
    # return with its ring neighbour's stand-in (planar midpoint of the two returns
    # beside the gap) instead of treating every block as an edge.
    el = np.radians(np.arange(-15.0, -2.0, 1.0))[:, None]
    step = 2 * math.pi / 360
    az = (math.pi - (np.arange(360)[None, :] + 0.25) * step
          - (np.arange(len(el))[:, None] % 2) * step / 2)
    u = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                     np.sin(el)), -1)
    pts = (u * (1.7 / -u[..., 2:])).reshape(-1, 3).astype(np.float32)   # ground z = -1.7
    ring = np.repeat(np.arange(len(el)), 360).astype(np.int32)
    img = _from_points(pts, ring=ring, rows=len(el), cols=720)
    assert not (np.asarray(img.mask)[1:] & np.asarray(img.mask)[:-1]).any()
    up = _upsample(img, factor=4, method="robust")
    mask, meas = np.asarray(up.mask), np.asarray(up.measured)
    new = mask & ~meas
    assert meas.sum() == len(pts)                            # every return kept
    assert new.sum() >= 0.95 * (len(el) - 1) * 3 * 720        # new rows in every column
    z = np.asarray(up.points)[..., 2][new]
    np.testing.assert_allclose(z, -1.7, atol=2e-5 * 60)      # planar-exact
    ref = nref.upsample_robust(nref.from_points(pts, ring, len(el), 720), 4)
    np.testing.assert_array_equal(mask, ref["mask"])
    np.testing.assert_allclose(np.asarray(up.points), ref["points"], atol=2e-5)


# --------------------------------------------------------------------------- intensity

_AFFINE = np.array([0.05, -0.02, 0.1], np.float32)   # an intensity that varies over space


def _affine_intensity(p):
    return np.asarray(p) @ _AFFINE + 1.0


def test_from_points_keeps_the_winning_points_intensity(scene_scan):
    pts, ring = scene_scan
    extra = pts[::7] * 1.5                                  # farther duplicates lose
    allp, allr = np.concatenate([pts, extra]), np.concatenate([ring, ring[::7]])
    img = _from_points(allp, ring=allr, rows=16, cols=256, intensity=_affine_intensity(allp))
    m = np.asarray(img.mask)
    np.testing.assert_allclose(np.asarray(img.intensity)[m],
                               _affine_intensity(np.asarray(img.points)[m]), rtol=1e-6)
    assert (np.asarray(img.intensity)[~m] == 0).all()
    assert _from_points(pts, ring=ring, rows=16, cols=256).intensity is None
    with pytest.raises(ValueError, match="intensity"):
        ri.from_points(pts, ring=ring, rows=16, cols=256, intensity=np.ones(3))


@pytest.mark.parametrize("method", ri.METHODS)
def test_new_pixels_blend_the_rings_intensity_as_their_position(scene_scan, method):
    pts, ring = scene_scan
    r = np.linalg.norm(pts, axis=1)
    measured = _from_points(pts, ring=ring, rows=16, cols=200)
    if method == "robust":
        # new points lie on the chord: an intensity affine in space is exact there
        # (blending by the row weight w instead is off by up to a few percent)
        img = _from_points(pts, ring=ring, rows=16, cols=200, intensity=_affine_intensity(pts))
        up = _upsample(img, factor=5, max_std=1.0, method=method)
        want = _affine_intensity(np.asarray(up.points))
    else:
        # paper and linear blend range by w, nearest copies it: intensity = range follows
        img = _from_points(pts, ring=ring, rows=16, cols=200, intensity=r)
        up = _upsample(img, factor=5, max_std=1.0, method=method)
        want = np.asarray(up.range)
    m, meas = np.asarray(up.mask), np.asarray(up.measured)
    new = m & ~meas
    assert new.sum() > 0.5 * m.sum()
    np.testing.assert_allclose(np.asarray(up.intensity)[m], want[m], rtol=2e-5, atol=1e-5)
    assert (np.asarray(up.intensity)[~m] == 0).all()
    without = _upsample(measured, factor=5, max_std=1.0, method=method)
    assert without.intensity is None
    np.testing.assert_array_equal(np.asarray(without.mask), m)  # intensity changes nothing else
    np.testing.assert_array_equal(np.asarray(without.points), np.asarray(up.points))


def test_target_beams_carry_intensity():
    pts, ring = _scan(planes=[GROUND, WALL], n_az=360)
    img = _from_points(pts, ring=ring, rows=16, cols=360, intensity=_affine_intensity(pts))
    for target in (np.radians(np.linspace(-14.5, 14.5, 64)), np.radians(VLP16_DEG)):
        up = _upsample(img, elevations=target, method="robust", max_std=1.0)
        m = np.asarray(up.mask)
        np.testing.assert_allclose(np.asarray(up.intensity)[m],
                                   _affine_intensity(np.asarray(up.points)[m]), rtol=2e-5,
                                   atol=1e-5)



# --------------------------------------------------------------------------- JAX transforms


def _pipeline(pts, ring, method, k=4, intensity=None):
    """Points and mask of the upsampled scan, and its intensity when given one."""
    img = ri.from_points(pts, ring=ring, rows=16, cols=128, intensity=intensity)
    up = ri.upsample(img, factor=k, max_std=1.0, method=method)
    return (*ri.to_points(up), up.intensity)


@pytest.mark.parametrize("method", ["paper", "robust"])   # the baselines share robust's code
def test_jit_equals_eager(method):
    pts, ring = _scan(planes=[GROUND, WALL, SLAB], n_az=128, noise=0.01, seed=2)
    assert_jit_matches_eager(lambda p, r, i: _pipeline(p, r, method, intensity=i), pts, ring,
                             _affine_intensity(pts), rtol=1e-6, atol=1e-5)


def test_vmap_equals_loop():
    scans = [_scan(planes=[GROUND, WALL, SLAB], noise=0.02, seed=s) for s in range(3)]
    n = min(len(p) for p, _ in scans)
    P = np.stack([p[:n] for p, _ in scans])
    R = np.stack([r[:n] for _, r in scans])
    inten = np.stack([_affine_intensity(p) for p in P])
    assert_vmap_matches_loop(lambda p, r, i: _pipeline(p, r, "robust", intensity=i), P, R,
                             inten, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("method", ri.METHODS)
def test_gradients_finite(scene_scan, method):
    pts, ring = scene_scan
    pts = pts.copy()
    pts[0] = 0.0                                          # a point at the origin (ignored)
    pts[1] = np.nan                                       # padding rows as NaN (dropped)

    def loss(p):
        out, mask, _ = _pipeline(p, ring, method)
        return jnp.sum(jnp.where(mask[:, None], out, 0.0) ** 2)

    g = jax.jit(jax.grad(loss))(jnp.asarray(pts))
    assert np.isfinite(np.asarray(g)).all()  # the NaN row's too: it was NaN
    assert np.abs(np.asarray(g)).sum() > 0 and not np.asarray(g)[:2].any()


def test_gradient_matches_finite_differences():
    # A smooth case: a slanted plane, so the kept set is stable (checked below: no
    # decision of this jitter draw sits within the perturbation of its threshold).
    pts, ring = _scan(planes=[SLAB], n_az=60, seed=2)  # jittered: no point on a seam
    w = np.random.default_rng(0).standard_normal((15 * 3 + 1) * 64 * 3)
    with jax.enable_x64(True):
        P = jnp.asarray(pts, dtype=jnp.float64)

        @jax.jit
        def kept(p):
            img = ri.from_points(p, ring=ring, rows=16, cols=64)
            return ri.to_points(ri.upsample(img, factor=3, max_std=0.0))

        def f(p):
            out, mask = kept(p)
            return jnp.sum(jnp.where(mask[:, None], out, 0.0).reshape(-1) * w)

        g = np.asarray(jax.jit(jax.grad(f))(P))
        rng = np.random.default_rng(1)
        for _ in range(4):
            d = rng.standard_normal(P.shape) * 1e-4
            for q in (P + d, P - d):
                np.testing.assert_array_equal(np.asarray(kept(q)[1]), np.asarray(kept(P)[1]))
            fd = (f(P + d) - f(P - d)) / 2
            assert abs(fd - np.sum(g * d)) < 1e-6 * (abs(fd) + 1e-3)


# --------------------------------------------------------------------------- bad input


def test_bad_input(scene_scan):
    pts, ring = scene_scan
    img = ri.from_points(pts, ring=ring, rows=16, cols=64)
    cases = [
        (lambda: ri.from_points(pts[:, :2], ring=ring, rows=16, cols=64), "shape"),
        (lambda: ri.from_points(pts, rows=16, cols=64), "ring="),
        (lambda: ri.from_points(pts, ring=ring[:-1], rows=16, cols=64), "ring must"),
        (lambda: ri.from_points(pts, ring=ring.astype(float), rows=16, cols=64), "integer"),
        (lambda: ri.from_points(pts, ring=ring, rows=16.0, cols=64), "rows"),
        (lambda: ri.from_points(pts, ring=ring, rows=1, cols=64), "at least 2"),
        (lambda: ri.from_points(pts, elevations=np.zeros(3), rows=16, cols=64), "elevations"),
        (lambda: ri.from_points(pts, ring=ring, elevations=np.zeros(16), rows=16, cols=64,
                                sorted_rings=True), "sorted_rings"),
        (lambda: ri.from_points(pts, elevations=np.zeros(16), rows=16, cols=64,
                                sorted_rings=True), "sorted_rings"),
        (lambda: ri.upsample(img, factor=0), "factor"),
        (lambda: ri.upsample(img, factor=2.0), "factor"),
        (lambda: ri.upsample(img), "exactly one"),
        (lambda: ri.upsample(img, factor=2, method="cubic"), "method"),
        (lambda: ri.upsample(img, factor=2, max_std=-1.0), "max_std"),
        (lambda: ri.upsample(pts, factor=2), "RangeImage"),
        (lambda: ri.sort_rings(pts, ring[:3]), "ring must"),
        (lambda: ri.from_points(pts[:0], ring=ring[:0], rows=16, cols=64), "points is empty"),
        (lambda: ri.to_points(pts), "to_points takes one RangeImage"),
        (lambda: ri.from_points(pts, elevations=np.full(16, np.nan), rows=16, cols=64),
         "elevations holds NaN"),  # every point went to row 0
        # upsample's target table: NaN, empty or in degrees made no points; 2-D, JAX's error
        (lambda: ri.upsample(img, elevations=np.r_[0.1, np.nan]), "elevations holds NaN"),
        (lambda: ri.upsample(img, elevations=np.zeros(0)), r"1-D table .* shape \(0,\)"),
        (lambda: ri.upsample(img, elevations=np.zeros((4, 8))), r"shape \(4, 8\)"),
        (lambda: ri.upsample(img, elevations=np.array(VLP16_DEG)), "give them in radians"),
        (lambda: ri.from_points(pts, elevations=np.array(VLP16_DEG), rows=16, cols=64),
         "give them in radians"),
        (lambda: ri.from_points(pts, ring=ring, rows=16, cols=64, max_range=float("nan")),
         "min_range < max_range"),  # an empty image
        (lambda: ri.to_points(jax.vmap(lambda p: ri.from_points(p, ring=ring, rows=16, cols=64))(
            np.stack([pts, pts]))), "batch with jax.vmap"),
    ]
    for call, match in cases:
        with pytest.raises(ValueError, match=match):
            call()
    # float16 points make a float32 image (a float16 one came out, ranges to 3 digits)
    assert ri.from_points(pts.astype(np.float16), ring=ring, rows=16, cols=64).range.dtype \
        == np.float32
    # out-of-range ring ids are ignored inside jit, not an error from XLA
    bad = ring.copy()
    bad[:10] = 99
    img2 = ri.from_points(pts, ring=bad, rows=16, cols=64)
    assert np.asarray(img2.mask).sum() <= np.asarray(img.mask).sum()


# --------------------------------------------------------------------------- CLI


def test_cli_upsample_kitti_and_pcd(kitti_root, data_root, tmp_path, capsys):
    out = tmp_path / "up.npz"
    code, err = run_cli(capsys, "upsample", kitti_root / "velodyne" / "000000.bin",
                     "--factor", 2, "--out", out)
    assert code == 0, err
    z = np.load(out)
    assert z["points"].dtype == np.float32 and z["points"].shape[1] == 3
    assert z["interpolated"].dtype == bool and len(z["interpolated"]) == len(z["points"])
    assert 0.2 < z["interpolated"].mean() < 0.7
    # the scan's reflectance carried: measured returns keep theirs, new ones lie between
    scan = io.read_velodyne_bin(kitti_root / "velodyne" / "000000.bin")
    measured = z["interpolated"] == 0
    by_point = dict(zip(map(tuple, scan[:, :3]), scan[:, 3]))
    np.testing.assert_array_equal(z["intensity"][measured],
                                  [by_point[tuple(p)] for p in z["points"][measured]])
    assert z["intensity"].dtype == np.float32 and 0 <= z["intensity"].min() <= 1
    assert z["intensity"].max() <= scan[:, 3].max()
    # each point's row of the x2 image: rings on even rows, new points on odd ones
    assert z["ring"].dtype == np.uint16 and (np.diff(z["ring"].astype(int)) >= 0).all()
    assert (z["ring"][measured] % 2 == 0).all() and (z["ring"][~measured] % 2 == 1).all()
    assert z["ring"].max() == 2 * (64 - 1)
    pcd = data_root / "velodyne_vlp16" / "1673400472138016708.pcd"
    out2 = tmp_path / "up.pcd"
    code, err = run_cli(capsys, "upsample", pcd, "--factor", 3, "--method", "paper",
                     "--max-std", 1, "--out", out2)
    assert code == 0, err
    from jaxfuse.io import read_pcd
    cloud = read_pcd(out2)
    assert "interpolated" in cloud.fields and len(cloud) > 14831 * 0.5
    assert 0 < np.median(cloud.intensity) < 255
    # the output's rows are its rings: it can be upsampled again
    code, err = run_cli(capsys, "upsample", out2, "--factor", 2, "--out", tmp_path / "again.npz")
    assert code == 0, err
    assert np.load(tmp_path / "again.npz")["ring"].max() == 2 * cloud.ring.max()
    # a cloud without intensity gives none
    no_intensity = tmp_path / "xyz_ring.pcd"
    src = read_pcd(pcd)
    io.write_pcd(no_intensity, src.points, fields={"ring": src.ring.astype(np.uint16)})
    code, err = run_cli(capsys, "upsample", no_intensity, "--factor", 2, "--out", out)
    assert code == 0, err
    assert set(np.load(out)) == {"points", "interpolated", "ring"}
    # KITTI's own layout, x y z intensity, for its detection toolchains
    as_bin = tmp_path / "up.bin"
    code, err = run_cli(capsys, "upsample", kitti_root / "velodyne" / "000000.bin",
                        "--factor", 2, "--out", as_bin)
    assert code == 0, err
    scan = io.read_velodyne_bin(as_bin)
    np.testing.assert_array_equal(scan[:, :3], z["points"])
    np.testing.assert_array_equal(scan[:, 3], z["intensity"])
    for bad, why in (((no_intensity, "--factor", 2), "has no intensity, which a KITTI .bin"),
                     ((pcd, "--factor", 2, "--compress"), "a KITTI .bin cannot be compressed")):
        as_bin.unlink(missing_ok=True)
        code, err = run_cli(capsys, "upsample", *bad, "--out", as_bin)
        assert code == 2 and why in err and len(err.strip().splitlines()) == 1, err
        assert not as_bin.exists()


def test_cli_upsample_bad_input(tmp_path, capsys):
    from jaxfuse.io import write_pcd

    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 10)
    no_ring = tmp_path / "no_ring.pcd"
    write_pcd(no_ring, np.ones((5, 3), np.float32))
    for args in ([tmp_path / "missing.bin", "--factor", 2, "--out", tmp_path / "o.npz"],
                 [no_ring, "--factor", 2, "--out", tmp_path / "o.npz"],
                 [bad, "--factor", 2, "--out", tmp_path / "o.npz"],
                 [bad, "--factor", 0, "--out", tmp_path / "o.npz"],
                 [bad, "--factor", 2, "--out", tmp_path / "o.txt"]):
        code, err = run_cli(capsys, "upsample", *args)
        assert code == 2, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "o.npz").exists()
    az = np.radians(np.linspace(-30, 30, 40))
    ring = np.c_[5 * np.cos(az), 5 * np.sin(az), np.zeros(40)]
    two = tmp_path / "two.pcd"  # a scan that upsamples
    write_pcd(two, np.concatenate([ring, ring + [0, 0, 0.3]]).astype(np.float32),
              {"ring": np.repeat([1, 0], 40).astype(np.uint16)})
    (tmp_path / "afile").write_text("")  # a folder that is a file: "[Errno 17] File exists"
    code, err = run_cli(capsys, "upsample", two, "--factor", 2,
                        "--out", tmp_path / "afile" / "o.npz")
    assert code == 2 and "a file stands where its folder would be" in err, err
    scan = tmp_path / "scan.bin"  # its own output: the scan was replaced, exit 0
    scan.write_bytes(b"\1" * 64)
    same = tmp_path / "." / "scan.bin"
    code, err = run_cli(capsys, "upsample", scan, "--factor", 2, "--out", same)
    assert code == 2 and f"would overwrite the input {scan.resolve()}" in err, err
    assert scan.read_bytes() == b"\1" * 64


def test_a_factor_the_outputs_cannot_hold_is_refused(kitti_root, tmp_path, capsys,
                                                      monkeypatch):
    """--factor 100000 aborted inside XLA with a C++ stack trace (rc 134), and at x1100 a
    64-beam scan's 69,301 rows overflowed the outputs' uint16 ring ids without a word.
    Both are refused in one line, as is an image larger than the memory available."""
    from jaxfuse import _host_memory

    scan = kitti_root / "velodyne" / "000000.bin"
    assert _host_memory.available_memory() > 1 << 28  # this machine's, read from /proc
    for factor, said in ((100000, "makes 6300001 rows of 64 rings, more than the 65535"),
                         (1100, "use --factor 1040 or less")):
        code, err = run_cli(capsys, "upsample", scan, "--factor", factor,
                            "--out", tmp_path / "o.npz")
        assert code == 2 and said in err and len(err.strip().splitlines()) == 1, err
    monkeypatch.setattr(_host_memory, "available_memory", lambda: 100 << 20)
    code, err = run_cli(capsys, "upsample", scan, "--factor", 40, "--out", tmp_path / "o.npz")
    assert code == 2 and "makes a 2521 x 2048 range image: about 0.2 GiB, more than the " \
        "0.1 GiB available; use a smaller --factor or --cols" in err, err
    assert not (tmp_path / "o.npz").exists()
    code, err = run_cli(capsys, "upsample", scan, "--factor", 2, "--out", tmp_path / "o.npz")
    assert code == 0, err  # 127 x 2048 pixels: 8 MiB


def test_a_ring_field_that_mixes_lasers_is_refused(data_root, tmp_path, capsys):
    """A VLP-16 scan with every 7th point's ring id corrupted to 60000 ran with exit 0: the
    fake ring, spread over the whole field, was interpolated against its neighbours."""
    from jaxfuse.io import read_pcd, write_pcd

    cloud = read_pcd(data_root / "velodyne_vlp16" / "1673400472138016708.pcd")
    ring = cloud.ring.astype(np.uint16)
    write_pcd(tmp_path / "ok.pcd", cloud.points, {"ring": ring})
    ring[::7] = 60000
    write_pcd(tmp_path / "bad.pcd", cloud.points, {"ring": ring})
    code, err = run_cli(capsys, "upsample", tmp_path / "ok.pcd", "--factor", 2,
                        "--out", tmp_path / "ok.npz")
    assert code == 0, err
    code, err = run_cli(capsys, "upsample", tmp_path / "bad.pcd", "--factor", 2,
                        "--out", tmp_path / "bad.npz")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "one laser id holds points spread over" in err and "84% of the scan's" in err, err
    assert not (tmp_path / "bad.npz").exists()


def test_scans_that_form_no_range_image_are_refused(tmp_path, capsys):
    """Two points, one ring, one azimuth: each gets one line, exit 2 and no output (a
    2-point PCD without a ring field used to give exit 0 and an empty cloud)."""
    from jaxfuse.io import write_pcd

    az = np.radians(np.linspace(-30, 30, 40))
    cases = {
        "two points": (np.array([[5.0, 0.0, 0.0], [5.0, 1.0, -0.4]]), None,
                       "no two neighbouring rings"),
        "one ring": (np.c_[5 * np.cos(az), 5 * np.sin(az), np.zeros(40)], np.zeros(40, int),
                     "1 ring"),
        "one azimuth": (np.c_[np.full(40, 5.0), np.zeros(40), np.linspace(-1, 1, 40)],
                        np.arange(40) // 10, "one azimuth"),
    }
    for name, (points, ring, message) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.pcd"
        fields = {} if ring is None else {"ring": ring.astype(np.uint16)}
        write_pcd(path, points.astype(np.float32), fields)
        code, err = run_cli(capsys, "upsample", path, "--factor", 2, "--out", tmp_path / "o.npz")
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (name, err)
        assert not (tmp_path / "o.npz").exists()
    # a real, sparse scan still forms one: two rings that overlap in azimuth
    two = np.concatenate([cases["one ring"][0], cases["one ring"][0] + [0, 0, 0.3]])
    ri.check_scan(two, np.repeat([1, 0], 40), cols=2048)
    # a ring field that numbers points, not lasers (it gave exit 0 and 7 % of a scan)
    many = np.concatenate([two + [0, 0, 0.01 * k] for k in range(14)])
    with pytest.raises(ValueError, match="1120 distinct laser ids for 1120 points"):
        ri.check_scan(many, np.arange(len(many)), cols=2048)
    with pytest.raises(ValueError, match="no two neighbouring rings"):  # 1024 ids pass
        ri.check_scan(many, np.arange(len(many)) % 1024, cols=2048)       # the count


def test_scans_not_in_metres_are_refused_by_every_command(tmp_path, kitti_root, capsys):
    """The shared KITTI scan in millimetres: every command refuses it in one line (the
    VLP-16 scan in millimetres came out of upsample as 7 % of its points, exit 0); the
    same scan in metres passes."""
    from jaxfuse import calib

    root = kitti_frame(kitti_root, tmp_path / "kitti", ("image_2", "image_3", "calib"))
    (root / "velodyne").mkdir()
    scan = np.fromfile(kitti_root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    mm = scan * np.float32([1000, 1000, 1000, 1])
    mm.tofile(root / "velodyne" / "000000.bin")
    for command, source, out in (("upsample", root / "velodyne" / "000000.bin", "u.npz"),
                                 ("colorize", root, "c.pcd"), ("calibrate", root, "c.txt"),
                                 ("correct", root, "d.npz")):
        extra = ("--factor", 2) if command == "upsample" else ("--frame", "000000")
        code, err = run_cli(capsys, command, source, *extra, "--out", tmp_path / out)
        lines = [ln for ln in err.strip().splitlines() if not ln.startswith("loading")]
        assert code == 2 and len(lines) == 1, (command, err)
        assert "beyond 1000 m" in lines[0] and "millimetres" in lines[0], lines
        assert not (tmp_path / out).exists()
    frame, camera, T, _ = calib.from_kitti(kitti_root, 0, stereo=False)
    with pytest.raises(ValueError, match="frame 0: the points lie at a median range of"):
        calib.calibrate(T, [dataclasses.replace(frame, points=frame.points * 1000)], camera)
    ri.check_scan(scan[:, :3], io.recover_rings(scan[:, :3]), cols=2048)


def test_check_scan_of_a_large_scan_decides_as_the_whole_scan():
    """A large scan is cleared by a strided subset when the subset passes; where it does
    not (here ring 1's one return, the only thing that makes two neighbouring rings share
    a column, sits at an odd index that the subset [::2] leaves out), the whole scan
    decides, and an error counts all of its points."""
    def ring(n, z):
        az = np.radians(np.linspace(-60, 60, n))
        return np.c_[5 * np.cos(az), 5 * np.sin(az), np.full(n, z)]

    points = np.concatenate([ring(10001, 0.6), [[5.0, 0.0, 0.3]], ring(10000, 0.0)])
    row = np.r_[np.zeros(10001, int), 1, np.full(10000, 2)]
    assert len(points) // 8192 == 2 and row[1::2].tolist().count(1) == 1
    ri.check_scan(points, row, cols=2048)
    with pytest.raises(ValueError, match="no two neighbouring rings"):
        ri.check_scan(np.delete(points, 10001, axis=0), np.delete(row, 10001), cols=2048)
    with pytest.raises(ValueError, match="20002 points on 1 ring"):
        ri.check_scan(points, np.zeros(len(points), int), cols=2048)


def test_check_scan_and_sort_rings_on_any_ids():
    """The counting fast path (small non-negative laser ids) and np.unique (any other
    ids) give the same rows; rings only count as neighbours when their ids are
    consecutive, and NaN points are left out of the checks."""
    rng = np.random.default_rng(5)
    for ids in (rng.integers(0, 64, 1000), rng.integers(-5, 5, 1000),
                rng.integers(0, 1 << 20, 1000), np.array([7, 7, 3], np.uint16)):
        values, rank = np.unique(ids, return_inverse=True)
        el = 0.001 * rank - 0.1  # a larger id looks higher: it gets an earlier row
        points = np.c_[np.cos(el), np.zeros_like(el), np.sin(el)] * 10.0
        rows, n = ri.sort_rings(points, ids)
        assert n == len(values)
        np.testing.assert_array_equal(rows, len(values) - 1 - rank)
    az = np.radians(np.linspace(-30, 30, 40))
    ring = np.c_[5 * np.cos(az), 5 * np.sin(az), np.zeros(40)]
    two = np.concatenate([ring, ring + [0, 0, 0.3]])
    ri.check_scan(two, np.repeat([1, 0], 40), cols=2048)
    with pytest.raises(ValueError, match="no two neighbouring rings"):
        ri.check_scan(two, np.repeat([2, 0], 40), cols=2048)  # rings 0 and 2: a gap
    with_nan = np.concatenate([two, [[np.nan, 0.0, 0.0]]])
    ri.check_scan(with_nan, np.r_[np.repeat([1, 0], 40), 5], cols=2048)
    points = np.concatenate([ring + [0, 0, 0.6], ring, ring + [0, 0, 0.3]])
    ids = np.repeat([900, 40000, 7], 40)  # above, below, middle
    assert ri.sort_rings(points, ids)[0].tolist() == np.repeat([0, 2, 1], 40).tolist()
    points[0] = np.nan  # its ring's mean elevation was NaN, and the ring sorted last
    assert ri.sort_rings(points, ids)[0].tolist() == np.repeat([0, 2, 1], 40).tolist()
    points[:40] = np.nan  # a ring of NaN points only: last
    assert ri.sort_rings(points, ids)[0].tolist() == np.repeat([2, 1, 0], 40).tolist()


@pytest.mark.parametrize("scan, phase", [("KITTI cropped", 2), ("Ouster OS1-32", 1)])
def test_default_covers_more_than_paper_at_1m_with_a_lower_error(data_root, scan, phase):
    """The default is what users get: on the two scans where ``max_std`` 0.6 m covered only
    0.001-0.002 more than paper's std 1 m filter (held-out rings, benchmarks/range_eval.py
    --curve), the 1 m default covers clearly more, and is still more accurate."""
    scans = held_out_rings.load_scans(data_root, with_bag=False)
    if scan not in scans:
        pytest.skip(f"{scan} not in the shared data")
    points, ring, every = scans[scan]
    kept, row, rows, held = held_out_rings.hold_out(points, ring, every, phase=phase)
    cols = held_out_rings.native_cols(ring)

    @functools.partial(jax.jit, static_argnames=("method", "max_std"))
    def dense(p, r, method="robust", max_std=None):
        image = ri.from_points(p, ring=r, rows=rows, cols=cols)
        return ri.to_points(ri.upsample(image, factor=every, method=method, max_std=max_std))

    robust, paper = (held_out_rings.score(*dense(kept, row, **kw), held)
                     for kw in ({}, {"method": "paper", "max_std": 1.0}))
    assert robust["coverage"] > paper["coverage"] + 0.015, (robust, paper)  # measured +0.026-0.028
    assert robust["mae"] < 0.8 * paper["mae"], (robust, paper)  # measured 0.60-0.64x


@pytest.mark.parametrize("scan", ["KITTI HDL-64", "VLP-16"])
def test_new_points_intensity_beats_the_nearer_rings_on_real_scans(data_root, scan):
    """Held-out rings of a real scan (``benchmarks/range_eval.py --intensity``): the blended
    intensity of robust's new points is nearer the held-out returns' than copying the
    nearer ring's (KITTI phase 0: 0.095 against 0.104; VLP-16: 17.6 against 21.4), and far
    nearer than a constant."""
    scans = held_out_rings.load_scans(data_root, with_bag=False, intensity=True)
    if scan not in scans:
        pytest.skip(f"{scan} not in the shared data")
    points, ring, every, inten = scans[scan]
    keep = held_out_rings.kept(points, ring, every)
    kept, row, rows, held = held_out_rings.hold_out(points, ring, every)
    image = _from_points(kept, ring=row, rows=rows, cols=held_out_rings.native_cols(ring),
                         intensity=inten[keep])
    mae = {}
    for method in ("robust", "nearest"):
        up = _upsample(image, factor=every, method=method)
        out, mask = ri.to_points(up)
        mae[method] = held_out_rings.score_intensity(out, mask, up.intensity.reshape(-1), held,
                                                     inten[~keep])["mae"]
    spread = np.mean(np.abs(inten[~keep] - np.median(inten)))
    assert mae["robust"] < 0.95 * mae["nearest"] and mae["robust"] < 0.85 * spread, mae

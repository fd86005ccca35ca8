"""Procedural surface texture keyed to world coordinates.

The colour of a surface point depends only on the point, its box and face, so every
view of the scene (left, right, later frames) sees the same texture, as a real
Lambertian surface would. Multi-octave value noise gives stereo matchers texture at
scales from 3 cm to 0.8 m.
"""

from __future__ import annotations

import colorsys

import numpy as np

from ._scene import Hit, Scene

__all__ = ["shade"]

_OCTAVES = ((0.03, 0.30), (0.07, 0.30), (0.2, 0.22), (0.8, 0.18))  # (cell m, weight)
_LIGHT = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])
_M1, _M2, _M3 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), \
    np.uint64(0xFF51AFD7ED558CCD)


def _hash01(ix: np.ndarray, iy: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = ix.astype(np.uint64) * _M1 ^ iy.astype(np.uint64) * _M2 ^ key
    h ^= h >> np.uint64(33)
    h *= _M3
    h ^= h >> np.uint64(29)
    return (h >> np.uint64(40)).astype(np.float64) / float(1 << 24)


def _value_noise(u: np.ndarray, v: np.ndarray, key: np.ndarray) -> np.ndarray:
    out = np.zeros_like(u)
    for level, (cell, weight) in enumerate(_OCTAVES):
        x, y = u / cell, v / cell
        ix, iy = np.floor(x), np.floor(y)
        fx, fy = x - ix, y - iy
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)  # smoothstep
        ix, iy = ix.astype(np.int64), iy.astype(np.int64)
        k = key * np.uint64(31) + np.uint64(level)
        a, b = _hash01(ix, iy, k), _hash01(ix + 1, iy, k)
        c, d = _hash01(ix, iy + 1, k), _hash01(ix + 1, iy + 1, k)
        out += weight * ((a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy)
    return out


def _base_colours(scene: Scene) -> np.ndarray:
    """``(M, 3)`` RGB per box: hues spread by the golden ratio, so neighbours differ."""
    rng = np.random.default_rng([scene.seed, 2])
    m = len(scene.boxes)
    hue = (rng.uniform() + 0.618034 * np.arange(m)) % 1.0
    sat, val = rng.uniform(0.3, 0.7, m), rng.uniform(0.65, 1.0, m)
    return np.array([colorsys.hsv_to_rgb(*c) for c in zip(hue, sat, val)])


def shade(scene: Scene, points_world: np.ndarray, hit: Hit) -> np.ndarray:
    """``(N, 3)`` RGB in [0, 1] of the hit points ``(N, 3)`` (black where no hit).

    Colour = per-box base colour x value-noise texture on the face's two in-plane
    world coordinates x (ambient + Lambertian term of a fixed directional light).
    """
    n = len(hit.t)
    rgb = np.zeros((n, 3))
    ok = np.flatnonzero(hit.valid)
    if ok.size == 0:
        return rgb
    p, box, face = points_world[ok], hit.box[ok], hit.face[ok]
    axis = face // 2
    # In-plane coordinates of each face: the two world axes other than its normal.
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    key = (np.uint64(scene.seed) * np.uint64(1000003)
           + box.astype(np.uint64) * np.uint64(8) + face.astype(np.uint64))
    tex = _value_noise(u, v, key)
    light = 0.45 + 0.55 * np.clip(hit.normal[ok] @ _LIGHT, 0.0, None)
    rgb[ok] = _base_colours(scene)[box] * (0.25 + 1.1 * tex)[:, None] * light[:, None]
    return np.clip(rgb, 0.0, 1.0)

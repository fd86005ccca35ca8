"""Analytic scene geometry: axis-aligned boxes, exact vectorized ray casting.

World frame: x forward (along the room), y left, z up, floor at ``z = 0``; metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Box", "Hit", "Scene", "indoor_scene"]

_CHUNK = 8192  # rays per slab-test block: bounds memory at (chunk, boxes) float64


@dataclass(frozen=True)
class Box:
    """A solid axis-aligned box ``lo <= p <= hi`` (world frame, metres)."""

    name: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self):
        if not all(a < b for a, b in zip(self.lo, self.hi)):
            raise ValueError(f"box {self.name!r}: lo {self.lo} must be below hi {self.hi} "
                             "on every axis")


@dataclass(frozen=True, eq=False)
class Hit:
    """Result of :meth:`Scene.raycast` for ``N`` rays.

    t: ``(N,)`` ray parameter of the first hit (``inf`` where none): the distance in
        units of the direction's length (metres for unit directions, z-depth for
        camera rays with ``z = 1``).
    box: ``(N,)`` int index into ``Scene.boxes`` (-1 where none).
    face: ``(N,)`` int ``2·axis + side``: the face entered, ``side`` 0 for the ``lo``
        face (outward normal ``-axis``), 1 for the ``hi`` face (normal ``+axis``).
    """

    t: np.ndarray
    box: np.ndarray
    face: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.box >= 0

    @property
    def normal(self) -> np.ndarray:
        """``(N, 3)`` outward unit normal of the face hit (zeros where none)."""
        n = np.zeros((len(self.t), 3))
        ok = self.valid
        axis, side = self.face[ok] // 2, self.face[ok] % 2
        n[np.flatnonzero(ok), axis] = np.where(side == 1, 1.0, -1.0)
        return n


@dataclass(frozen=True)
class Scene:
    """A static scene made of solid boxes, plus the seed of its surface textures.

    Rays must start outside every box (in free space); the first entry into a box is
    the hit. Named boxes of :func:`indoor_scene` include ``"table_top"``,
    ``"table_leg_0"``..``"table_leg_3"``, ``"arch_pillar_0"``, ``"arch_pillar_1"``,
    ``"arch_beam"``, ``"floor"``, ``"ceiling"``, ``"wall_front"``, ...
    """

    boxes: tuple[Box, ...]
    seed: int = 0

    def __post_init__(self):
        if not self.boxes:
            raise ValueError("a Scene needs at least one box")
        names = [b.name for b in self.boxes]
        if len(set(names)) != len(names):
            raise ValueError(f"box names must be unique, got {names}")

    @property
    def lo(self) -> np.ndarray:
        """``(M, 3)`` lower corners."""
        return np.array([b.lo for b in self.boxes], dtype=np.float64)

    @property
    def hi(self) -> np.ndarray:
        """``(M, 3)`` upper corners."""
        return np.array([b.hi for b in self.boxes], dtype=np.float64)

    def index(self, name: str) -> int:
        """Index of the box called ``name``."""
        for i, b in enumerate(self.boxes):
            if b.name == name:
                return i
        raise KeyError(f"no box named {name!r}; boxes are {[b.name for b in self.boxes]}")

    def box(self, name: str) -> Box:
        return self.boxes[self.index(name)]

    def raycast(self, origins, directions) -> Hit:
        """Exact first hit of rays ``origins + t·directions``, ``t > 0`` (slab test).

        origins: ``(3,)`` or ``(N, 3)`` world points; directions: ``(N, 3)`` (any
        non-zero length; ``t`` is in units of it).
        """
        d = np.asarray(directions, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3:
            raise ValueError(f"directions must have shape (N, 3), got {d.shape}")
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
        # A zero component becomes a tiny one of either sign: its slab is then
        # (-inf, inf) inside the box's extent and empty outside, as it should be.
        d = np.where(np.abs(d) < 1e-12, np.copysign(1e-12, d), d)
        inv = 1.0 / d
        lo, hi = self.lo, self.hi
        n = len(d)
        t = np.full(n, np.inf)
        box = np.full(n, -1, dtype=np.int64)
        for s in range(0, n, _CHUNK):
            e = min(s + _CHUNK, n)
            for a in range(3):  # slab of axis a for all (ray, box) pairs: (n, M)
                oa, ia = o[s:e, a:a + 1], inv[s:e, a:a + 1]
                t1, t2 = (lo[:, a] - oa) * ia, (hi[:, a] - oa) * ia
                if a == 0:
                    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
                else:
                    np.maximum(near, np.minimum(t1, t2), out=near)
                    np.minimum(far, np.maximum(t1, t2), out=far)
            near[(near > far) | (near <= 1e-9)] = np.inf
            k = near.argmin(axis=1)
            tk = near[np.arange(e - s), k]
            t[s:e] = tk
            box[s:e] = np.where(np.isfinite(tk), k, -1)
        # The face entered: the axis whose slab the ray enters last, for the box hit.
        ok = box >= 0
        kb = np.where(ok, box, 0)
        entry = np.minimum((lo[kb] - o) * inv, (hi[kb] - o) * inv)
        axis = entry.argmax(axis=1)
        side = (d[np.arange(n), axis] < 0).astype(np.int64)
        face = np.where(ok, 2 * axis + side, -1)
        return Hit(t, box, face)

    def visible_from(self, origin, points_world, *, tolerance: float = 0.05) -> np.ndarray:
        """``(N,)`` bool: nothing blocks the segment from ``origin`` ``(3,)`` to each of
        ``points_world`` ``(N, 3)``. A surface point (e.g. a lidar return) counts as
        visible when the first hit lies at most ``tolerance`` metres before it: keep
        it above the points' noise (the default suits 1 cm range noise). The ground
        truth for occlusion handling (z-buffering) when colouring lidar points."""
        o = np.asarray(origin, dtype=np.float64)
        p = np.asarray(points_world, dtype=np.float64)
        if o.shape != (3,) or p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"need origin (3,) and points_world (N, 3), got {o.shape}, {p.shape}")
        seg = p - o
        length = np.linalg.norm(seg, axis=1)
        t = self.raycast(o, seg / np.where(length > 0, length, 1.0)[:, None]).t
        return t >= length - tolerance

    def true_ranges(self, T_world_sensor, points_sensor) -> np.ndarray:
        """Exact range (metres) to the scene along the direction of each point.

        ``points_sensor`` is ``(N, 3)`` in the sensor frame whose pose is the ``(4, 4)``
        ``T_world_sensor``: use it to score predicted (e.g. upsampled) lidar points,
        ``norm(p) - true_ranges(...)``. ``inf`` where the ray hits nothing, ``nan`` for
        a point at the origin.
        """
        T = np.asarray(T_world_sensor, dtype=np.float64)
        p = np.asarray(points_sensor, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_sensor must be (4, 4), got {T.shape}")
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_sensor must have shape (N, 3), got {p.shape}")
        r = np.linalg.norm(p, axis=1)
        unit = p / np.where(r > 0, r, 1.0)[:, None]
        out = self.raycast(T[:3, 3], unit @ T[:3, :3].T).t
        return np.where(r > 0, out, np.nan)


def indoor_scene(seed: int = 0, *, ceiling: bool = True) -> Scene:
    """The built-in room, in the spirit of the planar-lidar-and-stereo paper.

    A closed room (inside ``x`` in [-2, 10], ``y`` in [-4, 4], ``z`` in [0, 2.8] m)
    with floor, ceiling and four walls; a table whose top (``z`` 0.72-0.76 m) lies
    above a planar lidar at 0.45 m while its four 6 cm legs cross that plane; an arch
    (two pillars, a beam from 1.6 to 1.8 m) at ``x`` 5.8-6.0; and four boxes whose
    positions and sizes are jittered by ``seed`` (one of them lower than the lidar
    plane, so only the cameras and the multi-beam lidar see it). Table and arch do
    not depend on the seed. The seed also keys the surface textures.
    ``ceiling=False`` opens the room to the sky: upward rays then hit nothing (lidar
    returns missing, camera depth ``inf``, black pixels).
    """
    rng = np.random.default_rng([seed, 1])
    boxes = [
        Box("floor", (-2.2, -4.2, -0.2), (10.2, 4.2, 0.0)),
        Box("wall_back", (-2.2, -4.2, 0.0), (-2.0, 4.2, 2.8)),
        Box("wall_front", (10.0, -4.2, 0.0), (10.2, 4.2, 2.8)),
        Box("wall_left", (-2.0, 4.0, 0.0), (10.0, 4.2, 2.8)),
        Box("wall_right", (-2.0, -4.2, 0.0), (10.0, -4.0, 2.8)),
        Box("table_top", (3.6, 0.4, 0.72), (4.8, 1.2, 0.76)),
    ]
    leg = 0.06
    for i, (x, y) in enumerate([(3.65, 0.45), (4.69, 0.45), (3.65, 1.09), (4.69, 1.09)]):
        boxes.append(Box(f"table_leg_{i}", (x, y, 0.0), (x + leg, y + leg, 0.72)))
    boxes += [
        Box("arch_pillar_0", (5.8, -1.6, 0.0), (6.0, -1.4, 1.6)),
        Box("arch_pillar_1", (5.8, -0.4, 0.0), (6.0, -0.2, 1.6)),
        Box("arch_beam", (5.8, -1.6, 1.6), (6.0, -0.2, 1.8)),
    ]
    # (centre x, centre y, size x, size y, height): jittered crates on the floor.
    crates = [(7.6, 1.6, 0.8, 0.6, 0.9), (3.0, -2.4, 0.5, 0.5, 0.55),
              (8.6, -2.4, 1.0, 0.8, 1.2), (5.2, 2.7, 0.4, 0.4, 0.3)]
    for i, (cx, cy, sx, sy, h) in enumerate(crates):
        cx, cy = cx + rng.uniform(-0.25, 0.25), cy + rng.uniform(-0.25, 0.25)
        sx, sy, h = (v * rng.uniform(0.85, 1.15) for v in (sx, sy, h))
        if i == 3:
            h = min(h, 0.35)  # stays below the planar lidar
        boxes.append(Box(f"crate_{i}", (cx - sx / 2, cy - sy / 2, 0.0),
                         (cx + sx / 2, cy + sy / 2, h)))
    if ceiling:
        boxes.append(Box("ceiling", (-2.2, -4.2, 2.8), (10.2, 4.2, 3.0)))
    return Scene(tuple(boxes), seed=seed)

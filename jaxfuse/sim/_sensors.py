"""Simulated sensors: planar 2D lidar, multi-beam lidar, rectified stereo camera.

Each sensor is a small frozen config plus a function that renders one measurement
from a :class:`~jaxfuse.sim.Scene` and the sensor's world pose ``T_world_sensor``
(``(4, 4)``). Lidar frames: x forward, y left, z up. Camera frame: x right, y down,
z forward. Units: metres, radians, pixels. Outputs are plain numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import PinholeCamera
from ._scene import Scene
from ._texture import shade

__all__ = [
    "MultiBeamLidar",
    "MultiBeamScan",
    "PlanarLidar",
    "PlanarScan",
    "StereoCamera",
    "StereoPair",
    "beam_directions",
    "render_stereo",
    "scan_multibeam",
    "scan_planar",
]


def _pose(T, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) transform, got shape {T.shape}")
    return T


def _noisy(true_range: np.ndarray, sigma: float, rng) -> np.ndarray:
    if sigma == 0:
        return true_range.copy()
    return np.maximum(true_range + sigma * rng.standard_normal(true_range.shape), 1e-3)


# --------------------------------------------------------------------------- planar


@dataclass(frozen=True)
class PlanarLidar:
    """A planar (2D) scanning lidar; its beams lie in the lidar frame's ``z = 0`` plane.

    angular_step and field_of_view in radians (beams centred on +x, counter-clockwise
    = towards +y); max_range and range_sigma (Gaussian range noise) in metres.
    """

    angular_step: float = np.deg2rad(0.25)
    field_of_view: float = 2 * np.pi
    max_range: float = 12.0
    range_sigma: float = 0.01

    def __post_init__(self):
        if not 0 < self.angular_step <= self.field_of_view <= 2 * np.pi + 1e-9:
            raise ValueError("need 0 < angular_step <= field_of_view <= 2*pi (radians), got "
                             f"{self.angular_step}, {self.field_of_view}")
        if self.max_range <= 0 or self.range_sigma < 0:
            raise ValueError("max_range must be > 0 and range_sigma >= 0 (metres)")

    @property
    def angles(self) -> np.ndarray:
        """``(N,)`` beam angles (radians), ascending, in ``[-fov/2, fov/2)``."""
        n = int(round(self.field_of_view / self.angular_step))
        return -self.field_of_view / 2 + self.angular_step * np.arange(n)


@dataclass(frozen=True, eq=False)
class PlanarScan:
    """One planar scan of ``N`` beams (lidar frame).

    angles ``(N,)`` rad; ranges ``(N,)`` m with noise, 0 where invalid; valid ``(N,)``
    bool (hit within max_range); points ``(N, 3)`` m, ``z = 0``, zeros where invalid;
    true_ranges ``(N,)`` m, noise-free (0 where invalid).
    """

    angles: np.ndarray
    ranges: np.ndarray
    valid: np.ndarray
    points: np.ndarray
    true_ranges: np.ndarray


def scan_planar(scene: Scene, T_world_lidar, lidar: PlanarLidar = PlanarLidar(), *,
                rng=None) -> PlanarScan:
    """Scan ``scene`` with a planar lidar at pose ``T_world_lidar``.

    ``rng`` (a ``numpy.random.Generator``) draws the range noise; default seed 0.
    """
    T = _pose(T_world_lidar, "T_world_lidar")
    rng = np.random.default_rng(0) if rng is None else rng
    a = lidar.angles
    dirs = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    t = scene.raycast(T[:3, 3], dirs @ T[:3, :3].T).t
    valid = t <= lidar.max_range
    true_r = np.where(valid, t, 0.0)
    r = np.where(valid, _noisy(np.where(valid, t, 0.0), lidar.range_sigma, rng), 0.0)
    points = dirs * r[:, None]
    f32 = np.float32
    return PlanarScan(a.astype(f32), r.astype(f32), valid, points.astype(f32),
                      true_r.astype(f32))


# --------------------------------------------------------------------------- multi-beam


def _hdl64_elevations() -> tuple[float, ...]:
    # Two laser blocks like the HDL-64E: 32 upper beams +2.0..-8.33 deg (about 1/3 deg
    # apart), 32 lower beams -8.87..-24.87 deg (about 1/2 deg apart).
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.87, -24.87, 32)
    return tuple(np.deg2rad(np.concatenate([upper, lower])).tolist())


@dataclass(frozen=True)
class MultiBeamLidar:
    """A spinning multi-beam lidar (like a Velodyne).

    elevations: beam elevation angles (radians), any order; rings are numbered by
    descending elevation, **ring 0 = highest beam** (as KITTI scans are ordered and as
    range-image rows run; a real VLP-16's ``channel`` counts from the bottom beam, so
    there ``channel = 15 - ring``). azimuth_step (radians) sets the columns; max_range
    and range_sigma (Gaussian range noise) in metres. Use :meth:`vlp16` or :meth:`hdl64`.
    """

    elevations: tuple[float, ...]
    azimuth_step: float = np.deg2rad(0.2)
    max_range: float = 100.0
    range_sigma: float = 0.01

    def __post_init__(self):
        if len(self.elevations) < 2:
            raise ValueError("a multi-beam lidar needs at least 2 beam elevations")
        if not 0 < self.azimuth_step <= np.pi:
            raise ValueError(f"azimuth_step must be in (0, pi] radians, got {self.azimuth_step}")
        if self.max_range <= 0 or self.range_sigma < 0:
            raise ValueError("max_range must be > 0 and range_sigma >= 0 (metres)")

    @classmethod
    def vlp16(cls, *, azimuth_step: float = np.deg2rad(0.2), **kwargs) -> "MultiBeamLidar":
        """Velodyne VLP-16 layout: 16 beams from -15 to +15 degrees, 2 degrees apart."""
        return cls(tuple(np.deg2rad(np.arange(-15.0, 16.0, 2.0)).tolist()),
                   azimuth_step=azimuth_step, **kwargs)

    @classmethod
    def hdl64(cls, *, azimuth_step: float = np.deg2rad(0.2), **kwargs) -> "MultiBeamLidar":
        """HDL-64E-like layout: 64 beams in two unevenly spaced blocks, +2 to -24.9 deg."""
        return cls(_hdl64_elevations(), azimuth_step=azimuth_step, **kwargs)

    @property
    def ring_elevations(self) -> np.ndarray:
        """``(R,)`` elevation of each ring (radians), descending: index = ring id."""
        return np.sort(np.asarray(self.elevations, dtype=np.float64))[::-1]

    @property
    def azimuths(self) -> np.ndarray:
        """``(C,)`` column azimuths (radians), ascending from -pi."""
        return -np.pi + self.azimuth_step * np.arange(int(round(2 * np.pi / self.azimuth_step)))


@dataclass(frozen=True, eq=False)
class MultiBeamScan:
    """One multi-beam scan (lidar frame), returns only, ordered ring by ring (ring 0 =
    top) and by ascending azimuth from -pi within a ring (a KITTI ``.bin`` starts each
    ring straight ahead instead; ``ring`` carries the ids, so nothing relies on it).

    points ``(N, 3)`` m (noisy); ring ``(N,)`` int32; column ``(N,)`` int32 azimuth
    column; ranges ``(N,)`` m (noisy); true_ranges ``(N,)`` m (noise-free);
    range_image ``(R, C)`` m, noisy ranges on the ring x column grid, 0 where no
    return; elevations ``(R,)`` and azimuths ``(C,)`` rad of that grid.
    """

    points: np.ndarray
    ring: np.ndarray
    column: np.ndarray
    ranges: np.ndarray
    true_ranges: np.ndarray
    range_image: np.ndarray
    elevations: np.ndarray
    azimuths: np.ndarray


def beam_directions(elevations: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """Unit directions ``(..., 3)`` (lidar frame) from broadcastable angle arrays."""
    ce = np.cos(elevations)
    return np.stack([ce * np.cos(azimuths), ce * np.sin(azimuths),
                     np.broadcast_to(np.sin(elevations), np.broadcast(elevations,
                                                                      azimuths).shape)], -1)


def scan_multibeam(scene: Scene, T_world_lidar, lidar: MultiBeamLidar | None = None, *,
                   rng=None) -> MultiBeamScan:
    """Scan ``scene`` with a multi-beam lidar (default VLP-16) at ``T_world_lidar``."""
    T = _pose(T_world_lidar, "T_world_lidar")
    lidar = MultiBeamLidar.vlp16() if lidar is None else lidar
    rng = np.random.default_rng(0) if rng is None else rng
    el, az = lidar.ring_elevations, lidar.azimuths
    dirs = beam_directions(el[:, None], az[None, :])               # (R, C, 3)
    t = scene.raycast(T[:3, 3], dirs.reshape(-1, 3) @ T[:3, :3].T).t.reshape(len(el), len(az))
    valid = t <= lidar.max_range
    true_r = np.where(valid, t, 0.0)
    noisy = np.where(valid, _noisy(true_r, lidar.range_sigma, rng), 0.0)
    ring, column = np.nonzero(valid)
    f32 = np.float32
    return MultiBeamScan(
        points=(dirs[ring, column] * noisy[ring, column, None]).astype(f32),
        ring=ring.astype(np.int32), column=column.astype(np.int32),
        ranges=noisy[ring, column].astype(f32), true_ranges=true_r[ring, column].astype(f32),
        range_image=noisy.astype(f32), elevations=el.astype(f32), azimuths=az.astype(f32))


# --------------------------------------------------------------------------- stereo


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair of identical pinhole cameras, right one ``baseline``
    metres along the left camera's +x. ``focal`` in pixels (fx = fy), principal
    point at the image centre; image_noise is the Gaussian sigma (grey levels) added
    to each rendered image."""

    width: int = 640
    height: int = 360
    focal: float = 380.0
    baseline: float = 0.12
    image_noise: float = 1.0

    def __post_init__(self):
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size must be at least 16x16, got {self.width}x{self.height}")
        if self.focal <= 0 or self.baseline <= 0 or self.image_noise < 0:
            raise ValueError("focal and baseline must be > 0, image_noise >= 0")

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` intrinsic matrix of both cameras."""
        return np.array([[self.focal, 0.0, (self.width - 1) / 2],
                         [0.0, self.focal, (self.height - 1) / 2],
                         [0.0, 0.0, 1.0]])

    @property
    def camera(self) -> PinholeCamera:
        """The left (reference) camera as a :class:`jaxfuse.PinholeCamera`."""
        return PinholeCamera.from_matrix(self.K, width=self.width, height=self.height)


@dataclass(frozen=True, eq=False)
class StereoPair:
    """A rendered rectified pair.

    left, right ``(H, W, 3)`` uint8 RGB; depth ``(H, W)`` float32 exact z-depth (m) of
    the left camera, ``inf`` where a pixel sees nothing; K ``(3, 3)``; baseline (m)
    used for rendering; disparity_offset_px applied to the right image, so that a
    perfect matcher measures ``focal·baseline/depth + disparity_offset_px``.
    """

    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    baseline: float
    disparity_offset_px: float


def _render_view(scene: Scene, T_world_cam: np.ndarray, K: np.ndarray, width: int,
                 height: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays = rays.reshape(-1, 3) @ T_world_cam[:3, :3].T
    hit = scene.raycast(T_world_cam[:3, 3], rays)
    points = T_world_cam[:3, 3] + rays * np.where(hit.valid, hit.t, 0.0)[:, None]
    rgb = shade(scene, points, hit)
    return rgb.reshape(height, width, 3), hit.t.reshape(height, width)


def render_stereo(scene: Scene, T_world_left, stereo: StereoCamera = StereoCamera(), *,
                  disparity_offset_px: float = 0.0, rng=None) -> StereoPair:
    """Render the pair with the left camera at ``T_world_left`` (camera frame axes).

    ``disparity_offset_px`` shifts the right camera's principal point by that many
    pixels to the left, a systematic rectification error: every true disparity grows
    by it. ``rng`` draws the image noise (default seed 0).
    """
    T = _pose(T_world_left, "T_world_left")
    rng = np.random.default_rng(0) if rng is None else rng
    K = stereo.K
    T_left_right = np.eye(4)
    T_left_right[0, 3] = stereo.baseline
    K_right = K.copy()
    K_right[0, 2] -= disparity_offset_px
    left, depth = _render_view(scene, T, K, stereo.width, stereo.height)
    right, _ = _render_view(scene, T @ T_left_right, K_right, stereo.width, stereo.height)

    def to_u8(img):
        img = img * 255.0
        if stereo.image_noise:
            img = img + stereo.image_noise * rng.standard_normal(img.shape[:2])[..., None]
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    return StereoPair(to_u8(left), to_u8(right), depth.astype(np.float32), K,
                      float(stereo.baseline), float(disparity_offset_px))

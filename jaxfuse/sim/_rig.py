"""The sensor rig, injectable systematic errors, frames and trajectories.

Rig frame: x forward, y left, z up, origin on the floor below the rig. ``T_b_a``
maps frame ``a`` into ``b``; the frames are ``world``, ``rig``, ``cam`` (left
camera: x right, y down, z forward), ``planar`` and ``multibeam`` (lidar frames:
x forward, y left, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import PinholeCamera, se3_exp
from ._scene import Scene, indoor_scene
from ._sensors import (MultiBeamLidar, MultiBeamScan, PlanarLidar, PlanarScan, StereoCamera,
                       render_stereo, scan_multibeam, scan_planar)

__all__ = ["Errors", "Frame", "Rig", "Truth", "render_frame", "simulate", "trajectory"]

_se3_exp = jax.jit(se3_exp)  # one compiled program: faster to first use than eager ops


def _translation(x, y, z) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


@dataclass(frozen=True)
class Rig:
    """Sensors and where they sit on the rig (positions in metres, rig frame).

    The stereo pair's midpoint is at ``camera_position``, both cameras pitched down by
    ``camera_pitch`` (radians) and looking along +x; the left camera is on the +y
    side. The lidars' axes are the rig's. ``multibeam=None`` leaves that sensor out.
    """

    stereo: StereoCamera = StereoCamera()
    planar: PlanarLidar = PlanarLidar()
    multibeam: MultiBeamLidar | None = field(default_factory=MultiBeamLidar.vlp16)
    camera_position: tuple[float, float, float] = (0.2, 0.0, 0.95)
    camera_pitch: float = 0.0
    planar_position: tuple[float, float, float] = (0.25, 0.0, 0.45)
    multibeam_position: tuple[float, float, float] = (0.0, 0.0, 1.3)

    @property
    def T_rig_cam(self) -> np.ndarray:
        """``(4, 4)`` pose of the left camera in the rig frame."""
        s, c = np.sin(self.camera_pitch), np.cos(self.camera_pitch)
        T = _translation(*self.camera_position)
        T[1, 3] += self.stereo.baseline / 2
        # Columns: camera x (right), y (down), z (forward) in rig coordinates.
        T[:3, :3] = np.array([[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]])
        return T

    @property
    def T_rig_planar(self) -> np.ndarray:
        return _translation(*self.planar_position)

    @property
    def T_rig_multibeam(self) -> np.ndarray:
        return _translation(*self.multibeam_position)

    @property
    def T_cam_planar(self) -> np.ndarray:
        """True ``(4, 4)`` extrinsic planar lidar -> left camera."""
        return _inverse(self.T_rig_cam) @ self.T_rig_planar

    @property
    def T_cam_multibeam(self) -> np.ndarray:
        """True ``(4, 4)`` extrinsic multi-beam lidar -> left camera."""
        return _inverse(self.T_rig_cam) @ self.T_rig_multibeam


@dataclass(frozen=True)
class Errors:
    """Systematic errors injected into what a frame reports (ground truth is kept in
    :class:`Truth`).

    disparity_offset_px: added to every true disparity (pixels) by shifting the right
        image's principal point; ``1/Z_stereo = 1/Z_true + offset/(focal·baseline)``.
    baseline_scale: the reported baseline is ``baseline_scale`` x the true one, so
        stereo depth comes out ``baseline_scale`` x too far.
    extrinsic_offset: 6-vector SE(3) tangent ``(v, w)`` (metres, radians); both
        reported extrinsics are ``T_cam_lidar_true @ se3_exp(extrinsic_offset)``, so
        the correction a calibration should find is ``se3_exp(-extrinsic_offset)``
        applied on the right.
    """

    disparity_offset_px: float = 0.0
    baseline_scale: float = 1.0
    extrinsic_offset: tuple[float, ...] = (0.0,) * 6

    def __post_init__(self):
        if self.baseline_scale <= 0:
            raise ValueError(f"baseline_scale must be > 0, got {self.baseline_scale}")
        if np.shape(self.extrinsic_offset) != (6,):
            raise ValueError("extrinsic_offset must be a 6-vector (v, w), got shape "
                             f"{np.shape(self.extrinsic_offset)}")
        object.__setattr__(self, "extrinsic_offset",
                           tuple(float(x) for x in np.asarray(self.extrinsic_offset)))

    def perturb(self, T_cam_lidar: np.ndarray) -> np.ndarray:
        """The reported extrinsic for a true ``(4, 4)`` ``T_cam_lidar``."""
        offset = np.asarray(self.extrinsic_offset, dtype=np.float64)
        if not offset.any():
            return np.array(T_cam_lidar, dtype=np.float64)
        delta = np.asarray(_se3_exp(jnp.asarray(offset, dtype=jnp.float32)), dtype=np.float64)
        return T_cam_lidar @ delta


@dataclass(frozen=True, eq=False)
class Truth:
    """Exact ground truth of a frame (metres, ``(4, 4)`` transforms)."""

    baseline: float
    disparity_offset_px: float
    T_cam_planar: np.ndarray
    T_cam_multibeam: np.ndarray
    T_world_rig: np.ndarray
    T_world_cam: np.ndarray
    T_world_planar: np.ndarray
    T_world_multibeam: np.ndarray


@dataclass(frozen=True, eq=False)
class Frame:
    """Everything the rig records at one time step, as a user would receive it.

    left, right: ``(H, W, 3)`` uint8 RGB rectified pair. depth: ``(H, W)`` float32
    exact z-depth (m) of the left camera (the ground truth, not a measurement).
    K ``(3, 3)`` and camera (:class:`jaxfuse.PinholeCamera`) of the left camera.
    baseline: reported baseline (m), including any injected scale error.
    planar, multibeam: the scans (lidar frames); multibeam may be None.
    T_cam_planar, T_cam_multibeam: reported ``(4, 4)`` lidar -> left camera
    extrinsics (``T_cam_lidar``), including any injected offset.
    truth: the exact values behind the reported ones.
    """

    index: int
    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    camera: PinholeCamera
    baseline: float
    planar: PlanarScan
    multibeam: MultiBeamScan | None
    T_cam_planar: np.ndarray
    T_cam_multibeam: np.ndarray
    truth: Truth

    @property
    def focal(self) -> float:
        return float(self.K[0, 0])


def trajectory(num_frames: int, *, length: float = 1.5) -> np.ndarray:
    """``(T, 4, 4)`` rig poses ``T_world_rig``: from the origin ``length`` metres
    along +x, weaving up to 0.2 m sideways with up to 6 degrees of yaw. Stays clear
    of every object of :func:`indoor_scene` for ``length <= 2``."""
    if not isinstance(num_frames, (int, np.integer)) or num_frames < 1:
        raise ValueError(f"num_frames must be an int >= 1, got {num_frames!r}")
    if not (np.isfinite(length) and length >= 0):
        raise ValueError(f"length must be >= 0 metres, got {length}")
    s = np.linspace(0.0, 1.0, num_frames) if num_frames > 1 else np.zeros(1)
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    yaw = np.deg2rad(6.0) * np.sin(2 * np.pi * s)
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3] = length * s
    poses[:, 1, 3] = 0.2 * np.sin(2 * np.pi * s)
    return poses


def _check_seed(**values) -> None:
    for name, value in values.items():  # (numpy's own message names neither)
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
            raise ValueError(f"{name} must be an int >= 0, got {value!r}")


def render_frame(scene: Scene, T_world_rig, *, rig: Rig = Rig(), errors: Errors = Errors(),
                 seed: int = 0, index: int = 0) -> Frame:
    """Render all sensors of ``rig`` at pose ``T_world_rig`` (``(4, 4)``).

    Noise is drawn from ``(seed, index)``, so a frame is reproducible on its own.
    """
    _check_seed(seed=seed, index=index)
    T_world_rig = np.asarray(T_world_rig, dtype=np.float64)
    if T_world_rig.shape != (4, 4):
        raise ValueError(f"T_world_rig must be (4, 4), got {T_world_rig.shape}")
    rngs = [np.random.default_rng([seed, index, k]) for k in range(3)]
    T_world_cam = T_world_rig @ rig.T_rig_cam
    T_world_planar = T_world_rig @ rig.T_rig_planar
    T_world_multibeam = T_world_rig @ rig.T_rig_multibeam
    pair = render_stereo(scene, T_world_cam, rig.stereo,
                         disparity_offset_px=errors.disparity_offset_px, rng=rngs[0])
    planar = scan_planar(scene, T_world_planar, rig.planar, rng=rngs[1])
    multibeam = (None if rig.multibeam is None else
                 scan_multibeam(scene, T_world_multibeam, rig.multibeam, rng=rngs[2]))
    truth = Truth(rig.stereo.baseline, errors.disparity_offset_px, rig.T_cam_planar,
                  rig.T_cam_multibeam, T_world_rig, T_world_cam, T_world_planar,
                  T_world_multibeam)
    return Frame(index=index, left=pair.left, right=pair.right, depth=pair.depth, K=pair.K,
                 camera=rig.stereo.camera, baseline=rig.stereo.baseline * errors.baseline_scale,
                 planar=planar, multibeam=multibeam,
                 T_cam_planar=errors.perturb(rig.T_cam_planar),
                 T_cam_multibeam=errors.perturb(rig.T_cam_multibeam), truth=truth)


def simulate(num_frames: int = 1, *, seed: int = 0, scene: Scene | None = None,
             rig: Rig = Rig(), errors: Errors = Errors(), length: float = 1.5) -> list[Frame]:
    """A sequence of ``num_frames`` frames along :func:`trajectory` through
    ``scene`` (default ``indoor_scene(seed)``, whose objects the trajectory clears for
    ``length <= 2`` metres); deterministic in ``seed``."""
    _check_seed(seed=seed)
    if scene is None and length > 2:  # (at 100 m the last frames saw nothing)
        raise ValueError(f"length {length} m drives the rig into the default scene's walls "
                         "(at most 2 m); pass a scene= of your own for a longer drive")
    scene = indoor_scene(seed) if scene is None else scene
    return [render_frame(scene, T, rig=rig, errors=errors, seed=seed, index=i)
            for i, T in enumerate(trajectory(num_frames, length=length))]

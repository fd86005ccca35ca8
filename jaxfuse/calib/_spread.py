"""Scene spread: how far a refinement moves when it sees only part of the scene.

The Gauss-Newton standard deviations of :class:`CalibResult` count measurement noise
only. On real frames the translation error is mostly bias: the objective's minimum
sits where this scene's edges and surfaces put it, centimetres from the true pose,
and it moves with the scene. Refining again on column windows of the same frames
(the same sensors, less of the scene) measures that directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._status import Status
from ..geometry import PinholeCamera
from ._pipeline import Checks, calibrate
from ._views import crop_columns, pose_change, window_columns

__all__ = ["SceneSpread", "scene_spread"]

@dataclass(frozen=True)
class SceneSpread:
    """Largest rotation (deg) and translation (cm) between the refined pose and its
    refinement on one window; ``windows`` maps each window to its ``(deg, cm)`` (NaN
    where that refinement gave no answer) and ``poses`` to its refined ``(4, 4)`` pose.
    ``status``: a :class:`~jaxfuse.Status` code, ``OK`` when every window's refinement
    gave an answer, else the status of the first that did not (``TOO_FEW_POINTS`` for a
    window that holds too few lidar points): the spread then covers the others only."""

    rotation_deg: float
    translation_cm: float
    windows: dict[str, tuple[float, float]]
    poses: dict[str, np.ndarray]
    status: int


def scene_spread(T, frames, camera: PinholeCamera, *, objective: str = "auto",
                 fraction: float = 2 / 3, **options) -> SceneSpread:
    """Refine again from ``T`` (a :func:`calibrate` result, ``(4, 4)``) on the left,
    centre and right windows, ``fraction`` of the image wide, of every frame (rotation
    search off: the windows start at the answer) and report how far each lands.
    ``options``: the other keyword arguments of :func:`calibrate` the result was
    refined with (``stages``, ``edge_weight``, ``edge_angle_deg``, ``stereo_bias``,
    ``stereo_points``).

    On the three shared full frames the translation spread (2.3-4.4 cm) is within a
    factor of two of the error against the given calibration (3.3-6.4 cm), where the
    Gauss-Newton sigmas per axis range from 1.5-3.1 cm (OpenCalib) down to 0.1-0.2 cm
    (KITTI stereo). On scenes a third narrower it is erratic (within a factor of two
    in 5 of 9; a window with too few edges blows it up), and it cannot see a bias the
    whole frame shares (``benchmarks/calib_eval.md``). Costs three refinements (and,
    once per image size, their compilation).
    """
    if not 0.2 <= fraction < 1.0:
        raise ValueError(f"fraction must be in [0.2, 1), got {fraction}")
    frames = list(frames)
    T = np.asarray(T, np.float64)
    windows, poses, status = {}, {}, Status.OK
    for name, (x0, w) in window_columns(camera.width, fraction).items():
        cut = [crop_columns(f, camera, x0, w) for f in frames]
        fit = calibrate(T, [c[0] for c in cut], cut[0][1], objective=objective,
                        search_deg=0.0,
                        checks=Checks(restarts=0, starts=0, windows=False, lens=False), **options)
        poses[name] = fit.T_cam_lidar
        code = int(fit.result.status)
        failed = not Status.refined(code)  # or too few points in the window
        if failed and status == Status.OK:
            status = code
        windows[name] = (np.nan, np.nan) if failed else pose_change(T, poses[name])
    change = np.array(list(windows.values()))
    worst = (np.nan, np.nan) if np.isnan(change).all() else np.nanmax(change, axis=0)
    return SceneSpread(rotation_deg=float(worst[0]), translation_cm=float(worst[1]),
                       windows=windows, poses=poses, status=int(status))

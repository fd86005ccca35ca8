"""Views of the frames a refinement fits: image windows, and how far two poses differ."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import PinholeCamera

__all__ = ["WINDOWS", "crop_columns", "pose_change", "window_columns"]

WINDOWS = ("left", "centre", "right")


def crop_columns(frame, camera: PinholeCamera, x0: int, width: int):
    """``(frame, camera)`` cut to image columns ``x0 .. x0 + width``; the principal
    point moves with the cut, disparity values are unchanged (pixels)."""
    if not 0 <= x0 < x0 + width <= camera.width:
        raise ValueError(f"columns {x0}..{x0 + width} are not inside the image's "
                         f"0..{camera.width}")
    cut = PinholeCamera(fx=camera.fx, fy=camera.fy, cx=float(camera.cx) - x0, cy=camera.cy,
                        width=width, height=camera.height)
    cols = slice(x0, x0 + width)
    disparity = (None if frame.disparity is None
                 else np.ascontiguousarray(frame.disparity[:, cols]))
    return dataclasses.replace(frame, image=np.ascontiguousarray(frame.image[:, cols]),
                               disparity=disparity), cut


def window_columns(width: int, fraction: float) -> dict[str, tuple[int, int]]:
    """``{name: (x0, w)}`` of the left, centre and right windows ``fraction`` of
    ``width`` wide."""
    w = round(fraction * width)
    return dict(zip(WINDOWS, ((0, w), ((width - w) // 2, w), (width - w, w))))


def pose_change(T0, T1) -> tuple[float, float]:
    """Rotation (degrees) and translation (cm) of ``T0^-1 T1``."""
    D = np.linalg.solve(np.asarray(T0, np.float64), np.asarray(T1, np.float64))
    angle = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return float(angle), float(100 * np.linalg.norm(D[:3, 3]))

"""Chessboard stereo calibration (Zhang's method, through OpenCV) and rectification.

The steps, each usable on its own:

1. :func:`detect_chessboard_pairs` finds the board's inner corners in every left/right
   image pair (``cv2.findChessboardCorners`` + ``cv2.cornerSubPix``) and says why a
   pair was rejected.
2. :func:`calibrate_stereo` fits each camera's intrinsics and distortion
   (``cv2.calibrateCamera``), the rig's extrinsics (``cv2.stereoCalibrate``) and the
   rectification (``cv2.stereoRectify``), and returns a :class:`StereoCalibration`
   with how well the views determine each rectified view (``ray_sigma``).
3. :func:`rectify_pair` rectifies any later pair with it; depth from the rectified
   pair is ``disparity_to_depth(d, focal=calib.focal, baseline=calib.baseline)``.

Conventions: pixels for image coordinates; the board's square size sets the unit of
every translation (give it in metres to get the baseline in metres). Distortion is
OpenCV's 5-coefficient model ``(k1, k2, p1, p2, k3)`` (ROS ``plumb_bob``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .._status import Status
from ._disparity import to_grey

__all__ = ["RAY_SIGMA_WARNING", "Chessboard", "PairDetection", "RectificationMaps",
           "StereoCalibration", "calibrate_stereo", "describe_ray_sigma",
           "detect_chessboard_pairs", "find_chessboard", "rectification_maps",
           "rectify_pair", "rectify_points", "reject_unpaired_views"]

_FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
# cornerSubPix's half window as a fraction of the smallest corner spacing in the image.
# Its full window (2·half + 1) then covers about 0.6 of a square: large enough for
# many gradient samples, small enough never to reach a neighbouring corner.
_SUBPIX_FRACTION = 0.3
_SUBPIX_LIMITS = (2, 11)

RAY_SIGMA_WARNING = 1.0
"""Pixels: a rectified view determined worse than this somewhere (``ray_sigma``) makes
the calibration's ``status`` ``VIEW_UNDETERMINED`` and ``jaxfuse calibrate-stereo`` warn.
Block matching compares rows of the two rectified images, so an error of a pixel or more
there misaligns them."""


@dataclass(frozen=True)
class Chessboard:
    """A planar chessboard target.

    ``cols`` x ``rows`` counts inner corners (where four squares meet), not squares:
    OpenCV's classic target is ``Chessboard(9, 6)``. ``square`` is the edge length of
    one square in the unit you want translations in (metres, usually).
    """

    cols: int = 9
    rows: int = 6
    square: float = 1.0

    def __post_init__(self):
        if int(self.cols) != self.cols or int(self.rows) != self.rows or min(
                self.cols, self.rows) < 2:
            raise ValueError(f"a chessboard needs at least 2x2 inner corners, got "
                             f"{self.cols}x{self.rows}")
        if self.cols == self.rows:
            raise ValueError(f"a {self.cols}x{self.rows} board looks the same rotated by 90°, "
                             f"so corners cannot be matched between views; use a board with "
                             f"different inner-corner counts (e.g. 9x6)")
        if not np.isfinite(self.square) or self.square <= 0:
            raise ValueError(f"square size must be a positive length, got {self.square}")

    @classmethod
    def parse(cls, text: str, *, square: float = 1.0) -> Chessboard:
        """``Chessboard.parse("9x6", square=0.025)``: inner corners as ``COLSxROWS``."""
        parts = text.lower().split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise ValueError(f"board size must be COLSxROWS inner corners like 9x6, "
                             f"got {text!r}")
        return cls(int(parts[0]), int(parts[1]), float(square))

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """``(cols·rows, 3)`` float32 corner positions on the board (z = 0), row by row."""
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        points = np.zeros((self.cols * self.rows, 3), dtype=np.float32)
        points[:, :2] = grid * self.square
        return points


def _min_spacing(corners: np.ndarray, board: Chessboard) -> float:
    grid = corners.reshape(board.rows, board.cols, 2)
    along_rows = np.linalg.norm(np.diff(grid, axis=1), axis=-1)
    along_cols = np.linalg.norm(np.diff(grid, axis=0), axis=-1)
    return float(min(along_rows.min(), along_cols.min()))


def find_chessboard(image: np.ndarray, board: Chessboard, *,
                    subpix_window: int | None = None) -> np.ndarray | None:
    """Sub-pixel inner corners ``(cols·rows, 2)`` float32 (pixels), or None if not found.

    ``image`` is uint8 grey ``(H, W)`` or RGB ``(H, W, 3)``. Corners come row by row in
    OpenCV's order. ``subpix_window`` is ``cv2.cornerSubPix``'s half window in pixels;
    by default it adapts to the board's size in the image (0.3 × the smallest corner
    spacing, within 2..11). A fixed large window (OpenCV's samples use 11) reaches
    neighbouring corners on small or slanted boards and roughly doubles the RMS.
    """
    grey = to_grey(image, "image")
    found, corners = cv2.findChessboardCorners(grey, board.pattern_size, flags=_FIND_FLAGS)
    if not found:
        return None
    if subpix_window is None:
        half = int(np.clip(np.floor(_SUBPIX_FRACTION * _min_spacing(corners, board)),
                           *_SUBPIX_LIMITS))
    elif subpix_window >= 1:
        half = int(subpix_window)
    else:
        raise ValueError(f"subpix_window must be a positive number of pixels, got "
                         f"{subpix_window}")
    most = (min(grey.shape) - 5) // 2  # cv2.cornerSubPix's bound
    if half > most:
        raise ValueError(f"subpix_window {half} px does not fit a {grey.shape[1]}x"
                         f"{grey.shape[0]} image (at most {most}); leave it unset to adapt "
                         "it to the board")
    corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(np.float32)


@dataclass(frozen=True)
class PairDetection:
    """The board found (or not) in one left/right image pair.

    ``corners_*`` are ``(cols·rows, 2)`` float32 pixels, None where not found;
    ``image_size`` is ``(width, height)``; ``reason`` is empty for a usable pair and
    otherwise says why it was rejected.
    """

    left: str
    right: str
    corners_left: np.ndarray | None
    corners_right: np.ndarray | None
    image_size: tuple[int, int] | None
    reason: str = ""

    @property
    def ok(self) -> bool:
        return not self.reason


def _load_grey(item, side: str, index: int) -> tuple[str, np.ndarray | None, str]:
    """(name, grey image or None, reason) for a path or an array."""
    if isinstance(item, (str, Path)):
        path = Path(item)
        if not path.is_file():
            return path.name, None, f"{side} image not found: {path}"
        from ..io._common import cut_short, imdecode

        data = path.read_bytes()
        why = cut_short(data)
        if why is not None:
            return path.name, None, f"{side} image unreadable (cut short or corrupt: {why})"
        image = imdecode(data, cv2.IMREAD_GRAYSCALE)
        if image is None:
            return path.name, None, f"{side} image unreadable (corrupt or not an image)"
        return path.name, image, ""
    return f"{side}[{index}]", to_grey(item, f"{side} image {index}"), ""


def detect_chessboard_pairs(left_images, right_images, board: Chessboard, *,
                            subpix_window: int | None = None) -> list[PairDetection]:
    """Find the board in each pair; one :class:`PairDetection` per pair, in order.

    ``left_images`` and ``right_images`` are equally long sequences of image paths or
    uint8 arrays, pair ``i`` being ``(left_images[i], right_images[i])``. A pair is
    rejected (with its reason) when an image is missing or unreadable, the two
    images differ in size, the size differs from the first usable pair's, or the
    board is not found in both. Raises ``ValueError`` for empty or unequal lists.
    """
    left_images, right_images = list(left_images), list(right_images)
    if len(left_images) != len(right_images):
        raise ValueError(f"{len(left_images)} left images but {len(right_images)} right "
                         f"images: give one right image per left image, in the same order")
    if not left_images:
        raise ValueError("no image pairs given")
    detections, size = [], None
    for i, (left_item, right_item) in enumerate(zip(left_images, right_images)):
        lname, lgrey, lwhy = _load_grey(left_item, "left", i)
        rname, rgrey, rwhy = _load_grey(right_item, "right", i)
        reason = "; ".join(r for r in (lwhy, rwhy) if r)
        pair_size = None if lgrey is None else (lgrey.shape[1], lgrey.shape[0])
        if not reason:
            reason = _size_mismatch(lgrey, rgrey, size)
        corners = (None, None)
        if not reason:
            corners = tuple(find_chessboard(g, board, subpix_window=subpix_window)
                            for g in (lgrey, rgrey))
            missing = [s for s, c in zip(("left", "right"), corners) if c is None]
            if missing:
                reason = (f"no {board.cols}x{board.rows} chessboard found in "
                          f"{' and '.join(missing)} image")
            else:
                size = pair_size
        detections.append(PairDetection(lname, rname, *corners, image_size=pair_size,
                                        reason=reason))
    return detections


def _left_to_right(used, board: Chessboard, side_flags: int = 0):
    """Each pair's left -> right camera pose from the two cameras calibrated alone:
    ``(rotation vectors (P, 3), translations (P, 3))``."""
    objects = [board.object_points()] * len(used)
    poses = []
    for side in ("left", "right"):
        corners = [getattr(d, f"corners_{side}").reshape(-1, 1, 2) for d in used]
        _rms, _K, _dist, rvecs, tvecs = cv2.calibrateCamera(
            objects, corners, used[0].image_size, None, None, flags=side_flags)
        poses.append([(cv2.Rodrigues(r)[0], np.ravel(t)) for r, t in zip(rvecs, tvecs)])
    rotations, translations = [], []
    for (R_l, t_l), (R_r, t_r) in zip(*poses):
        R = R_r @ R_l.T
        rotations.append(cv2.Rodrigues(R)[0].ravel())
        translations.append(t_r - R @ t_l)
    return np.array(rotations), np.array(translations)


def reject_unpaired_views(detections, board: Chessboard, *, k3: bool = False
                          ) -> list[PairDetection]:
    """``detections`` with the pairs rejected whose two images cannot show the board at one
    moment: the left -> right pose a pair implies (each camera calibrated alone) lies
    more than 10 times the median pair's deviation, and more than 1 degree or 5 % of the
    baseline, from the pairs' median. Such a pair (files matched out of order, a board
    that moved between two unsynchronised shots) drags the rig's fit far off (the shared
    chessboard set with two right images swapped: 81 deg and 208 mm from the other pairs,
    which lie within 0.24 deg and 1.8 mm). Unchanged with fewer than 3 usable pairs or
    when a camera cannot be calibrated alone."""
    detections = list(detections)
    used = [i for i, d in enumerate(detections) if d.ok]
    if len(used) < 3:
        return detections
    try:
        rotations, translations = _left_to_right([detections[i] for i in used], board,
                                                 cv2.CALIB_FIX_K3 if k3 else 0)
    except cv2.error:
        return detections
    deg = np.degrees(np.linalg.norm(rotations - np.median(rotations, axis=0), axis=1))
    t_ref = np.median(translations, axis=0)
    mm = 1000.0 * np.linalg.norm(translations - t_ref, axis=1)
    far = ((deg > max(10 * np.median(deg), 1.0))
           | (mm > max(10 * np.median(mm), 50.0 * np.linalg.norm(t_ref))))
    for i, d_deg, d_mm in zip(np.asarray(used)[far], deg[far], mm[far]):
        d = detections[i]
        detections[i] = PairDetection(
            d.left, d.right, d.corners_left, d.corners_right, d.image_size,
            reason=f"its left-right pose lies {d_deg:.1f} deg / {d_mm:.0f} mm from the other "
                   "pairs' (not taken at one moment, or not partners)")
    return detections


def _size_mismatch(left: np.ndarray, right: np.ndarray, size) -> str:
    """Why a pair cannot join the others because of its image size ('' if it can)."""
    (lh, lw), (rh, rw) = left.shape, right.shape
    if (lh, lw) != (rh, rw):
        return f"left is {lw}x{lh} but right is {rw}x{rh}"
    if size is not None and (lw, lh) != size:
        return f"images are {lw}x{lh}, the first usable pair {size[0]}x{size[1]}"
    return ""


def _as_float(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """float64 array of ``shape`` (OpenCV's ``(1, 5)`` or ``(3, 1)`` flattened too)."""
    array = np.asarray(value, dtype=np.float64)
    if array.size != np.prod(shape) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be a finite {shape} array, got {array.shape}")
    return array.reshape(shape)


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A calibrated, rectified stereo rig (float64 numpy; OpenCV conventions).

    - ``image_size``: ``(width, height)`` pixels of the unrectified (and rectified) images.
    - ``K_left``, ``K_right`` ``(3, 3)`` and ``dist_left``, ``dist_right`` ``(5,)``:
      intrinsics and distortion of the raw cameras.
    - ``R_right_left`` ``(3, 3)``, ``t_right_left`` ``(3,)``: the right camera's pose,
      ``x_right = R_right_left @ x_left + t_right_left`` (OpenCV's ``R``, ``T``).
    - ``rect_left``, ``rect_right`` ``(3, 3)``: rotation of each raw camera frame into
      its rectified frame (OpenCV's ``R1``, ``R2``); ``P_left``, ``P_right`` ``(3, 4)``:
      rectified projections (``P1``, ``P2``), equal principal points, so disparity
      ``u_left - u_right`` gives depth ``focal · baseline / disparity``.
    - ``rms_left``, ``rms_right``, ``rms_stereo``: reprojection RMS (pixels) of the
      fits; NaN when unknown (e.g. loaded from ROS files). ``view_rms`` ``(M, 2)``:
      per used pair, left and right, from the stereo fit (None when unknown).
    - ``ray_sigma`` ``(2,)``: for the left and the right camera, the largest standard
      deviation (pixels) over the rectified view of where a rectified pixel's ray
      lands in the raw image, from how the camera's intrinsics and distortion move
      when one view is left out (see :func:`calibrate_stereo`); ``ray_sigma_at``
      ``(2, 2)``: the raw pixel ``(u, v)`` where each is largest. Near the image
      centre it is the principal point's uncertainty; where no board was seen the
      distortion polynomial is extrapolated and it grows. None when unknown.
    """

    image_size: tuple[int, int]
    K_left: np.ndarray
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    R_right_left: np.ndarray
    t_right_left: np.ndarray
    rect_left: np.ndarray
    rect_right: np.ndarray
    P_left: np.ndarray
    P_right: np.ndarray
    rms_left: float = float("nan")
    rms_right: float = float("nan")
    rms_stereo: float = float("nan")
    view_rms: np.ndarray | None = None
    ray_sigma: np.ndarray | None = None
    ray_sigma_at: np.ndarray | None = None

    def __post_init__(self):
        width, height = (int(v) for v in self.image_size)
        if width <= 0 or height <= 0:
            raise ValueError(f"image_size must be positive (width, height), got "
                             f"{self.image_size}")
        object.__setattr__(self, "image_size", (width, height))
        for name, shape in (("K_left", (3, 3)), ("dist_left", (5,)), ("K_right", (3, 3)),
                            ("dist_right", (5,)), ("R_right_left", (3, 3)),
                            ("t_right_left", (3,)), ("rect_left", (3, 3)),
                            ("rect_right", (3, 3)), ("P_left", (3, 4)),
                            ("P_right", (3, 4))):
            object.__setattr__(self, name, _as_float(name, getattr(self, name), shape))
        P1, P2 = self.P_left, self.P_right
        if abs(P2[1, 3]) > abs(P2[0, 3]) or P2[0, 3] >= 0:
            raise ValueError("only horizontal rigs with the right camera to the right of "
                             "the left one are supported (P_right[0, 3] must be < 0); "
                             "swap the cameras or rotate the images")
        if not np.allclose(P1[:, :3], P2[:, :3], atol=1e-6):
            raise ValueError("rectified left and right intrinsics differ (P_left[:, :3] != "
                             "P_right[:, :3]); rectify with equal principal points "
                             "(cv2.CALIB_ZERO_DISPARITY) so disparity maps to depth")
        for name, shape in (("view_rms", None), ("ray_sigma", (2,)), ("ray_sigma_at", (2, 2))):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.float64)
                if shape is not None and value.shape != shape:
                    raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
                object.__setattr__(self, name, value)

    def undetermined_cameras(self) -> list[tuple[str, float, np.ndarray]]:
        """``(side, ray_sigma, ray_sigma_at)`` of each camera (``"left"``, ``"right"``)
        whose rectified view is determined worse than :data:`RAY_SIGMA_WARNING` pixels
        somewhere, or not at all (``ray_sigma`` NaN or inf: see :func:`describe_ray_sigma`);
        empty when both are within it or ``ray_sigma`` is unknown."""
        if self.ray_sigma is None:
            return []
        return [(side, float(sigma), at) for side, sigma, at
                in zip(("left", "right"), self.ray_sigma, self.ray_sigma_at)
                if not sigma <= RAY_SIGMA_WARNING]

    @property
    def status(self) -> np.int32:
        """int32 :class:`~jaxfuse.Status`: ``VIEW_UNDETERMINED`` when either camera is in
        :meth:`undetermined_cameras`, else ``OK`` (also when ``ray_sigma`` is unknown)."""
        undetermined = bool(self.undetermined_cameras())
        return np.int32(Status.VIEW_UNDETERMINED if undetermined else Status.OK)

    def outlier_views(self, factor: float = 3.0) -> np.ndarray:
        """Indices (into the pairs used, in order) of the views whose stereo-fit RMS, the
        worse of left and right, exceeds ``factor`` times the median view's: a board that
        moved between the two exposures (unsynchronised cameras) or a corner found in
        the wrong place. Empty when ``view_rms`` is unknown."""
        if self.view_rms is None or len(self.view_rms) == 0:
            return np.zeros(0, dtype=np.int64)
        worst = self.view_rms.max(axis=1)
        return np.flatnonzero(worst > factor * np.median(worst))

    @property
    def focal(self) -> float:
        """Rectified focal length (pixels), the ``focal`` of ``disparity_to_depth``."""
        return float(self.P_left[0, 0])

    @property
    def baseline(self) -> float:
        """Distance between the rectified camera centres (unit of the board squares)."""
        return float(-self.P_right[0, 3] / self.P_right[0, 0])

    @property
    def K_rect(self) -> np.ndarray:
        """``(3, 3)`` intrinsics shared by both rectified images."""
        return self.P_left[:, :3].copy()

    @property
    def Q(self) -> np.ndarray:
        """``(4, 4)`` disparity-to-depth matrix of ``cv2.reprojectImageTo3D``."""
        f, cx, cy = self.P_left[0, 0], self.P_left[0, 2], self.P_left[1, 2]
        return np.array([[1.0, 0.0, 0.0, -cx], [0.0, 1.0, 0.0, -cy], [0.0, 0.0, 0.0, f],
                         [0.0, 0.0, 1.0 / self.baseline, 0.0]])

    @property
    def T_rect_left(self) -> np.ndarray:
        """``(4, 4)`` raw left camera frame -> rectified left frame (a pure rotation).

        A lidar extrinsic calibrated against the raw left camera becomes
        ``T_rect_lidar = calib.T_rect_left @ T_cam_lidar`` for the rectified images.
        """
        T = np.eye(4)
        T[:3, :3] = self.rect_left
        return T

    @property
    def T_right_left(self) -> np.ndarray:
        """``(4, 4)`` raw left camera frame -> raw right camera frame."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_right_left, self.t_right_left
        return T

    def rectified_camera(self):
        """The rectified left camera as a :class:`jaxfuse.PinholeCamera`."""
        from jaxfuse.geometry import PinholeCamera

        width, height = self.image_size
        return PinholeCamera.from_matrix(self.K_rect, width=width, height=height)


def _too_few_message(detections, usable: int, min_pairs: int) -> str:
    reasons = Counter(d.reason.split(":")[0] for d in detections if not d.ok)
    summary = "; ".join(f"{n} x {why}" for why, n in reasons.most_common(3))
    return (f"only {usable} of {len(detections)} image pairs show the board in both images, "
            f"need at least {min_pairs}" + (f" (rejected: {summary})" if summary else "")
            + "; check the board size (inner corners, e.g. 9x6) and add more views")


def calibrate_stereo(detections, board: Chessboard, *, min_pairs: int = 5,
                     fix_intrinsics: bool = False, fix_k3: bool = False,
                     alpha: float = 0.0) -> StereoCalibration:
    """Calibrate and rectify a stereo rig from :func:`detect_chessboard_pairs` output.

    Each camera is calibrated alone (Zhang's method, ``cv2.calibrateCamera``; these fits
    give ``rms_left``/``rms_right``), then ``cv2.stereoCalibrate`` fits the rig's
    extrinsics and, starting from those intrinsics, refines them jointly (``rms_stereo``);
    ``fix_intrinsics=True`` keeps the per-camera intrinsics instead (with 0.1 px corner
    noise on a synthetic rig, joint refinement cut the rotation error from 0.26° to
    0.1°). ``fix_k3=True`` holds the sixth-order radial term at 0 (OpenCV's
    ``CALIB_FIX_K3``): for a lens of mild distortion seen in few views it is the term
    the views determine least, and it dominates ``ray_sigma`` near the image corners.
    ``alpha`` is ``cv2.stereoRectify``'s free scaling: 0 (default) zooms so every
    rectified pixel is valid, 1 keeps every source pixel. Pairs
    :func:`reject_unpaired_views` rejects are left out. Raises ``ValueError`` when
    fewer than ``min_pairs`` (at least 3) pairs are usable, naming the rejection reasons.

    ``ray_sigma`` is a leave-one-view-out jackknife of each camera's own fit (the
    camera refitted without each view in turn, from the full fit): where corner errors
    are independent it matches first-order propagation of the fit's covariance, and where
    neighbouring corners share their errors (real detections) it is larger (2.1-2.4x on
    OpenCV's sample set, ``benchmarks/stereo_calib_eval.md``), as it should be.
    """
    detections = reject_unpaired_views(detections, board, k3=fix_k3)
    used = [d for d in detections if d.ok]
    if len(used) < max(int(min_pairs), 3):
        raise ValueError(_too_few_message(detections, len(used), max(int(min_pairs), 3)))
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be within [0, 1], got {alpha}")
    size = used[0].image_size
    objects = [board.object_points()] * len(used)
    left = [d.corners_left.reshape(-1, 1, 2) for d in used]
    right = [d.corners_right.reshape(-1, 1, 2) for d in used]
    k3 = cv2.CALIB_FIX_K3 if fix_k3 else 0
    flags = (cv2.CALIB_FIX_INTRINSIC if fix_intrinsics else cv2.CALIB_USE_INTRINSIC_GUESS) | k3
    try:
        rms_left, K_left, dist_left, *_ = cv2.calibrateCameraExtended(
            objects, left, size, None, None, flags=k3)
        rms_right, K_right, dist_right, *_ = cv2.calibrateCameraExtended(
            objects, right, size, None, None, flags=k3)
        (rms_stereo, K_left, dist_left, K_right, dist_right, R, T, _E, _F, _rv, _tv,
         view_rms) = cv2.stereoCalibrateExtended(
            objects, left, right, K_left, dist_left, K_right, dist_right, size, None, None,
            flags=flags,
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6))
        R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
            K_left, dist_left, K_right, dist_right, size, R, T,
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
    except cv2.error as err:
        raise ValueError(f"OpenCV calibration failed ({err.err}); the views may be "
                         f"degenerate: tilt the board differently between views") from None
    sigma_at = [_ray_sigma(objects, corners, K, dist, rect, P1, size, k3)
                for corners, K, dist, rect in ((left, K_left, dist_left, R1),
                                               (right, K_right, dist_right, R2))]
    return StereoCalibration(
        image_size=size, K_left=K_left, dist_left=dist_left, K_right=K_right,
        dist_right=dist_right, R_right_left=R, t_right_left=T, rect_left=R1,
        rect_right=R2, P_left=P1, P_right=P2, rms_left=float(rms_left),
        rms_right=float(rms_right), rms_stereo=float(rms_stereo),
        view_rms=np.asarray(view_rms).reshape(-1, 2),
        ray_sigma=np.array([s for s, _ in sigma_at]),
        ray_sigma_at=np.array([at for _, at in sigma_at]))


def describe_ray_sigma(sigma: float, at) -> str:
    """How well a rectified view is determined, in words, from its ``ray_sigma`` (px)
    and ``ray_sigma_at`` (raw pixel): "determined only to ..." or why it is not at all."""
    if np.isnan(sigma):
        return "not determined: none of its pixels lands inside the raw image"
    if np.isinf(sigma):
        return "not determined: too few views to refit the camera without one of them"
    return f"determined only to {sigma:.2f} px (1 sigma) near raw pixel ({at[0]:.0f}, {at[1]:.0f})"


def _ray_sigma(objects, corners, K, dist, rect, P, size, flags, grid=(17, 13)):
    """Largest leave-one-view-out (jackknife) standard deviation, in pixels, of where a
    rectified pixel's ray lands in the raw image, over a ``grid`` of the rectified view
    that falls inside the raw image, and the raw pixel ``(u, v)`` where it is largest.
    ``(inf, that pixel)`` when a camera refitted without one view fails (too few views
    to tell)."""
    width, height = size
    u, v = np.meshgrid(np.linspace(0, width - 1, grid[0]), np.linspace(0, height - 1, grid[1]))
    K_rect = P[:, :3]
    rays = np.stack([(u.ravel() - K_rect[0, 2]) / K_rect[0, 0],
                     (v.ravel() - K_rect[1, 2]) / K_rect[1, 1], np.ones(u.size)], axis=1)
    rays = rays @ rect  # rect maps raw -> rectified, so x_raw = rect.T @ x_rect
    rays = rays[rays[:, 2] > 0]
    pixels = _land(rays, K, dist)
    inside = ((pixels >= 0) & (pixels <= [width - 1, height - 1])).all(axis=1)
    if not inside.any():
        return float("nan"), np.array([np.nan, np.nan])
    n = len(objects)
    landed = []
    for i in range(n):
        keep = [j for j in range(n) if j != i]
        try:
            _rms, K_i, dist_i, *_ = cv2.calibrateCamera(
                [objects[j] for j in keep], [corners[j] for j in keep], size, K.copy(),
                dist.copy(), flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS)
        except cv2.error:
            return float("inf"), pixels[int(np.argmax(inside))]
        landed.append(_land(rays, K_i, dist_i))
    landed = np.asarray(landed)
    spread = landed - landed.mean(axis=0)
    sigma = np.sqrt((n - 1) / n * np.einsum("vpk,vpk->p", spread, spread))
    worst = int(np.argmax(np.where(inside, sigma, -1.0)))
    return float(sigma[worst]), pixels[worst]


def _land(rays: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """``(N, 2)`` raw pixels of ``(N, 3)`` rays in the camera frame."""
    return cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class RectificationMaps:
    """``cv2.remap`` tables (fixed-point ``CV_16SC2`` pairs) for each camera."""

    image_size: tuple[int, int]
    left: tuple[np.ndarray, np.ndarray]
    right: tuple[np.ndarray, np.ndarray]


def rectification_maps(calibration: StereoCalibration) -> RectificationMaps:
    """Remap tables of both cameras; build once and reuse for a sequence of pairs."""
    size = calibration.image_size
    left = cv2.initUndistortRectifyMap(calibration.K_left, calibration.dist_left,
                                       calibration.rect_left, calibration.P_left, size,
                                       cv2.CV_16SC2)
    right = cv2.initUndistortRectifyMap(calibration.K_right, calibration.dist_right,
                                        calibration.rect_right, calibration.P_right, size,
                                        cv2.CV_16SC2)
    return RectificationMaps(size, tuple(left), tuple(right))


def rectify_pair(left: np.ndarray, right: np.ndarray, calibration: StereoCalibration, *,
                 maps: RectificationMaps | None = None,
                 interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
    """Undistort and rectify a raw pair: corresponding points end up on the same row.

    ``left``/``right`` are ``(H, W)`` or ``(H, W, C)`` images of the calibrated size;
    the results have the same shape and dtype. Pass ``maps`` from
    :func:`rectification_maps` to skip rebuilding the tables for every pair.
    """
    maps = rectification_maps(calibration) if maps is None else maps
    width, height = calibration.image_size
    out = []
    for name, image, table in (("left", left, maps.left), ("right", right, maps.right)):
        image = np.asarray(image)
        if image.ndim not in (2, 3) or image.shape[:2] != (height, width):
            raise ValueError(f"{name} image is {image.shape}, the calibration is for "
                             f"{width}x{height} images: rectify images of the calibrated "
                             f"camera at its calibrated resolution")
        out.append(cv2.remap(image, table[0], table[1], interpolation))
    return out[0], out[1]


def rectify_points(points: np.ndarray, calibration: StereoCalibration, *,
                   side: str = "left") -> np.ndarray:
    """Raw pixel coordinates ``(N, 2)`` -> rectified pixel coordinates ``(N, 2)``."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must be (N, 2) pixels, got {points.shape}")
    K, dist, rect, P = ((calibration.K_left, calibration.dist_left, calibration.rect_left,
                         calibration.P_left) if side == "left" else
                        (calibration.K_right, calibration.dist_right, calibration.rect_right,
                         calibration.P_right))
    return cv2.undistortPoints(points.reshape(-1, 1, 2), K, dist, R=rect, P=P).reshape(-1, 2)

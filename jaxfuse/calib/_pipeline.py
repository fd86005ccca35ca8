"""Coarse-to-fine refinement of one extrinsic from numpy frames (the user-facing path).

Stages go from strongly smoothed maps with wide robust scales, refining rotation
only (a rotation error moves every projected point by many pixels; a translation
error of centimetres moves only near points), to sharp maps refining all six axes.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
from dataclasses import dataclass

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_metres
from .._options import CALIB_OBJECTIVES
from .._program_store import stored_jit
from .._status import Status, status_message
from ..colorize import project_points, visible
from ..geometry import PinholeCamera, invert, se3_exp, se3_log
from ..io import SEAM_MIN_PAIRS, SEAM_TOLERANCE_CM, seam_gap
from ..stereo import to_grey
from ._losses import CauchyOrGemanMcClure
from ._objectives import (STEREO_BIAS, EdgeData, MIData, StereoData, edge_residuals,
                          mutual_information, stereo_residuals)
from ._prepare import (ORIENTATIONS, _canny, _oriented, fill_disparity, lidar_edges,
                       smooth_disparity)
from ._refine import (AXES, CalibResult, Term, _all_residuals, refine,
                      refine_mutual_information, search_rotation)
from ._verdict import (LENS_SCALES, Check, Verdict, corner_radius, gain_z, lens_fit, mi_gain_z,
                       point_losses, spread_by_axis, undetermined_axes)
from ._views import WINDOWS, pose_change, window_columns

__all__ = ["OBJECTIVES", "Calibration", "CalibFrame", "Stage", "DEFAULT_STAGES", "STEREO_STAGES",
           "calibrate", "default_stages", "resolve_objective"]

OBJECTIVES = CALIB_OBJECTIVES
ROTATION_AXES = ("rx", "ry", "rz")  # Stage(free=...) that holds the translation


@dataclass(frozen=True)
class CalibFrame:
    """One recorded frame, numpy.

    points ``(N, 3)`` lidar frame (metres); image ``(H, W, 3)`` uint8 RGB of an
    undistorted pinhole camera; rings ``(N,)`` laser ids (needed for edges);
    intensity ``(N,)`` reflectance (needed for ``"mi"``); disparity ``(H, W)`` stereo
    disparity of ``image`` (pixels, NaN invalid) with ``focal_baseline`` = f·B, for
    the stereo objective; time ``(N,)`` seconds of each point's return (for the
    verdict's ``motion`` check), or None.
    """

    points: np.ndarray
    image: np.ndarray
    rings: np.ndarray | None = None
    intensity: np.ndarray | None = None
    disparity: np.ndarray | None = None
    focal_baseline: float | None = None
    time: np.ndarray | None = None

    def subset(self, keep) -> CalibFrame:
        """This frame with the points ``keep`` (a boolean mask or indices) selects: their
        rings, intensity and time alike."""
        def pick(values):
            return None if values is None else np.asarray(values)[keep]

        return dataclasses.replace(self, points=pick(self.points), rings=pick(self.rings),
                                   intensity=pick(self.intensity), time=pick(self.time))


@dataclass(frozen=True)
class Stage:
    """One coarse-to-fine stage; lengths in pixels at a 720 px focal length (scaled up
    with the camera's focal). ``smooth`` is the Gaussian blur of the disparity map
    (0: the raw map) and of the edge-distance and MI maps, which take at least 1 px,
    as does the edge loss's ``scale``: a stage of ``smooth=0`` refines stereo on the raw
    disparity and edges on the 1 px map. ``free=None`` refines all six axes. The loss
    is Cauchy with ``scale``, or Geman-McClure when ``redescending`` (gross outliers
    such as depth-edge mixing stop pulling; use it last, near the optimum: it is
    non-convex).
    ``degenerate``: see :func:`refine` (directions observed this much worse than the
    best one are held)."""

    smooth: float
    scale: float
    free: tuple[str, ...] | None = None
    max_steps: int = 50
    redescending: bool = False
    degenerate: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.smooth) and self.smooth >= 0):
            raise ValueError(f"Stage smooth must be >= 0 pixels, got {self.smooth}")
        if not (np.isfinite(self.scale) and self.scale > 0):  # (0 gave an all-NaN answer)
            raise ValueError(f"Stage scale must be > 0 pixels, got {self.scale}")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"Stage max_steps must be a positive integer, got {self.max_steps}")
        if not (np.isfinite(self.degenerate) and self.degenerate >= 0):
            raise ValueError(f"Stage degenerate must be >= 0, got {self.degenerate}")


DEFAULT_PRIOR = (6.0, 40.0)
"""The change from the start (deg, cm) trusted when no drift is stated: the starts the
refinement was measured to recover from on the shared frames reach 5° / 30 cm
(``benchmarks/calib_eval.md``, basin of convergence), and a trusted answer there lies
within 0.6° / 8 cm of the reference. A larger change rests on nothing measured."""


@dataclass(frozen=True)
class Checks:
    """Settings of the verdict :func:`calibrate` gives its answer (see
    :mod:`jaxfuse.calib._verdict`); angles in degrees, lengths in centimetres.

    restarts: refinements of the last stages (the last one alone when the last two
        share their settings) from the answer moved by ``restart_size`` (random axes
        and directions, fixed seed); each start must fit significantly worse than the
        answer and each must land within ``tolerance`` of it (0: not checked).
    starts: whole refinements (every stage, the rotation search too) from the start
        moved by ``start_size`` (random axes and directions, fixed seed); each must land
        within ``start_tolerance`` of the answer (0: not checked). A scene that
        determines the pose has one basin around it, wider than the start's error; one
        whose answer depends on where the refinement began does not. The tolerance's
        translation is twice the restarts': on the shared frames the refinements from
        such starts land within 0.1 deg / 3.2 cm of right answers (along their weak
        axis), and 0.34-1.4 deg / 14-15 cm from the wrong answers that pass every other
        check.
    windows: refine again (the same stages as the restarts) on the left, centre and
        right two-thirds of every image, from the answer; each must land within
        ``window_tolerance`` (a scene whose parts disagree does not determine the pose).
    lens: profile the last stage over a radial lens distortion at the answer; the best
        one must scale the image's corners by at most ``lens_tolerance`` (a fraction of
        their radius): an image that fits best with a distortion was not undistorted
        with the intrinsics given, and the answer compensates for it.
    min_z: the significance (jackknife z over image tiles) that "fits better" needs,
        for the answer against the start and against each restart's start.
    prior: the drift expected from the start ``(deg, cm)``; a larger change is not
        trusted (default :data:`DEFAULT_PRIOR`, 6° / 40 cm; None: not checked).
    motion: for frames whose points carry their time, the most the sensor may have
        travelled during the sweep, as its seam shows it (:func:`seam_gap`, cm; None:
        not checked): a scan recorded while moving and not deskewed biases the answer
        (the KITTI stereo frame at 10 m/s: up to 44 cm) where no other check sees it.
    """

    restarts: int = 4
    restart_size: tuple[float, float] = (0.5, 5.0)
    starts: int = 2
    start_size: tuple[float, float] = (1.0, 5.0)
    start_tolerance: tuple[float, float] = (0.2, 6.0)
    tolerance: tuple[float, float] = (0.2, 3.0)
    windows: bool = True
    window_tolerance: tuple[float, float] = (0.3, 15.0)
    lens: bool = True
    lens_tolerance: float = 0.03
    min_z: float = 2.0
    prior: tuple[float, float] | None = DEFAULT_PRIOR
    motion: float | None = SEAM_TOLERANCE_CM

    def __post_init__(self):
        for name in ("restarts", "starts"):
            n = getattr(self, name)
            if int(n) != n or n < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {n}")
        for name in ("restart_size", "start_size", "tolerance", "start_tolerance",
                     "window_tolerance", "prior"):
            pair = getattr(self, name)
            if pair is None:
                continue
            if (len(pair) != 2 or not all(np.isfinite(v) and v >= 0 for v in pair)
                    or not any(pair)):
                raise ValueError(f"{name} must be (degrees, centimetres), both >= 0 and not "
                                 f"both 0, got {pair!r}")
        if not 0 < self.lens_tolerance < 0.5:
            raise ValueError(f"lens_tolerance must be a fraction of the corner radius in "
                             f"(0, 0.5), got {self.lens_tolerance}")
        if not np.isfinite(self.min_z) or self.min_z < 0:
            raise ValueError(f"min_z must be >= 0, got {self.min_z}")


@dataclass(frozen=True)
class Calibration:
    """What :func:`calibrate` returns: the refined extrinsic and whether to trust it.

    T_cam_lidar: ``(4, 4)`` float64, the refined lidar -> camera extrinsic.
    T_start: ``(4, 4)`` float64, the start it was refined from.
    objective: the objective used (``"auto"`` resolved).
    result: the last stage's :class:`CalibResult` (costs, sigmas, solver status), with
        ``cost_initial`` the last stage's cost at ``T_start``.
    verdict: the :class:`Verdict`: ``trusted``, and the measured ``reasons`` when not.
    restarts: ``(K, 4, 4)`` where the restarts of the ``restarts`` check landed.
    """

    T_cam_lidar: np.ndarray
    T_start: np.ndarray
    objective: str
    result: CalibResult
    verdict: Verdict
    restarts: np.ndarray

    @property
    def trusted(self) -> bool:
        """Whether every check of the verdict passed."""
        return self.verdict.trusted

    @property
    def reasons(self) -> tuple[str, ...]:
        """Why the result is not trusted (one line per failed check; empty if trusted)."""
        return self.verdict.reasons

    @property
    def status(self):
        """The last stage's solver status, a :class:`~jaxfuse.Status` code (the verdict,
        not the status, says whether to trust the result)."""
        return self.result.status


DEFAULT_STAGES = (
    Stage(smooth=6.0, scale=3.0, free=ROTATION_AXES, max_steps=200),
    Stage(smooth=3.0, scale=1.5, free=ROTATION_AXES, max_steps=200),
    Stage(smooth=2.0, scale=1.0, max_steps=200),
    Stage(smooth=1.0, scale=0.5, redescending=True, max_steps=200),
)
"""Stages of the image-only objectives (edges, mi). ``max_steps`` is a cap the solver
should not reach: at 50, the last stages and the verdict's window refinements stopped
short on KITTI left images (shallow translation valleys), so whether the windows check
passed depended on where the cap cut a refinement, not on the scene
(``benchmarks/calib_eval.md``)."""

STEREO_STAGES = (
    Stage(smooth=6.0, scale=3.0, free=ROTATION_AXES, max_steps=100),
    Stage(smooth=3.0, scale=1.5, free=ROTATION_AXES, max_steps=100),
    Stage(smooth=0.0, scale=0.5, max_steps=100),
    Stage(smooth=0.0, scale=0.5, max_steps=100),
)
"""Stages of the objectives with stereo. Smoothing the disparity map biases the
translation (on KITTI 000000 the forward offset of the minimum grows from about 2 to
7-15 cm at ``smooth`` 1-2 px), so the translation is refined on the raw map only, twice
(the second stage reselects the points at the pose the first reached). All stages share
``max_steps`` (a static argument of the solver: one compile serves all four; the
rotation stages converge in 30-40 steps)."""


def default_stages(objective: str) -> tuple[Stage, ...]:
    """:data:`STEREO_STAGES` for an objective with stereo, else :data:`DEFAULT_STAGES`."""
    return STEREO_STAGES if "stereo" in objective else DEFAULT_STAGES


def _select(points, T0, camera, margin=0.25, columns=None):
    """Points in front of the camera and near its field of view under ``T0``; with
    ``columns`` ``(u0, u1)``, only those projecting into those image columns."""
    p = points @ T0[:3, :3].T + T0[:3, 3]
    z = p[:, 2]
    zs = np.where(z > 0.5, z, 1.0)
    u = float(camera.fx) * p[:, 0] / zs + float(camera.cx)
    v = float(camera.fy) * p[:, 1] / zs + float(camera.cy)
    mw, mh = margin * camera.width, margin * camera.height
    keep = (z > 0.5) & (u > -mw) & (u < camera.width + mw) & (v > -mh) & (v < camera.height + mh)
    if columns is not None:
        keep &= (u >= columns[0]) & (u < columns[1])
    return keep


def _bucket(n: int) -> int:
    """Padded length: a power of two, at least 1024. Every new length is a new compile
    (15-25 s on KITTI); a start or a frame whose counts differ by a few per cent then
    rarely crosses a length (the 10 benchmark starts select 2.7k-3.1k edges on KITTI
    and on OpenCalib: steps of 1024 would put 3072 right among them)."""
    return max(1024, 1 << (max(int(n), 1) - 1).bit_length())


def _pad(arrays, n, fill=0.0):
    return np.stack([np.concatenate([a, np.full((n - len(a),) + a.shape[1:], fill, a.dtype)])
                     for a in arrays])


def _has_stereo(frame) -> bool:
    return frame.disparity is not None and bool(frame.focal_baseline)


def resolve_objective(objective: str, frames) -> str:
    """The objective :func:`calibrate` uses for ``objective`` on ``frames`` ("auto":
    stereo+edges when a frame has stereo, else edges); a ValueError names what a frame
    lacks for it. With stereo+edges, frames without a disparity map add their edges
    only (a drive recorded with and without the right camera refines as one)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
    stereo = [_has_stereo(f) for f in frames]
    if objective == "auto":
        objective = "stereo+edges" if any(stereo) else "edges"
    if "stereo" in objective and not any(stereo):
        raise ValueError(f"objective {objective!r} needs a disparity map and focal_baseline "
                         "(a right image); use 'edges' or 'mi' without one")
    if objective == "stereo" and not all(stereo):
        raise ValueError(f"objective 'stereo' needs a disparity map for every frame (frame "
                         f"{stereo.index(False)} has none); use 'stereo+edges', where frames "
                         "without one add their edges")
    if "edges" in objective and any(f.rings is None for f in frames):
        raise ValueError("the edge objective needs ring ids for every frame's points")
    if objective == "mi" and any(f.intensity is None for f in frames):
        raise ValueError("the 'mi' objective needs lidar intensity for every frame")
    return objective


def _check(frames, camera):
    if not frames:
        raise ValueError("calibrate needs at least one frame")
    for i, f in enumerate(frames):
        if not isinstance(f, CalibFrame):
            raise ValueError(f"frame {i} must be a calib.CalibFrame (calib.from_kitti, "
                             f"from_opencalib or built), got {type(f).__name__}")
        _check_optional(i, f, camera)
        pts = np.asarray(f.points)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise ValueError(f"frame {i}: points must have shape (N, 3), N > 0, got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError(f"frame {i}: points contain NaN or infinite values")
        check_metres(pts, f"frame {i}")
        if f.intensity is not None and (np.shape(f.intensity) != (len(pts),)
                                        or not np.isfinite(f.intensity).all()):
            raise ValueError(f"frame {i}: intensity must be {len(pts)} finite values (one per "
                             "point); pass intensity=None to go without")
        if f.image.shape[:2] != (camera.height, camera.width):
            raise ValueError(f"frame {i}: image is {f.image.shape[1]}x{f.image.shape[0]} but "
                             f"the camera is {camera.width}x{camera.height}")


def _check_options(T0, stages, edge_weight, edge_angle_deg, stereo_points, checks) -> None:
    """:func:`calibrate`'s start and options, before anything is computed."""
    if T0.shape != (4, 4) or not np.isfinite(T0).all():
        raise ValueError(f"T0 must be a finite (4, 4) matrix, got shape {T0.shape}")
    R = T0[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0
            and np.allclose(T0[3], [0, 0, 0, 1])):
        raise ValueError("T0 must be a rigid transform (rotation block orthonormal within "
                         "1e-3 with det +1, last row 0 0 0 1)")
    if not stages or not all(isinstance(s, Stage) for s in stages):
        raise ValueError("stages must be a non-empty sequence of calib.Stage")
    if not (np.isfinite(edge_weight) and edge_weight >= 0):
        raise ValueError(f"edge_weight must be >= 0, got {edge_weight}")
    if not 0.0 <= edge_angle_deg <= 45.0:
        raise ValueError(f"edge_angle_deg must be within [0, 45] degrees, got {edge_angle_deg}")
    if int(stereo_points) != stereo_points or stereo_points < 1:
        raise ValueError(f"stereo_points must be a positive integer, got {stereo_points}")
    if not isinstance(checks, Checks):
        raise ValueError(f"checks must be a calib.Checks, got {type(checks).__name__}")


def _check_optional(i: int, f: CalibFrame, camera) -> None:
    """A frame's time, disparity and focal_baseline, where given, fit its points and image."""
    n = len(np.asarray(f.points))
    if f.time is not None and np.shape(f.time) != (n,):
        raise ValueError(f"frame {i}: time must be ({n},) seconds, one per point, got shape "
                         f"{np.shape(f.time)}")
    if f.time is not None and not np.isfinite(f.time).all():  # (motion: "not measured")
        raise ValueError(f"frame {i}: time holds {int((~np.isfinite(f.time)).sum())} "
                         "non-finite values; give every point's time, or time=None")
    if f.disparity is not None and np.shape(f.disparity) != (camera.height, camera.width):
        raise ValueError(f"frame {i}: disparity is {np.shape(f.disparity)}, the camera's "
                         f"image ({camera.height}, {camera.width})")
    fb = f.focal_baseline
    if fb is not None and not (np.isfinite(fb) and fb > 0):
        raise ValueError(f"frame {i}: focal_baseline must be f·B > 0 (pixel·metres), got {fb}")


def _bias_mask(names) -> np.ndarray:
    names = tuple(names)
    bad = [n for n in names if n not in STEREO_BIAS]
    if bad:
        raise ValueError(f"stereo_bias must name terms from {STEREO_BIAS}, got {names!r}")
    return np.array([float(n in names) for n in STEREO_BIAS], np.float32)


def _compact(term: Term, T, camera, points, priority, at_most, at_least=0):
    """``points`` (one ``(n_i, 3)`` array per frame, aligned with the rows of
    ``term.data``) cut to those ``term`` keeps at ``T`` (see :func:`_visible_at`), at
    most ``at_most`` per frame (those of lowest ``priority``, one ``(n_i,)`` array per
    frame), and padded to a common bucket of at least ``at_least``: ``(frames, n, 3)``
    and its ``(frames, n)`` mask. Masked-out points cost solver work without changing
    a residual (two thirds of KITTI's stereo set)."""
    keep = np.asarray(_visible_at(T, term, camera).data.mask)
    cut = []
    for p, k, rank in zip(points, keep, priority):
        idx = np.flatnonzero(k[:len(p)])
        if len(idx) > at_most:
            idx = np.sort(idx[np.argsort(rank[idx], kind="stable")[:at_most]])
        cut.append(p[idx])
    n = max(_bucket(max(len(c) for c in cut)), at_least)
    return _pad(cut, n), _pad([np.ones(len(c), bool) for c in cut], n, False)


def _terms(kind, frames, sel, edges, stage, px, edge_weight, bias, T, camera, stereo_len=0,
           stereo_points=8192, edge_len=0):
    """Terms of one stage, all frames pooled (leading frame axis), restricted to the
    points valid at ``T`` (stereo: on measured disparity, away from its holes).
    The stereo points are cut to those, at most ``stereo_points`` per frame (ranked by
    a fixed pseudo-random number per lidar point, so every pose keeps nearly the same
    subset), and padded to at least ``stereo_len`` (an earlier stage's length: later
    stages keep fewer points, and equal shapes share one compile); the edge points (a
    few thousand, and more of them come into view as the pose improves) keep the run's
    selection, masked, padded to at least ``edge_len``. ``edges``: per frame, for each of
    :data:`ORIENTATIONS`, the lidar edges (found along rings, then across them) and
    the image's Canny edges of that orientation, measured on that orientation's map."""
    def loss(scale):
        return CauchyOrGemanMcClure(scale, stage.redescending)

    terms = []
    if "stereo" in kind:
        with_stereo = [i for i, f in enumerate(frames) if _has_stereo(f)]
        frames = [frames[i] for i in with_stereo]
        sel = [sel[i] for i in with_stereo]
        pts = [np.asarray(f.points, np.float32)[s] for f, s in zip(frames, sel)]
        n = _bucket(max(len(p) for p in pts))
        padded = jnp.asarray(_pad(pts, n))
        mask = _unhidden(T, padded, jnp.asarray(_pad([np.ones(len(p), bool) for p in pts], n,
                                                      False)), camera, round(4 * px))
        maps = [fill_disparity(smooth_disparity(f.disparity, stage.smooth * px))
                for f in frames]
        fb = np.array([f.focal_baseline for f in frames], np.float32)
        k = len(frames)
        data = StereoData(padded, mask,
                          jnp.asarray(np.stack([np.where(m[1], m[0], np.nan) for m in maps])),
                          jnp.asarray(fb), jnp.asarray(np.tile(bias, (k, 1))),
                          jnp.full((k,), stage.scale, jnp.float32), hold_bias_weights=True)
        rank = [np.random.default_rng(0).random(len(f.points))[s] for f, s in zip(frames, sel)]
        pts, mask = _compact(Term(stereo_residuals, data, frames=True), T, camera, pts, rank,
                             stereo_points, stereo_len)
        data = eqx.tree_at(lambda d: (d.points, d.mask, d.disparity), data,
                           (jnp.asarray(pts), jnp.asarray(mask),
                            jnp.asarray(np.stack([m[0] for m in maps]))))
        terms.append(Term(stereo_residuals, data, loss(stage.scale),
                          outside=jnp.float32(2.0 * stage.scale), frames=True))
    if "edges" in kind:
        sigma = max(stage.smooth, 1.0) * px
        pts, channel, dist = zip(*(_oriented(e, sigma, 3 * sigma + 5) for e in edges))
        n = max(_bucket(max(len(p) for p in pts)), edge_len)
        data = EdgeData(jnp.asarray(_pad(pts, n)),
                        jnp.asarray(_pad([np.ones(len(p), bool) for p in pts], n, False)),
                        jnp.asarray(np.stack(dist)), jnp.asarray(_pad(channel, n, 0)))
        terms.append(_visible_at(T, Term(edge_residuals, data, loss(max(stage.scale, 1.0) * px),
                                         weight=jnp.float32(edge_weight),
                                         outside=jnp.float32(2.0 * max(stage.scale, 1.0) * px),
                                         frames=True), camera))
    return terms


def calibrate(T0, frames, camera: PinholeCamera, *, objective: str = "auto",
              stages=None, edge_weight: float = 1.0, edge_angle_deg: float = 20.0,
              search_deg: float = 3.0, stereo_bias=("offset", "column2"),
              stereo_points: int = 8192, checks: Checks = Checks(),
              hold_undetermined: bool = False, progress=None) -> Calibration:
    """Refine ``T0`` (``(4, 4)`` lidar -> camera) from ``frames`` (list of :class:`CalibFrame`)
    and judge the answer.

    ``objective``: ``"auto"`` (stereo+edges when every frame has a disparity map, else
    edges), ``"stereo"``, ``"edges"``, ``"stereo+edges"`` or ``"mi"``. Before the
    stages, the first stage's cost is searched over a rotation grid of ``+-search_deg``
    (0 to skip; see :func:`search_rotation`). ``stages``: default
    :func:`default_stages` of the objective. ``stereo_bias``: the :data:`STEREO_BIAS`
    terms of the stereo disparity error profiled out per frame (``()`` for none; the
    default models a rectification yaw; adding ``"scale"`` makes the forward offset
    less observable). ``edge_angle_deg``: lidar edges found along rings match only
    image edges more than this far from level, those found across rings only image
    edges more than this far from upright (0 matches every edge to every image edge).
    ``stereo_points``: the most stereo points a stage fits per frame, a fixed
    pseudo-random subset of those valid (every start then fits the same number: one
    compile for all).

    The verdict (:mod:`jaxfuse.calib._verdict`, settings :class:`Checks`): the last
    stage converged; the answer fits significantly better than ``T0``; restarts from
    around the answer come back to it from starts that fit worse; whole refinements
    from around ``T0`` land on it too; the left, centre and right parts of the scene,
    refined alone from the answer, stay near it; the change is within the
    ``prior`` drift (the user's, else :data:`DEFAULT_PRIOR`); and, for frames whose
    points carry their time, the sweep closes at its seam (the lidar stood still or the
    scan was deskewed).
    ``hold_undetermined``: the axes the restarts find undetermined (one plane of a
    planar lidar leaves some free) are held at ``T0`` and the others refined again,
    judged the same way; ``verdict.held`` names them. The restarts, the starts, the
    windows and the probes run on one thread per core (each is a few compiled solves,
    which XLA runs on one core); their answers are those of one thread.
    ``progress``, if given, is called as ``progress(stage_index, result)`` after each
    stage.
    """
    frames = list(frames)
    _check(frames, camera)
    kind = resolve_objective(objective, frames)
    stages = default_stages(kind) if stages is None else tuple(stages)
    T0 = np.asarray(T0, np.float64)
    _check_options(T0, stages, edge_weight, edge_angle_deg, stereo_points, checks)
    px = max(1.0, float(camera.fx) / 720.0)
    bias = _bias_mask(stereo_bias)

    def fit(T_start, stages, search_deg, progress=None, columns=None, lengths=(0, 0)):
        sel = [_select(np.asarray(f.points, np.float64), T_start, camera, columns=columns)
               for f in frames]
        if kind == "mi":
            return _calibrate_mi(T_start, frames, camera, sel, stages, px, progress, search_deg,
                                 lengths[0])
        return _calibrate_ls(T_start, kind, frames, camera, sel, stages, px, edge_weight,
                             edge_angle_deg, bias, search_deg, int(stereo_points), progress,
                             columns, lengths)

    def run(stages):
        return fit(T0, stages, search_deg, progress)

    result, fitted = run(stages)
    judge = _Judge(kind, camera, fitted, checks, fit, search_deg)
    held = _free_axes(stages, free=False)
    if hold_undetermined:
        # hold what the scene does not determine at the start, refine the rest again
        T1 = np.asarray(result.T_cam_lidar, np.float64)
        undetermined, probes = judge.probe_axes(T1)
        held = tuple(a for a in AXES if a in held or a in undetermined)
        kept = tuple(a for a in AXES if a not in held)
        if not kept:
            check = Check("axes", False, float(len(undetermined)), 0.0,
                          "no axis is determined by these frames: " + probes)
            return Calibration(T0, T0, kind, result, Verdict((check,), undetermined, held),
                               np.zeros((0, 4, 4)))
        if undetermined:
            stages = tuple(dataclasses.replace(st, free=tuple(a for a in kept if a in
                                                              _free_axes([st])))
                           for st in stages if set(kept) & set(_free_axes([st])))
            result, fitted = run(stages)
            judge = _Judge(kind, camera, fitted, checks, fit, search_deg)
    verdict, ends = judge(T0, result)
    motion, unmeasured = ((None, ()) if checks.motion is None
                          else _motion_check(frames, checks.motion))
    verdict = dataclasses.replace(verdict, held=held, unmeasured=unmeasured,
                                  checks=verdict.checks + ((motion,) if motion else ()))
    return Calibration(np.asarray(result.T_cam_lidar, np.float64), T0, kind, result, verdict,
                       ends)


def _searched(stage) -> tuple[str, ...]:
    """The rotation axes the grid search before ``stage`` covers: those it refines."""
    return tuple(a for a in ROTATION_AXES if a in _free_axes([stage]))


def _free_axes(stages, *, free: bool = True) -> tuple[str, ...]:
    """The axes some stage refines (``free=False``: those none refines)."""
    on = {a for st in stages for a in AXES if st.free is None or a in st.free}
    return tuple(a for a in AXES if (a in on) == free)


def _calibrate_ls(T0, kind, frames, camera, sel, stages, px, edge_weight, edge_angle_deg,
                  bias, search_deg, stereo_points, progress, columns=None, lengths=(0, 0)):
    """The least-squares stages; returns the last stage's result (relative to ``T0``)
    and ``[(stage, terms)]`` of every stage, for the verdict's restarts. ``columns``:
    the edges too only where they project into those image columns at ``T0`` (the
    verdict's windows); ``lengths``: the least padded lengths of the stereo and edge
    terms (a window padded to the whole frame's lengths reuses its compiled solve)."""
    edges = None
    if "edges" in kind:
        edges = []
        for f in frames:
            lidar = lidar_edges(f.points, f.rings, intensity=f.intensity, split=True)
            image = _canny(f.image, ORIENTATIONS, blur=px, angle_deg=edge_angle_deg)
            edges.append([(e[_select(e.astype(np.float64), T0, camera, columns=columns)], m)
                          for e, m in zip(lidar, image)])
    T = jnp.asarray(T0, jnp.float32)
    stereo_len, edge_len = lengths
    fitted = []
    for i, stage in enumerate(stages):
        terms = _terms(kind, frames, sel, edges, stage, px, edge_weight, bias, T, camera,
                       stereo_len, stereo_points, edge_len)
        stereo_len = terms[0].data.mask.shape[-1] if "stereo" in kind else 0
        if i == 0 and search_deg > 0 and _searched(stage):
            T, _ = search_rotation(T, eqx.Partial(_search_score, tuple(terms), camera),
                                   span_deg=search_deg, axes=_searched(stage))
        result = refine(T, terms, camera, free=stage.free, max_steps=stage.max_steps,
                        degenerate=stage.degenerate)
        T = result.T_cam_lidar
        fitted.append((stage, tuple(terms)))
        if progress is not None:
            progress(i, result)
    # the start's cost from the verdict's per-point losses, a program the gain check
    # compiles anyway (a call of `cost` here compiled one more: 1.3 s on KITTI stereo)
    loss, mask, _ = point_losses(jnp.asarray(T0, jnp.float32), tuple(terms), camera)
    c0 = np.sum(np.asarray(loss), dtype=np.float64) / max(int(np.sum(np.asarray(mask))), 1)
    return _relative_to(result, T0, jnp.float32(c0)), fitted


def _motion_check(frames, limit_cm: float) -> tuple[Check | None, tuple[str, ...]]:
    """The ``motion`` check (:class:`Checks`) over the frames whose points carry their
    time and rings (None when none does or no seam can be measured), and a line for
    :attr:`Verdict.unmeasured` when some such frame's seam cannot be measured."""
    gaps = [seam_gap(f.points, f.rings, f.time) for f in frames
            if f.time is not None and f.rings is not None]
    measured = [(abs(g), n) for g, n in gaps if np.isfinite(g)]
    unmeasured = ()
    if len(measured) < len(gaps):
        pairs = max(n for g, n in gaps if not np.isfinite(g))
        unmeasured = (f"motion: the sweep's seam of {len(gaps) - len(measured)} of {len(gaps)} "
                      f"frames could not be measured (at most {pairs} pairs of returns there, "
                      f"{SEAM_MIN_PAIRS} needed: a sweep that ends short of where it began, or "
                      "too few rings); a scan not deskewed would go unseen there",)
    if not measured:
        return None, unmeasured
    gap, pairs = max(measured)
    ok = 100 * gap <= limit_cm
    check = Check("motion", ok, 100 * gap, limit_cm,
                  f"the sweep's start and end differ in range by {100 * gap:.1f} cm at its "
                  f"seam ({pairs} pairs; tolerance {limit_cm:g} cm)" + ("" if ok else
                  ": the lidar moved during the sweep, and a scan not deskewed biases the "
                  "extrinsic; deskew it (jaxfuse.io.deskew, with the rig's odometry), or "
                  "use frames recorded standing still"))
    return check, unmeasured


class _Judge:
    """The verdict's checks on one refinement (see :class:`Checks`). ``fitted`` holds
    ``(stage, terms)`` (MI: ``(stage, MIData)``) of every stage; ``fit(T_start,
    stages, search_deg, columns=, lengths=)`` refines again (the windows, the starts),
    ``search_deg`` the refinement's rotation search."""

    def __init__(self, kind, camera, fitted, checks: Checks, fit, search_deg=0.0):
        self.kind, self.camera, self.fitted, self.checks = kind, camera, fitted, checks
        self.fit, self.search_deg = fit, search_deg

    def __call__(self, T0, result) -> tuple[Verdict, np.ndarray]:
        T1 = np.asarray(result.T_cam_lidar, np.float64)
        checks = [self._solver(result), self._gain(T0, T1, result)]
        if self.checks.lens:
            checks.append(self._lens(T1))
        ends = np.zeros((0, 4, 4))
        undetermined = ()
        usable = bool(Status.refined(int(result.status)))
        if self.checks.restarts and usable:
            check, ends, undetermined = self._restarts(T1)
            checks.append(check)
        if self.checks.starts and usable:
            checks.append(self._starts(T0, T1))
        if self.checks.windows and usable:
            checks.append(self._windows(T1))
        if self.checks.prior is not None:
            checks.append(self._prior(T0, T1))
        return Verdict(tuple(checks), undetermined), ends

    def _solver(self, result) -> Check:
        status = int(result.status)
        return Check("solver", bool(Status.refined(status)), float(status),
                     float(Status.MAX_STEPS),
                     f"last stage: solver {status_message(status)} ({int(result.num_points)} "
                     "points)")

    def _z(self, T_from, T_to) -> float:
        stage, data = self.fitted[-1]
        if self.kind == "mi":
            return mi_gain_z(T_from, T_to, data, self.camera)[1]
        return gain_z(T_from, T_to, data, self.camera)[1]

    def _gain(self, T0, T1, result) -> Check:
        z, need = self._z(T0, T1), self.checks.min_z
        return Check("gain", z >= need, z, need,
                     f"cost {float(result.cost_initial):.4f} -> {float(result.cost):.4f}, "
                     f"better than the start by z = {z:.1f} (needs {need:g})")

    def _lens(self, T1) -> Check:
        k1, scale = lens_fit(T1, self.fitted[-1][1], self.camera)
        tol = self.checks.lens_tolerance
        if scale == 0.0:
            return Check("lens", True, 0.0, 1.0,
                         "at the answer no lens distortion fits better than none (tried up to "
                         f"{100 * LENS_SCALES[-1]:g} % at the image corners)")
        px = abs(scale) * corner_radius(self.camera) * float(self.camera.fx)
        ok = abs(scale) <= tol
        hint = "" if ok else ": is the image undistorted, with the intrinsics it was taken with?"
        return Check("lens", ok, abs(scale) / tol, 1.0,
                     f"at the answer the fit is best with lens distortion k1 = {k1:+.3f}, "
                     f"{100 * scale:+.1f} % ({px:.0f} px) at the image corners (tolerance "
                     f"{100 * tol:g} %){hint}")

    def _prior(self, T0, T1) -> Check:
        prior = self.checks.prior
        deg, cm = pose_change(T0, T1)
        ok = deg <= prior[0] and cm <= prior[1]
        default = "" if ok or tuple(prior) != DEFAULT_PRIOR else \
            ", the default: beyond the starts the refinement is measured to recover from"
        return Check("prior", ok, _share(deg, cm, prior), 1.0,
                     f"changed {deg:.2f} deg / {cm:.1f} cm ({'within' if ok else 'beyond'} "
                     f"the prior {prior[0]:g} deg / {prior[1]:g} cm{default})")

    def _restart_stages(self):
        """The stages a restart reruns: the last two, or the last alone when the two share
        their settings (the stereo stages, the second of which only reselects points)."""
        last = [len(self.fitted) - 1]
        if len(self.fitted) > 1 and self.fitted[-2][0] != self.fitted[-1][0]:
            last.insert(0, len(self.fitted) - 2)
        return [self.fitted[i] for i in last]

    def _restart(self, T, which):
        T = jnp.asarray(T, jnp.float32)
        for stage, data in which:
            if self.kind == "mi":
                r = refine_mutual_information(T, data, self.camera, free=stage.free,
                                              max_steps=2 * stage.max_steps)
            else:
                r = refine(T, data, self.camera, free=stage.free, max_steps=stage.max_steps,
                           degenerate=stage.degenerate)
            T = r.T_cam_lidar
        return np.asarray(T, np.float64)

    def _restarts(self, T1):
        which = self._restart_stages()
        free = np.array([a in _free_axes([st for st, _ in which]) for a in AXES])
        rng = np.random.default_rng(0)
        n, size, (deg_tol, cm_tol) = self.checks.restarts, self.checks.restart_size, \
            self.checks.tolerance
        starts = [_moved(T1, rng, free, *size) for _ in range(n)]
        ends = _concurrently(lambda T: self._restart(T, which), starts)
        zs = [self._z(T, T1) for T in starts]
        worst, deg, cm = spread_by_axis(T1, ends)
        undetermined = undetermined_axes(worst, deg_tol, cm_tol)
        z, need = float(min(zs)), self.checks.min_z
        ok = deg <= deg_tol and cm <= cm_tol and z >= need
        where = f", along {'/'.join(undetermined)}" if undetermined else ""
        message = (f"{n} restarts from {size[0]:g} deg / {size[1]:g} cm away landed within "
                   f"{deg:.2f} deg / {cm:.1f} cm{where} (tolerance {deg_tol:g} deg / "
                   f"{cm_tol:g} cm), their starts worse by z >= {z:.1f} (needs {need:g})")
        value = _share(deg, cm, self.checks.tolerance)
        return Check("restarts", ok, value, 1.0, message), np.stack(ends), undetermined

    def probe_axes(self, T1) -> tuple[tuple[str, ...], str]:
        """The axes the last stages do not determine, one probe per refined axis: moved
        by ``restart_size`` along that axis alone (signs alternating), refined with every
        axis free, does it come back within ``tolerance``? Returns the undetermined axes
        and a line with each axis's return error (cm, deg)."""
        which = self._restart_stages()
        size, tol = self.checks.restart_size, self.checks.tolerance
        axes = [a for a in AXES if a in _free_axes([st for st, _ in which])]
        starts = []
        for i, axis in enumerate(axes):
            k = AXES.index(axis)
            delta = np.zeros(6)
            delta[k] = (-1) ** i * (np.radians(size[0]) if k >= 3 else size[1] / 100.0)
            starts.append(np.asarray(jnp.asarray(T1, jnp.float32)
                                     @ se3_exp(jnp.asarray(delta, jnp.float32)), np.float64))
        ends = _concurrently(lambda T: self._restart(T, which), starts)
        undetermined, parts = [], []
        for axis, end in zip(axes, ends):
            k = AXES.index(axis)
            rotation = k >= 3
            off = spread_by_axis(T1, [end])[0][k]
            off = np.degrees(off) if rotation else 100.0 * off
            if off > (tol[0] if rotation else tol[1]):
                undetermined.append(axis)
            parts.append(f"{axis} {off:.2f}")
        line = (f"probes moved {size[0]:g} deg / {size[1]:g} cm along each axis came back within "
                + ", ".join(parts) + f" (cm, deg; tolerance {tol[1]:g} cm / {tol[0]:g} deg)")
        return tuple(undetermined), line

    def _starts(self, T0, T1) -> Check:
        stages = [stage for stage, _ in self.fitted]
        free = np.array([a in _free_axes(stages) for a in AXES])
        rng = np.random.default_rng(1)
        n, size, (deg_tol, cm_tol) = self.checks.starts, self.checks.start_size, \
            self.checks.start_tolerance
        starts = [_moved(T0, rng, free, *size) for _ in range(n)]
        # padded as the first stage was: the same compiled solves
        lengths = self._lengths(self.fitted[0][1])
        fits = _concurrently(lambda T: self.fit(T, stages, self.search_deg,
                                                lengths=lengths)[0], starts)
        moved = [pose_change(T1, np.asarray(r.T_cam_lidar, np.float64)) for r in fits]
        deg, cm = max(m[0] for m in moved), max(m[1] for m in moved)
        ok = deg <= deg_tol and cm <= cm_tol
        message = (f"{n} refinements from the start moved {size[0]:g} deg / {size[1]:g} cm "
                   f"landed " + ", ".join(f"{a:.2f} deg / {b:.1f} cm" for a, b in moved)
                   + f" from the answer (tolerance {deg_tol:g} deg / {cm_tol:g} cm)")
        return Check("starts", ok, _share(deg, cm, self.checks.start_tolerance), 1.0, message)

    def _lengths(self, data=None):
        """The padded lengths of ``data`` (default: the restart stages' terms): stereo,
        edges; MI: points."""
        data = self._restart_stages()[0][1] if data is None else data
        if self.kind == "mi":
            return (data.mask.shape[-1], 0)
        lengths = [0, 0]
        for term in data:
            lengths[term.objective is edge_residuals] = term.data.mask.shape[-1]
        return tuple(lengths)

    def _windows(self, T1) -> Check:
        stages = [stage for stage, _ in self._restart_stages()]
        deg_tol, cm_tol = self.checks.window_tolerance
        windows = window_columns(self.camera.width, 2 / 3)
        # the points that project into the window at the answer, on the whole image
        # (shapes as the whole frame's: no new compile)
        fits = _concurrently(lambda c: self.fit(T1, stages, 0.0, columns=(c[0], c[0] + c[1]),
                                                lengths=self._lengths())[0], windows.values())
        moved, failed = [], []
        for name, result in zip(windows, fits):
            if not Status.refined(int(result.status)):
                failed.append(f"{name}: {status_message(result.status)}")
                continue
            moved.append((name, *pose_change(T1, np.asarray(result.T_cam_lidar, np.float64))))
        deg = max((m[1] for m in moved), default=0.0)
        cm = max((m[2] for m in moved), default=0.0)
        ok = not failed and deg <= deg_tol and cm <= cm_tol
        parts = ", ".join(f"{n} {a:.2f} deg / {b:.1f} cm" for n, a, b in moved)
        message = (f"the {'/'.join(WINDOWS)} two-thirds of the scene, refined alone from the "
                   f"answer, moved {parts or 'nowhere'}"
                   + (f"; {'; '.join(failed)}" if failed else "")
                   + f" (tolerance {deg_tol:g} deg / {cm_tol:g} cm)")
        value = max(_share(deg, cm, self.checks.window_tolerance), float(bool(failed)) * 2)
        return Check("windows", ok, value, 1.0, message)


def _share(deg, cm, tolerance) -> float:
    """The larger of a change's rotation and translation as a share of ``tolerance``
    ``(deg, cm)``: a check's value against its limit of 1."""
    return max(deg / max(tolerance[0], 1e-12), cm / max(tolerance[1], 1e-12))


def _concurrently(fn, items) -> list:
    """``[fn(x) for x in items]``, on as many threads as the host has cores: each call
    is a few compiled solves, and XLA runs so small a solve on one core."""
    items = list(items)
    workers = min(len(items), os.cpu_count() or 1)
    if workers < 2:
        return [fn(x) for x in items]
    with concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="calib") as pool:
        return list(pool.map(fn, items))


def _moved(T, rng, free, deg, cm):
    """``T @ se3_exp(delta)``: a rotation of ``deg`` about a random axis and a
    translation of ``cm`` in a random direction, both within the ``free`` axes."""
    delta = rng.normal(size=6) * free
    v, w = delta[:3], delta[3:]
    v = v / np.linalg.norm(v) * cm / 100.0 if np.any(v) else v
    w = w / np.linalg.norm(w) * np.radians(deg) if np.any(w) else w
    T = jnp.asarray(T, jnp.float32) @ se3_exp(jnp.asarray(np.r_[v, w], jnp.float32))
    return np.asarray(T, np.float64)


@stored_jit
def _unhidden(T, points, mask, camera, radius: int):
    """``(frames, n)`` bool: the masked-in points not hidden at ``T`` behind a nearer
    one within ``radius`` pixels (nearer by more than 0.3 m and 5 %): the camera may
    not see them, and stereo matching fattens the foreground over them."""
    def one(p, m):
        proj = project_points(p, T, camera, min_depth=0.5)
        proj = proj._replace(valid=proj.valid & m)
        return visible(proj, camera, radius=radius, tolerance=0.05, min_gap=0.3)
    return jax.vmap(one)(points, mask)


@eqx.filter_jit
def _visible_at(T, term: Term, camera) -> Term:
    """``term`` restricted to the points valid at ``T``: a stage then charges points that
    leave the view (``Term.outside``) but gains nothing from points entering it."""
    fn = term.objective
    if term.frames:
        _, valid = jax.vmap(fn, in_axes=(None, 0, None))(T, term.data, camera)
    else:
        _, valid = fn(T, term.data, camera)
    return eqx.tree_at(lambda t: t.data.mask, term, term.data.mask & valid)


def _search_score(terms, camera, T):
    """Mean loss over the points visible at ``T``; poses that lose more than half of
    the stage's points score ``inf`` (otherwise an empty view would score best)."""
    r, v, m = _all_residuals(T, terms, camera)
    n = jnp.sum(v)
    score = 0.5 * jnp.sum(jnp.where(v, r * r, 0.0)) / jnp.maximum(n, 1)
    return jnp.where(n >= 0.5 * jnp.sum(m), score, jnp.inf)


def _neg_mi(data, camera, T):
    return -mutual_information(T, data, camera)[0]


@eqx.filter_jit
def _relative_to(result: CalibResult, T0, cost_initial) -> CalibResult:
    """The last stage's result with ``cost_initial`` and ``tangent`` relative to ``T0``."""
    delta = se3_log(invert(jnp.asarray(T0, jnp.float32)) @ result.T_cam_lidar)
    return eqx.tree_at(lambda r: (r.cost_initial, r.tangent), result, (cost_initial, delta))


def _calibrate_mi(T0, frames, camera, sel, stages, px, progress, search_deg, length=0):
    """The mutual-information stages (one frame); returns the last result (relative to
    ``T0``, cost = -MI) and ``[(stage, MIData)]`` of every stage (points padded to at
    least ``length``)."""
    if len(frames) != 1:
        raise ValueError("the 'mi' objective takes one frame")
    f, s = frames[0], sel[0]
    inten = np.asarray(f.intensity, np.float32)[s]
    hi = float(np.percentile(inten, 99)) or 1.0
    T = jnp.asarray(T0, jnp.float32)
    fitted = []
    for i, stage in enumerate(stages):
        grey = to_grey(f.image, "image").astype(np.float32) / 255.0
        sigma = max(stage.smooth, 1.0) * px
        grey = cv2.GaussianBlur(grey, (0, 0), sigma)
        n = max(_bucket(int(s.sum())), length)
        data = MIData(jnp.asarray(_pad([np.asarray(f.points, np.float32)[s]], n)[0]),
                      jnp.asarray(_pad([np.ones(int(s.sum()), bool)], n, False)[0]),
                      jnp.asarray(_pad([np.clip(inten / hi, 0, 1)], n)[0]), jnp.asarray(grey))
        if i == 0 and search_deg > 0 and _searched(stage):
            T, _ = search_rotation(T, eqx.Partial(_neg_mi, data, camera), span_deg=search_deg,
                                   axes=_searched(stage))
        result = refine_mutual_information(T, data, camera, free=stage.free,
                                           max_steps=2 * stage.max_steps)
        T = result.T_cam_lidar
        fitted.append((stage, data))
        if progress is not None:
            progress(i, result)
    mi0, _ = mutual_information(jnp.asarray(T0, jnp.float32), data, camera)
    return _relative_to(result, T0, -mi0), fitted

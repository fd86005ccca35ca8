"""One status convention for every result of the package.

Every top-level result carries ``.status``: an int32 array (one value per frame under
``vmap``) holding a :class:`Status` code. ``0`` is :attr:`Status.OK` everywhere; each
other code belongs to the results that can report it. Wrong shapes and options raise
``ValueError`` at trace time; a status reports what only the values show.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["Status", "points_status", "status_message"]


class Status:
    """The status codes of jaxfuse results, with :meth:`name` and :meth:`message`."""

    OK = 0
    # planar depth correction (CorrectionResult.status, DepthCorrection.status)
    TOO_FEW_PAIRS = 1
    ILL_CONDITIONED = 2
    SCALE_FIXED = 3
    COLUMN_DROPPED = 4
    OFFSET_ONLY = 5
    NO_GAIN = 6
    # calibration refinement (CalibResult.status, Calibration.status)
    MAX_STEPS = 7
    SOLVER_FAILED = 8
    TOO_FEW_POINTS = 9
    # range images and colouring (RangeImage.status, Colors.status)
    NO_POINTS = 10
    # chessboard stereo calibration (StereoCalibration.status)
    VIEW_UNDETERMINED = 11

    _MESSAGES = {
        OK: "the result is what was asked for",
        TOO_FEW_PAIRS: "fewer than min_pairs scan/stereo pairs: depth returned uncorrected",
        ILL_CONDITIONED: "the pairs do not determine even the reduced model: depth returned "
                         "uncorrected",
        SCALE_FIXED: "the scale alpha is poorly determined by the pairs: fitted with alpha = 1",
        COLUMN_DROPPED: "the column term gamma is poorly determined: fitted with gamma = 0",
        OFFSET_ONLY: "only an offset is determined: 1/Z = 1/D + beta",
        NO_GAIN: "the fit does not beat no correction on the pairs: depth returned uncorrected",
        MAX_STEPS: "the solver stopped at max_steps",
        SOLVER_FAILED: "the solver failed (non-finite or singular)",
        TOO_FEW_POINTS: "too few points",
        NO_POINTS: "no points: the range image is empty, or no point is seen by the camera",
        VIEW_UNDETERMINED: "the chessboard views leave part of a rectified view undetermined "
                           "beyond RAY_SIGMA_WARNING pixels (ray_sigma, ray_sigma_at say "
                           "where): add views with the board there",
    }

    @classmethod
    def name(cls, status) -> str:
        """The name of one status value, e.g. ``"SCALE_FIXED"``."""
        names = {v: k for k, v in vars(cls).items() if k.isupper() and k[0] != "_"}
        return names.get(int(status), f"unknown status {int(status)}")

    @classmethod
    def message(cls, status) -> str:
        """What one status value means, in words."""
        return cls._MESSAGES.get(int(status), f"unknown status {int(status)}")

    @staticmethod
    def corrects(status: jax.Array) -> jax.Array:
        """True where a planar correction's ``status`` means the depth was corrected (the
        full model or a reduced one)."""
        return (status == Status.OK) | ((status >= Status.SCALE_FIXED)
                                        & (status <= Status.OFFSET_ONLY))

    @staticmethod
    def refined(status: jax.Array) -> jax.Array:
        """True where a calibration's ``status`` means the solver gave an answer
        (converged, or stopped at ``max_steps``)."""
        return (status == Status.OK) | (status == Status.MAX_STEPS)


def points_status(mask: jax.Array, *, ndim: int) -> jax.Array:
    """int32 ``OK`` where ``mask`` holds a point over its last ``ndim`` axes, else
    ``NO_POINTS`` (leading axes: a batch)."""
    axes = tuple(range(mask.ndim - ndim, mask.ndim))
    return jnp.where(jnp.any(mask, axis=axes), Status.OK, Status.NO_POINTS).astype(jnp.int32)


def status_message(status) -> str:
    """One status value of any jaxfuse result in words: ``"OK"``, or
    ``"NAME (what it means)"``."""
    if int(status) == Status.OK:
        return "OK"
    return f"{Status.name(status)} ({Status.message(status)})"

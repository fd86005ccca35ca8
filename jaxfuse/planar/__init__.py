"""Planar 2D lidar + stereo depth correction ("fusion of 2D lidar and binocular vision
to locate obstacles"), pure JAX: each step is its own function, then composed.

1. :func:`scan_to_camera` (or :func:`scan_from_polar` first): scan into the camera.
2. :func:`slice_cloud`: camera points within a band around the scan plane.
3. a matcher: :class:`WindowMatcher` (the paper's step a) or
   :class:`ProjectionMatcher` (robust: project, sample, gate).
4. :func:`fill_missing` (the paper's step b).
5. :func:`fit_depth_error` (step c): an error model (:class:`QuadraticDepth`,
   :class:`AffineInverseDepth`, :class:`AffineInverseDepthColumn`) under a loss
   (:class:`LeastSquares`, :class:`Huber`, :class:`Cauchy`), closed form / IRLS;
   :func:`error_model` gives a model by name (:data:`ERROR_MODELS`).
6. :func:`apply_correction` to the whole depth map.

:func:`correct_depth` composes them (``method="robust"`` or ``"paper"``);
:func:`correct_sequence` runs a stack of frames, per frame or pooled.
"""

from ._correct import CorrectionResult as CorrectionResult
from ._correct import correct_depth as correct_depth
from ._correct import correct_depth_from_lidar as correct_depth_from_lidar
from ._correct import correct_sequence as correct_sequence
from ._correct import describe as describe
from ._correct import describe_uncorrected as describe_uncorrected
from ._correct import method_parts as method_parts
from ._fit import DEFAULT_MAX_DEPTH as DEFAULT_MAX_DEPTH
from ._fit import ERROR_MODELS as ERROR_MODELS
from ._fit import AffineInverseDepth as AffineInverseDepth
from ._fit import AffineInverseDepthColumn as AffineInverseDepthColumn
from ._fit import Cauchy as Cauchy
from ._fit import DepthCorrection as DepthCorrection
from ._fit import Huber as Huber
from ._fit import InverseDepthOffset as InverseDepthOffset
from ._fit import LeastSquares as LeastSquares
from ._fit import QuadraticDepth as QuadraticDepth
from .._status import Status as Status
from ._fit import apply_correction as apply_correction
from ._fit import error_model as error_model
from ._fit import fit_depth_error as fit_depth_error
from ._match import Matches as Matches
from ._match import ProjectionMatcher as ProjectionMatcher
from ._match import WindowMatcher as WindowMatcher
from ._match import estimate_angular_step as estimate_angular_step
from ._match import fill_missing as fill_missing
from ._match import local_depth_ratio as local_depth_ratio
from ._match import sample_depth as sample_depth
from ._scan import LidarPlane as LidarPlane
from ._scan import ScanInCamera as ScanInCamera
from ._scan import fit_plane as fit_plane
from ._scan import scan_from_polar as scan_from_polar
from ._scan import scan_to_camera as scan_to_camera
from ._scan import slice_cloud as slice_cloud

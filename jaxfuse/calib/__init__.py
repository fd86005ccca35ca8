"""Targetless refinement of lidar-camera extrinsics by gradient-based optimisation.

Objectives (pure JAX, differentiable in the extrinsic): :func:`stereo_residuals`
(lidar vs stereo disparity; planar or 3D lidar), :func:`edge_residuals` (lidar depth
edges vs image edges; single camera), :func:`mutual_information` (reflectance vs grey
level). :func:`refine` solves on the SE(3) tangent ``T = T0 @ se3_exp(delta)``;
:func:`calibrate` runs the coarse-to-fine pipeline on numpy frames and judges its
answer (:class:`Calibration`, with a :class:`Verdict`: trusted or not, and why);
:func:`scene_spread` tells how much of its answer the scene decides.
"""

from ._losses import Cauchy as Cauchy
from ._losses import CauchyOrGemanMcClure as CauchyOrGemanMcClure
from ._losses import GemanMcClure as GemanMcClure
from ._losses import Huber as Huber
from ._losses import L2 as L2
from ._objectives import STEREO_BIAS as STEREO_BIAS
from ._objectives import EdgeData as EdgeData
from ._objectives import MIData as MIData
from ._objectives import StereoData as StereoData
from ._objectives import edge_residuals as edge_residuals
from ._objectives import mutual_information as mutual_information
from ..io import seam_gap as seam_gap
from ._objectives import stereo_bias as stereo_bias
from ._objectives import stereo_residuals as stereo_residuals
from ._prepare import edge_data as edge_data
from ._prepare import edge_distance as edge_distance
from ._prepare import fill_disparity as fill_disparity
from ._prepare import lidar_edges as lidar_edges
from ._prepare import smooth_disparity as smooth_disparity
from ._refine import AXES as AXES
from ._refine import CalibResult as CalibResult
from ._refine import Term as Term
from ._refine import cost as cost
from ._refine import refine as refine
from ._refine import refine_mutual_information as refine_mutual_information
from ._refine import search_rotation as search_rotation
from .._status import Status as Status
from .._status import status_message as status_message
from ._pipeline import DEFAULT_STAGES as DEFAULT_STAGES
from ._pipeline import STEREO_STAGES as STEREO_STAGES
from ._pipeline import OBJECTIVES as OBJECTIVES
from ._pipeline import ROTATION_AXES as ROTATION_AXES
from ._pipeline import CalibFrame as CalibFrame
from ._pipeline import Calibration as Calibration
from ._pipeline import DEFAULT_PRIOR as DEFAULT_PRIOR
from ._pipeline import Checks as Checks
from ._pipeline import Stage as Stage
from ._pipeline import calibrate as calibrate
from ._pipeline import default_stages as default_stages
from ._pipeline import resolve_objective as resolve_objective
from ._spread import SceneSpread as SceneSpread
from ._spread import scene_spread as scene_spread
from ._views import WINDOWS as WINDOWS
from ._views import crop_columns as crop_columns
from ._views import pose_change as pose_change
from ._views import window_columns as window_columns
from ._verdict import Check as Check
from ._verdict import Verdict as Verdict
from ._verdict import gain_z as gain_z
from ._frames import from_kitti as from_kitti
from ._frames import from_kitti_frames as from_kitti_frames
from ._frames import from_opencalib as from_opencalib

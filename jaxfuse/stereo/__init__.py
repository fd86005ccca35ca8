"""Stereo front end (OpenCV, numpy): disparity, depth, organized point clouds."""

from ._disparity import SGBMParams as SGBMParams
from ._disparity import compute_disparity as compute_disparity
from ._disparity import depth_to_points as depth_to_points
from ._disparity import disparity_to_depth as disparity_to_depth
from ._disparity import to_grey as to_grey
from ._calibrate import RAY_SIGMA_WARNING as RAY_SIGMA_WARNING
from ._calibrate import Chessboard as Chessboard
from ._calibrate import PairDetection as PairDetection
from ._calibrate import RectificationMaps as RectificationMaps
from ._calibrate import StereoCalibration as StereoCalibration
from ._calibrate import calibrate_stereo as calibrate_stereo
from ._calibrate import describe_ray_sigma as describe_ray_sigma
from ._calibrate import detect_chessboard_pairs as detect_chessboard_pairs
from ._calibrate import find_chessboard as find_chessboard
from ._calibrate import rectification_maps as rectification_maps
from ._calibrate import rectify_pair as rectify_pair
from ._calibrate import rectify_points as rectify_points
from ._calibrate import reject_unpaired_views as reject_unpaired_views
from ._stereo_yaml import load_ros_camera_info as load_ros_camera_info
from ._stereo_yaml import load_stereo_calibration as load_stereo_calibration
from ._stereo_yaml import save_ros_camera_info as save_ros_camera_info
from ._stereo_yaml import save_stereo_calibration as save_stereo_calibration
from ._rectify import rectified_depth as rectified_depth
from ._rectify import stereo_rectify as stereo_rectify

"""Stereo front end (OpenCV, numpy): disparity, depth, organized point clouds."""

from ._disparity import SGBMParams as SGBMParams
from ._disparity import compute_disparity as compute_disparity
from ._disparity import depth_to_points as depth_to_points
from ._disparity import disparity_to_depth as disparity_to_depth

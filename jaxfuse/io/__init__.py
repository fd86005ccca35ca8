"""Readers for real sensor data. Everything returns validated numpy arrays."""

from ._common import read_image as read_image
from ._kitti import KittiCalib as KittiCalib
from ._kitti import KittiFrame as KittiFrame
from ._kitti import load_kitti_frame as load_kitti_frame
from ._kitti import read_kitti_calib as read_kitti_calib
from ._kitti import read_velodyne_bin as read_velodyne_bin
from ._kitti import recover_rings as recover_rings
from ._planar_scan import read_planar_scan as read_planar_scan
from ._transform_yaml import read_transform_yaml as read_transform_yaml

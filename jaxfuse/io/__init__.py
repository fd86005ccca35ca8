"""Readers for real sensor data. Everything returns validated numpy arrays."""

from ._common import read_image as read_image
from ._kitti import KittiCalib as KittiCalib
from ._kitti import KittiFrame as KittiFrame
from ._kitti import load_kitti_frame as load_kitti_frame
from ._kitti import read_kitti_calib as read_kitti_calib
from ._kitti import read_velodyne_bin as read_velodyne_bin
from ._kitti import recover_rings as recover_rings
from ._opencalib import OpenCalibFrame as OpenCalibFrame
from ._opencalib import load_opencalib as load_opencalib
from ._opencalib import read_opencalib_extrinsic as read_opencalib_extrinsic
from ._opencalib import read_opencalib_intrinsic as read_opencalib_intrinsic
from ._opencalib import write_opencalib_extrinsic as write_opencalib_extrinsic
from ._pcd import PointCloud as PointCloud
from ._pcd import read_pcd as read_pcd
from ._pcd import write_pcd as write_pcd
from ._pcd import write_ply as write_ply

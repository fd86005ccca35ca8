"""Readers for real sensor data. Everything returns validated numpy arrays.

* KITTI object benchmark (:func:`load_kitti_frame`, :class:`KittiFolder`) and raw drives
  (:class:`KittiRawDrive`), a frame of either (:func:`kitti_frame`); their calibration
  written back (:func:`write_kitti_calib`, :func:`write_kitti_raw_calib`); a frame as
  planar-correction input, stereo depth + one ring (:func:`kitti_planar_inputs`,
  :func:`ring_scan`).
* Any recording as a source of frames (``len()``, ``[i]``, ``keys``): scans
  (:func:`open_scans`), stereo pairs with a planar scan (:func:`open_stereo`), scans
  with their camera image (:func:`open_lidar_camera`), KITTI frames
  (:func:`open_kitti`); one scan from a file (:func:`read_scan`).
* PCD in all encodings (:func:`read_pcd`, :func:`write_pcd`), binary PLY (:func:`write_ply`,
  :func:`read_ply`),
  nuScenes lidar files (:func:`read_nuscenes_bin`).
* OpenCalib calibration JSON and sample folders (:func:`load_opencalib`).
* Planar scans from text/npz files (:func:`read_planar_scan`), lidar-to-camera
  transforms from YAML (:func:`read_transform_yaml`).
* ROS 1/2 bags (:class:`RosbagSource`: LaserScan, PointCloud2, Image, CompressedImage,
  CameraInfo, VelodyneScan), synchronised by nearest stamp with a drop report.
* Velodyne packets of every spinning model, cut into full rotations, from bags and
  pcaps (:func:`read_velodyne_bag`, :func:`read_velodyne_pcap`; ``[velodyne]`` extra).
* Ouster captures, one cloud per full frame (:func:`read_ouster_pcap`; ``[ouster]``).

Bad input raises ``FileNotFoundError`` / ``ValueError`` with a one-line message naming
the file and the problem.
"""

from ._common import read_image as read_image
from ._kitti import KittiCalib as KittiCalib
from ._kitti import KittiFolder as KittiFolder
from ._kitti import KittiFrame as KittiFrame
from ._kitti import load_kitti_frame as load_kitti_frame
from ._kitti import read_kitti_calib as read_kitti_calib
from ._kitti import read_velodyne_bin as read_velodyne_bin
from ._kitti import recover_rings as recover_rings
from ._kitti import sweep_time as sweep_time
from ._kitti import write_kitti_calib as write_kitti_calib
from ._kitti_planar import KittiPlanarInputs as KittiPlanarInputs
from ._kitti_planar import kitti_planar_inputs as kitti_planar_inputs
from ._kitti_planar import ring_elevations as ring_elevations
from ._kitti_planar import ring_nearest as ring_nearest
from ._kitti_planar import ring_scan as ring_scan
from ._kitti_raw import KittiRawDrive as KittiRawDrive
from ._kitti_raw import KittiRawFrame as KittiRawFrame
from ._kitti_raw import is_kitti_raw_drive as is_kitti_raw_drive
from ._kitti_raw import kitti_frame as kitti_frame
from ._kitti_raw import read_kitti_raw_calib as read_kitti_raw_calib
from ._kitti_raw import read_kitti_timestamps as read_kitti_timestamps
from ._kitti_raw import write_kitti_raw_calib as write_kitti_raw_calib
from ._nuscenes import is_nuscenes_bin as is_nuscenes_bin
from ._nuscenes import read_nuscenes_bin as read_nuscenes_bin
from ._opencalib import OpenCalibFrame as OpenCalibFrame
from ._opencalib import load_opencalib as load_opencalib
from ._opencalib import read_opencalib_extrinsic as read_opencalib_extrinsic
from ._opencalib import read_opencalib_intrinsic as read_opencalib_intrinsic
from ._opencalib import write_opencalib_extrinsic as write_opencalib_extrinsic
from ._sweep import SEAM_MIN_PAIRS as SEAM_MIN_PAIRS
from ._sweep import SEAM_TOLERANCE_CM as SEAM_TOLERANCE_CM
from ._sweep import deskew as deskew
from ._sweep import seam_gap as seam_gap
from ._ouster import OusterFrames as OusterFrames
from ._ouster import read_ouster_pcap as read_ouster_pcap
from ._pcd import PointCloud as PointCloud
from ._pcd import read_pcd as read_pcd
from ._pcd import write_pcd as write_pcd
from ._pcd import read_ply as read_ply
from ._pcd import write_ply as write_ply
from ._planar_scan import read_planar_scan as read_planar_scan
from ._rosbag import BagFrame as BagFrame
from ._rosbag import RosbagSource as RosbagSource
from ._rosbag import SyncReport as SyncReport
from ._rosbag import match_nearest as match_nearest
from ._rosbag import read_velodyne_bag as read_velodyne_bag
from ._rosmsg import CameraInfo as CameraInfo
from ._rosmsg import PlanarScan as PlanarScan
from ._rosmsg import camera_info_to_numpy as camera_info_to_numpy
from ._rosmsg import compressed_image_to_numpy as compressed_image_to_numpy
from ._rosmsg import image_to_numpy as image_to_numpy
from ._rosmsg import laserscan_to_numpy as laserscan_to_numpy
from ._rosmsg import pointcloud2_to_numpy as pointcloud2_to_numpy
from ._sources import STEREO_TOPICS as STEREO_TOPICS
from ._sources import FrameSource as FrameSource
from ._sources import LidarCameraFrame as LidarCameraFrame
from ._sources import StereoFrame as StereoFrame
from ._sources import cloud_laser_ids as cloud_laser_ids
from ._sources import is_bag as is_bag
from ._sources import is_capture as is_capture
from ._sources import is_sequence as is_sequence
from ._sources import lidar_camera_layout as lidar_camera_layout
from ._sources import load_lidar_camera as load_lidar_camera
from ._sources import open_kitti as open_kitti
from ._sources import open_lidar_camera as open_lidar_camera
from ._sources import open_scans as open_scans
from ._sources import open_stereo as open_stereo
from ._sources import read_capture as read_capture
from ._sources import read_scan as read_scan
from ._transform_yaml import read_transform_yaml as read_transform_yaml
from ._velodyne import VelodyneScans as VelodyneScans
from ._velodyne import decode_velodyne_packets as decode_velodyne_packets
from ._velodyne import read_velodyne_calibration as read_velodyne_calibration
from ._velodyne import read_velodyne_pcap as read_velodyne_pcap

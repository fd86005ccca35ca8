"""Spherical range images of multi-beam lidar scans: build, upsample, back-project.

The method of Velasco-Sanchez et al. ("LiDAR data augmentation by interpolation on
spherical range image", ROS package ``lidar-camera-fusion``) as ``method="paper"``,
and a planar-exact, edge-aware ``method="robust"`` (default). One scan per call;
batch with ``jax.vmap``.

    >>> import jaxfuse.range_image as ri
    >>> image = ri.from_points(xyz, ring=ring, rows=16, cols=2048)
    >>> dense = ri.upsample(image, factor=10, max_std=1.0)
    >>> points, mask = ri.to_points(dense)
"""

from ._image import RangeImage as RangeImage
from ._image import column_azimuths as column_azimuths
from ._image import from_points as from_points
from ._image import to_points as to_points
from ._rings import check_scan as check_scan
from ._rings import laser_ids as laser_ids
from ._rings import rings_from_elevation as rings_from_elevation
from ._rings import sort_rings as sort_rings
from ._upsample import METHODS as METHODS
from ._upsample import ROBUST_MAX_STD as ROBUST_MAX_STD
from ._upsample import upsample as upsample

"""Synthetic scenes with exact ground truth: the built-in demo data and test fixtures.

Deterministic from a seed, numpy throughout (metres, radians, pixels). A room with
walls, crates, a table whose top is above a planar lidar while its legs cross it,
and an arch (:func:`indoor_scene`); a planar 2D lidar, a textured rectified stereo
pair with exact depth, and VLP-16 / HDL-64-like multi-beam lidars (:class:`Rig`);
injectable systematic errors (:class:`Errors`); a short trajectory
(:func:`simulate`). Frames: world/rig/lidar x forward, y left, z up; camera x right,
y down, z forward; ``T_b_a`` maps frame ``a`` into ``b``.

Example::

    from jaxfuse import sim
    scene = sim.indoor_scene(0)
    frames = sim.simulate(4, seed=0, rig=sim.Rig(multibeam=sim.MultiBeamLidar.hdl64()),
                          errors=sim.Errors(disparity_offset_px=1.0))
    f = frames[0]
    f.left, f.right, f.depth, f.K, f.baseline         # stereo pair + exact left depth
    f.planar.points, f.planar.valid, f.T_cam_planar   # planar scan (N, 3) + extrinsic
    f.multibeam.points, f.multibeam.ring, f.T_cam_multibeam
    # score predicted lidar-frame points against the true surface:
    err = np.linalg.norm(p, axis=1) - scene.true_ranges(f.truth.T_world_multibeam, p)
"""

from ._rig import Errors as Errors
from ._rig import Frame as Frame
from ._rig import Rig as Rig
from ._rig import Truth as Truth
from ._rig import render_frame as render_frame
from ._rig import simulate as simulate
from ._rig import trajectory as trajectory
from ._scene import Box as Box
from ._scene import Hit as Hit
from ._scene import Scene as Scene
from ._scene import indoor_scene as indoor_scene
from ._sensors import MultiBeamLidar as MultiBeamLidar
from ._sensors import MultiBeamScan as MultiBeamScan
from ._sensors import PlanarLidar as PlanarLidar
from ._sensors import PlanarScan as PlanarScan
from ._sensors import StereoCamera as StereoCamera
from ._sensors import StereoPair as StereoPair
from ._sensors import beam_directions as beam_directions
from ._sensors import render_stereo as render_stereo
from ._sensors import scan_multibeam as scan_multibeam
from ._sensors import scan_planar as scan_planar

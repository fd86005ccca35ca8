"""KITTI object-benchmark layout: calibration, images, velodyne scans, ring ids.

Layout: ``ROOT/image_2/ID.png`` (left colour), ``ROOT/image_3/ID.png`` (right),
``ROOT/velodyne/ID.bin`` (float32 x, y, z, reflectance), ``ROOT/calib/ID.txt``. A KITTI
odometry sequence (``sequences/NN/``, as SemanticKITTI uses it too) has the same streams
and one ``ROOT/calib.txt`` for every frame, whose ``Tr`` maps velodyne straight into the
rectified camera 0 (no ``R0_rect``); a sequence with the grey cameras alone (``image_0/``,
``image_1/``) is read with those as its left and right cameras. The tracking benchmark's
layout (:mod:`jaxfuse.io._kitti_tracking`) reads as one folder of ``SEQ_FRAME`` frames.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ._common import (check_finite, check_principal_point, check_rotation, data_files,
                      read_float32_rows, read_image, read_key_values, require_file)
from ._kitti_tracking import TRACKING_KEYS, is_kitti_tracking, tracking_paths, tracking_streams
from ._sweep import seam_gap

__all__ = ["KittiCalib", "KittiFolder", "KittiFrame", "kitti_calib_path", "kitti_cameras",
           "load_kitti_frame", "read_kitti_calib", "read_velodyne_bin", "recover_rings",
           "sweep_time", "velo_to_cam", "write_kitti_calib"]

_CALIB_SHAPES = {"P0": (3, 4), "P1": (3, 4), "P2": (3, 4), "P3": (3, 4),
                 "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
_REQUIRED = ("P2", "R0_rect", "Tr_velo_to_cam")  # P3 too where the right image is used


def _homogeneous(M: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: M.shape[0], : M.shape[1]] = M
    return out


@dataclass(frozen=True)
class KittiCalib:
    """One frame's calibration (float64 numpy).

    ``P2``/``P3`` project rectified-camera-0 coordinates into the left/right colour
    images; ``Tr_velo_to_cam`` maps velodyne into (unrectified) camera 0. ``P0``, ``P1``
    and ``P3`` are None where the file has no such line (calibrations converted from raw
    drives often carry only what the colour cameras need). ``left``: the camera whose
    image is the frame's left one (2; 0 for an odometry sequence of grey images, whose
    right camera is then 1).
    """

    P0: np.ndarray | None
    P1: np.ndarray | None
    P2: np.ndarray
    P3: np.ndarray | None
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    extra: dict
    source: str = "KITTI calibration"
    left: int = 2

    def projection(self, camera: int) -> np.ndarray:
        """``(3, 4)`` ``P{camera}``, or a ``ValueError`` naming the missing key."""
        P = {0: self.P0, 1: self.P1, 2: self.P2, 3: self.P3}[camera]
        if P is None:
            raise ValueError(f"{self.source}: no P{camera} (camera {camera}'s projection), "
                             f"which this command needs")
        return P

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` intrinsics of the left camera, ``left`` (camera 2, the left colour one;
        0 for an odometry sequence of grey images)."""
        return self.projection(self.left)[:, :3].copy()

    def T_cam_velo(self, camera: int | None = None) -> np.ndarray:
        """``(4, 4)`` velodyne -> rectified camera ``camera`` (default: the left one,
        ``left``; 3 is the right colour camera).

        Includes the camera's offset from camera 0 (``K^-1 P[:, 3]``), so that
        ``K @ (T_cam_velo @ X)[:3]`` equals KITTI's ``P @ R0_rect @ Tr_velo_to_cam @ X``.
        """
        P = self.projection(self.left if camera is None else camera)
        offset = np.linalg.solve(P[:, :3], P[:, 3])
        T_camk_rect = np.eye(4)
        T_camk_rect[:3, 3] = offset
        return T_camk_rect @ _homogeneous(self.R0_rect) @ _homogeneous(self.Tr_velo_to_cam)

    @property
    def baseline(self) -> float:
        """Left-right stereo baseline in metres, ``(P2[0,3] - P3[0,3]) / P2[0,0]`` (``P0``
        and ``P1`` for grey cameras); a ``ValueError`` naming the file when it is not
        positive (``P3`` a copy of ``P2``, or the two swapped): no depth can come from
        such a pair."""
        lp, rp = f"P{self.left}", f"P{self.left + 1}"
        left, right = self.projection(self.left), self.projection(self.left + 1)
        baseline = float((left[0, 3] - right[0, 3]) / left[0, 0])
        if not baseline > 0:
            raise ValueError(f"{self.source}: {lp} and {rp} give a stereo baseline of "
                             f"{baseline:g} m; the right camera's {rp}[0,3] must be below "
                             f"{lp}[0,3] (is {rp} a copy of {lp}, or are the two swapped?)")
        return baseline


def read_kitti_calib(path) -> KittiCalib:
    """Parse a KITTI object calib file (``KEY: v1 v2 ...`` per line).

    Needs ``P2``, ``R0_rect`` and ``Tr_velo_to_cam`` (``P0``, ``P1``, ``P3`` are read
    when present); every matrix must be finite, ``R0_rect`` and the rotation of
    ``Tr_velo_to_cam`` rotations, ``P2``'s focal lengths positive. A ``ValueError``
    names the file and the key otherwise. An odometry sequence's ``calib.txt`` (``Tr``
    in place of both: velodyne -> rectified camera 0) reads with ``R0_rect`` the
    identity and ``Tr_velo_to_cam`` its ``Tr``; a tracking sequence's file with its own
    names, ``R_rect`` and ``Tr_velo_cam`` (lines without a colon).
    """
    path = require_file(path, "KITTI calib file")
    values = read_key_values(path, bare_keys=tuple(TRACKING_KEYS))
    names = {ours: theirs for theirs, ours in TRACKING_KEYS.items() if theirs in values}
    values = {TRACKING_KEYS.get(k, k): v for k, v in values.items()}
    if _transform_key(values) == "Tr":
        names["Tr_velo_to_cam"] = "Tr"
        values = {**values, "R0_rect": np.eye(3).ravel(), "Tr_velo_to_cam": values["Tr"]}
        del values["Tr"]
    fields = {}
    for key, shape in _CALIB_SHAPES.items():
        name = names.get(key, key)  # the name the file gives it, for the messages
        if key not in values:
            if key in _REQUIRED:
                raise ValueError(f"{path}: missing required key {name!r} in KITTI calib file")
            fields[key] = None
            continue
        if values[key].size != shape[0] * shape[1]:
            raise ValueError(f"{path}: {name} has {values[key].size} values, expected "
                             f"{shape[0] * shape[1]}")
        fields[key] = check_finite(values[key].reshape(shape), path, name)
    check_rotation(fields["R0_rect"], path, names.get("R0_rect", "R0_rect"))
    check_rotation(fields["Tr_velo_to_cam"][:, :3], path,
                   f"{names.get('Tr_velo_to_cam', 'Tr_velo_to_cam')}'s rotation")
    for key in ("P0", "P1", "P2", "P3"):
        P = fields[key]
        if P is not None and (P[0, 0] <= 0 or P[1, 1] <= 0):
            raise ValueError(f"{path}: {key} has focal lengths {P[0, 0]:g}, {P[1, 1]:g}; "
                             "both must be > 0")
        if P is not None and not np.allclose(P[2, :3], [0, 0, 1]):
            raise ValueError(f"{path}: {key}'s third row starts {P[2, :3].tolist()}, not "
                             "0 0 1: not a rectified camera's projection")
    extra = {k: v for k, v in values.items() if k not in _CALIB_SHAPES}
    return KittiCalib(**fields, extra=extra, source=str(path))


def _transform_key(values: dict) -> str:
    """The key of a calib file's velodyne transform: ``Tr_velo_to_cam``, the tracking
    benchmark's ``Tr_velo_cam``, or the odometry benchmark's ``Tr`` where the file has
    that and neither ``R0_rect`` nor the others."""
    if "Tr_velo_cam" in values and "Tr_velo_to_cam" not in values:
        return "Tr_velo_cam"
    if "Tr" in values and "R0_rect" not in values and "Tr_velo_to_cam" not in values:
        return "Tr"
    return "Tr_velo_to_cam"


def write_kitti_calib(path, T_cam_velo, template_path, *, left: int = 2) -> None:
    """Write ``template_path`` (a KITTI calib file, or an odometry sequence's
    ``calib.txt``) to ``path`` with ``Tr_velo_to_cam`` (``Tr``) replaced so that its
    :meth:`KittiCalib.T_cam_velo` for camera ``left`` (0 for an odometry sequence of
    grey images) equals ``T_cam_velo`` (``(4, 4)`` velodyne -> rectified left camera);
    every other line is copied as it is. Atomic. ``path`` must not be the template."""
    from .._atomic import write_text

    template = require_file(template_path, "KITTI calib file")
    if Path(path).resolve() == template.resolve():
        raise ValueError(f"{path} would overwrite the calibration it is written from; "
                         "choose another path")
    Tr = velo_to_cam(replace(read_kitti_calib(template), left=left), T_cam_velo)
    value = " ".join(f"{v:.12e}" for v in Tr.ravel())
    key = _transform_key(read_key_values(template, bare_keys=tuple(TRACKING_KEYS)))

    def written(line):  # the transform's line in the template's own form (colon or not)
        if re.split(r"[:\s]", line.strip(), maxsplit=1)[0] != key:
            return line
        return f"{key}{':' if line.strip().startswith(key + ':') else ''} {value}\n"

    lines = [written(ln) for ln in template.read_text().splitlines(keepends=True)]
    write_text(path, "".join(lines))


def velo_to_cam(calib: KittiCalib, T_cam_velo) -> np.ndarray:
    """``(3, 4)`` ``Tr_velo_to_cam`` (velodyne -> unrectified camera 0) that makes
    ``calib.T_cam_velo()`` equal ``T_cam_velo`` (``(4, 4)``, velodyne -> rectified left
    camera), ``calib``'s projections and ``R0_rect`` kept."""
    T = np.asarray(T_cam_velo, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_cam_velo must be a finite (4, 4) matrix, got shape {T.shape}")
    # T_cam_velo = (camera 2's offset @ R0_rect) @ Tr_velo_to_cam: keep the first factor
    rect = calib.T_cam_velo() @ np.linalg.inv(_homogeneous(calib.Tr_velo_to_cam))
    return np.linalg.solve(rect, T)[:3]


def read_velodyne_bin(path) -> np.ndarray:
    """Read a KITTI velodyne ``.bin`` as ``(N, 4)`` float32 (x, y, z, reflectance)."""
    return read_float32_rows(path, 4, "velodyne scan", "4 float32 per point", "KITTI .bin")


def recover_rings(points: np.ndarray, *, n_rings: int = 64) -> np.ndarray:
    """Ring (laser) index of each point of a KITTI scan, from scan order.

    KITTI stores points laser by laser, top laser first, and each laser's sweep starts
    and ends straight ahead: its phase, the azimuth counted from straight ahead into
    ``[0, 2 pi)``, only grows along the sweep (by at most 0.005 deg backwards on the
    shared frames). A new ring starts wherever the phase falls by more than 1 deg. The
    rule holds for every form a KITTI scan is stored in: a full turn, a laser with no
    returns over part of it (sky), and a scan cropped to the camera's view (each laser's
    points from 0 to +40 deg, then from -40 back to 0: a phase jump forward, not a new
    laser). A laser with returns only left of straight ahead followed by one with returns
    only right of it cannot be told apart from one laser by order alone.

    Returns ``(N,)`` int32, 0 = highest laser. A cropped scan may hold fewer than
    ``n_rings`` lasers (the lowest ones see the ground below the image): ids then stop
    short. Raises ``ValueError`` when the points are not in a laser-by-laser order:
    more than ``n_rings`` rings, or rings whose elevation does not fall laser by laser
    (a sorted, shuffled or merged cloud); never merges rings.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3 or len(points) == 0:
        raise ValueError(f"points must have shape (N, 3+) with N > 0, got {points.shape}")
    phase = _phase(points)
    bounds = np.flatnonzero(np.diff(phase) < -np.radians(1.0)) + 1  # each ring's first point
    n = len(bounds) + 1
    if n > n_rings:
        raise ValueError(f"found {n} laser sweeps, more than the {n_rings} lasers of the "
                         "scanner: the points are not in KITTI's laser-by-laser order "
                         "(sorted, shuffled or merged scans carry no ring ids); give a "
                         "cloud with a ring field")
    # the slope z / rho orders points as their elevation does: its lower median is the
    # median elevation's tangent, without an arctangent per point
    rho = np.sqrt(points[:, 0] ** 2 + points[:, 1] ** 2)
    slope = points[:, 2] / np.maximum(rho, np.finfo(rho.dtype).tiny)
    median = np.arctan([_lower_median(s) for s in np.split(slope, bounds)])
    rises = np.flatnonzero(np.diff(median) >= 0)
    if len(rises):
        k = int(rises[0])
        raise ValueError(f"ring {k + 1} lies above ring {k} (median elevation "
                         f"{np.degrees(median[k + 1]):.2f} against {np.degrees(median[k]):.2f} "
                         "deg): the points are not in KITTI's laser-by-laser order, top laser "
                         "first, or too few are left (a thinned scan) for that order to part "
                         "the lasers; give a cloud with a ring field")
    lengths = np.diff(np.concatenate([[0], bounds, [len(points)]]))
    return np.repeat(np.arange(n, dtype=np.int32), lengths)


def sweep_time(points: np.ndarray, *, rings: np.ndarray | None = None,
               period: float = 0.1) -> np.ndarray:
    """When each point of a KITTI scan fired, in seconds from the start of the sweep.

    A KITTI ``.bin`` stores no point times, but its HDL-64E turns at a constant rate,
    once every ``period`` s (10 Hz in KITTI), and each laser's points run from straight
    ahead round to straight ahead (:func:`recover_rings`): a point's azimuth tells when
    it fired, up to which half of the turn came first. The file does not say where the
    sweep began (KITTI triggers its cameras as the lidar faces forward), so with
    ``rings`` the sweep's seam is put where the scan closes worse, straight ahead or
    straight behind (:func:`~jaxfuse.io.seam_gap`; a scan standing still or deskewed
    closes at both, and either choice then holds); without, straight ahead. Points in
    KITTI's own order, full or cropped to the camera's view (which keeps only the seam
    ahead). Returns ``(N,)`` float64 in ``[0, period)``.
    """
    phase = _phase(np.asarray(points)).astype(np.float64)
    ahead = phase * (period / (2 * np.pi))
    if rings is None:
        return ahead
    behind = np.mod(phase + np.pi, 2 * np.pi) * (period / (2 * np.pi))
    at_ahead, at_behind = (abs(seam_gap(points, rings, t)[0]) for t in (ahead, behind))
    return behind if np.isfinite(at_behind) and not at_ahead >= at_behind else ahead


def _phase(points: np.ndarray) -> np.ndarray:
    """Each point's azimuth counted from straight ahead (+x) into ``[0, 2 pi)``."""
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    return np.where(azimuth < 0, azimuth + np.asarray(2 * np.pi, azimuth.dtype), azimuth)


def _lower_median(x: np.ndarray):
    """The lower median of a non-empty array (one partition, no sort)."""
    k = (len(x) - 1) // 2
    return np.partition(x, k)[k]


@dataclass(frozen=True)
class KittiFrame:
    """One frame: left/right RGB images (``(H, W, 3)`` uint8, ``right`` may be None),
    velodyne points ``(N, 4)``, ring ids ``(N,)`` and calibration."""

    frame_id: str
    left: np.ndarray
    right: np.ndarray | None
    velodyne: np.ndarray
    rings: np.ndarray
    calib: KittiCalib


def check_image_calib(calib: KittiCalib, left: np.ndarray, image_path) -> None:
    """A ``ValueError`` when ``calib``'s ``P2`` cannot belong to the left image (its
    principal point outside it: an image cropped or resized under the full image's
    calibration)."""
    h, w = left.shape[:2]
    key = f"P{calib.left}"
    check_principal_point(calib.K, w, h, f"{calib.source} ({key}) for {image_path}", key)


def _is_odometry(root: Path) -> bool:
    """Whether ``root`` is an odometry sequence: one ``calib.txt`` and no ``calib/``."""
    return not (root / "calib").is_dir() and (root / "calib.txt").is_file()


def kitti_calib_path(root, frame_id: str) -> Path:
    """Frame ``frame_id``'s calib file in a KITTI folder: ``calib/ID.txt``, or an
    odometry sequence's one ``calib.txt`` where the folder has no ``calib/``."""
    root = Path(root)
    return root / "calib.txt" if _is_odometry(root) else root / "calib" / f"{frame_id}.txt"


def kitti_cameras(root) -> tuple[str, str, int]:
    """The image folders of a KITTI folder's left and right cameras, and the left one's
    number: ``image_2/``, ``image_3/``, 2 (colour); for an odometry sequence with the
    grey cameras alone, ``image_0/``, ``image_1/``, 0; for the tracking benchmark,
    ``image_02/``, ``image_03/``, 2."""
    root = Path(root)
    if is_kitti_tracking(root):
        return "image_02", "image_03", 2
    grey = not (root / "image_2").is_dir() and (root / "image_0").is_dir()
    if grey and _is_odometry(root):
        return "image_0", "image_1", 0
    return "image_2", "image_3", 2


def _frame_paths(root: Path, fid: str) -> tuple[Path, Path, Path, Path, int]:
    """``(calib, left image, right image, scan)`` of frame ``fid`` of a KITTI folder, and
    the left camera's number (:func:`kitti_cameras`)."""
    left_dir, right_dir, camera = kitti_cameras(root)
    if is_kitti_tracking(root):
        return (*tracking_paths(root, fid), camera)
    return (kitti_calib_path(root, fid), root / left_dir / f"{fid}.png",
            root / right_dir / f"{fid}.png", root / "velodyne" / f"{fid}.bin", camera)


def load_kitti_frame(root, frame_id, *, need_right: bool = False) -> KittiFrame:
    """Load one frame of a KITTI object-layout folder (or odometry or tracking one:
    :class:`KittiFolder`). ``frame_id`` as int or ``'000000'`` (tracking:
    ``'0003_000010'``)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"KITTI folder not found: {root}")
    fid = f"{int(frame_id):06d}" if str(frame_id).isdigit() else str(frame_id)
    calib_path, left_path, right_path, scan_path, camera = _frame_paths(root, fid)
    calib = replace(read_kitti_calib(calib_path), left=camera)
    left = read_image(left_path)
    check_image_calib(calib, left, left_path)
    if need_right and not right_path.is_file():
        raise FileNotFoundError(f"right image not found: {right_path} (stereo depth needs "
                                f"the right camera, {right_path.parent.relative_to(root)}/, "
                                "for this frame)")
    right = None  # a right image without its P3 is only read where it is needed
    if need_right or (right_path.exists() and getattr(calib, f"P{camera + 1}") is not None):
        calib.projection(camera + 1)  # names the missing key
        right = read_image(right_path)
        if right.shape != left.shape:
            raise ValueError(f"{right_path}: shape {right.shape} differs from the left image "
                             f"{left.shape}")
    velodyne = read_velodyne_bin(scan_path)
    return KittiFrame(fid, left, right, velodyne, recover_rings(velodyne), calib)


def complete_frames(ids: dict) -> tuple[list, list, list]:
    """The frame ids present in every stream of ``ids`` (stream name -> set of ids),
    sorted; one report line per stream that misses some; and the ids left out (present
    in some stream, missing from another), sorted."""
    every = set.union(*ids.values())
    complete = set.intersection(*ids.values())
    report = [f"{name}: {len(every - have)} of {len(every)} frames missing (first "
              f"{min(every - have)}); those frames are skipped"
              for name, have in ids.items() if every - have]
    return sorted(complete), report, sorted(every - complete)


class KittiFolder:
    """A KITTI object-layout folder as a sequence of frames, read like
    :class:`KittiRawDrive`: ``len()``, ``folder[i]`` -> :class:`KittiFrame`,
    ``frame_ids`` (sorted), ``scan(i)`` (the velodyne scan alone), ``report`` (lines
    naming the frames missing from a stream) and ``left_out`` (those frames' ids).

    Args:
        root: the folder with ``image_2/``, ``velodyne/`` and ``calib/``, or an
            odometry sequence's ``calib.txt`` in place of ``calib/`` (and, without
            ``image_2/``, ``image_0/`` as the left camera: :func:`kitti_cameras`), or
            the tracking benchmark's ``training/`` or ``testing/`` (every sequence's
            frames, named ``SEQ_FRAME``).
        need_right: require the right camera's images (``image_3/``) for every frame.
    """

    def __init__(self, root, *, need_right: bool = False):
        self.root = Path(root)
        left, right, _ = kitti_cameras(self.root)
        if not (self.root / left).is_dir():
            raise FileNotFoundError(f"KITTI object folder not found: {self.root} (no {left}/)")
        self.need_right = need_right
        self.frame_ids, self.report, self.left_out = complete_frames(
            tracking_streams(self.root, need_right) if is_kitti_tracking(self.root)
            else self._streams(left, right))

    def _streams(self, left: str, right: str) -> dict[str, set[str]]:
        streams = {left: ".png", "velodyne": ".bin", "calib": ".txt"}
        if _is_odometry(self.root):  # one calib.txt for every frame
            del streams["calib"]
        if self.need_right:
            streams[right] = ".png"
        return {name: {p.stem for p in data_files(self.root / name, f"*{suffix}")}
                for name, suffix in streams.items()}

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _frame_id(self, i: int) -> str:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for a folder of {len(self)} frames")
        return self.frame_ids[i]

    def scan(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``'s velodyne scan alone, without reading its images: ``(N, 4)``
        float32 (x, y, z, reflectance) and its ``(N,)`` ring ids (``recover_rings``)."""
        velodyne = read_velodyne_bin(_frame_paths(self.root, self._frame_id(i))[3])
        return velodyne, recover_rings(velodyne)

    def __getitem__(self, i: int) -> KittiFrame:
        return load_kitti_frame(self.root, self._frame_id(i), need_right=self.need_right)

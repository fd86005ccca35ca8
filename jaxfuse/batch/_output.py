"""File formats of a run folder's per-frame results: ``.npz`` (any arrays), binary PCD
(a point cloud: ``points`` plus per-point fields), binary PLY (points, colours and
intensity) or a KITTI velodyne ``.bin`` (points and intensity)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BinOutput", "NpzOutput", "PcdOutput", "PlyOutput", "output_format"]


@dataclass(frozen=True)
class NpzOutput:
    """One ``.npz`` per frame, holding every array of the frame's result by name.
    ``compress``: deflate them (``np.savez_compressed``; about 25x slower to write for
    a lidar cloud, for 18 % fewer bytes)."""

    compress: bool = False
    suffix = ".npz"

    def describe(self) -> dict:
        return {"format": "npz", "compress": self.compress}

    def write(self, path, arrays: dict) -> None:
        from .._atomic import write_npz

        write_npz(path, compress=self.compress, **{n: np.asarray(a) for n, a in arrays.items()})

    def read(self, path) -> dict:
        with np.load(path) as data:
            return dict(data)


@dataclass(frozen=True)
class PcdOutput:
    """One binary PCD per frame (PCL, Open3D and ROS tools read it): the result's
    ``points`` ``(N, 3)`` are x y z, an ``rgb`` ``(N, 3)`` uint8 colour is PCL's packed
    ``rgb`` field, every other array ``(N,)`` or ``(N, k)`` a field of its own (bool
    stored as uint8). ``compress``: ``binary_compressed`` (LZF)."""

    compress: bool = False
    suffix = ".pcd"

    def describe(self) -> dict:
        return {"format": "pcd", "compress": self.compress}

    def write(self, path, arrays: dict) -> None:
        from ..io import write_pcd

        if "points" not in arrays:
            raise ValueError(f"a PCD output needs a 'points' array, got {', '.join(arrays)}")
        fields = {n: a for n, a in arrays.items() if n not in ("points", "rgb")}
        write_pcd(path, arrays["points"], fields=fields, colors=arrays.get("rgb"),
                  compress=self.compress)

    def read(self, path) -> dict:
        from ..io import read_pcd

        cloud = read_pcd(path)
        colors = {} if cloud.colors is None else {"rgb": cloud.colors}
        return {"points": cloud.points, **colors,
                **{n: a for n, a in cloud.fields.items() if n not in ("x", "y", "z", "rgb")}}


@dataclass(frozen=True)
class BinOutput:
    """One KITTI velodyne ``.bin`` per frame: float32 x y z intensity, row by row, as
    KITTI's ``velodyne/`` folders hold and 3D-detection toolchains read them. Needs the
    result's ``points`` ``(N, 3)`` and ``intensity`` ``(N,)``; its other arrays (such as
    ``interpolated``) have no place in the format and are not stored. Not compressed."""

    compress: bool = False
    suffix = ".bin"

    def __post_init__(self):
        if self.compress:
            raise ValueError("a KITTI .bin cannot be compressed; drop --compress or choose "
                             "npz or pcd")

    def describe(self) -> dict:
        return {"format": "bin"}

    def write(self, path, arrays: dict) -> None:
        from .._atomic import atomic_path

        missing = [n for n in ("points", "intensity") if n not in arrays]
        if missing:
            raise ValueError(f"a KITTI .bin output needs {' and '.join(missing)} (x y z "
                             "intensity); choose npz or pcd for a scan without intensity")
        rows = np.concatenate([np.asarray(arrays["points"], np.float32),
                               np.asarray(arrays["intensity"], np.float32)[:, None]], axis=1)
        with atomic_path(path, suffix=".bin") as tmp:
            rows.tofile(tmp)

    def read(self, path) -> dict:
        from ..io import read_velodyne_bin

        scan = read_velodyne_bin(path)
        return {"points": scan[:, :3], "intensity": scan[:, 3]}


@dataclass(frozen=True)
class PlyOutput:
    """One binary PLY per frame (Open3D, CloudCompare, MeshLab): the result's ``points``
    ``(N, 3)``, its colours ``rgb`` ``(N, 3)`` uint8 and, where it has one, its
    ``intensity`` ``(N,)``; other arrays have no place in it. Not compressed."""

    compress: bool = False
    suffix = ".ply"

    def __post_init__(self):
        if self.compress:
            raise ValueError("a PLY cannot be compressed; drop --compress or choose pcd")

    def describe(self) -> dict:
        return {"format": "ply"}

    def write(self, path, arrays: dict) -> None:
        from ..io import write_ply

        missing = [n for n in ("points", "rgb") if n not in arrays]
        if missing:
            raise ValueError(f"a PLY output needs {', '.join(missing)}; got {', '.join(arrays)}")
        write_ply(path, arrays["points"], arrays["rgb"], intensity=arrays.get("intensity"))

    def read(self, path) -> dict:
        from ..io import read_ply

        v = read_ply(path)
        return {"points": np.stack([v["x"], v["y"], v["z"]], axis=1),
                "rgb": np.stack([v["red"], v["green"], v["blue"]], axis=1),
                **({"intensity": v["intensity"]} if "intensity" in v else {})}


_FORMATS = {"npz": NpzOutput, "pcd": PcdOutput, "ply": PlyOutput, "bin": BinOutput}


def output_format(name: str = "npz", *, compress: bool = False):
    """The output format called ``name`` (``"npz"``, ``"pcd"``, ``"ply"`` or ``"bin"``)."""
    if name not in _FORMATS:
        raise ValueError(f"unknown output format {name!r}; choose one of {', '.join(_FORMATS)}")
    return _FORMATS[name](compress=compress)

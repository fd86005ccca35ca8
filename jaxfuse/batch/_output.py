"""File formats of a run folder's per-frame results: ``.npz`` (any arrays) or binary
PCD (a point cloud: ``points`` plus per-point fields)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NpzOutput", "PcdOutput", "output_format"]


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
    ``points`` ``(N, 3)`` are x y z, every other array ``(N,)`` or ``(N, k)`` a field
    of its own (bool stored as uint8). ``compress``: ``binary_compressed`` (LZF)."""

    compress: bool = False
    suffix = ".pcd"

    def describe(self) -> dict:
        return {"format": "pcd", "compress": self.compress}

    def write(self, path, arrays: dict) -> None:
        from ..io import write_pcd

        if "points" not in arrays:
            raise ValueError(f"a PCD output needs a 'points' array, got {', '.join(arrays)}")
        fields = {n: a for n, a in arrays.items() if n != "points"}
        write_pcd(path, arrays["points"], fields=fields, compress=self.compress)

    def read(self, path) -> dict:
        from ..io import read_pcd

        cloud = read_pcd(path)
        return {"points": cloud.points,
                **{n: a for n, a in cloud.fields.items() if n not in ("x", "y", "z")}}


_FORMATS = {"npz": NpzOutput, "pcd": PcdOutput}


def output_format(name: str = "npz", *, compress: bool = False):
    """The output format called ``name`` (``"npz"`` or ``"pcd"``)."""
    if name not in _FORMATS:
        raise ValueError(f"unknown output format {name!r}; choose one of {', '.join(_FORMATS)}")
    return _FORMATS[name](compress=compress)

"""The held-out-ring protocol: keep every ``n``-th ring of a real scan, upsample, score
against the real points of the removed rings.

For each held-out point the output point nearest in direction (within ``MATCH_DEG``)
gives the range error (and, for scans with one, the intensity error). Used by ``benchmarks/range_eval.py``, its notebook and the
real-scan tests; the truth is the sensor's own returns, independent of any upsampling.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import jaxfuse.range_image as ri
from jaxfuse.io import open_scans, read_pcd, read_velodyne_bin, recover_rings

MATCH_DEG = 0.25


def load_scans(data: Path, *, with_bag: bool = True, intensity: bool = False) -> dict:
    """name -> (points (N, 3) float32, ring ids (N,), keep every n-th ring): every shared
    scan, and each full rotation of the VLP-16 bag unless ``with_bag`` is False. With
    ``intensity``, a fourth entry: the ``(N,)`` intensity, or None (the Ouster frame's
    decoded ``.npz`` holds none)."""
    scans = {}

    def add(name, points, ring, every, inten):
        scans[name] = (points, ring, every, inten) if intensity else (points, ring, every)

    kitti = data / "kitti/training/velodyne/000000.bin"
    if kitti.exists():
        scan = read_velodyne_bin(kitti)
        add("KITTI HDL-64", np.ascontiguousarray(scan[:, :3]), recover_rings(scan), 4, scan[:, 3])
    cropped = data / "kitti/object_fov/testing/velodyne/000002.bin"
    if cropped.exists():
        scan = read_velodyne_bin(cropped)
        add("KITTI cropped", np.ascontiguousarray(scan[:, :3]), recover_rings(scan), 4,
            scan[:, 3])
    opencalib = data / "opencalib/auto_calib/calib.pcd"
    if opencalib.exists():
        cloud = read_pcd(opencalib)
        add("OpenCalib 64-beam", cloud.points, cloud.ring, 4, cloud.intensity)
    ouster = data / "ouster_os1_32/OS-1-32-G_v2.1.1_1024x10.npz"
    if ouster.exists():
        xyz = np.load(ouster)["xyz"].astype(np.float32)           # (32, 1024, 3)
        ring = np.broadcast_to(np.arange(xyz.shape[0])[:, None], xyz.shape[:2])
        ok = np.linalg.norm(xyz, axis=-1) > 0.1
        add("Ouster OS1-32", xyz[ok], ring[ok].astype(np.int32), 2, None)
    vlp = data / "velodyne_vlp16/1673400472138016708.pcd"
    if vlp.exists():
        cloud = read_pcd(vlp)
        add("VLP-16", cloud.points, cloud.ring, 2, cloud.intensity)
    bag = data / "velodyne_vlp16/1673400471837873222"
    if bag.is_dir() and with_bag:
        try:
            rotations = open_scans(bag, return_intensity=True)  # raw VLP-16 packets
        except ImportError as err:  # rosbags: the io extra
            print(f"held_out_rings: {bag.name} skipped: {err}")
        else:
            for i in range(len(rotations)):
                add(f"VLP-16 bag, rotation {i}", *rotations[i][:2], 2, rotations[i][2])
    return scans


def native_cols(ring) -> int:
    """One column per firing: the smallest power of two >= the returns of the fullest ring."""
    return 1 << int(np.ceil(np.log2(np.bincount(ring).max())))


def kept(points, ring, every: int, *, phase: int = 0):
    """``(N,)`` bool: the points of rings ``phase, phase + every, ...`` (by elevation)."""
    return ri.sort_rings(points, ring)[0] % every == phase


def hold_out(points, ring, every: int, *, phase: int = 0):
    """Keep rings ``phase, phase + every, ...`` (by elevation). Returns kept points, their
    row ids, the number of kept rings and the held-out points."""
    row, _ = ri.sort_rings(points, ring)
    keep = row % every == phase
    kept_row = ((row[keep] - phase) // every).astype(np.int32)
    return points[keep], kept_row, int(kept_row.max() + 1), points[~keep]


def _match(out, held):
    """Index into ``out`` of the point nearest in direction to each held-out point, and
    whether one lies within ``MATCH_DEG``."""
    tree = cKDTree(out / np.linalg.norm(out, axis=1)[:, None])
    chord = 2 * math.sin(math.radians(MATCH_DEG) / 2)
    dist, idx = tree.query(held / np.linalg.norm(held, axis=1)[:, None],
                           distance_upper_bound=chord)
    hit = np.isfinite(dist)
    return idx[hit], hit


def score_intensity(points, mask, intensity, held, held_intensity) -> dict:
    """Intensity error (the scan's units) of the output point nearest in direction to each
    held-out point: mean, median, and the share of held-out points matched."""
    mask = np.asarray(mask)
    idx, hit = _match(np.asarray(points)[mask], held)
    err = np.abs(np.asarray(intensity)[mask][idx] - np.asarray(held_intensity)[hit])
    return {"mae": float(err.mean()), "median": float(np.median(err)),
            "coverage": float(hit.mean())}


def score(points, mask, held) -> dict:
    """Range error of the output point nearest in direction to each held-out point."""
    out = np.asarray(points)[np.asarray(mask)]
    if len(out) == 0:
        nan = float("nan")
        return {"mae": nan, "median": nan, "p90": nan, "coverage": 0.0, "held_out": len(held)}
    idx, hit = _match(out, held)
    err = np.abs(np.linalg.norm(out[idx], axis=1) - np.linalg.norm(held[hit], axis=1))
    if len(err) == 0:
        err = np.array([np.nan])
    return {"mae": float(err.mean()), "median": float(np.median(err)),
            "p90": float(np.percentile(err, 90)), "coverage": float(hit.mean()),
            "held_out": int(len(held))}

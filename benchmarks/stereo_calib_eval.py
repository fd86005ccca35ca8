"""Chessboard stereo calibration on the shared set: how well ``ray_sigma`` and
``outlier_views`` tell a calibration the views determine from one they do not.

    python benchmarks/stereo_calib_eval.py [--data ../shared/data] [--subsets 20]

Three parts, each over every case it can build from the 13 shared pairs:

1. **Thinned sets**: the full set, the k pairs nearest the image centre (k = 5, 7, 9) and
   ``--subsets`` random sets of 6 pairs, with the sixth-order term fitted and held
   (``fix_k3``). Per set: stereo RMS, ``ray_sigma`` (left, right) and the status.
2. **Gauss-Newton against leave-one-out**: for the full set, the spread of where the
   left camera's rays land (at ``ray_sigma_at`` and at the image centre) when each pair
   is left out in turn (jackknife), against what ``ray_sigma``'s propagation predicts.
3. **A pair whose board moved**: every pair in turn with its right image moved down by
   1, 2, 4 and 8 px; whether ``outlier_views`` names it (and only it).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from jaxfuse import Status, stereo  # noqa: E402
from jaxfuse.stereo._calibrate import _intrinsic_jacobian, _intrinsics_covariance  # noqa: E402

BOARD = stereo.Chessboard(9, 6, square=1.0)


def _row(name: str, calib) -> str:
    return (f"| {name} | {calib.rms_stereo:.3f} | {calib.ray_sigma[0]:.2f} / "
            f"{calib.ray_sigma[1]:.2f} | {Status.name(calib.status)} |")


def thinned(detections, subsets: int, seed: int = 0) -> list[str]:
    centre = np.argsort([np.abs(d.corners_left.mean(axis=0) - [320, 240]).sum()
                         for d in detections])
    rng = np.random.default_rng(seed)
    sets = [("all 13", list(range(len(detections))))]
    sets += [(f"{k} nearest the centre", sorted(centre[:k])) for k in (5, 7, 9)]
    sets += [(f"random 6, #{i}", sorted(rng.choice(len(detections), 6, replace=False)))
             for i in range(subsets)]
    lines = ["| pairs | stereo RMS (px) | ray_sigma left / right (px), k3 fitted | status |"
             " k3 held: RMS, ray_sigma | ",
             "|---|---|---|---|---|"]
    held_worst = []
    for name, idx in sets:
        used = [detections[i] for i in idx]
        free, fixed = (stereo.calibrate_stereo(used, BOARD, fix_k3=k) for k in (False, True))
        held_worst.append(fixed.ray_sigma.max())
        lines.append(_row(name, free) + f" {fixed.rms_stereo:.3f}, {fixed.ray_sigma[0]:.2f} / "
                     f"{fixed.ray_sigma[1]:.2f} |")
    randoms = len(sets) - 4
    lines.append(f"\nk3 held: ray_sigma at most {stereo.RAY_SIGMA_WARNING:g} px in "
                 f"{sum(s <= stereo.RAY_SIGMA_WARNING for s in held_worst)} of {len(sets)} "
                 f"sets ({randoms} random)")
    return lines


def jackknife(detections) -> list[str]:
    """Leave-one-out spread of the left camera's ray positions against Gauss-Newton."""
    n = len(detections)
    calib = stereo.calibrate_stereo(detections, BOARD)
    objects = [BOARD.object_points()] * n
    corners = [d.corners_left.reshape(-1, 1, 2) for d in detections]
    size = detections[0].image_size
    points = np.array([calib.ray_sigma_at[0], [size[0] / 2, size[1] / 2]])
    rays = cv2.undistortPoints(points.reshape(-1, 1, 2), calib.K_left, calib.dist_left)
    rays = np.concatenate([rays.reshape(-1, 2), np.ones((len(points), 1))], axis=1)
    landed = []
    for i in range(n):
        keep = [j for j in range(n) if j != i]
        _, K, dist, *_ = cv2.calibrateCamera([objects[j] for j in keep],
                                             [corners[j] for j in keep], size, None, None)
        landed.append(cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2))
    landed = np.array(landed)
    spread = np.sqrt((n - 1) / n * ((landed - landed.mean(axis=0)) ** 2).sum(axis=(0, 2)))
    free = np.ones(9, bool)
    _, K, dist, *_ = cv2.calibrateCamera(objects, corners, size, None, None)
    cov = _intrinsics_covariance(objects, corners, K, dist, free)
    _, jac = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    J = _intrinsic_jacobian(jac)
    predicted = np.sqrt(np.einsum("ij,jk,ik->i", J, cov, J).reshape(-1, 2).sum(axis=1))
    return [f"left camera, the left camera's own fit (all 13 pairs): at ray_sigma_at "
            f"{points[0].round().tolist()} leave-one-out {spread[0]:.2f} px against Gauss-Newton "
            f"{predicted[0]:.2f} px ({spread[0] / predicted[0]:.1f}x); at the image centre "
            f"{spread[1]:.2f} against {predicted[1]:.2f} px ({spread[1] / predicted[1]:.1f}x)"]


def moved_pairs(detections, rights, shifts=(1.0, 2.0, 4.0, 8.0)) -> list[str]:
    lines = ["| right image moved by | pairs named alone | named with others | missed | "
             "its RMS / median pair, smallest |", "|---|---|---|---|---|"]
    for shift in shifts:
        alone = crowd = missed = 0
        ratios = []
        for i, path in enumerate(rights):
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            moved = cv2.warpAffine(image, np.float32([[1, 0, 0], [0, 1, shift]]),
                                   image.shape[::-1], borderMode=cv2.BORDER_REPLICATE)
            corners = stereo.find_chessboard(moved, BOARD)
            if corners is None:
                continue
            d = detections[i]
            views = list(detections)
            views[i] = stereo.PairDetection(d.left, d.right, d.corners_left, corners,
                                            image_size=d.image_size)
            calib = stereo.calibrate_stereo(views, BOARD)
            named = set(calib.outlier_views().tolist())
            worst = calib.view_rms.max(axis=1)
            ratios.append(worst[i] / np.median(worst))
            alone += named == {i}
            crowd += i in named and named != {i}
            missed += i not in named
        lines.append(f"| {shift:g} px | {alone} | {crowd} | {missed} | {min(ratios):.1f}x |")
    return lines


def main(argv=None) -> int:
    default = Path(os.environ.get("JAXFUSE_DATA", REPO.parent / "shared" / "data"))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=default)
    parser.add_argument("--subsets", type=int, default=20)
    args = parser.parse_args(argv)
    folder = args.data / "chessboard_stereo"
    lefts = sorted((folder / "left").glob("*.jpg"))
    rights = sorted((folder / "right").glob("*.jpg"))
    if not lefts:
        parser.error(f"no chessboard pairs under {folder}: pass --data or set JAXFUSE_DATA")
    detections = stereo.detect_chessboard_pairs(lefts, rights, BOARD)
    print("\n".join(thinned(detections, args.subsets)))
    print()
    print("\n".join(jackknife(detections)))
    print()
    print("\n".join(moved_pairs(detections, rights)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Chessboard stereo calibration on the shared set: how well ``ray_sigma`` and
``outlier_views`` tell a calibration the views determine from one they do not.

    python benchmarks/stereo_calib_eval.py [--data ../shared/data] [--subsets 20]

Three parts, each over every case it can build from the 13 shared pairs:

1. **Thinned sets**: the full set, the k pairs nearest the image centre (k = 5, 7, 9) and
   ``--subsets`` random sets of 6 pairs, with the sixth-order term fitted and held
   (``fix_k3``). Per set: stereo RMS, ``ray_sigma`` (left, right) and the status.
2. **Jackknife against Gauss-Newton**: for the full set, ``ray_sigma`` (leave one view
   out) against first-order propagation of each camera's fit covariance at the same
   point, k3 fitted and held.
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


def _gauss_newton_sigma(objects, corners, K, dist, rays, free) -> np.ndarray:
    """First-order propagation of one camera's intrinsic covariance (poses refitted and
    eliminated, corner noise independent at the fit's RMS) to where ``rays`` land:
    ``(N,)`` pixels. The reference the jackknife is compared with."""
    normal, sse, n_obs = np.zeros((9, 9)), 0.0, 0
    for obj, uv in zip(objects, corners):
        _, rvec, tvec = cv2.solvePnP(obj, uv, K, dist)
        projected, jac = cv2.projectPoints(obj, rvec, tvec, K, dist)
        residual = (uv.reshape(-1, 2) - projected.reshape(-1, 2)).ravel()
        sse, n_obs = sse + float(residual @ residual), n_obs + residual.size
        J_pose, J_in = jac[:, :6], jac[:, 6:15]
        cross = J_in.T @ J_pose
        normal += J_in.T @ J_in - cross @ np.linalg.solve(J_pose.T @ J_pose, cross.T)
    cov = np.zeros((9, 9))
    dof = n_obs - int(free.sum()) - 6 * len(objects)
    cov[np.ix_(free, free)] = sse / dof * np.linalg.inv(normal[np.ix_(free, free)])
    J = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)[1][:, 6:15]
    return np.sqrt(np.einsum("ij,jk,ik->i", J, cov, J).reshape(-1, 2).sum(axis=1))


def propagation(detections) -> list[str]:
    """``ray_sigma`` (jackknife) against Gauss-Newton at the same point, all 13 pairs."""
    lines = ["| k3 | camera | ray_sigma (jackknife), px | Gauss-Newton there, px | ratio |",
             "|---|---|---|---|---|"]
    objects = [BOARD.object_points()] * len(detections)
    for fix_k3 in (False, True):
        calib = stereo.calibrate_stereo(detections, BOARD, fix_k3=fix_k3)
        free = np.ones(9, bool)
        free[8] = not fix_k3
        for side, index in (("left", 0), ("right", 1)):
            K, dist = getattr(calib, f"K_{side}"), getattr(calib, f"dist_{side}")
            corners = [getattr(d, f"corners_{side}").reshape(-1, 1, 2) for d in detections]
            ray = cv2.undistortPoints(calib.ray_sigma_at[index].reshape(1, 1, 2), K, dist)
            ray = np.append(ray.reshape(2), 1.0)[None]
            gn = float(_gauss_newton_sigma(objects, corners, K, dist, ray, free)[0])
            jk = float(calib.ray_sigma[index])
            lines.append(f"| {'held' if fix_k3 else 'fitted'} | {side} | {jk:.2f} | {gn:.2f} | "
                         f"{jk / gn:.1f}x |")
    return lines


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
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
    print("\n".join(propagation(detections)))
    print()
    print("\n".join(moved_pairs(detections, rights)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

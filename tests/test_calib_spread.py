"""Scene spread (`calib.scene_spread`): column windows of a frame, and a spread that
grows when part of the scene pulls the answer away."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from jaxfuse import calib
from jaxfuse.geometry import project, transform_points
from test_calib import CAMERA, W, _errors, _perturb, _synthetic_frame


def test_crop_columns_moves_the_principal_point_with_the_cut():
    frame, T = _synthetic_frame()
    x0, w = 100, 300
    cut, camera = calib.crop_columns(frame, CAMERA, x0, w)
    assert cut.image.shape == (frame.image.shape[0], w, 3) and camera.width == w
    np.testing.assert_array_equal(cut.image, frame.image[:, x0:x0 + w])
    np.testing.assert_array_equal(cut.disparity, frame.disparity[:, x0:x0 + w])
    assert cut.points is frame.points
    p = transform_points(T, frame.points[:500])
    uv_full, uv_cut = project(p, CAMERA).uv, project(p, camera).uv
    np.testing.assert_allclose(np.asarray(uv_cut), np.asarray(uv_full) - [x0, 0], atol=1e-3)
    for bad in ((-1, 10), (0, 0), (W - 10, 11)):
        with pytest.raises(ValueError, match="not inside the image"):
            calib.crop_columns(frame, CAMERA, *bad)


def test_window_columns_and_pose_change():
    cols = calib.window_columns(1242, 2 / 3)
    assert list(cols) == list(calib.WINDOWS)
    assert cols["left"] == (0, 828) and cols["right"] == (414, 828) and cols["centre"] == (207, 828)
    T = _perturb(np.eye(4), 1.5, 7.0, 2)
    deg, cm = calib.pose_change(np.eye(4), T)
    np.testing.assert_allclose((deg, cm), _errors(T, np.eye(4)), rtol=1e-9)
    np.testing.assert_allclose(calib.pose_change(T, T), (0.0, 0.0), atol=1e-6)


# Raw-map stages only, from the true pose (the smoothed rotation stages would add their
# own bias on this small scene).
RAW_STAGES = (calib.Stage(smooth=0.0, scale=0.5),) * 2


def _refine_and_spread(frame, T):
    T1 = calib.calibrate(T, [frame], CAMERA, objective="stereo", stages=RAW_STAGES,
                         search_deg=0.0,
                             checks=calib.Checks(restarts=0, starts=0, windows=False)).T_cam_lidar
    spread = calib.scene_spread(T1, [frame], CAMERA, objective="stereo", stages=RAW_STAGES)
    return T1, _errors(T1, T)[1], spread


def test_spread_grows_when_part_of_the_scene_pulls_the_answer_away():
    frame, T = _synthetic_frame()
    T1, error, clean = _refine_and_spread(frame, T)
    assert set(clean.windows) == set(calib.WINDOWS) and set(clean.poses) == set(calib.WINDOWS)
    assert clean.translation_cm == max(c for _, c in clean.windows.values())
    # measured: error 0.34 cm; the windows of this small scene are weaker (1.0-5.7 cm)
    assert clean.translation_cm > error, (clean.windows, error)
    assert clean.status == calib.Status.OK
    # A stereo scale error over the right third of the image (a bad matching region):
    # the whole frame's answer is pulled off (measured 22 cm) and windows that see less
    # of the region land elsewhere (measured spread 18 cm).
    bad = frame.disparity.copy()
    bad[:, 2 * W // 3:] *= 1.06
    _, error_bad, biased = _refine_and_spread(dataclasses.replace(frame, disparity=bad), T)
    assert error_bad > 5.0, error_bad
    assert biased.translation_cm > max(2 * clean.translation_cm, 0.5 * error_bad), \
        (biased.windows, error_bad)
    # each window is calibrate on the cropped frame, started at the answer
    x0, w = calib.window_columns(W, 2 / 3)["centre"]
    cut, camera = calib.crop_columns(frame, CAMERA, x0, w)
    direct = calib.calibrate(T1, [cut], camera, objective="stereo", stages=RAW_STAGES,
                             search_deg=0.0,
                             checks=calib.Checks(restarts=0, starts=0, windows=False))
    np.testing.assert_allclose(clean.poses["centre"], direct.T_cam_lidar, atol=1e-5)
    assert clean.windows["centre"] == pytest.approx(calib.pose_change(T1, direct.T_cam_lidar))


def test_spread_status_names_a_window_without_an_answer(monkeypatch):
    """The spread covers the windows that gave an answer and its status says when one
    did not (here the right window's refinement stops with too few points)."""
    from types import SimpleNamespace

    from jaxfuse.calib import _spread

    frame, T = _synthetic_frame()
    moved = T.copy()
    moved[0, 3] += 0.02
    calls = iter([(calib.Status.OK, moved), (calib.Status.MAX_STEPS, T),
                  (calib.Status.TOO_FEW_POINTS, T)])

    def fake_calibrate(T0, frames, camera, **kw):
        code, pose = next(calls)
        return SimpleNamespace(T_cam_lidar=pose, result=SimpleNamespace(status=code))

    monkeypatch.setattr(_spread, "calibrate", fake_calibrate)
    spread = calib.scene_spread(T, [frame], CAMERA)
    assert spread.status == calib.Status.TOO_FEW_POINTS
    assert np.isnan(spread.windows["right"]).all()
    assert spread.translation_cm == pytest.approx(2.0, abs=1e-6)  # the left window's


def test_spread_options_are_checked():
    frame, T = _synthetic_frame()
    with pytest.raises(ValueError, match="fraction"):
        calib.scene_spread(T, [frame], CAMERA, fraction=1.0)


def test_cli_prints_the_scene_spread(data_root, tmp_path, capsys):
    from jaxfuse.cli import main

    folder = data_root / "opencalib" / "auto_calib"
    if not folder.is_dir():
        pytest.skip("OpenCalib sample not found")
    out = tmp_path / "extrinsic.json"
    assert main(["calibrate", str(folder), "--out", str(out), "--spread"]) == 0
    printed = capsys.readouterr().out
    line = [ln for ln in printed.splitlines() if ln.startswith("scene spread")]
    assert len(line) == 1, line
    cm = float(re.search(r"translation ([0-9.]+) cm", line[0]).group(1))
    assert 0.5 < cm < 20.0, line  # measured: see benchmarks/calib_eval.md

"""The calibration verdict: its statistics against numpy, refusals on scenes that do not
determine the pose (built from the synthetic scene and the shared frames), do no harm,
and the CLI's exit-status contract."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfuse import calib
from jaxfuse.geometry import PinholeCamera

from test_calib import (CAMERA, SYNTH_STAGES, _errors, _perturb, _synthetic_frame)


class _Offsets(eqx.Module):
    points: jnp.ndarray
    mask: jnp.ndarray
    r0: jnp.ndarray


def _shifted(T, data, camera):
    """Residual r0 + 10 t_x: the per-point loss is known in closed form."""
    return data.r0 + 10.0 * T[0, 3], data.mask


def test_gain_z_is_a_jackknife_over_image_tiles():
    rng = np.random.default_rng(0)
    cam = PinholeCamera(fx=100.0, fy=100.0, cx=80.0, cy=40.0, width=160, height=80)
    n = 400
    uv = rng.uniform([0, 0], [160, 80], size=(n, 2))
    points = np.c_[(uv - [80, 40]) / 100.0 * 5.0, np.full(n, 5.0)]  # camera frame, z = 5 m
    r0 = rng.normal(size=n)
    data = _Offsets(jnp.asarray(points, jnp.float32), jnp.ones(n, bool),
                    jnp.asarray(r0, jnp.float32))
    term = calib.Term(_shifted, data)
    T_to = np.eye(4)
    T_from = np.eye(4)
    T_from[0, 3] = 0.05  # residuals r0 + 0.5: worse by 0.5 r0 + 0.125 per point
    mean, z = calib.gain_z(T_from, T_to, [term], cam)
    # numpy: the drop per point, grouped into the 4 x 8 tiles where the points project
    d = 0.5 * (r0 + 0.5) ** 2 - 0.5 * r0 ** 2
    tile = (uv[:, 1] // 20).astype(int) * 8 + (uv[:, 0] // 20).astype(int)
    left_out = np.array([d[tile != k].mean() for k in np.unique(tile)])
    g = len(left_out)
    se = np.sqrt((g - 1) / g * np.sum((left_out - left_out.mean()) ** 2))
    assert mean == pytest.approx(d.mean(), rel=1e-4)
    assert z == pytest.approx(d.mean() / se, rel=1e-3)
    assert calib.gain_z(T_to, T_to, [term], cam) == (0.0, 0.0)
    assert calib.gain_z(T_to, T_from, [term], cam)[1] < 0  # the other way: worse


def _tiled(image, period=24):
    """The image under a brick pattern: edges everywhere, none of them the scene's."""
    h, w = image.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    shift = (yy // (period // 2)) % 2 * (period // 2)
    mortar = ((yy % (period // 2)) < 2) | (((xx + shift) % period) < 2)
    return np.repeat(np.where(mortar, 200, 90).astype(np.uint8)[..., None], 3, axis=2)


def test_synthetic_scene_trusted_and_under_repeated_texture_refused():
    frame, T = _synthetic_frame()
    frame = dataclasses.replace(frame, disparity=None, focal_baseline=None)
    T0 = _perturb(T, 2.0, 10.0, 3)
    good = calib.calibrate(T0, [frame], CAMERA, objective="edges", stages=SYNTH_STAGES)
    assert good.trusted, good.reasons
    assert [c.name for c in good.verdict.checks] == ["solver", "gain", "lens", "restarts",
                                                     "starts", "windows", "prior"]
    assert good.restarts.shape == (4, 4, 4)
    tiled = dataclasses.replace(frame, image=_tiled(frame.image))
    bad = calib.calibrate(T0, [tiled], CAMERA, objective="edges", stages=SYNTH_STAGES)
    assert not bad.trusted
    assert any("restarts" in r or "better than the start" in r for r in bad.reasons), bad.reasons
    assert "untrusted" in str(bad.verdict)


def test_checks_refine_on_threads_with_the_answers_of_one(monkeypatch):
    """The restarts and the windows run concurrently, one thread per core, and land
    exactly where the same refinements one after another land."""
    import threading

    from jaxfuse.calib import _pipeline

    frame, T = _synthetic_frame()
    frame = dataclasses.replace(frame, disparity=None, focal_baseline=None)
    T0 = _perturb(T, 2.0, 10.0, 3)
    threads = []
    restart = _pipeline._Judge._restart

    def recorded(self, *args):
        threads.append(threading.current_thread().name)
        return restart(self, *args)

    monkeypatch.setattr(_pipeline._Judge, "_restart", recorded)
    runs = {}
    for cores in (1, 2):
        monkeypatch.setattr(_pipeline.os, "cpu_count", lambda: cores)
        threads.clear()
        runs[cores] = calib.calibrate(T0, [frame], CAMERA, objective="edges",
                                      stages=SYNTH_STAGES)
        assert len(threads) == 4 and all(t.startswith("calib") for t in threads) == (cores > 1)
    np.testing.assert_array_equal(runs[1].restarts, runs[2].restarts)
    assert str(runs[1].verdict) == str(runs[2].verdict)


def test_do_no_harm_start_at_the_answer_is_not_a_success():
    """Refined again from its own answer, the refinement cannot improve significantly:
    the verdict says so instead of reporting a success."""
    frame, T = _synthetic_frame()
    frame = dataclasses.replace(frame, disparity=None, focal_baseline=None)
    first = calib.calibrate(_perturb(T, 2.0, 10.0, 3), [frame], CAMERA, objective="edges",
                            stages=SYNTH_STAGES,
                            checks=calib.Checks(restarts=0, starts=0, windows=False))
    again = calib.calibrate(first.T_cam_lidar, [frame], CAMERA, objective="edges",
                            stages=SYNTH_STAGES,
                            checks=calib.Checks(restarts=0, starts=0, windows=False),
                            search_deg=0.0)
    gain = {c.name: c for c in again.verdict.checks}["gain"]
    assert not gain.passed and gain.value < 2.0, gain
    assert not again.trusted


def test_prior_bounds_the_change_and_options_are_checked():
    frame, T = _synthetic_frame()
    T0 = _perturb(T, 2.0, 10.0, 3)
    fit = calib.calibrate(T0, [frame], CAMERA, objective="stereo", stages=SYNTH_STAGES,
                          checks=calib.Checks(restarts=0, starts=0, windows=False,
                                              prior=(0.5, 3.0)))
    prior = {c.name: c for c in fit.verdict.checks}["prior"]
    assert not prior.passed and "beyond the prior 0.5 deg / 3 cm" in prior.message
    assert not fit.trusted and prior.message in fit.reasons
    fit = calib.calibrate(T0, [frame], CAMERA, objective="stereo", stages=SYNTH_STAGES,
                          checks=calib.Checks(restarts=0, starts=0, windows=False,
                                              prior=(3.0, 15.0)))
    assert fit.trusted, fit.reasons
    for bad in (dict(prior=(1.0,)), dict(prior=(0.0, 0.0)), dict(tolerance=(-1.0, 3.0)),
                dict(window_tolerance=(0.5, float("inf"))), dict(restarts=-1),
                dict(starts=1.5), dict(start_size=(1.0, -5.0)), dict(start_tolerance=(0.0, 0.0)),
                dict(min_z=float("nan")), dict(lens_tolerance=0.0),
                dict(lens_tolerance=0.5)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            calib.Checks(**bad)
    with pytest.raises(ValueError, match="calib.Checks"):
        calib.calibrate(T0, [frame], CAMERA, checks={"restarts": 2})


def test_default_prior_refuses_a_change_beyond_the_measured_basin():
    """With no drift stated, a change beyond 6 deg / 40 cm is not trusted (a focal length
    3 % off moved OpenCalib's answer 46-70 cm from its start, every other check passing),
    and the message says the bound is the default; prior=None checks nothing."""
    from jaxfuse.calib._pipeline import _Judge

    assert calib.Checks().prior == calib.DEFAULT_PRIOR == (6.0, 40.0)
    judge = _Judge("edges", CAMERA, (), calib.Checks(), None)
    T0 = _perturb(np.eye(4), 2.0, 10.0, 0)
    for deg, cm, ok in ((5.9, 0.0, True), (0.0, 39.0, True), (6.1, 0.0, False),
                        (0.0, 41.0, False)):
        T1 = _perturb(T0, deg, cm, 1)
        check = judge._prior(T0, T1)
        assert check.passed is ok, (deg, cm, check)
        assert ("the default: beyond the starts" in check.message) is not ok, check.message
    stated = _Judge("edges", CAMERA, (), calib.Checks(prior=(10.0, 50.0)), None)
    assert stated._prior(T0, _perturb(T0, 0.0, 45.0, 1)).passed
    assert "default" not in stated._prior(T0, _perturb(T0, 0.0, 55.0, 1)).message


def test_radially_moved_points_project_as_through_the_lens():
    """The lens check's model: points moved in the camera frame at ``T`` project where
    OpenCV's radial distortion (geometry.distort) puts them, and only in front."""
    from jaxfuse.calib._verdict import _radially_moved
    from jaxfuse.geometry import project, transform_points

    rng = np.random.default_rng(1)
    T = jnp.asarray(_perturb(np.eye(4), 5.0, 30.0, 2), jnp.float32)
    points = jnp.asarray(rng.uniform([-8, -3, -2], [8, 3, 30], size=(500, 3)), jnp.float32)
    cam = transform_points(T, points)
    for k1 in (-0.3, 0.2):
        moved = transform_points(T, _radially_moved(T, points, k1))
        lens = project(cam, CAMERA, min_depth=0.5, dist=jnp.asarray([k1, 0.0, 0.0, 0.0]))
        pinhole = project(moved, CAMERA, min_depth=0.5)
        front = np.asarray(cam[:, 2] > 0.5)
        np.testing.assert_allclose(np.asarray(pinhole.uv)[front], np.asarray(lens.uv)[front],
                                   rtol=1e-5, atol=2e-2)
        np.testing.assert_allclose(np.asarray(moved)[~front], np.asarray(cam)[~front], atol=1e-4)


def test_synthetic_scene_under_lens_distortion_refused_with_the_distortion_named():
    """The box scene's image as a lens of k1 = -0.2 records it, at the camera's own
    intrinsics: the lens check finds that distortion at the answer; undistorted, next to
    none."""
    from benchmarks.calib_failures import distorted_image

    frame, T = _synthetic_frame()
    frame = dataclasses.replace(frame, disparity=None, focal_baseline=None)
    T0 = _perturb(T, 2.0, 10.0, 3)
    checks = calib.Checks(restarts=0, starts=0, windows=False)
    good = calib.calibrate(T0, [frame], CAMERA, objective="edges", stages=SYNTH_STAGES,
                           checks=checks)
    lens = {c.name: c for c in good.verdict.checks}["lens"]
    assert lens.passed and lens.value < 0.5, lens.message  # measured: +0.3 % at the corners
    bent = dataclasses.replace(frame, image=distorted_image(frame.image, CAMERA, k1=-0.2))
    fit = calib.calibrate(T0, [bent], CAMERA, objective="edges", stages=SYNTH_STAGES,
                          checks=checks)
    lens = {c.name: c for c in fit.verdict.checks}["lens"]
    k1 = float(lens.message.split("k1 = ")[1].split(",")[0])
    # measured -0.13: at the answer the pose has absorbed part of the distortion
    assert not lens.passed and not fit.trusted and -0.25 < k1 < -0.1, lens.message
    assert "undistorted" in lens.message


def test_restarts_name_the_axes_a_plane_leaves_free():
    """A scan of the ground alone (one plane) with exact stereo: height, pitch and roll
    are fixed by the plane, the translation along it is not; restarts say which."""
    frame, T = _synthetic_frame()
    cam_points = frame.points @ T[:3, :3].T + T[:3, 3]
    ground = cam_points[:, 1] > 1.55  # the ground plane Y = 1.6 (camera frame)
    flat = dataclasses.replace(frame, points=frame.points[ground], rings=frame.rings[ground])
    fit = calib.calibrate(T, [flat], CAMERA, objective="stereo", stages=SYNTH_STAGES[1:],
                          search_deg=0.0,
                              checks=calib.Checks(restart_size=(0.3, 10.0), windows=False))
    assert not fit.trusted
    assert set(fit.verdict.undetermined) & {"x", "y"}, fit.verdict.undetermined
    assert "z" not in fit.verdict.undetermined, fit.verdict.undetermined


# ----------------------------------------------------------------------------- real frames


def test_real_frames_refused_where_the_image_does_not_fit_the_scan(kitti_root, data_root):
    """The KITTI scan under a brick-tiled image, and under another scene's image (the
    FOV-cropped frame of the same day): both refined to a confident-looking cost, both
    refused (measured: restarts land 10-30 cm apart)."""
    frame, camera, T_ref, _ = calib.from_kitti(kitti_root, 0, stereo=False)
    T0 = _perturb(T_ref, 2.0, 10.0, 0)
    tiled = calib.calibrate(T0, [dataclasses.replace(frame, image=_tiled(frame.image, 48))],
                            camera)
    assert not tiled.trusted, _errors(tiled.T_cam_lidar, T_ref)
    other = data_root / "kitti" / "object_fov" / "testing"
    if other.is_dir():
        image = calib.from_kitti(other, "000002", stereo=False)[0].image
        wrong = calib.calibrate(T0, [dataclasses.replace(frame, image=image)], camera)
        assert not wrong.trusted, _errors(wrong.T_cam_lidar, T_ref)


def test_kitti_left_cut_to_the_camera_view_is_not_trusted_beyond_8_cm(kitti_root):
    """000000's scan cut to the points the camera sees, rings read again from its order
    (as KITTI object_fov stores scans: the benchmark's failure case), left image only.
    This start ends 8.3 cm from the given calibration; with the image-only stages capped
    at 50 steps the verdict's window refinements stopped short and it was trusted (a
    silent failure)."""
    from benchmarks.calib_failures import camera_view

    frame, camera, T_ref, _ = calib.from_kitti(kitti_root, 0, stereo=False)
    view, _ = camera_view(frame, camera, T_ref, scan_order=True)
    # (the restarts pass either way: the windows check is the one the cap decided)
    fit = calib.calibrate(_perturb(T_ref, 2.0, 10.0, 8), [view], camera,
                          checks=calib.Checks(restarts=0, starts=0))
    rot, trans = _errors(fit.T_cam_lidar, T_ref)
    assert rot < 0.6 and not (fit.trusted and trans > 8.0), (rot, trans, fit.reasons)


def test_cropped_eight_ring_scan_refused_where_the_answer_follows_the_start(shared_path):
    """object_fov 000002 (a scan cut to the camera's view) thinned to 8 rings, left image
    (the benchmark's failure case). From this start the refinement ends 4.3 deg off, its
    restarts within 0.13 deg and its windows within tolerance: trusted before the starts
    check (a silent failure). Refined from starts 1 deg / 5 cm away from its own start, it
    lands 0.6-1.4 deg from that answer."""
    from benchmarks.calib_failures import cases

    root = shared_path("kitti/object_fov/testing", "KITTI object_fov frame")
    frame, camera, T_ref, _ = calib.from_kitti(root, "000002", stereo=False)
    thin = cases(frame, camera, T_ref)["8 rings"]
    fit = calib.calibrate(_perturb(T_ref, 2.0, 10.0, 1), [thin], camera)
    rot, trans = _errors(fit.T_cam_lidar, T_ref)
    starts = {c.name: c for c in fit.verdict.checks}["starts"]
    assert rot > 0.6 and not fit.trusted, (rot, trans, fit.reasons)
    assert not starts.passed and starts.value > 2.0, starts.message


def test_kitti_left_distorted_image_is_refused_naming_the_distortion(kitti_root):
    """000000's left image as its lens records it (KITTI's k1 = -0.37), passed with the
    undistorted intrinsics (the benchmark's failure case). This start ends 16 cm off with
    agreeing restarts and windows: trusted before the lens check (a silent failure)."""
    from benchmarks.calib_failures import distorted_image

    frame, camera, T_ref, _ = calib.from_kitti(kitti_root, 0, stereo=False)
    bent = dataclasses.replace(frame, image=distorted_image(frame.image, camera))
    # restarts and windows pass at this start (measured): solver, gain and lens decide
    fit = calib.calibrate(_perturb(T_ref, 2.0, 10.0, 1), [bent], camera,
                          checks=calib.Checks(restarts=0, starts=0, windows=False))
    rot, trans = _errors(fit.T_cam_lidar, T_ref)
    lens = {c.name: c for c in fit.verdict.checks}["lens"]
    k1 = float(lens.message.split("k1 = ")[1].split(",")[0])
    assert not (fit.trusted and trans > 8.0), (rot, trans, fit.reasons)
    assert not lens.passed and -0.42 < k1 < -0.32, lens.message


def test_kitti_left_trusted_and_its_checks_measured(kitti_root):
    frame, camera, T_ref, _ = calib.from_kitti(kitti_root, 0, stereo=False)
    fit = calib.calibrate(_perturb(T_ref, 2.0, 10.0, 0), [frame], camera)
    assert fit.trusted, fit.reasons
    rot, trans = _errors(fit.T_cam_lidar, T_ref)
    assert rot < 0.6 and trans < 8.0, (rot, trans)
    checks = {c.name: c for c in fit.verdict.checks}
    assert checks["gain"].value >= 2.0 and checks["restarts"].value <= 1.0
    assert checks["starts"].value <= 1.0, checks["starts"].message
    assert checks["lens"].value == 0.0, checks["lens"].message
    spread = [calib.pose_change(fit.T_cam_lidar, T)[1] for T in fit.restarts]
    assert max(spread) <= 3.0, spread


# ----------------------------------------------------------------------------- CLI


def _kitti_layout(kitti_root, tmp_path, image=None, scan=None):
    """A KITTI folder of frame 000000 (left image only), optionally under another image
    or with another scan ``(N, 4)``."""
    import cv2

    root = tmp_path / "kitti"
    for sub in ("image_2", "velodyne", "calib"):
        (root / sub).mkdir(parents=True)
    (root / "calib" / "000000.txt").symlink_to(kitti_root / "calib" / "000000.txt")
    if scan is None:
        (root / "velodyne" / "000000.bin").symlink_to(kitti_root / "velodyne" / "000000.bin")
    else:
        np.asarray(scan, np.float32).tofile(root / "velodyne" / "000000.bin")
    if image is None:
        (root / "image_2" / "000000.png").symlink_to(kitti_root / "image_2" / "000000.png")
    else:
        cv2.imwrite(str(root / "image_2" / "000000.png"), image[..., ::-1])
    return root


def test_cli_untrusted_exits_3_and_writes_out_only_when_asked(kitti_root, tmp_path, capsys):
    from jaxfuse.cli import main

    image = _tiled(calib.from_kitti(kitti_root, 0, stereo=False)[0].image, 48)
    root = _kitti_layout(kitti_root, tmp_path, image)
    out = tmp_path / "calib.txt"
    assert main(["calibrate", str(root), "--frame", "0", "--out", str(out)]) == 3
    captured = capsys.readouterr()
    assert "check restarts: FAILED" in captured.out and "trusted; wrote" not in captured.out
    assert "check prior: ok" in captured.out, captured.out  # the default prior
    assert "check motion: ok" in captured.out  # the seam, from the scan's order: 0.6 cm
    err = [ln for ln in captured.err.splitlines() if ln.startswith("jaxfuse calibrate:")]
    assert len(err) == 1 and "untrusted:" in err[0] and "not written" in err[0], err
    assert not out.exists()
    assert main(["calibrate", str(root), "--frame", "0", "--out", str(out),
                 "--write-untrusted", "--prior", "none"]) == 3
    captured = capsys.readouterr()
    assert out.is_file() and "wrote" in captured.err and "check prior" not in captured.out


def test_cli_prior_refuses_a_change_larger_than_expected(kitti_root, tmp_path, capsys):
    from jaxfuse.cli import main

    # the scan without its returns within 1 deg of straight ahead and behind: no seam
    # is left to measure the lidar's motion at, and the verdict says so
    scan = np.fromfile(kitti_root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    az = np.degrees(np.abs(np.arctan2(scan[:, 1], scan[:, 0])))
    root = _kitti_layout(kitti_root, tmp_path, scan=scan[(az > 1.0) & (az < 179.0)])
    out = tmp_path / "calib.txt"
    # the given calibration is 6 cm from the edge objective's answer on this frame
    assert main(["calibrate", str(root), "--frame", "0", "--out", str(out),
                 "--prior", "0.1,1"]) == 3
    captured = capsys.readouterr()
    err = captured.err
    assert "beyond the prior 0.1 deg / 1 cm" in err and not out.exists()
    assert "check motion: not measured: the sweep's seam of 1 of 1 frames" in captured.out
    with pytest.raises(SystemExit) as e:  # argparse: usage, then one error line
        main(["calibrate", str(root), "--frame", "0", "--out", str(out), "--prior", "1,x"])
    assert e.value.code == 2 and "expected DEG,CM" in capsys.readouterr().err

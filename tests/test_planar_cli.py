"""``jaxfuse correct`` end to end on the real KITTI frame, and on bad input; the
robust correction on real data with an injected disparity offset."""

import subprocess
import sys

import numpy as np
import pytest

from jaxfuse.cli import main


def test_correct_real_frame(kitti_root, tmp_path, capsys):
    out = tmp_path / "c.npz"
    assert main(["correct", str(kitti_root), "--frame", "000000", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "[1/1] frame 000000" in err and "not corrected" not in err
    with np.load(out) as z:
        assert z["frames"].tolist() == ["000000"]
        stereo, depth = z["depth_stereo"], z["depth"]
        assert stereo.shape == depth.shape == (1, 375, 1242) and depth.dtype == np.float32
        # NaN where the stereo was invalid, or where the correction put the pixel beyond
        # --max-depth (counted; on this clean frame none)
        lost = np.isfinite(stereo) & np.isnan(depth)
        assert z["beyond_range"].tolist() == [int(lost.sum())] == [0]
        np.testing.assert_array_equal(np.isnan(depth) & ~lost, np.isnan(stereo))
        assert z["coeffs"].shape == (1, 3) and z["status"].tolist() == [0]
        alpha, beta, gamma = z["coeffs"][0]
        # beyond the pairs' reach the correction is held (printed, stored)
        far = float(z["far_depth"][0])
        assert 10.0 < far < 80.0 and f"(held beyond {far:.1f} m)" in err
        # and a user can rebuild the corrected map from what the file holds
        x = (np.arange(1242) - 609.5593) / 721.5377
        d = stereo[0]
        rebuilt = d / (alpha + (beta + gamma * x * x) * np.minimum(d, far))
        ok = np.isfinite(depth[0])
        np.testing.assert_allclose(depth[0][ok], rebuilt[ok], rtol=1e-4)
        # clean stereo: a small correction (gamma: about 1 px of disparity at the border)
        assert abs(alpha - 1) < 0.05 and abs(beta) < 0.01 and abs(gamma) < 0.02


def test_correct_one_frame_of_a_raw_drive(data_root, tmp_path, capsys):
    """A raw drive's frame by its 10-digit id (or its number), as the object folder's: it
    was cut to 6 digits and looked for in calib/ ("calib file not found")."""
    from reference.kitti_drive import raw_drive

    drive = raw_drive(data_root, tmp_path, 2)
    for frame in ("0000000001", "1"):
        out = tmp_path / f"{frame}.npz"
        assert main(["correct", str(drive), "--frame", frame, "--out", str(out)]) == 0
        assert "[1/1] frame 0000000001: ring" in capsys.readouterr().err
        with np.load(out) as z:
            assert z["frames"].tolist() == ["0000000001"] and z["status"].tolist() == [0]
            assert np.isfinite(z["depth"]).mean() > 0.5
    assert main(["correct", str(drive), "--frame", "7", "--out", str(tmp_path / "x.npz")]) == 2
    assert "no frame 0000000007" in capsys.readouterr().err


def test_a_frame_the_correction_cannot_fit_says_so(kitti_root, tmp_path, capsys):
    """Black images: no stereo depth, no pairs. The stereo depth is written uncorrected
    with its status, and a warning line says the depth is not corrected (it said so only
    in the status)."""
    import cv2

    from _runs import kitti_frame

    root = kitti_frame(kitti_root, tmp_path / "kitti", ["calib", "velodyne"])
    for sub in ("image_2", "image_3"):
        (root / sub).mkdir()
        cv2.imwrite(str(root / sub / "000000.png"), np.zeros((375, 1242, 3), np.uint8))
    out = tmp_path / "c.npz"
    assert main(["correct", str(root), "--frame", "000000", "--out", str(out)]) == 0
    last = capsys.readouterr().err.splitlines()[-1]
    assert last == ("warning: the depth is not corrected, status TOO_FEW_PAIRS (fewer than "
                    "min_pairs scan/stereo pairs: depth returned uncorrected)")
    with np.load(out) as z:
        assert z["status"].tolist() == [1]
        np.testing.assert_array_equal(z["depth"], z["depth_stereo"])


def test_an_uncorrected_depth_holds_nothing_beyond_max_depth(kitti_root, tmp_path, capsys):
    """P3 with a 1,386 m baseline: stereo depths of up to 1.8e6 m, no pairs, and the
    uncorrected depth was written with them (``--max-depth`` held only corrected pixels)."""
    from _runs import kitti_frame

    root = kitti_frame(kitti_root, tmp_path / "kitti", ["image_2", "image_3", "velodyne"])
    (root / "calib").mkdir()
    lines = (kitti_root / "calib" / "000000.txt").read_text().splitlines()
    for i, line in enumerate(lines):
        if line.startswith("P3:"):
            values = line.split()[1:]
            values[3] = "-1e6"
            lines[i] = "P3: " + " ".join(values)
    (root / "calib" / "000000.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "c.NPZ"  # (refused for its capitals before, as upsample never did)
    assert main(["correct", str(root), "--frame", "000000", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "status TOO_FEW_PAIRS" in err, err
    with np.load(out) as z:
        depth, stereo = z["depth"], z["depth_stereo"]
    assert np.nanmax(stereo) > 1e5 and not (depth >= 1000.0).any()
    beyond = np.isfinite(stereo) & (stereo >= 1000.0)  # here every stereo pixel (>= 7.8 km)
    assert beyond.any() and np.isnan(depth[beyond]).all()
    np.testing.assert_array_equal(depth[~beyond], stereo[~beyond])
    assert f"{beyond.sum()} pixels put beyond 1000 m (NaN)" in err, err


def _truth(inp, max_depth=60.0):
    """Pixel rows, columns and depths of the full cloud's points in the image, 0.1-60 m."""
    h, w = inp.depth.shape
    z = inp.cloud_cam[:, 2]
    keep = (z > 0.1) & (z <= max_depth)
    uv = inp.cloud_cam[keep] @ inp.K.T
    u = np.rint(uv[:, 0] / uv[:, 2]).astype(int)
    v = np.rint(uv[:, 1] / uv[:, 2]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return v[inside], u[inside], z[keep][inside]


def test_robust_removes_injected_offset_on_real_frame(kitti_root):
    import jax

    from jaxfuse import PinholeCamera
    from jaxfuse.io import kitti_planar_inputs
    from jaxfuse.planar import correct_depth

    inp = kitti_planar_inputs(kitti_root, 0, right_shift_px=1.0)
    h, w = inp.depth.shape
    cam = PinholeCamera.from_matrix(inp.K, width=w, height=h)
    res = jax.jit(correct_depth)(inp.depth, cam, inp.scan_cam, np.ones(len(inp.scan_cam), bool))
    v, u, truth = _truth(inp)  # the full 64-beam cloud at the nearest pixel, 0-60 m

    def median_error(depth):
        d = depth[v, u]
        ok = np.isfinite(d)
        return np.median(np.abs(d[ok] - truth[ok]))

    before, after = median_error(inp.depth), median_error(np.asarray(res.depth))
    assert after < 0.5 * before
    # pixels lost only where the correction put them beyond range: counted, at most 1 %,
    # and only where the stereo itself put them far beyond the lidar's 60 m
    out = np.asarray(res.depth)
    lost = np.isfinite(inp.depth) & ~np.isfinite(out)
    assert int(res.beyond_range) == int(lost.sum()) <= 0.01 * np.isfinite(inp.depth).sum()
    assert not lost.any() or inp.depth[lost].min() > 60.0
    assert np.nanmax(out) < 1000.0


def test_a_ring_on_the_road_does_not_move_far_pixels_more_than_its_pairs(kitti_root):
    """Ring 31 (-7.8 deg) pairs lie almost all on the road at 11-14 m, whose stereo/lidar
    offset is not the rest of the image's. Extrapolated, the fit's slope took the clean
    frame's mean error to 1.31x the stereo's; held beyond the pairs' 95th-percentile depth
    (far_depth) it stays near the stereo's."""
    import jax

    from jaxfuse import PinholeCamera
    from jaxfuse.io import kitti_planar_inputs
    from jaxfuse.planar import correct_depth

    inp = kitti_planar_inputs(kitti_root, 0, scan_elevation=-7.8)
    h, w = inp.depth.shape
    cam = PinholeCamera.from_matrix(inp.K, width=w, height=h)
    res = jax.jit(correct_depth)(inp.depth, cam, inp.scan_cam, np.ones(len(inp.scan_cam), bool))
    v, u, truth = _truth(inp)

    def mean_error(depth):
        d = depth[v, u]
        ok = np.isfinite(d)
        return np.mean(np.abs(d[ok] - truth[ok]))

    assert 10.0 < float(res.model.far_depth) < 20.0  # the road band
    assert mean_error(np.asarray(res.depth)) < 1.1 * mean_error(inp.depth)  # measured 1.03x
    assert int(res.beyond_range) == 0


def test_a_low_ring_fits_the_scale_of_the_whole_cloud(kitti_root):
    """Ring 29 (-7.2 deg) sees the road at 12-13 m and a few returns at 3 m, where SGBM
    stops at the top of its search (127 px): such censored depths, kept, pulled the
    fitted scale to 1.04 and pushed far pixels out by 10-20 %. Invalid, the ring's scale
    is the full cloud's (0.99)."""
    import jax

    from jaxfuse import PinholeCamera
    from jaxfuse.io import kitti_planar_inputs
    from jaxfuse.planar import correct_depth

    inp = kitti_planar_inputs(kitti_root, 0)
    h, w = inp.depth.shape
    scan = inp.cloud_cam[inp.cloud_rings == 29]
    cam = PinholeCamera.from_matrix(inp.K, width=w, height=h)
    res = jax.jit(correct_depth)(inp.depth, cam, scan, np.ones(len(scan), bool))
    assert abs(float(res.model.coeffs[0]) - 0.99) < 0.02


def test_ring_selection(kitti_root):
    from jaxfuse.io import load_kitti_frame, ring_elevations, ring_nearest

    frame = load_kitti_frame(kitti_root, 0)
    xyz = frame.velodyne[:, :3]
    ids, elevations = ring_elevations(xyz, frame.rings)
    assert ids.tolist() == list(range(64)) and np.all(np.diff(elevations) < 0)  # 0 = top
    ring = ring_nearest(xyz, frame.rings, 0.0)
    assert ring == ids[np.argmin(np.abs(elevations))]
    sel = xyz[frame.rings == ring]
    elev = np.degrees(np.arctan2(sel[:, 2], np.hypot(sel[:, 0], sel[:, 1])))
    assert abs(np.median(elev)) < 0.3
    assert ring_nearest(xyz, frame.rings, -2.0) > ring
    for bad in (np.nan, np.inf, 91.0):  # NaN took ring 0 without a word
        with pytest.raises(ValueError, match="finite degrees within"):
            ring_nearest(xyz, frame.rings, bad)
    # the rings as a KITTI scan stores them (one run each) and shuffled: the same answer
    assert np.all(np.diff(frame.rings) >= 0)
    order = np.random.default_rng(0).permutation(len(xyz))
    shuffled = ring_elevations(xyz[order], frame.rings[order])
    np.testing.assert_array_equal(shuffled[0], ids)
    np.testing.assert_array_equal(shuffled[1], elevations)


@pytest.mark.parametrize("args,message", [
    (["/nonexistent/kitti", "--frame", "0"], "not found"),
    (["{root}", "--frame", "999999"], "not found"),
    (["{root}", "--frame", "0", "--bad-out"], "must end in .npz"),
])
def test_bad_input(tmp_path, args, message, capsys, request):
    root = tmp_path / "kitti"
    (root / "calib").mkdir(parents=True)
    out = tmp_path / ("c.txt" if "--bad-out" in args else "c.npz")
    argv = ["correct"] + [a.format(root=root) for a in args if a != "--bad-out"]
    assert main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_a_frame_without_its_right_image_names_what_correct_needs(shared_path, tmp_path,
                                                                   capsys):
    """The cropped left-only KITTI frame: one line saying the right camera is needed (it
    was "image not found" with the path alone), and nothing written."""
    root = shared_path("kitti/object_fov/testing", "cropped KITTI frame")
    out = tmp_path / "c.npz"
    assert main(["correct", str(root), "--frame", "000002", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "right image not found" in err[0] and \
        "stereo depth needs the right camera, image_3/" in err[0], err
    assert not out.exists()


def test_bad_method_is_argparse_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "jaxfuse.cli", "correct", str(tmp_path),
                           "--frame", "0", "--out", str(tmp_path / "c.npz"), "--method", "x"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr

"""The verdict's ``motion`` check: a scan recorded while its lidar moved, seen at the
sweep's seam (``calib.seam_gap``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from jaxfuse import calib, io
from jaxfuse.calib._pipeline import _motion_check as _check_and_notes


def _sweep(velocity=(0.0, 0.0), *, seam_deg=180.0, radius=12.0, rings=16, period=0.1,
           firings=1800, extra=0.01, keep=None):
    """A clockwise sweep (``period`` s, ``extra`` of a turn past the seam) inside a
    vertical cylinder of ``radius`` m, by a lidar moving at ``velocity`` m/s: the points
    where it stood when it fired (not deskewed), their rings and times."""
    n = int(firings * (1 + extra))
    t = np.arange(n) / firings * period
    az = np.radians(seam_deg) - 2 * np.pi * t / period
    points, ring, time = [], [], []
    for k, elev in enumerate(np.radians(np.linspace(-15, 15, rings))):
        c = np.stack([velocity[0] * t, velocity[1] * t], -1)  # the sensor at each firing
        d = np.stack([np.cos(az), np.sin(az)], -1)
        cd = np.sum(c * d, -1)
        s = -cd + np.sqrt(cd ** 2 - np.sum(c * c, -1) + radius ** 2)  # range in the plane
        points.append(np.stack([s * d[:, 0], s * d[:, 1], s * np.tan(elev)], -1))
        ring.append(np.full(n, k))
        time.append(t)
    points, ring, time = (np.concatenate(a) for a in (points, ring, time))
    if keep is not None:
        on = keep(np.arctan2(points[:, 1], points[:, 0]))
        points, ring, time = points[on], ring[on], time[on]
    return points, ring, time + 1.6e9  # epoch seconds, as OpenCalib's field holds them


def test_a_sweep_standing_still_closes_on_itself():
    gap, pairs = calib.seam_gap(*_sweep())
    assert abs(gap) < 1e-3 and pairs > 100


@pytest.mark.parametrize("speed", [1.0, 5.0])
def test_the_seam_shows_the_travel_along_its_direction(speed):
    # seam behind the sensor, driving forward: the surface behind recedes by v T
    gap, _ = calib.seam_gap(*_sweep((speed, 0.0)))
    assert gap == pytest.approx(speed * 0.1, rel=0.05)


def test_travel_across_the_seam_is_not_seen_and_no_overlap_is_unknown():
    gap, _ = calib.seam_gap(*_sweep((0.0, 5.0)))  # sideways at the seam: only azimuths move
    assert abs(gap) < 0.1 * 5.0 * 0.1  # under a tenth of the 50 cm travelled
    front = _sweep((5.0, 0.0), keep=lambda az: np.abs(az) < np.radians(40))  # cropped scan
    gap, pairs = calib.seam_gap(*front)
    assert np.isnan(gap) and pairs == 0


def _motion_check(frames, limit_cm):
    return _check_and_notes(frames, limit_cm)[0]


def _frame(points, ring, time):
    return calib.CalibFrame(points=points.astype(np.float32), image=np.zeros((4, 4, 3), np.uint8),
                            rings=ring, time=time)


def test_the_check_refuses_a_moving_sweep_and_is_absent_without_times():
    still, moving = _frame(*_sweep()), _frame(*_sweep((3.0, 0.0)))
    ok = _motion_check([still], 5.0)
    assert ok.passed and ok.name == "motion" and ok.value < 0.1
    bad = _motion_check([still, moving], 5.0)
    assert not bad.passed and bad.value == pytest.approx(30.0, rel=0.05)
    assert "moved during the sweep" in bad.message and "deskew" in bad.message
    assert _check_and_notes([dataclasses.replace(moving, time=None)], 5.0) == (None, ())
    assert calib.Checks().motion == 5.0


def test_a_seam_that_cannot_be_measured_is_said_not_passed():
    """A sweep cut 2 degrees short of where it began (one of the shared VLP-16 bag's four
    rotations) has no returns to pair at its seam: the check is absent from the verdict,
    and a line says it was not measured, beside a frame whose seam was."""
    short = _frame(*_sweep((3.0, 0.0), extra=-0.006))
    check, notes = _check_and_notes([short], 5.0)
    assert check is None and len(notes) == 1
    assert notes[0].startswith("motion: ") and "1 of 1 frames could not be measured" in notes[0]
    check, notes = _check_and_notes([_frame(*_sweep()), short], 5.0)
    assert check.passed and "1 of 2 frames" in notes[0]
    assert _check_and_notes([_frame(*_sweep())], 5.0)[1] == ()


def test_subset_keeps_the_times_with_their_points():
    frame = _frame(*_sweep())
    part = frame.subset(frame.rings % 2 == 0)
    assert len(part.time) == len(part.points) == len(part.rings)
    np.testing.assert_array_equal(part.time, frame.time[frame.rings % 2 == 0])


def test_opencalib_sample_stood_still_and_driving_it_is_seen(shared_path):
    frame = calib.from_opencalib(shared_path("opencalib/auto_calib", "OpenCalib sample"))[0]
    assert frame.time is not None and len(frame.time) == len(frame.points)
    gap, pairs = calib.seam_gap(frame.points, frame.rings, frame.time)
    assert abs(gap) < 0.01 and pairs >= 50  # 0.4 cm over 74 pairs
    assert _motion_check([frame], 5.0).passed
    # the same sweep from a lidar driving forward at 2 m/s, its points not deskewed
    before = np.median(frame.time) - frame.time
    moved = frame.points + (2.0 * before)[:, None] * np.array([1.0, 0.0, 0.0], np.float32)
    assert not _motion_check([dataclasses.replace(frame, points=moved)], 5.0).passed


@pytest.mark.parametrize("where", ["kitti/training/000000", "kitti/object_fov/testing/000002"])
def test_kitti_scans_stood_still_and_driving_them_is_seen(shared_path, where):
    """A KITTI scan's times come from its order (``io.sweep_time``): its seam lies
    straight ahead, inside the camera's view, so a scan cropped to that view shows it
    too. The shared frames close to 0.6 cm (full) and 1.1 cm (cropped)."""
    folder, fid = where.rsplit("/", 1)
    root = shared_path(folder, "KITTI frame")
    frame = calib.from_kitti(root, fid)[0]
    assert frame.time is not None and len(frame.time) == len(frame.points)
    gap, pairs = calib.seam_gap(frame.points, frame.rings, frame.time)
    assert abs(gap) < 0.02 and pairs >= 30
    assert _motion_check([frame], 5.0).passed
    # 16 of its 64 lasers still pair enough returns at the seam (9-12) to be measured
    thin = frame.rings % 4 == 0
    gap, pairs = calib.seam_gap(frame.points[thin], frame.rings[thin], frame.time[thin])
    assert abs(gap) < 0.03 and io.SEAM_MIN_PAIRS <= pairs < 20
    # driving forward at 1 m/s, not deskewed: the sweep's end fired 0.1 s after its start
    moved = frame.points - (1.0 * frame.time)[:, None] * np.array([1.0, 0.0, 0.0], np.float32)
    bad = _motion_check([dataclasses.replace(frame, points=moved)], 5.0)
    assert not bad.passed and bad.value == pytest.approx(10.0, abs=1.5)
    lidar_camera = io.load_lidar_camera(root, frame_id=fid)
    np.testing.assert_array_equal(lidar_camera.time, frame.time)


def test_a_kitti_scan_whose_sweep_began_behind_is_seen_too(shared_path):
    """A KITTI `.bin`'s order does not say which half of the turn fired first: driven
    with the sweep starting behind (the exposure halfway, facing forward), the scan still
    closes straight ahead, and ``io.sweep_time`` puts the seam behind, where it opens."""
    root = shared_path("kitti/training", "KITTI frame")
    frame = calib.from_kitti(root, "000000")[0]
    ahead = io.sweep_time(frame.points)
    behind = np.mod(ahead + 0.05, 0.1)
    assert abs(calib.seam_gap(frame.points, frame.rings, behind)[0]) < 0.01  # standing still
    moved = frame.points - (1.0 * (behind - 0.05))[:, None] * np.array([1.0, 0.0, 0.0],
                                                                      np.float32)
    assert abs(calib.seam_gap(moved, frame.rings, ahead)[0]) < 0.01  # ahead: blind to it
    time = io.sweep_time(moved, rings=frame.rings)
    np.testing.assert_allclose(time, np.mod(io.sweep_time(moved) + 0.05, 0.1))
    bad = _motion_check([dataclasses.replace(frame, points=moved, time=time)], 5.0)
    assert not bad.passed and bad.value == pytest.approx(10.0, abs=1.5)


def test_deskew_undoes_a_sensor_driving_and_turning():
    """World points seen by a sensor moving on an arc (5 m/s forward, 1 m/s left,
    0.5 rad/s of yaw), each from where it stood when it fired: deskewed to the pose at
    t = 0.03 s, they are the world as that pose saw it."""
    rng = np.random.default_rng(0)
    world = rng.uniform(-20, 20, (500, 3))
    t = rng.uniform(0.0, 0.1, 500)
    v, w, at = np.array([5.0, 1.0, 0.2]), 0.5, 0.03

    def pose(time):  # the sensor's yaw and position in the frame of its pose at `at`
        d = time - at
        a = w * d
        along, across = np.sin(a) / w, (1 - np.cos(a)) / w
        return a, np.stack([along * v[0] - across * v[1], across * v[0] + along * v[1],
                            d * v[2]], -1)

    a, c = pose(t)
    rel = world - c
    seen = np.stack([np.cos(a) * rel[:, 0] + np.sin(a) * rel[:, 1],
                     -np.sin(a) * rel[:, 0] + np.cos(a) * rel[:, 1], rel[:, 2]], -1)
    out = io.deskew(seen, t, velocity=v, yaw_rate=w, at=at)
    np.testing.assert_allclose(out, world, atol=1e-4)
    np.testing.assert_allclose(io.deskew(seen, t, velocity=v, yaw_rate=0.0, at=at)[:, 2],
                               world[:, 2], atol=1e-4)  # yaw leaves heights alone
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        io.deskew(seen[:, :2], t, velocity=v, at=at)
    with pytest.raises(ValueError, match="velocity must be 3"):
        io.deskew(seen, t, velocity=[5.0, 1.0], at=at)
    for kwargs in ({"yaw_rate": np.nan}, {"at": np.inf}):  # NaN points came back
        with pytest.raises(ValueError, match="yaw_rate, at and time must be finite"):
            io.deskew(seen, t, velocity=v, **{"at": at, **kwargs})


def test_a_kitti_scan_driven_then_deskewed_closes_again(shared_path):
    """The shared KITTI scan as a lidar driving at 10 m/s records it (the failure case
    of benchmarks/calib_failures.py): deskewed with that motion, its seam closes."""
    frame = calib.from_kitti(shared_path("kitti/training", "KITTI frame"), "000000")[0]
    moved = frame.points - (10.0 * frame.time)[:, None] * np.array([1.0, 0.0, 0.0], np.float32)
    assert abs(calib.seam_gap(moved, frame.rings, frame.time)[0]) > 0.9
    back = io.deskew(moved, frame.time, velocity=[10.0, 0.0, 0.0], at=0.0)
    np.testing.assert_allclose(back, frame.points, atol=1e-4)
    assert abs(calib.seam_gap(back, frame.rings, frame.time)[0]) < 0.01

"""One status convention: every top-level result has ``.status``, an int32 code of the
one :class:`jaxfuse.Status` type, with words from :func:`jaxfuse.status_message`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfuse
import jaxfuse.range_image as ri
from jaxfuse import PinholeCamera, Status, calib, planar, status_message
from jaxfuse.colorize import colorize

CAMERA = PinholeCamera(fx=100.0, fy=100.0, cx=32.0, cy=24.0, width=64, height=48)


def _codes() -> dict[str, int]:
    return {k: v for k, v in vars(Status).items() if k.isupper() and k[0] != "_"}


def test_codes_are_distinct_and_each_has_a_name_and_words():
    codes = _codes()
    assert len(set(codes.values())) == len(codes) and codes["OK"] == 0
    for name, value in codes.items():
        assert Status.name(value) == name
        assert not Status.message(value).startswith("unknown")
        assert status_message(np.int32(value)) == (
            "OK" if value == 0 else f"{name} ({Status.message(value)})")
    assert status_message(99) == "unknown status 99 (unknown status 99)"


def test_the_method_packages_share_the_one_type():
    assert planar.Status is calib.Status is jaxfuse.Status
    assert calib.status_message is jaxfuse.status_message
    np.testing.assert_array_equal(
        Status.refined(jnp.array([Status.OK, Status.MAX_STEPS, Status.SOLVER_FAILED,
                                  Status.TOO_FEW_POINTS])), [True, True, False, False])


def test_planar_result_status_is_the_models():
    depth = np.full((48, 64), 8.0, np.float32)
    x = np.linspace(-2.5, 2.5, 120, dtype=np.float32)
    scan = np.stack([x, np.zeros_like(x), np.full_like(x, 7.6)], axis=1)
    run = jax.jit(planar.correct_depth, static_argnames=("method",))
    res = run(depth, CAMERA, scan, np.ones(len(x), bool), method="robust")
    assert res.status.dtype == jnp.int32 and int(res.status) == int(res.model.status)
    assert bool(Status.corrects(res.status)), status_message(res.status)
    none = run(depth, CAMERA, scan, np.zeros(len(x), bool), method="robust")
    assert int(none.status) == Status.TOO_FEW_PAIRS


def test_calibration_result_status():
    points = jnp.asarray(np.zeros((10, 3), np.float32) + np.array([0, 0, -5.0], np.float32))
    data = calib.StereoData(points, jnp.ones(10, bool), jnp.zeros((48, 64), jnp.float32),
                            jnp.float32(40.0))
    res = calib.refine(np.eye(4, dtype=np.float32), [calib.Term(calib.stereo_residuals, data)],
                       CAMERA)
    assert res.status.dtype == jnp.int32 and int(res.status) == Status.TOO_FEW_POINTS


def _two_rings(n=64):
    az = np.linspace(np.pi, -np.pi, n, endpoint=False) - 0.5 * 2 * np.pi / n
    rings = [np.stack([10 * np.cos(az), 10 * np.sin(az), np.full(n, z)], 1) for z in (0.5, -0.5)]
    return (np.concatenate(rings).astype(np.float32),
            np.repeat(np.arange(2, dtype=np.int32), n))


@pytest.mark.parametrize("stage", ["from_points", "upsample"])
def test_range_image_status_per_frame(stage):
    points, ring = _two_rings()

    def image(valid):
        img = ri.from_points(points, ring=ring, valid=valid, rows=2, cols=64)
        return img if stage == "from_points" else ri.upsample(img, factor=2)

    valid = np.stack([np.ones(len(points), bool), np.zeros(len(points), bool)])
    batch = jax.jit(jax.vmap(image))(valid)
    np.testing.assert_array_equal(batch.status, [Status.OK, Status.NO_POINTS])
    assert batch.status.dtype == jnp.int32
    assert int(image(valid[0]).status) == Status.OK  # eager, one frame


def test_colorize_status():
    points = np.array([[0.0, 0.0, 5.0], [0.5, 0.2, 6.0]], np.float32)
    rgb = np.full((48, 64, 3), 128, np.uint8)
    seen = colorize(points, rgb, np.eye(4, dtype=np.float32), CAMERA)
    behind = jax.jit(colorize)(-points, rgb, np.eye(4, dtype=np.float32), CAMERA)
    assert int(seen.status) == Status.OK and int(behind.status) == Status.NO_POINTS

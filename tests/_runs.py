"""Helpers of the tests that run the commands: in this process, or in subprocesses they
interrupt and resume."""

from __future__ import annotations

import json
import time

import numpy as np


def run_cli(capture, *args):
    """The command run to its end in this process (its programs traced once per test
    worker, not once per run): its exit status and what it wrote to stderr during the
    call. ``capture``: pytest's ``capsys``, or ``capfd`` where libraries write to fd 2."""
    from jaxfuse.cli import main

    capture.readouterr()
    code = main([str(a) for a in args])
    return code, capture.readouterr().err


def kitti_frame(kitti_root, root, streams):
    """``root`` as a KITTI object folder holding the shared frame 000000 of ``streams``
    (``"image_2"``, ``"velodyne"``, ...) as symlinks; the tests write the other streams,
    damaged. Returns ``root``."""
    for sub in streams:
        (root / sub).mkdir(parents=True)
        name = next((kitti_root / sub).glob("000000.*")).name
        (root / sub / name).symlink_to(kitti_root / sub / name)
    return root


def finish(proc, timeout=240):
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def done_frames(out) -> dict:
    try:
        return json.loads((out / "manifest.json").read_text())["done"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return {}


def wait_for(out, proc, count, timeout=120):
    start = time.monotonic()
    while len(done_frames(out)) < count:
        if proc.poll() is not None:
            raise AssertionError("the run ended before it could be interrupted: "
                                 + proc.stderr.read()[-2000:])
        assert time.monotonic() - start < timeout, "the run made no progress"
        time.sleep(0.02)


def read_results(out) -> dict:
    """Every visible ``.npz`` of ``out`` by frame. Hidden ``.NAME.*`` files are the
    atomic writer's temporaries, which a killed run may leave (``pathlib``'s ``*``
    matches them too): the tests check those apart."""
    results = {}
    for path in sorted(p for p in out.glob("*.npz") if not p.name.startswith(".")):
        with np.load(path) as data:  # every visible file must be a complete archive
            results[path.stem] = {k: data[k] for k in data.files}
    return results

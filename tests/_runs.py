"""Helpers of the tests that run, interrupt and resume sequence commands in subprocesses."""

from __future__ import annotations

import errno
import json
import os
import time
from pathlib import Path

import numpy as np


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


class HeldFile:
    """``path`` (a link to an input file) replaced by a named pipe: the command reading it
    blocks there, midway through its run, until :meth:`release`; then the link is put
    back, for a resumed run."""

    def __init__(self, path: Path):
        self.path, self.target = path, path.resolve()
        path.unlink()
        os.mkfifo(path)

    def release(self, proc, timeout=60) -> None:
        """Hand the reader the file's bytes (if it still opens it before ``proc`` ends)."""
        deadline = time.monotonic() + timeout
        fd = None
        while fd is None and proc.poll() is None:
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as err:
                if err.errno != errno.ENXIO:  # ENXIO: no reader has it open yet
                    raise
                assert time.monotonic() < deadline, f"nothing read {self.path}"
                time.sleep(0.01)
        if fd is not None:
            os.set_blocking(fd, True)
            with os.fdopen(fd, "wb") as pipe:
                pipe.write(self.target.read_bytes())
        self.path.unlink()
        self.path.symlink_to(self.target)

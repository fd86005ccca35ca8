"""Resumable sequence runs: one result file per frame plus a manifest.

Each frame's result is written atomically (temporary file, then rename), and only
then recorded in ``manifest.json`` (also rewritten atomically). A run killed at any
moment therefore leaves finished frames listed, never a half-written result; on
resume a frame counts as done only if the manifest lists it *and* its file is
there with the recorded size. Anything else is computed again. Frames that could
not be computed are listed under ``failed`` with the reason, and retried on resume.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Hashable, Iterable, Sequence

import numpy as np

from .. import _atomic
from ._pipeline import pipeline

__all__ = ["RunFolder", "run_sequence"]

MANIFEST = "manifest.json"
_VERSION = 1


def _normalise(config: dict) -> dict:
    return json.loads(json.dumps(config, sort_keys=True, default=str))


class RunFolder:
    """An output folder holding one ``<key>.npz`` per finished frame.

    ``config`` (JSON-able: input path, options) is stored in the manifest; resuming
    with a different config is refused, so a folder never mixes results of two
    settings. Without ``resume`` a folder that already holds a run is refused too.
    """

    def __init__(self, folder, *, config: dict, resume: bool = False):
        self.folder = Path(folder)
        self.config = _normalise(config)
        manifest_path = self.folder / MANIFEST
        if self.folder.exists() and not self.folder.is_dir():
            raise ValueError(f"{self.folder} exists and is not a folder; choose another output")
        if manifest_path.exists():
            if not resume:
                raise ValueError(f"{self.folder} already holds a run ({MANIFEST}); pass --resume "
                                 "to continue it, or choose a new output folder")
            stored = json.loads(manifest_path.read_text())
            if stored.get("config") != self.config:
                changed = sorted(k for k in set(stored.get("config", {})) | set(self.config)
                                 if stored.get("config", {}).get(k) != self.config.get(k))
                raise ValueError(f"{self.folder} was written with other settings "
                                 f"(differs in: {', '.join(changed)}); resume with the same "
                                 "options or choose a new output folder")
            self._done = {k: v for k, v in stored.get("done", {}).items() if self._intact(v)}
            self.failed = dict(stored.get("failed", {}))
        elif self.folder.is_dir() and any(self.folder.iterdir()):
            raise ValueError(f"{self.folder} is not empty and holds no {MANIFEST}; "
                             "choose a new or empty output folder")
        else:
            self._done = {}
            self.failed: dict[str, str] = {}  # key -> why its host stage failed
        self._remove_stale_temporaries()
        self._write_manifest()

    def _intact(self, entry: dict) -> bool:
        path = self.folder / entry["file"]
        return path.is_file() and path.stat().st_size == entry["bytes"]

    def _remove_stale_temporaries(self) -> None:
        # _atomic writes ".<name>.<random><suffix>" beside the target; a killed run can
        # leave one behind. Only hidden files are ours to clean, results are not.
        for path in self.folder.glob(".*"):
            if path.is_file():
                path.unlink()

    def _write_manifest(self) -> None:
        _atomic.write_json(self.folder / MANIFEST, {"version": _VERSION, "config": self.config,
                                                    "done": self._done, "failed": self.failed})

    @staticmethod
    def _key(key: Hashable) -> str:
        name = str(key)
        if not name or "/" in name or name.startswith(".") or name == Path(MANIFEST).stem:
            raise ValueError(f"frame key {name!r} cannot be a file name; use e.g. '000042'")
        return name

    def path(self, key: Hashable) -> Path:
        """Where frame ``key``'s result is (or will be) stored."""
        return self.folder / f"{self._key(key)}.npz"

    def is_done(self, key: Hashable) -> bool:
        return self._key(key) in self._done

    def pending(self, keys: Iterable[Hashable]) -> list:
        """The keys whose result is not yet stored, in the given order."""
        return [k for k in keys if not self.is_done(k)]

    def save(self, results: dict, failed: dict | None = None) -> None:
        """Store ``{key: {name: array}}`` (one or more frames), then record them, with
        ``failed`` (``{key: reason}``) for frames that could not be computed. Failed
        frames stay pending: a resumed run tries them again."""
        for key, arrays in results.items():
            path = self.path(key)
            _atomic.write_npz(path, **{n: np.asarray(a) for n, a in arrays.items()})
            self._done[self._key(key)] = {"file": path.name, "bytes": path.stat().st_size,
                                          "time": round(time.time(), 3)}
            self.failed.pop(self._key(key), None)
        self.failed.update({self._key(k): str(why) for k, why in (failed or {}).items()})
        self._write_manifest()

    def load(self, key: Hashable) -> dict:
        """The stored arrays of frame ``key``."""
        if not self.is_done(key):
            raise FileNotFoundError(f"frame {key!r} has no stored result in {self.folder}")
        with np.load(self.path(key)) as data:
            return dict(data)


def run_sequence(run: RunFolder, keys: Sequence[Hashable], *, produce: Callable,
                 consume: Callable[[list], list], batch_size: int, workers: int = 2,
                 skip_failed: bool = False,
                 on_batch: Callable[[int, int], None] | None = None,
                 on_failure: Callable[[Hashable, str], None] | None = None) -> int:
    """Compute and store every frame of ``keys`` that ``run`` does not hold yet.

    ``produce(key)`` loads one frame on the host (threads, e.g. reading + OpenCV);
    ``consume(list_of_produced)`` is the batched JAX stage and returns one
    ``{name: array}`` per frame. Each batch is stored before the next is taken, so
    an interruption loses at most the batch in flight. ``on_batch(done, total)``
    is called after each stored batch (for a progress line).

    A ``produce`` error stops the run with a :class:`FrameError` naming the frame,
    unless ``skip_failed``: then the frame is recorded in ``run.failed`` (and passed
    to ``on_failure(key, reason)``), the other frames go on, and a later resumed
    run tries it again. Returns the number of frames computed in this call.
    """
    todo = run.pending(keys)
    total, done = len(keys), len(keys) - len(todo)

    def produce_keyed(key):
        try:
            return key, produce(key), None
        except Exception as err:
            if not skip_failed:
                raise
            return key, None, f"{type(err).__name__}: {err}"

    def consume_keyed(batch):
        good = [(k, frame) for k, frame, why in batch if why is None]
        failed = {k: why for k, _, why in batch if why is not None}
        results = consume([frame for _, frame in good]) if good else []
        if len(results) != len(good):
            raise ValueError(f"consume returned {len(results)} results for {len(good)} frames")
        return dict(zip((k for k, _ in good), results)), failed

    computed = 0
    for stored, failed in pipeline(produce_keyed, consume_keyed, todo, batch_size=batch_size,
                                   workers=workers):
        run.save(stored, failed)
        done += len(stored)
        computed += len(stored)
        for key, why in failed.items():
            if on_failure is not None:
                on_failure(key, why)
        if on_batch is not None:
            on_batch(done, total)
    return computed

"""Resumable sequence runs: one result file per frame plus a manifest.

Each frame's result is written atomically (temporary file, then rename), and only
then recorded in ``manifest.json`` (also rewritten atomically). A run killed at any
moment therefore leaves finished frames listed, never a half-written result; on
resume a frame counts as done only if the manifest lists it *and* its file is
there with the recorded size. Anything else is computed again. Frames that could
not be computed are listed under ``failed`` with the reason, and retried on resume.

Results are written by a small pool of writer threads (:class:`FrameWriter`), so
the JAX stage computes the next batch while the last one goes to disk; a bounded
number of frames waits for them, so memory stays bounded however long the run.
"""

from __future__ import annotations

import concurrent.futures
import json
import re
import threading
import time
from pathlib import Path
from typing import Callable, Hashable, Iterable, Iterator, Sequence

from .. import _atomic
from ._output import NpzOutput
from ._pipeline import pipeline

__all__ = ["FrameWriter", "RunFolder", "run_sequence"]

MANIFEST = "manifest.json"
_TEMPORARY = re.compile(r"\.(?P<target>.+)\.[a-z0-9_]{8}(?P<suffix>\.[A-Za-z0-9]+)")
_VERSION = 1
_END = object()  # a consume that returned fewer results than frames


def _normalise(config: dict) -> dict:
    return json.loads(json.dumps(config, sort_keys=True, default=str))


def _read_manifest(path: Path) -> dict:
    """A run's manifest as written by :class:`RunFolder`, or a one-line ``ValueError``
    (it is written atomically, so damage is someone else's edit)."""
    try:
        stored = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        stored = err
    ok = isinstance(stored, dict) and isinstance(stored.get("config", {}), dict) and all(
        isinstance(stored.get(k, {}), dict) for k in ("done", "failed"))
    ok = ok and all(isinstance(e, dict) and isinstance(e.get("file"), str)
                    and isinstance(e.get("bytes"), int) for e in stored.get("done", {}).values())
    if not ok:
        why = f" ({stored})" if isinstance(stored, Exception) else ""
        raise ValueError(f"{path}: not a manifest jaxfuse wrote{why}; restore it, or run "
                         "again into a new output folder")
    return stored


class RunFolder:
    """An output folder holding one result file per finished frame (``<key>.npz`` or,
    with ``output=PcdOutput()``, ``<key>.pcd``).

    ``config`` (JSON-able: input path, options) is stored in the manifest together with
    the output format; resuming with a different config or format is refused, so a
    folder never mixes results of two settings. Without ``resume`` a folder that
    already holds a run is refused too.

    Thread-safe: writer threads call :meth:`store` and :meth:`flush` while the main
    thread records failures. The manifest is rewritten by :meth:`flush`, at most every
    ``manifest_interval`` seconds (and then no more often than 20 times its own write
    time, so a manifest of many frames costs at most 5 % of a writer's time), and
    whenever ``force=True``; a flush that is not due yet is made when it falls due (a
    timer thread), so a stored frame is listed within that interval even when no other
    frame follows (a stalled input). A frame stored but not yet flushed counts as not
    done.
    """

    def __init__(self, folder, *, config: dict, resume: bool = False, output=None,
                 manifest_interval: float = 0.2):
        self.folder = Path(folder)
        self.output = NpzOutput() if output is None else output
        self.config = _normalise({**config, "output": self.output.describe()})
        self.manifest_interval = float(manifest_interval)
        self._lock = threading.Lock()  # guards _done, failed and the dirty flag
        self._manifest_lock = threading.Lock()  # one manifest write at a time, in order
        self._dirty = False
        self._last_flush = 0.0
        self._flush_cost = 0.0
        self._due: threading.Timer | None = None  # the flush put off until it is due
        manifest_path = self.folder / MANIFEST
        self._started_here = not manifest_path.exists()  # a new run, not a resumed one
        self._made_folder = not self.folder.exists()
        if self.folder.exists() and not self.folder.is_dir():
            raise ValueError(f"{self.folder} exists and is not a folder; choose another output")
        if manifest_path.exists():
            if not resume:
                raise ValueError(f"{self.folder} already holds a run ({MANIFEST}); pass --resume "
                                 "to continue it, or choose a new output folder")
            stored = _read_manifest(manifest_path)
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

    def discard_if_unused(self) -> bool:
        """Remove what a new run wrote if it holds no frame, done or failed (it stopped
        while starting: an error in its first batch, Ctrl-C while compiling): the
        manifest, and the folder if this run made it. The same command can then run
        again without ``--resume``. Returns whether anything was removed."""
        with self._lock:
            if not self._started_here or self._done or self.failed:
                return False
        with self._manifest_lock:
            (self.folder / MANIFEST).unlink(missing_ok=True)
        if self._made_folder and not any(self.folder.iterdir()):
            self.folder.rmdir()
        return True

    def _intact(self, entry: dict) -> bool:
        path = self.folder / entry["file"]
        return path.is_file() and path.stat().st_size == entry["bytes"]

    def _remove_stale_temporaries(self) -> None:
        # _atomic writes ".<name>.<8 random characters><suffix>" beside its target; a
        # killed run can leave one behind. Only those are ours to clean: a user's own
        # hidden files in the folder are not.
        for path in self.folder.glob(".*"):
            m = _TEMPORARY.fullmatch(path.name)
            if m and m["target"].endswith(m["suffix"]) and path.is_file():
                path.unlink()

    def _write_manifest(self) -> None:
        with self._manifest_lock:
            with self._lock:
                text = json.dumps({"version": _VERSION, "config": self.config,
                                   "done": self._done, "failed": self.failed},
                                  indent=2, sort_keys=True) + "\n"
                self._dirty = False
            start = time.perf_counter()
            _atomic.write_text(self.folder / MANIFEST, text)
            self._flush_cost = time.perf_counter() - start
            self._last_flush = time.monotonic()

    @staticmethod
    def _key(key: Hashable) -> str:
        name = str(key)
        if not name or "/" in name or name.startswith("."):  # (a result is never .json)
            raise ValueError(f"frame key {name!r} cannot be a file name; use e.g. '000042'")
        return name

    def path(self, key: Hashable) -> Path:
        """Where frame ``key``'s result is (or will be) stored."""
        return self.folder / f"{self._key(key)}{self.output.suffix}"

    def is_done(self, key: Hashable) -> bool:
        with self._lock:
            return self._key(key) in self._done

    def pending(self, keys: Iterable[Hashable]) -> list:
        """The keys whose result is not yet stored, in the given order."""
        with self._lock:
            return [k for k in keys if self._key(k) not in self._done]

    def store(self, key: Hashable, arrays: dict) -> None:
        """Write frame ``key``'s result (``{name: array}``) atomically and record it as
        done at the next :meth:`flush` (any thread)."""
        path = self.path(key)
        self.output.write(path, arrays)
        entry = {"file": path.name, "bytes": path.stat().st_size,
                 "time": round(time.time(), 3)}
        with self._lock:
            self._done[self._key(key)] = entry
            self.failed.pop(self._key(key), None)
            self._dirty = True

    def record_failed(self, failed: dict) -> None:
        """Record ``{key: reason}`` for frames that could not be computed (they stay
        pending: a resumed run tries them again); written at the next :meth:`flush`."""
        if not failed:
            return
        with self._lock:
            self.failed.update({self._key(k): str(why) for k, why in failed.items()})
            self._dirty = True

    def flush(self, *, force: bool = False) -> None:
        """Rewrite the manifest if anything changed and it is due (or ``force``)."""
        wait = max(self.manifest_interval, 20.0 * self._flush_cost)
        left = wait - (time.monotonic() - self._last_flush)
        if self._dirty and (force or left <= 0):
            self._write_manifest()
        elif self._dirty:
            with self._lock:
                if self._due is None:
                    self._due = threading.Timer(left, self._flush_when_due)
                    self._due.daemon = True
                    self._due.start()

    def _flush_when_due(self) -> None:
        with self._lock:
            self._due = None
        self.flush()

    def save(self, results: dict, failed: dict | None = None) -> None:
        """Store ``{key: {name: array}}`` (one or more frames) and ``failed``
        (``{key: reason}``), then rewrite the manifest."""
        for key, arrays in results.items():
            self.store(key, arrays)
        self.record_failed(failed or {})
        self.flush(force=True)

    def load(self, key: Hashable) -> dict:
        """The stored arrays of frame ``key``."""
        if not self.is_done(key):
            raise FileNotFoundError(f"frame {key!r} has no stored result in {self.folder}")
        return self.output.read(self.path(key))


class FrameWriter:
    """Store results into a :class:`RunFolder` from ``threads`` writer threads.

    :meth:`submit` hands one frame's result over and returns at once, unless
    ``max_pending`` frames (default ``threads + 1``) are already queued or being
    written: then it waits for a slot, so memory stays bounded (with ``2 * threads``,
    frames queued while the host was busy raised a 500-frame upsampling run's peak by
    10-15 %, at no gain in speed: ``benchmarks/range_speed.md``). ``finish(result)``,
    when given, turns a result into the ``{name: array}`` to store, in the writer
    thread (host work after the JAX stage, e.g. dropping masked points); the result is
    let go of once finished, so a frame being written holds only what is stored. The first
    error of a writer is raised by the next :meth:`submit` or by :meth:`close`.
    ``waited`` counts the seconds :meth:`submit` and :meth:`close` spent waiting.
    """

    def __init__(self, run: RunFolder, *, threads: int = 2, max_pending: int | None = None,
                 finish: Callable | None = None):
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        max_pending = threads + 1 if max_pending is None else int(max_pending)
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.run, self.finish = run, finish
        self.written, self.waited = 0, 0.0
        self._slots = threading.Semaphore(max_pending)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=threads,
                                                           thread_name_prefix="jaxfuse-writer")
        self._errors: list[BaseException] = []
        self._count = threading.Lock()

    def _write(self, key, handed: list) -> None:
        try:
            arrays = handed.pop()  # the only reference: what finish drops is freed at once
            if self.finish is not None:
                arrays = self.finish(arrays)
            self.run.store(key, arrays)
            self.run.flush()
        except BaseException as err:
            self._errors.append(err)
        else:
            with self._count:
                self.written += 1
        finally:
            self._slots.release()

    def _raise_first_error(self) -> None:
        if self._errors:
            raise self._errors[0]

    def submit(self, key: Hashable, result) -> None:
        """Queue frame ``key``'s result for writing (waits while the queue is full)."""
        self._raise_first_error()
        start = time.perf_counter()
        self._slots.acquire()
        self.waited += time.perf_counter() - start
        try:
            self._pool.submit(self._write, key, [result])
        except BaseException:
            self._slots.release()
            raise

    def close(self, *, raise_errors: bool = True) -> None:
        """Wait until every frame handed over is written (also on an interrupted run:
        at most ``max_pending`` frames), then rewrite the manifest."""
        start = time.perf_counter()
        try:
            self._pool.shutdown(wait=True)
        finally:
            self.waited += time.perf_counter() - start
            self.run.flush(force=True)
        if raise_errors:
            self._raise_first_error()


def run_sequence(run: RunFolder, keys: Sequence[Hashable], *, produce: Callable,
                 consume: Callable[[list], list], batch_size: int, workers: int = 2,
                 writers: int = 2, finish: Callable | None = None,
                 skip_failed: bool = False,
                 on_batch: Callable[[int, int], None] | None = None,
                 on_failure: Callable[[Hashable, str], None] | None = None,
                 timings: dict | None = None) -> int:
    """Compute and store every frame of ``keys`` that ``run`` does not hold yet.

    ``produce(key)`` loads one frame on the host (``workers`` threads, e.g. reading +
    OpenCV); ``consume(list_of_produced)`` is the batched JAX stage, in this thread,
    and returns one result per frame; ``finish(result)`` (default: the result itself)
    makes the ``{name: array}`` to store, in one of ``writers`` writer threads
    (:class:`FrameWriter`), which write while the next batch is computed. At most
    ``writers + 1`` frames wait for them. ``consume`` may return its results lazily (a
    generator): each is then handed to the writers as soon as it is computed, so a
    batch's outputs need not all be held at once. Ctrl-C (or any error) loses only the batch
    being computed: the frames handed to the writers are written and listed before it
    propagates (a new run stopped before it holds any frame leaves no manifest behind:
    :meth:`RunFolder.discard_if_unused`). A kill (SIGKILL) loses also the frames being
    written and those written in the last ``run.manifest_interval`` seconds (listed
    only once the manifest is rewritten; a resumed run computes them again), never a
    listed frame. ``on_batch(done, total)`` is called after each batch is handed to the
    writers (for a progress line).

    A ``produce`` error stops the run with a :class:`FrameError` naming the frame,
    unless ``skip_failed``: then the frame is recorded in ``run.failed`` (and passed
    to ``on_failure(key, reason)``), the other frames go on, and a later resumed
    run tries it again. A writer's error (a full disk) stops the run. Returns the
    number of frames stored in this call. ``timings``, when given, receives the
    seconds this thread spent ``waiting for frames`` (the loaders), in ``consume``
    (``jax stage``), ``waiting for writers`` (a full queue, and the last writes) and
    in ``total``, and the ``first batch`` (seconds from the start to its end, which
    compiles the JAX stage) with its number of frames (``first batch frames``).
    """
    todo = run.pending(keys)
    total, done = len(keys), len(keys) - len(todo)
    spent = {"waiting for frames": 0.0, "jax stage": 0.0, "waiting for writers": 0.0,
             "total": 0.0}
    started = time.perf_counter()

    def produce_keyed(key):
        try:
            return key, produce(key), None
        except Exception as err:
            if not skip_failed:
                raise
            return key, None, f"{type(err).__name__}: {err}"

    def consume_keyed(batch):
        start = time.perf_counter()
        good = [(k, frame) for k, frame, why in batch if why is None]
        failed = {k: why for k, _, why in batch if why is not None}
        results = iter(consume([frame for _, frame in good]) if good else ())
        spent["jax stage"] += time.perf_counter() - start
        return [k for k, _ in good], results, failed

    writer = FrameWriter(run, threads=writers, finish=finish)
    try:
        for good, results, failed in pipeline(produce_keyed, consume_keyed, todo,
                                              batch_size=batch_size, workers=workers):
            for key, result in _computed(good, results, spent):
                writer.submit(key, result)
                del result  # (not held while the next frame is computed)
            if good and "first batch" not in spent:  # compiles the JAX stage
                spent["first batch"] = time.perf_counter() - started
                spent["first batch frames"] = len(good)
            run.record_failed(failed)
            done += len(good)
            for key, why in failed.items():
                if on_failure is not None:
                    on_failure(key, why)
            if on_batch is not None:
                on_batch(done, total)
    except BaseException:
        writer.close(raise_errors=False)  # the frames computed are still stored
        run.discard_if_unused()
        raise
    writer.close()
    spent["waiting for writers"] = writer.waited
    spent["total"] = time.perf_counter() - started
    spent["waiting for frames"] = max(0.0, spent["total"] - spent["jax stage"]
                                      - writer.waited)
    if timings is not None:
        timings.update(spent)
    return writer.written


def _computed(keys: list, results: Iterator, spent: dict) -> Iterator:
    """``(key, result)`` for each of ``keys`` as ``results`` computes it, the time taken
    added to ``spent["jax stage"]``; refuses a count of results other than of keys."""
    for i, key in enumerate(keys + [None]):
        start = time.perf_counter()
        result = next(results, _END)
        spent["jax stage"] += time.perf_counter() - start
        if (result is _END) != (key is None):
            got = i if result is _END else f"more than {len(keys)}"
            raise ValueError(f"consume returned {got} results for {len(keys)} frames")
        if key is not None:
            yield key, result
            del result

"""Resumable runs: kill a real sequence command midway, resume, compare with an
uninterrupted run. Plus the RunFolder rules (refusals, damaged files, temporaries)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from _runs import done_frames, finish, read_results, wait_for
from jaxfuse.batch import RunFolder

REPO = Path(__file__).resolve().parent.parent
WORKER = REPO / "tests" / "_resume_worker.py"
FRAMES = 24


def _start(out, *extra):
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    return subprocess.Popen([sys.executable, str(WORKER), str(out), "--frames", str(FRAMES),
                             "--batch-size", "4", "--devices", "2",
                             *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference") / "run"
    code, err = finish(_start(out))
    assert code == 0, err[-2000:]
    results = read_results(out)
    assert sorted(results) == [f"{i:06d}" for i in range(FRAMES)]
    return results


def _assert_same(results, reference):
    assert sorted(results) == sorted(reference)
    for key, arrays in reference.items():
        for name, value in arrays.items():
            np.testing.assert_array_equal(results[key][name], value, err_msg=f"{key}/{name}")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_interrupted_run_resumes_without_loss(tmp_path, reference, sig):
    out = tmp_path / "run"
    proc = _start(out, "--hold-from", "12")  # frames 12.. wait for the file "release"
    wait_for(out, proc, 8)
    proc.send_signal(sig)
    time.sleep(0.2)  # the interrupt is raised first; then Ctrl-C waits for the loaders
    (tmp_path / "release").touch()
    code, err = finish(proc)
    assert code == (-signal.SIGKILL if sig == signal.SIGKILL else 130), err[-2000:]
    before = done_frames(out)
    assert 8 <= len(before) < FRAMES, "the run was not interrupted midway"
    read_results(out)  # no half-written visible file
    if sig == signal.SIGINT:  # Ctrl-C cleans its temporaries itself
        assert not [p.name for p in out.glob(".*")]
    stamps = {k: (out / v["file"]).stat().st_mtime_ns for k, v in before.items()}

    code, err = finish(_start(out, "--resume"))
    assert code == 0, err[-2000:]
    assert f"({len(before)} already done, resuming)" in err
    assert "frame/s" not in err and "\r" not in err  # stderr is a pipe: no progress bar
    after = done_frames(out)
    assert len(after) == FRAMES
    for key, stamp in stamps.items():  # finished frames were kept, not recomputed
        assert (out / after[key]["file"]).stat().st_mtime_ns == stamp
    assert not [p.name for p in out.glob(".*")]
    _assert_same(read_results(out), reference)


def test_killed_while_the_writer_pool_is_busy(tmp_path, reference):
    """SIGKILL while both writer threads hold a result in a temporary file (a slow disk)
    and more wait in their queue: every frame the manifest lists is whole (its file
    there, with the recorded size), no half-written file is visible, and a resumed run
    cleans the temporaries and ends equal to an uninterrupted one."""
    out = tmp_path / "run"
    proc = _start(out, "--writers", "2", "--slow-writes", "0.25")
    wait_for(out, proc, 4)
    deadline = time.monotonic() + 30
    while len(list(out.glob(".*.npz"))) < 2:  # both writers inside a file
        assert proc.poll() is None and time.monotonic() < deadline, "the writers never overlapped"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    code, _ = finish(proc)
    assert code == -signal.SIGKILL
    left = [p.name for p in out.glob(".*")]
    assert left, "the kill found no writer mid-file"
    before = done_frames(out)
    assert 4 <= len(before) < FRAMES, "the run was not interrupted midway"
    for key, entry in before.items():
        assert (out / entry["file"]).stat().st_size == entry["bytes"], key
    read_results(out)  # every visible .npz is a whole archive
    code, err = finish(_start(out, "--resume", "--writers", "2"))
    assert code == 0, err[-2000:]
    assert not list(out.glob(".*"))
    _assert_same(read_results(out), reference)


class _Terminal:
    """A stream that says it is a terminal."""

    def __init__(self):
        self.text = ""

    def write(self, text):
        self.text += text

    def flush(self):
        pass

    def isatty(self):
        return True


def test_progress_bar_rate_and_eta_count_only_this_runs_frames(monkeypatch):
    """On a terminal, tqdm's bar shows done/total, frames/s and the ETA; after a resume
    the rate counts only frames computed in this process: 4 done before, 3 more in
    1 s -> 3 frames/s and 1 s left for the last 3, not 7 frames/s."""
    import io

    import tqdm.std

    from jaxfuse.cli._progress import Progress

    clock = [100.0]
    monkeypatch.setattr(tqdm.std, "time", lambda: clock[0])
    terminal = _Terminal()
    progress = Progress(label="upsample", stream=terminal, interval=0)
    progress.start(4, 10)
    assert terminal.text.startswith("upsample: 6 of 10 to compute (4 already done, resuming)\n")
    clock[0] += 1.0
    progress.update(7, 10)
    assert " 7/10 [00:01<00:01,  3.00frame/s]" in terminal.text, terminal.text
    clock[0] += 1.0
    progress.update(10, 10)
    assert "10/10 [00:02<00:00,  3.00frame/s]" in terminal.text
    piped = io.StringIO()  # not a terminal: the start line only
    progress = Progress(label="upsample", stream=piped, interval=0)
    progress.start(4, 10)
    progress.update(7, 10)
    progress.update(10, 10)
    assert piped.getvalue() == "upsample: 6 of 10 to compute (4 already done, resuming)\n"


def test_progress_bar_on_a_real_terminal(tmp_path):
    """The worker's stderr on a pseudo-terminal (one that reports no size, as some CI
    consoles do): tqdm's bar is drawn there, ending at 24/24 with its rate; on a pipe
    (the tests above) it is not."""
    import pty
    import re

    master, slave = pty.openpty()
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.Popen([sys.executable, str(WORKER), str(tmp_path / "run"), "--frames",
                             str(FRAMES), "--batch-size", "4"], env=env,
                            stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # EIO: the worker closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=120) == 0
    text = b"".join(chunks).decode(errors="replace")
    assert re.search(r"frames: 100%.*24/24 \[\d\d:\d\d<00:00, +[\d.]+frame/s\]", text), text


def test_without_resume_an_existing_run_is_refused(tmp_path, reference):
    out = tmp_path / "run"
    RunFolder(out, config={"frames": FRAMES, "batch_size": 4})
    code, err = finish(_start(out))
    assert code != 0 and "pass --resume" in err


# --- RunFolder rules, in process ---------------------------------------------------------

def test_resume_with_other_settings_is_refused(tmp_path):
    RunFolder(tmp_path / "r", config={"method": "robust", "batch": 4})
    with pytest.raises(ValueError, match=r"other settings \(differs in: method\)"):
        RunFolder(tmp_path / "r", config={"method": "paper", "batch": 4}, resume=True)


def test_a_damaged_manifest_is_one_line(tmp_path):
    """Edited by hand or by another tool: JSON that is not a manifest gave AttributeError,
    KeyError and TypeError tracebacks on resume."""
    config = {"method": "robust"}
    RunFolder(tmp_path / "r", config=config)
    path = tmp_path / "r" / "manifest.json"
    good = json.loads(path.read_text())
    for text in ("{bad", "[]", json.dumps({**good, "done": []}),
                 json.dumps({**good, "done": {"000000": 3}}),
                 json.dumps({**good, "done": {"000000": {"bytes": 3}}}),
                 json.dumps({**good, "failed": [["a", "b"]]}),
                 json.dumps({**good, "config": None})):
        path.write_text(text)
        with pytest.raises(ValueError) as e:
            RunFolder(tmp_path / "r", config=config, resume=True)
        assert "manifest.json: not a manifest jaxfuse wrote" in str(e.value)
        assert "\n" not in str(e.value)
    path.write_text(json.dumps(good))
    RunFolder(tmp_path / "r", config=config, resume=True)


def test_non_empty_folder_without_manifest_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty and holds no manifest.json"):
        RunFolder(tmp_path, config={})


def test_a_flush_not_due_is_made_when_it_falls_due(tmp_path):
    """A frame stored just after a manifest write is not listed at once (the interval
    bounds the rewrites), but is listed once the interval has passed, although nothing
    else is stored or flushed: a run whose input stalls loses no listed frame to a kill."""
    import json

    run = RunFolder(tmp_path, config={}, manifest_interval=1.0)  # not due for a second
    run.store("000000", {"x": np.arange(3)})
    run.flush()
    listed = lambda: json.loads((tmp_path / "manifest.json").read_text())["done"]  # noqa: E731
    assert listed() == {}
    deadline = time.monotonic() + 10
    while not listed():
        assert time.monotonic() < deadline, "the put-off flush was never made"
        time.sleep(0.02)
    assert list(listed()) == ["000000"]


def test_damaged_or_unrecorded_results_are_recomputed(tmp_path):
    run = RunFolder(tmp_path, config={"a": 1})
    run.save({"000000": {"x": np.arange(5)}, "000001": {"x": np.arange(6)}})
    (tmp_path / "000001.npz").write_bytes(b"trunc")  # damaged after the fact
    (tmp_path / "000002.npz").write_bytes(b"never recorded")
    (tmp_path / ".000003.npz.abc1_3de.npz").write_bytes(b"temporary of a killed run")
    (tmp_path / ".my_notes.txt").write_text("the user's, not ours")  # resume deleted it
    (tmp_path / ".000004.npz.txt").write_text("not our pattern either")
    again = RunFolder(tmp_path, config={"a": 1}, resume=True)
    assert again.pending(["000000", "000001", "000002", "000003"]) == \
        ["000001", "000002", "000003"]
    np.testing.assert_array_equal(again.load("000000")["x"], np.arange(5))
    assert sorted(p.name for p in tmp_path.glob(".*")) == [".000004.npz.txt", ".my_notes.txt"]
    with pytest.raises(FileNotFoundError, match="000001"):
        again.load("000001")


@pytest.mark.parametrize("key", ["", "a/b", ".hidden"])
def test_bad_frame_keys(tmp_path, key):
    with pytest.raises(ValueError, match="cannot be a file name"):
        RunFolder(tmp_path, config={}).path(key)


def test_a_frame_named_manifest_is_a_frame(tmp_path):
    """A scan file manifest.bin stopped a whole folder run; its result is manifest.npz,
    which the manifest (manifest.json) does not collide with."""
    run = RunFolder(tmp_path, config={})
    run.save({"manifest": {"x": np.arange(3)}})
    again = RunFolder(tmp_path, config={}, resume=True)
    assert again.is_done("manifest")
    np.testing.assert_array_equal(again.load("manifest")["x"], np.arange(3))


def test_failed_frames_are_skipped_recorded_and_retried(tmp_path):
    from jaxfuse.batch import FrameError, run_sequence

    broken = {"000002"}

    def produce(key):
        if key in broken:
            raise OSError(f"cannot read {key}.png")
        return np.full(3, int(key), np.float32)

    def consume(frames):
        return [{"x": f * 2} for f in frames]

    keys = [f"{i:06d}" for i in range(5)]
    run = RunFolder(tmp_path, config={})
    with pytest.raises(FrameError, match=r"frame 2 .*cannot read 000002.png"):
        run_sequence(run, keys, produce=produce, consume=consume, batch_size=2)
    reported = []
    computed = run_sequence(run, keys, produce=produce, consume=consume, batch_size=2,
                            skip_failed=True, on_failure=lambda k, why: reported.append(k))
    assert run.pending(keys) == ["000002"] and reported == ["000002"]
    assert "OSError: cannot read 000002.png" in RunFolder(tmp_path, config={}, resume=True
                                                          ).failed["000002"]
    assert computed == 2  # frames 3, 4: frames 0, 1 were stored before the first run stopped
    broken.clear()
    again = RunFolder(tmp_path, config={}, resume=True)
    assert run_sequence(again, keys, produce=produce, consume=consume, batch_size=2) == 1
    assert again.failed == {} and again.pending(keys) == []
    np.testing.assert_array_equal(again.load("000002")["x"], [4, 4, 4])


def test_a_run_stopped_before_its_first_frame_leaves_nothing_behind(tmp_path):
    """An error in the first batch (or Ctrl-C while compiling) used to leave a manifest of
    no frames, so the same command, run again, was refused ("pass --resume"). A folder
    the run did not make stays; a run that holds frames, and a resumed one, keep theirs."""
    from jaxfuse.batch import run_sequence

    def broken(frames):
        raise RuntimeError("out of memory")

    keys = ["000000", "000001"]
    (tmp_path / "kept").mkdir()
    for out, made in ((tmp_path / "new", True), (tmp_path / "kept", False)):
        with pytest.raises(RuntimeError, match="out of memory"):
            run_sequence(RunFolder(out, config={}), keys, produce=lambda k: np.zeros(2),
                         consume=broken, batch_size=2)
        assert out.exists() != made and not (out / "manifest.json").exists()
        assert run_sequence(RunFolder(out, config={}), keys[:1], produce=lambda k: np.zeros(2),
                            consume=lambda frames: [{"x": f} for f in frames], batch_size=2) == 1
        with pytest.raises(RuntimeError, match="out of memory"):  # frame 000001 on resume
            run_sequence(RunFolder(out, config={}, resume=True), keys,
                         produce=lambda k: np.zeros(2), consume=broken, batch_size=2)
        assert RunFolder(out, config={}, resume=True).is_done("000000")
    failed = RunFolder(tmp_path / "failed", config={})
    with pytest.raises(RuntimeError):  # a frame recorded as failed is worth keeping
        run_sequence(failed, ["a1", "a2", "a3"], produce=lambda k: 1 / 0 if k == "a1" else k,
                     consume=broken, batch_size=1, skip_failed=True, workers=1)
    assert RunFolder(tmp_path / "failed", config={}, resume=True).failed


# --- the writer pool, in process ---------------------------------------------------------

def test_writer_queue_bounds_the_frames_held(tmp_path):
    """With the writers stalled, submit returns at once for threads + 1 frames and then
    waits for a slot: at most that many results are held, however fast they come."""
    import threading

    from jaxfuse.batch import FrameWriter

    release = threading.Event()
    held = []

    def finish(result):
        held.append(result)
        release.wait(10)
        return {"x": result}

    writer = FrameWriter(RunFolder(tmp_path, config={}), threads=2, finish=finish)
    submitted = []

    def feed():
        for i in range(6):
            writer.submit(f"{i:06d}", np.full(3, i))
            submitted.append(i)

    feeder = threading.Thread(target=feed)
    feeder.start()
    time.sleep(0.5)
    assert submitted == [0, 1, 2] and len(held) == 2  # 2 being written, 1 queued
    release.set()
    feeder.join(10)
    writer.close()
    assert submitted == list(range(6)) and writer.written == 6
    again = RunFolder(tmp_path, config={}, resume=True)
    assert again.pending([f"{i:06d}" for i in range(6)]) == []
    np.testing.assert_array_equal(again.load("000005")["x"], [5, 5, 5])


def test_a_frame_being_written_no_longer_holds_its_result(tmp_path):
    """What ``finish`` drops (the JAX stage's full-size outputs) is freed before the
    frame is stored, not once its file is written."""
    import weakref

    from jaxfuse.batch import FrameWriter

    class Result:  # a stand-in for the JAX stage's outputs (weakly referable)
        def __init__(self, i):
            self.points = np.full(3, i)

    finished, alive_while_stored, submitted = [], [], threading.Event()

    class Run(RunFolder):
        def store(self, key, arrays):
            alive_while_stored.append(finished[-1]() is not None)
            super().store(key, arrays)

    def finish(result):
        submitted.wait(10)  # (until submit has returned and let go of it too)
        finished.append(weakref.ref(result))
        return {"x": result.points}

    writer = FrameWriter(Run(tmp_path, config={}), threads=1, max_pending=3, finish=finish)
    for i in range(3):
        writer.submit(f"{i:06d}", Result(i))
    submitted.set()
    writer.close()
    assert writer.written == 3 and alive_while_stored == [False] * 3
    np.testing.assert_array_equal(RunFolder(tmp_path, config={}, resume=True)
                                  .load("000002")["x"], [2, 2, 2])


def test_a_writer_error_stops_the_run_and_keeps_what_was_written(tmp_path):
    from jaxfuse.batch import run_sequence

    def finish(frame):
        if int(frame[0]) == 5:
            raise OSError(28, "No space left on device")
        return {"x": frame}

    keys = [f"{i:06d}" for i in range(12)]
    run = RunFolder(tmp_path, config={})
    with pytest.raises(OSError, match="No space left"):
        run_sequence(run, keys, produce=lambda k: np.full(2, int(k)), consume=list,
                     finish=finish, batch_size=2, writers=1)
    stored = RunFolder(tmp_path, config={}, resume=True)
    done = [k for k in keys if stored.is_done(k)]
    assert done[:5] == keys[:5] and "000005" not in done


def test_timings_say_which_stage_the_main_thread_waited_for(tmp_path):
    from jaxfuse.batch import run_sequence

    keys = [f"{i:06d}" for i in range(8)]

    def slow(seconds, fn):
        def run(x):
            time.sleep(seconds)
            return fn(x)
        return run

    stages = {"loaders": (0.05, 0.0, 0.0), "jax": (0.0, 0.05, 0.0), "writers": (0.0, 0.0, 0.1)}
    for name, (load, jax_stage, write) in stages.items():
        timings = {}
        run = RunFolder(tmp_path / name, config={})
        run_sequence(run, keys, produce=slow(load, lambda k: np.zeros(1)),
                     consume=slow(jax_stage * 2, list), finish=slow(write, lambda f: {"x": f}),
                     batch_size=2, workers=1, writers=1, timings=timings)
        parts = ("waiting for frames", "jax stage", "waiting for writers")
        slowest = max(parts, key=timings.get)
        assert slowest == {"loaders": "waiting for frames", "jax": "jax stage",
                           "writers": "waiting for writers"}[name], (name, timings)
        assert abs(sum(timings[p] for p in parts) - timings["total"]) < 0.05


def test_pcd_output_and_the_format_in_the_manifest(tmp_path):
    from jaxfuse.batch import NpzOutput, PcdOutput

    points = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]], np.float32)
    run = RunFolder(tmp_path, config={"a": 1}, output=PcdOutput())
    run.save({"000000": {"points": points, "interpolated": np.array([True, False])}})
    assert (tmp_path / "000000.pcd").read_bytes().startswith(b"# .PCD v0.7")
    back = RunFolder(tmp_path, config={"a": 1}, output=PcdOutput(), resume=True).load("000000")
    np.testing.assert_array_equal(back["points"], points)
    np.testing.assert_array_equal(back["interpolated"], [1, 0])
    for other in (NpzOutput(), PcdOutput(compress=True)):
        with pytest.raises(ValueError, match=r"other settings \(differs in: output\)"):
            RunFolder(tmp_path, config={"a": 1}, output=other, resume=True)
    with pytest.raises(ValueError, match="a PCD output needs a 'points' array"):
        run.save({"000001": {"depth": np.zeros((2, 2))}})


def test_a_coloured_result_reads_back_the_same_from_ply_and_pcd(tmp_path):
    """A result's ``rgb`` ``(N, 3)`` uint8 is PLY's red green blue and PCD's packed
    ``rgb`` field, and each format gives the same arrays back."""
    from jaxfuse.batch import PcdOutput, PlyOutput

    rng = np.random.default_rng(3)
    result = {"points": rng.normal(size=(50, 3)).astype(np.float32),
              "rgb": rng.integers(0, 256, (50, 3)).astype(np.uint8),
              "intensity": rng.random(50).astype(np.float32)}
    for output in (PlyOutput(), PcdOutput()):
        RunFolder(tmp_path / output.suffix[1:], config={}, output=output).save({"0": result})
        back = RunFolder(tmp_path / output.suffix[1:], config={}, output=output,
                         resume=True).load("0")
        assert sorted(back) == ["intensity", "points", "rgb"], output
        for name, values in result.items():
            np.testing.assert_array_equal(back[name], values)
    with pytest.raises(ValueError, match="a PLY output needs rgb"):
        PlyOutput().write(tmp_path / "x.ply", {"points": result["points"]})


def test_npz_output_holds_what_numpy_savez_writes(tmp_path):
    import zipfile

    from jaxfuse.batch import NpzOutput

    rng = np.random.default_rng(2)
    arrays = {"points": rng.normal(size=(1000, 3)).astype(np.float32),
              "interpolated": rng.random(1000) > 0.5,
              "depth": np.asfortranarray(rng.normal(size=(4, 5))),  # stays Fortran-ordered
              "big_endian": np.arange(6, dtype=">i4").reshape(2, 3)[:, ::2],  # a view
              "none": np.zeros((0, 3), np.float32), "scalar": np.float64(2.5)}
    NpzOutput().write(tmp_path / "ours.npz", arrays)
    np.savez(tmp_path / "numpy.npz", **arrays)
    ours, ref = (zipfile.ZipFile(tmp_path / f) for f in ("ours.npz", "numpy.npz"))
    assert ours.namelist() == ref.namelist()
    for name in ref.namelist():  # every member byte for byte, CRCs checked on reading
        assert ours.read(name) == ref.read(name), name
    back = NpzOutput().read(tmp_path / "ours.npz")
    for name, array in arrays.items():
        np.testing.assert_array_equal(back[name], array)
        assert back[name].dtype == np.asarray(array).dtype
    with pytest.raises(ValueError, match="object arrays"):
        NpzOutput().write(tmp_path / "bad.npz", {"x": np.array([None, 1])})
    assert not (tmp_path / "bad.npz").exists()


def test_lazy_results_go_to_the_writers_before_the_batch_ends(tmp_path):
    from jaxfuse.batch import run_sequence

    written = {key: threading.Event() for key in "abcd"}

    def store(result):
        written[result["key"]].set()
        return {"x": np.zeros(1)}

    def consume(frames):  # frame i is computed only once frame i - 1 was handed over
        for i, key in enumerate(frames):
            assert i == 0 or written[frames[i - 1]].wait(timeout=10), "the batch was held"
            yield {"key": key}

    run = RunFolder(tmp_path, config={})
    assert run_sequence(run, list("abcd"), produce=lambda k: k, consume=consume,
                        finish=store, batch_size=4) == 4
    assert run.pending(list("abcd")) == []


@pytest.mark.parametrize("count, said", [(1, "returned 1 results for 2"),
                                         (3, "returned more than 2 results for 2")])
def test_a_lazy_consume_with_the_wrong_number_of_results(tmp_path, count, said):
    from jaxfuse.batch import run_sequence

    def consume(frames):
        yield from ({"x": np.zeros(1)} for _ in range(count))

    with pytest.raises(ValueError, match=said):
        run_sequence(RunFolder(tmp_path, config={}), ["a", "b"], produce=lambda k: k,
                     consume=consume, batch_size=2)

"""jaxfuse.batch: padding, chunked vmap, two-device sharding, the producer pipeline."""

from __future__ import annotations

import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfuse.batch import (FrameError, choose_capacity, map_chunked, pad_points, pipeline,
                           prefetch, sharded_map)

REPO = Path(__file__).resolve().parent.parent


# --- padding -----------------------------------------------------------------------------

def _scans(counts, k=3, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(n, k)).astype(np.float32) for n in counts]


def test_pad_points_values_and_masks():
    scans = _scans([5, 0, 9])
    values, mask, dropped = pad_points(scans, capacity=12, fill=-1.0)
    assert values.shape == (3, 12, 3) and mask.shape == (3, 12) and values.dtype == np.float32
    for t, scan in enumerate(scans):
        n = len(scan)
        np.testing.assert_array_equal(values[t, :n], scan)
        assert (values[t, n:] == -1.0).all()
        np.testing.assert_array_equal(mask[t], np.arange(12) < n)
    np.testing.assert_array_equal(dropped, 0)
    mixed = [scans[0], scans[2].astype(np.float64)]  # promoted, as the docstring says
    assert pad_points(mixed).values.dtype == np.float64
    assert pad_points(mixed, dtype=np.float32).values.dtype == np.float32


def test_capacity_chosen_once_rounded_up():
    assert choose_capacity([5, 300, 17], multiple=256) == 512
    assert choose_capacity([256], multiple=256) == 256
    assert pad_points(_scans([5, 300]), multiple=100).values.shape == (2, 300, 3)
    rings = [np.arange(n) for n in (4, 7)]  # (N,) fields pad the same way
    assert pad_points(rings, capacity=8).values.shape == (2, 8)


def test_capacity_overflow_raises_naming_the_frame():
    with pytest.raises(ValueError, match=r"frame 1 has 20 points, more than capacity 10"):
        pad_points(_scans([3, 20, 15]), capacity=10)


def test_truncate_keeps_first_rows_and_reports_count():
    scans = _scans([3, 20, 15])
    values, mask, dropped = pad_points(scans, capacity=10, overflow="truncate")
    np.testing.assert_array_equal(dropped, [0, 10, 5])
    np.testing.assert_array_equal(values[1], scans[1][:10])
    assert mask[1].all() and mask[0].sum() == 3


@pytest.mark.parametrize("bad, message", [
    ([], "no frames"),
    ([np.zeros((3, 3)), np.zeros((3, 2))], "frame 1 has shape"),
])
def test_pad_points_bad_input(bad, message):
    with pytest.raises(ValueError, match=message):
        pad_points(bad)


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


# --- chunked map -------------------------------------------------------------------------

def _kernel(frame, weights):
    """A small per-frame kernel with pytree input and output."""
    points, mask = frame["points"], frame["mask"]
    r = jnp.sqrt(jnp.sum(points**2, axis=-1)) * weights
    mean = jnp.sum(jnp.where(mask, r, 0.0)) / jnp.maximum(mask.sum(), 1)
    return {"mean": mean, "centred": jnp.where(mask, r - mean, 0.0)}, mask.sum()


@pytest.mark.parametrize("chunk_size", [1, 3, 7, 50])
def test_map_chunked_equals_vmap_and_loop(chunk_size):
    padded = pad_points(_scans([4, 9, 1, 6, 8, 3, 5]), capacity=10)
    frames = {"points": jnp.asarray(padded.values), "mask": jnp.asarray(padded.mask)}
    weights = jnp.linspace(0.5, 1.5, 7)
    chunked = jax.jit(lambda f, w: map_chunked(_kernel, f, w, chunk_size=chunk_size))(
        frames, weights)
    batched = jax.vmap(_kernel)(frames, weights)
    loop = [_kernel(jax.tree_util.tree_map(lambda x: x[t], frames), weights[t])
            for t in range(7)]
    loop = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *loop)
    for result in (batched, loop):  # reductions may reorder: float32 rounding only
        jax.tree_util.tree_map(_close, chunked, result)
    assert chunked[0]["centred"].shape == (7, 10)


def test_map_chunked_gradient_matches_vmap():
    padded = pad_points(_scans([4, 9, 6]), capacity=10)
    frames = {"points": jnp.asarray(padded.values), "mask": jnp.asarray(padded.mask)}

    def loss(w, mapper):
        out, _ = mapper(frames, w)
        return jnp.sum(out["mean"] ** 2)

    w = jnp.array([0.5, 1.0, 2.0])
    g_chunked = jax.grad(loss)(w, lambda f, w: map_chunked(_kernel, f, w, chunk_size=2))
    g_vmap = jax.grad(loss)(w, jax.vmap(_kernel))
    np.testing.assert_allclose(g_chunked, g_vmap, rtol=1e-6)
    assert np.isfinite(g_chunked).all()


def test_map_chunked_bad_input():
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        map_chunked(_kernel, {"points": jnp.zeros((2, 3, 3))}, jnp.ones(2), chunk_size=0)
    with pytest.raises(ValueError, match="same leading frame axis"):
        map_chunked(_kernel, {"points": jnp.zeros((2, 3, 3))}, jnp.ones(3), chunk_size=1)
    with pytest.raises(ValueError, match="no frames"):  # a ZeroDivisionError before
        map_chunked(_kernel, {"points": jnp.zeros((0, 3, 3))}, jnp.ones(0), chunk_size=1)
    with pytest.raises(ValueError, match="whole number of frames"):  # 2.5 was cut to 2
        map_chunked(_kernel, {"points": jnp.zeros((2, 3, 3))}, jnp.ones(2), chunk_size=2.5)


def test_sharded_map_accepts_loops_with_constant_carries():
    """A one-frame kernel may start a lax loop from a constant (the planar fit does);
    inside shard_map that must not be a 'varying manual axes' type error."""
    def kernel(x):
        return jax.lax.fori_loop(0, 3, lambda i, c: c + jnp.sum(x), jnp.zeros(()))

    x = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.testing.assert_allclose(sharded_map(kernel, chunk_size=2)(x), 3 * x.sum(axis=1))


def test_sharded_map_single_device_matches_vmap():
    padded = pad_points(_scans([4, 9, 6]), capacity=10)
    frames = {"points": padded.values, "mask": padded.mask}
    weights = np.array([0.5, 1.0, 2.0], dtype=np.float32)
    out = sharded_map(_kernel, chunk_size=2)(frames, weights)
    ref = jax.jit(jax.vmap(_kernel))(frames, weights)
    jax.tree_util.tree_map(_close, out, jax.device_get(ref))
    assert isinstance(out[0]["mean"], np.ndarray)


@pytest.mark.parametrize("chunk_size", [1, 2, 5])
def test_sharded_map_steps_cover_every_frame_once_in_order(chunk_size):
    padded = pad_points(_scans([4, 9, 6, 2, 7]), capacity=10)
    frames = {"points": padded.values, "mask": padded.mask}
    weights = np.linspace(0.5, 2.0, 5).astype(np.float32)
    run = sharded_map(_kernel, chunk_size=chunk_size)
    steps = list(run.steps(frames, weights))
    sizes = [len(step[1]) for step in steps]
    assert sizes == [min(chunk_size, 5 - s) for s in range(0, 5, chunk_size)]
    ref = jax.device_get(jax.jit(jax.vmap(_kernel))(frames, weights))
    joined = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *steps)
    jax.tree_util.tree_map(_close, joined, ref)
    jax.tree_util.tree_map(_close, run(frames, weights), ref)


# --- two CPU devices (a subprocess: XLA flags must precede JAX's start) --------------------

def test_two_devices_sharded_equals_chunked_equals_loop(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    out = tmp_path / "results.npz"
    proc = subprocess.run([sys.executable, str(REPO / "tests" / "_sharded_worker.py"), str(out)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = np.load(out)
    assert int(res["devices"]) == 2
    assert res["loop_valid"].shape[0] == 7 and res["loop_valid"].any()
    np.testing.assert_array_equal(res["step_sizes"], [4, 3])  # 2 frames x 2 devices, rest
    for key in ("uv", "depth", "valid"):
        for name in ("chunked", "sharded", "one", "stepped"):
            np.testing.assert_array_equal(res[f"{name}_{key}"], res[f"loop_{key}"])
        np.testing.assert_array_equal(res[f"short_{key}"], res[f"loop_{key}"][:5])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_multihost_sharded_equals_loop(tmp_path):
    """Two JAX processes (one CPU device each) under jax.distributed: each passes its
    own frames and gets their results back, equal to the one-frame-at-a-time loop."""
    sys.path.insert(0, str(REPO / "tests"))
    try:
        from _sharded_worker import kernel, sequence
    finally:
        sys.path.pop(0)
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "tests")]))
    env.pop("XLA_FLAGS", None)
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, str(REPO / "tests" / "_multihost_worker.py"),
                               str(i), str(port), str(tmp_path / f"p{i}.npz")],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-3000:]
    values, mask = sequence()
    single = jax.jit(kernel)
    for i in range(2):
        res = np.load(tmp_path / f"p{i}.npz")
        assert int(res["processes"]) == 2 and int(res["devices"]) == 2
        frames = range(i, len(values), 2)
        for j, t in enumerate(frames):
            ref = single(values[t], mask[t])
            for key in ("uv", "depth", "valid"):
                np.testing.assert_array_equal(res[key][j], ref[key], err_msg=f"{i}:{t}:{key}")


# --- pipeline ----------------------------------------------------------------------------

def test_prefetch_keeps_input_order_and_bounds_pending():
    running, peak, lock = [0], [0], threading.Lock()
    rng = np.random.default_rng(1)
    delays = rng.uniform(0, 0.01, size=30)

    def produce(i):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(delays[i])
        with lock:
            running[0] -= 1
        return i * i

    assert list(prefetch(produce, range(30), workers=3, max_pending=4)) == \
        [i * i for i in range(30)]
    assert 1 <= peak[0] <= 3


def test_prefetch_error_surfaces_once_with_frame_index():
    started = []

    def produce(i):
        started.append(i)
        if i == 4:
            raise OSError("disk gone")
        return i

    seen = []
    with pytest.raises(FrameError, match=r"frame 4 .*OSError: disk gone") as info:
        for value in prefetch(produce, range(100), workers=2, max_pending=3):
            seen.append(value)
    assert seen == [0, 1, 2, 3]
    assert info.value.index == 4 and isinstance(info.value.__cause__, OSError)
    assert max(started) < 4 + 3  # nothing submitted beyond the bounded queue


def test_prefetch_early_close_cancels_unstarted_work():
    started = []

    def produce(i):
        started.append(i)
        time.sleep(0.002)
        return i

    gen = prefetch(produce, range(1000), workers=2, max_pending=4)
    assert [next(gen) for _ in range(3)] == [0, 1, 2]
    gen.close()
    count = len(started)
    time.sleep(0.02)
    assert len(started) == count <= 3 + 4


def test_pipeline_batches_in_order():
    batches = list(pipeline(lambda i: np.full(2, i), lambda b: np.stack(b).sum(axis=1),
                            range(7), batch_size=3, workers=2))
    assert [b.tolist() for b in batches] == [[0, 2, 4], [6, 8, 10], [12]]


def test_pipeline_produces_next_batch_while_consuming():
    """The consumer of batch 0 waits until a producer has finished a frame of batch 1:
    without overlap this would never happen (the wait times out and the test fails)."""
    next_batch_ready = threading.Event()

    def produce(i):
        if i == 3:
            next_batch_ready.set()
        return i

    def consume(batch):
        if batch[0] == 0:
            assert next_batch_ready.wait(timeout=10), "producer idle while consumer ran"
        return batch

    out = [i for b in pipeline(produce, consume, range(6), batch_size=3, workers=1) for i in b]
    assert out == list(range(6))


# --- host allocator ----------------------------------------------------------------------

_FAULTS_PER_ALLOCATION = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from jaxfuse.batch import keep_host_buffers
    assert keep_host_buffers(), "mallopt refused"
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
np.ones(64 << 20, np.uint8)
f0 = faults()
for _ in range(5):
    np.ones(64 << 20, np.uint8)
print((faults() - f0) / 5)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator only")
def test_keep_host_buffers_stops_page_faults_on_repeated_large_arrays():
    def faults(mode):
        out = subprocess.run([sys.executable, "-c", _FAULTS_PER_ALLOCATION, mode], cwd=REPO,
                             capture_output=True, text=True, check=True)
        return float(out.stdout.split()[-1])

    # a 64 MiB array is mapped fresh on every allocation by default, reused once kept
    assert faults("default") > 100
    assert faults("keep") < 10


_ARENAS_AFTER_THE_CLI = """
import ctypes, ctypes.util, os, sys, tempfile, threading
import numpy as np
from jaxfuse.cli import main
if sys.argv[1] == "cli":  # any command limits them first; this one then fails on its input
    assert main(["upsample", "missing.pcd", "--factor", "2", "--out", "x.npz"]) == 2
import jax
jax.jit(lambda x: 2 * x)(np.ones(8))  # XLA's CPU backend starts its threads
start = threading.Barrier(6)
held = []
def allocate():  # six threads allocating at once, each in an arena glibc gives it
    held.append(np.ones(1000))
    start.wait()
threads = [threading.Thread(target=allocate) for _ in range(6)]
[t.start() for t in threads]
[t.join() for t in threads]
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.fopen.restype = ctypes.c_void_p
fd, path = tempfile.mkstemp()
os.close(fd)
report = libc.fopen(path.encode(), b"w")
libc.malloc_info(0, ctypes.c_void_p(report))
libc.fclose(ctypes.c_void_p(report))
print(open(path).read().count("<heap nr="))
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc arenas")
def test_the_cli_runs_with_two_malloc_arenas_unless_the_user_set_them():
    def arenas(mode, **environ):
        env = {k: v for k, v in os.environ.items()
               if k not in ("MALLOC_ARENA_MAX", "GLIBC_TUNABLES")}
        out = subprocess.run([sys.executable, "-c", _ARENAS_AFTER_THE_CLI, mode], cwd=REPO,
                             capture_output=True, text=True, check=True,
                             env=dict(env, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO), **environ))
        return int(out.stdout.split()[-1])

    assert arenas("library") > 4  # glibc's default: one per thread, up to 8 per core
    assert arenas("cli") == 2
    assert arenas("cli", MALLOC_ARENA_MAX="4") == 4  # the user's own setting stands
    assert arenas("cli", GLIBC_TUNABLES="glibc.malloc.arena_max=3") == 3


def test_keep_host_buffers_bad_input_and_other_libc(monkeypatch):
    from jaxfuse import _host_memory
    from jaxfuse.batch import keep_host_buffers, limit_malloc_arenas

    with pytest.raises(ValueError, match="max_bytes"):
        keep_host_buffers(max_bytes=0)
    with pytest.raises(ValueError, match="max_bytes"):
        keep_host_buffers(max_bytes=2 << 30)
    monkeypatch.setattr(_host_memory.platform, "libc_ver", lambda: ("", ""))
    assert keep_host_buffers() is False
    assert limit_malloc_arenas() is False
    with pytest.raises(ValueError, match="count"):
        limit_malloc_arenas(count=0)

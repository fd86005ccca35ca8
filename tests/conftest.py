"""Shared fixtures. Real-data tests use ``$JAXFUSE_DATA`` (or ``../shared/data``
beside the repository) and skip with a reason when it is absent."""

from __future__ import annotations

import importlib.util
import os
import shutil
import tempfile
from pathlib import Path

import pytest

_REPO = Path(__file__).resolve().parent.parent

# CLI runs in tests (and their subprocesses) leave nothing in the user's compile cache;
# tests/test_compile_cache.py turns it on where it checks it.
os.environ.setdefault("JAXFUSE_CACHE_DIR", "")
_RUN_CACHE = "JAXFUSE_TEST_XLA_CACHE"


def pytest_configure(config):
    _interruptible()
    _share_compile_cache(config)


def _interruptible() -> None:
    """SIGINT raises KeyboardInterrupt in this process, so that the commands the tests
    interrupt with it do too: a shell starts a background job (``pytest &``, ``nohup``)
    with SIGINT ignored, and children inherit an ignored signal (a handled one is reset
    to its default at ``exec``), so their Ctrl-C tests would see the signal vanish."""
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _share_compile_cache(config) -> None:
    """One XLA compile cache for the run, inherited by every process it starts (the test
    workers, the CLI subprocesses and the notebook kernels compile many of the same
    programs), and kept for the next run: ``$JAXFUSE_TEST_XLA_CACHE``, by default
    ``$XDG_CACHE_HOME/jaxfuse/test-xla`` (``~/.cache/jaxfuse/test-xla``; delete it to
    clear it). A second run of the suite takes about half the first's time.
    Where that folder cannot be written, a temporary one serves this run only. Set
    before jax is imported (JAX reads these variables at import)."""
    if _RUN_CACHE not in os.environ:
        kept = _kept_cache()
        if kept is None:  # this run's alone: removed at its end
            kept = config._jaxfuse_run_cache = tempfile.mkdtemp(prefix="jaxfuse-test-xla-")
        os.environ[_RUN_CACHE] = kept
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_RUN_CACHE]
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    # a size limit turns on JAX's file lock (filelock, in the test extra), so that no
    # process reads an entry another one is still writing; past it, the least recently
    # used programs go (a run stores about 30 MB)
    if importlib.util.find_spec("filelock") is not None:
        os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(1 << 30)


def _kept_cache() -> str | None:
    """The folder the suite keeps its compiled programs in, or None if it is not
    writable. (The same probe as ``jaxfuse.cli.use_compile_cache``, written again here:
    importing jaxfuse imports jax, which must not happen before these variables are set.)"""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    folder = os.path.join(base, "jaxfuse", "test-xla")
    try:
        os.makedirs(folder, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError:
        return None
    return folder


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (the README's command): one worker more than the cores on a small
    machine. Tests that wait on a subprocess or a notebook kernel leave their core idle;
    a third worker on 2 cores took the suite from 368 to 317-342 s."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        (os.cpu_count() or 1)
    return cores + 1 if cores <= 4 else cores


def pytest_unconfigure(config):
    folder = getattr(config, "_jaxfuse_run_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)


def _data_root() -> Path | None:
    env = os.environ.get("JAXFUSE_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(_REPO.parent / "shared" / "data")
    for path in candidates:
        if path.is_dir():
            return path
    return None


@pytest.fixture(scope="session")
def data_root() -> Path:
    root = _data_root()
    if root is None:
        pytest.skip("real sensor data not found: set JAXFUSE_DATA to the shared data folder")
    return root


@pytest.fixture(scope="session")
def shared_path(data_root):
    """``shared_path("kitti/training", "KITTI sample")``: that path under the shared data,
    or the test skips, naming what is missing."""
    def find(relative: str, what: str) -> Path:
        path = data_root / relative
        if not path.exists():
            pytest.skip(f"{what} not found under {data_root}")
        return path
    return find


@pytest.fixture(scope="session")
def kitti_root(shared_path) -> Path:
    return shared_path("kitti/training", "KITTI sample")

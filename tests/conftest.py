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
    """One XLA compile cache for the whole run, in a temporary folder: the test workers,
    the CLI subprocesses and the notebook kernels compile many of the same programs.
    Set before jax is imported (JAX reads these variables at import), inherited by
    every process the run starts; removed at the end by the process that made it."""
    if _RUN_CACHE not in os.environ:
        os.environ[_RUN_CACHE] = tempfile.mkdtemp(prefix="jaxfuse-test-xla-")
        config._jaxfuse_run_cache = os.environ[_RUN_CACHE]
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_RUN_CACHE]
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    # a size limit turns on JAX's file lock (filelock, in the test extra), so that no
    # process reads an entry another one is still writing
    if importlib.util.find_spec("filelock") is not None:
        os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(8 << 30)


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
def kitti_root(data_root) -> Path:
    path = data_root / "kitti" / "training"
    if not path.is_dir():
        pytest.skip(f"KITTI sample not found under {data_root}")
    return path

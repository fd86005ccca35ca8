"""Shared fixtures. Real-data tests use ``$JAXFUSE_DATA`` (or ``../shared/data``
beside the repository) and skip with a reason when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_REPO = Path(__file__).resolve().parent.parent

# CLI runs in tests (and their subprocesses) leave nothing in the user's compile cache;
# tests/test_compile_cache.py turns it on where it checks it.
os.environ.setdefault("JAXFUSE_CACHE_DIR", "")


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

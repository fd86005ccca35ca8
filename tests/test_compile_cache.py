"""The CLI's on-disk XLA compile cache (``jaxfuse.cli.use_compile_cache``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from jaxfuse.cli import use_compile_cache

_REPO = Path(__file__).resolve().parent.parent
_PROBE = ("from jaxfuse.cli import use_compile_cache; print(use_compile_cache()); "
          "import jax; jax.jit(lambda x: x * 2 + 1)(1.0).block_until_ready()")


def _probe(**env) -> str:
    """Run the probe in a fresh process (the cache binds at a process's first compile)."""
    base = {k: v for k, v in os.environ.items()
            if k not in ("JAXFUSE_CACHE_DIR", "XDG_CACHE_HOME")}
    out = subprocess.run([sys.executable, "-c", _PROBE], env={**base, **env}, cwd=_REPO,
                         capture_output=True, text=True, timeout=120, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_compiled_programs_land_in_the_named_folder(tmp_path):
    folder = tmp_path / "cache"
    assert _probe(JAXFUSE_CACHE_DIR=str(folder)) == str(folder)
    assert any(folder.iterdir())


def test_default_folder_follows_xdg_cache_home(tmp_path):
    assert _probe(XDG_CACHE_HOME=str(tmp_path)) == str(tmp_path / "jaxfuse" / "xla")
    assert any((tmp_path / "jaxfuse" / "xla").iterdir())


def test_empty_setting_or_unusable_folder_turns_it_off(tmp_path):
    assert _probe(JAXFUSE_CACHE_DIR="", XDG_CACHE_HOME=str(tmp_path)) == "None"
    assert not any(tmp_path.iterdir())
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert use_compile_cache({"JAXFUSE_CACHE_DIR": str(blocker / "sub")}) is None

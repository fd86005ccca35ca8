"""The CLI's on-disk XLA compile cache (``jaxfuse.cli.use_compile_cache``)."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxfuse.cli import use_compile_cache

_REPO = Path(__file__).resolve().parent.parent
_PROBE = ("from jaxfuse.cli import use_compile_cache; print(use_compile_cache()); "
          "import jax; jax.jit(lambda x: x * 2 + 1)(1.0).block_until_ready()")
# a disk that fills up after start-up: every cache write fails with ENOSPC
_FULL = ("import errno; from jax._src import lru_cache\n"
         "def put(self, key, value): raise OSError(errno.ENOSPC, 'No space left on device')\n"
         "lru_cache.LRUCache.put = put\n"
         "from jaxfuse.cli import use_compile_cache; print(use_compile_cache())\n"
         "import jax, jax.numpy as jnp\n"
         "for k in range(4): print(float(jax.jit(lambda x: jnp.sin(x) * k)(1.0)))\n")


def _run(code: str, **env) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items()  # not the test run's own cache either
            if k not in ("JAXFUSE_CACHE_DIR", "XDG_CACHE_HOME", "JAX_COMPILATION_CACHE_DIR")}
    return subprocess.run([sys.executable, "-c", code], env={**base, **env}, cwd=_REPO,
                          capture_output=True, text=True, timeout=120, check=True)


def _probe(**env) -> str:
    """Run the probe in a fresh process (the cache binds at a process's first compile)."""
    return _run(_PROBE, **env).stdout.strip().splitlines()[-1]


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
    said = io.StringIO()
    assert use_compile_cache({"JAXFUSE_CACHE_DIR": str(blocker / "sub")}, stream=said) is None
    assert said.getvalue().count("\n") == 1
    assert said.getvalue().startswith(f"jaxfuse: warning: compile cache off, cannot write to "
                                      f"{blocker / 'sub'} (Not a directory)")


def _read_only(folder: Path):
    """Make ``folder`` unwritable for this user (root: the immutable attribute), or skip."""
    if os.geteuid() != 0:
        folder.chmod(0o500)
        return lambda: folder.chmod(0o700)
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
        pytest.skip("running as root without chattr +i: cannot make a read-only folder")
    return lambda: subprocess.run(["chattr", "-i", str(folder)], check=True)


def test_read_only_folder_warns_in_one_line_and_the_command_runs(tmp_path):
    folder = tmp_path / "cache"
    folder.mkdir()
    undo = _read_only(folder)
    try:
        out = _run(_PROBE, JAXFUSE_CACHE_DIR=str(folder))
    finally:
        undo()
    assert out.stdout.split() == ["None"]
    assert out.stderr.count("\n") == 1, out.stderr
    assert out.stderr.startswith(f"jaxfuse: warning: compile cache off, cannot write to {folder} "
                                 "("), out.stderr
    assert not any(folder.iterdir())


def test_cache_writes_failing_later_give_one_line_not_one_warning_per_program(tmp_path):
    """A disk that fills after start-up: JAX warns once per program it cannot store (four
    here, a few lines each); the CLI says it once, and every program still runs."""
    out = _run(_FULL, JAXFUSE_CACHE_DIR=str(tmp_path / "cache"))
    assert out.stdout.split()[0] == str(tmp_path / "cache")
    assert len(out.stdout.split()) == 5  # the folder, then the four results
    lines = out.stderr.strip().splitlines()
    assert lines == [f"jaxfuse: warning: the compile cache in {tmp_path / 'cache'} failed "
                     "(OSError: [Errno 28] No space left on device); going on without it"], \
        out.stderr


def test_jaxfuse_help_documents_the_cache(capsys):
    from jaxfuse.cli import main

    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "$JAXFUSE_CACHE_DIR, by default $XDG_CACHE_HOME/jaxfuse/xla" in text
    assert "to an empty value to turn it off" in text and "one warning line" in text

"""The ``jaxfuse`` command line.

Each subcommand lives in its own module of this package with two functions,
``add_arguments(parser)`` and ``run(args) -> int``. Bad input is reported as one
line on stderr with a non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import warnings
from pathlib import Path

from .._host_memory import limit_malloc_arenas

# name -> (module, one-line help). Modules are imported only when their command runs.
COMMANDS = {
    "demo": ("jaxfuse.cli.demo", "run the built-in synthetic demo and write figures + metrics"),
    "calibrate-stereo": ("jaxfuse.cli.calibrate_stereo", "calibrate a stereo rig from chessboards"),
    "correct": ("jaxfuse.cli.correct", "correct KITTI stereo depth with a planar lidar scan"),
    "upsample": ("jaxfuse.cli.upsample", "densify a multi-beam lidar scan on its range image"),
    "colorize": ("jaxfuse.cli.colorize", "colour a lidar scan from a calibrated camera image"),
    "calibrate": ("jaxfuse.cli.calibrate", "refine a lidar -> camera extrinsic from recorded frames"),
}


_DESCRIPTION = ("lidar-camera fusion: planar lidar + stereo depth correction, range-image "
                "upsampling and colouring, extrinsic refinement with a verdict")


class CLIError(Exception):
    """An error to report to the user as one line, exit status 2."""


def check_outputs_apart(outputs: dict, inputs) -> None:
    """A :class:`CLIError` when an output file would land on the data it is computed from:
    on an input file, or inside an input folder (where it would replace a file, or be read
    as one more frame). Paths are compared as given and with links resolved (a folder of
    links to the data). outputs: ``{flag: path or None}``; inputs: paths or None."""
    def forms(path):
        return {Path(os.path.abspath(path)), Path(path).resolve()}

    inputs = sorted((Path(p) for p in inputs if p is not None), key=Path.is_dir)
    for flag, out in outputs.items():
        if out is None:
            continue
        for inp in inputs:  # files first: theirs is the more precise line
            if forms(out) & forms(inp):
                raise CLIError(f"{flag} {out} would overwrite the input {inp}; choose another "
                               "path")
            if inp.is_dir() and any(o.is_relative_to(i) for o in forms(out) for i in forms(inp)):
                raise CLIError(f"{flag} {out} lies inside the input folder {inp}; write it "
                               "outside the data it is computed from")


_EPILOG = """\
compiled programs are kept on disk, so a second run of a command on inputs of the same
shapes skips XLA's compilation (and, for calibrate's solver, JAX's tracing too):
in $JAXFUSE_CACHE_DIR, by default $XDG_CACHE_HOME/jaxfuse/xla (~/.cache/jaxfuse/xla). Set JAXFUSE_CACHE_DIR to move it,
or to an empty value to turn it off; delete the folder to clear it. A folder that
cannot be written, or a disk that fills up, gives one warning line and the command runs
without the cache."""


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxfuse`` parser with every subcommand (what ``docs/cli.md`` is made from);
    ``args._module`` names the module whose ``run(args)`` a parsed command calls."""
    parser = argparse.ArgumentParser(prog="jaxfuse", description=_DESCRIPTION,
                                     epilog=_EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        importlib.import_module(module).add_arguments(p)
    return parser


def use_compile_cache(environ=os.environ, *, stream=None) -> str | None:
    """Keep XLA's compiled programs on disk, so a second run skips compilation, and
    traced programs in its ``traced`` subfolder (:mod:`jaxfuse._program_store`).

    The folder is ``$JAXFUSE_CACHE_DIR``, by default ``$XDG_CACHE_HOME/jaxfuse/xla``
    (``~/.cache/jaxfuse/xla``); an empty ``JAXFUSE_CACHE_DIR`` turns it off. Delete the
    folder to clear it. A folder that cannot be created or written (read-only, not a
    folder) turns it off with one warning line on ``stream`` (stderr); a write that
    fails later (a full disk) gives one warning line too, and the command goes on
    compiling as if there were no cache. Returns the folder used, or None. Takes
    effect only before the process's first compilation.
    """
    stream = sys.stderr if stream is None else stream
    folder = environ.get("JAXFUSE_CACHE_DIR")
    if folder is None:
        base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "jaxfuse", "xla")
    if not folder:
        return None
    try:
        os.makedirs(folder, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        print(f"jaxfuse: warning: compile cache off, cannot write to {folder} "
              f"({err.strerror or err}); set JAXFUSE_CACHE_DIR to a writable folder, or to "
              "an empty value to turn the cache off", file=stream, flush=True)
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", folder)
    # every program: the small eager ones add up to 6 of the 14 s saved above
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    _one_line_for_cache_errors(folder, stream)
    from .._program_store import use_store

    use_store(os.path.join(folder, "traced"))
    return folder


def _one_line_for_cache_errors(folder: str, stream) -> None:
    """JAX warns once per program whose cache entry it cannot read or write (a full
    disk: dozens of multi-line warnings); say it once, in one line, instead."""
    import warnings

    shown = warnings.showwarning
    said = []

    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message)
        if "persistent compilation cache entry" not in text:
            return shown(message, category, filename, lineno, file, line)
        if not said:
            said.append(text)
            reason = text.rpartition("': ")[2] or text
            print(f"jaxfuse: warning: the compile cache in {folder} failed ({reason}); "
                  "going on without it", file=stream, flush=True)
        return None

    warnings.showwarning = show


def _limit_arenas() -> None:
    """Two glibc malloc arenas for this process, before JAX's backend starts its threads
    (:func:`jaxfuse.batch.limit_malloc_arenas`), unless the user set glibc's own count
    (``MALLOC_ARENA_MAX``, or ``arena_max`` in ``GLIBC_TUNABLES``)."""
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    if "MALLOC_ARENA_MAX" in os.environ or "arena_max" in tunables:
        return
    limit_malloc_arenas()


def main(argv=None) -> int:
    name = "jaxfuse"
    try:
        args = build_parser().parse_args(argv)
        name = f"jaxfuse {args.command}"
        _limit_arenas()
        module = importlib.import_module(args._module)  # (JAX loads here or in run)
        use_compile_cache()
        with warnings.catch_warnings():  # a warning is one line, as errors are
            warnings.showwarning = lambda message, *_, **__: print(
                f"{name}: warning: {message}", file=sys.stderr)
            return int(module.run(args) or 0)
    except (CLIError, ValueError, ImportError, OSError) as err:
        print(f"{name}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

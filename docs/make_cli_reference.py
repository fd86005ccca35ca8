"""Writes docs/cli.md, the reference of every ``jaxfuse`` command, from the argparse
parsers themselves. Run: ``python docs/make_cli_reference.py`` (a test fails when the
committed file differs from what this prints)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

WIDTH = "90"  # argparse wraps help at $COLUMNS - 2


def reference() -> str:
    """The Markdown text of docs/cli.md."""
    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        from jaxfuse.cli import COMMANDS, build_parser

        parser = build_parser()
        sub = next(a for a in parser._actions if a.dest == "command")
        parts = ["# Command-line reference", "",
                 "Generated from the parsers by `python docs/make_cli_reference.py`; "
                 "`jaxfuse COMMAND --help` prints the same.", "",
                 "Exit status: 0 done; 1 a sequence run finished with frames it could not "
                 "compute (listed in its `manifest.json`) or left out for a missing file "
                 "(named on stderr); 2 bad input or options (one line "
                 "on stderr); 3 `calibrate` does not trust its result (see "
                 "[calibration](calibration.md)); 130 interrupted.", "",
                 "## jaxfuse", "", "```text", parser.format_help().rstrip(), "```", ""]
        for name in COMMANDS:
            parts += [f"## jaxfuse {name}", "", "```text",
                      sub.choices[name].format_help().rstrip(), "```", ""]
        return "\n".join(parts)
    finally:
        if saved is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = saved


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    Path(__file__).with_name("cli.md").write_text(reference())

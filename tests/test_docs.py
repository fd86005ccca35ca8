"""The docs stay true: the CLI reference lists every option of every command, and every
``jaxfuse`` command shown in the README and docs/ parses."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from jaxfuse.cli import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]
OPTION = re.compile(r"(?<![\w-])(--?[A-Za-z][\w-]*)")


def _options(parser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"^## (jaxfuse(?: [\w-]+)?)\n", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def test_cli_reference_is_what_the_parsers_print():
    """Help texts included (a changed default must reach docs/cli.md)."""
    import runpy
    make = runpy.run_path(str(ROOT / "docs" / "make_cli_reference.py"))
    assert make["reference"]() == (ROOT / "docs" / "cli.md").read_text(), (
        "docs/cli.md is stale: run python docs/make_cli_reference.py")


def test_cli_reference_lists_every_option_and_no_other():
    sections = _sections((ROOT / "docs" / "cli.md").read_text())
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert set(sections) == {"jaxfuse"} | {f"jaxfuse {name}" for name in COMMANDS}, (
        "docs/cli.md is stale: run python docs/make_cli_reference.py")
    for name in COMMANDS:
        parser = sub.choices[name]
        usage = sections[f"jaxfuse {name}"].split("\n\n")[0]
        shown = set(OPTION.findall(usage))  # usage names each option by its first string
        assert shown == {a.option_strings[0] for a in parser._actions if a.option_strings}, (
            f"docs/cli.md is stale for {name}: run python docs/make_cli_reference.py")
        for option in _options(parser):
            assert option in sections[f"jaxfuse {name}"]


def test_cli_help_states_the_kernels_defaults():
    """Help texts that name a kernel's default name its current value."""
    import jaxfuse.range_image as ri

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    (help_text,) = [a.help for a in sub.choices["upsample"]._actions
                    if "--max-std" in a.option_strings]
    assert f"robust default: {ri.ROBUST_MAX_STD:g})" in help_text, help_text


def _commands(path: Path):
    """Every ``jaxfuse ...`` line of the fenced bash blocks (continuations joined)."""
    text = path.read_text()
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" && ")[-1].strip()
            if line.startswith("jaxfuse "):
                yield line


DOCUMENTED = [(p.relative_to(ROOT).as_posix(), c)
              for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
              for c in _commands(p)]


def test_the_docs_show_commands():
    assert len(DOCUMENTED) >= 8


@pytest.mark.parametrize("where, command", DOCUMENTED)
def test_documented_command_parses(where, command, capsys):
    words = [w for w in shlex.split(command)[1:] if not re.fullmatch(r"\[.*\]", w)]
    try:
        build_parser().parse_args(words)
    except SystemExit as exit_:
        pytest.fail(f"{where}: `{command}` does not parse ({capsys.readouterr().err.strip()})"
                    f" [{exit_.code}]")


"""The package's shape: no module imports another that imports it back (at any depth,
function-level imports included), and the choice of a planar error model by name
lives in ``jaxfuse.planar``, below the CLI."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "jaxfuse"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports anywhere in its source."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {name: set() for name in paths}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                targets = [target] + [f"{target}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                continue
            graph[name].update(t for t in targets if t in paths and t != name)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a path ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node):
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_module_of_jaxfuse_imports_itself_back():
    graph = import_graph()
    assert "jaxfuse.cli._correct_sequence" in graph  # the graph covers the CLI modules
    assert "jaxfuse.planar" in graph["jaxfuse.cli._correct_sequence"]
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_error_model_by_name():
    from jaxfuse import planar

    assert planar.error_model(None) is None
    assert set(planar.ERROR_MODELS) == {"affine-inverse-column", "affine-inverse", "offset",
                                        "quadratic"}
    for name, cls in planar.ERROR_MODELS.items():
        assert type(planar.error_model(name)) is cls
    assert type(planar.error_model("offset")) is planar.InverseDepthOffset
    with pytest.raises(ValueError, match="unknown error model 'cubic'; choose one of "
                                         "affine-inverse-column, "):
        planar.error_model("cubic")


def test_cli_model_choices_are_the_planar_names():
    import argparse

    from jaxfuse import planar
    from jaxfuse.cli import correct

    parser = argparse.ArgumentParser()
    correct.add_arguments(parser)
    action = next(a for a in parser._actions if a.dest == "model")
    assert tuple(action.choices) == tuple(planar.ERROR_MODELS)

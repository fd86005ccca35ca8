"""The package's shape: no module imports another that imports it back (at any depth,
function-level imports included), the choice of a planar error model by name lives in
``jaxfuse.planar``, below the CLI, public options are keyword-only, tests use public
names but for the listed white-box ones, and no function runs past 60 lines of code."""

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


def test_the_cli_parser_loads_without_jax():
    """``jaxfuse --help`` took a second, loading JAX for nothing (``import jaxfuse`` did,
    and ``correct``'s choices came from ``jaxfuse.planar``): an interrupt in that second
    was a traceback from the imports."""
    import subprocess
    import sys

    probe = ("import sys, jaxfuse; from jaxfuse.cli import build_parser; build_parser(); "
             "jaxfuse.__version__; print(sorted(m for m in sys.modules if m.split('.')[0] in "
             "('jax', 'equinox', 'optimistix')))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]", out
    import jaxfuse

    assert {"PinholeCamera", "Status", "status_message"} <= set(dir(jaxfuse))
    assert jaxfuse.Status.OK == 0
    with pytest.raises(AttributeError, match="no attribute 'Camera'"):
        jaxfuse.Camera


def test_an_interrupt_while_a_command_starts_is_one_line(monkeypatch, capsys, tmp_path):
    """Ctrl-C while the command's module and JAX load gave a traceback and no exit 130."""
    import jaxfuse.cli as cli

    def interrupted(*_, **__):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "use_compile_cache", interrupted)
    assert cli.main(["upsample", str(tmp_path / "s.bin"), "--factor", "2",
                     "--out", str(tmp_path / "o.npz")]) == 130
    assert capsys.readouterr().err == "jaxfuse upsample: interrupted\n"


PUBLIC = ("jaxfuse.planar", "jaxfuse.range_image", "jaxfuse.colorize", "jaxfuse.calib",
          "jaxfuse.geometry", "jaxfuse.stereo", "jaxfuse.io", "jaxfuse.batch", "jaxfuse.sim")

# Defaults that stay positional because they are inputs, not options.
POSITIONAL_INPUTS = {
    "jaxfuse.io.read_ouster_pcap": "metadata_json: the capture's second file",
    "jaxfuse.io.write_pcd": "fields: the data written beside x y z",
    "jaxfuse.io.write_ply": "colors: the data written beside x y z",
    "jaxfuse.stereo.compute_disparity": "params: the matcher, as cv2's own call takes it",
    "jaxfuse.sim.simulate": "num_frames",
    "jaxfuse.sim.indoor_scene": "seed",
    "jaxfuse.sim.render_stereo": "stereo: the rig rendered",
    "jaxfuse.sim.scan_multibeam": "lidar: the sensor simulated",
    "jaxfuse.sim.scan_planar": "lidar: the sensor simulated",
    "jaxfuse.range_image.laser_ids": "ring: the laser ids, when the cloud has them",
    "jaxfuse.batch.output_format": "name: the format looked up",
}


def _public_callables():
    import importlib
    import inspect

    for module_name in PUBLIC:
        module = importlib.import_module(module_name)
        names = getattr(module, "__all__", None) or [n for n in dir(module) if n[0] != "_"]
        for name in names:
            obj = getattr(module, name)
            if not getattr(obj, "__module__", "").startswith("jaxfuse"):
                continue
            if inspect.isfunction(obj):
                yield f"{module_name}.{name}", obj
            elif inspect.isclass(obj) and "__call__" in vars(obj):
                yield f"{module_name}.{name}.__call__", vars(obj)["__call__"]


def test_public_options_are_keyword_only():
    import inspect

    positional = []
    for name, fn in _public_callables():
        params = inspect.signature(fn).parameters.values()
        late = [p.name for p in params
                if p.kind == p.POSITIONAL_OR_KEYWORD and p.default is not p.empty]
        if late and name not in POSITIONAL_INPUTS:
            positional.append(f"{name}({', '.join(late)})")
    assert not positional, "options that can be passed by position: " + "; ".join(positional)


def test_cli_parsers_do_not_import_the_calibration_solver():
    """``jaxfuse --help`` and every command's parser build without optimistix and
    ``jaxfuse.calib`` (0.4 s of imports that correct and upsample never use): option
    names they share with the library come from ``jaxfuse._options``."""
    import subprocess
    import sys

    code = ("import sys; from jaxfuse.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('optimistix', 'jaxfuse.calib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=PACKAGE.parent)
    assert out.stdout.strip() == "[]", out.stdout


# The private jaxfuse names tests may reach, each for what the public API cannot give a
# test: a fault or a spy injected with monkeypatch, or a unit test of an internal helper.
# Everything else in the tests goes through public names (a new private import fails).
WHITE_BOX = {
    "jaxfuse._fusion": "unit test of materialize, the kernels' compute-once identity",
    "jaxfuse._program_store": "unit tests of the store of traced programs the CLIs turn on",
    "jaxfuse._atomic": "_resume_worker.py slows the atomic write to be killed mid-file",
    "jaxfuse._host_memory": "libc faked away to test the keep_host_buffers refusal, and the "
                            "free memory to test upsample's refusal of a too large image",
    "jaxfuse.calib._pipeline": "a spy on the terms calibrate hands its first solve; the "
                               "motion check on frames that no refinement needs",
    "jaxfuse.calib._refine": "unit tests of _mi_stddev (no zero sigma off a saddle) and of the "
                             "solver's stop against the same solver without it, and the "
                             "solve's arguments keyed for the store of traced programs",
    "jaxfuse.calib._spread": "per-window results injected to test the spread's status",
    "jaxfuse.calib._verdict": "the lens check's point model against geometry.distort",
    "jaxfuse.cli._progress": "the progress bar against tqdm's clock, faked",
    "jaxfuse.cli._sequence": "_resume_worker.py drives the sequence runner on fake frames",
    "jaxfuse.range_image._image": "materialize switched off to measure what it saves",
    "jaxfuse.range_image._upsample": "materialize switched off to measure what it saves",
}
TEST_FILES = ("tests/*.py", "benchmarks/test_*.py")


def _private_prefix(dotted: str) -> str | None:
    """``a.b._c.d`` -> ``a.b._c``: the name up to its first private part; None if public."""
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        if part.startswith("_") and not part.startswith("__"):
            return ".".join(parts[:i + 1])
    return None


def private_imports(path: Path) -> set[str]:
    """The private ``jaxfuse`` names a file imports (as :func:`_private_prefix` cuts them)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxfuse"):
            names = [f"{node.module}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.startswith("jaxfuse")]
        else:
            continue
        found.update(p for p in map(_private_prefix, names) if p)
    return found


def test_private_import_finder_finds_each_form(tmp_path):
    source = tmp_path / "test_x.py"
    source.write_text("from jaxfuse.calib import _spread, refine\nimport jaxfuse._fusion\n"
                      "from jaxfuse.calib._refine import _mi_stddev\nimport jaxfuse.planar\n")
    assert private_imports(source) == {"jaxfuse.calib._spread", "jaxfuse._fusion",
                                       "jaxfuse.calib._refine"}


def test_tests_reach_private_names_only_where_listed():
    used = {}
    for pattern in TEST_FILES:
        for path in sorted(PACKAGE.parent.glob(pattern)):
            for name in private_imports(path):
                used.setdefault(name, []).append(path.name)
    unlisted = {name: files for name, files in used.items() if name not in WHITE_BOX}
    assert not unlisted, f"tests import private names (make them public or list why): {unlisted}"
    stale = sorted(set(WHITE_BOX) - set(used))
    assert not stale, f"WHITE_BOX lists names no test imports any more: {stale}"


def _code_lines(fn: ast.FunctionDef) -> int:
    """Lines of a function after its docstring."""
    body = fn.body
    doc = isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
        and isinstance(body[0].value.value, str)
    start = body[1].lineno if doc and len(body) > 1 else body[0].lineno
    return fn.end_lineno - start + 1


def test_no_function_is_longer_than_60_lines_of_code():
    """Past about 60 lines a function is split into named steps (docstrings not counted)."""
    long = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) \
                    and _code_lines(node) > 60:
                long.append(f"{_module_name(path)}.{node.name} ({_code_lines(node)})")
    assert not long, f"functions over 60 lines of code: {long}"

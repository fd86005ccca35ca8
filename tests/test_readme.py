"""The README stays true: its set-up commands match .ci/run, its first example runs."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = (REPO / "README.md").read_text()


def _setup_commands() -> list[str]:
    """The ``pip install ...`` lines of the README's bash blocks, in order."""
    blocks = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    return [line.strip() for block in blocks for line in block.splitlines()
            if line.strip().startswith("pip install ")]


def test_ci_runs_the_readme_commands():
    commands = _setup_commands()
    assert len(commands) >= 2, "the README must show the install-and-demo and test commands"
    ci = (REPO / ".ci" / "run").read_text()
    demo, tests = commands[0], commands[1]
    assert demo.startswith("pip install . && jaxfuse demo")
    assert "jaxfuse demo" in ci and "pip install . && jaxfuse demo" in ci
    assert tests in ci.splitlines(), f"CI must run exactly {tests!r}"


def test_python_example_runs_and_corrects(data_root):
    block = README.split("## In Python", 1)[1]
    code = re.search(r"```python\n(.*?)```", block, flags=re.S).group(1)
    namespace = {}
    exec(compile(code.replace("../shared/data", str(data_root)), "README.md", "exec"), namespace)
    np, frame, depth, result, ok = (namespace[k] for k in ("np", "frame", "depth", "result", "ok"))
    before = np.median(np.abs(depth - frame.depth)[ok])
    after = np.median(np.abs(result.depth - frame.depth)[ok])
    assert after < 0.3 * before
    assert int(namespace["mask"].sum()) > 2 * len(namespace["cloud"].points)  # densified


def test_readme_test_command_installs_and_lists_every_extra():
    """CI runs the README's test command, so every optional dependency declared is
    installed and tested there; the README's table says what each extra is for."""
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    tests = _setup_commands()[1]
    installed = re.search(r'pip install -e "\.\[([^\]]+)\]"', tests).group(1).split(",")
    assert sorted(installed) == sorted(extras), tests
    for name in extras:
        assert re.search(rf"^\| `{name}` \|", README, flags=re.M), f"README lists no {name}"

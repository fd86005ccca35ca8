"""The README stays true: its set-up commands match .ci/run, its first example runs."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = (REPO / "README.md").read_text()


def test_ci_runs_the_readme_commands():
    commands = re.findall(r"```bash\n\s*(pip install [^\n]+)\n\s*```", README)
    assert len(commands) >= 2, "the README must show the install-and-demo and test commands"
    ci = (REPO / ".ci" / "run").read_text()
    demo, tests = commands[0], commands[1]
    assert demo.startswith("pip install . && jaxfuse demo")
    assert "jaxfuse demo" in ci and "pip install . && jaxfuse demo" in ci
    assert tests in ci.splitlines(), f"CI must run exactly {tests!r}"


def test_short_example_runs_and_corrects():
    block = README.split("## A short example", 1)[1]
    code = re.search(r"```python\n(.*?)```", block, flags=re.S).group(1)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    np, frame, depth, result, ok = (namespace[k] for k in ("np", "frame", "depth", "result", "ok"))
    before = np.median(np.abs(depth - frame.depth)[ok])
    after = np.median(np.abs(result.depth - frame.depth)[ok])
    assert after < 0.3 * before

"""The notebooks: committed executed, with the outputs of their current code, and they
still execute headless on the shared data."""

import os
import runpy
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
EXECUTE = runpy.run_path(str(REPO / "notebooks" / "execute.py"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_committed_outputs_come_from_the_committed_code(path):
    nbformat = pytest.importorskip("nbformat", reason="install the notebooks extra")
    notebook = nbformat.read(path, as_version=4)
    code = [c for c in notebook.cells if c.cell_type == "code"]
    stored = notebook.metadata.get(EXECUTE["KEY"], {}).get("code_sha256")
    fix = "run python notebooks/execute.py " + path.name
    assert stored == EXECUTE["code_hash"](notebook), f"{path.name} is stale: {fix}"
    assert all(c.execution_count for c in code), f"{path.name} has unexecuted cells: {fix}"
    assert any(o.get("data", {}).get("image/png") for c in code for o in c.outputs) or \
        "plt." not in "".join(c.source for c in code), f"{path.name} lost its figures: {fix}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path, data_root, monkeypatch, tmp_path):
    nbformat = pytest.importorskip("nbformat", reason="install the notebooks extra")
    nbclient = pytest.importorskip("nbclient", reason="install the notebooks extra")
    monkeypatch.setenv("JAXFUSE_DATA", str(data_root))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The kernel imports this checkout's jaxfuse even where it is not pip-installed.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        p for p in [str(REPO), os.environ.get("PYTHONPATH", "")] if p))
    notebook = nbformat.read(path, as_version=4)
    for cell in notebook.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    client = nbclient.NotebookClient(notebook, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()

"""The notebook runs top to bottom in a real Jupyter kernel, and holds no copy of the script."""

import ast
import os

import nbformat
from conftest import ROOT, SCRIPT
from nbclient import NotebookClient

NOTEBOOK = ROOT / "notebook.ipynb"


def defined_names(source: str) -> set[str]:
    return {
        node.name
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)
    }


def code_cells(notebook) -> list[str]:
    return [cell.source for cell in notebook.cells if cell.cell_type == "code"]


def test_the_notebook_defines_nothing_the_script_defines():
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    in_notebook = set().union(*(defined_names(source) for source in code_cells(notebook)))
    assert not in_notebook & defined_names(SCRIPT.read_text())
    # and it does use the script: it imports it and shows its source
    joined = "\n".join(code_cells(notebook))
    assert "import dqn_cartpole as dqn" in joined and "inspect.getsource(dqn." in joined


def test_the_notebook_runs_top_to_bottom(monkeypatch):
    monkeypatch.setenv("DQN_NOTEBOOK_QUICK", "1")  # a shorter training run than the committed one
    monkeypatch.delenv("DISPLAY", raising=False)
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}})
    client.execute()  # raises CellExecutionError on the first cell that fails
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {}) or "image/gif" in o.get("data", {})]
    assert len(images) >= 4  # epsilon schedules, reward plot, two animations
    assert os.path.isfile(ROOT / "plots" / "notebook" / "rewards.png")

"""Every notebook under notebooks/ executes in quick mode, and the stored copies carry no outputs."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import nbclient
import nbformat
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
#: The issue's limit for one notebook in quick mode.
QUICK_LIMIT_S = 180
KERNEL = "kukapick-test"


def _ids(path: Path) -> str:
    return path.stem


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 4, [p.name for p in NOTEBOOKS]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids)
def test_stored_notebook_has_cleared_outputs(path: Path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name} cell {index} has outputs"
    first_code = next(cell for cell in notebook.cells if cell.cell_type == "code")
    assert 'os.environ.get("KUKAPICK_QUICK"' in first_code.source, "no quick-mode switch in the first code cell"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids)
def test_notebook_executes_in_quick_mode(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("KUKAPICK_QUICK", "1")
    monkeypatch.setenv("KUKAPICK_WORKDIR", str(tmp_path / "work"))
    # A kernelspec of our own, found first through JUPYTER_PATH, runs the kernel on this very interpreter
    # (whatever python3 kernels the machine has), in a scratch folder so nothing lands in the repository.
    spec = tmp_path / "jupyter" / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "kukapick test", "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    notebook = nbformat.read(path, as_version=4)
    notebook.cells.insert(0, nbformat.v4.new_code_cell("import sys; print(sys.executable)"))
    client = nbclient.NotebookClient(notebook, timeout=QUICK_LIMIT_S, kernel_name=KERNEL,
                                     resources={"metadata": {"path": str(tmp_path)}})
    started = time.perf_counter()
    client.execute()
    elapsed = time.perf_counter() - started
    print(f"{path.name}: {elapsed:.1f} s in quick mode")
    assert elapsed < QUICK_LIMIT_S
    assert notebook.cells[0].outputs[0]["text"].strip() == sys.executable
    errors = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.outputs
              if output.output_type == "error"]
    assert not errors
    assert any(output.get("data", {}).get("image/png") for cell in notebook.cells if cell.cell_type == "code"
               for output in cell.outputs), f"{path.name} shows no figure"

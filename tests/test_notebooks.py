"""Every notebook (a jupytext percent script) executes without error."""

from pathlib import Path

import jupytext
import nbformat
import pytest
from conftest import ROOT
from nbclient import NotebookClient

NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.py"))
# code run after a notebook's cell tagged "parameters": a smaller run of the
# same steps (layouts: one noise seed instead of three, 75 s -> 25 s; every
# seed of the 3 the notebook runs has the twelve-sensor rts error at half the six's)
PARAMETERS = {"layouts": "SEEDS = 1"}


def test_there_are_notebooks():
    assert {p.stem for p in NOTEBOOKS} >= {"tour", "layouts", "own_data"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path: Path, tmp_path):
    nb = jupytext.read(path)
    if path.stem in PARAMETERS:
        at = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
        assert len(at) == 1, "one cell tagged parameters"
        nb.cells.insert(at[0] + 1, nbformat.v4.new_code_cell(PARAMETERS[path.stem]))
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors

"""The notebooks: valid, their code compiles and their imports resolve (default run); every notebook
runs top to bottom (fast mode) and shows its figures (slow tier: a kernel per notebook)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert {p.stem for p in NOTEBOOKS} >= {"fit_ligaments", "batch_sweep", "sensitivity"}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_valid_and_its_code_compiles(path):
    """nbformat's schema; every code cell, as IPython transforms it (``%matplotlib``), compiles; every
    import statement of the notebook runs (the names it takes from neckjax exist)."""
    nbformat = pytest.importorskip("nbformat")
    TransformerManager = pytest.importorskip("IPython.core.inputtransformer2").TransformerManager

    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    cells = [c.source for c in nb.cells if c.cell_type == "code"]
    assert cells
    transform = TransformerManager().transform_cell
    imports = []
    for k, src in enumerate(cells):
        tree = ast.parse(transform(src), filename=f"{path.name}[{k}]")
        imports += [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert imports
    exec(compile(ast.Module(body=imports, type_ignores=[]), path.name, "exec"), {})  # noqa: S102


@pytest.mark.slow  # a kernel each, running the notebook's fits and sweeps: minutes
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("NECKJAX_FAST", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(path, as_version=4)
    # the kernel inherits this process's environment (NECKJAX_FAST)
    nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "the notebook shows no figure"

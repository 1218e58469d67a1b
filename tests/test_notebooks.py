"""Execute every notebooks/*.py (jupytext percent format) with GEN3JAX_SMALL=1 to shrink them."""

import pathlib

import jax
import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("*.py"))
PLOTS = {"01_dynamics.py"}  # notebooks that must show a figure
TIMEOUT_S = 600  # per cell; compile times of the jitted dynamics dominate, ~30 s per notebook in total


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    jupytext = pytest.importorskip("jupytext", reason="jupytext is in the test extra: pip install gen3jax[test]")
    nbclient = pytest.importorskip("nbclient", reason="nbclient is in the test extra: pip install gen3jax[test]")
    monkeypatch.setenv("GEN3JAX_SMALL", "1")  # the kernel inherits this process's environment
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # the kernels share the suite's persistent compilation cache (conftest.py): programs of the same
    # shapes as the unit tests' (notebook 04's small mode) load instead of compiling
    monkeypatch.setenv("GEN3JAX_CACHE_DIR", jax.config.jax_compilation_cache_dir)
    nb = jupytext.read(path)
    client = nbclient.NotebookClient(
        nb, timeout=TIMEOUT_S, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()  # raises CellExecutionError on the first cell that fails
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    if path.name in PLOTS:
        assert any("image/png" in o.get("data", {}) for o in outputs), "no figure shown"


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/*.py not found"

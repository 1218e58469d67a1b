"""Execute every notebooks/*.py (jupytext percent format) with its parameter cell set to ``QUICK = True``."""

import pathlib

import jax
import pytest

NOTEBOOKS = sorted((pathlib.Path(__file__).resolve().parents[1] / "notebooks").glob("*.py"))
PLOTS = {"01_dynamics.py"}  # notebooks that must show a figure
TIMEOUT_S = 600  # per cell; compile times of the jitted dynamics dominate, ~30 s per notebook in total
PARAMETERS = "QUICK = False"
"""How each notebook's parameter cell (tagged ``parameters``, the first code cell) begins."""


def quick(nb) -> None:
    """Set the notebook's parameter cell to ``QUICK = True`` (the test suite's sizes), in place."""
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and "parameters" in code[0].metadata.get("tags", []), "the first code cell must be tagged parameters"
    assert code[0].source.startswith(PARAMETERS), f"the parameter cell must begin {PARAMETERS!r}"
    code[0].source = "QUICK = True\n"


SLOW = ("03_interrupt_and_teach.py", "04_tuning_and_recovery.py")
"""Notebooks in the slow tier (04's gradient program alone compiles for most of a minute here, 03 compiles the
interrupt machine)."""


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.name in SLOW else p for p in NOTEBOOKS],
                         ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    jupytext = pytest.importorskip("jupytext", reason="jupytext is in the test extra: pip install gen3jax[test]")
    nbclient = pytest.importorskip("nbclient", reason="nbclient is in the test extra: pip install gen3jax[test]")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # the kernels share the suite's persistent compilation cache (conftest.py): programs of the same
    # shapes as the unit tests' (notebook 04's small mode) load instead of compiling
    monkeypatch.setenv("GEN3JAX_CACHE_DIR", jax.config.jax_compilation_cache_dir)
    nb = jupytext.read(path)
    quick(nb)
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


def test_quick_rewrites_the_parameter_cell():
    jupytext = pytest.importorskip("jupytext", reason="jupytext is in the test extra: pip install gen3jax[test]")
    text = '# %% tags=["parameters"]\nQUICK = False  # a comment\n\n# %%\nprint(QUICK)\n'
    nb = jupytext.reads(text, fmt="py:percent")
    quick(nb)
    assert [c.source for c in nb.cells] == ["QUICK = True\n", "print(QUICK)"]
    nb = jupytext.reads("# %%\nQUICK = False\n", fmt="py:percent")
    with pytest.raises(AssertionError, match="parameters"):
        quick(nb)

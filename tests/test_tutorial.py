"""The tutorial (docs/tutorial.md, a jupytext Markdown notebook) runs top to bottom.

The fast tests read it as a notebook and check that every code cell is plain Python that
compiles and that every shipped file it names exists; the ``check`` test (``make checks``)
executes the code cells in order in one namespace (matplotlib's Agg backend, in a temporary
folder, as a reader's kernel would) and checks what the tutorial tells the reader it shows.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import epvajax

jupytext = pytest.importorskip("jupytext")

ROOT = Path(__file__).resolve().parent.parent
TUTORIAL = ROOT / "docs" / "tutorial.md"


def _code_cells() -> list[str]:
    nb = jupytext.read(TUTORIAL)
    return [c.source for c in nb.cells if c.cell_type == "code"]


def test_tutorial_is_a_python_notebook():
    nb = jupytext.read(TUTORIAL)
    assert nb.metadata["kernelspec"]["language"] == "python"
    cells = _code_cells()
    assert len(cells) >= 8
    for k, src in enumerate(cells):
        assert not src.lstrip().startswith(("%", "!")), f"cell {k} is not plain Python"
        compile(src, f"{TUTORIAL.name}[cell {k}]", "exec")


def test_tutorial_names_shipped_files():
    text = "\n".join(_code_cells())
    names = re.findall(r"shipped_data\(\s*\"([^\"]+)\"", text)
    assert len(names) >= 4
    for name in names:
        assert epvajax.shipped_data(name).is_file()


@pytest.mark.check
def test_tutorial_runs_top_to_bottom(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "__main__"}
    try:
        for k, src in enumerate(_code_cells()):
            exec(compile(src, f"{TUTORIAL.name}[cell {k}]", "exec"), ns)
        result, report = ns["result"], ns["report"]
        assert ns["train"].n_cycles == 3 and ns["held_out"].op.period_ms == pytest.approx(24)
        # section 3: every truth inside its 95 % interval, as the text says
        for name, est in result.parameters.items():
            lo, hi = est.ci95
            assert lo < ns["truth"][name] < hi, (name, est)
        assert 0.013 < result.rmse_mm < 0.017  # the recordings' 15 um noise
        # section 4: the held-out recording is predicted to its noise
        assert report.consistent is True
        assert report.overall.rmse_ratio == pytest.approx(1.0, abs=0.1)
        assert (tmp_path / "fit_result.json").stat().st_size > 1000
        assert plt.get_fignums(), "the tutorial drew no figure"
    finally:
        plt.close("all")

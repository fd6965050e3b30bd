"""Executes notebooks/partial_amp_loss.ipynb with its small settings (PARTIAL_AMP_NOTEBOOK_SMALL=1)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("gymnasium")

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "partial_amp_loss.ipynb"


def test_notebook_runs_with_small_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("PARTIAL_AMP_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    start = time.monotonic()
    # Run from a scratch directory: the notebook must not rely on the repository as working dir.
    nbclient.NotebookClient(notebook, timeout=120, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    elapsed = time.monotonic() - start

    outputs = "".join(
        out.get("text", "") for cell in notebook.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
    )
    assert "memory-mapped: MemoryMappedTensor" in outputs
    assert "PPO + style: task return" in outputs
    assert elapsed < 90, f"small notebook run took {elapsed:.0f} s"

"""Executes notebooks/reference_policy.ipynb with its small settings (REFERENCE_NOTEBOOK_SMALL=1)."""

from __future__ import annotations

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "reference_policy.ipynb"


def test_reference_notebook_runs_with_small_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("REFERENCE_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")  # figures as outputs
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    # Run from a scratch directory: the notebook finds the repository through the installed package.
    nbclient.NotebookClient(notebook, timeout=180, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = "".join(
        out.get("text", "") for cell in notebook.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
    )
    assert "checkpoints/reference/policy.pt:" in outputs
    assert "mean lin-vel error over 2 envs" in outputs
    assert "duty_factor/FL" in outputs and "correlation/diagonal_pairs" in outputs
    assert "rough mix: 4 episodes" in outputs
    images = [out for cell in notebook.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
              if "image/png" in out.get("data", {})]
    assert len(images) == 3  # tracking, gait diagram, survival by type and level

"""scripts/plot_training.py: one run's curves and the comparison of several runs, from CSVLogger files."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.image
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import plot_training  # noqa: E402  (scripts/ is not a package)


def _log_dir(root: Path, values: dict[str, list[float]], frames_per_iteration: int) -> Path:
    """A CSVLogger-style experiment directory holding ``values`` (scalar name -> one value per iteration)."""
    for name, series in values.items():
        path = root / "scalars" / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{(i + 1) * frames_per_iteration},{v}\n" for i, v in enumerate(series)))
    return root


def test_comparison_draws_one_panel_per_scalar(tmp_path):
    small = _log_dir(tmp_path / "a", {"train/metrics/ee_pos_error": [0.3, 0.29, 0.28], "train/reward": [1, 2, 3]}, 1536)
    large = _log_dir(tmp_path / "b", {"train/metrics/ee_pos_error": [0.33, 0.32]}, 6144)  # no train/reward
    out = plot_training.plot_run_comparison({"a": small, "b": large}, ["train/metrics/ee_pos_error", "train/reward"],
                                            tmp_path / "compare.png", smooth_window=2)
    height, width, _ = matplotlib.image.imread(out).shape
    assert width > height > 100  # two panels side by side
    with pytest.raises(KeyError, match="'train/missing' is in none of the runs"):
        plot_training.plot_run_comparison({"a": small}, ["train/missing"], tmp_path / "x.png")
    with pytest.raises(FileNotFoundError, match="run 'c'"):
        plot_training.plot_run_comparison({"c": tmp_path / "nowhere"}, ["train/reward"], tmp_path / "x.png")
    with pytest.raises(ValueError, match="smooth_window=0"):
        plot_training.plot_run_comparison({"a": small}, ["train/reward"], tmp_path / "x.png", smooth_window=0)


def test_single_run_curves(tmp_path):
    run = _log_dir(tmp_path / "run", {"train/reward": [1.0, 1.5, 2.0], "train/episode_length": [10, 20, 30]}, 32)
    assert plot_training.plot_training_curves(run, tmp_path / "curves.png").is_file()

"""scripts/plot_training.py: one run's curves and the comparison of several runs, from CSVLogger files."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib.image
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import plot_checkpoint_evaluations  # noqa: E402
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


def _evaluation(path: Path, iteration: int, survival: float, by_type: dict[str, float] | None, *,
                seed: int = 1, init_from: str = "runs/a.pt") -> Path:
    """An evaluate_reference.py-shaped report of the rough mix (512 episodes) with the given figures."""
    def rate(mean: float) -> dict:
        return {"mean": mean, "ci95": 0.04, "n": 512, "wilson95": [mean - 0.04, min(mean + 0.04, 1.0)]}

    rough = {"survival_rate": rate(survival), "lin_vel_error": {"mean": 0.2 + iteration / 1e5, "ci95": 0.01},
             "ee_pos_error": {"mean": 0.07, "ci95": 0.002},
             "settled": {"lin_vel_error": {"mean": None, "ci95": None, "n": 0}}}
    if by_type is not None:
        rough["survival_by_terrain_type"] = {name: rate(value) for name, value in by_type.items()}
    path.write_text(json.dumps({
        "checkpoint_meta": {"iterations": iteration, "init_from": {"path": init_from}},
        "settings": {"num_episodes": 512, "num_envs": 64, "physics": "training", "seed": seed,
                     "episode_length_s": 20.0, "rough_tiles": "tile_schedule"},
        "results": {"rough": rough}}))
    return path


def test_checkpoint_evaluations_of_the_rough_mix(tmp_path, capsys):
    reports = [_evaluation(tmp_path / "b.json", 200, 0.75, {"grid_boxes": 0.5, "sine_waves": 0.9}),
               _evaluation(tmp_path / "a.json", 100, 0.70, None),  # an older report without the split
               _evaluation(tmp_path / "c.json", 300, 0.65, {"grid_boxes": 0.4})]
    out = tmp_path / "survival.png"
    plot_checkpoint_evaluations.main([str(p) for p in reports] + ["--out", str(out)])
    table = capsys.readouterr().out.splitlines()[1:4]
    assert [line.split()[:2] for line in table] == [["100", "70.0"], ["200", "75.0"], ["300", "65.0"]]
    assert [line.split()[-2] for line in table] == ["0.201", "0.202", "0.203"]
    height, width, _ = matplotlib.image.imread(out).shape
    assert width > 3 * height
    single = tmp_path / "single.png"
    plot_checkpoint_evaluations.main([str(reports[0]), "--out", str(single)])
    assert single.is_file()
    other_run = _evaluation(tmp_path / "d.json", 400, 0.7, None, init_from="runs/other.pt")
    with pytest.raises(ValueError, match=r"d.json and .*b.json come from different runs .*'runs/other.pt'"):
        plot_checkpoint_evaluations.load_evaluations([reports[0], other_run], "rough")
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match=r"cannot read evaluation .*broken.json"):
        plot_checkpoint_evaluations.load_evaluations([broken], "rough")
    no_iteration = json.loads(reports[0].read_text())
    no_iteration["checkpoint_meta"]["iterations"] = None
    (tmp_path / "none.json").write_text(json.dumps(no_iteration))
    with pytest.raises(ValueError, match=r"none.json: checkpoint_meta.iterations is None"):
        plot_checkpoint_evaluations.load_evaluations([tmp_path / "none.json"], "rough")
    with pytest.raises(ValueError, match="no evaluation files given"):
        plot_checkpoint_evaluations.load_evaluations([], "rough")

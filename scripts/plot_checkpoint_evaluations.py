"""Plots ``evaluate_reference.py`` figures of several checkpoints against their iteration, as one PNG.

Neighbouring checkpoints of one run can differ by more than a 512-episode evaluation's interval, so a policy is
picked among several by evaluation; this shows the candidates side by side: survival with its Wilson 95 %
interval (overall and per terrain type on the rough mix) and the lin-vel and EE errors with their 95 % CIs.

Run: ``python scripts/plot_checkpoint_evaluations.py outputs/v57s_*_rough.json --terrain rough --out survival.png``
(one JSON per checkpoint of one run, all evaluated with the same episodes: the script refuses files whose
episode count, envs, physics, seed, episode length or tile protocol differ, checkpoints of different runs (another
warm-start source) and two files of one iteration).
"""

from __future__ import annotations

import argparse
import json
import pathlib
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from plot_training import save_figure  # noqa: E402  (scripts/ is on sys.path when run)

#: Settings that must agree between the evaluations of one plot (``settings`` of the evaluation JSON).
#: (The rough tile schedule depends on ``num_envs`` too, so the same seed with other envs means other episodes.)
COMPARABLE_SETTINGS = ("num_episodes", "num_envs", "physics", "seed", "episode_length_s", "rough_tiles")
#: Error panels: result key -> axis label.
ERROR_PANELS = {"lin_vel_error": "lin-vel error (m/s)", "ee_pos_error": "EE position error (m)"}


def load_evaluations(paths: Sequence[pathlib.Path], terrain: str) -> list[dict]:
    """The evaluations of ``terrain`` in ``paths``, sorted by checkpoint iteration, with comparable settings."""
    rows = [_read_evaluation(pathlib.Path(path), terrain) for path in paths]
    if not rows:
        raise ValueError("no evaluation files given")
    reference = rows[0]
    for row in rows[1:]:
        for key in COMPARABLE_SETTINGS:
            if row["settings"].get(key) != reference["settings"].get(key):
                raise ValueError(
                    f"settings differ: {key} = {row['settings'].get(key)!r} in {row['path']} but "
                    f"{reference['settings'].get(key)!r} in {reference['path']}; compare like with like"
                )
        # A resume keeps the run's warm-start record, a new warm start changes it: two records, two runs.
        if row["init_from"] != reference["init_from"]:
            raise ValueError(
                f"{row['path']} and {reference['path']} come from different runs (warm-started from "
                f"{_source(row)!r} and {_source(reference)!r}); plot one run at a time"
            )
    by_iteration: dict[int, list[str]] = {}
    for row in rows:
        by_iteration.setdefault(row["iteration"], []).append(row["path"])
    repeated = {i: files for i, files in sorted(by_iteration.items()) if len(files) > 1}
    if repeated:
        raise ValueError(f"more than one evaluation of one iteration: {repeated}; give one file per checkpoint")
    return sorted(rows, key=lambda row: row["iteration"])


def _read_evaluation(path: pathlib.Path, terrain: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"cannot read evaluation {path}: {error}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not an evaluate_reference.py output: it holds a {type(data).__name__}")
    for key in ("checkpoint_meta", "settings", "results"):
        if not isinstance(data.get(key), dict):
            raise ValueError(f"{path} is not an evaluate_reference.py output: it has no {key!r} mapping")
    iteration = data["checkpoint_meta"].get("iterations")
    if isinstance(iteration, bool) or not isinstance(iteration, int):
        raise ValueError(f"{path}: checkpoint_meta.iterations is {iteration!r}, not an iteration count")
    if terrain not in data["results"]:
        raise ValueError(f"{path} has no {terrain!r} results; it has {sorted(data['results'])}")
    return {"path": str(path), "iteration": iteration, "init_from": data["checkpoint_meta"].get("init_from"),
            "settings": data["settings"], "result": data["results"][terrain]}


def _source(row: dict) -> str | None:
    init_from = row["init_from"]
    return init_from.get("path") if isinstance(init_from, dict) else init_from


def _wilson_bars(entries: Sequence[dict]) -> tuple[np.ndarray, np.ndarray]:
    means = np.array([e["mean"] for e in entries]) * 100
    bounds = np.array([e["wilson95"] for e in entries]) * 100
    return means, np.stack([means - bounds[:, 0], bounds[:, 1] - means])


def plot_evaluations(rows: Sequence[dict], terrain: str, out: pathlib.Path) -> pathlib.Path:
    """Survival (and survival by terrain type, if present) and tracking errors against iteration."""
    iterations = np.array([row["iteration"] for row in rows])
    fig, axes = plt.subplots(1, 1 + len(ERROR_PANELS), figsize=(6.5 + 5.5 * len(ERROR_PANELS), 4.2),
                             gridspec_kw={"width_ratios": [1.4] + [1] * len(ERROR_PANELS)})
    survival_axis = axes[0]
    means, bars = _wilson_bars([row["result"]["survival_rate"] for row in rows])
    survival_axis.errorbar(iterations, means, yerr=bars, fmt="o-", color="k", capsize=3, label="all (Wilson 95 %)")
    def by_type(row: dict) -> dict:
        return row["result"].get("survival_by_terrain_type") or {}

    for name in sorted(set().union(*(by_type(row) for row in rows))):
        present = [row for row in rows if name in by_type(row)]
        x = [row["iteration"] for row in present]
        survival_axis.plot(x, [by_type(row)[name]["mean"] * 100 for row in present], ".--", alpha=0.7, label=name)
    survival_axis.set(xlabel="iteration", ylabel="survival (%)", title=f"{terrain}: survival")
    survival_axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # outside: never on the points
    for axis, (key, label) in zip(axes[1:], ERROR_PANELS.items()):
        for source, style, name in ((lambda r: r[key], "o-", "whole episodes"),
                                    (lambda r: r.get("settled", {}).get(key), "s--", "settled steps")):
            entries = [(row["iteration"], source(row["result"])) for row in rows]
            # Undefined figures (no settled step in a short episode) have mean None; a lone value has no CI.
            entries = [(i, e) for i, e in entries if e is not None and e.get("mean") is not None]
            if entries:
                x, values = zip(*entries)
                spread = [np.nan if e.get("ci95") is None else e["ci95"] for e in values]
                axis.errorbar(x, [e["mean"] for e in values], yerr=spread, fmt=style, capsize=3, label=name)
        axis.set(xlabel="iteration", ylabel=label, title=f"{terrain}: {label.split(' (')[0]}")
        axis.legend(fontsize=8)
    seed = rows[0]["settings"].get("seed")
    episodes = rows[0]["settings"].get("num_episodes")
    fig.suptitle(f"{len(rows)} checkpoints, {episodes} episodes each, seed {seed}")
    return save_figure(fig, out)


def _figure(result: dict, key: str) -> str:
    mean = (result.get(key) or {}).get("mean")
    return "  n/a" if mean is None else f"{mean:.3f}"


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: evaluation JSONs, the terrain to plot, the output PNG; prints a table too."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("evaluations", nargs="+", type=pathlib.Path, help="evaluate_reference.py JSON outputs")
    parser.add_argument("--terrain", default="rough", help="which terrain's results to plot (default: rough)")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="PNG to write")
    args = parser.parse_args(argv)
    rows = load_evaluations(args.evaluations, args.terrain)
    print(f"{'iteration':>9}  survival % (Wilson 95 %)   lin-vel   EE")
    for row in rows:
        result = row["result"]
        low, high = (100 * b for b in result["survival_rate"]["wilson95"])
        print(f"{row['iteration']:>9}  {100 * result['survival_rate']['mean']:5.1f} ({low:.1f}-{high:.1f})"
              f"         {_figure(result, 'lin_vel_error')}     {_figure(result, 'ee_pos_error')}")
    plot_evaluations(rows, args.terrain, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

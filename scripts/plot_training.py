"""Plots a training run's CSV logs (TorchRL ``CSVLogger`` layout) as one PNG of curves, or compares runs.

Run: ``python scripts/plot_training.py runs/reference/logs/reference --out checkpoints/reference/training_curves.png``;
several runs, one panel per scalar, one line per run, against env steps:
``python scripts/plot_training.py --compare v33=runs/reference_v33/logs/reference v35=runs/reference_v35/logs/reference
--scalars train/metrics/ee_pos_error train/metrics/lin_vel_error --out compare.png``
"""

from __future__ import annotations

import argparse
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: Panels: title -> scalar names (paths under ``scalars/`` without ``.csv``).
PANELS: dict[str, tuple[str, ...]] = {
    "episode": ("train/episode_return", "train/episode_length"),
    "reward per step": ("train/reward",),
    "tracking terms": tuple(f"train/reward_terms/track_{n}" for n in ("lin_vel", "yaw_rate", "heading", "ee_pos", "ee_ori")),
    "tracking errors": tuple(f"train/metrics/{n}" for n in ("lin_vel_error", "ang_vel_error", "heading_error", "ee_pos_error")),
    "posture terms": tuple(f"train/reward_terms/{n}" for n in ("flat_orientation", "base_height", "hip_deviation", "stand_still")),
    "terrain / termination": ("train/terrain_level", "train/termination_rate"),
}


def read_scalar(log_dir: pathlib.Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(steps, values) of one logged scalar, or None if it was not logged."""
    path = log_dir / "scalars" / f"{name}.csv"
    if not path.is_file() or path.stat().st_size == 0:
        return None
    data = np.loadtxt(path, delimiter=",", ndmin=2)
    return data[:, 0], data[:, 1]


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (NaNs ignored)."""
    if window <= 1 or len(values) < window:
        return values
    out = np.empty_like(values)
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1) : i + 1]
        out[i] = np.nanmean(chunk) if np.isfinite(chunk).any() else np.nan
    return out


def plot_training_curves(log_dir: pathlib.Path, out: pathlib.Path, smooth_window: int = 10) -> pathlib.Path:
    """Writes the panels of :data:`PANELS` for the CSV experiment ``log_dir`` to the PNG ``out``."""
    log_dir, out = pathlib.Path(log_dir), pathlib.Path(out)
    if not (log_dir / "scalars").is_dir():
        raise FileNotFoundError(f"{log_dir} has no scalars/ directory (expected a CSVLogger experiment dir)")
    if smooth_window < 1:
        raise ValueError(f"smooth_window={smooth_window} must be >= 1")
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (title, names) in zip(axes.ravel(), PANELS.items()):
        for name in names:
            series = read_scalar(log_dir, name)
            if series is None:
                continue
            steps, values = series
            ax.plot(steps / 1e6, smooth(values, smooth_window), label=name.split("/")[-1])
        _style_panel(ax, title)
    return save_figure(fig, out)


def _style_panel(ax: plt.Axes, title: str, fontsize: float | None = None) -> None:
    ax.set_title(title, fontsize=fontsize)
    ax.set_xlabel("env steps (M)")
    ax.grid(alpha=0.3)
    if ax.get_lines():
        ax.legend(fontsize=7)
    else:  # none of the panel's scalars is in this run's logs: say so rather than draw an empty frame
        ax.text(0.5, 0.5, "not logged", transform=ax.transAxes, ha="center", va="center", color="0.5")


def save_figure(fig: plt.Figure, out: pathlib.Path) -> pathlib.Path:
    """Lays ``fig`` out, writes it to ``out`` (creating its folder) at the scripts' common dpi, closes it."""
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_run_comparison(log_dirs: dict[str, pathlib.Path], scalars: list[str], out: pathlib.Path,
                        smooth_window: int = 50) -> pathlib.Path:
    """One panel per scalar of ``scalars``, one line per run of ``log_dirs`` (label -> experiment dir), to ``out``."""
    out = pathlib.Path(out)
    if not log_dirs or not scalars:
        raise ValueError(f"need at least one run and one scalar, got runs {list(log_dirs)} and scalars {scalars}")
    if smooth_window < 1:
        raise ValueError(f"smooth_window={smooth_window} must be >= 1")
    for label, log_dir in log_dirs.items():
        if not (pathlib.Path(log_dir) / "scalars").is_dir():
            raise FileNotFoundError(f"run {label!r}: {log_dir} has no scalars/ directory")
    columns = min(3, len(scalars))
    rows = -(-len(scalars) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(5 * columns, 3.6 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), scalars):
        found = False
        for index, (label, log_dir) in enumerate(log_dirs.items()):
            series = read_scalar(pathlib.Path(log_dir), name)
            if series is None:
                continue
            found = True
            steps, values = series
            # One colour per run in every panel, also where a run lacks the scalar.
            ax.plot(steps / 1e6, smooth(values, smooth_window), label=label, color=f"C{index % 10}")
        if not found:
            raise KeyError(f"scalar {name!r} is in none of the runs {list(log_dirs)}")
        _style_panel(ax, name, fontsize=9)
    for ax in axes.ravel()[len(scalars):]:
        ax.set_visible(False)
    return save_figure(fig, out)


def _labelled_dir(text: str) -> tuple[str, pathlib.Path]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"{text!r}: give LABEL=LOG_DIR")
    return label, pathlib.Path(path)


def main() -> None:
    """Writes the curves PNG (one run) or the comparison PNG (``--compare``)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("log_dir", type=pathlib.Path, nargs="?", help="the logger's experiment directory (holds scalars/)")
    parser.add_argument("--compare", type=_labelled_dir, nargs="+", metavar="LABEL=LOG_DIR",
                        help="runs to compare (instead of log_dir)")
    parser.add_argument("--scalars", nargs="+", help="with --compare: the scalars to plot (e.g. train/metrics/ee_pos_error)")
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--smooth", type=int, default=None, help="moving-average window (iterations; 10, 50 with --compare)")
    args = parser.parse_args()
    if (args.log_dir is None) == (args.compare is None):
        parser.error("give either log_dir or --compare")
    if args.compare is not None:
        if not args.scalars:
            parser.error("--compare needs --scalars")
        written = plot_run_comparison(dict(args.compare), args.scalars, args.out, args.smooth or 50)
    else:
        written = plot_training_curves(args.log_dir, args.out, args.smooth or 10)
    print(f"wrote {written}")


if __name__ == "__main__":
    main()

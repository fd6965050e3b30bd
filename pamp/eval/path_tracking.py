"""Path-tracking evaluation: run a command source against a cart plant along a path, measure, plot.

The paper's "Path Tracking" experiment drives the learned policy with the Stanley controller along
BeatPath, RiverPath and SincPath from randomised initial states and reports the mean cross-track
error averaged over five runs, with plots of actual vs target trajectory (velocity arrows) and of
the cross-track error along the path. :func:`run_path_tracking` works with any :class:`CartPlant`:
the kinematic cart model now, the MuJoCo cart env later.

The cross-track error is measured here, independently of the command source, with its own
:class:`pamp.control.paths.ClosestPointTracker` (signed, positive left of the path); the mean
cross-track error of a run is the mean of its absolute value over all steps, the initial
convergence included (the paper attributes part of its error to the randomised start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pamp.control.config import DEFAULT_GOAL_TOLERANCE, CartPose
from pamp.control.paths import ClosestPointTracker, PlanarPath
from pamp.control.stanley import CommandSource

#: Mean cross-track errors (m, five runs each) the paper reports for Partial AMP + Stanley in IsaacLab.
PAPER_MEAN_CROSS_TRACK_ERROR: dict[str, float] = {"BeatPath": 0.1238, "RiverPath": 0.0112, "SincPath": 0.0885}

# Two-sided 95% Student-t quantiles t_{0.975, df} for df = 1..30 (standard statistical tables).
_T_975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)
_Z_975 = 1.959963984540054
#: Arc position (m) after which the start offset has been corrected, for the "settled" error figure.
SETTLE_ARC_POSITION: float = 2.0


@runtime_checkable
class CartPlant(Protocol):
    """Anything that executes (speed, yaw-rate) commands and reports the cart pose, at period ``dt`` (s)."""

    dt: float

    def reset(self, pose: CartPose) -> CartPose:
        """Place the cart at (or near) ``pose``; returns the actual pose."""

    def step(self, v_cmd: float, omega_cmd: float) -> CartPose:
        """Apply the command for one period; returns the new pose."""


@dataclass(frozen=True)
class PathTrackingResult:
    """One path-tracking run: N control steps, N + 1 poses."""

    path_name: str
    dt: float
    #: (N + 1,) time of each pose (s).
    times: np.ndarray
    #: (N + 1, 4) cart poses: x, y, yaw, speed.
    poses: np.ndarray
    #: (N, 2) commands: forward speed (m/s), yaw rate (rad/s).
    commands: np.ndarray
    #: (N + 1,) closest path parameter and its arc position (m) for each pose.
    path_parameters: np.ndarray
    arc_positions: np.ndarray
    #: (N + 1,) signed cross-track error (m, positive left of the path).
    cross_track_errors: np.ndarray
    #: Whether the end of the path was reached before ``max_time``.
    reached_end: bool

    @property
    def positions(self) -> np.ndarray:
        """(N + 1, 2) cart positions."""
        return self.poses[:, :2]

    @property
    def duration(self) -> float:
        """Time of the last pose (s)."""
        return float(self.times[-1])

    @property
    def mean_cross_track_error(self) -> float:
        """Mean absolute cross-track error over the run (m)."""
        return float(np.mean(np.abs(self.cross_track_errors)))

    @property
    def max_cross_track_error(self) -> float:
        """Largest absolute cross-track error over the run (m)."""
        return float(np.max(np.abs(self.cross_track_errors)))

    def mean_cross_track_error_after(self, arc_position: float) -> float:
        """Mean absolute cross-track error over the steps whose closest point lies beyond ``arc_position`` (m).

        Separates the error while following the path from the initial convergence; nan if no step qualifies.
        """
        beyond = self.arc_positions > arc_position
        return float(np.mean(np.abs(self.cross_track_errors[beyond]))) if beyond.any() else math.nan

    def summary(self) -> dict[str, float | bool | str]:
        """Scalar figures of the run, for JSON."""
        return {
            "path": self.path_name,
            "mean_cross_track_error": self.mean_cross_track_error,
            f"mean_cross_track_error_after_{SETTLE_ARC_POSITION:g}m": self.mean_cross_track_error_after(SETTLE_ARC_POSITION),
            "max_cross_track_error": self.max_cross_track_error,
            "duration": self.duration,
            "reached_end": self.reached_end,
            "start_pose": self.poses[0].tolist(),
        }


@dataclass(frozen=True)
class TrackingSummary:
    """Mean cross-track error over several runs with its 95% confidence half-width."""

    num_runs: int
    mean: float
    ci95: float
    max: float
    per_run_mean: tuple[float, ...]
    all_reached_end: bool

    def as_dict(self) -> dict[str, object]:
        """Plain-dict form for JSON (an undefined confidence interval, from one run, becomes None)."""
        return {
            "num_runs": self.num_runs,
            "mean_cross_track_error": self.mean,
            "ci95": None if math.isnan(self.ci95) else self.ci95,
            "max_cross_track_error": self.max,
            "per_run_mean_cross_track_error": list(self.per_run_mean),
            "all_reached_end": self.all_reached_end,
        }


def default_start_pose(path: PlanarPath) -> CartPose:
    """On the path start, facing along the path, at rest."""
    return CartPose(*map(float, path.position(path.t_min)), float(path.heading(path.t_min)))


def random_start_pose(
    path: PlanarPath, rng: np.random.Generator, *, max_lateral_offset: float = 0.3, max_heading_offset: float = 0.3
) -> CartPose:
    """Path start displaced sideways by U(-a, a) m and turned by U(-b, b) rad, at rest."""
    for name, value in (("max_lateral_offset", max_lateral_offset), ("max_heading_offset", max_heading_offset)):
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"random_start_pose {name} must be a finite number >= 0, got {value!r}")
    start = path.position(path.t_min) + rng.uniform(-max_lateral_offset, max_lateral_offset) * path.left_normal(path.t_min)
    yaw = float(path.heading(path.t_min)) + rng.uniform(-max_heading_offset, max_heading_offset)
    return CartPose(float(start[0]), float(start[1]), yaw)


def run_path_tracking(
    plant: CartPlant,
    controller: CommandSource,
    path: PlanarPath,
    *,
    max_time: float,
    start_pose: CartPose | None = None,
    goal_tolerance: float = DEFAULT_GOAL_TOLERANCE,
) -> PathTrackingResult:
    """Drive ``plant`` with ``controller`` from ``start_pose`` (default: on the path start) until the path end or ``max_time``."""
    if not isinstance(plant, CartPlant):
        raise TypeError(f"plant must have dt, reset(pose) and step(v_cmd, omega_cmd), got {type(plant).__name__}")
    if not isinstance(controller, CommandSource):
        raise TypeError(f"controller must have reset(pose) and __call__(pose), got {type(controller).__name__}")
    if not isinstance(path, PlanarPath):
        raise TypeError(f"path must be a PlanarPath, got {type(path).__name__}")
    if not (math.isfinite(max_time) and max_time > 0.0):
        raise ValueError(f"max_time must be a finite number > 0, got {max_time!r}")
    if not (math.isfinite(goal_tolerance) and goal_tolerance > 0.0):
        raise ValueError(f"goal_tolerance must be a finite number > 0, got {goal_tolerance!r}")
    dt = float(plant.dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"plant.dt must be a finite number > 0, got {plant.dt!r}")

    pose = plant.reset(default_start_pose(path) if start_pose is None else start_pose)
    controller.reset(pose)
    tracker = ClosestPointTracker(path)
    tracker.reset(pose.position)

    poses, commands, parameters, arcs, errors = [], [], [], [], []

    def record(p: CartPose) -> None:
        poses.append((p.x, p.y, p.yaw, p.speed))
        parameters.append(tracker.parameter)
        arcs.append(tracker.arc_position)
        errors.append(path.cross_track_error(p.position, tracker.parameter))

    record(pose)
    reached_end = tracker.remaining_arc_length <= goal_tolerance
    for _ in range(int(math.ceil(max_time / dt - 1e-9))):
        if reached_end:
            break
        v_cmd, omega_cmd = controller(pose)
        commands.append((float(v_cmd), float(omega_cmd)))
        pose = plant.step(float(v_cmd), float(omega_cmd))
        tracker.update(pose.position)
        record(pose)
        reached_end = tracker.remaining_arc_length <= goal_tolerance

    return PathTrackingResult(
        path_name=path.name,
        dt=dt,
        times=dt * np.arange(len(poses), dtype=np.float64),
        poses=np.asarray(poses, dtype=np.float64),
        commands=np.asarray(commands, dtype=np.float64).reshape(-1, 2),
        path_parameters=np.asarray(parameters, dtype=np.float64),
        arc_positions=np.asarray(arcs, dtype=np.float64),
        cross_track_errors=np.asarray(errors, dtype=np.float64),
        reached_end=bool(reached_end),
    )


def student_t_975(degrees_of_freedom: int) -> float:
    """Two-sided 95% Student-t quantile: table up to 30 dof, Cornish-Fisher expansion beyond (error < 1e-4)."""
    if not (isinstance(degrees_of_freedom, (int, np.integer)) and degrees_of_freedom >= 1):
        raise ValueError(f"degrees_of_freedom must be an integer >= 1, got {degrees_of_freedom!r}")
    if degrees_of_freedom <= len(_T_975):
        return _T_975[degrees_of_freedom - 1]
    z, nu = _Z_975, float(degrees_of_freedom)
    g1 = (z**3 + z) / 4.0
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96.0
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384.0
    return z + g1 / nu + g2 / nu**2 + g3 / nu**3


def confidence_interval_95(values: Sequence[float]) -> tuple[float, float]:
    """(mean, 95% half-width) of ``values`` with the Student-t interval; the half-width is nan for one value."""
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.size == 0:
        raise ValueError("confidence_interval_95 needs at least one value, got none")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"confidence_interval_95 needs finite values, got {array.tolist()}")
    mean = float(np.mean(array))
    if array.size == 1:
        return mean, math.nan
    half_width = student_t_975(array.size - 1) * float(np.std(array, ddof=1)) / math.sqrt(array.size)
    return mean, half_width


def aggregate_runs(results: Sequence[PathTrackingResult]) -> TrackingSummary:
    """Mean over runs of the per-run mean cross-track error, with its 95% confidence half-width."""
    results = tuple(results)
    if not results:
        raise ValueError("aggregate_runs needs at least one PathTrackingResult, got none")
    names = {r.path_name for r in results}
    if len(names) != 1:
        raise ValueError(f"aggregate_runs needs runs on one path, got paths {sorted(names)}")
    per_run = tuple(r.mean_cross_track_error for r in results)
    mean, ci95 = confidence_interval_95(per_run)
    return TrackingSummary(
        num_runs=len(results),
        mean=mean,
        ci95=ci95,
        max=max(r.max_cross_track_error for r in results),
        per_run_mean=per_run,
        all_reached_end=all(r.reached_end for r in results),
    )


def plot_path_tracking(
    results: PathTrackingResult | Sequence[PathTrackingResult],
    path: PlanarPath,
    file: str | Path,
    *,
    title: str | None = None,
    arrow_spacing: float = 0.6,
) -> Path:
    """Save a PNG: actual vs target trajectory with velocity arrows (first run), and cross-track error along the path."""
    runs = (results,) if isinstance(results, PathTrackingResult) else tuple(results)
    if not runs:
        raise ValueError("plot_path_tracking needs at least one PathTrackingResult, got none")
    if not (math.isfinite(arrow_spacing) and arrow_spacing > 0.0):
        raise ValueError(f"arrow_spacing must be a finite number > 0, got {arrow_spacing!r}")
    file = Path(file)
    file.parent.mkdir(parents=True, exist_ok=True)

    target = path.position(path.sample_parameters(800))
    everything = np.concatenate([target] + [run.positions for run in runs])
    extent = np.ptp(everything, axis=0) + 0.4  # the plot margins below
    # Size the trajectory panel to the path's aspect ratio so an equal-aspect plot fills it.
    width = 10.0
    xy_height = float(np.clip(0.85 * width * extent[1] / extent[0], 2.0, 7.0))
    fig = Figure(figsize=(width, xy_height + 3.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax_xy, ax_err = fig.subplots(2, 1, height_ratios=(xy_height, 3.0))

    ax_xy.plot(target[:, 0], target[:, 1], ":", color="tab:green", lw=2.5, label="target path")
    for i, run in enumerate(runs):
        ax_xy.plot(*run.positions.T, color="tab:orange", lw=1.4 if i == 0 else 0.8, alpha=1.0 if i == 0 else 0.45,
                   label=(f"actual trajectories ({len(runs)} runs)" if len(runs) > 1 else "actual trajectory") if i == 0 else None)
        ax_xy.plot(*run.positions[0], "o", color="tab:orange", ms=5 if i == 0 else 3, alpha=1.0 if i == 0 else 0.45)
    first = runs[0]
    travelled = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(first.positions, axis=0), axis=1))))
    marks = np.searchsorted(travelled, np.arange(0.0, travelled[-1], arrow_spacing))
    yaw, speed = first.poses[marks, 2], first.poses[marks, 3]
    # Arrows 0.6 s of travel long (0.3 m at 0.5 m/s), drawn above the trajectories.
    ax_xy.quiver(first.poses[marks, 0], first.poses[marks, 1], speed * np.cos(yaw), speed * np.sin(yaw),
                 color="tab:blue", angles="xy", scale_units="xy", scale=1.0 / 0.6, width=0.0035, zorder=4,
                 label="velocity (run 0)")
    low, high = everything.min(axis=0) - 0.2, everything.max(axis=0) + 0.2
    ax_xy.set_xlim(low[0], high[0])
    ax_xy.set_ylim(low[1], high[1])
    ax_xy.set_aspect("equal", adjustable="box")
    ax_xy.set_xlabel("x (m)")
    ax_xy.set_ylabel("y (m)")
    ax_xy.grid(alpha=0.3)
    ax_xy.legend(loc="best", fontsize=8)

    for i, run in enumerate(runs):
        ax_err.plot(run.arc_positions, run.cross_track_errors, lw=1.4 if i == 0 else 0.8,
                    alpha=1.0 if i == 0 else 0.5, label=f"run {i} (mean |e| {run.mean_cross_track_error:.3f} m)")
    ax_err.axhline(0.0, color="k", lw=0.6)
    ax_err.set_xlim(0.0, path.length)
    ax_err.set_xlabel("arc length along the path of the closest point (m)")
    ax_err.set_ylabel("cross-track error (m, + = left)")
    ax_err.grid(alpha=0.3)
    ax_err.legend(loc="best", fontsize=7, ncols=min(len(runs), 3))

    summary = aggregate_runs(runs)
    ci = "" if math.isnan(summary.ci95) else f" +- {summary.ci95:.4f}"
    fig.suptitle(title or f"{path.name}: mean cross-track error {summary.mean:.4f}{ci} m over {summary.num_runs} run(s)")
    fig.savefig(file, dpi=110)
    return file

"""Evaluation: path tracking (runs, error statistics, plots)."""

from pamp.eval.path_tracking import (
    PAPER_MEAN_CROSS_TRACK_ERROR,
    SETTLE_ARC_POSITION,
    CartPlant,
    PathTrackingResult,
    TrackingSummary,
    aggregate_runs,
    confidence_interval_95,
    default_start_pose,
    plot_path_tracking,
    random_start_pose,
    run_path_tracking,
    student_t_975,
)

__all__ = [
    "PAPER_MEAN_CROSS_TRACK_ERROR",
    "SETTLE_ARC_POSITION",
    "CartPlant",
    "PathTrackingResult",
    "TrackingSummary",
    "aggregate_runs",
    "confidence_interval_95",
    "default_start_pose",
    "plot_path_tracking",
    "random_start_pose",
    "run_path_tracking",
    "student_t_975",
]

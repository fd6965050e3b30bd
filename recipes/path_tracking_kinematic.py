"""Stanley path following on the paper's three evaluation paths with the kinematic cart model.

For each of BeatPath, RiverPath and SincPath, runs the controller from ``--runs`` randomised
starts (sideways offset and yaw offset, the same starts for every variant), once with the paper's
controller (no look-ahead) and once with the curvature look-ahead, and writes to ``--out-dir``:

* ``<Path>_<variant>.png``: actual vs target trajectory with velocity arrows, cross-track error
  along the path (all runs);
* ``path_tracking_kinematic.json``: per-run and aggregated cross-track errors (mean over runs,
  95% confidence half-width), the settings, the controller configs and the paper's numbers.

Usage (from the repository root, with the package importable, e.g. ``pip install -e .``)::

    python recipes/path_tracking_kinematic.py --out-dir outputs/path_tracking_kinematic
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pamp.control import KinematicCart, StanleyConfig, StanleyController, evaluation_paths
from pamp.control.kinematic_cart import DEFAULT_DT
from pamp.eval import (
    PAPER_MEAN_CROSS_TRACK_ERROR,
    SETTLE_ARC_POSITION,
    aggregate_runs,
    plot_path_tracking,
    random_start_pose,
    run_path_tracking,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out-dir", type=Path, default=Path("outputs/path_tracking_kinematic"))
    parser.add_argument("--runs", type=int, default=5, help="runs per path (the paper averages five)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dt", type=float, default=DEFAULT_DT, help="control period (s); the paper's policy runs at 60 Hz")
    parser.add_argument("--max-time", type=float, default=120.0, help="time limit per run (s)")
    parser.add_argument("--max-lateral-offset", type=float, default=0.3, help="start offset U(-a, a) sideways (m)")
    parser.add_argument("--max-heading-offset", type=float, default=0.3, help="start yaw offset U(-b, b) (rad)")
    parser.add_argument("--no-lookahead", action="store_true", help="run only the paper's controller")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"--runs must be >= 1, got {args.runs}")
    return args


def main(argv: list[str] | None = None) -> dict:
    """Run every path and variant, write the PNGs and the JSON; returns the JSON content."""
    args = parse_args(argv)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    variants = {"stanley": StanleyConfig()}
    if not args.no_lookahead:
        variants["stanley_lookahead"] = StanleyConfig().with_lookahead()

    rng = np.random.default_rng(args.seed)
    report: dict = {
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "configs": {name: asdict(cfg) for name, cfg in variants.items()},
        "paper_mean_cross_track_error": PAPER_MEAN_CROSS_TRACK_ERROR,
        "paths": {},
    }
    for path in evaluation_paths():
        starts = [
            random_start_pose(path, rng, max_lateral_offset=args.max_lateral_offset,
                              max_heading_offset=args.max_heading_offset)
            for _ in range(args.runs)
        ]
        entry: dict = {"length": path.length, "variants": {}}
        for name, config in variants.items():
            results = []
            for start in starts:
                cart = KinematicCart(args.dt)
                controller = StanleyController(path, config, dt=cart.dt)
                results.append(run_path_tracking(cart, controller, path, max_time=args.max_time, start_pose=start))
            summary = aggregate_runs(results)
            png = plot_path_tracking(results, path, args.out_dir / f"{path.name}_{name}.png",
                                     title=f"{path.name}, {name}, kinematic cart: mean cross-track error "
                                           f"{summary.mean:.4f} m over {summary.num_runs} runs")
            settled = float(np.mean([r.mean_cross_track_error_after(SETTLE_ARC_POSITION) for r in results]))
            duration = float(np.mean([r.duration for r in results]))
            entry["variants"][name] = {
                **summary.as_dict(),
                f"mean_cross_track_error_after_{SETTLE_ARC_POSITION:g}m": settled,
                "mean_duration": duration,
                "plot": png.name,
                "runs": [r.summary() for r in results],
            }
            print(f"{path.name:10s} {name:18s} mean {summary.mean:.4f} +- {summary.ci95:.4f} m "
                  f"(after {SETTLE_ARC_POSITION:g} m: {settled:.4f}), max {summary.max:.3f} m, "
                  f"paper {PAPER_MEAN_CROSS_TRACK_ERROR[path.name]:.4f} m, time {duration:.1f} s", flush=True)
        report["paths"][path.name] = entry

    out_json = args.out_dir / "path_tracking_kinematic.json"
    out_json.write_text(json.dumps(report, indent=2))
    print(f"wrote {out_json}")
    return report


if __name__ == "__main__":
    main()

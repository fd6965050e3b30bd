"""Cost of the arm's pose IK (``pamp.robots.arm_ik.ArmIK.solve``), which stage-1 training solves once per EE
command and env (the arm scaffold and the arm imitation target), with and without the stall test of its descents.

For a sample of EE commands from the paper's ranges, each solve runs twice on the same physics, interleaved: with
the default ``stall_step`` (a descent ends once no joint moves by 1e-4 rad in a step) and with ``stall_step=0``
(every descent runs to its tolerance or its iteration cap, the solver before session 16). Reported: median and
mean solve time of each, their ratio, the descents that ran to the cap, and how far the solutions differ in
position residual and orientation error (the stall test must not change what the IK reaches).

    python -m benchmarks.arm_ik              # 200 commands
    python -m benchmarks.arm_ik --quick      # seconds; what tests/test_benchmarks.py runs
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from benchmarks._report import benchmark_parser, run_benchmark
from pamp.envs import make_composer_environment
from pamp.robots.arm_ik import STALL_STEP, ArmIK
from pamp.tasks.commands import sample_command
from pamp.tasks.locomotion import LocomotionConfig, LocomotionTask


class _CountingIK(ArmIK):
    """An :class:`ArmIK` that counts the descents that ran all their iterations."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.descents, self.capped = 0, 0

    def _descend(self, q, target, target_quat):  # noqa: D401 (the parent's docstring applies)
        steps = [0]
        kinematics = self._kinematics

        def counted(arm_q):
            steps[0] += 1
            return kinematics(arm_q)

        self._kinematics = counted  # one call per descent step
        try:
            return super()._descend(q, target, target_quat)
        finally:
            del self._kinematics
            self.descents += 1
            self.capped += steps[0] >= self._iterations


def run(commands: int, seed: int) -> dict:
    """Solves ``commands`` sampled EE commands with and without the stall test; the report."""
    task = LocomotionTask(LocomotionConfig(), render_meshes=False)
    env = make_composer_environment(task, time_limit=20.0)
    env.reset()
    solvers = {"stall test": _CountingIK(env.physics, task.robot),
               "no stall test": _CountingIK(env.physics, task.robot, stall_step=0.0)}
    rng = np.random.RandomState(seed)
    draws = [sample_command(task.config.commands, 0.0, rng) for _ in range(commands)]
    times = {name: [] for name in solvers}
    outcomes = {name: [] for name in solvers}
    for command in draws:
        for name, solver in solvers.items():
            start = time.perf_counter()
            residual, q = solver.solve(command.ee_pos, command.ee_quat)
            times[name].append(time.perf_counter() - start)
            outcomes[name].append((residual, solver.orientation_error(q, command.ee_quat)))
    report = {"commands": commands, "stall_step_rad": STALL_STEP, "results": {}}
    for name, solver in solvers.items():
        values = np.array(times[name]) * 1e3
        residual, angle = np.array(outcomes[name]).T
        report["results"][name] = {"median_ms": float(np.median(values)), "mean_ms": float(values.mean()),
                                   "capped_descents": solver.capped / max(solver.descents, 1),
                                   "mean_residual_m": float(residual.mean()), "mean_orientation_rad": float(angle.mean())}
        print(f"[arm_ik] {name:14s}: solve median {np.median(values):6.2f} ms, mean {values.mean():6.2f} ms | "
              f"descents at the cap {100 * solver.capped / max(solver.descents, 1):4.1f}% | residual "
              f"{100 * residual.mean():.2f} cm, orientation {angle.mean():.3f} rad", flush=True)
    fast, slow = (np.array(outcomes[name]) for name in solvers)
    report["mean_time_ratio"] = report["results"]["stall test"]["mean_ms"] / report["results"]["no stall test"]["mean_ms"]
    report["max_residual_difference_m"] = float(np.abs(fast[:, 0] - slow[:, 0]).max())
    report["orientation_changed_share"] = float(np.mean(np.abs(fast[:, 1] - slow[:, 1]) > 1e-3))
    print(f"[arm_ik] mean time ratio {report['mean_time_ratio']:.2f} (stall test / none) | largest residual "
          f"difference {100 * report['max_residual_difference_m']:.3f} cm | orientation changed by > 1 mrad in "
          f"{100 * report['orientation_changed_share']:.1f}% of commands", flush=True)
    return report


def main(argv: Sequence[str] | None = None) -> dict:
    """Command-line entry point."""
    parser = benchmark_parser(__doc__, "10 commands (for tests)")
    parser.add_argument("--commands", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.commands < 1:
        parser.error(f"--commands={args.commands} must be at least 1")
    return run_benchmark(run, args, dict(commands=args.commands, seed=args.seed), dict(commands=10))


if __name__ == "__main__":
    main()

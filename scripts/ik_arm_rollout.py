"""What a tracking arm would score on a stage-1 policy's legs: the policy walks, an IK solver drives the arm.

For every EE pose command (trunk frame) a damped-least-squares IK (position, then orientation as far as the
position allows) on the robot's own compiled model (trunk
fixed, legs at the default pose, joint limits, restarts) gives arm joint targets, which replace the policy's arm
actions; the legs, the gripper and the rest of the episode are the policy's. The report says whether the EE target
is within reach of the arm's PD tracking while the robot walks, and what moving the arm costs the legs::

    python scripts/ik_arm_rollout.py checkpoints/reference/policy.pt --episodes 16 --seconds 20

The arm's PD targets hold it at the solution under gravity (``ArmIK.holding_targets``). Before session 15 the IK
matched the position only and the targets were the solution itself (the session-14 figures). A diagnostic, not a controller of
the recipes: the IK runs in Python once per new command and env.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.env_throughput import base_batched_env  # noqa: E402
from pamp import physics as pamp_physics  # noqa: E402
from pamp.robots import layout  # noqa: E402
from pamp.robots.arm_ik import ArmIK  # noqa: E402
from recipes import evaluate_reference  # noqa: E402
from recipes._common import checkpoint_locomotion_config, load_checkpoint, policy_from_checkpoint  # noqa: E402

ARM_ACTIONS = list(layout.ARM_ACTUATORS)


def main(argv: Sequence[str] | None = None) -> dict:
    """Rolls the checkpoint out on flat ground with the IK arm; prints and returns the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=16, help="one per env, all at once")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--physics", default="training")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    checkpoint = load_checkpoint(args.checkpoint)
    policy = policy_from_checkpoint(checkpoint, source=str(args.checkpoint))
    env = evaluate_reference.make_eval_env("flat", args.episodes, args.seconds, args.physics, args.seed,
                                           checkpoint_locomotion_config(checkpoint["meta"]))
    composer_env = base_batched_env(env).composer_envs[0]
    ik = ArmIK(composer_env.physics, composer_env.task.robot)
    solutions: dict[tuple, tuple[float, np.ndarray]] = {}
    arm_actions: dict[tuple, torch.Tensor] = {}  # per command: the actions that hold the arm at its solution

    def policy_with_ik_arm(tensordict):
        tensordict = policy(tensordict)
        commands = tensordict["commands", "ee_pos"].cpu().numpy().astype(np.float64)
        orientations = tensordict["commands", "ee_quat"].cpu().numpy().astype(np.float64)
        action = tensordict["action"].clone()
        for k, (command, orientation) in enumerate(zip(commands, orientations)):
            key = tuple(np.round(np.r_[command, orientation], 6))
            if key not in solutions:
                solutions[key] = ik.solve(command, orientation)
                arm_actions[key] = torch.as_tensor(  # the PD's gravity sag included
                    layout.arm_targets_to_action(ik.holding_targets(solutions[key][1])), dtype=action.dtype)
            action[k, ARM_ACTIONS] = arm_actions[key]
        tensordict["action"] = action
        return tensordict

    steps = int(round(args.seconds / pamp_physics.CONTROL_TIMESTEP))
    with torch.no_grad():
        rollout = env.rollout(steps, policy_with_ik_arm, break_when_any_done=False)
    env.close()
    records = evaluate_reference.episode_records(rollout, None)
    by_reach = evaluate_reference.ee_error_by_reach(records)  # each env's first episode, as the other figures
    residuals = [residual for residual, _ in solutions.values()]
    report = {
        "episodes": len(records),
        "survival": float(np.mean([r["survived"] for r in records])),
        **{name: float(np.mean([r[name] for r in records])) for name in ("lin_vel_error", "ee_pos_error", "ee_ori_error")},
        "ee_error_by_reach": by_reach,
        "ik_residual_median": float(np.median(residuals)),
        "ik_residual_max": float(np.max(residuals)),
        "ik_solves": len(residuals),
    }
    print(f"{report['episodes']} episodes of {args.seconds:g} s, flat, {args.physics} physics, legs: {args.checkpoint}")
    print(f"  survival {100 * report['survival']:.1f} %, lin-vel error {report['lin_vel_error']:.3f} m/s, EE position "
          f"error {report['ee_pos_error']:.3f} m, EE orientation error {report['ee_ori_error']:.2f} rad")
    print("  EE position error (m, settled steps) by commanded reach x (m): " + ", ".join(
        f"{name} {stat['ee_pos_error_mean']:.3f} ({stat['steps']})" for name, stat in by_reach.items() if stat["steps"]))
    print(f"  IK residual median {report['ik_residual_median'] * 1000:.1f} mm, max {report['ik_residual_max'] * 1000:.1f} mm "
          f"over {report['ik_solves']} commands")
    return report


if __name__ == "__main__":
    main()

"""What a tracking arm would score on a stage-1 policy's legs: the policy walks, an IK solver drives the arm.

For every EE position command (trunk frame) a damped-least-squares IK on the robot's own compiled model (trunk
fixed, legs at the default pose, joint limits, restarts) gives arm joint targets, which replace the policy's arm
actions; the legs, the gripper and the rest of the episode are the policy's. The report says whether the EE target
is within reach of the arm's PD tracking while the robot walks, and what moving the arm costs the legs::

    python scripts/ik_arm_rollout.py checkpoints/reference/policy.pt --episodes 16 --seconds 20

Position only: the orientation command is ignored (its error is reported). A diagnostic, not a controller of
the recipes: the IK runs in Python once per new command and env.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pamp import physics as pamp_physics  # noqa: E402
from pamp.robots import LeggedManipulator, layout  # noqa: E402
from recipes import evaluate_reference  # noqa: E402
from recipes._common import checkpoint_gait_clock, load_checkpoint, policy_from_checkpoint  # noqa: E402

_ARM = list(layout.ARM_INDICES)
#: Arm action columns of the 19-d action (after the 12 leg actions).
ARM_ACTIONS = slice(len(layout.LEG_INDICES), len(layout.LEG_INDICES) + layout.NUM_ARM_JOINTS)


class ArmIK:
    """Position IK of the gripper tip in the trunk frame over the six arm joints, on a scratch copy of one model."""

    def __init__(self, physics, robot: LeggedManipulator, *, restarts: int = 6, iterations: int = 100,
                 damping: float = 1e-4, tolerance: float = 1e-3) -> None:
        """Reads ids, joint addresses and limits from ``physics`` (an env's); never writes to it."""
        self._model = physics.model.ptr
        self._data = mujoco.MjData(self._model)
        joints = physics.bind(list(robot.joints))
        self._qpos = np.asarray(joints.qposadr)[_ARM]
        self._dofs = np.asarray(joints.dofadr)[_ARM]
        self._ranges = np.asarray(joints.range)[_ARM]
        self._site = int(physics.bind(robot.ee_site).element_id)
        self._trunk = int(physics.bind(robot.base_body).element_id)
        self._data.qpos[:] = self._model.qpos0
        self._data.qpos[np.asarray(joints.qposadr)] = layout.DEFAULT_JOINT_POS
        self._jacobian = np.zeros((3, self._model.nv))
        rng = np.random.default_rng(0)
        self._starts = [layout.DEFAULT_JOINT_POS[_ARM]] + [rng.uniform(*self._ranges.T) for _ in range(restarts)]
        self._iterations, self._damping, self._tolerance = iterations, damping, tolerance

    def tip(self, arm_q: np.ndarray) -> np.ndarray:
        """The gripper tip (trunk frame, m) at arm joint positions ``arm_q`` (6,)."""
        return self._kinematics(arm_q)[0]

    def _kinematics(self, arm_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        model, data = self._model, self._data
        data.qpos[self._qpos] = arm_q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)  # mj_jacSite reads the com-based dof frames
        rotation = data.xmat[self._trunk].reshape(3, 3)
        return rotation.T @ (data.site_xpos[self._site] - data.xpos[self._trunk]), rotation

    def solve(self, target: np.ndarray) -> tuple[float, np.ndarray]:
        """(residual m, arm joint positions (6,)) of the best solution for ``target`` (trunk frame, (3,))."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (3,) or not np.isfinite(target).all():
            raise ValueError(f"target must be a finite (3,) position, got {target!r}")
        best: tuple[float, np.ndarray] | None = None
        low, high = self._ranges.T
        for start in self._starts:
            q = start.copy()
            for _ in range(self._iterations):
                tip, rotation = self._kinematics(q)
                error = target - tip
                if np.linalg.norm(error) < self._tolerance:
                    break
                mujoco.mj_jacSite(self._model, self._data, self._jacobian, None, self._site)
                jacobian = rotation.T @ self._jacobian[:, self._dofs]
                step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + self._damping * np.eye(3), error)
                q = np.clip(q + step, low, high)
            residual = float(np.linalg.norm(target - self.tip(q)))
            if best is None or residual < best[0]:
                best = (residual, q)
            if residual < 5 * self._tolerance:
                break
        return best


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
                                           checkpoint_gait_clock(checkpoint["meta"]))
    batched = env
    while hasattr(batched, "base_env"):  # under the env's transforms
        batched = batched.base_env
    composer_env = batched.composer_envs[0]
    ik = ArmIK(composer_env.physics, composer_env.task.robot)
    solutions: dict[tuple, tuple[float, np.ndarray]] = {}
    default_targets = layout.DEFAULT_JOINT_POS[list(layout.ACTUATED_INDICES)]

    def policy_with_ik_arm(tensordict):
        tensordict = policy(tensordict)
        commands = tensordict["commands", "ee_pos"].cpu().numpy().astype(np.float64)
        action = tensordict["action"].clone()
        for k, command in enumerate(commands):
            key = tuple(np.round(command, 6))
            if key not in solutions:
                solutions[key] = ik.solve(command)
            targets = default_targets.copy()
            targets[ARM_ACTIONS] = solutions[key][1]
            action[k, ARM_ACTIONS] = torch.as_tensor(layout.joint_targets_to_action(targets)[ARM_ACTIONS],
                                                     dtype=action.dtype)
        tensordict["action"] = action
        return tensordict

    steps = int(round(args.seconds / pamp_physics.CONTROL_TIMESTEP))
    with torch.no_grad():
        rollout = env.rollout(steps, policy_with_ik_arm, break_when_any_done=False)
    env.close()
    records = evaluate_reference.episode_records(rollout, None)
    command = rollout["next", "commands", "ee_pos"].numpy()
    reached = rollout["next", "robot", "ee_pos"].numpy()
    by_reach = evaluate_reference._ee_error_by_reach(
        [{"ee_reach_bins": evaluate_reference.ee_reach_bin_sums(c, r)} for c, r in zip(command, reached)])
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

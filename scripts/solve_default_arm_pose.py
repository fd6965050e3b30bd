"""Solves the arm's default joint angles: gripper tip at a forward handle-height point, fingers vertical.

Run: ``python scripts/solve_default_arm_pose.py`` (prints the angles written into pamp/robots/layout.py).
"""

from __future__ import annotations

import argparse

import numpy as np
from dm_control import mjcf
from dm_control.locomotion.arenas import floors
from scipy.optimize import least_squares

from pamp.robots import LeggedManipulator, layout


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def main() -> None:
    """Solves and prints the default arm pose."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--target", type=float, nargs=3, default=(0.45, 0.0, 0.25), help="EE position, base frame (m)")
    args = parser.parse_args()
    robot = LeggedManipulator()
    arena = floors.Floor()
    arena.add_free_entity(robot)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    target_quat = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # roll pi/2
    arm_joints = [robot.joints[i] for i in layout.ARM_INDICES]

    def residual(q: np.ndarray) -> np.ndarray:
        physics.bind(arm_joints).qpos = q
        physics.forward()
        pos, quat = robot.ee_pose_in_base(physics)
        err = _quat_mul(np.array([quat[0], -quat[1], -quat[2], -quat[3]]), target_quat)
        return np.concatenate([pos - np.asarray(args.target), 0.2 * np.sign(err[0]) * err[1:]])

    lower = np.array(physics.bind(arm_joints).range[:, 0])
    upper = np.array(physics.bind(arm_joints).range[:, 1])
    # Multi-start: the arm has elbow-up/down branches; keep the best fit with the elbow up.
    rng = np.random.default_rng(0)
    starts = [np.clip(np.array([0.0, s1, s2, 0.0, 0.0, np.pi / 2]), lower + 1e-3, upper - 1e-3)
              for s1 in np.linspace(0.3, 2.8, 6) for s2 in np.linspace(0.3, 2.2, 5)]
    starts += [rng.uniform(lower, upper) for _ in range(20)]
    solution = min((least_squares(residual, s, bounds=(lower, upper)) for s in starts), key=lambda r: r.cost)
    print("arm default:", np.round(solution.x, 4).tolist(), "residual:", np.abs(solution.fun).max())


if __name__ == "__main__":
    main()

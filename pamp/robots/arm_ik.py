"""Position IK of the gripper tip in the trunk frame over the six arm joints (damped least squares).

Used by stage 1's arm scaffold (``LocomotionConfig.arm_ik_share``) and by ``scripts/ik_arm_rollout.py``.
Solves on its own ``MjData`` of an env's live ``MjModel`` (never writing to the env's data) with the trunk fixed
and the legs at the default pose, from the default arm pose and a few seeded random starts, within the joint
limits *and* the arm's action range (default pose +- ``layout.ACTION_SCALE``), so that a policy's own arm
actions can reach every solution.
"""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import mjcf

from pamp.robots import layout
from pamp.robots.legged_manipulator import LeggedManipulator

_ARM = list(layout.ARM_INDICES)


class ArmIK:
    """Position IK of the gripper tip in the trunk frame over the six arm joints, on a scratch ``MjData``."""

    def __init__(self, physics: mjcf.Physics, robot: LeggedManipulator, *, restarts: int = 6, iterations: int = 100,
                 damping: float = 1e-4, tolerance: float = 1e-3) -> None:
        """Reads ids, joint addresses and limits from ``physics`` (an env's); never writes to it."""
        self._model = physics.model.ptr
        self._data = mujoco.MjData(self._model)
        joints = physics.bind(list(robot.joints))
        self._qpos = np.asarray(joints.qposadr)[_ARM]
        self._dofs = np.asarray(joints.dofadr)[_ARM]
        action_range = layout.DEFAULT_JOINT_POS[_ARM, None] + np.outer(layout.ACTION_SCALE[list(layout.ARM_ACTUATORS)],
                                                                         [-1.0, 1.0])
        joint_range = np.asarray(joints.range)[_ARM]
        self._ranges = np.stack([np.maximum(joint_range[:, 0], action_range[:, 0]),
                                 np.minimum(joint_range[:, 1], action_range[:, 1])], axis=1)
        self._site = int(physics.bind(robot.ee_site).element_id)
        self._trunk = int(physics.bind(robot.base_body).element_id)
        self._data.qpos[:] = self._model.qpos0
        self._data.qpos[np.asarray(joints.qposadr)] = layout.DEFAULT_JOINT_POS
        self._jacobian = np.zeros((3, self._model.nv))
        rng = np.random.default_rng(0)
        self._starts = [layout.DEFAULT_JOINT_POS[_ARM]] + [rng.uniform(*self._ranges.T) for _ in range(restarts)]
        self._iterations, self._damping, self._tolerance = iterations, damping, tolerance

    @property
    def ranges(self) -> np.ndarray:
        """(6, 2) rad: the joint limits intersected with the arm's action range, which every solution keeps to."""
        return self._ranges.copy()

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

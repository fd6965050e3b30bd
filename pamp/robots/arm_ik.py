"""IK of the gripper tip in the trunk frame over the six arm joints: position, and orientation as far as the
position allows (damped least squares, the orientation in the position's null space).

Used by stage 1's arm scaffold (``LocomotionConfig.arm_ik_share``), its arm imitation target
(``LocomotionConfig.arm_ik_observation``) and ``scripts/ik_arm_rollout.py``.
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
_ORIENTATION_TOLERANCE = 2e-3  # rad
_ORIENTATION_DAMPING = 1e-2  # larger than the position's: the null-space Jacobian is often near singular
_ORIENTATION_GOOD_ENOUGH = 0.02  # rad: a solution this close ends the search over starts
_MAX_ROTATION_STEP = 0.5  # rad of orientation error one step aims to close (the linearization holds)
#: rad: a descent whose joints all moved less than this in one step has stalled (an unreachable target, or one held
#: at a joint's range). Without the test 38 % of position and 68 % of orientation descents ran all their iterations,
#: and a solve took twice as long on average for the same positions (``benchmarks/arm_ik.py``; session 16).
STALL_STEP = 1e-4


def _unit_quat(quat: np.ndarray) -> np.ndarray:
    """``quat`` as a unit (w, x, y, z) float64 array; ValueError naming it unless finite, (4,) and non-zero."""
    quat = np.asarray(quat, dtype=np.float64)
    norm = float(np.linalg.norm(quat)) if quat.shape == (4,) else 0.0
    if not (np.isfinite(quat).all() and norm > 1e-9):
        raise ValueError(f"target_quat must be a finite, non-zero (4,) quaternion (w, x, y, z), got {quat!r}")
    return quat / norm


def _clipped_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector if norm <= limit else vector * (limit / norm)


class ArmIK:
    """IK of the gripper tip (position, then orientation) in the trunk frame over the six arm joints, on a scratch
    ``MjData``."""

    def __init__(self, physics: mjcf.Physics, robot: LeggedManipulator, *, restarts: int = 6, iterations: int = 100,
                 damping: float = 1e-4, tolerance: float = 1e-3, stall_step: float = STALL_STEP) -> None:
        """Reads ids, joint addresses and limits from ``physics`` (an env's); never writes to it. A descent ends at
        ``iterations`` steps, at ``tolerance`` (m) or once no joint moves by ``stall_step`` (rad; 0: never)."""
        if not stall_step >= 0:
            raise ValueError(f"stall_step={stall_step!r} must be >= 0 rad")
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
        self._kp = np.array([gains.kp for gains in layout.PD_GAINS])[list(layout.ARM_ACTUATORS)]
        self._site = int(physics.bind(robot.ee_site).element_id)
        self._trunk = int(physics.bind(robot.base_body).element_id)
        self._data.qpos[:] = self._model.qpos0
        self._data.qpos[np.asarray(joints.qposadr)] = layout.DEFAULT_JOINT_POS
        self._jacobian = np.zeros((3, self._model.nv))
        rng = np.random.default_rng(0)
        self._starts = [layout.DEFAULT_JOINT_POS[_ARM]] + [rng.uniform(*self._ranges.T) for _ in range(restarts)]
        self._iterations, self._damping, self._tolerance, self._stall_step = iterations, damping, tolerance, stall_step

    @property
    def ranges(self) -> np.ndarray:
        """(6, 2) rad: the joint limits intersected with the arm's action range, which every solution keeps to."""
        return self._ranges.copy()

    def tip(self, arm_q: np.ndarray) -> np.ndarray:
        """The gripper tip (trunk frame, m) at arm joint positions ``arm_q`` (6,)."""
        return self._kinematics(arm_q)[0]

    def holding_targets(self, arm_q: np.ndarray) -> np.ndarray:
        """PD targets (6,) rad at which the arm comes to rest at ``arm_q`` under gravity, the trunk upright and still.

        A PD joint at rest holds its load only ``g(q) / kp`` away from its target: over the EE command box that sag
        moves the tip by 2.2 cm on average (4.9 cm at most; session 15), half the 5 cm EE target. So the targets are
        ``arm_q + g(arm_q) / kp`` (one step: the gravity torque changes little over the offset), within the ranges.
        """
        model, data = self._model, self._data
        data.qpos[self._qpos] = arm_q
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)  # at rest, qfrc_bias is the gravity torque
        return np.clip(arm_q + data.qfrc_bias[self._dofs] / self._kp, *self._ranges.T)

    def _kinematics(self, arm_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        model, data = self._model, self._data
        data.qpos[self._qpos] = arm_q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)  # mj_jacSite reads the com-based dof frames
        rotation = data.xmat[self._trunk].reshape(3, 3)
        return rotation.T @ (data.site_xpos[self._site] - data.xpos[self._trunk]), rotation

    def _rotation_error(self, rotation: np.ndarray, target_quat: np.ndarray) -> np.ndarray:
        """The rotation vector (trunk frame, rad) from the tip's current orientation to ``target_quat``'s."""
        site_in_trunk, site_quat, error = np.zeros(4), np.zeros(4), np.zeros(3)
        mujoco.mju_mat2Quat(site_in_trunk, (rotation.T @ self._data.site_xmat[self._site].reshape(3, 3)).ravel())
        mujoco.mju_negQuat(site_quat, site_in_trunk)
        error_quat = np.zeros(4)
        mujoco.mju_mulQuat(error_quat, target_quat, site_quat)
        mujoco.mju_quat2Vel(error, error_quat if error_quat[0] >= 0 else -error_quat, 1.0)
        return error

    def orientation_error(self, arm_q: np.ndarray, target_quat: np.ndarray) -> float:
        """The angle (rad) between the tip's orientation at ``arm_q`` and ``target_quat`` (w, x, y, z; trunk frame)."""
        _, rotation = self._kinematics(arm_q)
        return float(np.linalg.norm(self._rotation_error(rotation, _unit_quat(target_quat))))

    def solve(self, target: np.ndarray, target_quat: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        """(position residual m, arm joint positions (6,)) of the best solution for ``target`` (trunk frame, (3,)).

        With ``target_quat`` (w, x, y, z; trunk frame, like the EE command's) the solution also turns the tip towards
        that orientation, as far as the position allows: from each start's position solution, steps move the
        orientation only in the null space of the position's Jacobian, and among the solutions that reach the
        position the best-oriented one wins, so the position residual is never worse than without ``target_quat``.
        """
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (3,) or not np.isfinite(target).all():
            raise ValueError(f"target must be a finite (3,) position, got {target!r}")
        if target_quat is not None:
            target_quat = _unit_quat(target_quat)
        best: tuple[tuple[float, float], float, np.ndarray] | None = None
        for start in self._starts:
            q = self._descend(start.copy(), target, None)
            candidates = [q]
            if target_quat is not None and np.linalg.norm(target - self.tip(q)) < 5 * self._tolerance:
                candidates.append(self._descend(q.copy(), target, target_quat))  # turn it, keeping the position
            for candidate in candidates:
                residual = float(np.linalg.norm(target - self.tip(candidate)))
                angle = 0.0 if target_quat is None else self.orientation_error(candidate, target_quat)
                # Positions within a few tolerances count as reached; among those the orientation decides.
                rank = (max(residual, 5 * self._tolerance), angle)
                if best is None or rank < best[0]:
                    best = (rank, residual, candidate)
            if best[0][0] == 5 * self._tolerance and best[0][1] < _ORIENTATION_GOOD_ENOUGH:
                break
        return best[1], best[2]

    def _descend(self, q: np.ndarray, target: np.ndarray, target_quat: np.ndarray | None) -> np.ndarray:
        """Damped least-squares steps from ``q`` towards the target (the orientation second), within the ranges."""
        low, high = self._ranges.T
        jacobian_rot = np.zeros((3, self._model.nv))
        for _ in range(self._iterations):
            tip, rotation = self._kinematics(q)
            error = target - tip
            rotation_error = None if target_quat is None else self._rotation_error(rotation, target_quat)
            if np.linalg.norm(error) < self._tolerance and (
                    rotation_error is None or np.linalg.norm(rotation_error) < _ORIENTATION_TOLERANCE):
                break
            mujoco.mj_jacSite(self._model, self._data, self._jacobian, jacobian_rot, self._site)
            jacobian = rotation.T @ self._jacobian[:, self._dofs]
            pseudo_inverse = jacobian.T @ np.linalg.inv(jacobian @ jacobian.T + self._damping * np.eye(3))
            step = pseudo_inverse @ error
            if rotation_error is not None:
                # Task priority: the orientation step lives in the position's null space.
                null_space = np.eye(len(q)) - pseudo_inverse @ jacobian
                projected = (rotation.T @ jacobian_rot[:, self._dofs]) @ null_space
                wanted = _clipped_norm(rotation_error, _MAX_ROTATION_STEP) - projected @ step
                step = step + null_space @ (projected.T @ np.linalg.solve(
                    projected @ projected.T + _ORIENTATION_DAMPING * np.eye(3), wanted))
            previous, q = q, np.clip(q + step, low, high)
            if np.max(np.abs(q - previous)) < self._stall_step:
                break
        return q

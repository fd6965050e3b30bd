"""Joint ordering, default pose, PD gains and action scaling of the Go2 + WidowX AI robot.

This module is the single source of truth for everything indexed by joint: observation
layouts, reward terms, the AMP projection presets and the sim-to-sim envs import from here.
It depends on numpy only, so it can be read without MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEG_PREFIXES: tuple[str, ...] = ("FL", "FR", "RL", "RR")
LEG_JOINT_KINDS: tuple[str, ...] = ("hip", "thigh", "calf")

#: Menagerie Go2 joint names, in Menagerie's actuator order (leg by leg, hip-thigh-calf).
LEG_JOINT_NAMES: tuple[str, ...] = tuple(
    f"{leg}_{kind}_joint" for leg in LEG_PREFIXES for kind in LEG_JOINT_KINDS
)
#: Menagerie trossen_wxai revolute joints, base to wrist.
ARM_JOINT_NAMES: tuple[str, ...] = tuple(f"joint_{i}" for i in range(6))
#: The two gripper carriages; the left one follows the right one through an equality constraint.
FINGER_JOINT_NAMES: tuple[str, ...] = ("left_carriage_joint", "right_carriage_joint")
#: The actuated gripper joint (Menagerie's wxai actuates the right carriage only).
GRIPPER_JOINT_NAME: str = "right_carriage_joint"

#: Every observed joint: 12 legs, 6 arm, 2 fingers (20). Joint positions and velocities in
#: observations follow this order.
JOINT_NAMES: tuple[str, ...] = LEG_JOINT_NAMES + ARM_JOINT_NAMES + FINGER_JOINT_NAMES
#: Every actuated joint: 12 legs, 6 arm, 1 gripper (19). Actions follow this order.
ACTUATED_JOINT_NAMES: tuple[str, ...] = LEG_JOINT_NAMES + ARM_JOINT_NAMES + (GRIPPER_JOINT_NAME,)

NUM_LEG_JOINTS = len(LEG_JOINT_NAMES)
NUM_ARM_JOINTS = len(ARM_JOINT_NAMES)
NUM_JOINTS = len(JOINT_NAMES)
NUM_ACTIONS = len(ACTUATED_JOINT_NAMES)

FOOT_NAMES: tuple[str, ...] = LEG_PREFIXES  # Menagerie foot geoms are named FL, FR, RL, RR
EE_SITE_NAME = "ee_gripper_link"

#: Indices of joint kinds inside JOINT_NAMES (for reward terms such as hip deviation).
HIP_INDICES: tuple[int, ...] = tuple(JOINT_NAMES.index(f"{leg}_hip_joint") for leg in LEG_PREFIXES)
THIGH_INDICES: tuple[int, ...] = tuple(JOINT_NAMES.index(f"{leg}_thigh_joint") for leg in LEG_PREFIXES)
CALF_INDICES: tuple[int, ...] = tuple(JOINT_NAMES.index(f"{leg}_calf_joint") for leg in LEG_PREFIXES)
LEG_INDICES: tuple[int, ...] = tuple(range(NUM_LEG_JOINTS))
ARM_INDICES: tuple[int, ...] = tuple(JOINT_NAMES.index(n) for n in ARM_JOINT_NAMES)
GRIPPER_INDEX: int = JOINT_NAMES.index(GRIPPER_JOINT_NAME)
#: Position of each actuated joint inside JOINT_NAMES.
ACTUATED_INDICES: tuple[int, ...] = tuple(JOINT_NAMES.index(n) for n in ACTUATED_JOINT_NAMES)
#: Positions of the calf joints' PD targets among the actuators (order of :data:`LEG_PREFIXES`).
CALF_ACTUATORS: tuple[int, ...] = tuple(ACTUATED_INDICES.index(JOINT_NAMES.index(f"{leg}_calf_joint"))
                                        for leg in LEG_PREFIXES)
#: Positions of the six arm joints' PD targets among the actuators (order of :data:`ARM_JOINT_NAMES`).
ARM_ACTUATORS: tuple[int, ...] = tuple(ACTUATED_INDICES.index(JOINT_NAMES.index(n)) for n in ARM_JOINT_NAMES)

#: Nominal standing base height of the paper's base-height reward (m).
NOMINAL_BASE_HEIGHT = 0.31

# Leg default: Menagerie's Go2 "home" keyframe for the front legs (thigh 0.8 rad, calf -1.5 rad),
# used for all four legs so the feet sit nearly below the hips. Geometrically the foot sphere is
# 0.213 * (cos 0.8 + cos 0.7) + 0.022 = 0.333 m below the hip; the PD sag under the arm's load
# brings the trunk to ~0.30 m, near the paper's 0.31 m base-height target.
_LEG_DEFAULT = {"hip": 0.0, "thigh": 0.8, "calf": -1.5}
# Arm default: a forward reaching pose, fingers vertical (roll pi/2) at the handle height of
# the cart: gripper tip at (0.45, 0, 0.25) m in the trunk frame; found by
# ``scripts/solve_default_arm_pose.py``.
_ARM_DEFAULT = (0.0, 1.3352, 0.3704, 0.9648, 0.0, 1.5708)
_FINGER_DEFAULT = (0.0, 0.0)  # closed

DEFAULT_JOINT_POS: np.ndarray = np.array(
    [_LEG_DEFAULT[k] for _ in LEG_PREFIXES for k in LEG_JOINT_KINDS] + list(_ARM_DEFAULT) + list(_FINGER_DEFAULT),
    dtype=np.float64,
)
DEFAULT_JOINT_POS.setflags(write=False)


@dataclass(frozen=True)
class PDGains:
    """Joint-space PD gains and torque limit for one joint."""

    kp: float
    kd: float
    torque_limit: float


def _leg_gains(kind: str) -> PDGains:
    # IsaacLab's UNITREE_GO2_CFG (the paper's simulator) uses kp = 25 N m/rad, kd = 0.5 N m s/rad for
    # the bare Go2. The WidowX AI adds 4.1 kg (+27 %) on the trunk; at kp = 25 the loaded calves sag
    # by ~0.45 rad and the trunk settles at 0.24 m, far below the paper's 0.31 m target. kp = 50,
    # kd = 1.0 (same damping ratio) keeps the static sag near 0.1 rad: the default pose stands at
    # ~0.30 m in both physics configurations (tests/test_robot.py). Torque limits from Menagerie's
    # go2.xml motor ctrlrange: 23.7 N m (hip, thigh) and 45.43 N m (calf).
    return PDGains(kp=50.0, kd=1.0, torque_limit=45.43 if kind == "calf" else 23.7)


# Arm: Menagerie wxai_follower.xml position actuators (kp) and forcerange; the derivative term is the
# joint damping Menagerie sets on each joint, so the actuator adds none.
_ARM_GAINS = tuple(
    PDGains(kp=kp, kd=0.0, torque_limit=f)
    for kp, f in zip((43.0, 265.0, 227.0, 78.0, 37.0, 10.4), (35.0, 144.0, 59.0, 22.0, 35.0, 35.0))
)
# Gripper: Menagerie's right_carriage_joint actuator (kp 2000 N/m, forcerange 35 N).
_GRIPPER_GAINS = PDGains(kp=2000.0, kd=0.0, torque_limit=35.0)

#: Gains per actuated joint, in ACTUATED_JOINT_NAMES order.
PD_GAINS: tuple[PDGains, ...] = (
    tuple(_leg_gains(k) for _ in LEG_PREFIXES for k in LEG_JOINT_KINDS) + _ARM_GAINS + (_GRIPPER_GAINS,)
)

#: Action scale per actuated joint: target = default + scale * action, action in [-1, 1].
#: Legs move up to +-0.5 rad (hip) and +-1.0 rad (thigh, calf) from the default; the arm +-1.5 rad;
#: the gripper spans its whole 0-0.044 m stroke (action -1 closes it, see ``GRIPPER_STROKE``).
ACTION_SCALE: np.ndarray = np.array(
    [{"hip": 0.5, "thigh": 1.0, "calf": 1.0}[k] for _ in LEG_PREFIXES for k in LEG_JOINT_KINDS]
    + [1.5] * NUM_ARM_JOINTS
    + [0.022],
    dtype=np.float64,
)
ACTION_SCALE.setflags(write=False)
#: Gripper carriage stroke (m), Menagerie's joint range.
GRIPPER_STROKE = 0.044


def action_to_joint_targets(action: np.ndarray) -> np.ndarray:
    """Maps normalized actions (..., 19) in [-1, 1] to joint position targets (..., 19)."""
    action = np.asarray(action, dtype=np.float64)
    targets = DEFAULT_JOINT_POS[list(ACTUATED_INDICES)] + ACTION_SCALE * action
    # The gripper is not offset from its default but mapped over its stroke: -1 closed, +1 open.
    targets[..., -1] = 0.5 * (action[..., -1] + 1.0) * GRIPPER_STROKE
    return targets


def joint_targets_to_action(targets: np.ndarray) -> np.ndarray:
    """Inverse of :func:`action_to_joint_targets`."""
    targets = np.asarray(targets, dtype=np.float64)
    action = (targets - DEFAULT_JOINT_POS[list(ACTUATED_INDICES)]) / ACTION_SCALE
    action[..., -1] = 2.0 * targets[..., -1] / GRIPPER_STROKE - 1.0
    return action


def arm_targets_to_action(arm_targets: np.ndarray) -> np.ndarray:
    """The 6 arm actions (``ARM_ACTUATORS`` order) that set the arm's PD targets to ``arm_targets`` (6,) rad."""
    targets = DEFAULT_JOINT_POS[list(ACTUATED_INDICES)].copy()
    targets[list(ARM_ACTUATORS)] = arm_targets
    return joint_targets_to_action(targets)[list(ARM_ACTUATORS)]


def default_action() -> np.ndarray:
    """The action that holds the default pose with the gripper closed."""
    return joint_targets_to_action(DEFAULT_JOINT_POS[list(ACTUATED_INDICES)])

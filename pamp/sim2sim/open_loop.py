"""Open-loop action sequences shared by the cross-engine tests and the consistency report."""

from __future__ import annotations

import numpy as np

from pamp.robots import layout

#: Diagonal-pair phases of the trot (rad), legs in ``layout.LEG_PREFIXES`` order FL, FR, RL, RR.
TROT_PHASES = (0.0, np.pi, np.pi, 0.0)


def scripted_trot(
    holding_action: np.ndarray, time: float, frequency: float = 2.5, stride: float = 0.3, lift: float = 0.4
) -> np.ndarray:
    """An open-loop trot on the legs' PD targets around ``holding_action``: diagonal pairs swing forward while lifted.

    The arm and gripper keep their holding targets, so with the cart's handle in the gripper the
    trot pushes the cart forward (the gait of tests/test_cart_pushing.py).
    """
    holding_action = np.asarray(holding_action, dtype=np.float64)
    if holding_action.shape != (layout.NUM_ACTIONS,):
        raise ValueError(f"holding_action has shape {holding_action.shape}, expected ({layout.NUM_ACTIONS},)")
    action = holding_action.copy()
    for leg, phase in enumerate(TROT_PHASES):
        angle = 2 * np.pi * frequency * time + phase
        thigh = layout.JOINT_NAMES.index(f"{layout.LEG_PREFIXES[leg]}_thigh_joint")
        calf = layout.JOINT_NAMES.index(f"{layout.LEG_PREFIXES[leg]}_calf_joint")
        action[thigh] -= stride * np.sin(angle)  # thigh: forward (negative) while the foot is up
        action[calf] -= lift * max(np.sin(angle), 0.0)  # calf: flexes to lift the foot
    return action

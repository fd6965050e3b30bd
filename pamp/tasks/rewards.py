"""Reward terms of the paper, each defined once, batched over leading dimensions (numpy).

Every tracking term is exp(-k * error) (the typeset equations lost the minus signs; see
shared/paper README). Penalties return the positive quantity; the sign lives in the weight,
as in the paper's commented-out full reward. The total reward of a task is
``dt * sum(weight_i * term_i)`` (IsaacLab's manager-based convention, which the paper's weights
come from: each term is scaled by the control step so weights do not depend on the rate).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from pamp.tasks.geometry import quat_distance

#: The paper's exponential-kernel sharpness k of each tracking term (its commented full reward).
PAPER_TRACKING_SHARPNESS: Mapping[str, float] = {
    "track_lin_vel": 16.0,
    "track_yaw_rate": 4.0,
    "track_heading": 16.0,
    "track_ee_pos": 3.0,
}

# --------------------------------------------------------------------------------------------- tracking


def track_lin_vel(command_xy: np.ndarray, velocity_xy: np.ndarray, k: float = PAPER_TRACKING_SHARPNESS["track_lin_vel"]) -> np.ndarray:
    """exp(-k ||v_cmd - v_xy||^2); k = 16 from the paper's full reward."""
    return np.exp(-k * np.sum(np.square(np.asarray(command_xy) - velocity_xy), axis=-1))


def track_yaw_rate(command: np.ndarray, yaw_rate: np.ndarray, k: float = PAPER_TRACKING_SHARPNESS["track_yaw_rate"]) -> np.ndarray:
    """exp(-k (w_cmd - w_z)^2); k = 4 from the paper's full reward."""
    return np.exp(-k * np.square(np.asarray(command) - yaw_rate))


def track_heading(heading_error: np.ndarray, k: float = PAPER_TRACKING_SHARPNESS["track_heading"]) -> np.ndarray:
    """exp(-k (beta_cmd - beta)^2) with the wrapped heading error; k = 16 from the paper."""
    return np.exp(-k * np.square(heading_error))


def track_ee_pos(command: np.ndarray, position: np.ndarray, k: float = PAPER_TRACKING_SHARPNESS["track_ee_pos"]) -> np.ndarray:
    """exp(-k ||p_cmd - p||_1); k = 3 from the paper's full reward."""
    return np.exp(-k * np.sum(np.abs(np.asarray(command) - position), axis=-1))


def track_ee_ori(command_quat: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """exp(-d_rot(q_cmd, q)) with d_rot the rotation angle between the two."""
    return np.exp(-quat_distance(command_quat, quat))


# ---------------------------------------------------------------------------------------- regularization


def squared_norm(x: np.ndarray) -> np.ndarray:
    """||x||^2 over the last axis (action rate, torque, joint acceleration, joint velocity)."""
    return np.sum(np.square(x), axis=-1)


def action_rate(action: np.ndarray, previous_action: np.ndarray) -> np.ndarray:
    """||a_t - a_{t-1}||^2."""
    return squared_norm(np.asarray(action) - previous_action)


def mechanical_power(torque: np.ndarray, joint_velocity: np.ndarray) -> np.ndarray:
    """W = sum |tau * q_dot| (W)."""
    return np.sum(np.abs(np.asarray(torque) * joint_velocity), axis=-1)


def joint_limit(position: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """sum min(q - q_low, 0)^2 + max(q - q_high, 0)^2."""
    position = np.asarray(position)
    return np.sum(np.square(np.minimum(position - lower, 0.0)) + np.square(np.maximum(position - upper, 0.0)), axis=-1)


# ------------------------------------------------------------------------------------------ gait shaping


def flat_orientation(projected_gravity: np.ndarray, k: float = 25.0) -> np.ndarray:
    """exp(-k ||g_xy||^2): the trunk stays level; k = 25 from the paper's full reward."""
    return np.exp(-k * np.sum(np.square(np.asarray(projected_gravity)[..., :2]), axis=-1))


def base_height(height: np.ndarray, target: float = 0.31, k: float = 100.0) -> np.ndarray:
    """exp(-k (h - 0.31)^2). The paper gives no k; k = 100 halves the term at 8 cm off target."""
    return np.exp(-k * np.square(np.asarray(height) - target))


def posture_deadband(position: np.ndarray, centre: float, half_width: float) -> np.ndarray:
    """sum max(|q - centre| - half_width, 0)^2.

    The paper writes (|q_t - 0.5| - 0.4)^2 for thighs and (|q_c + 1.86| - 0.3)^2 for calves; read
    literally it would push joints *away* from the centre. We read it as the deadband it is meant to
    be: no penalty within +-half_width of the centre, quadratic outside.
    """
    return np.sum(np.square(np.maximum(np.abs(np.asarray(position) - centre) - half_width, 0.0)), axis=-1)


def foot_contact_force(forces: np.ndarray, threshold: float = 100.0) -> np.ndarray:
    """sum max(f - threshold, 0) (N): penalises impacts, not weight support.

    The paper writes -||f_f||; a plain norm would be dominated by the robot's constant ~190 N weight.
    Like legged_gym's ``feet_contact_forces`` we penalise the excess over 100 N per foot.
    """
    return np.sum(np.maximum(np.asarray(forces) - threshold, 0.0), axis=-1)


#: Commanded speed (m/s) below which a command means "stand still" (stand-still and gait terms).
STILL_COMMAND_SPEED = 0.1
#: |yaw-rate command| (rad/s) below which a stand speed command means standing still for the gait clock,
#: whose schedule then puts all four feet down (a turn on the spot needs steps).
STILL_YAW_RATE_COMMAND = 0.1
#: Net foot contact force (N) above which a foot counts as in contact (gait terms, feet slide, evaluation).
FOOT_CONTACT_THRESHOLD = 1.0


def stand_still(leg_offsets: np.ndarray, command_speed: np.ndarray, threshold: float = STILL_COMMAND_SPEED) -> np.ndarray:
    """sum_legs |q - q_default| when the commanded speed is below 0.1 m/s, else 0."""
    active = np.asarray(command_speed) < threshold
    return np.sum(np.abs(leg_offsets), axis=-1) * active


def _walking(command_speed: np.ndarray, threshold: float) -> np.ndarray:
    """True where the commanded speed asks for walking (the gait terms pay only then)."""
    return np.asarray(command_speed) >= threshold


def lin_vel_overshoot(
    command_xy: np.ndarray, velocity_xy: np.ndarray, command_speed: np.ndarray, threshold: float = STILL_COMMAND_SPEED
) -> np.ndarray:
    """max(v . c_hat - |c|, 0) (m/s): walking faster than commanded along the command; 0 for a stand command.

    ``command_speed`` is |c| (the tasks' per-env commanded speed, which the stand-still and gait terms read too).
    Not in the paper. The symmetric kernel ``track_lin_vel`` prices an overshoot like an undershoot; this term
    prices only the overshoot, linearly, so that its gradient does not vanish near the command.
    """
    walking = _walking(command_speed, threshold)
    along = np.sum(np.asarray(command_xy) * velocity_xy, axis=-1) / np.where(walking, command_speed, 1.0)
    return np.maximum(along - command_speed, 0.0) * walking


def feet_air_time(
    swing_time: np.ndarray, touchdown: np.ndarray, command_speed: np.ndarray, target: float,
    threshold: float = STILL_COMMAND_SPEED,
) -> np.ndarray:
    """sum over the feet touching down of (t_air - target), while walking (legged_gym's feet_air_time).

    Rewards swing phases longer than ``target`` s and penalises shorter ones; 0 for a stand command.
    """
    return np.sum((np.asarray(swing_time) - target) * touchdown, axis=-1) * _walking(command_speed, threshold)


def swing_height_shortfall(
    swing_peak: np.ndarray, touchdown: np.ndarray, command_speed: np.ndarray, target: float,
    threshold: float = STILL_COMMAND_SPEED,
) -> np.ndarray:
    """sum over the feet touching down of 1 - min(peak swing height / target, 1), while walking; 0 for a stand command.

    Charged at touchdown: a swing that lifted its foot ``target`` m above the ground under it costs nothing, a shuffle
    up to 1. A penalty, not a bonus per touchdown: session 16's first form, min(peak / target, 1) paid per
    touchdown (run v47), paid for cadence instead of height (the policy walked faster, 0.65 m/s for 0.1-0.3 m/s
    commands, with the same swings). The shipped policy's swings lift the feet' bottoms 4.9 cm above the ground at
    the median (1.2 cm at the 10th percentile; ``scripts/fall_report.py``, rough mix), below the grid boxes' 5-20 cm
    steps. Not in the paper.
    """
    shortfall = 1.0 - np.minimum(np.asarray(swing_peak) / target, 1.0)
    return np.sum(shortfall * touchdown, axis=-1) * _walking(command_speed, threshold)


def leg_ground_contact(touching: np.ndarray) -> np.ndarray:
    """1 where a leg's hip, thigh or calf touches the ground, else 0 (legged_gym's ``collision`` on the thighs and
    calves, IsaacLab's ``undesired_contacts``): stepping onto a box with the shin instead of the foot."""
    return np.asarray(touching, dtype=np.float64)


def diagonal_contact_mismatch(
    in_contact: np.ndarray, command_speed: np.ndarray, threshold: float = STILL_COMMAND_SPEED
) -> np.ndarray:
    """How many diagonal foot pairs (FL-RR, FR-RL; feet ordered FL, FR, RL, RR) disagree on contact, while walking.

    0 at every step of a trot (diagonal feet land and lift together); a walk or a pace pays it.
    """
    contact = np.asarray(in_contact, dtype=np.float64)
    mismatch = np.abs(contact[..., 0] - contact[..., 3]) + np.abs(contact[..., 1] - contact[..., 2])
    return mismatch * _walking(command_speed, threshold)


def trot_stance(in_contact: np.ndarray, command_speed: np.ndarray, threshold: float = STILL_COMMAND_SPEED) -> np.ndarray:
    """1 when the feet in contact are exactly one diagonal pair (FL and RR, or FR and RL), while walking.

    A trot's stance phases; four feet down, a walk's three, a pace's lateral pairs and flight phases all pay 0
    (unlike :func:`diagonal_contact_mismatch`, which standing on four feet also satisfies).
    """
    contact = np.asarray(in_contact, dtype=bool)
    left_diagonal = contact[..., 0] & contact[..., 3] & ~contact[..., 1] & ~contact[..., 2]
    right_diagonal = contact[..., 1] & contact[..., 2] & ~contact[..., 0] & ~contact[..., 3]
    return (left_diagonal | right_diagonal) * _walking(command_speed, threshold).astype(np.float64)


#: Each foot's phase offset in a trot (feet ordered FL, FR, RL, RR): the diagonal pairs FL-RR and FR-RL
#: move together, half a cycle apart.
TROT_PHASE_OFFSETS = np.array([0.0, 0.5, 0.5, 0.0])
#: Width (in cycles) of the smooth step between a scheduled swing and stance: a logistic with this scale
#: is within 0.015 of Walk These Ways' normal-CDF smoothing (sigma 0.07 cycles; Margolis & Agrawal 2022).
GAIT_SCHEDULE_SMOOTHING = 0.04
#: Squared net force (N^2) at which a foot counts as 63 % in contact (Walk These Ways' gait_force_sigma).
GAIT_FORCE_SIGMA = 100.0


def _smooth_step(x: np.ndarray, width: float) -> np.ndarray:
    """A logistic step from 0 (x << 0) to 1 (x >> 0) over ~``width``."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x) / width))


def scheduled_foot_contact(
    phase: np.ndarray, duty_factor: float, offsets: np.ndarray = TROT_PHASE_OFFSETS,
    width: float = GAIT_SCHEDULE_SMOOTHING,
) -> np.ndarray:
    """Each foot's desired contact in [0, 1] at gait phase ``phase`` (cycles, shape (...)): shape (..., 4).

    A foot stands during the first ``duty_factor`` of its own cycle (phase + its offset, mod 1) and
    swings for the rest, with smooth steps between (so that the reward has a gradient in time). The
    stances of the previous, this and the next cycle are summed, so that the schedule is periodic for any
    duty factor (with one cycle only, a long stance would end abruptly at the wrap).
    """
    foot_phase = np.mod(np.asarray(phase)[..., None] + offsets, 1.0)
    return sum(_smooth_step(foot_phase - start, width) * (1.0 - _smooth_step(foot_phase - start - duty_factor, width))
               for start in (-1.0, 0.0, 1.0))


def gait_schedule_mismatch(desired_contact: np.ndarray, foot_forces: np.ndarray, sigma: float = GAIT_FORCE_SIGMA) -> np.ndarray:
    """Mean over the feet of |desired contact - soft measured contact| in [0, 1], soft contact 1 - exp(-f^2/sigma).

    Walk These Ways' two contact-schedule terms in one: force on a foot that should swing, and no force
    on a foot that should stand, both cost. 0 for a foot pattern that follows the schedule exactly.
    """
    soft_contact = 1.0 - np.exp(-np.square(np.asarray(foot_forces)) / sigma)
    return np.mean(np.abs(np.asarray(desired_contact) - soft_contact), axis=-1)


# -------------------------------------------------------------------------------------- stage-2 specific


def vertical_velocity(base_velocity_z: np.ndarray) -> np.ndarray:
    """(v_z)^2."""
    return np.square(base_velocity_z)


def gripper_closure(gripper_position: np.ndarray, k: float = 40.0) -> np.ndarray:
    """exp(-40 q_grip): the carriage closed on the handle (q_grip = 0 is fully closed)."""
    return np.exp(-k * np.asarray(gripper_position))


def feet_slide(foot_speeds: np.ndarray, in_contact: np.ndarray) -> np.ndarray:
    """sum over feet in contact of ||v_foot||_2 (horizontal foot speed)."""
    return np.sum(np.asarray(foot_speeds) * in_contact, axis=-1)


def cart_height_violation(handle_height: np.ndarray, nominal: float, tolerance: float) -> np.ndarray:
    """1 where the cart's handle is more than ``tolerance`` off its resting height (lifted or tipped cart)."""
    return (np.abs(np.asarray(handle_height) - nominal) > tolerance).astype(np.float64)


def weighted_sum(terms: Mapping[str, np.ndarray], weights: Mapping[str, float], dt: float) -> np.ndarray:
    """dt * sum_i w_i * term_i, checking that every weighted term exists."""
    missing = sorted(set(weights) - set(terms))
    if missing:
        raise KeyError(f"reward weights name terms that were not computed: {missing}")
    return dt * sum(weights[name] * np.asarray(terms[name]) for name in weights)

"""Stage-1 commands (paper Table "Command ranges for reference locomotion policy")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pamp.tasks.geometry import quat_from_euler, wrap_angle
from pamp.tasks.validation import check_interval


@dataclass(frozen=True)
class CommandConfig:
    """Command ranges and resampling; defaults are the paper's table."""

    lin_vel_x: tuple[float, float] = (0.1, 1.0)  # m/s, plus the zero command below
    zero_velocity_probability: float = 0.2  # share of "stand still" commands ({0} in the table)
    # The heading target is drawn relative to the current yaw; the yaw-rate command is the heading
    # error correction w = clip(k (beta_cmd - yaw), +-w_max) (IsaacLab's heading command, k = 0.5).
    heading_offset: tuple[float, float] = (-np.pi, np.pi)
    heading_stiffness: float = 0.5
    max_yaw_rate: float = 0.8  # rad/s, the paper's stage-2 training range
    ee_pos_x: tuple[float, float] = (0.1, 0.6)
    ee_pos_y: tuple[float, float] = (-0.4, 0.4)
    ee_pos_z: tuple[float, float] = (0.15, 0.4)
    ee_roll: float = np.pi / 2
    ee_pitch: tuple[float, float] = (-0.1, 0.1)
    ee_yaw: float = 0.0
    resampling_time: tuple[float, float] = (4.0, 8.0)  # s; the paper resamples during episodes

    def __post_init__(self) -> None:
        for name in ("lin_vel_x", "heading_offset", "ee_pos_x", "ee_pos_y", "ee_pos_z", "ee_pitch", "resampling_time"):
            check_interval(name, getattr(self, name))
        if self.lin_vel_x[0] < 0:
            raise ValueError(f"command range lin_vel_x={self.lin_vel_x} must be non-negative (forward only)")
        if not 0.0 <= self.zero_velocity_probability <= 1.0:
            raise ValueError(f"zero_velocity_probability={self.zero_velocity_probability} must be in [0, 1]")
        if self.heading_stiffness <= 0 or self.max_yaw_rate <= 0:
            raise ValueError(
                f"heading_stiffness={self.heading_stiffness} and max_yaw_rate={self.max_yaw_rate} must be positive"
            )
        if self.resampling_time[0] <= 0:
            raise ValueError(f"resampling_time={self.resampling_time} must be positive")


@dataclass
class LocomotionCommand:
    """One sampled command: base velocity, heading target, end-effector pose in the base frame."""

    lin_vel: np.ndarray  # (2,) v_x, v_y
    heading: float  # world-frame heading target (rad)
    ee_pos: np.ndarray  # (3,)
    ee_quat: np.ndarray  # (4,)

    @property
    def speed(self) -> float:
        """Commanded planar speed."""
        return float(planar_speed(self.lin_vel))


def planar_speed(lin_vel: np.ndarray) -> np.ndarray:
    """``|v|`` of planar velocities ``(..., 2)``: elementwise, so one env and a batch round alike."""
    lin_vel = np.asarray(lin_vel, dtype=np.float64)
    return np.hypot(lin_vel[..., 0], lin_vel[..., 1])


def sample_command(config: CommandConfig, yaw: float, rng: np.random.RandomState) -> LocomotionCommand:
    """Draws a command from the configured ranges (heading relative to the current yaw)."""
    speed = 0.0 if rng.uniform() < config.zero_velocity_probability else rng.uniform(*config.lin_vel_x)
    pitch = rng.uniform(*config.ee_pitch)
    return LocomotionCommand(
        lin_vel=np.array([speed, 0.0]),
        heading=float(wrap_angle(yaw + rng.uniform(*config.heading_offset))),
        ee_pos=np.array([rng.uniform(*config.ee_pos_x), rng.uniform(*config.ee_pos_y), rng.uniform(*config.ee_pos_z)]),
        ee_quat=quat_from_euler(config.ee_roll, pitch, config.ee_yaw),
    )


def heading_yaw_rate(config: CommandConfig, heading_target: float | np.ndarray, yaw: float | np.ndarray):
    """The yaw-rate command that corrects the heading error (a float, or an array for arrays of envs)."""
    error = wrap_angle(np.asarray(heading_target, dtype=np.float64) - yaw)
    rate = np.clip(config.heading_stiffness * error, -config.max_yaw_rate, config.max_yaw_rate)
    return float(rate) if rate.ndim == 0 else rate

"""Command ranges of the low-level policy, the cart pose type and the Stanley controller settings.

This module is the single source of truth for the interface between the high-level path-following
controller and whatever executes its commands (the kinematic cart model, the MuJoCo cart env):
the command ranges are defined here once and imported by the controller, the plants and the envs.

Sign conventions (world frame, z up): yaw is measured counter-clockwise from the world x axis,
a positive yaw-rate command turns the cart to the left (counter-clockwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

#: Forward-velocity command range of the policy (m/s): the paper's Table "Command ranges",
#: v_x in [0.0, 0.0] U [0.1, 1.0]; the path follower always moves, so it uses [0.1, 1.0].
V_CMD_MIN: float = 0.1
V_CMD_MAX: float = 1.0
#: Yaw-rate command range of the policy (rad/s): the "limits of the training distribution
#: (-0.8 to 0.8 rad/s)" of the paper's Path Tracking section.
YAW_RATE_CMD_MIN: float = -0.8
YAW_RATE_CMD_MAX: float = 0.8
#: The command sent once the end of the path is reached: standing still, the [0.0, 0.0] part of
#: the paper's v_x range.
STOP_COMMAND: tuple[float, float] = (0.0, 0.0)
#: Remaining arc length (m) below which the end of a path counts as reached.
DEFAULT_GOAL_TOLERANCE: float = 0.1
#: Closest-point search window behind / ahead of the previous closest point (m of arc length),
#: and the distance (m) from the path beyond which the tracker also runs a global search.
DEFAULT_WINDOW_BEHIND: float = 0.5
DEFAULT_WINDOW_AHEAD: float = 1.5
DEFAULT_REACQUIRE_DISTANCE: float = 0.5


@dataclass(frozen=True)
class CartPose:
    """Planar pose of the cart in the world frame: position (m), yaw (rad, CCW from x), forward speed (m/s)."""

    x: float
    y: float
    yaw: float
    speed: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float, np.floating, np.integer)) or not math.isfinite(value):
                raise ValueError(f"CartPose.{f.name} must be a finite number, got {value!r}")

    @property
    def position(self) -> np.ndarray:
        """Position [x, y] as a numpy array."""
        return np.array([self.x, self.y], dtype=np.float64)


def _require(condition: bool, name: str, value: object, requirement: str) -> None:
    if not condition:
        raise ValueError(f"StanleyConfig.{name} must be {requirement}, got {value!r}")


@dataclass(frozen=True)
class StanleyConfig:
    """Gains, limits and options of :class:`pamp.control.StanleyController`.

    The yaw-rate law is the paper's
    ``omega = -k_theta * e_head - arctan(k_e * e_tr / (v_target + softening))``
    (``softening = 0`` is exactly the paper's form; Hoffmann et al.'s Stanley controller adds a
    softening constant so the arctan term stays bounded at low speed).
    The defaults were tuned by a small grid search on :class:`pamp.control.KinematicCart` over the
    three evaluation paths (k_theta in 1.5-5, k_e in 1.5-10, cruise 0.5-0.8 m/s, budget 0.3-0.5
    rad/s, smoothing 0.05-0.2 s); the paper does not give its values. Faster cruise speeds and
    larger budgets trade accuracy for time on the path.
    """

    #: Heading-error gain (1/s).
    k_theta: float = 4.0
    #: Cross-track-error gain (1/s). The arctan, a steering angle in Stanley's law, is used as a
    #: yaw rate (rad/s) as in the paper, so the linearised straight-line error dynamics are
    #: e'' + k_theta e' + k_e e = 0 (per second squared), independent of speed. On a curve without
    #: feed-forward the steady cross-track error is v^2 |kappa| / k_e.
    k_e: float = 6.0
    #: Softening constant added to v_target in the arctan term (m/s).
    softening: float = 0.0
    #: Target speed on a straight path with zero tracking error (m/s).
    cruise_speed: float = 0.5
    #: Clipping range of the speed command (m/s); must lie inside [V_CMD_MIN, V_CMD_MAX].
    min_speed: float = V_CMD_MIN
    max_speed: float = V_CMD_MAX
    #: Clipping magnitude of the yaw-rate command (rad/s); at most YAW_RATE_CMD_MAX.
    max_yaw_rate: float = YAW_RATE_CMD_MAX
    #: Curvature slow-down: the target speed is at most this yaw rate divided by |kappa|, so that
    #: following the curve needs at most this much of the yaw-rate range (rad/s).
    curvature_yaw_rate_budget: float = 0.3
    #: Tracking-error slow-down: v_target = cruise / (1 + c_e |e_tr| + c_h |e_head|) (1/m, 1/rad).
    track_error_slowdown: float = 2.0
    heading_error_slowdown: float = 1.0
    #: Time constant of the first-order smoothing of both commands (s); 0 disables smoothing.
    smoothing_time_constant: float = 0.1
    #: Look-ahead (off by default, which reproduces the paper's controller): add the feed-forward
    #: yaw rate v_cmd * kappa, kappa taken ``feedforward_preview`` metres ahead of the closest point
    #: and v_cmd the smoothed speed command, and slow down for the largest |kappa| within
    #: ``slowdown_preview`` metres ahead (0: the curvature at the closest point only).
    feedforward: bool = False
    feedforward_preview: float = 0.0
    slowdown_preview: float = 0.0
    #: Remaining arc length (m) at which the path counts as done.
    goal_tolerance: float = DEFAULT_GOAL_TOLERANCE
    #: Closest-point tracking window (m of arc length) and global re-acquisition distance (m).
    window_behind: float = DEFAULT_WINDOW_BEHIND
    window_ahead: float = DEFAULT_WINDOW_AHEAD
    reacquire_distance: float = DEFAULT_REACQUIRE_DISTANCE

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                _require(isinstance(value, bool), f.name, value, "a bool")
            else:
                _require(
                    isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value),
                    f.name, value, "a finite number",
                )
        for name in ("k_theta", "k_e", "curvature_yaw_rate_budget", "goal_tolerance", "window_ahead",
                     "window_behind", "reacquire_distance", "max_yaw_rate"):
            _require(getattr(self, name) > 0.0, name, getattr(self, name), "> 0")
        for name in ("softening", "track_error_slowdown", "heading_error_slowdown", "smoothing_time_constant",
                     "feedforward_preview", "slowdown_preview"):
            _require(getattr(self, name) >= 0.0, name, getattr(self, name), ">= 0")
        _require(V_CMD_MIN <= self.min_speed <= V_CMD_MAX, "min_speed", self.min_speed,
                 f"inside the policy's speed command range [{V_CMD_MIN}, {V_CMD_MAX}] m/s")
        _require(V_CMD_MIN <= self.max_speed <= V_CMD_MAX, "max_speed", self.max_speed,
                 f"inside the policy's speed command range [{V_CMD_MIN}, {V_CMD_MAX}] m/s")
        _require(self.min_speed <= self.max_speed, "max_speed", self.max_speed, f">= min_speed ({self.min_speed})")
        _require(self.min_speed <= self.cruise_speed <= self.max_speed, "cruise_speed", self.cruise_speed,
                 f"inside [min_speed, max_speed] = [{self.min_speed}, {self.max_speed}] m/s")
        _require(self.max_yaw_rate <= YAW_RATE_CMD_MAX, "max_yaw_rate", self.max_yaw_rate,
                 f"inside the policy's yaw-rate command range (0, {YAW_RATE_CMD_MAX}] rad/s")

    def with_lookahead(self) -> "StanleyConfig":
        """This config with the tuned curvature look-ahead switched on.

        Feed-forward from 0.15 m ahead (about the distance covered during the plant's lag) and
        slow-down for the sharpest curvature within 0.25 m ahead; a longer slow-down preview is
        more accurate on BeatPath but slower (0.5 m: ~75% longer than without look-ahead).
        """
        return replace(self, feedforward=True, feedforward_preview=0.15, slowdown_preview=0.25)

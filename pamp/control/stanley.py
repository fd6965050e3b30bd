"""The Stanley path-following controller of the paper's high level.

Section "Trajectory Following via Feedback Control": at each control step find the closest path
point, compute the cross-track error e_tr and heading error e_head, and command

    omega_target = -k_theta * e_head - arctan(k_e * e_tr / v_target)

with a target speed that drops for large tracking errors or large curvature; both commands are
then smoothed and clipped to the policy's command ranges (:mod:`pamp.control.config`).

Sign convention: e_tr > 0 when the cart is left of the path (seen along the direction of travel),
e_head = yaw - path heading > 0 when the cart points left of the tangent, omega > 0 turns left
(counter-clockwise). Both error terms therefore steer back towards the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from pamp.control.config import STOP_COMMAND, CartPose, StanleyConfig
from pamp.control.paths import ClosestPointTracker, PlanarPath
from pamp.tasks.geometry import wrap_angle


@runtime_checkable
class CommandSource(Protocol):
    """Anything that turns the cart pose into a (forward speed m/s, yaw rate rad/s) command."""

    def reset(self, pose: CartPose) -> None:
        """Start a new episode from ``pose``."""

    def __call__(self, pose: CartPose) -> tuple[float, float]:
        """The command for the current pose."""


@dataclass(frozen=True)
class StanleyStep:
    """What the controller computed at one step (for logging and plots)."""

    path_parameter: float
    arc_position: float
    cross_track_error: float
    heading_error: float
    curvature: float
    target_speed: float
    target_yaw_rate: float
    speed_command: float
    yaw_rate_command: float


class StanleyController:
    """Stanley path follower producing (v_cmd, yaw_rate_cmd) for a cart pose; a :class:`CommandSource`.

    ``dt`` is the control period (s), used by the first-order command smoothing. Once the
    closest point is within ``config.goal_tolerance`` of the path end, :attr:`done` latches and the
    controller returns :data:`pamp.control.config.STOP_COMMAND` until the next :meth:`reset`.
    """

    def __init__(self, path: PlanarPath, config: StanleyConfig | None = None, *, dt: float):
        if not isinstance(path, PlanarPath):
            raise TypeError(f"StanleyController needs a PlanarPath, got {type(path).__name__}")
        config = StanleyConfig() if config is None else config
        if not isinstance(config, StanleyConfig):
            raise TypeError(f"StanleyController config must be a StanleyConfig, got {type(config).__name__}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"StanleyController dt must be a finite number > 0, got {dt!r}")
        self.path = path
        self.config = config
        self.dt = float(dt)
        self._tracker = ClosestPointTracker(
            path,
            window_behind=config.window_behind,
            window_ahead=config.window_ahead,
            reacquire_distance=config.reacquire_distance,
        )
        # Exact discretisation of a first-order lag with time constant tau at period dt.
        tau = config.smoothing_time_constant
        self._smoothing = 1.0 if tau == 0.0 else 1.0 - math.exp(-self.dt / tau)
        self._is_reset = False
        self._done = False
        self._speed_command = config.min_speed
        self._yaw_rate_command = 0.0
        self._last_step: StanleyStep | None = None

    def reset(self, pose: CartPose) -> None:
        """Start a new episode: global closest-point search from ``pose``, smoothing state from its speed."""
        _check_pose(pose)
        self._tracker.reset(pose.position)
        self._is_reset = True
        self._done = False
        self._speed_command = float(np.clip(pose.speed, self.config.min_speed, self.config.max_speed))
        self._yaw_rate_command = 0.0
        self._last_step = None

    def __call__(self, pose: CartPose) -> tuple[float, float]:
        """The smoothed, clipped (v_cmd m/s, yaw_rate_cmd rad/s) for ``pose``; STOP_COMMAND once done."""
        if not self._is_reset:
            raise RuntimeError("StanleyController called before reset(pose)")
        _check_pose(pose)
        if self._done:
            return STOP_COMMAND
        cfg, path = self.config, self.path
        t = self._tracker.update(pose.position)
        s = self._tracker.arc_position
        if self._tracker.remaining_arc_length <= cfg.goal_tolerance:
            self._done = True
            return STOP_COMMAND

        closest = path.project(pose.position, t)
        e_tr = closest.cross_track_error
        e_head = float(wrap_angle(pose.yaw - closest.heading))
        kappa = closest.curvature

        if cfg.slowdown_preview > 0.0:
            t_preview = float(path.approximate_parameter_at_arc_length(s + cfg.slowdown_preview))
            slowdown_curvature = path.max_abs_curvature(t, max(t, t_preview))
        else:
            slowdown_curvature = abs(kappa)
        v_target = self.target_speed(slowdown_curvature, e_tr, e_head)

        v_smooth = self._speed_command + self._smoothing * (v_target - self._speed_command)
        self._speed_command = float(np.clip(v_smooth, cfg.min_speed, cfg.max_speed))

        omega_target = -cfg.k_theta * e_head - math.atan(cfg.k_e * e_tr / (v_target + cfg.softening))
        if cfg.feedforward:
            # The yaw rate that keeps the cart on the curve ahead at the speed actually commanded.
            t_ff = path.parameter_at_arc_length(min(s + cfg.feedforward_preview, path.length))
            omega_target += self._speed_command * float(path.curvature(t_ff))
        omega_smooth = self._yaw_rate_command + self._smoothing * (omega_target - self._yaw_rate_command)
        self._yaw_rate_command = float(np.clip(omega_smooth, -cfg.max_yaw_rate, cfg.max_yaw_rate))
        self._last_step = StanleyStep(
            path_parameter=t,
            arc_position=s,
            cross_track_error=e_tr,
            heading_error=e_head,
            curvature=kappa,
            target_speed=v_target,
            target_yaw_rate=omega_target,
            speed_command=self._speed_command,
            yaw_rate_command=self._yaw_rate_command,
        )
        return self._speed_command, self._yaw_rate_command

    def target_speed(self, abs_curvature: float, cross_track_error: float, heading_error: float) -> float:
        """Speed heuristic: cruise / (1 + c_e|e_tr| + c_h|e_head|), capped at budget / |kappa|, clipped."""
        cfg = self.config
        v = cfg.cruise_speed / (1.0 + cfg.track_error_slowdown * abs(cross_track_error)
                                + cfg.heading_error_slowdown * abs(heading_error))
        if abs_curvature > 0.0:
            v = min(v, cfg.curvature_yaw_rate_budget / abs_curvature)
        return float(np.clip(v, cfg.min_speed, cfg.max_speed))

    @property
    def done(self) -> bool:
        """Whether the end of the path has been reached since the last reset."""
        return self._done

    @property
    def last_step(self) -> StanleyStep | None:
        """Everything computed at the last non-stop step (None right after reset)."""
        return self._last_step

    @property
    def last_cross_track_error(self) -> float:
        """Signed cross-track error at the last step (m, positive left of the path)."""
        return self._require_step().cross_track_error

    @property
    def last_heading_error(self) -> float:
        """Heading error at the last step (rad, positive pointing left of the tangent)."""
        return self._require_step().heading_error

    @property
    def progress(self) -> float:
        """Fraction of the path's arc length covered by the closest point, in [0, 1]."""
        return self._tracker.arc_position / self.path.length

    def _require_step(self) -> StanleyStep:
        if self._last_step is None:
            raise RuntimeError("no control step since reset: call the controller first")
        return self._last_step


def _check_pose(pose: CartPose) -> None:
    if not isinstance(pose, CartPose):
        raise TypeError(f"expected a CartPose, got {type(pose).__name__}")

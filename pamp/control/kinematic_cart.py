"""A kinematic cart model for testing and tuning the path follower without physics.

A unicycle whose forward speed and yaw rate follow the commands through first-order lags, a
stand-in for "legged robot + policy + cart" tracking a velocity command. The lag time constants
are our assumptions (the paper gives none): 0.3 s on speed, 0.2 s on yaw rate.
"""

from __future__ import annotations

import math

from pamp.control.config import CartPose
from pamp.tasks.geometry import wrap_angle

#: Default control period (s): the paper's policy runs at 60 Hz.
DEFAULT_DT: float = 1.0 / 60.0


class KinematicCart:
    """Unicycle with first-order velocity lags; a :class:`pamp.eval.path_tracking.CartPlant`."""

    def __init__(self, dt: float = DEFAULT_DT, *, speed_time_constant: float = 0.3, yaw_rate_time_constant: float = 0.2):
        for name, value in (("dt", dt), ("speed_time_constant", speed_time_constant),
                            ("yaw_rate_time_constant", yaw_rate_time_constant)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"KinematicCart {name} must be a finite number > 0, got {value!r}")
        self.dt = float(dt)
        self.speed_time_constant = float(speed_time_constant)
        self.yaw_rate_time_constant = float(yaw_rate_time_constant)
        # Exact discretisation of the lags for a command held over one period.
        self._speed_gain = 1.0 - math.exp(-self.dt / self.speed_time_constant)
        self._yaw_rate_gain = 1.0 - math.exp(-self.dt / self.yaw_rate_time_constant)
        self._pose: CartPose | None = None
        self._yaw_rate = 0.0

    def reset(self, pose: CartPose) -> CartPose:
        """Place the cart at ``pose`` (moving at ``pose.speed``, not turning); returns the pose."""
        if not isinstance(pose, CartPose):
            raise TypeError(f"KinematicCart.reset expects a CartPose, got {type(pose).__name__}")
        self._pose = CartPose(pose.x, pose.y, float(wrap_angle(pose.yaw)), pose.speed)
        self._yaw_rate = 0.0
        return self._pose

    def step(self, v_cmd: float, omega_cmd: float) -> CartPose:
        """Advance one period under the command (m/s, rad/s); returns the new pose."""
        if self._pose is None:
            raise RuntimeError("KinematicCart.step called before reset(pose)")
        for name, value in (("v_cmd", v_cmd), ("omega_cmd", omega_cmd)):
            if not math.isfinite(value):
                raise ValueError(f"KinematicCart.step {name} must be finite, got {value!r}")
        pose = self._pose
        v = pose.speed + self._speed_gain * (v_cmd - pose.speed)
        omega = self._yaw_rate + self._yaw_rate_gain * (omega_cmd - self._yaw_rate)
        # Exact unicycle motion with v and omega held constant over the period (an arc).
        yaw_next = pose.yaw + omega * self.dt
        if abs(omega) > 1e-9:
            dx = v / omega * (math.sin(yaw_next) - math.sin(pose.yaw))
            dy = -v / omega * (math.cos(yaw_next) - math.cos(pose.yaw))
        else:
            dx = v * self.dt * math.cos(pose.yaw)
            dy = v * self.dt * math.sin(pose.yaw)
        self._pose = CartPose(pose.x + dx, pose.y + dy, float(wrap_angle(yaw_next)), v)
        self._yaw_rate = omega
        return self._pose

    @property
    def pose(self) -> CartPose:
        """The current pose."""
        if self._pose is None:
            raise RuntimeError("KinematicCart has not been reset")
        return self._pose

    @property
    def yaw_rate(self) -> float:
        """The current yaw rate (rad/s)."""
        return self._yaw_rate

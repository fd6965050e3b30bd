"""Stanley controller: sign convention, speed heuristic, clipping, done, config validation."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pamp.control import (
    STOP_COMMAND,
    V_CMD_MAX,
    V_CMD_MIN,
    YAW_RATE_CMD_MAX,
    YAW_RATE_CMD_MIN,
    BeatPath,
    CartPose,
    CirclePath,
    CommandSource,
    KinematicCart,
    StanleyConfig,
    StanleyController,
    StraightPath,
)

DT = 1.0 / 30.0


def first_command(path, pose, config=None):
    controller = StanleyController(path, config or StanleyConfig(smoothing_time_constant=0.0), dt=DT)
    controller.reset(pose)
    return controller(pose), controller


@pytest.mark.parametrize(
    "pose, expected_sign",
    [
        (CartPose(2.0, 0.2, 0.0), -1.0),  # left of the path -> turn right
        (CartPose(2.0, -0.2, 0.0), 1.0),  # right of the path -> turn left
        (CartPose(2.0, 0.0, 0.3), -1.0),  # pointing left of the tangent -> turn right
        (CartPose(2.0, 0.0, -0.3), 1.0),  # pointing right -> turn left
    ],
)
def test_both_error_terms_steer_back_towards_the_path(pose, expected_sign):
    (v, omega), controller = first_command(StraightPath(8.0), pose)
    assert math.copysign(1.0, omega) == expected_sign
    assert controller.last_cross_track_error == pytest.approx(pose.y)
    assert controller.last_heading_error == pytest.approx(pose.yaw)


def test_yaw_rate_is_the_papers_law_without_smoothing():
    config = StanleyConfig(smoothing_time_constant=0.0, k_theta=1.3, k_e=0.7)
    pose = CartPose(3.0, -0.05, 0.1)
    (v, omega), controller = first_command(StraightPath(8.0), pose, config)
    step = controller.last_step
    expected = -1.3 * 0.1 - math.atan(0.7 * -0.05 / step.target_speed)
    assert omega == pytest.approx(expected, rel=1e-9)
    assert v == pytest.approx(step.target_speed)


def test_target_speed_slows_down_for_curvature_and_tracking_error():
    controller = StanleyController(StraightPath(8.0), StanleyConfig(), dt=DT)
    cruise = controller.target_speed(0.0, 0.0, 0.0)
    assert cruise == pytest.approx(StanleyConfig().cruise_speed)
    speeds_by_curvature = [controller.target_speed(k, 0.0, 0.0) for k in (0.2, 0.8, 2.0, 10.0)]
    speeds_by_error = [controller.target_speed(0.0, e, 0.0) for e in (0.05, 0.2, 0.5)]
    speeds_by_heading = [controller.target_speed(0.0, 0.0, h) for h in (0.1, 0.5, 1.5)]
    for speeds in (speeds_by_curvature, speeds_by_error, speeds_by_heading):
        assert all(a >= b for a, b in zip([cruise] + speeds, speeds))
        assert speeds[-1] < cruise
    assert speeds_by_curvature[-1] == V_CMD_MIN  # clipped at the bottom of the command range
    # The curvature cap keeps v * |kappa| within the yaw-rate budget.
    assert controller.target_speed(2.0, 0.0, 0.0) * 2.0 == pytest.approx(StanleyConfig().curvature_yaw_rate_budget)


def test_commands_stay_inside_the_policy_ranges_for_arbitrary_poses():
    rng = np.random.default_rng(3)
    path = BeatPath()
    controller = StanleyController(path, StanleyConfig().with_lookahead(), dt=DT)
    controller.reset(CartPose(0.0, 0.0, 0.0))
    for _ in range(400):
        # Far off the path, backwards, sideways: the clipping must hold anyway.
        pose = CartPose(rng.uniform(-1, 12), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi), rng.uniform(0, 1))
        v, omega = controller(pose)
        if controller.done:
            assert (v, omega) == STOP_COMMAND
            controller.reset(pose)
            continue
        assert V_CMD_MIN <= v <= V_CMD_MAX
        assert YAW_RATE_CMD_MIN <= omega <= YAW_RATE_CMD_MAX


def test_smoothing_is_a_first_order_lag():
    tau = 0.3
    config = StanleyConfig(smoothing_time_constant=tau, track_error_slowdown=0.0, heading_error_slowdown=0.0)
    path = StraightPath(20.0)
    controller = StanleyController(path, config, dt=DT)
    pose = CartPose(1.0, 0.0, 0.0)
    controller.reset(pose)  # at rest: the smoothed speed starts at the minimum command
    speeds = [controller(pose)[0] for _ in range(30)]
    alpha = 1.0 - math.exp(-DT / tau)
    expected = config.cruise_speed + (V_CMD_MIN - config.cruise_speed) * (1.0 - alpha) ** np.arange(1, 31)
    np.testing.assert_allclose(speeds, expected, rtol=1e-12)


def test_done_at_the_end_of_the_path_and_reset_clears_it():
    path = StraightPath(3.0)
    cart = KinematicCart(DT)
    controller = StanleyController(path, dt=DT)
    pose = cart.reset(CartPose(0.0, 0.1, 0.0))
    controller.reset(pose)
    for _ in range(int(60 / DT)):
        command = controller(pose)
        if controller.done:
            break
        pose = cart.step(*command)
    assert controller.done
    assert command == STOP_COMMAND
    assert path.length - controller.last_step.arc_position <= controller.config.goal_tolerance + 0.05
    assert controller(pose) == STOP_COMMAND  # latched
    controller.reset(CartPose(0.0, 0.0, 0.0))
    assert not controller.done
    assert controller(CartPose(0.0, 0.0, 0.0)) != STOP_COMMAND


def test_feedforward_supplies_the_curve_yaw_rate():
    circle = CirclePath(2.0)
    pose = CartPose(0.0, -2.0, 0.0)  # on the circle, tangent to it: no feedback error
    config = StanleyConfig(smoothing_time_constant=0.0)
    (_, omega_paper), _ = first_command(circle, pose, config)
    (v, omega_ff), _ = first_command(circle, pose, replace(config, feedforward=True))
    assert omega_paper == pytest.approx(0.0, abs=1e-9)
    assert omega_ff == pytest.approx(v / 2.0)


def test_slowdown_preview_slows_down_before_a_sharp_turn():
    beat = BeatPath()  # the first beat starts at x = 1.5 m after a straight lead
    pose = CartPose(1.2, 0.0, 0.0)
    config = StanleyConfig(smoothing_time_constant=0.0)
    (v_paper, _), _ = first_command(beat, pose, config)
    (v_preview, _), _ = first_command(beat, pose, replace(config, slowdown_preview=0.5))
    assert v_paper == pytest.approx(config.cruise_speed)
    assert v_preview < 0.5 * v_paper


def test_is_a_command_source_and_needs_a_reset():
    controller = StanleyController(StraightPath(), dt=DT)
    assert isinstance(controller, CommandSource)
    with pytest.raises(RuntimeError, match="before reset"):
        controller(CartPose(0.0, 0.0, 0.0))
    with pytest.raises(TypeError, match="CartPose"):
        controller.reset((0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("k_theta", 0.0, r"k_theta must be > 0, got 0.0"),
        ("k_e", -1.0, r"k_e must be > 0, got -1.0"),
        ("k_e", math.nan, r"k_e must be a finite number, got nan"),
        ("min_speed", 0.05, r"min_speed must be inside the policy's speed command range \[0.1, 1.0\] m/s, got 0.05"),
        ("max_speed", 1.5, r"max_speed must be inside the policy's speed command range \[0.1, 1.0\] m/s, got 1.5"),
        ("max_yaw_rate", 1.0, r"max_yaw_rate must be inside the policy's yaw-rate command range"),
        ("cruise_speed", 0.05, r"cruise_speed must be inside \[min_speed, max_speed\]"),
        ("smoothing_time_constant", -0.1, r"smoothing_time_constant must be >= 0, got -0.1"),
        ("feedforward", 1, r"feedforward must be a bool, got 1"),
    ],
)
def test_bad_config_values_are_rejected_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        StanleyConfig(**{field: value})


def test_bad_pose_and_dt_are_rejected():
    with pytest.raises(ValueError, match=r"CartPose.yaw must be a finite number, got nan"):
        CartPose(0.0, 0.0, math.nan)
    with pytest.raises(ValueError, match=r"dt must be a finite number > 0, got 0"):
        StanleyController(StraightPath(), dt=0)

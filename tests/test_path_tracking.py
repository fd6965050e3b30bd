"""Closed loop on the kinematic cart: convergence, bounded error, clipping, look-ahead, statistics, plots."""

from __future__ import annotations

import math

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
    KinematicCart,
    RiverPath,
    SincPath,
    StanleyConfig,
    StanleyController,
    StraightPath,
)
from pamp.eval import (
    CartPlant,
    aggregate_runs,
    confidence_interval_95,
    plot_path_tracking,
    random_start_pose,
    run_path_tracking,
    student_t_975,
)

DT = 1.0 / 30.0  # half the policy rate keeps the closed-loop tests fast
LATERAL_OFFSET = 0.4  # m, left of the path start
HEADING_OFFSET = -0.5  # rad, pointing to the right of the path
#: Cross-track error bound after convergence (m); BeatPath's 3 1/m turns are the hardest.
SETTLED_BOUND = {"BeatPath": 0.12, "RiverPath": 0.06, "SincPath": 0.1, "StraightPath": 0.01, "CirclePath": 0.06}
SETTLE_ARC = 3.0  # m of path after which the start offset must be gone

# The circle runs 1.25 laps, so its second lap lies on its first: reaching the end needs a
# closest-point search that does not jump back to the first lap when the cart comes round.
PATHS = {p.name: p for p in (BeatPath(), RiverPath(), SincPath(), StraightPath(8.0), CirclePath(1.5, sweep=2.5 * math.pi))}


def displaced_start(path):
    """Start 0.4 m left of the path start, yaw 0.5 rad to the right of its tangent."""
    start = path.position(path.t_min) + LATERAL_OFFSET * path.left_normal(path.t_min)
    return CartPose(float(start[0]), float(start[1]), float(path.heading(path.t_min)) + HEADING_OFFSET)


def run(path, config=None, start=None):
    cart = KinematicCart(DT)
    controller = StanleyController(path, config, dt=DT)
    return run_path_tracking(cart, controller, path, max_time=150.0, start_pose=start or displaced_start(path))


@pytest.fixture(scope="module")
def paper_runs():
    return {name: run(path) for name, path in PATHS.items()}


@pytest.mark.parametrize("name", PATHS)
def test_converges_from_a_displaced_misoriented_start_and_stays_close(paper_runs, name):
    result = paper_runs[name]
    assert result.reached_end
    errors = np.abs(result.cross_track_errors)
    assert errors[0] == pytest.approx(LATERAL_OFFSET, abs=1e-9)
    settled = result.arc_positions > SETTLE_ARC
    assert settled.sum() > 100
    assert errors[settled].max() < SETTLED_BOUND[name]
    # The start offset is corrected within a few seconds.
    assert errors[int(4.0 / DT) :].min() < 0.1 * LATERAL_OFFSET
    assert np.all(np.diff(result.arc_positions) > -1e-3), "progress along the path never jumps back"


@pytest.mark.parametrize("name", PATHS)
def test_commands_stay_inside_the_clipping_ranges(paper_runs, name):
    v, omega = paper_runs[name].commands.T
    assert np.all((v >= V_CMD_MIN) & (v <= V_CMD_MAX))
    assert np.all((omega >= YAW_RATE_CMD_MIN) & (omega <= YAW_RATE_CMD_MAX))
    assert v.min() < 0.6 * v.max() or name in ("StraightPath",), "the speed heuristic should slow down somewhere"


def test_result_arrays_are_consistent(paper_runs):
    result = paper_runs["RiverPath"]
    n = len(result.commands)
    assert result.poses.shape == (n + 1, 4)
    assert result.cross_track_errors.shape == result.arc_positions.shape == result.times.shape == (n + 1,)
    np.testing.assert_allclose(np.diff(result.times), DT)
    assert result.mean_cross_track_error == pytest.approx(np.mean(np.abs(result.cross_track_errors)))
    assert result.max_cross_track_error >= result.mean_cross_track_error
    following = result.arc_positions > 2.0
    settled = result.mean_cross_track_error_after(2.0)
    assert settled == pytest.approx(np.mean(np.abs(result.cross_track_errors[following])))
    assert settled < 0.5 * result.mean_cross_track_error  # the displaced start dominates the overall mean
    assert math.isnan(result.mean_cross_track_error_after(1e3))
    assert result.arc_positions[-1] >= PATHS["RiverPath"].length - 0.1


def test_lookahead_does_not_make_beat_path_worse(paper_runs):
    path = PATHS["BeatPath"]
    with_lookahead = run(path, StanleyConfig().with_lookahead())
    assert with_lookahead.reached_end
    assert with_lookahead.mean_cross_track_error <= paper_runs["BeatPath"].mean_cross_track_error
    settled = with_lookahead.arc_positions > SETTLE_ARC
    baseline_settled = paper_runs["BeatPath"].arc_positions > SETTLE_ARC
    assert np.abs(with_lookahead.cross_track_errors[settled]).max() <= np.abs(
        paper_runs["BeatPath"].cross_track_errors[baseline_settled]
    ).max()


def test_stop_command_ends_the_run_at_the_goal():
    path = StraightPath(2.0)
    cart = KinematicCart(DT)
    controller = StanleyController(path, dt=DT)
    result = run_path_tracking(cart, controller, path, max_time=30.0)
    assert result.reached_end and result.duration < 30.0
    assert not any(tuple(c) == STOP_COMMAND for c in result.commands)


def test_max_time_limits_the_run():
    path = RiverPath()
    result = run_path_tracking(KinematicCart(DT), StanleyController(path, dt=DT), path, max_time=2.0)
    assert not result.reached_end
    assert len(result.commands) == round(2.0 / DT)


def test_kinematic_cart_lags_and_drives_arcs():
    cart = KinematicCart(0.01, speed_time_constant=0.2, yaw_rate_time_constant=0.1)
    assert isinstance(cart, CartPlant)
    cart.reset(CartPose(0.0, 0.0, 0.0))
    pose = cart.step(0.5, 0.0)
    assert pose.speed == pytest.approx(0.5 * (1 - math.exp(-0.01 / 0.2)))
    for _ in range(300):  # 3 s = 15 speed time constants
        pose = cart.step(0.5, 0.0)
    assert pose.speed == pytest.approx(0.5, rel=1e-6)
    assert pose.y == pytest.approx(0.0) and pose.yaw == pytest.approx(0.0)
    # Constant v and omega: once the lags have settled, a circle of radius v / omega = 2 m, so the
    # point 2 m to the left of the cart (the centre of curvature) stays put.
    centres = []
    for i in range(1500):
        pose = cart.step(0.5, 0.25)
        if i >= 500:
            centres.append((pose.x - 2.0 * math.sin(pose.yaw), pose.y + 2.0 * math.cos(pose.yaw)))
    centres = np.array(centres)
    np.testing.assert_allclose(centres, np.broadcast_to(centres[0], centres.shape), atol=1e-6)
    with pytest.raises(ValueError, match="v_cmd must be finite, got nan"):
        cart.step(math.nan, 0.0)


def test_student_t_quantiles_and_confidence_interval():
    scipy_stats = pytest.importorskip("scipy.stats")
    for dof in (1, 4, 10, 30, 31, 60, 500):
        assert student_t_975(dof) == pytest.approx(scipy_stats.t.ppf(0.975, dof), abs=2e-3)
    values = [0.1, 0.12, 0.09, 0.11, 0.13]
    mean, half_width = confidence_interval_95(values)
    assert mean == pytest.approx(0.11)
    assert half_width == pytest.approx(scipy_stats.t.ppf(0.975, 4) * np.std(values, ddof=1) / math.sqrt(5), rel=1e-3)
    assert math.isnan(confidence_interval_95([0.1])[1])


def test_aggregate_runs_averages_per_run_means_and_draws_a_png(tmp_path):
    path = SincPath(half_length=3.0)  # short: this test is about the statistics and the plot
    rng = np.random.default_rng(0)
    results = [run(path, start=random_start_pose(path, rng)) for _ in range(2)]
    summary = aggregate_runs(results)
    assert summary.num_runs == 2
    assert summary.mean == pytest.approx(np.mean([r.mean_cross_track_error for r in results]))
    assert summary.ci95 > 0.0 and summary.all_reached_end
    png = plot_path_tracking(results, path, tmp_path / "plots" / "short_sinc.png")
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    with pytest.raises(ValueError, match="runs on one path"):
        aggregate_runs([results[0], run(PATHS["StraightPath"])])


def test_random_start_poses_respect_the_offsets():
    path = PATHS["BeatPath"]
    rng = np.random.default_rng(1)
    for _ in range(50):
        pose = random_start_pose(path, rng, max_lateral_offset=0.3, max_heading_offset=0.2)
        assert abs(path.cross_track_error(pose.position, path.t_min)) <= 0.3 + 1e-12
        assert abs(path.heading_error(pose.yaw, path.t_min)) <= 0.2 + 1e-12


def test_bad_run_arguments_are_rejected():
    path = PATHS["StraightPath"]
    controller = StanleyController(path, dt=DT)
    with pytest.raises(ValueError, match="max_time must be a finite number > 0, got 0.0"):
        run_path_tracking(KinematicCart(DT), controller, path, max_time=0.0)
    with pytest.raises(TypeError, match="plant must have dt, reset"):
        run_path_tracking(object(), controller, path, max_time=1.0)
    with pytest.raises(TypeError, match="controller must have reset"):
        run_path_tracking(KinematicCart(DT), lambda pose: (0.5, 0.0), path, max_time=1.0)

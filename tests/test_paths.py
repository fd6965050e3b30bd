"""Reference paths: analytic derivatives, curvature, arc length, closest-point search, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pamp.control.paths import (
    BeatPath,
    CirclePath,
    ClosestPointTracker,
    GraphPath,
    GraphPiece,
    ParametricPath,
    PiecewiseGraphPath,
    RiverPath,
    SincPath,
    StraightPath,
    evaluation_paths,
)

PATHS = {
    "beat": BeatPath(),
    "river": RiverPath(),
    "sinc": SincPath(),
    "straight": StraightPath(6.0, start=(1.0, -2.0), heading=0.7),
    "circle_ccw": CirclePath(1.5, center=(0.5, 0.5), start_angle=0.3, sweep=5.0),
    "circle_cw": CirclePath(2.5, sweep=-4.0),
}


def interior_parameters(path, num=60, margin=1e-3):
    """Parameters spread over the path, kept away from the ends and the knots (where f'' jumps)."""
    t = np.linspace(path.t_min + margin, path.t_max - margin, num)
    for knot in path.breakpoints:
        t = t[np.abs(t - knot) > margin]
    return t


def hairpin_path():
    """A U-turn: out along y ~ 0, back along y ~ 0.6, the legs 0.5 m apart at x = 1."""
    return ParametricPath(
        position=lambda t: np.stack([2.0 * np.sin(t), 0.3 * (1.0 - np.cos(t))], axis=1),
        derivative=lambda t: np.stack([2.0 * np.cos(t), 0.3 * np.sin(t)], axis=1),
        second_derivative=lambda t: np.stack([-2.0 * np.sin(t), 0.3 * np.cos(t)], axis=1),
        t_min=0.0,
        t_max=math.pi,
        name="hairpin",
    )


@pytest.mark.parametrize("name", PATHS)
def test_derivatives_match_finite_differences(name):
    path = PATHS[name]
    t = interior_parameters(path)
    h = 1e-6
    fd_first = (path.position(t + h) - path.position(t - h)) / (2 * h)
    fd_second = (path.derivative(t + h) - path.derivative(t - h)) / (2 * h)
    np.testing.assert_allclose(path.derivative(t), fd_first, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(path.second_derivative(t), fd_second, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", PATHS)
def test_curvature_is_the_rate_of_heading_change_per_arc_length(name):
    path = PATHS[name]
    t = interior_parameters(path, num=40)
    h = 1e-5
    heading_rate = np.unwrap(np.stack([path.heading(t - h), path.heading(t + h)]), axis=0)
    dtheta_ds = (heading_rate[1] - heading_rate[0]) / (2 * h * path.speed(t))
    np.testing.assert_allclose(path.curvature(t), dtheta_ds, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("radius", [0.5, 1.0, 3.0])
@pytest.mark.parametrize("sweep", [2 * math.pi, -1.5])
def test_circle_curvature_is_one_over_radius(radius, sweep):
    circle = CirclePath(radius, center=(1.0, 2.0), sweep=sweep)
    t = np.linspace(circle.t_min, circle.t_max, 25)
    np.testing.assert_allclose(circle.curvature(t), np.full(t.shape, math.copysign(1.0 / radius, sweep)), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(circle.position(t) - [1.0, 2.0], axis=1), radius, rtol=1e-12)
    assert circle.length == pytest.approx(radius * abs(sweep), rel=1e-10)


def test_sinc_is_smooth_through_its_series_branch():
    sinc = SincPath()
    t = np.array([-0.02, -0.004, -1e-9, 0.0, 1e-9, 0.004, 0.02])  # both sides of the |x| < 1e-2 switch
    h = 1e-4
    np.testing.assert_allclose(sinc.derivative(t), (sinc.position(t + h) - sinc.position(t - h)) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(sinc.position(0.0), [0.0, 1.2], atol=1e-15)
    assert sinc.curvature(0.0) == pytest.approx(-1.2 * math.pi**2 / (3 * 1.5**2), rel=1e-9)


def test_beat_path_is_continuous_with_continuous_slope_at_its_knots():
    beat = BeatPath()
    assert len(beat.breakpoints) == 6
    for knot in beat.breakpoints:
        left, right = knot - 1e-9, knot + 1e-9
        np.testing.assert_allclose(beat.position(left), beat.position(right), atol=1e-8)
        np.testing.assert_allclose(beat.derivative(left), beat.derivative(right), atol=1e-7)


def test_evaluation_paths_have_the_documented_scale_and_character():
    beat, river, sinc = evaluation_paths()
    peak = {}
    for path in (beat, river, sinc):
        assert 5.0 <= path.length <= 16.0, path
        peak[path.name] = float(np.max(np.abs(path.curvature(path.sample_parameters(4000)))))
    # River gentle, Sinc in between, Beat the sharpest turns.
    assert peak["RiverPath"] < 0.5 < peak["SincPath"] < peak["BeatPath"]
    # Even the sharpest turn is feasible inside the yaw-rate range at the minimum speed.
    assert 0.1 * peak["BeatPath"] < 0.8


@pytest.mark.parametrize("name", PATHS)
def test_arc_length_matches_a_fine_polyline_and_inverts(name):
    path = PATHS[name]
    t = np.linspace(path.t_min, path.t_max, 200_001)
    polyline = np.sum(np.linalg.norm(np.diff(path.position(t), axis=0), axis=1))
    assert path.length == pytest.approx(polyline, rel=1e-7)
    t0, t1, t2 = np.quantile(t, [0.1, 0.45, 0.8])
    assert path.arc_length(t0, t2) == pytest.approx(path.arc_length(t0, t1) + path.arc_length(t1, t2), rel=1e-12)
    for s in np.linspace(0.0, path.length, 13):
        assert path.arc_position(path.parameter_at_arc_length(s)) == pytest.approx(s, abs=1e-9)


@pytest.mark.parametrize("name", PATHS)
def test_closest_parameter_matches_brute_force(name):
    path = PATHS[name]
    rng = np.random.default_rng(7)
    t_dense = np.linspace(path.t_min, path.t_max, 400_001)
    dense = path.position(t_dense)
    for t_ref in rng.uniform(path.t_min, path.t_max, 12):
        point = path.position(t_ref) + rng.normal(scale=0.2, size=2)
        t = path.closest_parameter(point)
        brute = float(np.min(np.linalg.norm(dense - point, axis=1)))
        assert path.distance(point, t) <= brute + 1e-9
        assert path.distance(point, t) == pytest.approx(brute, abs=1e-6)


def test_cross_track_error_sign_and_heading_error():
    straight = StraightPath(5.0)  # along +x
    assert straight.cross_track_error([2.0, 0.3], 2.0) == pytest.approx(0.3)
    assert straight.cross_track_error([2.0, -0.3], 2.0) == pytest.approx(-0.3)
    assert straight.heading_error(0.4, 2.0) == pytest.approx(0.4)
    assert straight.heading_error(2 * math.pi - 0.4, 2.0) == pytest.approx(-0.4)
    ccw = CirclePath(2.0)  # starts at (0, -2) heading +x, centre on the left
    assert ccw.cross_track_error([0.0, -1.5], 0.0) == pytest.approx(0.5)


def test_tracker_stays_on_its_leg_of_a_hairpin():
    path = hairpin_path()
    out_leg = math.pi / 6  # (1, 0.04) on the way out; the way back passes (1, 0.56)
    tracker = ClosestPointTracker(path)
    tracker.reset(path.position(out_leg))
    # Drift towards the return leg: 0.29 m from the outgoing leg, 0.23 m from the return leg.
    point = np.array([1.0, 0.33])
    t_global = path.closest_parameter(point)
    assert t_global > math.pi / 2, "the global closest point is on the return leg"
    t_tracked = tracker.update(point)
    assert t_tracked < math.pi / 2, "the tracked closest point stays on the outgoing leg"
    assert abs(path.position(t_tracked)[0] - 1.0) < 0.1
    # A fresh reset takes the global answer.
    assert tracker.reset(point) == pytest.approx(t_global)


def test_tracker_falls_back_to_a_global_search_when_far_from_its_window():
    path = hairpin_path()
    tracker = ClosestPointTracker(path, reacquire_distance=0.3)
    tracker.reset(path.position(0.1))
    point = path.position(2.9) + [0.0, 0.05]  # near the end of the return leg, far from the window
    t = tracker.update(point)
    assert t == pytest.approx(path.closest_parameter(point))
    assert path.distance(point, t) == pytest.approx(0.05, abs=1e-3)


def test_tracker_follows_a_point_moving_along_a_nearly_closed_circle():
    circle = CirclePath(1.0, sweep=1.95 * math.pi)  # start and end 0.16 m apart
    tracker = ClosestPointTracker(circle)
    tracker.reset(circle.position(0.0))
    for t in np.linspace(0.0, circle.t_max, 300)[1:]:
        point = circle.position(t) * 1.08  # 8 cm outside the circle (centre at the origin)
        assert tracker.update(point) == pytest.approx(t, abs=1e-6)
    assert tracker.remaining_arc_length == pytest.approx(0.0, abs=1e-9)


def test_non_finite_derivative_is_rejected_naming_the_parameter():
    with pytest.raises(ValueError, match=r"derivative of path 'sqrt' is not finite at t=0\.0"):
        GraphPath(np.sqrt, lambda t: 0.5 / np.sqrt(t), lambda t: -0.25 * t**-1.5, 0.0, 1.0, name="sqrt")


def test_vanishing_derivative_is_rejected():
    with pytest.raises(ValueError, match="vanishes"):
        ParametricPath(
            position=lambda t: np.stack([t**3, np.zeros_like(t)], axis=1),
            derivative=lambda t: np.stack([3 * t**2, np.zeros_like(t)], axis=1),
            second_derivative=lambda t: np.stack([6 * t, np.zeros_like(t)], axis=1),
            t_min=-1.0,
            t_max=1.0,
        )


@pytest.mark.parametrize("t_min, t_max", [(1.0, 1.0), (2.0, -1.0), (0.0, math.inf)])
def test_empty_reversed_or_infinite_interval_is_rejected(t_min, t_max):
    with pytest.raises(ValueError, match=rf"\[{t_min}, {t_max}\]"):
        GraphPath(np.zeros_like, np.zeros_like, np.zeros_like, t_min, t_max)


def test_bad_piecewise_and_shape_parameters_are_rejected():
    zero = np.zeros_like
    with pytest.raises(ValueError, match="discontinuous at knot t=1.0"):
        PiecewiseGraphPath([GraphPiece(0.0, 1.0, zero, zero, zero), GraphPiece(1.0, 2.0, np.ones_like, zero, zero)])
    with pytest.raises(ValueError, match="piece 0 ends at t=1.0 but piece 1 starts at t=1.5"):
        PiecewiseGraphPath([GraphPiece(0.0, 1.0, zero, zero, zero), GraphPiece(1.5, 2.0, zero, zero, zero)])
    with pytest.raises(ValueError, match="piece 0 has an empty or reversed interval"):
        PiecewiseGraphPath([GraphPiece(1.0, 0.0, zero, zero, zero)])
    with pytest.raises(ValueError, match="radius must be a finite number > 0, got -1.0"):
        CirclePath(-1.0)
    with pytest.raises(ValueError, match="beat_width must be a finite number > 0, got 0.0"):
        BeatPath(beat_width=0.0)
    with pytest.raises(ValueError, match=r"t=12.5 is outside \[0.0, 11.7"):
        BeatPath().position(12.5)
    with pytest.raises(ValueError, match="arc length s=-1.0"):
        RiverPath().parameter_at_arc_length(-1.0)

"""Planar reference paths for the high-level path-following controller.

The paper (section "Trajectory Following via Feedback Control", and its commented-out draft)
represents a reference path as a differentiable planar curve in the world frame,
``p(t) = [t, f(t)]`` for ``t in [t_min, t_max]``, with analytic first and second derivatives
``p'(t) = [1, f'(t)]`` and ``p''(t) = [0, f''(t)]``, where ``f`` is piecewise and each piece is
differentiable. :class:`PlanarPath` is the general parametric curve (a circle is not a graph of t);
:class:`GraphPath` and :class:`PiecewiseGraphPath` are the paper's form.

The paper names its evaluation paths (BeatPath, RiverPath, SincPath) but gives no formulas; the
definitions below are ours, scaled for a cart pushed at 0.1-1.0 m/s with |yaw rate| <= 0.8 rad/s:
13-15 m long, with peak |curvature| 0.46 1/m (RiverPath, gentle), 1.75 1/m (SincPath, a
decaying oscillation) and 3.1 1/m (BeatPath, piecewise, the sharpest turns).

Units: metres for positions and arc length; the parameter t is metres along x for graph paths.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from pamp.control.config import DEFAULT_REACQUIRE_DISTANCE, DEFAULT_WINDOW_AHEAD, DEFAULT_WINDOW_BEHIND
from pamp.tasks.geometry import wrap_angle

#: A vectorised scalar function of the parameter: maps a 1-d array of t to a 1-d array.
ScalarFunction = Callable[[np.ndarray], np.ndarray]
#: A vectorised planar function of the parameter: maps a 1-d array of t to an (N, 2) array.
PlanarFunction = Callable[[np.ndarray], np.ndarray]

_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(5)
# The arc-length table and the closest-point search grid share these panels; 512 panels over a
# 12 m path put grid points about 3 cm apart, fine enough that the Newton refinement only has to
# polish a bracketed minimum.
_MIN_PANELS = 512
_PARAMETER_TOLERANCE = 1e-9  # relative to t_max - t_min
_NEWTON_TOLERANCE = 1e-8  # closest-point polish, relative to t_max - t_min (0.1 um on a 12 m path)


@dataclass(frozen=True)
class PathPoint:
    """A path point seen from a query point: see :meth:`PlanarPath.project`."""

    parameter: float
    position: np.ndarray
    #: Tangent direction (rad, CCW from x).
    heading: float
    #: Signed curvature (1/m, positive turning left).
    curvature: float
    #: Signed distance from the path point to the query point (m, positive left of the path).
    cross_track_error: float


class PlanarPath(abc.ABC):
    """A regular parametric curve p(t) in the world xy plane, t in [t_min, t_max].

    Subclasses implement the vectorised ``_position``, ``_derivative`` and ``_second_derivative``
    (1-d array of t in, (N, 2) array out). ``breakpoints`` are parameters where the second
    derivative may jump (the knots of a piecewise path); quadrature panels are aligned with them.
    """

    def __init__(self, t_min: float, t_max: float, *, breakpoints: Sequence[float] = (), name: str | None = None):
        t_min, t_max = float(t_min), float(t_max)
        if not (math.isfinite(t_min) and math.isfinite(t_max)):
            raise ValueError(f"path parameter interval must be finite, got [t_min, t_max] = [{t_min}, {t_max}]")
        if not t_min < t_max:
            raise ValueError(f"path parameter interval [t_min, t_max] = [{t_min}, {t_max}] is empty or reversed")
        knots = sorted(float(b) for b in breakpoints)
        for knot in knots:
            if not t_min < knot < t_max:
                raise ValueError(f"breakpoint {knot} is not inside the open interval ({t_min}, {t_max})")
        self._t_min = t_min
        self._t_max = t_max
        self._breakpoints = tuple(knots)
        self.name = name if name is not None else type(self).__name__
        self._build_arc_length_table()

    # -- subclass interface -------------------------------------------------------------------
    @abc.abstractmethod
    def _position(self, t: np.ndarray) -> np.ndarray:
        """p(t) for a 1-d array t, shape (N, 2)."""

    @abc.abstractmethod
    def _derivative(self, t: np.ndarray) -> np.ndarray:
        """p'(t) for a 1-d array t, shape (N, 2)."""

    @abc.abstractmethod
    def _second_derivative(self, t: np.ndarray) -> np.ndarray:
        """p''(t) for a 1-d array t, shape (N, 2)."""

    def _jet(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, p', p'') for a 1-d array t; subclasses override it when the three share work."""
        return self._position(t), self._derivative(t), self._second_derivative(t)

    # -- interval -----------------------------------------------------------------------------
    @property
    def t_min(self) -> float:
        """Start of the parameter interval."""
        return self._t_min

    @property
    def t_max(self) -> float:
        """End of the parameter interval."""
        return self._t_max

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """Interior parameters where the second derivative may be discontinuous."""
        return self._breakpoints

    @property
    def length(self) -> float:
        """Total arc length (m)."""
        return float(self._cumulative_arc[-1])

    # -- differential geometry ----------------------------------------------------------------
    def position(self, t: ArrayLike) -> np.ndarray:
        """p(t); shape t.shape + (2,)."""
        flat, shape = self._parameters(t)
        return self._position(flat).reshape(shape + (2,))

    def derivative(self, t: ArrayLike) -> np.ndarray:
        """p'(t) = dp/dt; shape t.shape + (2,)."""
        flat, shape = self._parameters(t)
        return self._derivative(flat).reshape(shape + (2,))

    def second_derivative(self, t: ArrayLike) -> np.ndarray:
        """p''(t) = d^2p/dt^2; shape t.shape + (2,)."""
        flat, shape = self._parameters(t)
        return self._second_derivative(flat).reshape(shape + (2,))

    def speed(self, t: ArrayLike) -> np.ndarray | float:
        """|p'(t)|, the arc length per unit parameter."""
        return _scalar_or_array(np.linalg.norm(self.derivative(t), axis=-1))

    def heading(self, t: ArrayLike) -> np.ndarray | float:
        """Tangent direction atan2(y', x') (rad, CCW from the world x axis)."""
        d = self.derivative(t)
        return _scalar_or_array(np.arctan2(d[..., 1], d[..., 0]))

    def curvature(self, t: ArrayLike) -> np.ndarray | float:
        """Signed curvature (x'y'' - y'x'') / |p'|^3 (1/m); positive where the path turns left."""
        d = self.derivative(t)
        dd = self.second_derivative(t)
        cross = d[..., 0] * dd[..., 1] - d[..., 1] * dd[..., 0]
        return _scalar_or_array(cross / np.linalg.norm(d, axis=-1) ** 3)

    def unit_tangent(self, t: ArrayLike) -> np.ndarray:
        """p'(t) / |p'(t)|; shape t.shape + (2,)."""
        d = self.derivative(t)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def left_normal(self, t: ArrayLike) -> np.ndarray:
        """The unit tangent rotated by +90 degrees (points to the left of the direction of travel)."""
        tangent = self.unit_tangent(t)
        return np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)

    def max_abs_curvature(self, t0: float, t1: float) -> float:
        """Largest |curvature| over [t0, t1], sampled at the ends and the quadrature panel edges inside."""
        (t0, t1), _ = self._parameters([t0, t1])
        if t1 < t0:
            raise ValueError(f"max_abs_curvature needs t0 <= t1, got t0={t0}, t1={t1}")
        inner = self._panel_edges[(self._panel_edges > t0) & (self._panel_edges < t1)]
        return float(np.max(np.abs(self.curvature(np.concatenate(([t0], inner, [t1]))))))

    # -- arc length ---------------------------------------------------------------------------
    def arc_position(self, t: ArrayLike) -> np.ndarray | float:
        """Arc length from t_min to t (m), by Gauss-Legendre quadrature of the analytic speed."""
        flat, shape = self._parameters(t)
        panel = np.clip(np.searchsorted(self._panel_edges, flat, side="right") - 1, 0, self._panel_edges.size - 2)
        partial = self._integrate_speed(self._panel_edges[panel], flat)
        return _scalar_or_array((self._cumulative_arc[panel] + partial).reshape(shape))

    def arc_length(self, t0: float, t1: float) -> float:
        """Arc length between parameters t0 <= t1 (m)."""
        if not t1 >= t0:
            raise ValueError(f"arc_length needs t0 <= t1, got t0={t0}, t1={t1}")
        s0, s1 = self.arc_position(np.array([t0, t1], dtype=np.float64))
        return float(s1 - s0)

    def parameter_at_arc_length(self, s: float) -> float:
        """The parameter t whose arc position is s (m), by safeguarded Newton iteration."""
        s = float(s)
        tol = 1e-9 * max(self.length, 1.0)
        if not (math.isfinite(s) and -tol <= s <= self.length + tol):
            raise ValueError(f"arc length s={s} is outside [0, {self.length}] of path {self.name!r}")
        s = min(max(s, 0.0), self.length)
        panel = int(np.clip(np.searchsorted(self._cumulative_arc, s, side="right") - 1, 0, self._panel_edges.size - 2))
        lo, hi = self._panel_edges[panel], self._panel_edges[panel + 1]
        s_lo, s_hi = self._cumulative_arc[panel], self._cumulative_arc[panel + 1]
        t = lo + (hi - lo) * (s - s_lo) / max(s_hi - s_lo, 1e-300)
        edge, base = np.array([lo]), float(s_lo)
        tol = _PARAMETER_TOLERANCE * (self._t_max - self._t_min)
        for _ in range(50):
            residual = base + float(self._integrate_speed(edge, np.array([t]))[0]) - s
            if residual > 0.0:
                hi = t
            else:
                lo = t
            t_next = t - residual / float(np.linalg.norm(self._derivative(np.array([t]))[0]))
            if not lo <= t_next <= hi:
                t_next = 0.5 * (lo + hi)
            if abs(t_next - t) <= tol:
                return float(t_next)
            t = t_next
        return float(t)

    def approximate_parameter_at_arc_length(self, s: ArrayLike) -> np.ndarray | float:
        """Parameter at arc position s (clamped to [0, length]) by linear interpolation of the arc-length table.

        Fast and accurate to a small fraction of a quadrature panel; for search windows and sampling.
        """
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        return _scalar_or_array(np.interp(s, self._cumulative_arc, self._panel_edges))

    def sample_parameters(self, num: int) -> np.ndarray:
        """``num`` parameters evenly spaced in arc length from t_min to t_max."""
        if num < 2:
            raise ValueError(f"sample_parameters needs num >= 2, got {num}")
        return np.asarray(self.approximate_parameter_at_arc_length(np.linspace(0.0, self.length, num)))

    # -- projection ---------------------------------------------------------------------------
    def closest_parameter(self, point: ArrayLike, t_lo: float | None = None, t_hi: float | None = None) -> float:
        """Parameter of the path point closest to ``point`` within [t_lo, t_hi] (default: the whole path).

        A grid search on the quadrature panels brackets the minimum, a safeguarded Newton
        iteration on d/dt |p(t) - q|^2 / 2 = (p - q) . p' polishes it.
        """
        q = _as_point(point)
        lo = self._t_min if t_lo is None else float(t_lo)
        hi = self._t_max if t_hi is None else float(t_hi)
        (lo, hi), _ = self._parameters([lo, hi])
        if hi < lo:
            raise ValueError(f"closest_parameter needs t_lo <= t_hi, got t_lo={lo}, t_hi={hi}")
        return self._closest(q, lo, hi)[0]

    def _closest(self, q: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
        """(t, |p(t) - q|^2) of the closest point on [lo, hi] (validated bounds)."""
        inner = self._panel_edges[(self._panel_edges > lo) & (self._panel_edges < hi)]
        grid = np.concatenate(([lo], inner, [hi]))
        best = int(np.argmin(np.sum((self._position(grid) - q) ** 2, axis=1)))
        a, b = grid[max(best - 1, 0)], grid[min(best + 1, grid.size - 1)]
        return self._refine_closest(q, float(a), float(b), float(grid[best]))

    def distance(self, point: ArrayLike, t: float) -> float:
        """Euclidean distance from ``point`` to p(t) (m)."""
        return float(np.linalg.norm(_as_point(point) - self.position(t)))

    def cross_track_error(self, point: ArrayLike, t: float) -> float:
        """Signed distance from p(t) to ``point`` (m): positive when the point is left of the path.

        At an interior closest point the offset is along the normal, so this is the usual
        cross-track error; at the path ends it stays the true distance.
        """
        return self.project(point, t).cross_track_error

    def heading_error(self, yaw: float, t: float) -> float:
        """yaw - heading(t), wrapped to [-pi, pi) (rad): positive when pointing left of the tangent."""
        return float(wrap_angle(float(yaw) - float(self.heading(t))))

    # -- internals ----------------------------------------------------------------------------
    def _parameters(self, t: ArrayLike) -> tuple[np.ndarray, tuple[int, ...]]:
        array = np.asarray(t, dtype=np.float64)
        flat = array.reshape(-1)
        tol = _PARAMETER_TOLERANCE * (self._t_max - self._t_min)
        bad = ~np.isfinite(flat) | (flat < self._t_min - tol) | (flat > self._t_max + tol)
        if np.any(bad):
            raise ValueError(
                f"path parameter t={flat[bad][0]} is outside [{self._t_min}, {self._t_max}] of path {self.name!r}"
            )
        return np.minimum(np.maximum(flat, self._t_min), self._t_max), array.shape

    def _integrate_speed(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Gauss-Legendre integral of |p'| over [a_i, b_i] (one panel each)."""
        half = 0.5 * (b - a)
        nodes = (0.5 * (a + b))[:, None] + half[:, None] * _GAUSS_NODES[None, :]
        speed = np.linalg.norm(self._derivative(nodes.reshape(-1)), axis=1).reshape(nodes.shape)
        return half * (speed @ _GAUSS_WEIGHTS)

    def _build_arc_length_table(self) -> None:
        knots = [self._t_min, *self._breakpoints, self._t_max]
        max_panel = (self._t_max - self._t_min) / _MIN_PANELS
        edges = [
            np.linspace(a, b, max(1, math.ceil((b - a) / max_panel)) + 1)[:-1] for a, b in zip(knots[:-1], knots[1:])
        ]
        self._panel_edges = np.concatenate(edges + [np.array([self._t_max])])
        self._check_regular()
        panel_lengths = self._integrate_speed(self._panel_edges[:-1], self._panel_edges[1:])
        self._cumulative_arc = np.concatenate(([0.0], np.cumsum(panel_lengths)))

    def _check_regular(self) -> None:
        """Raise if p, p' or p'' is not finite on the grid, or if p' vanishes (heading undefined)."""
        mids = 0.5 * (self._panel_edges[:-1] + self._panel_edges[1:])
        t = np.concatenate((self._panel_edges, mids))
        with np.errstate(all="ignore"):
            for label, function in (("position", self._position), ("derivative", self._derivative),
                                    ("second derivative", self._second_derivative)):
                values = np.asarray(function(t), dtype=np.float64)
                if values.shape != (t.size, 2):
                    raise ValueError(f"{label} of path {self.name!r} must have shape (N, 2), got {values.shape}")
                bad = ~np.all(np.isfinite(values), axis=1)
                if np.any(bad):
                    i = int(np.flatnonzero(bad)[0])
                    raise ValueError(f"{label} of path {self.name!r} is not finite at t={t[i]}: {values[i].tolist()}")
                if label == "derivative":
                    speed = np.linalg.norm(values, axis=1)
                    if np.any(speed <= 1e-12):
                        i = int(np.argmin(speed))
                        raise ValueError(
                            f"derivative of path {self.name!r} vanishes at t={t[i]} ({values[i].tolist()}): heading undefined"
                        )

    def _refine_closest(self, q: np.ndarray, a: float, b: float, t0: float) -> tuple[float, float]:
        """Minimise |p(t) - q| on [a, b] from the best grid point t0; returns (t, squared distance)."""
        p, d, _ = self._jet(np.array([a, b, t0]))
        offsets = p - q
        squared = np.sum(offsets**2, axis=1)
        slopes = np.sum(offsets * d, axis=1)  # d/dt |p - q|^2 / 2
        best = int(np.argmin(squared))
        best_t, best_squared = (a, b, t0)[best], float(squared[best])
        if not slopes[0] < 0.0 < slopes[1]:
            return best_t, best_squared  # no interior minimum in the bracket
        lo, hi, t = a, b, t0
        tol = _NEWTON_TOLERANCE * (self._t_max - self._t_min)
        for _ in range(60):
            p, d, dd = self._jet(np.array([t]))
            offset = p[0] - q
            squared_t = float(offset @ offset)
            slope = float(offset @ d[0])
            if slope < 0.0:
                lo = t
            else:
                hi = t
            hessian = float(d[0] @ d[0] + offset @ dd[0])
            t_next = t - slope / hessian if hessian > 0.0 else 0.5 * (lo + hi)
            if not lo <= t_next <= hi:
                t_next = 0.5 * (lo + hi)
            if abs(t_next - t) <= tol:
                break  # t is within tol of the minimum; its squared distance is known
            t = t_next
        return (t, squared_t) if squared_t <= best_squared else (best_t, best_squared)

    def project(self, point: ArrayLike, t: float) -> "PathPoint":
        """Geometry of p(t) relative to ``point``: position, heading, curvature, signed cross-track error."""
        q = _as_point(point)
        (t,), _ = self._parameters([t])
        p, d, dd = (v[0] for v in self._jet(np.array([t])))
        speed = math.hypot(d[0], d[1])
        offset = q - p
        side = -d[1] * offset[0] + d[0] * offset[1]  # offset . (left normal * speed)
        return PathPoint(
            parameter=float(t),
            position=p,
            heading=math.atan2(d[1], d[0]),
            curvature=float((d[0] * dd[1] - d[1] * dd[0]) / speed**3),
            cross_track_error=math.copysign(math.hypot(offset[0], offset[1]), side),
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, t=[{self._t_min:g}, {self._t_max:g}], length={self.length:.3f} m)"


class ParametricPath(PlanarPath):
    """A path from user-supplied vectorised p(t), p'(t), p''(t) (each: 1-d t -> (N, 2))."""

    def __init__(
        self,
        position: PlanarFunction,
        derivative: PlanarFunction,
        second_derivative: PlanarFunction,
        t_min: float,
        t_max: float,
        *,
        breakpoints: Sequence[float] = (),
        name: str | None = None,
    ):
        self._position_fn = position
        self._derivative_fn = derivative
        self._second_derivative_fn = second_derivative
        super().__init__(t_min, t_max, breakpoints=breakpoints, name=name)

    def _position(self, t: np.ndarray) -> np.ndarray:
        return np.asarray(self._position_fn(t), dtype=np.float64)

    def _derivative(self, t: np.ndarray) -> np.ndarray:
        return np.asarray(self._derivative_fn(t), dtype=np.float64)

    def _second_derivative(self, t: np.ndarray) -> np.ndarray:
        return np.asarray(self._second_derivative_fn(t), dtype=np.float64)


class GraphPath(PlanarPath):
    """The paper's form p(t) = [t, f(t)], p' = [1, f'], p'' = [0, f''] from vectorised f, f', f''."""

    def __init__(
        self,
        f: ScalarFunction,
        df: ScalarFunction,
        ddf: ScalarFunction,
        t_min: float,
        t_max: float,
        *,
        breakpoints: Sequence[float] = (),
        name: str | None = None,
    ):
        self._f, self._df, self._ddf = f, df, ddf
        super().__init__(t_min, t_max, breakpoints=breakpoints, name=name)

    def _position(self, t: np.ndarray) -> np.ndarray:
        return _graph_point(t, self._f(t))

    def _derivative(self, t: np.ndarray) -> np.ndarray:
        return _graph_point(1.0, self._df(t), t.size)

    def _second_derivative(self, t: np.ndarray) -> np.ndarray:
        return _graph_point(0.0, self._ddf(t), t.size)


def _graph_point(x: np.ndarray | float, y: np.ndarray | float, size: int | None = None) -> np.ndarray:
    """Stack x and y (arrays or scalars) into an (N, 2) array."""
    out = np.empty((np.size(x) if size is None else size, 2))
    out[:, 0] = x
    out[:, 1] = y
    return out


@dataclass(frozen=True)
class GraphPiece:
    """One differentiable piece f, f', f'' of a piecewise graph path, valid on [t_start, t_end]."""

    t_start: float
    t_end: float
    f: ScalarFunction
    df: ScalarFunction
    ddf: ScalarFunction


class PiecewiseGraphPath(PlanarPath):
    """p(t) = [t, f(t)] with f given piece by piece; pieces must be contiguous and f continuous.

    Derivatives may jump at the knots (the paper only asks that each piece be differentiable); a
    knot belongs to the piece that starts there.
    """

    def __init__(self, pieces: Sequence[GraphPiece], *, name: str | None = None, continuity_tolerance: float = 1e-9):
        pieces = tuple(pieces)
        if not pieces:
            raise ValueError("PiecewiseGraphPath needs at least one piece, got none")
        for i, piece in enumerate(pieces):
            if not piece.t_start < piece.t_end:
                raise ValueError(f"piece {i} has an empty or reversed interval [{piece.t_start}, {piece.t_end}]")
        for i, (left, right) in enumerate(zip(pieces[:-1], pieces[1:])):
            if left.t_end != right.t_start:
                raise ValueError(f"piece {i} ends at t={left.t_end} but piece {i + 1} starts at t={right.t_start}")
            knot = np.array([left.t_end])
            f_left, f_right = float(left.f(knot)[0]), float(right.f(knot)[0])
            if abs(f_left - f_right) > continuity_tolerance:
                raise ValueError(f"path is discontinuous at knot t={left.t_end}: f = {f_left} from the left, {f_right} from the right")
        self._pieces = pieces
        self._starts = np.array([p.t_start for p in pieces])
        super().__init__(pieces[0].t_start, pieces[-1].t_end, breakpoints=self._starts[1:], name=name)

    @property
    def pieces(self) -> tuple[GraphPiece, ...]:
        """The pieces, in order."""
        return self._pieces

    def _evaluate(self, t: np.ndarray, *which: str) -> list[np.ndarray]:
        """The named piece functions ("f", "df", "ddf") at t, each piece on its own interval."""
        if t.size == 1:  # the controller's scalar queries: skip the masking
            i = min(max(int(np.searchsorted(self._starts, t[0], side="right")) - 1, 0), len(self._pieces) - 1)
            return [getattr(self._pieces[i], name)(t) for name in which]
        index = np.searchsorted(self._starts, t, side="right") - 1
        np.minimum(np.maximum(index, 0), len(self._pieces) - 1, out=index)
        out = [np.empty_like(t) for _ in which]
        for i in range(int(index.min()), int(index.max()) + 1):
            mask = index == i
            if mask.any():
                for values, name in zip(out, which):
                    values[mask] = getattr(self._pieces[i], name)(t[mask])
        return out

    def _position(self, t: np.ndarray) -> np.ndarray:
        return _graph_point(t, self._evaluate(t, "f")[0])

    def _derivative(self, t: np.ndarray) -> np.ndarray:
        return _graph_point(1.0, self._evaluate(t, "df")[0], t.size)

    def _second_derivative(self, t: np.ndarray) -> np.ndarray:
        return _graph_point(0.0, self._evaluate(t, "ddf")[0], t.size)

    def _jet(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f, df, ddf = self._evaluate(t, "f", "df", "ddf")
        return _graph_point(t, f), _graph_point(1.0, df, t.size), _graph_point(0.0, ddf, t.size)


class StraightPath(PlanarPath):
    """A straight segment p(t) = start + t [cos h, sin h], t in [0, length]."""

    def __init__(self, length: float = 8.0, *, start: ArrayLike = (0.0, 0.0), heading: float = 0.0, name: str | None = None):
        if not (math.isfinite(length) and length > 0.0):
            raise ValueError(f"StraightPath length must be a finite number > 0, got {length!r}")
        if not math.isfinite(heading):
            raise ValueError(f"StraightPath heading must be finite, got {heading!r}")
        self._start = _as_point(start)
        self._direction = np.array([math.cos(heading), math.sin(heading)])
        super().__init__(0.0, float(length), name=name)

    def _position(self, t: np.ndarray) -> np.ndarray:
        return self._start[None, :] + t[:, None] * self._direction[None, :]

    def _derivative(self, t: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self._direction, (t.size, 2)).copy()

    def _second_derivative(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((t.size, 2))


class CirclePath(PlanarPath):
    """A circular arc p(t) = c + R [cos(a0 + s t), sin(a0 + s t)], t in [0, |sweep|], s = sign(sweep).

    t is the swept angle (rad); a positive sweep runs counter-clockwise (curvature +1/R).
    The default starts at the bottom of the circle heading along +x.
    """

    def __init__(
        self,
        radius: float = 2.0,
        *,
        center: ArrayLike = (0.0, 0.0),
        start_angle: float = -0.5 * math.pi,
        sweep: float = 2.0 * math.pi,
        name: str | None = None,
    ):
        if not (math.isfinite(radius) and radius > 0.0):
            raise ValueError(f"CirclePath radius must be a finite number > 0, got {radius!r}")
        if not (math.isfinite(sweep) and sweep != 0.0):
            raise ValueError(f"CirclePath sweep must be a finite non-zero angle, got {sweep!r}")
        if not math.isfinite(start_angle):
            raise ValueError(f"CirclePath start_angle must be finite, got {start_angle!r}")
        self.radius = float(radius)
        self._center = _as_point(center)
        self._start_angle = float(start_angle)
        self._direction = math.copysign(1.0, sweep)
        super().__init__(0.0, abs(float(sweep)), name=name)

    def _angle(self, t: np.ndarray) -> np.ndarray:
        return self._start_angle + self._direction * t

    def _position(self, t: np.ndarray) -> np.ndarray:
        a = self._angle(t)
        return self._center[None, :] + self.radius * np.stack([np.cos(a), np.sin(a)], axis=1)

    def _derivative(self, t: np.ndarray) -> np.ndarray:
        a = self._angle(t)
        return self._direction * self.radius * np.stack([-np.sin(a), np.cos(a)], axis=1)

    def _second_derivative(self, t: np.ndarray) -> np.ndarray:
        a = self._angle(t)
        return -self.radius * np.stack([np.cos(a), np.sin(a)], axis=1)


class RiverPath(GraphPath):
    """A gentle meander: f(t) = a1 sin(2 pi t / l1) + a2 sin(2 pi t / l2), t in [0, length].

    Defaults a1 = 0.5 m, l1 = 8 m, a2 = 0.1 m, l2 = 5 m, length = 14 m: |curvature| <= 0.47 1/m,
    so the cart can follow it near cruise speed (the paper's easiest path, 0.0112 m mean error).
    """

    def __init__(
        self,
        amplitude: float = 0.5,
        wavelength: float = 8.0,
        ripple_amplitude: float = 0.1,
        ripple_wavelength: float = 5.0,
        length: float = 14.0,
        *,
        name: str = "RiverPath",
    ):
        _require_positive(RiverPath, wavelength=wavelength, ripple_wavelength=ripple_wavelength, length=length)
        _require_finite(RiverPath, amplitude=amplitude, ripple_amplitude=ripple_amplitude)
        w1, w2 = 2.0 * math.pi / wavelength, 2.0 * math.pi / ripple_wavelength
        a1, a2 = float(amplitude), float(ripple_amplitude)
        super().__init__(
            f=lambda t: a1 * np.sin(w1 * t) + a2 * np.sin(w2 * t),
            df=lambda t: a1 * w1 * np.cos(w1 * t) + a2 * w2 * np.cos(w2 * t),
            ddf=lambda t: -a1 * w1**2 * np.sin(w1 * t) - a2 * w2**2 * np.sin(w2 * t),
            t_min=0.0,
            t_max=float(length),
            name=name,
        )


def _sinc_derivatives(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sin(x)/x and its first two derivatives in x, with Taylor series near x = 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / x
        value = np.sin(x) * inverse
        first = (np.cos(x) - value) * inverse  # (x cos x - sin x) / x^2
        second = -value - 2.0 * first * inverse  # ((2 - x^2) sin x - 2 x cos x) / x^3
    small = np.abs(x) < 1e-2  # the closed forms cancel catastrophically near 0
    if np.any(small):
        xs = x[small]
        x2 = xs * xs
        value[small] = 1.0 - x2 / 6.0 + x2 * x2 / 120.0
        first[small] = -xs / 3.0 + xs * x2 / 30.0
        second[small] = -1.0 / 3.0 + x2 / 10.0 - x2 * x2 / 168.0
    return value, first, second


class SincPath(GraphPath):
    """A decaying oscillation: f(t) = A sin(pi t / w) / (pi t / w), t in [-half_length, half_length].

    Defaults A = 1.2 m, lobe width w = 1.5 m, half_length = 6 m (four lobes each side, starting and
    ending on a zero of the sinc): the central lobe has curvature A pi^2 / (3 w^2) = 1.75 1/m and
    the side lobes get flatter as they shrink.
    """

    def __init__(self, amplitude: float = 1.2, lobe_width: float = 1.5, half_length: float = 6.0, *, name: str = "SincPath"):
        _require_positive(SincPath, lobe_width=lobe_width, half_length=half_length)
        _require_finite(SincPath, amplitude=amplitude)
        self.amplitude, self.lobe_width = float(amplitude), float(lobe_width)
        a, k = self.amplitude, math.pi / self.lobe_width
        super().__init__(
            f=lambda t: a * _sinc_derivatives(k * t)[0],
            df=lambda t: a * k * _sinc_derivatives(k * t)[1],
            ddf=lambda t: a * k**2 * _sinc_derivatives(k * t)[2],
            t_min=-float(half_length),
            t_max=float(half_length),
            name=name,
        )

    def _jet(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, k = self.amplitude, math.pi / self.lobe_width
        value, first, second = _sinc_derivatives(k * t)
        return _graph_point(t, a * value), _graph_point(1.0, a * k * first, t.size), _graph_point(0.0, a * k * k * second, t.size)


def _flat_piece(t_start: float, t_end: float) -> GraphPiece:
    return GraphPiece(t_start, t_end, f=np.zeros_like, df=np.zeros_like, ddf=np.zeros_like)


def _beat_piece(t_start: float, width: float, amplitude: float) -> GraphPiece:
    """A raised-cosine pulse (A/2)(1 - cos(2 pi (t - t0) / w)): zero value and slope at both ends."""
    k = 2.0 * math.pi / width
    h = 0.5 * amplitude
    return GraphPiece(
        t_start,
        t_start + width,
        f=lambda t: h * (1.0 - np.cos(k * (t - t_start))),
        df=lambda t: h * k * np.sin(k * (t - t_start)),
        ddf=lambda t: h * k**2 * np.cos(k * (t - t_start)),
    )


class BeatPath(PiecewiseGraphPath):
    """A heart-monitor trace: a straight baseline interrupted by sharp raised-cosine beats of alternating sign.

    Pieces: ``lead`` m flat, then for each sign in ``beat_signs`` a beat
    f(t) = s (A/2)(1 - cos(2 pi (t - t0) / w)) on [t0, t0 + w] followed by ``gap`` m flat (the last
    beat by ``lead`` m). The pieces join with continuous slope (C1) but the curvature jumps at the
    knots from 0 to +-2 pi^2 A / w^2. Defaults A = 0.9 m, w = 2.4 m, gap = 0.8 m, lead = 1.5 m,
    signs (+1, -1, +1): |curvature| up to 3.1 1/m with 50-degree slopes, the sharpest of the three
    evaluation paths (the paper's BeatPath has the largest error, 0.1238 m).
    """

    def __init__(
        self,
        amplitude: float = 0.9,
        beat_width: float = 2.4,
        gap: float = 0.8,
        lead: float = 1.5,
        beat_signs: Sequence[int] = (1, -1, 1),
        *,
        name: str = "BeatPath",
    ):
        _require_positive(BeatPath, amplitude=amplitude, beat_width=beat_width, gap=gap, lead=lead)
        if not beat_signs or any(s not in (1, -1) for s in beat_signs):
            raise ValueError(f"BeatPath beat_signs must be a non-empty sequence of +1/-1, got {beat_signs!r}")
        pieces = [_flat_piece(0.0, lead)]
        t = lead
        for i, sign in enumerate(beat_signs):
            pieces.append(_beat_piece(t, beat_width, sign * amplitude))
            t += beat_width
            pause = lead if i == len(beat_signs) - 1 else gap
            pieces.append(_flat_piece(t, t + pause))
            t += pause
        super().__init__(pieces, name=name)


def evaluation_paths() -> tuple[PlanarPath, ...]:
    """The paper's three path-tracking benchmarks with our default definitions: BeatPath, RiverPath, SincPath."""
    return BeatPath(), RiverPath(), SincPath()


class ClosestPointTracker:
    """Follows the closest path parameter from step to step.

    Each update searches a window of arc length around the previous closest point, so the
    projection does not jump across a self-approaching part of the path (a hairpin, a loop); it
    falls back to a global search (kept only if it is closer) when the point is farther than
    ``reacquire_distance`` from the windowed result or the windowed minimum sits on the window edge.
    """

    def __init__(
        self,
        path: PlanarPath,
        *,
        window_behind: float = DEFAULT_WINDOW_BEHIND,
        window_ahead: float = DEFAULT_WINDOW_AHEAD,
        reacquire_distance: float = DEFAULT_REACQUIRE_DISTANCE,
    ):
        if not isinstance(path, PlanarPath):
            raise TypeError(f"ClosestPointTracker needs a PlanarPath, got {type(path).__name__}")
        _require_positive(ClosestPointTracker, window_behind=window_behind, window_ahead=window_ahead,
                          reacquire_distance=reacquire_distance)
        self.path = path
        self.window_behind = float(window_behind)
        self.window_ahead = float(window_ahead)
        self.reacquire_distance = float(reacquire_distance)
        self._parameter: float | None = None
        self._arc_position = 0.0

    def reset(self, point: ArrayLike) -> float:
        """Start tracking from a global closest-point search; returns the parameter."""
        self._set(self.path.closest_parameter(point))
        return self.parameter

    def update(self, point: ArrayLike) -> float:
        """Closest parameter near the previous one (global fallback as documented); returns it."""
        if self._parameter is None:
            raise RuntimeError("ClosestPointTracker.update called before reset")
        path = self.path
        q = _as_point(point)
        t_lo = float(path.approximate_parameter_at_arc_length(self._arc_position - self.window_behind))
        t_hi = float(path.approximate_parameter_at_arc_length(self._arc_position + self.window_ahead))
        t, squared = path._closest(q, t_lo, t_hi)
        on_edge = (t <= t_lo and t_lo > path.t_min) or (t >= t_hi and t_hi < path.t_max)
        if squared > self.reacquire_distance**2 or on_edge:
            t_global, squared_global = path._closest(q, path.t_min, path.t_max)
            if squared_global < squared:
                t = t_global
        self._set(t)
        return t

    def _set(self, t: float) -> None:
        self._parameter = float(t)
        self._arc_position = float(self.path.arc_position(t))

    @property
    def parameter(self) -> float:
        """The current closest parameter."""
        if self._parameter is None:
            raise RuntimeError("ClosestPointTracker has not been reset")
        return self._parameter

    @property
    def arc_position(self) -> float:
        """Arc length from the path start to the current closest point (m)."""
        return self._arc_position

    @property
    def remaining_arc_length(self) -> float:
        """Arc length from the current closest point to the path end (m)."""
        return self.path.length - self._arc_position


def _scalar_or_array(value: np.ndarray) -> np.ndarray | float:
    return float(value) if np.ndim(value) == 0 else value


def _as_point(point: ArrayLike) -> np.ndarray:
    q = np.asarray(point, dtype=np.float64)
    if q.shape != (2,) or not np.all(np.isfinite(q)):
        raise ValueError(f"a planar point must be 2 finite numbers, got {point!r}")
    return q


def _require_positive(owner: type, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0.0):
            raise ValueError(f"{owner.__name__} {name} must be a finite number > 0, got {value!r}")


def _require_finite(owner: type, **values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value)):
            raise ValueError(f"{owner.__name__} {name} must be a finite number, got {value!r}")

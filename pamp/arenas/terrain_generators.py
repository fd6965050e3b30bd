"""Terrain configuration and pure-numpy height maps of the stage-1 randomized terrain.

The terrain is a grid of square tiles (legged_gym / IsaacLab scheme): each row is a difficulty
level, each column one terrain type, with types assigned to columns in the configured
proportions. Row ``l`` of ``L`` levels has difficulty ``d = l / (L - 1)``; every type has one
parameter that ``d`` interpolates linearly within its range, so the easiest row uses the low end
and the hardest row the high end of the paper's range.

Defaults follow the paper's Table "Terrain randomization configuration":

=============  =====  ===========  ============
type           prop.  parameter    range
=============  =====  ===========  ============
grid_boxes     0.42   box height   0.05-0.10 m
rough          0.24   noise amp.   0.02-0.10 m
sine_waves     0.17   wave amp.    0.02-0.08 m
pyramids       0.17   slope grade  0.0-0.2
flat           0      (none)       0
=============  =====  ===========  ============

``flat`` tiles are not in the paper's table (proportion 0 by default): a training mix may give them columns so that
a policy also trains on the flat ground it is evaluated on and collects its reference motions on.

Height arrays follow MuJoCo's ``hfield_data`` layout: ``heights[iy, ix]``, the first index runs
along y and the second along x, samples are grid vertices spaced by the horizontal resolution.
Heights are in metres relative to the border level (z = 0). Every tile keeps a flat square
spawn pad at its centre whose height (``TileSample.pad_height``) is known.

This module depends on numpy only; the MuJoCo arena lives in :mod:`pamp.arenas.terrain`.
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

GRID_BOXES = "grid_boxes"
ROUGH = "rough"
SINE_WAVES = "sine_waves"
PYRAMIDS = "pyramids"
FLAT = "flat"
#: Every terrain type, in the order their columns are laid out (flat last: configs without it keep their layout).
TERRAIN_TYPES: tuple[str, ...] = (GRID_BOXES, ROUGH, SINE_WAVES, PYRAMIDS, FLAT)

#: Column proportions, paper Table "Terrain randomization configuration".
PAPER_TERRAIN_PROPORTIONS: Mapping[str, float] = types.MappingProxyType(
    {GRID_BOXES: 0.42, ROUGH: 0.24, SINE_WAVES: 0.17, PYRAMIDS: 0.17, FLAT: 0.0}
)
#: Difficulty-scaled parameter range per type (m, except the dimensionless slope grade), same table.
PAPER_PARAMETER_RANGES: Mapping[str, tuple[float, float]] = types.MappingProxyType(
    {GRID_BOXES: (0.05, 0.10), ROUGH: (0.02, 0.10), SINE_WAVES: (0.02, 0.08), PYRAMIDS: (0.0, 0.2), FLAT: (0.0, 0.0)}
)
#: What the difficulty-scaled parameter of each type is, for logs and error messages.
PARAMETER_NAMES: Mapping[str, str] = types.MappingProxyType(
    {GRID_BOXES: "box_height", ROUGH: "noise_amplitude", SINE_WAVES: "wave_amplitude", PYRAMIDS: "slope_grade",
     FLAT: "height"}
)

# Tolerance for "is this length a whole number of samples" checks on floats such as 4.0 / 0.1.
_GRID_TOLERANCE = 1e-6


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _whole_multiple(length: float, step: float) -> int | None:
    """``length / step`` when it is a whole number, else None."""
    ratio = length / step
    nearest = round(ratio)
    return int(nearest) if abs(ratio - nearest) < _GRID_TOLERANCE * max(1.0, ratio) else None


@dataclass(frozen=True)
class TerrainConfig:
    """Layout, resolution and per-type randomization of the tiled stage-1 terrain."""

    #: Side of one square tile (m). 4 m keeps each env's copy of the grid small (0.4 M samples with
    #: the defaults) while a tile is still twice the 2 m promotion distance of the curriculum.
    tile_size: float = 4.0
    #: Rows of the grid, one per difficulty level (legged_gym and IsaacLab use 10).
    num_levels: int = 10
    #: Columns of the grid, split between terrain types in ``proportions`` (IsaacLab uses 20).
    num_columns: int = 20
    #: Heightfield sample spacing (m). 0.1 m is IsaacLab's ``horizontal_scale`` in its rough-terrain
    #: generator (the paper trained in IsaacLab). The smallest terrain feature, a 0.4 m box, still spans
    #: 4 samples, while MuJoCo's heightfield collision, which tests a geom against every prism under its
    #: bounding box, sees at most a 2x2 patch of cells under a 0.022 m Go2 foot; a finer grid would
    #: multiply memory and contact work without adding features (measured: four 0.022 m spheres
    #: sliding on sine waves step in 149 us at 0.1 m, 296 us at 0.05 m, 527 us at 0.025 m).
    horizontal_resolution: float = 0.1
    #: Flat margin (m) around the tile grid, at height 0.
    border: float = 4.0
    #: Side of the flat square at each tile centre where robots are spawned (m).
    spawn_pad_size: float = 1.0
    #: Fraction of columns per terrain type; must sum to 1. Types left out get no column.
    proportions: Mapping[str, float] = field(default_factory=lambda: dict(PAPER_TERRAIN_PROPORTIONS))
    #: (low, high) of each type's difficulty-scaled parameter; see ``PARAMETER_NAMES``.
    parameter_ranges: Mapping[str, tuple[float, float]] = field(
        default_factory=lambda: dict(PAPER_PARAMETER_RANGES)
    )
    #: Side of one grid box (m). IsaacLab's rough-terrain boxes are 0.45 m; 0.4 m puts box edges on
    #: the 0.1 m sample grid.
    grid_box_width: float = 0.4
    #: Full sine periods across a tile along x and along y (2 periods = 2 m wavelength on 4 m tiles).
    sine_waves_per_tile: int = 2
    #: True: no heightfield, a plain ground plane at z = 0 (the tile grid still defines spawn points).
    flat: bool = False

    def __post_init__(self) -> None:
        for name in ("tile_size", "horizontal_resolution", "spawn_pad_size", "grid_box_width"):
            self._set_float(name, positive=True)
        self._set_float("border", positive=False)
        for name in ("num_levels", "num_columns", "sine_waves_per_tile"):
            value = getattr(self, name)
            if not _is_int(value):
                raise TypeError(f"TerrainConfig.{name} must be an int, got {value!r}")
            if value < 1:
                raise ValueError(f"TerrainConfig.{name} must be >= 1, got {value}")
            object.__setattr__(self, name, int(value))
        if not isinstance(self.flat, (bool, np.bool_)):
            raise TypeError(f"TerrainConfig.flat must be a bool, got {self.flat!r}")
        object.__setattr__(self, "flat", bool(self.flat))

        samples = _whole_multiple(self.tile_size, self.horizontal_resolution)
        if samples is None or samples % 2:
            raise ValueError(
                f"TerrainConfig.tile_size ({self.tile_size}) must be an even number of "
                f"horizontal_resolution steps ({self.horizontal_resolution}) so the tile centre is a sample"
            )
        if _whole_multiple(self.border, self.horizontal_resolution) is None:
            raise ValueError(
                f"TerrainConfig.border ({self.border}) must be a whole number of "
                f"horizontal_resolution steps ({self.horizontal_resolution})"
            )
        if self.spawn_pad_size >= self.tile_size:
            raise ValueError(
                f"TerrainConfig.spawn_pad_size ({self.spawn_pad_size}) must be smaller than "
                f"tile_size ({self.tile_size})"
            )
        if self.grid_box_width < self.horizontal_resolution:
            raise ValueError(
                f"TerrainConfig.grid_box_width ({self.grid_box_width}) must be at least "
                f"horizontal_resolution ({self.horizontal_resolution})"
            )
        self._validate_proportions()
        self._validate_parameter_ranges()
        counts = _column_counts(self.proportions, self.num_columns)
        starved = [t for t in TERRAIN_TYPES if self.proportions[t] > 0 and counts[t] == 0]
        if starved:
            raise ValueError(
                f"TerrainConfig.num_columns ({self.num_columns}) is too small: terrain types {starved} "
                f"with a positive proportion get no column; add columns or set their proportion to 0"
            )

    def _set_float(self, name: str, *, positive: bool) -> None:
        value = getattr(self, name)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise TypeError(f"TerrainConfig.{name} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value) or value < 0 or (positive and value == 0):
            bound = "> 0" if positive else ">= 0"
            raise ValueError(f"TerrainConfig.{name} must be finite and {bound}, got {value}")
        object.__setattr__(self, name, value)

    def _validate_proportions(self) -> None:
        if not isinstance(self.proportions, Mapping):
            raise TypeError(f"TerrainConfig.proportions must be a mapping, got {self.proportions!r}")
        unknown = sorted(set(self.proportions) - set(TERRAIN_TYPES))
        if unknown:
            raise ValueError(
                f"TerrainConfig.proportions has unknown terrain types {unknown}; known: {TERRAIN_TYPES}"
            )
        proportions = {}
        for terrain_type in TERRAIN_TYPES:
            try:
                value = float(self.proportions.get(terrain_type, 0.0))
            except (TypeError, ValueError) as error:
                raise TypeError(
                    f"TerrainConfig.proportions[{terrain_type!r}] must be a number, "
                    f"got {self.proportions[terrain_type]!r}"
                ) from error
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"TerrainConfig.proportions[{terrain_type!r}] must be >= 0, got {value}")
            proportions[terrain_type] = value
        total = sum(proportions.values())
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"TerrainConfig.proportions must sum to 1, got {total} ({proportions})")
        object.__setattr__(self, "proportions", types.MappingProxyType(proportions))

    def _validate_parameter_ranges(self) -> None:
        if not isinstance(self.parameter_ranges, Mapping):
            raise TypeError(f"TerrainConfig.parameter_ranges must be a mapping, got {self.parameter_ranges!r}")
        unknown = sorted(set(self.parameter_ranges) - set(TERRAIN_TYPES))
        if unknown:
            raise ValueError(
                f"TerrainConfig.parameter_ranges has unknown terrain types {unknown}; known: {TERRAIN_TYPES}"
            )
        ranges = {}
        for terrain_type, value in self.parameter_ranges.items():
            where = f"TerrainConfig.parameter_ranges[{terrain_type!r}] ({PARAMETER_NAMES[terrain_type]})"
            try:
                low, high = (float(v) for v in value)
            except (TypeError, ValueError) as error:
                raise TypeError(f"{where} must be a (low, high) pair of numbers, got {value!r}") from error
            if not (math.isfinite(low) and math.isfinite(high)):
                raise ValueError(f"{where} must be finite, got {value!r}")
            if low < 0:
                raise ValueError(f"{where} must not be negative, got {value!r}")
            if high < low:
                raise ValueError(f"{where} is reversed (low > high), got {value!r}")
            ranges[terrain_type] = (low, high)
        missing = [t for t in TERRAIN_TYPES if self.proportions[t] > 0 and t not in ranges]
        if missing:
            raise ValueError(f"TerrainConfig.parameter_ranges has no range for terrain types {missing}")
        object.__setattr__(self, "parameter_ranges", types.MappingProxyType(ranges))

    @property
    def samples_per_tile(self) -> int:
        """Heightfield samples along one side of a tile."""
        return round(self.tile_size / self.horizontal_resolution)

    @property
    def border_samples(self) -> int:
        """Heightfield samples across the border."""
        return round(self.border / self.horizontal_resolution)

    @property
    def column_types(self) -> tuple[str, ...]:
        """Terrain type of every column, types in ``TERRAIN_TYPES`` order."""
        counts = _column_counts(self.proportions, self.num_columns)
        return tuple(t for t in TERRAIN_TYPES for _ in range(counts[t]))

    def difficulty(self, level: int) -> float:
        """Difficulty in [0, 1] of a row: 0 for the first, 1 for the last (0 if there is one row)."""
        if not _is_int(level) or not 0 <= level < self.num_levels:
            raise ValueError(f"level must be an int in [0, {self.num_levels}), got {level!r}")
        return level / (self.num_levels - 1) if self.num_levels > 1 else 0.0

    def height_bounds(self) -> tuple[float, float]:
        """Lowest and highest terrain height any generation can produce (includes the 0 border)."""
        low, high = 0.0, 0.0
        for terrain_type in set(self.column_types):
            type_low, type_high = _TERRAIN_SPECS[terrain_type].bounds(self)
            low, high = min(low, type_low), max(high, type_high)
        return low, high


def _column_counts(proportions: Mapping[str, float], num_columns: int) -> dict[str, int]:
    """Columns per type by the largest-remainder rule (ties go to the type listed first)."""
    quotas = {t: proportions.get(t, 0.0) * num_columns for t in TERRAIN_TYPES}
    counts = {t: math.floor(q + 1e-9) for t, q in quotas.items()}
    left = num_columns - sum(counts.values())
    by_remainder = sorted(TERRAIN_TYPES, key=lambda t: -(quotas[t] - counts[t]))
    for terrain_type in by_remainder[:left]:
        counts[terrain_type] += 1
    return counts


@dataclass(frozen=True)
class TileSample:
    """One generated tile: its heights, the difficulty-scaled parameter used and the pad height."""

    #: (n, n) heights in metres, ``[iy, ix]``, sample (0, 0) at the tile's low-x, low-y corner.
    heights: np.ndarray
    #: The type's parameter at this difficulty (see ``PARAMETER_NAMES``).
    parameter: float
    #: Height of the flat spawn pad at the tile centre.
    pad_height: float


def interpolate_parameter(parameter_range: tuple[float, float], difficulty: float) -> float:
    """Linear interpolation of a (low, high) range at a difficulty in [0, 1]."""
    if not 0.0 <= difficulty <= 1.0:
        raise ValueError(f"difficulty must be in [0, 1], got {difficulty}")
    low, high = parameter_range
    return low + difficulty * (high - low)


def _tile_coordinates(config: TerrainConfig) -> np.ndarray:
    """Local coordinates (m) of the samples along one tile side, 0 .. tile_size - resolution."""
    return np.arange(config.samples_per_tile) * config.horizontal_resolution


def _pad_mask(config: TerrainConfig) -> np.ndarray:
    """(n, n) True on the samples of the flat spawn pad."""
    offset = np.abs(_tile_coordinates(config) - config.tile_size / 2)
    inside = offset <= config.spawn_pad_size / 2 + _GRID_TOLERANCE
    return inside[:, None] & inside[None, :]


def _check_rng(rng: np.random.Generator) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")


def grid_boxes_tile(config: TerrainConfig, difficulty: float, rng: np.random.Generator) -> TileSample:
    """Square boxes of side ``grid_box_width`` with tops uniform in [-h, h], h the scaled box height."""
    # Tops in [-h, h] around the pad level, as IsaacLab's MeshRandomGridTerrain samples its boxes.
    _check_rng(rng)
    box_height = interpolate_parameter(config.parameter_ranges[GRID_BOXES], difficulty)
    box_index = np.floor(_tile_coordinates(config) / config.grid_box_width + _GRID_TOLERANCE).astype(int)
    boxes_per_side = int(box_index[-1]) + 1
    tops = rng.uniform(-box_height, box_height, size=(boxes_per_side, boxes_per_side))
    heights = tops[box_index[:, None], box_index[None, :]]
    heights[_pad_mask(config)] = 0.0
    return TileSample(heights=heights, parameter=box_height, pad_height=0.0)


def rough_tile(config: TerrainConfig, difficulty: float, rng: np.random.Generator) -> TileSample:
    """Independent uniform noise in [0, a] per sample, a the scaled noise amplitude."""
    # One-sided noise above the pad level like IsaacLab's HfRandomUniformTerrain (heights in
    # [noise_min, noise_max]); peak-to-peak is a, 0.10 m at the hardest level.
    _check_rng(rng)
    amplitude = interpolate_parameter(config.parameter_ranges[ROUGH], difficulty)
    heights = rng.uniform(0.0, amplitude, size=(config.samples_per_tile,) * 2)
    heights[_pad_mask(config)] = 0.0
    return TileSample(heights=heights, parameter=amplitude, pad_height=0.0)


def sine_waves_tile(config: TerrainConfig, difficulty: float, rng: np.random.Generator) -> TileSample:
    """Egg-crate waves ``A sin(kx) sin(ky)``, A the scaled amplitude, faded out around the pad."""
    # Deterministic in the difficulty; rng is accepted so every generator has one signature.
    _check_rng(rng)
    amplitude = interpolate_parameter(config.parameter_ranges[SINE_WAVES], difficulty)
    coords = _tile_coordinates(config)
    # A whole number of periods per tile makes the waves vanish on the tile edges (no steps between
    # neighbouring tiles).
    wave = np.sin(2 * np.pi * config.sine_waves_per_tile * coords / config.tile_size)
    # Fade from 0 at the pad edge to 1 half a pad further out so the pad joins the waves smoothly.
    offset = np.abs(coords - config.tile_size / 2)
    fade_1d = np.clip((offset - config.spawn_pad_size / 2) / (config.spawn_pad_size / 2), 0.0, 1.0)
    fade = np.maximum(fade_1d[:, None], fade_1d[None, :])
    heights = amplitude * wave[:, None] * wave[None, :] * fade
    heights[_pad_mask(config)] = 0.0
    return TileSample(heights=heights, parameter=amplitude, pad_height=0.0)


def pyramid_tile(config: TerrainConfig, difficulty: float, rng: np.random.Generator) -> TileSample:
    """A square pyramid, 0 at the tile edges, planar faces of the scaled slope grade, pad on top."""
    # Deterministic in the difficulty; rng is accepted so every generator has one signature.
    _check_rng(rng)
    slope = interpolate_parameter(config.parameter_ranges[PYRAMIDS], difficulty)
    coords = _tile_coordinates(config)
    edge_distance_1d = np.minimum(coords, config.tile_size - coords)
    edge_distance = np.minimum(edge_distance_1d[:, None], edge_distance_1d[None, :])
    run = (config.tile_size - config.spawn_pad_size) / 2  # pad edge to tile edge
    heights = slope * np.minimum(edge_distance, run)
    return TileSample(heights=heights, parameter=slope, pad_height=slope * run)


def flat_tile(config: TerrainConfig, difficulty: float, rng: np.random.Generator) -> TileSample:
    """A level tile at the pad height (every difficulty alike): the flat ground of evaluation, inside the grid."""
    _check_rng(rng)
    height = interpolate_parameter(config.parameter_ranges[FLAT], difficulty)
    return TileSample(heights=np.full((config.samples_per_tile,) * 2, height), parameter=height, pad_height=height)


@dataclass(frozen=True)
class _TerrainSpec:
    generate: Callable[[TerrainConfig, float, np.random.Generator], TileSample]
    #: (lowest, highest) height over all difficulties, from the config.
    bounds: Callable[[TerrainConfig], tuple[float, float]]


def _symmetric_bounds(terrain_type: str) -> Callable[[TerrainConfig], tuple[float, float]]:
    return lambda config: (-config.parameter_ranges[terrain_type][1], config.parameter_ranges[terrain_type][1])


_TERRAIN_SPECS: Mapping[str, _TerrainSpec] = types.MappingProxyType(
    {
        GRID_BOXES: _TerrainSpec(grid_boxes_tile, _symmetric_bounds(GRID_BOXES)),
        ROUGH: _TerrainSpec(rough_tile, lambda c: (0.0, c.parameter_ranges[ROUGH][1])),
        SINE_WAVES: _TerrainSpec(sine_waves_tile, _symmetric_bounds(SINE_WAVES)),
        PYRAMIDS: _TerrainSpec(
            pyramid_tile,
            lambda c: (0.0, c.parameter_ranges[PYRAMIDS][1] * (c.tile_size - c.spawn_pad_size) / 2),
        ),
        FLAT: _TerrainSpec(flat_tile, lambda c: (0.0, c.parameter_ranges[FLAT][1])),
    }
)
assert set(_TERRAIN_SPECS) == set(TERRAIN_TYPES)


def generate_tile(
    config: TerrainConfig, terrain_type: str, difficulty: float, rng: np.random.Generator
) -> TileSample:
    """Generates one tile of a terrain type at a difficulty in [0, 1]."""
    if terrain_type not in _TERRAIN_SPECS:
        raise KeyError(f"unknown terrain type {terrain_type!r}; known: {TERRAIN_TYPES}")
    if terrain_type not in config.parameter_ranges:
        raise KeyError(f"TerrainConfig.parameter_ranges has no range for terrain type {terrain_type!r}")
    return _TERRAIN_SPECS[terrain_type].generate(config, difficulty, rng)


class TerrainHeightMap:
    """The whole tile grid as one height array, with world-frame queries on it.

    World frame: the tile grid is centred on the origin, levels (rows) run along +x and columns
    along +y; the border surrounds it at height 0. ``heights`` is laid out like MuJoCo's
    ``hfield_data`` for a heightfield geom centred on the origin.
    """

    def __init__(
        self, config: TerrainConfig, heights: np.ndarray, pad_heights: np.ndarray, parameters: np.ndarray
    ) -> None:
        expected = self.grid_shape(config)
        if heights.shape != expected:
            raise ValueError(f"heights must have shape {expected}, got {heights.shape}")
        tiles = (config.num_levels, config.num_columns)
        for name, array in (("pad_heights", pad_heights), ("parameters", parameters)):
            if array.shape != tiles:
                raise ValueError(f"{name} must have shape {tiles}, got {array.shape}")
        self.config = config
        self.heights = heights
        self.pad_heights = pad_heights
        #: Difficulty-scaled parameter of every tile, ``[level, column]``.
        self.parameters = parameters
        for array in (heights, pad_heights, parameters):
            array.setflags(write=False)

    @staticmethod
    def grid_shape(config: TerrainConfig) -> tuple[int, int]:
        """(rows along y, columns along x) of the height array."""
        n, b = config.samples_per_tile, config.border_samples
        return (config.num_columns * n + 2 * b + 1, config.num_levels * n + 2 * b + 1)

    @classmethod
    def generate(cls, config: TerrainConfig, rng: np.random.Generator) -> TerrainHeightMap:
        """Generates every tile (row by row, column by column) from one generator."""
        _check_rng(rng)
        heights = np.zeros(cls.grid_shape(config))
        pad_heights = np.zeros((config.num_levels, config.num_columns))
        parameters = np.zeros((config.num_levels, config.num_columns))
        n, b = config.samples_per_tile, config.border_samples
        column_types = config.column_types
        for level in range(config.num_levels):
            difficulty = config.difficulty(level)
            for column, terrain_type in enumerate(column_types):
                tile = generate_tile(config, terrain_type, difficulty, rng)
                ix, iy = b + level * n, b + column * n
                heights[iy : iy + n, ix : ix + n] = tile.heights
                pad_heights[level, column] = tile.pad_height
                parameters[level, column] = tile.parameter
        return cls(config, heights, pad_heights, parameters)

    @property
    def half_extent(self) -> tuple[float, float]:
        """Half sizes (m) of the height array along x and y, border included."""
        rows, cols = self.heights.shape
        r = self.config.horizontal_resolution
        return (cols - 1) * r / 2, (rows - 1) * r / 2

    def _check_tile(self, level: int, column: int) -> None:
        if not _is_int(level) or not 0 <= level < self.config.num_levels:
            raise ValueError(f"level must be an int in [0, {self.config.num_levels}), got {level!r}")
        if not _is_int(column) or not 0 <= column < self.config.num_columns:
            raise ValueError(f"column must be an int in [0, {self.config.num_columns}), got {column!r}")

    def tile_center(self, level: int, column: int) -> tuple[float, float]:
        """World (x, y) of a tile centre."""
        self._check_tile(level, column)
        size = self.config.tile_size
        x = (level + 0.5 - self.config.num_levels / 2) * size
        y = (column + 0.5 - self.config.num_columns / 2) * size
        return x, y

    def spawn_position(self, level: int, column: int) -> tuple[float, float, float]:
        """World (x, y, z) of a tile's spawn pad centre, z on the terrain surface."""
        x, y = self.tile_center(level, column)
        return x, y, float(self.pad_heights[level, column])

    def tile_of(self, x: float, y: float) -> tuple[int, int]:
        """(level, column) of the tile containing world (x, y); ValueError outside the tile grid."""
        size = self.config.tile_size
        level = math.floor(x / size + self.config.num_levels / 2)
        column = math.floor(y / size + self.config.num_columns / 2)
        if not (0 <= level < self.config.num_levels and 0 <= column < self.config.num_columns):
            raise ValueError(f"point ({x}, {y}) lies outside the tile grid (in the border or beyond)")
        return level, column

    def contains(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | bool:
        """True where (x, y) lies over the height array (tiles or border)."""
        half_x, half_y = self.half_extent
        inside = (np.abs(x) <= half_x) & (np.abs(y) <= half_y)
        return inside if np.ndim(inside) else bool(inside)

    def height_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        """Surface height at world (x, y), interpolated on MuJoCo's heightfield triangles.

        Points outside the array are clamped to its edge (border height); callers that need the
        ground beyond it use :meth:`contains`.
        """
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        rows, cols = self.heights.shape
        half_x, half_y = self.half_extent
        r = self.config.horizontal_resolution
        u = np.clip((x + half_x) / r, 0.0, cols - 1)
        v = np.clip((y + half_y) / r, 0.0, rows - 1)
        ix = np.minimum(np.floor(u).astype(int), cols - 2)
        iy = np.minimum(np.floor(v).astype(int), rows - 2)
        fu, fv = u - ix, v - iy
        h = self.heights
        h00, h10 = h[iy, ix], h[iy, ix + 1]
        h01, h11 = h[iy + 1, ix], h[iy + 1, ix + 1]
        # MuJoCo splits each cell along the diagonal from (ix, iy) to (ix + 1, iy + 1).
        lower = h00 + fu * (h10 - h00) + fv * (h11 - h10)
        upper = h00 + fv * (h01 - h00) + fu * (h11 - h01)
        height = np.where(fu >= fv, lower, upper)
        return height if height.ndim else float(height)

"""Stage-1 terrain: a dm_control composer arena with one MuJoCo heightfield, and its curriculum.

:class:`TerrainArena` holds the tile grid of :mod:`pamp.arenas.terrain_generators` in a single
``<hfield>``; regenerating writes new samples into ``physics.model.hfield_data`` in place, so the
model is compiled once (composer's ``recompile_mjcf_every_episode=False``) and each episode can
still get fresh terrain. :class:`TerrainCurriculum` moves each env between difficulty rows with
legged_gym's rule.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import mujoco
import numpy as np
from dm_control import composer, mjcf

from pamp.arenas.terrain_generators import TerrainConfig, TerrainHeightMap, _is_int

#: Depth (m) of the heightfield's solid base below its lowest possible surface; the safety floor
#: plane sits at the bottom of the base, so a robot that walks off the grid lands on it.
HFIELD_BASE_DEPTH = 0.1
# MuJoCo needs a positive elevation scale even when every range is zero.
_MIN_ELEVATION = 1e-3


class TerrainArena(composer.Arena):
    """Composer arena: the tile grid as one heightfield (or a plane when ``config.flat``)."""

    def _build(
        self,
        config: TerrainConfig | None = None,
        seed: int = 0,
        regenerate_every_episode: bool = False,
        name: str = "terrain",
    ) -> None:
        """Builds the MJCF; ``seed`` fixes the heights until :meth:`regenerate` is called."""
        super()._build(name=name)
        config = TerrainConfig() if config is None else config
        if not isinstance(config, TerrainConfig):
            raise TypeError(f"config must be a TerrainConfig, got {type(config).__name__}")
        if not _is_int(seed):
            raise TypeError(f"seed must be an int, got {seed!r}")
        self._config = config
        self._regenerate_every_episode = bool(regenerate_every_episode)
        if config.flat:
            shape = TerrainHeightMap.grid_shape(config)
            tiles = (config.num_levels, config.num_columns)
            self._height_map = TerrainHeightMap(config, np.zeros(shape), np.zeros(tiles), np.zeros(tiles))
        else:
            self._height_map = TerrainHeightMap.generate(config, np.random.default_rng(seed))
        self._add_visuals()
        half_x, half_y = self._height_map.half_extent

        if config.flat:
            self._hfield = None
            self._terrain_geom = None
            self._floor_height = 0.0
        else:
            z_low, z_high = config.height_bounds()
            self._z_low = z_low
            self._elevation = max(z_high - z_low, _MIN_ELEVATION)
            rows, cols = self._height_map.heights.shape
            # No elevation data in the MJCF: MuJoCo would rescale it to [0, 1] at compile time and
            # the XML text would be megabytes; the samples are written after compiling instead.
            self._hfield = self._mjcf_root.asset.add(
                "hfield",
                name="terrain",
                nrow=rows,
                ncol=cols,
                size=(half_x, half_y, self._elevation, HFIELD_BASE_DEPTH),
            )
            self._terrain_geom = self._mjcf_root.worldbody.add(
                "geom",
                name="terrain",
                type="hfield",
                hfield=self._hfield,
                pos=(0.0, 0.0, z_low),
                material=self._ground_material,
            )
            self._floor_height = z_low - HFIELD_BASE_DEPTH
        # Collision-wise a plane is a half-space; it only renders the given size.
        self._floor_geom = self._mjcf_root.worldbody.add(
            "geom",
            name="floor",
            type="plane",
            pos=(0.0, 0.0, self._floor_height),
            size=(2 * half_x, 2 * half_y, 0.1),
            material=self._floor_material,
        )
        self._add_overview_camera(half_x, half_y)

    def _add_visuals(self) -> None:
        root = self._mjcf_root
        # A dim headlight and a strong low sun so slopes and box edges read through their shading; no
        # shadows, whose map cannot resolve a grid tens of metres wide.
        root.visual.headlight.set_attributes(ambient=(0.3, 0.3, 0.3), diffuse=(0.25, 0.25, 0.25), specular=(0, 0, 0))
        root.asset.add(
            "texture", name="skybox", type="skybox", builtin="gradient",
            rgb1=(0.45, 0.62, 0.82), rgb2=(0.05, 0.07, 0.1), width=512, height=3072,
        )
        ground_texture = root.asset.add(
            "texture", name="ground", type="2d", builtin="checker", width=512, height=512,
            rgb1=(0.52, 0.56, 0.6), rgb2=(0.46, 0.5, 0.54), mark="edge", markrgb=(0.7, 0.72, 0.75),
        )
        # texuniform: checker squares of a fixed world size (0.5 m here) whatever the geom size.
        self._ground_material = root.asset.add(
            "material", name="ground", texture=ground_texture, texrepeat=(2, 2), texuniform=True,
            reflectance=0.05,
        )
        self._floor_material = root.asset.add(
            "material", name="floor", texture=ground_texture, texrepeat=(1, 1), texuniform=True,
            rgba=(0.6, 0.6, 0.6, 1.0),
        )
        root.worldbody.add(
            "light", name="sun", directional=True, pos=(0, 0, 20), dir=(0.6, 0.4, -0.7),
            diffuse=(0.75, 0.75, 0.75), specular=(0.05, 0.05, 0.05), castshadow=False,
        )

    def _add_overview_camera(self, half_x: float, half_y: float) -> None:
        # Behind the easiest row, looking along +x and 50 degrees down at the grid centre, far enough
        # for MuJoCo's default 45 degree vertical field of view to hold the grid.
        pitch = np.deg2rad(50.0)
        distance = max(half_x, 0.6 * half_y) / np.tan(np.deg2rad(22.5))
        self._mjcf_root.worldbody.add(
            "camera",
            name="overview",
            pos=(-distance * np.cos(pitch), 0.0, distance * np.sin(pitch)),
            xyaxes=(0.0, -1.0, 0.0, np.sin(pitch), 0.0, np.cos(pitch)),
        )

    # -- composer hooks ---------------------------------------------------------------------------

    def after_compile(self, physics: mjcf.Physics, random_state: Any) -> None:
        """Writes the current heights into the freshly compiled model."""
        self.write_heights(physics)

    def initialize_episode(self, physics: mjcf.Physics, random_state: Any) -> None:
        """Regenerates the terrain in place when built with ``regenerate_every_episode``."""
        if self._regenerate_every_episode:
            rng = random_state if isinstance(random_state, np.random.Generator) else np.random.default_rng(
                random_state.randint(np.iinfo(np.int32).max)
            )
            self.regenerate(physics, rng)

    # -- terrain ----------------------------------------------------------------------------------

    def regenerate(self, physics: mjcf.Physics, rng: np.random.Generator) -> None:
        """Draws new heights for every tile and writes them into ``physics`` without recompiling."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if self._config.flat:
            return  # a flat arena has nothing to draw
        self._height_map = TerrainHeightMap.generate(self._config, rng)
        self.write_heights(physics)

    def write_heights(self, physics: mjcf.Physics) -> None:
        """Copies the current heights into ``physics.model.hfield_data`` (and the GPU, if rendering)."""
        if self._hfield is None:
            return
        hfield = physics.bind(self._hfield)
        adr, rows, cols = int(hfield.adr), int(hfield.nrow), int(hfield.ncol)
        if (rows, cols) != self._height_map.heights.shape:
            raise ValueError(
                f"physics heightfield is {rows}x{cols}, the arena's is {self._height_map.heights.shape}; "
                "was the physics compiled from this arena?"
            )
        normalized = (self._height_map.heights - self._z_low) / self._elevation
        physics.model.hfield_data[adr : adr + rows * cols] = normalized.ravel()
        # `physics.contexts` would create a GL context on first access, which would make headless
        # training need OpenGL; only re-upload when rendering has already set one up.
        contexts = getattr(physics, "_contexts", None)
        if contexts:
            with contexts.gl.make_current() as ctx:
                ctx.call(mujoco.mjr_uploadHField, physics.model.ptr, contexts.mujoco.ptr, int(hfield.element_id))

    @property
    def config(self) -> TerrainConfig:
        """The terrain configuration."""
        return self._config

    @property
    def height_map(self) -> TerrainHeightMap:
        """The current heights (read-only arrays), replaced by :meth:`regenerate`."""
        return self._height_map

    @property
    def hfield(self) -> mjcf.Element | None:
        """The ``<hfield>`` asset, None for a flat arena."""
        return self._hfield

    @property
    def terrain_geom(self) -> mjcf.Element | None:
        """The heightfield geom, None for a flat arena."""
        return self._terrain_geom

    @property
    def floor_geom(self) -> mjcf.Element:
        """The ground plane: the whole ground when flat, else a safety floor under the heightfield."""
        return self._floor_geom

    @property
    def ground_geoms(self) -> tuple[mjcf.Element, ...]:
        """Every geom a robot can stand on (for friction randomization and contact filters)."""
        return tuple(g for g in (self._terrain_geom, self._floor_geom) if g is not None)

    @property
    def floor_height(self) -> float:
        """Height of the ground plane (m)."""
        return self._floor_height

    @property
    def column_types(self) -> tuple[str, ...]:
        """Terrain type name of every column."""
        return self._config.column_types

    def terrain_type(self, column: int) -> str:
        """Terrain type name of one column."""
        if not _is_int(column) or not 0 <= column < self._config.num_columns:
            raise ValueError(f"column must be an int in [0, {self._config.num_columns}), got {column!r}")
        return self._config.column_types[column]

    def spawn_position(self, level: int, column: int) -> tuple[float, float, float]:
        """World (x, y, z) of a tile's spawn pad centre, z = terrain height there."""
        return self._height_map.spawn_position(level, column)

    def tile_of(self, x: float, y: float) -> tuple[int, int]:
        """(level, column) of the tile under world (x, y); ValueError over the border or beyond."""
        return self._height_map.tile_of(x, y)

    def height_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        """Ground height (m) at world (x, y): the terrain surface, or the floor beyond the heightfield."""
        height = np.where(self._height_map.contains(x, y), self._height_map.height_at(x, y), self._floor_height)
        return height if height.ndim else float(height)


class TerrainCurriculum:
    """Per-env terrain level and column with legged_gym's promotion/demotion rule (numpy only).

    Columns are fixed per env and spread over the grid (env ``i`` of ``N`` gets column
    ``floor(i * num_columns / N)``), so terrain types are trained in their column proportions.
    Levels start in ``[0, max_initial_level]``. ``falls_demote=False`` drops the failure terms of
    :meth:`update` (legged_gym's rule reads only the distance walked).
    """

    def __init__(self, config: TerrainConfig, num_envs: int, *, max_initial_level: int = 0, seed: int = 0,
                 falls_demote: bool = True) -> None:
        if not isinstance(config, TerrainConfig):
            raise TypeError(f"config must be a TerrainConfig, got {type(config).__name__}")
        if not _is_int(num_envs) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if not _is_int(max_initial_level) or not 0 <= max_initial_level < config.num_levels:
            raise ValueError(f"max_initial_level must be an int in [0, {config.num_levels}), got {max_initial_level!r}")
        if not _is_int(seed):
            raise TypeError(f"seed must be an int, got {seed!r}")
        if not isinstance(falls_demote, bool):
            raise TypeError(f"falls_demote must be a bool, got {falls_demote!r}")
        #: Whether a failed episode moves its env down (and cannot move it up) whatever distance it walked.
        self.falls_demote = falls_demote
        self._num_levels = config.num_levels
        self._num_columns = config.num_columns
        #: Walked distance (m) that promotes an env: half a tile, as in legged_gym.
        self.promotion_distance = config.tile_size / 2
        self._rng = np.random.default_rng(seed)
        self._levels = self._rng.integers(0, max_initial_level + 1, size=int(num_envs))
        self._columns = (np.arange(num_envs) * config.num_columns) // num_envs

    @property
    def num_envs(self) -> int:
        """Number of envs tracked."""
        return len(self._levels)

    @property
    def levels(self) -> np.ndarray:
        """Current level of every env (a copy)."""
        return self._levels.copy()

    @property
    def columns(self) -> np.ndarray:
        """Column (terrain type) of every env (a copy)."""
        return self._columns.copy()

    @property
    def mean_level(self) -> float:
        """Mean level over all envs, for logging."""
        return float(self._levels.mean())

    def tile(self, env_id: int) -> tuple[int, int]:
        """(level, column) of one env, ready for :meth:`TerrainArena.spawn_position`."""
        self._check_env_id(env_id)
        return int(self._levels[env_id]), int(self._columns[env_id])

    def level(self, env_id: int) -> int:
        """Current level of one env (without :attr:`levels`' copy of every env's)."""
        if type(env_id) is not int or not 0 <= env_id < len(self._levels):  # a plain int in range needs no more
            self._check_env_id(env_id)
        return int(self._levels[env_id])

    def _check_env_id(self, env_id: int) -> None:
        if not _is_int(env_id) or not 0 <= env_id < self.num_envs:
            raise ValueError(f"env_id must be an int in [0, {self.num_envs}), got {env_id!r}")

    def update(
        self,
        env_ids: Sequence[int] | np.ndarray,
        distance_walked: Sequence[float] | np.ndarray,
        commanded_distance: Sequence[float] | np.ndarray,
        terminated: Sequence[bool] | np.ndarray,
    ) -> np.ndarray:
        """Moves finished envs between levels and returns their new levels.

        An env moves up when it walked more than half a tile without failing, and down when it
        walked less than half the commanded distance (command speed times episode time) or failed
        (``terminated``, as opposed to a time-out). Without :attr:`falls_demote` a failure counts for
        neither: the distance alone decides, as in legged_gym. Moving up from the top level sends the env
        to a uniformly random level, so solved envs keep visiting the whole grid (legged_gym).
        """
        env_ids = np.asarray(env_ids)
        if env_ids.ndim != 1 or (env_ids.size and not np.issubdtype(env_ids.dtype, np.integer)):
            raise ValueError(f"env_ids must be a 1-d integer array, got {env_ids!r}")
        env_ids = env_ids.astype(int)
        if env_ids.size and (env_ids.min() < 0 or env_ids.max() >= self.num_envs):
            raise ValueError(f"env_ids must lie in [0, {self.num_envs}), got {env_ids}")
        if len(np.unique(env_ids)) != len(env_ids):
            raise ValueError(f"env_ids must not repeat, got {env_ids}")
        walked = self._per_env("distance_walked", distance_walked, len(env_ids))
        commanded = self._per_env("commanded_distance", commanded_distance, len(env_ids))
        terminated = np.asarray(terminated)
        if terminated.size == 0:
            terminated = terminated.astype(bool)  # [] parses as float
        if terminated.shape != env_ids.shape or terminated.dtype != np.bool_:
            raise ValueError(f"terminated must be a bool array of shape {env_ids.shape}, got {terminated!r}")

        failed = terminated if self.falls_demote else np.zeros_like(terminated)
        move_up = (walked > self.promotion_distance) & ~failed
        move_down = ((walked < 0.5 * commanded) | failed) & ~move_up
        levels = self._levels[env_ids] + move_up.astype(int) - move_down.astype(int)
        solved = levels >= self._num_levels
        levels[solved] = self._rng.integers(0, self._num_levels, size=int(solved.sum()))
        self._levels[env_ids] = np.maximum(levels, 0)
        return self._levels[env_ids].copy()

    @staticmethod
    def _per_env(name: str, values: Sequence[float] | np.ndarray, count: int) -> np.ndarray:
        array = np.asarray(values, dtype=np.float64)
        if array.shape != (count,):
            raise ValueError(f"{name} must have shape ({count},), got {array.shape}")
        if not np.all(np.isfinite(array)) or np.any(array < 0):
            raise ValueError(f"{name} must be finite and >= 0, got {array}")
        return array

    def state_dict(self) -> dict[str, Any]:
        """Levels, columns and RNG state, as plain Python values (safe for ``torch.load(weights_only=True)``)."""
        return {
            "num_levels": self._num_levels,
            "num_columns": self._num_columns,
            "levels": self._levels.tolist(),
            "columns": self._columns.tolist(),
            "rng_state": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores a :meth:`state_dict` taken from a curriculum with the same grid and env count."""
        missing = {"num_levels", "num_columns", "levels", "columns", "rng_state"} - set(state)
        if missing:
            raise KeyError(f"curriculum state is missing keys {sorted(missing)}")
        for key, expected in (("num_levels", self._num_levels), ("num_columns", self._num_columns)):
            if state[key] != expected:
                raise ValueError(f"curriculum state has {key}={state[key]}, this curriculum has {expected}")
        levels, columns = np.asarray(state["levels"]), np.asarray(state["columns"])
        for key, array, bound in (("levels", levels, self._num_levels), ("columns", columns, self._num_columns)):
            if array.shape != (self.num_envs,) or not np.issubdtype(array.dtype, np.integer):
                raise ValueError(f"curriculum state {key} must be {self.num_envs} ints, got shape {array.shape}")
            if array.min() < 0 or array.max() >= bound:
                raise ValueError(f"curriculum state {key} must lie in [0, {bound}), got {array}")
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng_state"]
        self._levels, self._columns, self._rng = levels.astype(int), columns.astype(int), rng

"""Tests of the stage-1 terrain: tile generators, config validation, the MuJoCo arena, the curriculum."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import io  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from dm_control import composer, mjcf  # noqa: E402

from pamp.arenas import (  # noqa: E402
    FLAT,
    GRID_BOXES,
    HFIELD_BASE_DEPTH,
    PAPER_PARAMETER_RANGES,
    PAPER_TERRAIN_PROPORTIONS,
    PYRAMIDS,
    ROUGH,
    SINE_WAVES,
    TERRAIN_TYPES,
    TerrainArena,
    TerrainConfig,
    TerrainCurriculum,
    TerrainHeightMap,
    generate_tile,
)

SMALL = TerrainConfig(num_levels=3, num_columns=5, border=2.0)


def _pad(config: TerrainConfig) -> np.ndarray:
    offset = np.abs(np.arange(config.samples_per_tile) * config.horizontal_resolution - config.tile_size / 2)
    inside = offset <= config.spawn_pad_size / 2 + 1e-9
    return inside[:, None] & inside[None, :]


def _ray_height(physics: mjcf.Physics, x: float, y: float) -> float:
    """Height of the first surface under (x, y), by a MuJoCo ray cast from 5 m up."""
    geom_id = np.zeros(1, dtype=np.int32)
    start = 5.0
    distance = mujoco.mj_ray(
        physics.model.ptr, physics.data.ptr, np.array([x, y, start]), np.array([0.0, 0.0, -1.0]),
        None, 1, -1, geom_id,
    )
    assert distance >= 0, f"ray at ({x}, {y}) hit nothing"
    return start - distance


def _compiled(arena: TerrainArena) -> mjcf.Physics:
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    arena.write_heights(physics)
    physics.forward()  # world geom poses for ray casting
    return physics


# -- generators ------------------------------------------------------------------------------------


@pytest.mark.parametrize("terrain_type", TERRAIN_TYPES)
def test_difficulty_interpolates_parameter_between_range_ends(terrain_type):
    low, high = PAPER_PARAMETER_RANGES[terrain_type]
    rng = np.random.default_rng(0)
    config = TerrainConfig()
    assert generate_tile(config, terrain_type, 0.0, rng).parameter == pytest.approx(low)
    assert generate_tile(config, terrain_type, 1.0, rng).parameter == pytest.approx(high)
    assert generate_tile(config, terrain_type, 0.25, rng).parameter == pytest.approx(low + 0.25 * (high - low))
    for difficulty in rng.uniform(0, 1, 5):
        assert low <= generate_tile(config, terrain_type, difficulty, rng).parameter <= high
    with pytest.raises(ValueError, match="difficulty"):
        generate_tile(config, terrain_type, 1.5, rng)


@pytest.mark.parametrize("difficulty", [0.0, 1.0])
def test_grid_boxes_heights_within_box_height(difficulty):
    config = TerrainConfig()
    tile = generate_tile(config, GRID_BOXES, difficulty, np.random.default_rng(1))
    h = tile.parameter
    assert np.all(np.abs(tile.heights) <= h)
    assert np.abs(tile.heights).max() > 0.9 * h  # 100 boxes: the range end is reached
    # Each 0.4 m box is flat: 4x4 samples share one height (away from the pad).
    box = round(config.grid_box_width / config.horizontal_resolution)
    corner = tile.heights[:box, :box]
    assert np.all(corner == corner[0, 0])
    assert len(np.unique(tile.heights[:box, : 3 * box])) == 3


@pytest.mark.parametrize("difficulty", [0.0, 1.0])
def test_rough_noise_within_amplitude(difficulty):
    tile = generate_tile(TerrainConfig(), ROUGH, difficulty, np.random.default_rng(2))
    a = tile.parameter
    assert tile.heights.min() >= 0.0 and tile.heights.max() <= a
    assert tile.heights.max() > 0.95 * a
    assert tile.heights.std() > 0.2 * a  # independent per-sample noise, not a constant


@pytest.mark.parametrize("difficulty", [0.0, 1.0])
def test_sine_waves_reach_their_amplitude(difficulty):
    config = TerrainConfig()
    tile = generate_tile(config, SINE_WAVES, difficulty, np.random.default_rng(3))
    amplitude = tile.parameter
    assert np.abs(tile.heights).max() == pytest.approx(amplitude, rel=1e-6)
    assert tile.heights.min() == pytest.approx(-amplitude, rel=1e-6)
    # Whole periods per tile: zero on the tile edge, so neighbouring tiles meet without a step.
    np.testing.assert_allclose(tile.heights[0, :], 0.0, atol=1e-12)
    np.testing.assert_allclose(tile.heights[:, 0], 0.0, atol=1e-12)


@pytest.mark.parametrize("difficulty", [0.0, 0.5, 1.0])
def test_pyramid_faces_have_the_slope_grade(difficulty):
    config = TerrainConfig()
    tile = generate_tile(config, PYRAMIDS, difficulty, np.random.default_rng(4))
    slope = tile.parameter
    gradient_x = np.abs(np.diff(tile.heights, axis=1)) / config.horizontal_resolution
    gradient_y = np.abs(np.diff(tile.heights, axis=0)) / config.horizontal_resolution
    assert max(gradient_x.max(), gradient_y.max()) == pytest.approx(slope, abs=1e-9)
    assert tile.pad_height == pytest.approx(slope * (config.tile_size - config.spawn_pad_size) / 2)
    assert tile.heights.max() == pytest.approx(tile.pad_height)
    np.testing.assert_allclose(tile.heights[0, :], 0.0, atol=1e-12)


@pytest.mark.parametrize("terrain_type", TERRAIN_TYPES)
def test_spawn_pad_is_flat_at_the_pad_height(terrain_type):
    config = TerrainConfig()
    tile = generate_tile(config, terrain_type, 1.0, np.random.default_rng(5))
    pad = _pad(config)
    assert pad.sum() == 11 * 11  # a 1 m square of 0.1 m samples, both edges included
    np.testing.assert_array_equal(tile.heights[pad], tile.pad_height)


def test_generators_need_a_numpy_generator():
    with pytest.raises(TypeError, match="Generator"):
        generate_tile(TerrainConfig(), ROUGH, 0.5, np.random.RandomState(0))
    with pytest.raises(KeyError, match="stairs"):
        generate_tile(TerrainConfig(), "stairs", 0.5, np.random.default_rng(0))


# -- layout and config -----------------------------------------------------------------------------


def test_paper_proportions_map_to_columns():
    config = TerrainConfig()
    assert dict(config.proportions) == dict(PAPER_TERRAIN_PROPORTIONS)
    types = config.column_types
    # 20 columns x (0.42, 0.24, 0.17, 0.17, 0) = (8.4, 4.8, 3.4, 3.4, 0): largest remainders give 9, 5, 3, 3, 0.
    assert [types.count(t) for t in TERRAIN_TYPES] == [9, 5, 3, 3, 0]
    assert types == tuple(sorted(types, key=TERRAIN_TYPES.index))  # contiguous blocks
    for num_columns in (4, 7, 10, 13, 50):
        types = TerrainConfig(num_columns=num_columns).column_types
        assert len(types) == num_columns
        for terrain_type in TERRAIN_TYPES:
            assert abs(types.count(terrain_type) - PAPER_TERRAIN_PROPORTIONS[terrain_type] * num_columns) < 1
    half = TerrainConfig(num_columns=4, proportions={ROUGH: 0.5, PYRAMIDS: 0.5})
    assert half.column_types == (ROUGH, ROUGH, PYRAMIDS, PYRAMIDS)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"parameter_ranges": {**PAPER_PARAMETER_RANGES, ROUGH: (-0.02, 0.1)}}, "parameter_ranges['rough']"),
        ({"parameter_ranges": {**PAPER_PARAMETER_RANGES, PYRAMIDS: (0.2, 0.1)}}, "parameter_ranges['pyramids']"),
        ({"parameter_ranges": {**PAPER_PARAMETER_RANGES, "stairs": (0.0, 0.1)}}, "parameter_ranges"),
        ({"parameter_ranges": {GRID_BOXES: (0.05, 0.1)}}, "parameter_ranges"),
        ({"proportions": {GRID_BOXES: 0.5, ROUGH: 0.4}}, "proportions"),
        ({"proportions": {GRID_BOXES: 0.5, "stairs": 0.5}}, "proportions"),
        ({"proportions": {GRID_BOXES: 1.2, ROUGH: -0.2}}, "proportions['rough']"),
        ({"num_columns": 3}, "num_columns"),
        ({"num_levels": 0}, "num_levels"),
        ({"tile_size": 4.05}, "tile_size"),
        ({"tile_size": -4.0}, "tile_size"),
        ({"horizontal_resolution": 0.0}, "horizontal_resolution"),
        ({"border": 1.05}, "border"),
        ({"spawn_pad_size": 4.0}, "spawn_pad_size"),
        ({"grid_box_width": 0.05}, "grid_box_width"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ValueError) as error:
        TerrainConfig(**kwargs)
    assert field in str(error.value)


def test_config_type_errors_name_the_field():
    with pytest.raises(TypeError, match="num_levels"):
        TerrainConfig(num_levels=2.5)
    with pytest.raises(TypeError, match="flat"):
        TerrainConfig(flat="yes")
    with pytest.raises(TypeError, match=r"parameter_ranges\['rough'\]"):
        TerrainConfig(parameter_ranges={**PAPER_PARAMETER_RANGES, ROUGH: 0.1})


def test_config_is_immutable():
    config = TerrainConfig()
    with pytest.raises(AttributeError):
        config.tile_size = 8.0
    with pytest.raises(TypeError):
        config.proportions[ROUGH] = 1.0


def test_same_seed_same_heights_other_seed_different():
    first = TerrainHeightMap.generate(SMALL, np.random.default_rng(7)).heights
    again = TerrainHeightMap.generate(SMALL, np.random.default_rng(7)).heights
    other = TerrainHeightMap.generate(SMALL, np.random.default_rng(8)).heights
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    arena_heights = [TerrainArena(SMALL, seed=seed).height_map.heights for seed in (3, 3, 4)]
    np.testing.assert_array_equal(arena_heights[0], arena_heights[1])
    assert not np.array_equal(arena_heights[0], arena_heights[2])


def test_tiles_sit_at_their_level_and_column():
    height_map = TerrainHeightMap.generate(SMALL, np.random.default_rng(0))
    assert height_map.heights.shape == (5 * 40 + 2 * 20 + 1, 3 * 40 + 2 * 20 + 1)
    for level in range(SMALL.num_levels):
        for column, terrain_type in enumerate(SMALL.column_types):
            low, high = SMALL.parameter_ranges[terrain_type]
            assert height_map.parameters[level, column] == pytest.approx(low + SMALL.difficulty(level) * (high - low))
    # The border is flat at 0.
    b = SMALL.border_samples
    assert np.all(height_map.heights[:b] == 0) and np.all(height_map.heights[:, -b:] == 0)


# -- arena -----------------------------------------------------------------------------------------


def test_arena_compiles_with_one_heightfield_sized_from_the_config():
    arena = TerrainArena(SMALL, seed=0)
    physics = _compiled(arena)
    model = physics.model
    assert model.nhfield == 1
    rows, cols = TerrainHeightMap.grid_shape(SMALL)
    assert (model.hfield_nrow[0], model.hfield_ncol[0]) == (rows, cols)
    half_x, half_y = (3 * 4.0 + 2 * 2.0) / 2, (5 * 4.0 + 2 * 2.0) / 2
    np.testing.assert_allclose(model.hfield_size[0, :2], (half_x, half_y))
    z_low, z_high = SMALL.height_bounds()
    assert physics.bind(arena.terrain_geom).pos[2] == pytest.approx(z_low)
    assert physics.bind(arena.floor_geom).pos[2] == pytest.approx(z_low - HFIELD_BASE_DEPTH)
    assert 0.0 <= model.hfield_data.min() and model.hfield_data.max() <= 1.0


def test_regenerate_writes_new_heights_without_recompiling():
    arena = TerrainArena(SMALL, seed=0)
    physics = _compiled(arena)
    model, model_ptr = physics.model, physics.model.ptr
    before_data = physics.model.hfield_data.copy()
    before_heights = arena.height_map.heights
    arena.regenerate(physics, np.random.default_rng(11))
    assert physics.model is model and physics.model.ptr is model_ptr
    assert not np.array_equal(arena.height_map.heights, before_heights)
    assert not np.array_equal(physics.model.hfield_data, before_data)
    physics.forward()
    x, y = -5.3, -7.7  # over a grid-box tile
    assert _ray_height(physics, x, y) == pytest.approx(arena.height_at(x, y), abs=1e-5)


def test_height_at_matches_mujoco_ray_cast():
    arena = TerrainArena(TerrainConfig(), seed=1)
    physics = _compiled(arena)
    half_x, half_y = arena.height_map.half_extent
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-half_x, half_x, 40), rng.uniform(-half_y, half_y, 40)])
    # Plus points on every terrain type of the hardest row and one beyond the heightfield (the floor).
    points = np.vstack([points] + [
        np.array(arena.spawn_position(9, column)[:2]) + (1.23, 0.77) for column in (0, 9, 14, 17)
    ] + [np.array([[half_x + 1.0, 0.0]])])
    expected = arena.height_at(points[:, 0], points[:, 1])
    assert expected.shape == (len(points),)
    measured = np.array([_ray_height(physics, x, y) for x, y in points])
    np.testing.assert_allclose(measured, expected, atol=1e-5)
    assert expected[-1] == pytest.approx(arena.floor_height)
    assert np.ptp(expected[:-1]) > 0.1  # the points do sample uneven ground


def test_spawn_position_is_on_the_flat_pad_of_its_tile():
    arena = TerrainArena(SMALL, seed=2)
    physics = _compiled(arena)
    for level in range(SMALL.num_levels):
        for column in range(SMALL.num_columns):
            x, y, z = arena.spawn_position(level, column)
            assert arena.tile_of(x, y) == (level, column)
            assert _ray_height(physics, x, y) == pytest.approx(z, abs=1e-5)
            for dx, dy in ((0.45, 0.45), (-0.45, 0.3), (0.2, -0.45)):
                assert arena.height_at(x + dx, y + dy) == pytest.approx(z, abs=1e-9)
    assert arena.spawn_position(2, 4)[2] == pytest.approx(0.3)  # hardest pyramid: 0.2 x 1.5 m
    assert arena.terrain_type(4) == PYRAMIDS and arena.column_types == SMALL.column_types
    with pytest.raises(ValueError, match="level"):
        arena.spawn_position(3, 0)
    with pytest.raises(ValueError, match="outside the tile grid"):
        arena.tile_of(0.0, 11.0)  # in the border


def test_flat_arena_is_a_plane_at_zero():
    arena = TerrainArena(TerrainConfig(flat=True, num_levels=3, num_columns=5), seed=0)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.forward()
    assert physics.model.nhfield == 0 and arena.hfield is None
    for x, y in ((0.0, 0.0), (3.3, -7.1), (-15.0, 20.0)):
        assert _ray_height(physics, x, y) == pytest.approx(0.0, abs=1e-9)
        assert arena.height_at(x, y) == 0.0
    arena.regenerate(physics, np.random.default_rng(0))
    assert arena.spawn_position(2, 4) == (4.0, 8.0, 0.0)


class _TerrainOnlyTask(composer.Task):
    """The smallest composer task: the arena alone."""

    def __init__(self, arena: TerrainArena):
        self._arena = arena

    @property
    def root_entity(self):
        return self._arena

    def get_reward(self, physics):
        return 0.0


def _normalized(arena: TerrainArena, physics: mjcf.Physics) -> np.ndarray:
    """The arena's heights as MuJoCo stores them: (h - lowest) / elevation scale."""
    return ((arena.height_map.heights - arena.config.height_bounds()[0]) / physics.model.hfield_size[0, 2]).ravel()


def test_composer_environment_writes_heights_after_compile():
    arena = TerrainArena(SMALL, seed=0)
    env = composer.Environment(_TerrainOnlyTask(arena), random_state=0, recompile_mjcf_every_episode=False)
    env.reset()
    np.testing.assert_allclose(env.physics.model.hfield_data, _normalized(arena, env.physics), atol=1e-6)
    first = env.physics.model.hfield_data.copy()
    env.reset()  # no regeneration asked for: the terrain stays
    np.testing.assert_array_equal(env.physics.model.hfield_data, first)


def test_composer_environment_regenerates_each_episode_without_recompiling():
    arena = TerrainArena(SMALL, seed=0, regenerate_every_episode=True)
    env = composer.Environment(_TerrainOnlyTask(arena), random_state=0, recompile_mjcf_every_episode=False)
    env.reset()
    model = env.physics.model
    first = env.physics.model.hfield_data.copy()
    env.reset()
    assert env.physics.model is model
    assert not np.array_equal(env.physics.model.hfield_data, first)
    np.testing.assert_allclose(env.physics.model.hfield_data, _normalized(arena, env.physics), atol=1e-6)


def test_render_uploads_regenerated_heights(tmp_path):
    arena = TerrainArena(SMALL, seed=0)
    physics = _compiled(arena)
    try:
        before = physics.render(240, 320, camera_id="overview")
    except Exception as err:  # noqa: BLE001 - any GL back-end failure means no rendering here
        pytest.skip(f"rendering unavailable ({type(err).__name__}: {err})")
    assert before.std() > 5  # not a blank frame
    arena.regenerate(physics, np.random.default_rng(5))
    after = physics.render(240, 320, camera_id="overview")
    assert np.abs(after.astype(int) - before).mean() > 0.5  # the GPU copy of the heightfield changed


# -- curriculum ------------------------------------------------------------------------------------


def _walk(curriculum: TerrainCurriculum, env_ids, walked, commanded=1.0, terminated=False):
    n = len(env_ids)
    return curriculum.update(env_ids, np.full(n, walked), np.full(n, commanded), np.full(n, terminated))


def test_curriculum_starts_low_and_spreads_columns():
    curriculum = TerrainCurriculum(TerrainConfig(), num_envs=64, max_initial_level=2, seed=0)
    assert curriculum.levels.min() >= 0 and curriculum.levels.max() <= 2
    assert set(TerrainCurriculum(TerrainConfig(), num_envs=64).levels) == {0}
    columns = TerrainCurriculum(TerrainConfig(), num_envs=8).columns
    # Every type with columns (the paper's four; flat has none by default).
    assert {TerrainConfig().column_types[c] for c in columns} == set(TERRAIN_TYPES) - {FLAT}
    assert np.all(np.diff(columns) > 0)


def test_curriculum_promotes_demotes_and_holds():
    curriculum = TerrainCurriculum(TerrainConfig(), num_envs=4, seed=0)
    assert curriculum.promotion_distance == 2.0  # half of a 4 m tile
    np.testing.assert_array_equal(_walk(curriculum, [0, 1, 2, 3], walked=2.5, commanded=4.0), [1, 1, 1, 1])
    np.testing.assert_array_equal(_walk(curriculum, [0], walked=2.5), [2])
    np.testing.assert_array_equal(_walk(curriculum, [1], walked=1.5, commanded=4.0), [0])  # < half commanded
    np.testing.assert_array_equal(_walk(curriculum, [2], walked=3.0, terminated=True), [0])  # failed
    np.testing.assert_array_equal(_walk(curriculum, [3], walked=1.5, commanded=2.0), [1])  # neither: stays
    np.testing.assert_array_equal(_walk(curriculum, [1], walked=0.0), [0])  # the bottom holds
    np.testing.assert_array_equal(curriculum.levels, [2, 0, 0, 1])
    assert curriculum.mean_level == pytest.approx(0.75)
    assert curriculum.tile(0) == (2, curriculum.columns[0])
    assert [curriculum.level(env) for env in range(4)] == [2, 0, 0, 1]
    for bad in (4, -1, 1.0):
        with pytest.raises(ValueError, match=rf"env_id must be an int in \[0, 4\), got {bad!r}"):
            curriculum.level(bad)


def test_curriculum_without_falls_demote_reads_only_the_distance():
    """legged_gym's rule: a fall after half a tile still promotes, one that walked enough stays, a short one demotes."""
    curriculum = TerrainCurriculum(TerrainConfig(), num_envs=3, seed=0, falls_demote=False)
    _walk(curriculum, [0, 1, 2], walked=2.5)  # all to level 1
    np.testing.assert_array_equal(_walk(curriculum, [0], walked=3.0, terminated=True), [2])  # fell far: up
    np.testing.assert_array_equal(_walk(curriculum, [1], walked=1.5, commanded=2.0, terminated=True), [1])  # stays
    np.testing.assert_array_equal(_walk(curriculum, [2], walked=0.5, commanded=2.0, terminated=True), [0])  # down
    with pytest.raises(TypeError, match="falls_demote must be a bool, got 0"):
        TerrainCurriculum(TerrainConfig(), num_envs=3, falls_demote=0)


def test_curriculum_resamples_a_random_level_when_the_top_is_solved():
    config = TerrainConfig()
    curriculum = TerrainCurriculum(config, num_envs=200, seed=1)
    everyone = np.arange(200)
    for _ in range(config.num_levels - 1):
        _walk(curriculum, everyone, walked=3.0)
    assert np.all(curriculum.levels == config.num_levels - 1)
    levels = _walk(curriculum, everyone, walked=3.0)
    assert levels.min() >= 0 and levels.max() <= config.num_levels - 1
    assert len(np.unique(levels)) == config.num_levels  # spread over the whole grid
    assert 3.0 < levels.mean() < 6.0


def test_curriculum_update_rejects_bad_input():
    curriculum = TerrainCurriculum(TerrainConfig(), num_envs=4)
    with pytest.raises(ValueError, match="repeat"):
        _walk(curriculum, [1, 1], walked=1.0)
    with pytest.raises(ValueError, match="env_ids"):
        _walk(curriculum, [4], walked=1.0)
    with pytest.raises(ValueError, match="distance_walked"):
        curriculum.update([0, 1], [1.0], [1.0, 1.0], [False, False])
    with pytest.raises(ValueError, match="terminated"):
        curriculum.update([0], [1.0], [1.0], [0.0])


def test_curriculum_state_round_trips_through_a_torch_checkpoint():
    config = TerrainConfig()
    curriculum = TerrainCurriculum(config, num_envs=32, max_initial_level=9, seed=4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        _walk(curriculum, np.arange(32), walked=3.0)
    buffer = io.BytesIO()
    torch.save({"curriculum": curriculum.state_dict()}, buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)["curriculum"]

    restored = TerrainCurriculum(config, num_envs=32, seed=99)
    restored.load_state_dict(state)
    np.testing.assert_array_equal(restored.levels, curriculum.levels)
    np.testing.assert_array_equal(restored.columns, curriculum.columns)
    # Everyone walks far; some fail. Envs at the top draw random levels: same RNG state, same draws.
    commanded, terminated = rng.uniform(0, 4, 32), rng.uniform(size=32) < 0.2
    for c in (curriculum, restored):
        c.update(np.arange(32), np.full(32, 3.0), commanded, terminated)
    np.testing.assert_array_equal(restored.levels, curriculum.levels)

    with pytest.raises(ValueError, match="num_levels"):
        TerrainCurriculum(TerrainConfig(num_levels=5), num_envs=32).load_state_dict(state)
    with pytest.raises(ValueError, match="levels"):
        TerrainCurriculum(config, num_envs=16).load_state_dict(state)


def test_flat_columns_are_level_at_every_difficulty_and_leave_the_other_columns_alone():
    """A training mix with flat tiles: their columns are level at every level; the paper mix's columns are unchanged."""
    mixed = TerrainConfig(num_levels=3, num_columns=5, border=2.0,
                          proportions={GRID_BOXES: 0.4, ROUGH: 0.2, SINE_WAVES: 0.2, FLAT: 0.2})
    assert mixed.column_types == (GRID_BOXES, GRID_BOXES, ROUGH, SINE_WAVES, FLAT)
    height_map = TerrainHeightMap.generate(mixed, np.random.default_rng(0))
    n, border = mixed.samples_per_tile, mixed.border_samples
    def tile(level: int, column: int) -> np.ndarray:  # columns run along y, levels along x
        return height_map.heights[border + column * n: border + (column + 1) * n, border + level * n: border + (level + 1) * n]

    for level in range(mixed.num_levels):
        np.testing.assert_array_equal(tile(level, 4), 0.0)
        assert np.abs(tile(level, 0)).max() > 0.04  # the grid boxes' column is not level
    assert TerrainConfig().column_types == TerrainConfig(proportions=dict(PAPER_TERRAIN_PROPORTIONS)).column_types
    assert FLAT not in TerrainConfig().column_types

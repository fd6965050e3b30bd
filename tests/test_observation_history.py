"""The proprioceptive history in the stage-1 observation: its layout, its filling on real physics, its resets."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pamp.envs import make_locomotion_env
from pamp.robots import layout
from pamp.tasks.locomotion import GaitClockConfig, LocomotionConfig, ProprioHistory
from pamp.tasks.observation_layout import (HISTORY_STEP_SIZE, LOCOMOTION_CLOCK_OBSERVATION, LOCOMOTION_OBSERVATION,
                                           history_source_indices, history_steps, is_locomotion_observation_size,
                                           locomotion_observation)
from tests.test_gait_clock import _assert_batched_matches_serial

STEPS = 3


def _flat_config(**changes) -> LocomotionConfig:
    base = LocomotionConfig()
    return dataclasses.replace(base, terrain=dataclasses.replace(base.terrain, flat=True), **changes)


def test_history_layout_appends_the_legs_gravity_and_angular_velocity_per_step():
    assert HISTORY_STEP_SIZE == 2 * layout.NUM_LEG_JOINTS + 3 + 3 == 30
    with_history = locomotion_observation(False, STEPS)
    assert with_history.size == 77 + 3 * 30 and with_history.names[-1] == "proprio_history"
    assert with_history.components[:-1] == LOCOMOTION_OBSERVATION.components  # every index range before it holds
    assert locomotion_observation(False, 0) is LOCOMOTION_OBSERVATION and locomotion_observation(False, 2) is \
        locomotion_observation(False, 2)
    assert locomotion_observation(True, 2).components[:-1] == LOCOMOTION_CLOCK_OBSERVATION.components
    assert history_steps(with_history) == STEPS and history_steps(LOCOMOTION_OBSERVATION) == 0
    # Leg joints 0:12 of joint_pos (0:20) and of joint_vel (20:40), gravity 40:43, angular velocity 43:46.
    np.testing.assert_array_equal(history_source_indices(with_history),
                                  np.r_[0:12, 20:32, 40:43, 43:46])
    assert [size for size in range(75, 200) if is_locomotion_observation_size(size)] == [77, 79, 107, 109, 137, 139,
                                                                                      167, 169, 197, 199]
    assert not is_locomotion_observation_size(True) and not is_locomotion_observation_size("77")
    locomotion_observation(False, 1)  # cached: a bool or float of the same value must still be refused
    for bad in (-1, 1.5, True, 1.0):
        with pytest.raises(ValueError, match=rf"observation_history={bad!r} must be an integer >= 0"):
            locomotion_observation(False, bad)
    with pytest.raises(ValueError, match=r"observation_history=-2 must be an integer >= 0"):
        LocomotionConfig(observation_history=-2)


def test_history_holds_the_previous_observations_and_leaves_the_rest_as_without_it():
    """On real physics, observation noise and domain randomization on: each observation ends with the previous
    STEPS observations' leg joints, gravity and angular velocity (oldest first; the first observation of an episode
    stands for the steps before it), and its first 77 entries are bit for bit those of the same env without a history,
    noise included."""
    config = _flat_config(observation_history=STEPS, episode_length=0.1)  # 6 steps: episodes end inside the rollout
    env = make_locomotion_env(2, terrain="flat", config=config, seed=3, render_meshes=False)
    plain = make_locomotion_env(2, terrain="flat", config=dataclasses.replace(config, observation_history=0), seed=3,
                                render_meshes=False)
    assert env.observation_spec["observation"].shape == (2, 167)
    zero = lambda td: td.set("action", torch.zeros(2, layout.NUM_ACTIONS))  # noqa: E731
    rollout = env.rollout(14, policy=zero, break_when_any_done=False)
    reference = plain.rollout(14, policy=zero, break_when_any_done=False)
    assert torch.equal(rollout["observation"][..., :77], reference["observation"])
    assert torch.equal(rollout["next", "observation"][..., :77], reference["next", "observation"])
    observed = rollout["observation"].double()  # (envs, steps, 167): what the policy acted on
    done = rollout["next", "done"].squeeze(-1)
    assert done.sum() >= 2  # each env started a new episode at least once
    sources = torch.as_tensor(history_source_indices(config.observation_layout))
    history = observed[..., 77:].reshape(2, 14, STEPS, 30)
    for env_index in range(2):
        start = 0  # the episode's first step
        for t in range(14):
            if t > 0 and done[env_index, t - 1]:
                start = t
            expected = torch.stack([observed[env_index, max(t - back, start), sources] for back in range(STEPS, 0, -1)])
            torch.testing.assert_close(history[env_index, t], expected, rtol=0, atol=1e-6)
    env.close()
    plain.close()


def test_an_observation_evaluated_twice_in_a_step_shifts_the_history_once():
    history = ProprioHistory(locomotion_observation(False, 2))
    first, again, second, third = (np.full(30, value) for value in (1.0, 1.5, 2.0, 3.0))
    history.observe(first, 0)
    np.testing.assert_array_equal(history.observe(again, 0), np.tile(again, 2))  # re-padded with the newer one
    np.testing.assert_array_equal(history.observe(second, 1), np.tile(again, 2))
    np.testing.assert_array_equal(history.observe(second, 1), np.tile(again, 2))
    np.testing.assert_array_equal(history.observe(third, 2), np.concatenate([again, second]))
    history.clear()
    np.testing.assert_array_equal(history.observe(third, 0), np.tile(third, 2))


def test_the_gait_clock_and_the_history_together():
    config = _flat_config(observation_history=1, gait_clock=GaitClockConfig(2.0, 0.5))
    env = make_locomotion_env(1, terrain="flat", config=config, seed=0, render_meshes=False)
    observation = env.reset()["observation"].reshape(-1).double()
    assert observation.shape == (79 + 30,)
    sources = torch.as_tensor(history_source_indices(config.observation_layout))
    torch.testing.assert_close(observation[79:], observation[sources], rtol=0, atol=1e-6)
    env.close()


def test_batched_history_env_matches_per_env_composer_steps():
    """The batched step hooks fill the history bit for bit as the single-env ones, across episode resets."""
    _assert_batched_matches_serial(LocomotionConfig(observation_history=3), steps=80)

"""The composer -> TorchRL adapter: specs, batching, seeding, agreement with the raw composer env."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dm_control import composer
from torchrl.envs.utils import check_env_specs

from pamp.envs import ComposerWrapper, make_locomotion_env, nest_by_separator, wrap_composer_task
from pamp.robots import layout
from pamp.tasks.base import RobotTask
from pamp.tasks.locomotion import LocomotionConfig, LocomotionTask


def _flat_config() -> LocomotionConfig:
    import dataclasses

    base = LocomotionConfig()
    return dataclasses.replace(base, terrain=dataclasses.replace(base.terrain, flat=True))


def test_nest_by_separator():
    nested = nest_by_separator({"robot/joint_pos": 1, "robot/joint_vel": 2, "observation": 3})
    assert nested == {"robot": {"joint_pos": 1, "joint_vel": 2}, "observation": 3}
    with pytest.raises(ValueError, match="collides"):
        nest_by_separator({"a": 1, "a/b": 2})


def test_wrapper_refuses_non_composer_env():
    with pytest.raises(TypeError, match="composer.Environment"):
        ComposerWrapper(env=object())


def test_check_env_specs_single_and_batched():
    single = make_locomotion_env(1, terrain="flat", seed=0)
    check_env_specs(single)
    batched = make_locomotion_env(2, terrain="flat", seed=0)
    check_env_specs(batched)
    td = batched.rollout(3)
    assert td.batch_size == torch.Size([2, 3])
    assert td["next", "observation"].shape == (2, 3, 77)
    assert td["next", "observation"].dtype == torch.float32
    assert td["next", "robot", "joint_pos"].shape == (2, 3, layout.NUM_JOINTS)


def test_same_seed_same_rollout_other_seed_differs():
    actions = torch.rand(20, layout.NUM_ACTIONS) * 2 - 1

    def run(seed: int) -> torch.Tensor:
        env = make_locomotion_env(1, terrain="flat", seed=seed)
        td = env.reset()
        observations = [td["observation"]]
        for action in actions:
            td = env.step(td.set("action", action))["next"]
            observations.append(td["observation"])
        return torch.stack(observations)

    first, again, other = run(3), run(3), run(4)
    torch.testing.assert_close(first, again, rtol=0, atol=0)
    assert not torch.allclose(first, other)


def test_torchrl_env_matches_composer_env():
    seed = 11

    def composer_env(**kwargs) -> composer.Environment:
        return composer.Environment(
            LocomotionTask(_flat_config()), time_limit=20.0, strip_singleton_obs_buffer_dim=True, **kwargs
        )

    raw = composer_env(random_state=np.random.RandomState(seed))
    wrapped = ComposerWrapper(composer_env())
    wrapped.set_seed(seed)
    raw_ts = raw.reset()
    td = wrapped.reset()
    np.testing.assert_array_equal(td["observation"].numpy(), raw_ts.observation["observation"])
    np.testing.assert_array_equal(td["robot", "joint_pos"].numpy(), raw_ts.observation["robot/joint_pos"])
    rng = np.random.default_rng(0)
    for _ in range(10):
        action = rng.uniform(-1, 1, size=layout.NUM_ACTIONS)
        raw_ts = raw.step(action)
        td = wrapped.step(td.set("action", torch.as_tensor(action)))["next"]
        np.testing.assert_array_equal(td["observation"].numpy(), raw_ts.observation["observation"])
        np.testing.assert_allclose(td["reward"].item(), raw_ts.reward)
        for name in ("track_lin_vel", "torque"):
            np.testing.assert_array_equal(td["reward_terms", name].numpy(), raw_ts.observation[f"reward_terms/{name}"])


def test_base_task_wraps_and_rolls_out():
    env = wrap_composer_task(RobotTask(), time_limit=1.0)
    check_env_specs(env)
    td = env.rollout(100)  # 1 s time limit at 60 Hz: truncated, not terminated
    assert td.shape[0] == 60
    assert bool(td["next", "truncated"][-1]) and not bool(td["next", "terminated"][-1])

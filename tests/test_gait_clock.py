"""The gait clock: its contact schedule, its observation, its reward term, and warm starts onto it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from dm_control import composer
from tensordict import TensorDict

from pamp.envs import make_locomotion_env
from pamp.robots import layout
from pamp.tasks import rewards
from pamp.tasks.commands import LocomotionCommand
from pamp.tasks.geometry import quat_from_euler, yaw_from_rotation
from pamp.tasks.locomotion import LOCOMOTION_REWARD_WEIGHTS, GaitClockConfig, LocomotionConfig, LocomotionTask
from pamp.tasks.observation_layout import LOCOMOTION_CLOCK_OBSERVATION, LOCOMOTION_OBSERVATION, locomotion_observation
from pamp.tasks.randomization import RandomizationConfig
from recipes._common import (
    DeterministicPolicy,
    bounded_action_spec,
    checkpoint_gait_clock,
    checkpoint_observation_layout,
    extend_observation_inputs,
    gait_clock_config,
    load_config,
    make_ppo_models,
)
from recipes.train_reference import DEFAULT_CONFIG, ReferenceTrainConfig

CLOCK = GaitClockConfig(frequency=2.0, duty_factor=0.5)


def _flat_config(**changes) -> LocomotionConfig:
    base = LocomotionConfig()
    return dataclasses.replace(base, terrain=dataclasses.replace(base.terrain, flat=True), **changes)


# ------------------------------------------------------------------------------------ the schedule


def test_trot_schedule_puts_the_diagonal_pairs_down_half_a_cycle_apart():
    # Feet FL, FR, RL, RR. Mid-stance of FL and RR at phase 0.25, of FR and RL at 0.75.
    np.testing.assert_allclose(rewards.scheduled_foot_contact(np.array(0.25), 0.5), [1, 0, 0, 1], atol=1e-2)
    np.testing.assert_allclose(rewards.scheduled_foot_contact(np.array(0.75), 0.5), [0, 1, 1, 0], atol=1e-2)
    phases = np.linspace(0.0, 1.0, 1000, endpoint=False)
    schedule = rewards.scheduled_foot_contact(phases, 0.5)
    assert schedule.shape == (1000, 4) and schedule.min() >= 0.0 and schedule.max() <= 1.0 + 1e-12
    np.testing.assert_allclose(schedule.mean(0), 0.5, atol=1e-3)  # each foot stands half the cycle
    np.testing.assert_allclose(schedule[:, 0], schedule[:, 3])  # diagonal pairs together
    np.testing.assert_allclose(schedule[:, 1], schedule[:, 2])
    np.testing.assert_allclose(schedule[:, 0] + schedule[:, 1], 1.0, atol=1e-5)  # ... and in antiphase
    # Smooth across the wrap: the step from phase 0.999 to 0 is no larger than any other step.
    steps = np.abs(np.diff(np.concatenate([schedule, schedule[:1]]), axis=0))
    assert steps[-1].max() <= steps.max() and steps.max() < 0.05
    # A longer duty factor stands longer, and stays periodic across the wrap (a stance that spans it).
    for duty in (0.7, 0.9):
        long = rewards.scheduled_foot_contact(phases, duty)
        np.testing.assert_allclose(long.mean(0), duty, atol=1e-3)
        wrap = np.abs(rewards.scheduled_foot_contact(np.array([0.0]), duty)
                      - rewards.scheduled_foot_contact(np.array([1.0 - 1e-9]), duty))
        assert wrap.max() < 1e-6, duty


def test_schedule_mismatch_of_a_trot_a_pace_and_standing():
    phases = np.linspace(0.0, 1.0, 200, endpoint=False)
    schedule = rewards.scheduled_foot_contact(phases, 0.5)
    weight = 80.0  # N per foot in stance

    def forces(in_contact):
        return weight * np.asarray(in_contact, dtype=float)

    trot = forces(schedule > 0.5)
    pace = forces(np.stack([schedule[:, 0] > 0.5, schedule[:, 0] <= 0.5] * 2, axis=-1)[:, [0, 1, 0, 1]])
    standing = forces(np.ones_like(schedule))
    trot_mismatch = rewards.gait_schedule_mismatch(schedule, trot).mean()
    pace_mismatch = rewards.gait_schedule_mismatch(schedule, pace).mean()
    standing_mismatch = rewards.gait_schedule_mismatch(schedule, standing).mean()
    # Only the smoothed edges: |logistic - step| integrates to 2 ln2 width per edge, two edges per cycle.
    assert trot_mismatch == pytest.approx(4 * np.log(2) * rewards.GAIT_SCHEDULE_SMOOTHING, abs=0.01)
    assert pace_mismatch == pytest.approx(0.5, abs=0.02)  # one foot of each diagonal pair out of step
    assert standing_mismatch == pytest.approx(0.5, abs=0.02)
    # One foot, hand-computed: scheduled 1, force 10 N -> soft contact 1 - exp(-1).
    assert rewards.gait_schedule_mismatch(np.array([1.0, 0, 0, 0]), np.array([10.0, 0, 0, 0])) == \
        pytest.approx(np.exp(-1.0) / 4)


@pytest.mark.parametrize("bad", [{"frequency": 0.0}, {"frequency": -1.0}, {"frequency": True},
                                 {"duty_factor": 1.0}, {"duty_factor": 0.0}])
def test_bad_gait_clock_settings_are_named(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        GaitClockConfig(**bad)


def test_task_gait_clock_settings_map_to_the_config():
    assert gait_clock_config(0.0, 0.5) is None
    assert gait_clock_config(2.5, 0.6) == GaitClockConfig(2.5, 0.6)
    with pytest.raises(ValueError, match=r"task\.gait_clock_frequency=-2"):
        gait_clock_config(-2, 0.5)
    with pytest.raises(ValueError, match="duty_factor=1.5"):
        gait_clock_config(2.0, 1.5)
    with pytest.raises(ValueError, match="duty_factor=1.5"):  # a typo also without a clock
        gait_clock_config(0.0, 1.5)
    weights = {**LOCOMOTION_REWARD_WEIGHTS, "gait_schedule": -40.0}
    with pytest.raises(ValueError, match=r"reward_weights\['gait_schedule'\]=-40\.0 needs a gait clock"):
        LocomotionConfig(reward_weights=weights)
    assert checkpoint_gait_clock({"config": {"task": {}}}) is None  # written before the clock existed
    meta = {"config": {"task": {"gait_clock_frequency": 2.0, "gait_duty_factor": 0.5}}, "observation_size": 79}
    assert checkpoint_gait_clock(meta) == CLOCK
    assert checkpoint_observation_layout(meta, source="m") is LOCOMOTION_CLOCK_OBSERVATION
    with pytest.raises(ValueError, match=r"checkpoint m: meta.observation_size=77.*79 entries"):
        checkpoint_observation_layout({**meta, "observation_size": 77}, source="m")


# ------------------------------------------------------------------------------------ the task


def test_clock_observation_advances_the_phase_by_frequency_times_dt():
    config = _flat_config(gait_clock=CLOCK, observation_noise=False, randomization=RandomizationConfig(enabled=False))
    assert config.observation_layout is LOCOMOTION_CLOCK_OBSERVATION and locomotion_observation(False).size == 77
    env = make_locomotion_env(2, terrain="flat", config=config, seed=3, render_meshes=False)
    assert env.observation_spec["observation"].shape == (2, 79)
    rollout = env.rollout(20)
    clock = rollout["next", "observation"][..., LOCOMOTION_CLOCK_OBSERVATION.slice("gait_clock")].double()
    angle = torch.atan2(clock[..., 0], clock[..., 1])
    step = torch.remainder(angle.diff(dim=1), 2 * np.pi)
    torch.testing.assert_close(step, torch.full_like(step, 2 * np.pi * CLOCK.frequency / 60.0), atol=1e-5, rtol=0)
    assert not torch.allclose(angle[0, 0], angle[1, 0])  # each episode starts at its own random phase
    # The paper's 77 entries are where they were.
    without = make_locomotion_env(1, terrain="flat", config=dataclasses.replace(config, gait_clock=None), seed=3,
                                  render_meshes=False)
    assert without.observation_spec["observation"].shape[-1] == 77
    env.close()
    without.close()


def test_gait_schedule_term_is_the_mismatch_on_real_physics_and_zero_without_a_clock():
    weights = {**LOCOMOTION_REWARD_WEIGHTS, "gait_schedule": -40.0}
    config = _flat_config(gait_clock=CLOCK, reward_weights=weights, observation_noise=False,
                          randomization=RandomizationConfig(enabled=False))
    task = LocomotionTask(config)
    env = composer.Environment(task, time_limit=5.0, strip_singleton_obs_buffer_dim=True,
                               random_state=np.random.RandomState(0))
    env.reset()
    walk = LocomotionCommand(lin_vel=np.array([0.5, 0.0]), heading=0.0, ee_pos=np.array([0.4, 0.0, 0.2]),
                             ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0))
    task.set_command(walk)
    for _ in range(30):
        env.step(layout.default_action())
        forces = task.robot.read_batch([task.robot], [env.physics]).foot_force[0]
        expected = rewards.gait_schedule_mismatch(rewards.scheduled_foot_contact(np.array(task._gait_phase), 0.5), forces)
        assert task._terms["gait_schedule"] == pytest.approx(float(expected), rel=1e-12)
    # Standing on four feet against a trot schedule: half the feet are out of step.
    assert task._terms["gait_schedule"] == pytest.approx(0.5, abs=0.1)
    # A stand command (no speed, the heading reached) schedules all four feet down: standing follows it.
    yaw = float(yaw_from_rotation(task.robot.base_rotation(env.physics)))
    task.set_command(dataclasses.replace(walk, lin_vel=np.zeros(2), heading=yaw))
    for _ in range(5):
        env.step(layout.default_action())
    assert task._terms["gait_schedule"] < 0.01
    # Without a clock the term is 0 (and the weight stays 0 in every config that has none).
    plain = composer.Environment(LocomotionTask(_flat_config()), time_limit=1.0, random_state=np.random.RandomState(0))
    plain.reset()
    plain.step(layout.default_action())
    assert plain.task._terms["gait_schedule"] == 0.0


def _assert_batched_matches_serial(config: LocomotionConfig, steps: int) -> None:
    """Two rough-mix envs of ``config`` (1 s episodes) under random actions: the batched hooks, and the batched
    observations of the resets, give the serial env's bits."""
    from tests.test_batched_env import _actions, _assert_identical, _rollout, _rollout_batched_hooks, _serial_env

    config = dataclasses.replace(config, episode_length=1.0)
    actions = _actions(steps, 2)
    reference = _rollout(_serial_env(lambda i: LocomotionTask(config, env_index=i, num_envs=2), 2, 1.0), actions)
    env = make_locomotion_env(2, config=config, seed=5)
    _assert_identical(reference, _rollout_batched_hooks(LocomotionTask, env, actions, batched_resets=True))
    env.close()


def test_batched_clock_env_matches_per_env_composer_steps():
    """The batched step hooks advance the clock and score the schedule bit for bit as the single-env ones."""
    weights = {**LOCOMOTION_REWARD_WEIGHTS, "gait_schedule": -40.0}
    _assert_batched_matches_serial(LocomotionConfig(gait_clock=CLOCK, reward_weights=weights), steps=80)


# ------------------------------------------------------------------------------------ warm starts


def test_extended_networks_act_and_value_as_before_on_the_old_inputs():
    spec = bounded_action_spec([-1.0] * layout.NUM_ACTIONS, [1.0] * layout.NUM_ACTIONS)
    model_config = load_config(DEFAULT_CONFIG, ReferenceTrainConfig).model
    torch.manual_seed(0)
    source = make_ppo_models(model_config, 77, spec)
    source.normalizer.update(torch.randn(500, 77) * 3 + 1)
    target = make_ppo_models(model_config, 79, spec)
    for name in ("actor", "critic"):
        state = extend_observation_inputs(getattr(source, name).state_dict(), LOCOMOTION_OBSERVATION,
                                          LOCOMOTION_CLOCK_OBSERVATION)
        getattr(target, name).load_state_dict(state)
    torch.testing.assert_close(target.normalizer.var[77:], torch.full((2,), 0.5, dtype=torch.float64))
    observation = torch.randn(6, 77)
    clocked = torch.cat([observation, torch.randn(6, 2)], dim=-1)
    old = DeterministicPolicy(source.actor)(TensorDict(observation=observation, batch_size=[6]))
    new = DeterministicPolicy(target.actor)(TensorDict(observation=clocked, batch_size=[6]))
    torch.testing.assert_close(new["action"], old["action"], rtol=0, atol=1e-6)  # zero columns change the sum order
    torch.testing.assert_close(target.critic(TensorDict(observation=clocked, batch_size=[6]))["state_value"],
                               source.critic(TensorDict(observation=observation, batch_size=[6]))["state_value"],
                               rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="does not extend"):
        extend_observation_inputs(target.actor.state_dict(), LOCOMOTION_CLOCK_OBSERVATION, LOCOMOTION_OBSERVATION)


# ------------------------------------------------------------------------------------ the swing-lift scaffold


def _walk_commanded_env(swing_lift: float) -> composer.Environment:
    """A flat, noise-free single env with a clock lifting by ``swing_lift``, reset and commanded to walk at 0.5 m/s."""
    config = _flat_config(gait_clock=dataclasses.replace(CLOCK, swing_lift=swing_lift), observation_noise=False,
                          randomization=RandomizationConfig(enabled=False))
    env = composer.Environment(LocomotionTask(config), time_limit=5.0, strip_singleton_obs_buffer_dim=True,
                               random_state=np.random.RandomState(0))
    env.reset()
    env.task.set_command(LocomotionCommand(lin_vel=np.array([0.5, 0.0]), heading=0.0, ee_pos=np.array([0.4, 0.0, 0.2]),
                                           ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0)))
    return env


def test_swing_lift_bends_the_scheduled_swing_calves_on_real_physics():
    lift = 0.3
    env = _walk_commanded_env(lift)
    task: LocomotionTask = env.task
    action = layout.default_action()
    plain = layout.action_to_joint_targets(action)
    actuators = task.robot._indices(env.physics).actuators
    env.step(action)  # the first step of an episode lifts nothing (no schedule yet)
    np.testing.assert_allclose(env.physics.data.ctrl[actuators], plain)
    for _ in range(10):
        swing = 1.0 - task._scheduled_contact.copy()
        env.step(action)
        ctrl = env.physics.data.ctrl[actuators]
        np.testing.assert_allclose(ctrl[list(layout.CALF_ACTUATORS)], plain[list(layout.CALF_ACTUATORS)] - lift * swing)
        others = np.setdiff1d(np.arange(layout.NUM_ACTIONS), layout.CALF_ACTUATORS)
        np.testing.assert_allclose(ctrl[others], plain[others])
    # Annealed to 0 (the recipe's set_swing_lift): the plain targets again.
    LocomotionTask.set_swing_lift([task], 0.0)
    env.step(action)
    np.testing.assert_allclose(env.physics.data.ctrl[actuators], plain)
    with pytest.raises(ValueError, match="no gait clock"):
        LocomotionTask.set_swing_lift([LocomotionTask(_flat_config())], 0.2)
    with pytest.raises(ValueError, match=r"target_offsets have shape \(4,\), expected \(19,\)"):
        task.robot.apply_action(env.physics, action, target_offsets=np.zeros(4))
    with pytest.raises(ValueError, match=r"swing_lift=1\.5 must be a number of rad in \[0, 1\]"):
        GaitClockConfig(swing_lift=1.5)


def test_batched_swing_lift_matches_per_env_composer_steps():
    _assert_batched_matches_serial(LocomotionConfig(gait_clock=dataclasses.replace(CLOCK, swing_lift=0.3)), steps=60)


def test_swing_lift_unloads_the_scheduled_swing_feet():
    """On real physics: with the lift, the feet the schedule swings carry less of the weight than without it."""
    def swing_foot_force(lift: float) -> float:
        env = _walk_commanded_env(lift)
        task: LocomotionTask = env.task
        loads = []
        for step in range(60):  # one second: two gait cycles
            env.step(layout.default_action())
            if step >= 15:
                forces = task.robot.read_batch([task.robot], [env.physics]).foot_force[0]
                swing = 1.0 - task._scheduled_contact
                loads.append(np.sum(forces * swing) / max(np.sum(swing), 1e-9))
        return float(np.mean(loads))

    lifted, plain = swing_foot_force(0.35), swing_foot_force(0.0)
    assert lifted < 0.7 * plain, (lifted, plain)


# ------------------------------------------------------------------------------------------ the arm scaffold


def _standing_commanded_env(arm_ik_share: float, ee_pos) -> composer.Environment:
    """A flat, noise-free single env with the arm scaffold at ``arm_ik_share``, told to stand and reach ``ee_pos``."""
    config = _flat_config(arm_ik_share=arm_ik_share, observation_noise=False, randomization=RandomizationConfig(enabled=False))
    env = composer.Environment(LocomotionTask(config), time_limit=5.0, strip_singleton_obs_buffer_dim=True,
                               random_state=np.random.RandomState(0))
    env.reset()
    env.task.set_command(LocomotionCommand(lin_vel=np.zeros(2), heading=0.0, ee_pos=np.asarray(ee_pos, dtype=float),
                                           ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0)))
    return env


def test_arm_ik_share_moves_the_arm_targets_towards_the_commanded_reach_on_real_physics():
    target = np.array([0.35, 0.25, 0.3])
    action = layout.default_action()
    plain = layout.action_to_joint_targets(action)
    arm = list(layout.ARM_ACTUATORS)
    reached = {}
    for share in (0.0, 0.5, 1.0):
        env = _standing_commanded_env(share, target)
        task: LocomotionTask = env.task
        actuators = task.robot._indices(env.physics).actuators
        for _ in range(90):  # 1.5 s of standing with the default action
            env.step(action)
        ctrl = env.physics.data.ctrl[actuators].copy()
        others = np.setdiff1d(np.arange(layout.NUM_ACTIONS), arm)
        np.testing.assert_allclose(ctrl[others], plain[others])  # legs and gripper: the action's own targets
        if share == 0.0:
            np.testing.assert_allclose(ctrl, plain)  # the paper's MDP: no offsets at all
        else:
            solution = task._arm_ik_solution(env.physics)
            np.testing.assert_allclose(ctrl[arm], (1.0 - share) * plain[arm] + share * solution)
            # A blend of the policy's arm targets and the IK's, whatever the policy's arm does.
            other = action.copy()
            other[arm] = np.linspace(-0.8, 0.8, len(arm))
            env.step(other)
            np.testing.assert_allclose(env.physics.data.ctrl[actuators][arm],
                                       (1.0 - share) * layout.action_to_joint_targets(other)[arm] + share * solution)
            env.step(action)
        reached[share] = np.linalg.norm(task.robot.ee_pose_in_base(env.physics)[0] - target)
    # The default pose's tip is ~0.29 m from the target; the full share, whose targets include the PD's gravity sag
    # (ArmIK.holding_targets; 1.8 cm at this target without), brings it within a few mm, half the share in between.
    assert reached[0.0] > 0.2 and reached[1.0] < 0.005 and reached[1.0] < reached[0.5] < reached[0.0]
    # Annealed to 0 (the recipe's set_arm_ik_share): the plain targets again.
    LocomotionTask.set_arm_ik_share([task], 0.0)
    env.step(action)
    np.testing.assert_allclose(env.physics.data.ctrl[task.robot._indices(env.physics).actuators], plain)
    with pytest.raises(ValueError, match=r"arm_ik_share=-0\.1 must be a number in \[0, 1\]"):
        LocomotionConfig(arm_ik_share=-0.1)
    # A bad action meets the robot's own message, not a broadcast error inside the blend.
    LocomotionTask.set_arm_ik_share([task], 0.5)
    with pytest.raises(ValueError, match=r"actions have shape \(1, 18\), expected \(1, 19\)"):
        env.step(action[:18])
    with pytest.raises(ValueError, match=r"action of env 0 has non-finite entries at indices \[13\]"):  # the check now runs before the blend
        env.step(np.where(np.arange(layout.NUM_ACTIONS) == 13, np.nan, action))


def test_batched_arm_ik_share_matches_per_env_composer_steps():
    _assert_batched_matches_serial(LocomotionConfig(arm_ik_share=0.7), steps=60)


def test_arm_ik_observation_reports_the_actions_that_reach_the_command():
    """("commands", "arm_ik_action") drives the arm to the EE command when used as the policy's arm actions."""
    target = np.array([0.35, 0.25, 0.3])
    config = _flat_config(arm_ik_observation=True, observation_noise=False, randomization=RandomizationConfig(enabled=False))
    env = composer.Environment(LocomotionTask(config), time_limit=5.0, strip_singleton_obs_buffer_dim=True,
                               random_state=np.random.RandomState(0))
    env.reset()
    task: LocomotionTask = env.task
    task.set_command(LocomotionCommand(lin_vel=np.zeros(2), heading=0.0, ee_pos=target,
                                       ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0)))
    action = layout.default_action()
    arm = list(layout.ARM_ACTUATORS)
    for _ in range(90):  # 1.5 s standing, the arm driven by the reported actions (the scaffold stays off)
        timestep = env.step(action)
        action[arm] = timestep.observation["commands/arm_ik_action"]
    reported = timestep.observation["commands/arm_ik_action"]
    assert reported.shape == (len(arm),) and np.all(np.abs(reported) <= 1.0)
    np.testing.assert_allclose(layout.action_to_joint_targets(action)[arm], task._arm_ik_solution(env.physics))
    assert np.linalg.norm(task.robot.ee_pose_in_base(env.physics)[0] - target) < 0.03
    assert "commands/arm_ik_action" not in composer.Environment(
        LocomotionTask(_flat_config()), time_limit=1.0).observation_spec()  # off by default
    with pytest.raises(TypeError, match="arm_ik_observation=1 must be a bool"):
        LocomotionConfig(arm_ik_observation=1)


def test_batched_arm_ik_observation_matches_per_env_composer_steps():
    _assert_batched_matches_serial(LocomotionConfig(arm_ik_observation=True), steps=60)

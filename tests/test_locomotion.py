"""Stage-1 MDP: reward terms, observation layout and noise, randomization, terminations, standing."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
import torch
from dm_control import composer
from tensordict.nn import TensorDictModule

from pamp.envs import make_locomotion_env, wrap_composer_task
from pamp.robots import layout
from pamp.tasks import rewards
from pamp.tasks.base import ContactPairs, ContactQuestions
from pamp.tasks.commands import CommandConfig, LocomotionCommand, heading_yaw_rate
from pamp.tasks.geometry import quat_from_euler
from pamp.tasks.locomotion import LOCOMOTION_REWARD_WEIGHTS, LocomotionConfig, LocomotionTask
from pamp.tasks.observation_layout import LOCOMOTION_OBSERVATION
from pamp.tasks.randomization import RandomizationConfig, restitution_to_dampratio


def _config(**changes) -> LocomotionConfig:
    base = LocomotionConfig()
    return dataclasses.replace(base, terrain=dataclasses.replace(base.terrain, flat=True), **changes)


def hold_default_pose() -> TensorDictModule:
    """A policy that always sends the default-pose action."""
    default = torch.as_tensor(layout.default_action())
    return TensorDictModule(
        lambda obs: default.to(obs.dtype).expand(*obs.shape[:-1], layout.NUM_ACTIONS),
        in_keys=["observation"], out_keys=["action"],
    )


def _env(config: LocomotionConfig, seed: int = 0) -> composer.Environment:
    return composer.Environment(
        LocomotionTask(config), time_limit=config.episode_length, strip_singleton_obs_buffer_dim=True,
        random_state=np.random.RandomState(seed),
    )


@pytest.fixture(scope="module")
def env():
    return _env(_config())


# ------------------------------------------------------------------------------ reward functions


def test_tracking_terms_hand_computed():
    assert rewards.track_lin_vel([0.5, 0.0], [0.3, 0.1]) == pytest.approx(np.exp(-16 * (0.04 + 0.01)))
    assert rewards.track_yaw_rate(0.4, 0.1) == pytest.approx(np.exp(-4 * 0.09))
    assert rewards.track_heading(0.2) == pytest.approx(np.exp(-16 * 0.04))
    assert rewards.track_ee_pos([0.4, 0.0, 0.2], [0.3, 0.1, 0.25]) == pytest.approx(np.exp(-3 * 0.25))
    q = quat_from_euler(0.0, 0.0, 0.0)
    q_rot = quat_from_euler(0.3, 0.0, 0.0)
    assert rewards.track_ee_ori(q, q_rot) == pytest.approx(np.exp(-0.3))
    assert rewards.track_ee_ori(q, -q) == pytest.approx(1.0)  # q and -q are the same rotation


def test_penalty_terms_hand_computed():
    assert rewards.action_rate([1.0, 0.0], [0.5, 0.5]) == pytest.approx(0.5)
    assert rewards.mechanical_power([2.0, -3.0], [1.0, 2.0]) == pytest.approx(8.0)
    assert rewards.joint_limit([-1.2, 0.0, 1.5], [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]) == pytest.approx(0.04 + 0.25)
    assert rewards.flat_orientation([0.1, 0.2, -0.97]) == pytest.approx(np.exp(-25 * 0.05))
    assert rewards.base_height(0.26) == pytest.approx(np.exp(-100 * 0.0025))
    assert rewards.posture_deadband([0.5, 1.0, -0.1], 0.5, 0.4) == pytest.approx(0.0 + 0.01 + 0.04)
    assert rewards.foot_contact_force([50.0, 130.0, 90.0, 200.0]) == pytest.approx(30.0 + 100.0)
    assert rewards.stand_still([0.1, -0.2], 0.05) == pytest.approx(0.3)
    assert rewards.stand_still([0.1, -0.2], 0.5) == 0.0
    assert rewards.gripper_closure(0.0) == 1.0
    assert rewards.weighted_sum({"a": 2.0, "b": 1.0}, {"a": 3.0, "b": -1.0}, dt=0.5) == pytest.approx(2.5)
    with pytest.raises(KeyError, match="missing_term"):
        rewards.weighted_sum({"a": 1.0}, {"missing_term": 1.0}, dt=1.0)

    assert rewards.stand_still([0.1, -0.2], rewards.STILL_COMMAND_SPEED) == 0.0  # the threshold itself is walking

    # Overshoot along the command only: 0.6 m/s along a 0.5 m/s command, sideways speed ignored; undershoot is 0.
    assert rewards.lin_vel_overshoot([0.3, 0.4], [0.36 + 0.8, 0.48 - 0.6], 0.5) == pytest.approx(0.1)
    np.testing.assert_allclose(
        rewards.lin_vel_overshoot(np.array([[0.5, 0.0], [0.5, 0.0], [0.05, 0.0], [0.0, 0.0]]),
                                  np.array([[0.3, 0.2], [0.7, -0.3], [0.5, 0.0], [0.4, 0.0]]),
                                  np.array([0.5, 0.5, 0.05, 0.0])),
        [0.0, 0.2, 0.0, 0.0])  # a stand command (below STILL_COMMAND_SPEED, or zero) pays no overshoot


def test_gait_terms_hand_computed():
    # Feet FL, FR, RL, RR; FL lands after 0.4 s in the air, RR after 0.1 s.
    swing, touchdown = np.array([0.4, 0.0, 0.0, 0.1]), np.array([True, False, False, True])
    assert rewards.feet_air_time(swing, touchdown, 0.5, target=0.25) == pytest.approx(0.15 - 0.15)
    assert rewards.feet_air_time(swing[None], touchdown[None], np.array([0.5]), target=0.2)[0] == pytest.approx(0.1)
    assert rewards.feet_air_time(swing, touchdown, 0.05, target=0.25) == 0.0  # a stand command
    trot = np.array([True, False, False, True])  # FL and RR down together
    walk = np.array([True, True, False, True])  # three feet down, RL swinging
    pace = np.array([True, False, True, False])  # the left feet together
    assert rewards.diagonal_contact_mismatch(trot, 0.5) == 0.0
    assert rewards.diagonal_contact_mismatch(walk, 0.5) == 1.0
    assert rewards.diagonal_contact_mismatch(pace, 0.5) == 2.0
    assert rewards.diagonal_contact_mismatch(pace, 0.0) == 0.0
    np.testing.assert_array_equal(rewards.diagonal_contact_mismatch(np.stack([trot, pace]), np.array([0.5, 0.5])),
                                  [0.0, 2.0])
    standing = np.ones(4, dtype=bool)
    assert rewards.diagonal_contact_mismatch(standing, 0.5) == 0.0  # why trot_stance exists
    assert rewards.trot_stance(trot, 0.5) == 1.0 and rewards.trot_stance(~trot, 0.5) == 1.0
    for other in (walk, pace, standing, ~standing):
        assert rewards.trot_stance(other, 0.5) == 0.0
    assert rewards.trot_stance(trot, 0.0) == 0.0


def test_gait_clock_times_a_drop_on_real_physics():
    """Dropped from 0.35 m above its spawn height, each foot's touchdown reports its time in the air."""
    config = _config(randomization=RandomizationConfig(enabled=False), observation_noise=False)
    env = _env(config)
    env.reset()
    task: LocomotionTask = env.task
    task.set_command(LocomotionCommand(lin_vel=np.array([0.5, 0.0]), heading=0.0, ee_pos=np.array([0.4, 0.0, 0.2]),
                                       ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0)))
    position = task.robot.base_position(env.physics) + np.array([0.0, 0.0, 0.35])
    task.robot.set_pose(env.physics, position=position, quaternion=[1.0, 0.0, 0.0, 0.0])
    dt = task.control_timestep
    steps_in_air = np.zeros(4, dtype=int)
    landed = np.zeros(4, dtype=bool)
    touchdowns = []  # (the step's feet-air-time term, the sum over the landing feet of their time in the air - target)
    for _ in range(60):
        env.step(layout.default_action())
        forces = task.robot.read_batch([task.robot], [env.physics]).foot_force[0]
        in_contact = forces > rewards.FOOT_CONTACT_THRESHOLD
        landing = in_contact & ~landed
        airborne = ~in_contact & ~landed
        if landing.any():
            touchdowns.append((task._terms["feet_air_time"],
                               np.sum((steps_in_air[landing] + 1) * dt - config.feet_air_time_target)))
        np.testing.assert_allclose(task._feet_air_time[airborne], (steps_in_air[airborne] + 1) * dt)
        np.testing.assert_array_equal(task._feet_air_time[landing], 0.0)
        steps_in_air += airborne
        landed |= in_contact
        if landed.all():
            break
    assert landed.all() and steps_in_air.min() >= 12  # ~0.27 s of free fall at 60 Hz
    assert touchdowns and all(term == pytest.approx(expected) for term, expected in touchdowns)
    assert touchdowns[0][0] > 0  # longer in the air than the 0.25 s target


def test_swing_height_shortfall_charges_each_swings_peak_at_touchdown_on_real_physics():
    """Dropped from 0.35 m, each foot's touchdown is charged 1 - the highest its sphere centre was above the ground
    (flat: z) / the target."""
    target = 1.0  # above the drop, so that the term measures the peak instead of saturating
    config = _config(randomization=RandomizationConfig(enabled=False), observation_noise=False,
                     feet_swing_height_target=target)
    env = _env(config)
    env.reset()
    task: LocomotionTask = env.task
    task.set_command(LocomotionCommand(lin_vel=np.array([0.5, 0.0]), heading=0.0, ee_pos=np.array([0.4, 0.0, 0.2]),
                                       ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0)))
    standing = task.robot.read_batch([task.robot], [env.physics]).foot_position[0, :, 2]
    # Spawned with the feet just above the floor: the spheres' centres a radius (2.2 cm) and a little higher.
    assert np.all((standing > 0.022) & (standing < 0.05)), standing
    position = task.robot.base_position(env.physics) + np.array([0.0, 0.0, 0.35])
    task.robot.set_pose(env.physics, position=position, quaternion=[1.0, 0.0, 0.0, 0.0])
    peak, landed, paid = np.zeros(4), np.zeros(4, dtype=bool), []
    for _ in range(60):
        env.step(layout.default_action())
        state = task.robot.read_batch([task.robot], [env.physics])
        in_contact = state.foot_force[0] > rewards.FOOT_CONTACT_THRESHOLD
        peak = np.where(landed, peak, np.maximum(peak, state.foot_position[0, :, 2]))
        landing = in_contact & ~landed
        if landing.any():
            paid.append((task._terms["swing_height_shortfall"], np.sum(1.0 - peak[landing] / target), landing.sum()))
        landed |= in_contact
        if landed.all():
            break
    assert landed.all() and paid
    assert all(term == pytest.approx(expected) for term, expected, _ in paid)
    # Each foot's peak was its height at the start of the fall, ~0.37 m: a shortfall of ~0.63 of the 1 m target.
    assert all(0.55 < expected / feet < 0.7 for _, expected, feet in paid)
    # No shortfall once the target is reached, and none for a stand command.
    assert rewards.swing_height_shortfall(np.array([0.05, 0.3, 0.0, 0.0]), np.array([True, True, False, False]), 0.5,
                                          0.1) == pytest.approx(0.5)
    assert rewards.swing_height_shortfall(np.array([0.05, 0.3, 0.0, 0.0]), np.array([True, True, False, False]), 0.0,
                                          0.1) == 0.0
    with pytest.raises(ValueError, match=r"feet_swing_height_target=0\.0 must be a positive height"):
        _config(feet_swing_height_target=0.0)


def test_task_reward_terms_on_constructed_state(env):
    env.reset()
    task: LocomotionTask = env.task
    command = LocomotionCommand(
        lin_vel=np.array([0.5, 0.0]), heading=0.3, ee_pos=np.array([0.4, 0.0, 0.2]),
        ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0),
    )
    task.set_command(command)
    qpos = layout.DEFAULT_JOINT_POS.copy()
    qpos[list(layout.HIP_INDICES)] = [0.1, -0.1, 0.2, 0.0]
    state = {
        "yaw": 0.1, "heading_error": 0.2, "yaw_rate_cmd": heading_yaw_rate(task.config.commands, 0.3, 0.1),
        "base_lin_vel": np.array([0.3, 0.1, 0.0]), "base_ang_vel": np.array([0.0, 0.0, 0.05]),
        "projected_gravity": np.array([0.0, 0.0, -1.0]), "base_height": 0.31, "qpos": qpos,
        "qvel": np.ones(20), "qacc": np.full(20, 2.0), "torque": np.full(19, 3.0), "actuated_qvel": np.ones(19),
        "foot_forces": np.array([50.0, 60.0, 150.0, 70.0]),
        "ee_pos": np.array([0.3, 0.1, 0.25]), "ee_quat": quat_from_euler(np.pi / 2, 0.0, 0.0),
        # FL and RR land together after 0.3 s in the air; FR is down, RL up: one diagonal pair disagrees
        "feet_in_contact": np.array([True, True, False, True]), "feet_touchdown": np.array([True, False, False, True]),
        "feet_swing_time": np.array([0.3, 0.0, 0.0, 0.3]), "feet_swing_peak": np.array([0.06, 0.0, 0.0, 0.2]),
        "trunk_ground_contact": False, "leg_ground_contact": True,
    }
    terms = task._reward_terms(state, action=np.zeros(19), previous_action=np.full(19, 0.5), dt=1 / 60)
    assert set(terms) == set(LOCOMOTION_REWARD_WEIGHTS)
    assert terms["leg_ground_contact"] == 1.0
    assert terms["track_lin_vel"] == pytest.approx(np.exp(-16 * 0.05))
    assert terms["lin_vel_overshoot"] == 0.0  # 0.3 m/s along a 0.5 m/s command
    assert terms["track_yaw_rate"] == pytest.approx(np.exp(-4 * (0.1 - 0.05) ** 2))  # 0.5 * 0.2 heading error
    assert terms["track_heading"] == pytest.approx(np.exp(-16 * 0.04))
    assert terms["track_ee_pos"] == pytest.approx(np.exp(-3 * 0.25))
    assert terms["track_ee_ori"] == pytest.approx(1.0)
    assert terms["action_rate"] == pytest.approx(19 * 0.25)
    assert terms["torque"] == pytest.approx(19 * 9.0)
    assert terms["joint_acc"] == pytest.approx(20 * 4.0)
    assert terms["joint_vel"] == pytest.approx(20.0)
    assert terms["mechanical_power"] == pytest.approx(19 * 3.0)
    assert terms["hip_deviation"] == pytest.approx(0.01 + 0.01 + 0.04)
    assert terms["flat_orientation"] == pytest.approx(1.0)
    assert terms["base_height"] == pytest.approx(1.0)
    assert terms["foot_contact_force"] == pytest.approx(50.0)
    assert terms["stand_still"] == 0.0  # 0.5 m/s command: walking
    # thigh 0.8 lies inside 0.5 +- 0.4; calf -1.5 lies 0.06 outside -1.86 +- 0.3
    assert terms["thigh_posture"] == pytest.approx(0.0)
    assert terms["calf_posture"] == pytest.approx(4 * 0.06**2)
    assert terms["termination"] == 0.0
    assert terms["feet_air_time"] == pytest.approx(2 * (0.3 - 0.25))
    assert terms["diagonal_contact_mismatch"] == 1.0
    assert terms["trot_stance"] == 0.0  # three feet down
    assert terms["swing_height_shortfall"] == pytest.approx(1.0 - 0.06 / 0.12)  # RR's 0.2 m clears the 0.12 target
    faster = task._reward_terms({**state, "base_lin_vel": np.array([0.7, 0.1, 0.0])}, action=np.zeros(19),
                                previous_action=np.full(19, 0.5), dt=1 / 60)
    assert faster["lin_vel_overshoot"] == pytest.approx(0.2)  # 0.7 m/s along the 0.5 m/s command


def test_tracking_sharpness_is_configurable():
    """A softer lin-vel kernel changes only the tracking terms it names, on the same state."""
    soft = _env(_config(tracking_sharpness={"track_lin_vel": 4.0}))
    soft.reset()
    task: LocomotionTask = soft.task
    task.set_command(LocomotionCommand(lin_vel=np.array([0.5, 0.0]), heading=0.0, ee_pos=np.array([0.4, 0.0, 0.2]),
                                       ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0)))
    state = {
        "yaw": 0.0, "heading_error": 0.2, "yaw_rate_cmd": 0.1, "base_lin_vel": np.array([0.0, 0.0, 0.0]),
        "base_ang_vel": np.zeros(3), "projected_gravity": np.array([0.0, 0.0, -1.0]), "base_height": 0.31,
        "qpos": layout.DEFAULT_JOINT_POS.copy(), "qvel": np.zeros(20), "qacc": np.zeros(20), "torque": np.zeros(19),
        "actuated_qvel": np.zeros(19), "foot_forces": np.zeros(4),
        "ee_pos": np.array([0.4, 0.0, 0.2]), "ee_quat": quat_from_euler(np.pi / 2, 0.0, 0.0),
        "feet_in_contact": np.zeros(4, dtype=bool), "feet_touchdown": np.zeros(4, dtype=bool),
        "feet_swing_time": np.zeros(4), "feet_swing_peak": np.zeros(4), "leg_ground_contact": False,
    }
    terms = task._reward_terms(state, action=np.zeros(19), previous_action=np.zeros(19), dt=1 / 60)
    assert terms["track_lin_vel"] == pytest.approx(np.exp(-4 * 0.25))  # not exp(-16 * 0.25)
    assert terms["track_heading"] == pytest.approx(np.exp(-16 * 0.04))  # the paper's k, untouched
    assert terms["track_yaw_rate"] == pytest.approx(np.exp(-4 * 0.01))


# ---------------------------------------------------------------------------- observation layout


def test_layout_adds_up_to_77():
    ranges = LOCOMOTION_OBSERVATION.ranges()
    assert LOCOMOTION_OBSERVATION.size == 77
    assert ranges["joint_pos"] == (0, 20) and ranges["prev_action"] == (58, 77)
    assert ranges["heading_cmd"] == (49, 51)


def test_known_state_gives_known_observation():
    env = _env(_config(observation_noise=False), seed=1)
    env.reset()
    task: LocomotionTask = env.task
    physics = env.physics
    offsets = np.linspace(-0.05, 0.05, layout.NUM_JOINTS)
    task.robot.set_joint_positions(physics, layout.DEFAULT_JOINT_POS + offsets)
    task.robot.set_pose(physics, position=[0.0, 0.0, 0.4], quaternion=quat_from_euler(0.0, 0.0, 0.7))
    physics.forward()
    command = LocomotionCommand(np.array([0.6, 0.0]), heading=1.0, ee_pos=np.array([0.3, -0.1, 0.2]),
                                ee_quat=quat_from_euler(np.pi / 2, 0.05, 0.0))
    task.set_command(command)
    obs = task._policy_observation(physics)
    sl = LOCOMOTION_OBSERVATION.slice
    np.testing.assert_allclose(obs[sl("joint_pos")], offsets, atol=1e-9)
    np.testing.assert_allclose(obs[sl("projected_gravity")], [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(obs[sl("lin_vel_cmd")], [0.6, 0.0])
    np.testing.assert_allclose(obs[sl("heading_cmd")], [np.sin(0.3), np.cos(0.3)], atol=1e-9)
    np.testing.assert_allclose(obs[sl("yaw_rate_cmd")], [0.5 * 0.3], atol=1e-9)
    np.testing.assert_allclose(obs[sl("ee_pos_cmd")], [0.3, -0.1, 0.2])
    np.testing.assert_allclose(obs[sl("ee_quat_cmd")], command.ee_quat)
    np.testing.assert_allclose(obs[sl("prev_action")], task.previous_action)


def test_observation_noise_draws_are_numpys_uniform_bit_for_bit():
    """noisy_policy_observations draws -1 + 2 * random_sample(n) for uniform(-1, 1, n): the same numbers, so that runs
    started before the change resume with the same noise."""
    env = _env(_config(observation_noise=True), seed=3)
    env.reset()
    task: LocomotionTask = env.task
    physics = env.physics
    parts = task.policy_observation_parts(physics)
    clean = LOCOMOTION_OBSERVATION.assemble(parts)
    state = task._random.get_state()
    observed = task._policy_observation(physics)
    replay = np.random.RandomState()
    replay.set_state(state)
    heading_draw = replay.uniform(-1.0, 1.0)
    vector_draws = replay.uniform(-1.0, 1.0, size=LOCOMOTION_OBSERVATION.size)
    expected = clean + vector_draws * task._noise_scale
    heading = LOCOMOTION_OBSERVATION.slice("heading_cmd")
    angle = np.arctan2(clean[heading][0], clean[heading][1]) + heading_draw * task._heading_noise
    expected[heading] = [np.sin(angle), np.cos(angle)]
    assert np.array_equal(observed, expected)
    assert not np.array_equal(observed, clean)


def test_observation_noise_within_paper_ranges():
    noisy_env = _env(_config(observation_noise=True), seed=2)
    noisy_env.reset()
    task: LocomotionTask = noisy_env.task
    physics = noisy_env.physics
    clean = LOCOMOTION_OBSERVATION.assemble(task.policy_observation_parts(physics))
    bound = LOCOMOTION_OBSERVATION.noise_vector()
    deltas = np.stack([task._policy_observation(physics) - clean for _ in range(200)])
    heading = LOCOMOTION_OBSERVATION.slice("heading_cmd")
    others = np.ones(77, bool)
    others[heading] = False
    assert np.all(np.abs(deltas[:, others]) <= bound[others] + 1e-12)
    # the noise really spans its range (not a silent zero), and the previous action is exact
    assert np.all(np.abs(deltas[:, others]).max(axis=0)[bound[others] > 0] > 0.5 * bound[others][bound[others] > 0])
    np.testing.assert_array_equal(deltas[:, LOCOMOTION_OBSERVATION.slice("prev_action")], 0.0)
    # the heading angle moves by at most its 0.1 rad noise
    angles = np.arctan2(deltas[:, heading][:, 0] + clean[heading][0], deltas[:, heading][:, 1] + clean[heading][1])
    clean_angle = np.arctan2(*clean[heading])
    assert np.all(np.abs(angles - clean_angle) <= 0.1 + 1e-9)


# -------------------------------------------------------------------------------- randomization


def test_randomization_changes_model_within_ranges_every_reset():
    env = _env(_config(), seed=3)
    task: LocomotionTask = env.task
    cfg = task.config.randomization
    draws = []
    for _ in range(3):
        env.reset()
        physics = env.physics
        feet = physics.bind(task.robot.foot_geoms)
        friction = np.array(feet.friction[:, 0])
        actuators = physics.bind(task.robot.actuators)
        kp = np.array(actuators.gainprm[:, 0])
        nominal_kp = np.array([g.kp for g in layout.PD_GAINS])
        assert np.all((friction >= cfg.dynamic_friction[0]) & (friction <= cfg.dynamic_friction[1]))
        assert np.all((kp / nominal_kp >= 0.9 - 1e-9) & (kp / nominal_kp <= 1.1 + 1e-9))
        np.testing.assert_allclose(-actuators.biasprm[:, 1], kp)  # kp is consistent in gain and bias
        trunk_mass = float(physics.bind(task.robot.base_body).mass)
        assert 6.921 * 0.9 - 1e-9 <= trunk_mass <= 6.921 * 1.1 + 1e-9  # Menagerie trunk mass
        force = np.array(physics.bind(task.robot.base_body).xfrc_applied)
        assert np.all(np.abs(force[:3]) <= 10.0) and np.all(np.abs(force[3:]) <= 2.0)
        dampratio = np.array(feet.solref[:, 1])
        assert np.all(dampratio <= 1.0 + 1e-9) and np.all(dampratio >= restitution_to_dampratio(0.2) - 1e-9)
        draws.append((friction[0], kp[0], trunk_mass, force[0]))
    assert len({d[0] for d in draws}) == 3 and len({d[1] for d in draws}) == 3 and len({d[2] for d in draws}) == 3


def test_randomizer_writes_exactly_its_draw_through_the_bindings_view():
    """What apply writes, read back through physics.bind (the path it replaced); every other model array untouched."""
    env = _env(_config(), seed=4)
    task: LocomotionTask = env.task
    physics = env.physics
    randomizer = task._randomizer
    randomizer.apply(physics, np.random.RandomState(0))  # records the nominal values
    before = {name: np.array(getattr(physics.model.ptr, name)) for name in dir(physics.model.ptr)
              if isinstance(getattr(physics.model.ptr, name, None), np.ndarray)}
    xfrc_before = np.array(physics.data.xfrc_applied)
    physics.forward()
    draw = randomizer.apply(physics, np.random.RandomState(7))
    assert physics.is_dirty
    geoms = physics.bind(list(task.robot.foot_geoms) + list(task._terrain.ground_geoms))
    np.testing.assert_array_equal(geoms.friction[:, 0], draw.friction)
    np.testing.assert_array_equal(geoms.solref[:, 1], restitution_to_dampratio(draw.restitution))
    kp0, kd0 = randomizer._nominal_gains
    actuators = physics.bind(task.robot.actuators)
    np.testing.assert_array_equal(actuators.gainprm[:, 0], kp0 * draw.kp_scale)
    np.testing.assert_array_equal(actuators.biasprm[:, 1], -kp0 * draw.kp_scale)
    np.testing.assert_array_equal(actuators.biasprm[:, 2], -kd0 * draw.kd_scale)
    bodies = physics.bind(randomizer._bodies)
    ratio = np.divide(bodies.mass, randomizer._nominal_mass, out=np.ones(len(bodies.mass)),
                      where=randomizer._nominal_mass > 0)
    np.testing.assert_array_equal(bodies.inertia, randomizer._nominal_inertia * ratio[:, None])
    assert not np.array_equal(bodies.inertia, before["body_inertia"][bodies.element_id])
    base = int(physics.bind(task.robot.base_body).element_id)
    np.testing.assert_array_equal(physics.data.xfrc_applied[base], np.r_[draw.base_force, draw.base_torque])
    others = np.arange(len(xfrc_before)) != base
    np.testing.assert_array_equal(physics.data.xfrc_applied[others], xfrc_before[others])
    written = {"geom_friction": geoms.element_id, "geom_solref": geoms.element_id, "body_mass": bodies.element_id,
               "body_inertia": bodies.element_id, "actuator_gainprm": actuators.element_id,
               "actuator_biasprm": actuators.element_id}
    for name, array in before.items():
        now = np.array(getattr(physics.model.ptr, name))
        if name in written:  # nothing outside the written rows moved
            rows = np.ones(len(now), bool)
            rows[written[name]] = False
            now, array = now[rows], array[rows]
        np.testing.assert_array_equal(now, array, err_msg=name)


def test_one_mass_binding_draws_what_one_binding_per_body_draws():
    """The randomizer binds every body's mass at once; dm_control's per-body bindings give the same masses."""
    from dm_control.composer import variation
    from dm_control.composer.variation import distributions, noises

    masses = []
    for binding in ("all bodies", "per body"):
        env = _env(_config(), seed=3)  # not reset: nominal masses
        task: LocomotionTask = env.task
        bodies = task.robot.mjcf_model.find_all("body")
        variator = task._randomizer._mass_variator
        if binding == "per body":
            low, high = task.config.randomization.link_mass_scale
            variator = variation.PhysicsVariator()
            for body in bodies:
                variator.bind_attributes(body, mass=noises.Multiplicative(distributions.Uniform(low, high)))
        nominal = np.array(env.physics.bind(bodies).mass)
        variator.apply_variations(env.physics, np.random.RandomState(11))
        masses.append(np.array(env.physics.bind(bodies).mass))
        assert not np.array_equal(masses[-1][nominal > 0], nominal[nominal > 0])
    assert np.array_equal(masses[0], masses[1])


def test_restitution_mapping():
    assert restitution_to_dampratio(0.0) == pytest.approx(1.0, abs=1e-3)
    zeta = float(restitution_to_dampratio(0.2))
    assert np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2)) == pytest.approx(0.2)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="static_friction"):
        RandomizationConfig(static_friction=(1.2, 0.4))
    with pytest.raises(ValueError, match="link_mass_scale"):
        RandomizationConfig(link_mass_scale=(-0.1, 1.0))
    with pytest.raises(ValueError, match="lin_vel_x"):
        CommandConfig(lin_vel_x=(-0.5, 1.0))
    with pytest.raises(ValueError, match="ee_pos_z"):
        CommandConfig(ee_pos_z=(0.4, 0.15))
    with pytest.raises(ValueError, match="reward_weights"):
        LocomotionConfig(reward_weights={"not_a_term": 1.0})
    with pytest.raises(ValueError, match="track_speed"):
        LocomotionConfig(tracking_sharpness={"track_speed": 4.0})
    with pytest.raises(ValueError, match="track_lin_vel.*-1"):
        LocomotionConfig(tracking_sharpness={"track_lin_vel": -1.0})
    with pytest.raises(ValueError, match="terrain="):
        make_locomotion_env(1, terrain="lava")


# ---------------------------------------------------------------------------------- terminations


_TWO_BOXES = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="resting" pos="0 0 0.1"><freejoint/><geom name="a" type="box" size="0.1 0.1 0.1"/></body>
    <body name="floating" pos="0.5 0 0.5"><geom name="b" type="box" size="0.1 0.1 0.1"/></body>
  </worldbody>
</mujoco>
"""


_TWO_FREE_BOXES = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1"/>
    <body name="first" pos="0 0 0.1"><freejoint/><geom name="a" type="box" size="0.1 0.1 0.1"/></body>
    <body name="second" pos="1 0 0.1"><freejoint/><geom name="b" type="box" size="0.1 0.1 0.1"/></body>
  </worldbody>
</mujoco>
"""


def test_contact_pairs_find_a_pair_in_either_order_and_nothing_else():
    model = mujoco.MjModel.from_xml_string(_TWO_BOXES)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    ids = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("floor", "a", "b")}
    assert data.ncon > 0 and {tuple(pair) for pair in data.contact.geom} == {(ids["floor"], ids["a"])}
    assert ContactPairs.between(model.ngeom, [ids["a"]], [ids["floor"]]).active_in(data)
    assert ContactPairs.between(model.ngeom, [ids["floor"]], [ids["a"]]).active_in(data)
    assert not ContactPairs.between(model.ngeom, [ids["b"]], [ids["floor"]]).active_in(data)
    assert not ContactPairs.between(model.ngeom, [ids["a"]], [ids["b"]]).active_in(data)
    data.qpos[2] = 0.5  # lift the resting box: no contact left
    mujoco.mj_forward(model, data)
    assert data.ncon == 0
    assert not ContactPairs.between(model.ngeom, [ids["a"]], [ids["floor"]]).active_in(data)


def test_contact_questions_answer_each_env_as_its_contact_pairs_do():
    """ContactQuestions.answer_batch gives, per env and question, ContactPairs.active_in, for envs with and without
    contacts, a second table of the same model and envs of another model (other geom count) in one batch; equal
    questions, built apart, share one table."""
    model = mujoco.MjModel.from_xml_string(_TWO_FREE_BOXES)
    ids = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("floor", "a", "b")}
    pairs = [ContactPairs.between(model.ngeom, [ids["a"]], [ids["floor"]]),
             ContactPairs.between(model.ngeom, [ids["b"]], [ids["floor"]]),
             ContactPairs.between(model.ngeom, [ids["a"], ids["b"]], [ids["floor"]])]
    questions = ContactQuestions.of(*pairs)
    rebuilt = [ContactPairs.between(model.ngeom, [ids["a"]], [ids["floor"]]),
               ContactPairs.between(model.ngeom, [ids["b"]], [ids["floor"]]),
               ContactPairs.between(model.ngeom, [ids["b"], ids["a"]], [ids["floor"]])]
    assert ContactQuestions.of(*rebuilt) is questions  # interned by value: each task builds its own pairs
    assert not questions.table.flags.writeable
    swapped = ContactQuestions.of(pairs[1], pairs[0], pairs[2])  # another table: its first two bits trade places
    datas = []
    for a_down, b_down in [(True, False), (False, False), (False, True), (True, True), (True, False)]:
        data = mujoco.MjData(model)
        data.qpos[2] = 0.1 if a_down else 0.5  # box a's height, then box b's (7 entries per free joint)
        data.qpos[9] = 0.1 if b_down else 0.5
        mujoco.mj_forward(model, data)
        datas.append(data)
    # Another model: a collision-free post first (4 geoms, ids shifted by one), box "a" resting on the floor.
    post = '<geom name="post" type="sphere" size="0.05" pos="1 1 1" contype="0" conaffinity="0"/>'
    other = mujoco.MjModel.from_xml_string(_TWO_BOXES.replace("<worldbody>", "<worldbody>" + post))
    assert other.ngeom != model.ngeom
    other_ids = {name: mujoco.mj_name2id(other, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("floor", "a", "b")}
    other_pairs = [ContactPairs.between(other.ngeom, [other_ids["b"]], [other_ids["floor"]]),
                   ContactPairs.between(other.ngeom, [other_ids["a"]], [other_ids["floor"]]),
                   ContactPairs.between(other.ngeom, [other_ids["a"]], [other_ids["b"]])]
    other_data = mujoco.MjData(other)
    mujoco.mj_forward(other, other_data)
    datas.insert(3, other_data)
    per_env = [questions, questions, swapped, ContactQuestions.of(*other_pairs), questions, swapped]
    orders = [pairs, pairs, [pairs[1], pairs[0], pairs[2]], other_pairs, pairs, [pairs[1], pairs[0], pairs[2]]]
    answers = ContactQuestions.answer_batch(datas, per_env)
    assert answers.shape == (6, 3) and answers.dtype == bool
    expected = [[question.active_in(data) for question in order] for data, order in zip(datas, orders)]
    assert expected[3] == [False, True, False]
    assert answers.tolist() == expected
    assert {data.ncon > 0 for data in datas} == {True, False}  # both kinds of env are in the batch
    assert expected[2] == [True, False, True] and expected[1] == [False, False, False]
    with pytest.raises(ValueError, match="one kind only"):
        ContactQuestions.answer_batch(datas[:1] * 2, [questions, ContactQuestions.of(pairs[0])])
    with pytest.raises(ValueError, match="1 to 8 questions"):
        ContactQuestions.of(*(pairs * 3))
    with pytest.raises(ValueError, match="one model only"):
        ContactQuestions.of(pairs[0], ContactPairs.between(model.ngeom + 1, [0], [1]))


def test_fall_terminates_and_timeout_truncates():
    env = wrap_composer_task(LocomotionTask(_config(episode_length=1.0)), time_limit=1.0)
    env.set_seed(0)
    td = env.reset()
    task: LocomotionTask = env.task
    # Upside down, trunk on the ground: terminated on the first step.
    task.robot.set_pose(env.physics, position=[0.0, 0.0, 0.08], quaternion=[0.0, 1.0, 0.0, 0.0])
    env.physics.forward()
    out = env.step(td.set("action", torch.as_tensor(layout.default_action())))["next"]
    assert bool(out["terminated"]) and not bool(out["truncated"])
    assert out["reward_terms", "termination"].item() == 1.0
    # Standing still for the whole (1 s) episode: truncated, not terminated, the feet alone on the ground.
    env.reset()
    td = env.rollout(200, policy=hold_default_pose())
    assert td.shape[0] == 60
    assert bool(td["next", "truncated"][-1]) and not td["next", "terminated"].any()
    assert not td["next", "reward_terms", "leg_ground_contact"].any()


def test_a_leg_on_the_ground_is_the_leg_contact_term_and_does_not_terminate():
    """``leg_ground_contact``: 1 while a hip, thigh or calf touches the ground (here: the trunk 0.2 m up with the legs
    folded under it, kneeling on the shins), without ending the episode; 0 on the feet alone."""
    env = wrap_composer_task(LocomotionTask(_config(randomization=RandomizationConfig(enabled=False))), time_limit=5.0)
    env.set_seed(0)
    td = env.reset()
    task: LocomotionTask = env.task
    folded = layout.DEFAULT_JOINT_POS.copy()
    folded[list(layout.THIGH_INDICES)] = 0.5
    folded[list(layout.CALF_INDICES)] = -2.4
    task.robot.set_joint_positions(env.physics, folded)
    task.robot.set_pose(env.physics, position=[0.0, 0.0, 0.2], quaternion=[1.0, 0.0, 0.0, 0.0])
    env.physics.forward()
    leg_ids = set(env.physics.bind(list(task.robot.leg_geoms)).element_id.tolist())
    ground_ids = set(env.physics.bind(list(task.terrain.ground_geoms)).element_id.tolist())
    touching = [(g1, g2) for g1, g2 in env.physics.data.contact.geom.tolist()
                if (g1 in leg_ids and g2 in ground_ids) or (g2 in leg_ids and g1 in ground_ids)]
    assert touching  # the set-up does put a leg segment on the floor
    action = torch.as_tensor(layout.joint_targets_to_action(folded[list(layout.ACTUATED_INDICES)]))
    out = env.step(td.set("action", action))["next"]
    assert out["reward_terms", "leg_ground_contact"].item() == 1.0
    assert not bool(out["terminated"])
    assert len(task.robot.leg_geoms) == 16  # per leg: hip cylinder, thigh box, two calf cylinders


def test_standing_still_survives_full_episode_with_positive_reward():
    config = _config(
        randomization=RandomizationConfig(enabled=False),
        commands=CommandConfig(zero_velocity_probability=1.0, heading_offset=(0.0, 0.0), resampling_time=(30.0, 30.0)),
    )
    env = wrap_composer_task(LocomotionTask(config), time_limit=config.episode_length)
    env.set_seed(0)
    td = env.rollout(2000, policy=hold_default_pose())
    assert td.shape[0] == 1200  # 20 s at 60 Hz
    assert not td["next", "terminated"].any()
    assert td["next", "reward"].sum() > 0
    terms = td["next", "reward_terms"]
    assert terms["stand_still"].mean() < 1.0  # only the static PD sag under load (~0.05 rad per leg joint)
    assert terms["flat_orientation"].mean() > 0.9


def test_resets_without_steps_leave_terrain_level_alone():
    env = _env(_config(), seed=5)
    for _ in range(4):
        env.reset()
    assert env.task.curriculum.levels[0] == 0
    # An episode that ends by falling on the spot demotes (saturating at 0), never promotes.
    env.reset()
    env.task.robot.set_pose(env.physics, position=[0.0, 0.0, 0.08], quaternion=[0.0, 1.0, 0.0, 0.0])
    env.step(layout.default_action())
    env.reset()
    assert env.task.curriculum.levels[0] == 0


def test_height_scan_is_the_trunk_height_above_ray_cast_ground_in_the_heading_frame():
    """``height_scan`` (a privileged-critic entry): the trunk's height above the ground at legged_gym's 17 x 11 grid,
    the grid turned with the trunk's yaw; bit-identical between the batched and per-env hooks; off by default.

    The ground comes from the arena's ``height_at`` (tests/test_terrain.py checks it against MuJoCo ray casts), since
    a ray cast from above hits the robot at the points under it; the points off the robot are ray-cast here too."""
    from pamp.tasks.geometry import yaw_from_rotation
    from pamp.tasks.locomotion import HEIGHT_SCAN_OFFSETS, HEIGHT_SCAN_SIZE
    from tests.test_gait_clock import _assert_batched_matches_serial
    from tests.test_terrain import _ray_height

    config = dataclasses.replace(LocomotionConfig(height_scan=True), max_initial_terrain_level=9)
    env = _env(config, seed=3)
    env.reset()
    action = layout.default_action()
    for _ in range(20):
        timestep = env.step(action)
    scan = timestep.observation["height_scan"]
    assert scan.shape == (HEIGHT_SCAN_SIZE,) == (187,)
    physics, robot = env.physics, env.task.robot
    base = robot.base_position(physics)
    yaw = float(yaw_from_rotation(robot.base_rotation(physics)))
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    points = base[:2] + HEIGHT_SCAN_OFFSETS @ rotation.T
    expected = base[2] - env.task.terrain.height_at(points[:, 0], points[:, 1])
    np.testing.assert_allclose(scan, expected, atol=1e-12)
    corners = [0, 10, len(points) - 11, len(points) - 1]  # ~0.94 m from the trunk's centre, clear of the robot
    np.testing.assert_allclose(scan[corners], base[2] - np.array([_ray_height(physics, *points[k]) for k in corners]),
                               atol=1e-5)
    assert np.ptp(scan) > 0.02  # a hard tile: the ground under the grid is not flat
    assert HEIGHT_SCAN_OFFSETS[-1].tolist() == pytest.approx([0.8, 0.5])  # x-major: the last point is ahead and left
    assert "height_scan" not in _env(_config()).observation_spec()
    with pytest.raises(TypeError, match="height_scan=1 must be a bool"):
        LocomotionConfig(height_scan=1)
    _assert_batched_matches_serial(LocomotionConfig(height_scan=True), steps=40)


def test_rough_lin_vel_sharpness_factor_softens_the_kernel_by_terrain_level():
    """``rough_lin_vel_sharpness_factor``: the lin-vel kernel's k runs from the config's at level 0 (and on flat ground)
    to factor x k at the hardest level; the other kernels, and the default factor 1, leave every env alike."""
    from tests.test_gait_clock import _assert_batched_matches_serial

    config = LocomotionConfig(rough_lin_vel_sharpness_factor=0.25, tracking_sharpness={"track_lin_vel": 8.0},
                              max_initial_terrain_level=9)
    tasks = [LocomotionTask(config, env_index=i, num_envs=20) for i in (0, 9, 14, 17)]  # one column of each type
    for task in tasks:
        _env_of(task).reset()
    flat = LocomotionTask(dataclasses.replace(config, terrain=dataclasses.replace(config.terrain, flat=True)))
    levels = np.array([task.curriculum_tile[0] for task in tasks])
    np.testing.assert_allclose(LocomotionTask._tracking_sharpness(tasks)["track_lin_vel"],
                               8.0 * (1.0 - 0.75 * levels / 9))
    assert levels.min() < levels.max()  # the envs start on different levels
    assert set(LocomotionTask._tracking_sharpness(tasks)) == {"track_lin_vel"}  # the other kernels: the paper's
    assert LocomotionTask._tracking_sharpness([flat])["track_lin_vel"].tolist() == [8.0]
    default = [LocomotionTask(LocomotionConfig(tracking_sharpness={"track_lin_vel": 8.0}))]
    assert LocomotionTask._tracking_sharpness(default)["track_lin_vel"] == 8.0
    with pytest.raises(ValueError, match="rough_lin_vel_sharpness_factor=0.0 must be positive"):
        LocomotionConfig(rough_lin_vel_sharpness_factor=0.0)
    _assert_batched_matches_serial(config, steps=30)


def _env_of(task: LocomotionTask) -> composer.Environment:
    return composer.Environment(task, time_limit=1.0, strip_singleton_obs_buffer_dim=True,
                                random_state=np.random.RandomState(0))

"""The stage-2 cart-pushing task and env (pamp.tasks.cart_pushing, pamp.envs.cart), on real MuJoCo physics."""

from __future__ import annotations

import io
import math

import mujoco
import numpy as np
import pytest
import torch
from dm_control import composer, mjcf
from torchrl.envs.utils import check_env_specs

from pamp.envs import make_cart_env
from pamp.props.cart import HANDLE_X, REAR_AXLE_X
from pamp.robots import layout
from pamp.sim2sim.open_loop import scripted_trot
from pamp.tasks.cart_pushing import (
    CART_OBSERVATION,
    CART_REWARD_WEIGHTS,
    CartCommandConfig,
    CartCurriculum,
    CartOverrides,
    CartPushingConfig,
    CartPushingTask,
    CurriculumConfig,
    CurriculumStage,
    GraspResetConfig,
    _CartReads,
    clip_cart_command,
)
from pamp.tasks.randomization import RandomizationConfig

DT = 1.0 / 60.0
NOMINAL = CartPushingConfig(randomization=RandomizationConfig(enabled=False), observation_noise=False)


def _composer_env(task: CartPushingTask, seed: int) -> composer.Environment:
    return composer.Environment(
        task,
        time_limit=task.curriculum.config.max_episode_length,
        strip_singleton_obs_buffer_dim=True,
        recompile_mjcf_every_episode=False,
        random_state=np.random.RandomState(seed),
    )


@pytest.fixture(scope="module")
def nominal():
    """A task without domain randomization (deterministic physics for hand-computed values)."""
    task = CartPushingTask(NOMINAL)
    return task, _composer_env(task, seed=0)


@pytest.fixture(scope="module")
def randomized():
    """The training task: full domain randomization."""
    task = CartPushingTask()
    return task, _composer_env(task, seed=1)


def _reset(task, env, source=None, overrides=None):
    task.set_command_source(source)
    task.overrides = overrides
    return env.reset(), env.physics


def _velocity(physics, objtype, name, local=False) -> tuple[np.ndarray, np.ndarray]:
    """(angular, linear) velocity of a named object from MuJoCo, world frame unless ``local``."""
    result = np.zeros(6)
    obj_id = physics.model.name2id(name, objtype)
    mujoco.mj_objectVelocity(physics.model.ptr, physics.data.ptr, getattr(mujoco.mjtObj, f"mjOBJ_{objtype.upper()}"),
                             obj_id, result, int(local))
    return result[:3], result[3:]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


# ------------------------------------------------------------------------------------------- reset


def test_reset_holds_the_handle_for_three_seconds_standing_still(randomized):
    task, env = randomized
    for _ in range(2):  # two randomized episodes
        ts, physics = _reset(task, env)
        obs = ts.observation
        # Physically consistent start: IK put the tip on the grasp pose, the jaws touch without
        # penetrating, no robot part is inside the cart or the floor.
        assert np.linalg.norm(obs["robot/ee_pos"] - obs["commands/ee_pos"]) < 1e-4
        fingers = physics.bind(task.robot.finger_geoms).element_id
        handle = physics.bind(task.cart.handle).element_id
        model, data = physics.model.ptr, physics.data.ptr
        gaps = [mujoco.mj_geomDistance(model, data, int(g), int(handle), 0.1, None) for g in fingers]
        assert -1e-6 < min(gaps) < 1e-3
        robot_geoms = set(physics.bind(task.robot.mjcf_model.find_all("geom")).element_id)
        for contact in physics.data.contact:
            if {contact.geom1, contact.geom2} & robot_geoms:
                assert contact.dist > -1e-3, physics.model.id2name(contact.geom2, "geom")
        start = np.array(obs["cart_pose"])
        for _ in range(180):
            ts = env.step(task.holding_action)
            assert not ts.last(), task.termination_reason
            assert ts.observation["metrics/gripper_handle_contact"][0] == 1.0
        obs = ts.observation
        assert obs["metrics/ee_pos_error"][0] < 0.01
        assert np.linalg.norm(obs["cart_pose"][:2] - start[:2]) < 0.05
        assert abs(task.cart.handle_height(physics) - task.cart.nominal_handle_height) < NOMINAL.cart_height_tolerance


def test_the_first_episode_lasts_as_long_as_the_next():
    """The nominal stance settled at an env's first reset is not episode time: the first episode times out after
    its stage's length, as later ones do (it used to end after one step of a 0.5 s stage)."""
    stages = CurriculumConfig(stages=(CurriculumStage("short", episode_length=0.5, max_yaw_rate=0.0),))
    env = make_cart_env(2, curriculum=CartCurriculum(stages), seed=0)
    td = env.reset()
    assert [e.physics.time() for e in env.base_env.composer_envs] == [0.0, 0.0]
    lengths, steps = [], 0
    while len(lengths) < 2:
        td["action"] = torch.as_tensor(np.stack([task.holding_action for task in env.tasks]), dtype=torch.float32)
        stepped, td = env.step_and_maybe_reset(td)
        steps += 1
        if stepped["next", "done"].any():
            assert stepped["next", "truncated"].all(), [task.termination_reason for task in env.tasks]
            lengths.append(steps)
            steps = 0
    assert lengths == [round(0.5 / env.tasks[0].control_timestep)] * 2
    env.close()


def test_reset_pose_follows_the_sampled_relative_pose(nominal):
    task, env = nominal
    ts, physics = _reset(task, env)
    draw = task.last_draw
    obs = ts.observation["observation"]
    assert obs.shape == (CART_OBSERVATION.size,) == (83,)
    parts = task.policy_observation_parts(physics)
    for name in CART_OBSERVATION.names:
        np.testing.assert_allclose(obs[CART_OBSERVATION.slice(name)], parts[name])
    # The cart frame is |HANDLE_X| = 0.29 m ahead of the handle, along the cart's heading.
    relative = draw.relative_yaw
    expected = draw.handle_offset - HANDLE_X * np.array([math.cos(relative), math.sin(relative)])
    np.testing.assert_allclose(parts["cart_pos"], expected, atol=2e-3)  # trunk tilt adds < 2 mm
    np.testing.assert_allclose(parts["cart_yaw"], [math.sin(relative), math.cos(relative)], atol=2e-3)
    lo, hi = GraspResetConfig().handle_x
    assert lo <= draw.handle_offset[0] <= hi


# ----------------------------------------------------------------------------------------- rewards


def test_reward_terms_match_hand_computed_values(nominal):
    task, env = nominal
    speed, yaw_rate = 0.4, 0.3
    ts, physics = _reset(task, env, source=lambda pose: (speed, yaw_rate))
    yaw0 = ts.observation["cart_pose"][2]
    steps = 20
    for i in range(steps):  # trot a little: joints, feet and cart all move
        ts = env.step(scripted_trot(task.holding_action, i * DT))
    terms = {name: ts.observation[f"reward_terms/{name}"][0] for name in CART_REWARD_WEIGHTS}
    named = physics.named.data

    # Cart tracking, from the rigid-body velocity of the cart frame (MuJoCo's object velocity) in
    # the cart's heading frame on the floor; the skid is the sideways velocity of the rear-axle midpoint.
    cart_rotation = named.site_xmat["shopping_cart/cart_frame"].reshape(3, 3)
    angular, linear = _velocity(physics, "site", "shopping_cart/cart_frame")
    cart_yaw = math.atan2(cart_rotation[1, 0], cart_rotation[0, 0])
    forward = np.array([math.cos(cart_yaw), math.sin(cart_yaw), 0.0])
    left = np.array([-math.sin(cart_yaw), math.cos(cart_yaw), 0.0])
    axle_velocity = linear + np.cross(angular, REAR_AXLE_X * cart_rotation[:, 0])
    v_forward, v_skid = linear @ forward, axle_velocity @ left
    assert terms["track_lin_vel"] == pytest.approx(math.exp(-16 * ((speed - v_forward) ** 2 + v_skid**2)), rel=1e-5)
    assert terms["track_yaw_rate"] == pytest.approx(math.exp(-4 * (yaw_rate - angular[2]) ** 2), rel=1e-6)
    # The heading target integrates the commanded yaw rate from the cart's yaw at reset.
    heading = ts.observation["commands/heading"][0]
    assert _wrap(heading - yaw0 - steps * yaw_rate * DT) == pytest.approx(0.0, abs=1e-9)
    assert terms["track_heading"] == pytest.approx(math.exp(-16 * _wrap(heading - cart_yaw) ** 2), rel=1e-6)

    # EE tracking: the grasp pose is 4.5 cm ahead of the bar centre, gripper rolled pi/2 on the handle.
    base_rotation = named.xmat["robot/"].reshape(3, 3)
    base_position = named.xpos["robot/"]
    handle_rotation = named.site_xmat["shopping_cart/handle_site"].reshape(3, 3)
    grasp_point = named.site_xpos["shopping_cart/handle_site"] + 0.045 * handle_rotation[:, 0]
    target = base_rotation.T @ (grasp_point - base_position)
    tip = base_rotation.T @ (named.site_xpos["robot/wxai/ee_gripper_link"] - base_position)
    assert terms["track_ee_pos"] == pytest.approx(math.exp(-3 * np.abs(target - tip).sum()), rel=1e-6)
    roll = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    relative = (handle_rotation @ roll).T @ named.site_xmat["robot/wxai/ee_gripper_link"].reshape(3, 3)
    angle = math.acos(np.clip((np.trace(relative) - 1) / 2, -1, 1))
    assert terms["track_ee_ori"] == pytest.approx(math.exp(-angle), rel=1e-5)

    # Stage-2 terms.
    _, base_velocity = _velocity(physics, "site", "robot/imu", local=True)
    assert terms["vertical_velocity"] == pytest.approx(base_velocity[2] ** 2, rel=1e-6)
    assert terms["gripper_closure"] == pytest.approx(math.exp(-40 * named.qpos["robot/wxai/right_carriage_joint"][0]))
    arm_qvel = np.array([named.qvel[f"robot/wxai/{name}"][0] for name in layout.ARM_JOINT_NAMES])
    assert terms["arm_joint_vel"] == pytest.approx(np.sum(arm_qvel**2), rel=1e-9)
    slide = 0.0
    for foot in layout.FOOT_NAMES:
        foot_id = physics.model.name2id(f"robot/{foot}", "geom")
        normal = 0.0
        for i, contact in enumerate(physics.data.contact):
            if foot_id in (contact.geom1, contact.geom2):
                force = np.zeros(6)
                mujoco.mj_contactForce(physics.model.ptr, physics.data.ptr, i, force)
                normal += force[0]
        if normal > 1.0:
            slide += np.linalg.norm(_velocity(physics, "geom", f"robot/{foot}")[1][:2])
    assert terms["feet_slide"] == pytest.approx(slide, rel=1e-4, abs=1e-9)
    assert 0.0 < slide  # the trot drags some foot
    assert terms["cart_height"] == 0.0 and terms["termination"] == 0.0
    assert terms["stand_still"] == 0.0  # the command moves
    assert ts.reward == pytest.approx(DT * sum(w * terms[name] for name, w in CART_REWARD_WEIGHTS.items()), rel=1e-9)


def test_stand_still_heading_lag_and_cart_height_terms(nominal):
    task, env = nominal
    ts, physics = _reset(task, env, source=lambda pose: (0.0, 0.8))
    yaw0 = ts.observation["cart_pose"][2]
    for _ in range(60):  # 1 s at 0.8 rad/s: the target runs ahead, capped at 0.5 rad of lag
        ts = env.step(task.holding_action)
    heading_error = _wrap(ts.observation["commands/heading"][0] - ts.observation["cart_pose"][2])
    assert heading_error == pytest.approx(CartCommandConfig().max_heading_lag, abs=1e-9)
    assert ts.observation["metrics/heading_error"][0] == pytest.approx(0.5, abs=1e-9)
    assert abs(_wrap(ts.observation["cart_pose"][2] - yaw0)) < 0.05
    qpos = physics.bind(task.robot.joints).qpos
    leg_offset = np.abs(qpos - layout.DEFAULT_JOINT_POS)[list(layout.LEG_INDICES)].sum()
    assert ts.observation["reward_terms/stand_still"][0] == pytest.approx(leg_offset, rel=1e-9)
    assert leg_offset > 0  # the stance sags below the default targets
    # Lift the cart 5 cm: the cart-height violation fires (the termination limit is 10 cm).
    task.cart.set_pose(physics, position=np.array(physics.bind(task.cart.root_body).xpos) + [0, 0, 0.05])
    ts = env.step(task.holding_action)
    height = physics.named.data.site_xpos["shopping_cart/handle_site"][2]
    assert 0.02 < height - task.cart.nominal_handle_height < 0.1
    assert ts.observation["reward_terms/cart_height"][0] == 1.0 and not ts.last()


# ------------------------------------------------------------------------------------ terminations


def _steps_until_done(env, action_fn, limit=90) -> int | None:
    for i in range(limit):
        ts = env.step(action_fn())
        if ts.last():
            assert ts.discount == 0.0  # a failure, not a time-out
            return i + 1
    return None


def test_terminations_fire(nominal):
    task, env = nominal

    _reset(task, env)
    released = task.holding_action
    released[-1] = 1.0  # open the gripper
    steps = _steps_until_done(env, lambda: released)
    assert task.termination_reason == "grasp_lost"
    # Forgiven for max_contact_loss_time (0.25 s = 15 steps), not much longer.
    assert 15 < steps <= 25

    _, physics = _reset(task, env)
    chassis = physics.bind(task.cart.root_body)
    chassis.xfrc_applied[3:] = 60.0 * physics.bind(task.cart.cart_frame).xmat.reshape(3, 3)[:, 0]  # roll it over
    assert _steps_until_done(env, task.holding_action.copy) is not None
    assert task.termination_reason == "cart_tipped"
    chassis.xfrc_applied[:] = 0.0

    _, physics = _reset(task, env)
    physics.bind(task.robot.base_body).xfrc_applied[:3] = [0.0, 0.0, -1500.0]  # crush the robot
    assert _steps_until_done(env, task.holding_action.copy) is not None
    assert task.termination_reason == "robot_fall"
    assert env.step(task.holding_action).first()  # composer resets; the randomizer clears the force
    assert not np.any(physics.bind(task.robot.base_body).xfrc_applied)


# -------------------------------------------------------------------------------------- curriculum


def test_curriculum_advances_on_its_criterion_and_round_trips():
    config = CurriculumConfig(window=3, min_success_rate=2 / 3, max_lin_vel_error=0.2)
    curriculum = CartCurriculum(config)
    assert curriculum.stage.name == "straight" and curriculum.stage.max_yaw_rate == 0.0
    assert not curriculum.record_episode(survived=True, mean_lin_vel_error=0.1)
    assert not curriculum.record_episode(survived=False, mean_lin_vel_error=0.1)  # a fall
    assert not curriculum.record_episode(survived=True, mean_lin_vel_error=0.3)  # too slow: 1/3 successes
    state = curriculum.state_dict()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    restored = CartCurriculum(config)
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    assert restored.state_dict() == state
    for c in (curriculum, restored):  # window [ok, fall, slow] -> [fall, slow, ok] -> [slow, ok, ok]: 2/3 pass
        assert not c.record_episode(survived=True, mean_lin_vel_error=0.0)
        assert c.stage.name == "straight"
        assert c.record_episode(survived=True, mean_lin_vel_error=0.0)
        assert c.stage.name == "curved" and c.stage.episode_length > config.stages[0].episode_length
        assert not c.record_episode(survived=True, mean_lin_vel_error=0.0)  # last stage: stays
    with pytest.raises(ValueError, match="stages"):
        CartCurriculum(CurriculumConfig(stages=(CurriculumStage("only", 5.0, 0.0),))).load_state_dict(state)
    with pytest.raises(KeyError, match="stage_index"):
        restored.load_state_dict({"stage_names": ["straight", "curved"], "successes": []})


# ----------------------------------------------------------------------------------- torchrl env


class _RecordingSource:
    """A command source out of the policy's range that records the poses it is given."""

    def __init__(self) -> None:
        self.reset_poses = []

    def reset(self, pose) -> None:
        self.reset_poses.append(pose)

    def __call__(self, pose) -> tuple[float, float]:
        return 1.5, -1.0  # both beyond v <= 1.0, |w| <= 0.8


def test_make_cart_env_specs_external_commands_and_curriculum():
    stages = (CurriculumStage("straight", 0.25, 0.0), CurriculumStage("curved", 0.5, 0.8))
    curriculum = CartCurriculum(CurriculumConfig(stages=stages, window=1, max_lin_vel_error=10.0))
    source = _RecordingSource()
    env = make_cart_env(1, config=NOMINAL, curriculum=curriculum, command_source=source, seed=0)
    check_env_specs(env)
    for key in ("base_ang_vel", "joint_pos", "joint_vel", "projected_gravity", "ee_pos", "ee_quat"):
        assert ("robot", key) in env.observation_spec.keys(True)
    task = env.base_env.task
    td = env.reset()
    assert source.reset_poses[-1].x == pytest.approx(float(td["cart_pose"][0]), abs=1e-6)
    hold = torch.as_tensor(task.holding_action, dtype=torch.float32)
    lengths = []
    for _ in range(2):
        steps = 0
        while True:
            td = env.step(td.set("action", hold))["next"]
            steps += 1
            # External commands outside the range are clipped and counted, every step.
            assert td["commands", "lin_vel"].tolist() == [1.0, 0.0]
            assert td["commands", "yaw_rate"].item() == pytest.approx(-0.8)
            # One command per control step from the reset on; none is asked for after the last step.
            done = td["done"].item()
            assert td["commands", "num_clipped"].item() == (steps if done else steps + 1)
            if done:
                assert td["truncated"].item() and not td["terminated"].item()
                break
        lengths.append(steps)
        assert task.num_clipped_commands == steps
        td = env.reset()
    assert lengths == [15, 30]  # 0.25 s straight, then promoted (window 1) to 0.5 s curved
    assert curriculum.stage_index == 1 and float(td["curriculum_stage"]) == 1.0
    env.close()


def test_command_source_arguments_are_checked():
    with pytest.raises(ValueError, match="sequence of 2"):
        make_cart_env(2, command_source=lambda pose: (0.5, 0.0))
    with pytest.raises(TypeError, match="CartOverrides"):
        make_cart_env(1, overrides={"wheel_damping": 0.01})
    assert clip_cart_command(CartCommandConfig(), 0.5, 0.2) == (0.5, 0.2, False)
    assert clip_cart_command(CartCommandConfig(), -0.1, 0.9) == (0.0, 0.8, True)


# ----------------------------------------------------------------------------------- overrides


def test_overrides_set_the_compiled_model_exactly_and_the_rest_stays_random(randomized):
    task, env = randomized
    overrides = CartOverrides(slide_friction=0.3, robot_mass_scale=1.3, cart_mass_scale=0.6, wheel_damping=0.015)
    _, physics = _reset(task, env)
    fresh = mjcf.Physics.from_mjcf_model(task.root_entity.mjcf_model)  # the nominal compiled model
    robot_bodies = task.robot.mjcf_model.find_all("body")
    nominal_mass, nominal_inertia = np.array(fresh.bind(robot_bodies).mass), np.array(fresh.bind(robot_bodies).inertia)
    gains = []
    for _ in range(2):
        _, physics = _reset(task, env, overrides=overrides)
        contact_geoms = list(task.robot.foot_geoms) + list(task.root_entity.ground_geoms)
        np.testing.assert_array_equal(physics.bind(contact_geoms).friction[:, 0], 0.3)
        np.testing.assert_allclose(physics.bind(robot_bodies).mass, 1.3 * nominal_mass, rtol=1e-12)
        np.testing.assert_allclose(physics.bind(robot_bodies).inertia, 1.3 * nominal_inertia, rtol=1e-12)
        assert physics.bind(task.cart.bodies).mass.sum() == pytest.approx(0.6 * task.cart.mass, rel=1e-12)
        np.testing.assert_array_equal(physics.bind(task.cart.wheel_joints).damping, 0.015)
        gains.append(np.array(physics.bind(task.robot.actuators).gainprm[:, 0]))
    assert not np.allclose(gains[0], gains[1])  # PD gains are still drawn per episode
    _, physics = _reset(task, env)  # without overrides the cart is randomized again
    assert physics.bind(task.cart.bodies).mass.sum() != pytest.approx(0.6 * task.cart.mass)


@pytest.mark.parametrize(
    "field, value, error",
    [
        ("robot_mass_scale", -0.5, ValueError),
        ("cart_mass_scale", 0.0, ValueError),
        ("wheel_damping", -0.001, ValueError),
        ("slide_friction", -1.0, ValueError),
        ("wheel_damping", float("nan"), ValueError),
        ("cart_mass_scale", "heavy", TypeError),
    ],
)
def test_bad_overrides_raise_naming_the_field(field, value, error):
    with pytest.raises(error, match=field):
        CartOverrides(**{field: value})


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="reward_weights"):
        CartPushingConfig(reward_weights={"no_such_term": 1.0})
    with pytest.raises(ValueError, match="max_yaw_rate"):
        CurriculumStage("fast", 10.0, max_yaw_rate=1.5)
    with pytest.raises(ValueError, match="lin_vel"):
        CartCommandConfig(lin_vel=(-0.5, 1.0))


# ----------------------------------------------------------------------------------- locomotion


def test_a_scripted_trot_pushes_the_cart_and_lowers_the_velocity_error(nominal):
    task, env = nominal
    results = {}
    for gait in ("stand", "trot"):
        ts, _ = _reset(task, env, source=lambda pose: (0.5, 0.0))
        start = np.array(ts.observation["cart_pose"])
        errors = []
        for i in range(180):
            action = task.holding_action if gait == "stand" else scripted_trot(task.holding_action, i * DT)
            ts = env.step(action)
            assert not ts.last(), task.termination_reason
            errors.append(ts.observation["metrics/lin_vel_error"][0])
        moved = ts.observation["cart_pose"][:2] - start[:2]
        results[gait] = (moved @ [math.cos(start[2]), math.sin(start[2])], np.mean(errors))
    (stand_distance, stand_error), (trot_distance, trot_error) = results["stand"], results["trot"]
    assert abs(stand_distance) < 0.05
    assert trot_distance > 0.3  # ~0.2 m/s for 3 s
    assert trot_error < stand_error - 0.1


def test_batched_reads_refuse_envs_whose_models_lay_the_cart_out_differently(nominal):
    """A batch of cart reads needs one model layout: another one (here with the render meshes) is refused by env."""
    task, env = nominal
    _, physics = _reset(task, env)
    other = CartPushingTask(NOMINAL, render_meshes=False)
    other_env = _composer_env(other, seed=0)
    _, other_physics = _reset(other, other_env)
    reads = _CartReads.read([task, task], [physics, physics])
    assert reads.indices is _CartReads.read([task], [physics]).indices
    np.testing.assert_array_equal(reads.cart.x, [task.cart_pose(physics)[0]] * 2)
    with pytest.raises(ValueError, match="env 1's model lays out the cart"):
        _CartReads.read([task, other], [physics, other_physics])


def test_batched_reads_refuse_mismatched_or_empty_batches(nominal):
    """One physics per task, at least one env: else a ValueError naming both counts."""
    task, env = nominal
    _, physics = _reset(task, env)
    with pytest.raises(ValueError, match="got 2 tasks and 1 physics"):
        _CartReads.read([task, task], [physics])
    with pytest.raises(ValueError, match="got 0 tasks and 0 physics"):
        _CartReads.read([], [])

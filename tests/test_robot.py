"""The Go2 + WidowX AI entity: model, ordering, PD standing, arm load, errors (real MuJoCo physics)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from dm_control import mjcf

from pamp import physics as pamp_physics
from pamp.assets import ModelNotFoundError, menagerie_xml
from pamp.envs import make_cart_env, make_locomotion_env
from pamp.robots import LeggedManipulator, layout
from pamp.tasks.base import SPAWN_HEIGHT, make_floor

GRAVITY = 9.81


def _build(config: str = "training") -> tuple[LeggedManipulator, mjcf.Physics]:
    robot = LeggedManipulator(physics_config=config)
    arena = make_floor()
    robot.test_arena = arena
    arena.add_free_entity(robot)
    pamp_physics.apply_to_mjcf(arena.mjcf_model, pamp_physics.get_physics_config(config))
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    robot.set_pose(physics, position=[0.0, 0.0, SPAWN_HEIGHT], quaternion=[1.0, 0.0, 0.0, 0.0])
    robot.set_joint_positions(physics, layout.DEFAULT_JOINT_POS)
    physics.forward()  # dm_control's step() assumes mj_step1 ran for the current state
    return robot, physics


@pytest.fixture(scope="module")
def training_robot():
    return _build("training")


def test_model_counts_and_ordering(training_robot):
    robot, physics = training_robot
    assert physics.model.nu == layout.NUM_ACTIONS == 19
    assert len(robot.joints) == layout.NUM_JOINTS == 20
    assert physics.model.nq == 7 + 20 and physics.model.nv == 6 + 20
    assert [j.name for j in robot.joints] == list(layout.JOINT_NAMES)
    assert [j.name for j in robot.actuated_joints] == list(layout.ACTUATED_JOINT_NAMES)
    # Actuator i drives joint i of the actuated ordering.
    trn = physics.bind(robot.actuators).trnid[:, 0]
    assert list(trn) == list(physics.bind(robot.actuated_joints).element_id)
    gains = physics.bind(robot.actuators)
    np.testing.assert_allclose(gains.gainprm[:, 0], [g.kp for g in layout.PD_GAINS])
    np.testing.assert_allclose(-gains.biasprm[:, 2], [g.kd for g in layout.PD_GAINS])
    np.testing.assert_allclose(gains.forcerange[:, 1], [g.torque_limit for g in layout.PD_GAINS])


def test_observable_sizes(training_robot):
    robot, physics = training_robot
    physics.forward()
    obs = robot.observables
    sizes = {
        "joint_pos": 20, "joint_vel": 20, "base_ang_vel": 3, "projected_gravity": 3, "base_lin_vel": 3,
        "base_height": 1, "foot_contact_force": 4, "ee_pos": 3, "ee_quat": 4,
    }
    for name, size in sizes.items():
        value = getattr(obs, name)(physics)
        assert np.asarray(value).shape == (size,), name
    # Default pose: joint positions relative to default are zero, gravity points down the trunk z.
    np.testing.assert_allclose(obs.joint_pos(physics), 0.0, atol=1e-12)
    np.testing.assert_allclose(obs.projected_gravity(physics), [0.0, 0.0, -1.0], atol=1e-9)
    ee_pos, ee_quat = robot.ee_pose_in_base(physics)
    np.testing.assert_allclose(ee_pos, [0.45, 0.0, 0.25], atol=2e-3)  # the solved default arm pose


def test_action_mapping_roundtrip():
    rng = np.random.default_rng(0)
    action = rng.uniform(-1, 1, size=(5, layout.NUM_ACTIONS))
    np.testing.assert_allclose(layout.joint_targets_to_action(layout.action_to_joint_targets(action)), action)
    targets = layout.action_to_joint_targets(layout.default_action())
    np.testing.assert_allclose(targets, layout.DEFAULT_JOINT_POS[list(layout.ACTUATED_INDICES)], atol=1e-12)


@pytest.mark.parametrize("config", ["training", "evaluation"])
def test_pd_standing_ten_seconds(config):
    robot, physics = _build(config)
    foot_ids = set(physics.bind(robot.foot_geoms).element_id)
    ground_ids = set(physics.bind(robot.test_arena.ground_geoms).element_id)
    action = layout.default_action()
    heights, bad_contacts = [], 0
    steps = int(10.0 / pamp_physics.CONTROL_TIMESTEP)
    for _ in range(steps):
        robot.apply_action(physics, action)
        for _ in range(pamp_physics.CONTROL_SUBSTEPS):
            physics.step()
        heights.append(robot.base_position(physics)[2])
        for c in physics.data.contact:
            ids = {int(c.geom1), int(c.geom2)}
            if ids & ground_ids and not ids & foot_ids:  # anything but a foot on the ground
                bad_contacts += 1
    heights = np.array(heights)
    settled = heights[int(1.0 / pamp_physics.CONTROL_TIMESTEP):]
    assert np.all(np.abs(settled - layout.NOMINAL_BASE_HEIGHT) < 0.03), (settled.min(), settled.max())
    assert bad_contacts == 0
    np.testing.assert_allclose(robot.projected_gravity(physics), [0, 0, -1], atol=0.06)


def _stand(robot: LeggedManipulator, physics: mjcf.Physics, substeps: int) -> None:
    """Spawns the robot in its default pose and holds the default PD targets for ``substeps`` physics steps."""
    physics.reset()
    robot.set_pose(physics, position=[0.0, 0.0, SPAWN_HEIGHT], quaternion=[1.0, 0.0, 0.0, 0.0])
    robot.set_joint_positions(physics, layout.DEFAULT_JOINT_POS)
    physics.forward()
    for _ in range(substeps):
        robot.apply_action(physics, layout.default_action())
        physics.step()


def test_arm_weight_loads_trunk(training_robot):
    robot, physics = training_robot
    _stand(robot, physics, 480)
    bodies = robot.mjcf_model.find_all("body")
    total_mass = float(np.sum(physics.bind(bodies).mass))
    arm_bodies = robot.arm_bodies
    arm_mass = float(np.sum(physics.bind(arm_bodies).mass))
    assert arm_mass > 3.5  # WidowX AI ~4.1 kg
    # No gravity compensation: the feet carry the whole robot, arm included.
    np.testing.assert_allclose(robot.foot_contact_forces(physics).sum(), total_mass * GRAVITY, rtol=0.05)
    # The arm moves the trunk's loaded centre of mass up and forward of the bare Go2's.
    base_id = physics.bind(robot.base_body).element_id
    com_with_arm = np.array(physics.data.subtree_com[base_id])
    physics.bind(arm_bodies).mass = 1e-9
    physics.forward()
    com_without_arm = np.array(physics.data.subtree_com[base_id])
    assert com_with_arm[2] - com_without_arm[2] > 0.02
    assert com_with_arm[0] - com_without_arm[0] > 0.01


def test_foot_contact_force_is_the_net_contact_force_on_each_foot(training_robot):
    """The foot force is the norm of the vector sum of the foot's contact forces (opposing contacts cancel)."""
    robot, physics = training_robot
    _stand(robot, physics, 240)
    physics.forward()
    model, data = physics.model.ptr, physics.data.ptr
    feet = [int(i) for i in physics.bind(robot.foot_geoms).element_id]
    net = np.zeros((len(feet), 3))
    force = np.zeros(6)
    for i in range(data.ncon):
        contact = data.contact[i]
        for k, foot in enumerate(feet):
            if foot in (contact.geom1, contact.geom2):
                mujoco.mj_contactForce(model, data, i, force)  # on geom2, in the contact frame
                world = contact.frame.reshape(3, 3).T @ force[:3]
                net[k] += world if contact.geom2 == foot else -world
    assert (np.linalg.norm(net, axis=1) > 10.0).all()  # all four feet carry weight
    np.testing.assert_allclose(robot.foot_contact_forces(physics), np.linalg.norm(net, axis=1), rtol=1e-9)


def test_bad_actions_raise(training_robot):
    robot, physics = training_robot
    with pytest.raises(ValueError, match=r"expected \(19,\)"):
        robot.apply_action(physics, np.zeros(18))
    bad = np.zeros(19)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        robot.apply_action(physics, bad)


def test_unknown_physics_config_lists_valid_names():
    with pytest.raises(ValueError, match="evaluation.*training|training.*evaluation"):
        pamp_physics.get_physics_config("fastest")


def test_missing_menagerie_model_says_how_to_fix(monkeypatch, tmp_path):
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    with pytest.raises(ModelNotFoundError, match="MENAGERIE_ROOT"):
        menagerie_xml("unitree_go2", "go2")


def _make_meshes_env(stage: str, render_meshes: bool):
    """A 2-env batched env of ``stage`` ("locomotion" on rough terrain, or "cart")."""
    if stage == "cart":
        return make_cart_env(2, render_meshes=render_meshes, seed=3)
    return make_locomotion_env(2, terrain="rough", render_meshes=render_meshes, seed=3)


@pytest.mark.parametrize("stage", ["locomotion", "cart"])
def test_robot_without_render_meshes_moves_identically(stage):
    """render_meshes=False drops every mesh (and the visual geoms) but not a bit of the dynamics."""
    full, stripped = (_make_meshes_env(stage, flag) for flag in (True, False))
    try:
        models = [env.base_env.composer_envs[0].physics.model for env in (full, stripped)]
        assert models[0].nmeshvert > 100_000 and models[1].nmeshvert == 0
        assert np.array_equal(models[0].body_mass, models[1].body_mass)
        actions = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (120, 2, layout.NUM_ACTIONS))).float()
        rollouts = []
        for env in (full, stripped):
            steps = iter(actions)
            rollouts.append(env.rollout(120, policy=lambda td: td.set("action", next(steps)), break_when_any_done=False))
        assert set(rollouts[0].keys(True, True)) == set(rollouts[1].keys(True, True))
        for key in rollouts[0].keys(True, True):
            assert torch.equal(rollouts[0][key], rollouts[1][key]), key
        assert rollouts[0]["next", "done"].any()  # random actions topple the robots: resets are covered
    finally:
        full.close(), stripped.close()


def test_arm_ik_reaches_commands_that_the_ee_sensor_then_reads():
    """ArmIK's solutions put the real model's ``ee_pos`` sensor on the target."""
    from pamp.robots.arm_ik import ArmIK

    robot, physics = _build()  # its own: the test moves the arm
    ik = ArmIK(physics, robot)
    default_tip = ik.tip(layout.DEFAULT_JOINT_POS[list(layout.ARM_INDICES)])
    np.testing.assert_allclose(default_tip, [0.45, 0.0, 0.25], atol=0.01)  # layout's default arm pose
    for target in ([0.45, 0.0, 0.25], [0.35, 0.3, 0.2], [0.15, -0.2, 0.35], [0.55, -0.35, 0.15]):
        residual, arm_q = ik.solve(np.array(target))
        assert residual < 0.003, (target, residual)
        # Within the joint limits and the policy's action box: the arm's own actions can take every solution over.
        joint_range = physics.bind([robot.joints[i] for i in layout.ARM_INDICES]).range
        action = layout.joint_targets_to_action(np.r_[layout.DEFAULT_JOINT_POS[:12], arm_q, 0.0])[12:18]
        assert np.all(arm_q >= joint_range[:, 0] - 1e-9) and np.all(arm_q <= joint_range[:, 1] + 1e-9)
        assert np.all(np.abs(action) <= 1.0 + 1e-9), action
        with physics.reset_context():
            physics.bind(list(robot.joints)).qpos = layout.DEFAULT_JOINT_POS
            physics.bind([robot.joints[i] for i in layout.ARM_INDICES]).qpos = arm_q
        ee_pos, _ = robot.ee_pose_in_base(physics)
        np.testing.assert_allclose(ee_pos, target, atol=0.003)
    with pytest.raises(ValueError, match=r"target must be a finite \(3,\) position, got array\(\[0\.4, nan"):
        ik.solve(np.array([0.4, np.nan, 0.2]))
    with pytest.raises(ValueError, match=r"stall_step=-0\.1 must be >= 0 rad"):
        ArmIK(physics, robot, stall_step=-0.1)


def test_arm_ik_turns_the_tip_to_a_commanded_orientation_that_the_ee_sensor_then_reads():
    """With a target orientation the solution keeps the position and matches the orientation (real ``ee_quat``)."""
    from pamp.robots.arm_ik import ArmIK
    from pamp.tasks.geometry import quat_distance, quat_from_euler

    robot, physics = _build()
    ik = ArmIK(physics, robot)
    arm_joints = [robot.joints[i] for i in layout.ARM_INDICES]
    for target, pitch in (([0.45, 0.0, 0.25], 0.0), ([0.35, 0.3, 0.2], 0.1), ([0.5, -0.25, 0.3], -0.1)):
        quat = quat_from_euler(np.pi / 2, pitch, 0.0)  # the EE commands' orientations (CommandConfig)
        position_only = ik.solve(np.array(target))[1]
        residual, arm_q = ik.solve(np.array(target), quat)
        assert residual < 0.003, (target, residual)
        with physics.reset_context():
            physics.bind(list(robot.joints)).qpos = layout.DEFAULT_JOINT_POS
            physics.bind(arm_joints).qpos = arm_q
        ee_pos, ee_quat = robot.ee_pose_in_base(physics)
        np.testing.assert_allclose(ee_pos, target, atol=0.003)
        assert quat_distance(ee_quat, quat) < 0.01, (target, quat_distance(ee_quat, quat))
        assert ik.orientation_error(arm_q, quat) == pytest.approx(quat_distance(ee_quat, quat), abs=1e-6)
        holding = ik.holding_targets(arm_q)  # above the solution against gravity, within the ranges
        assert 0.005 < np.abs(holding - arm_q).max() < 0.2 and np.all((holding >= ik.ranges[:, 0]) & (holding <= ik.ranges[:, 1]))
        if target != [0.45, 0.0, 0.25]:  # the default pose's tip, which holds the command's orientation already
            assert ik.orientation_error(position_only, quat) > 0.1  # the position alone leaves the wrist anywhere
    with pytest.raises(ValueError, match=r"target_quat must be a finite, non-zero \(4,\) quaternion .*got array\(\[0\., 0\."):
        ik.solve(np.array([0.4, 0.0, 0.2]), np.zeros(4))

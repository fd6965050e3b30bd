"""The Genesis sim-to-sim target (pamp.sim2sim) against the MuJoCo envs, on real physics in both engines.

Tests that build a Genesis scene are skipped (with the reason) when the ``genesis`` extra is absent;
the bad-input tests run everywhere. The first Genesis build on a machine compiles its kernels (minutes);
later runs load them from the cache (~20 s per scene).
"""

from __future__ import annotations

import math
import sys

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from pamp.envs import make_cart_env, make_locomotion_env
from pamp.robots import layout
from pamp.sim2sim import (
    EngineState,
    GenesisNotInstalledError,
    GenesisScene,
    check_policy_observation_size,
    make_genesis_cart_env,
    make_genesis_locomotion_env,
    read_mujoco_state,
    scripted_trot,
    write_mujoco_state,
)
from pamp.tasks.cart_pushing import CART_METRICS, CART_OBSERVATION, CartPushingConfig
from pamp.tasks.geometry import quat_multiply
from pamp.tasks.locomotion import TRACKING_METRICS
from pamp.tasks.randomization import RandomizationConfig

NOMINAL = CartPushingConfig(randomization=RandomizationConfig(enabled=False), observation_noise=False)
N_ENVS = 2
SEED = 7
SKIP_REASON = "the 'genesis' extra is not installed (pip install 'pamp[genesis]')"


class _Source:
    """An external command source whose command a test sets; counts its resets (a CommandSource)."""

    def __init__(self) -> None:
        self.command = (0.5, 0.0)
        self.resets = 0

    def reset(self, pose) -> None:
        self.resets += 1

    def __call__(self, pose) -> tuple[float, float]:
        return self.command


@pytest.fixture(scope="module")
def sources():
    return [_Source() for _ in range(N_ENVS)], [_Source() for _ in range(N_ENVS)]


@pytest.fixture(scope="module")
def engines(sources):
    """(Genesis env, MuJoCo env) of the nominal cart task, same seed, same number of envs."""
    pytest.importorskip("genesis", reason=SKIP_REASON)
    genesis_sources, mujoco_sources = sources
    genesis_env = make_cart_env(N_ENVS, config=NOMINAL, seed=SEED, command_source=genesis_sources, engine="genesis")
    mujoco_env = make_cart_env(N_ENVS, config=NOMINAL, seed=SEED, command_source=mujoco_sources)
    return genesis_env, mujoco_env


def _rollout(env, actions_of_step, steps: int):
    """Steps ``env`` from a reset with ``actions_of_step(i, tasks)``; returns (first, last) outputs and the tasks."""
    td = env.reset()
    first = td.clone()
    tasks = env.base_env.tasks
    for i in range(steps):
        action = torch.as_tensor(actions_of_step(i, tasks), dtype=torch.float32)
        td = env.step(td.set("action", action))["next"]
        assert not td["done"].any(), [t.termination_reason for t in tasks]
    return first, td, tasks


def _quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, dtype=np.float64))
    return matrix.reshape(3, 3)


# ---------------------------------------------------------------------------------------------- bad input


def test_missing_extra_raises_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "genesis", None)  # what an absent package looks like to import
    with pytest.raises(GenesisNotInstalledError, match=r"pamp\[genesis\]"):
        make_cart_env(1, engine="genesis")
    with pytest.raises(GenesisNotInstalledError, match="'genesis'"):
        make_genesis_locomotion_env(1)


def test_bad_engine_and_mujoco_only_arguments_raise():
    with pytest.raises(ValueError, match="engine='bullet'"):
        make_cart_env(1, engine="bullet")
    with pytest.raises(ValueError, match="randomization.enabled=True"):
        make_genesis_cart_env(1, config=CartPushingConfig())  # the randomized training MDP
    with pytest.raises(ValueError, match="physics_threads=2"):
        make_cart_env(1, engine="genesis", physics_threads=2, config=NOMINAL)
    with pytest.raises(ValueError, match="n_envs=0"):
        GenesisScene(0)
    with pytest.raises(ValueError, match=r"robot_qpos has shape \(1, 20\), expected \(N, 27\)"):
        EngineState(np.zeros((1, 20)), np.zeros((1, 26)))


def test_a_policy_of_the_wrong_observation_size_raises_naming_both_sizes():
    env = make_cart_env(1, config=NOMINAL)
    stage1_policy = torch.nn.Sequential(torch.nn.Linear(77, 32), torch.nn.ELU(), torch.nn.Linear(32, 19))
    with pytest.raises(ValueError, match=r"77-d observations but the env produces 83-d"):
        check_policy_observation_size(stage1_policy, env)
    check_policy_observation_size(torch.nn.Sequential(torch.nn.Linear(83, 19)), env)  # the right size passes
    with pytest.raises(ValueError, match="no nn.Linear"):
        check_policy_observation_size(torch.nn.Sequential(torch.nn.ELU()), env)


# ------------------------------------------------------------------------------------------ same scene


def test_both_engines_build_the_same_interface(engines):
    genesis_env, mujoco_env = engines
    check_env_specs(genesis_env, seed=SEED)
    assert genesis_env.observation_spec == mujoco_env.observation_spec
    assert genesis_env.action_spec == mujoco_env.action_spec
    assert genesis_env.full_done_spec == mujoco_env.full_done_spec
    assert genesis_env.observation_spec["observation"].shape[-1] == CART_OBSERVATION.size == 83
    assert genesis_env.action_spec.shape[-1] == layout.NUM_ACTIONS
    twin = genesis_env.base_env.twins[0]
    assert twin.task.action_spec(twin.physics).name.split("\t") == list(layout.ACTUATED_JOINT_NAMES)

    # The same joints in the same order: Genesis's dofs named as layout.JOINT_NAMES, actuated ones in action order.
    scene = genesis_env.base_env.genesis
    dof_names = {}
    for joint in scene.robot.joints:
        for dof in joint.dofs_idx_local:
            dof_names[dof] = joint.name.rsplit("/", 1)[-1]
    assert [dof_names[d] for d in scene.actuated_dofs] == list(layout.ACTUATED_JOINT_NAMES)
    # The same PD gains and torque limits: layout.PD_GAINS, clamped like MuJoCo by the joints' actuatorfrcrange.
    pd = scene.robot_pd_parameters()
    np.testing.assert_allclose(pd["kp"], [g.kp for g in layout.PD_GAINS])
    np.testing.assert_allclose(pd["kv"], [g.kd for g in layout.PD_GAINS])
    model = twin.physics.model
    actuators = twin.physics.bind(twin.task.robot.actuators)
    joints = np.array(twin.physics.bind(twin.task.robot.actuated_joints).element_id)
    limit = np.where(model.jnt_actfrclimited[joints], model.jnt_actfrcrange[joints, 1], np.inf)
    np.testing.assert_allclose(pd["force_upper"], np.minimum(actuators.forcerange[:, 1], limit))
    legs = slice(0, layout.NUM_LEG_JOINTS)
    np.testing.assert_allclose(pd["force_upper"][legs], [g.torque_limit for g in layout.PD_GAINS[legs]])
    np.testing.assert_allclose(pd["force_lower"], -pd["force_upper"])


def test_the_command_interface_is_the_same_including_external_sources(engines, sources):
    genesis_env, mujoco_env = engines
    for source_set in sources:
        sources_cmd = [(0.3, 0.2), (1.5, -0.1)]  # the second is clipped to the policy's 1 m/s
        for source, command in zip(source_set, sources_cmd):
            source.command = command
    outputs = []
    for env, source_set in zip(engines, sources):
        resets_before = [s.resets for s in source_set]
        td = env.reset()
        assert [s.resets for s in source_set] == [r + 1 for r in resets_before]  # reset at every episode start
        hold = np.stack([t.holding_action for t in env.base_env.tasks])
        td = env.step(td.set("action", torch.as_tensor(hold, dtype=torch.float32)))["next"]
        outputs.append(td["commands"])
    for commands in outputs:
        np.testing.assert_allclose(commands["lin_vel"].numpy(), [[0.3, 0.0], [1.0, 0.0]], atol=1e-6)
        np.testing.assert_allclose(commands["yaw_rate"].numpy(), [[0.2], [-0.1]], atol=1e-6)
        np.testing.assert_array_equal(commands["num_clipped"].numpy(), [[0.0], [2.0]])  # at reset and at the step
    assert set(outputs[0].keys()) == set(outputs[1].keys())
    for source_set in sources:
        for source in source_set:
            source.command = (0.5, 0.0)


def test_the_same_known_state_gives_the_same_observation_in_both_engines(engines):
    """Genesis's own kinematics of a state against MuJoCo's, component by component of the observation.

    Every observation entry is compared. The state-dependent ones (joints, gravity, angular velocity,
    cart pose and velocity, heading error) are read from Genesis's link poses and velocities; the
    command entries and the previous action are task bookkeeping, shared. Simulator-specific and not
    compared: the foot contact forces (reward input only), which each engine's contact model gives.
    """
    genesis_env, mujoco_env = engines
    genesis_env.set_seed(SEED)
    mujoco_env.set_seed(SEED)
    genesis_first, mujoco_first = genesis_env.reset(), mujoco_env.reset()
    # The same seed gives the same reset distribution draw: the same starting observation.
    torch.testing.assert_close(genesis_first["observation"], mujoco_first["observation"], rtol=0, atol=0)

    task, physics = mujoco_env.base_env.tasks[0], mujoco_env.base_env.composer_envs[0].physics
    state = read_mujoco_state(task, physics)
    rng = np.random.default_rng(0)
    robot_qpos, robot_qvel = state.robot_qpos.copy(), state.robot_qvel.copy()
    robot_qpos[0, 7:] += rng.uniform(-0.1, 0.1, layout.NUM_JOINTS)
    robot_qvel[0] = rng.uniform(-1.0, 1.0, robot_qvel.shape[1])
    cart_qvel = rng.uniform(-0.5, 0.5, state.cart_qvel.shape)
    known = type(state)(robot_qpos, robot_qvel, state.cart_qpos.copy(), cart_qvel)

    base_env = genesis_env.base_env
    base_env.load_state(known, [0])
    # The state goes into Genesis and comes back unchanged (orders and conventions agree).
    round_trip = base_env.engine_state().row(0)
    for name in ("robot_qpos", "robot_qvel", "cart_qpos", "cart_qvel"):
        np.testing.assert_allclose(getattr(round_trip, name), getattr(known, name), atol=1e-12, err_msg=name)

    write_mujoco_state(task, physics, known)
    expected = task.policy_observation_parts(physics)

    scene = base_env.genesis
    base = scene.body_state("robot", "base")
    rotation = _quat_to_matrix(base["quat"][0])
    genesis_q = scene.robot.get_dofs_position().numpy()[0]
    genesis_v = scene.robot.get_dofs_velocity().numpy()[0]
    dofs = {j.name.rsplit("/", 1)[-1]: j.dofs_idx_local[0] for j in scene.robot.joints}
    observed_dofs = [dofs[n] for n in layout.JOINT_NAMES]
    chassis = scene.body_state("cart", "chassis")
    model = physics.model
    frame_site = physics.bind(task.cart.cart_frame)
    site_offset = model.site_pos[int(frame_site.element_id)]
    chassis_rotation = _quat_to_matrix(chassis["quat"][0])
    cart_xy = (chassis["pos"][0] + chassis_rotation @ site_offset)[:2]
    cart_yaw = math.atan2(chassis_rotation[1, 0], chassis_rotation[0, 0])
    robot_yaw = math.atan2(rotation[1, 0], rotation[0, 0])
    site_velocity = chassis["vel"][0] + np.cross(chassis["ang"][0], chassis_rotation @ site_offset)
    offset = cart_xy - base["pos"][0, :2]
    c, s = math.cos(robot_yaw), math.sin(robot_yaw)
    heading_error = task.command.heading - cart_yaw
    from_genesis = {
        "joint_pos": genesis_q[observed_dofs] - layout.DEFAULT_JOINT_POS,
        "joint_vel": genesis_v[observed_dofs],
        "projected_gravity": rotation.T @ np.array([0.0, 0.0, -1.0]),
        "base_ang_vel": rotation.T @ base["ang"][0],
        "heading_cmd": np.array([math.sin(heading_error), math.cos(heading_error)]),
        "cart_pos": np.array([c * offset[0] + s * offset[1], -s * offset[0] + c * offset[1]]),
        "cart_yaw": np.array([math.sin(cart_yaw - robot_yaw), math.cos(cart_yaw - robot_yaw)]),
        "cart_vel": np.array([site_velocity[:2] @ [math.cos(cart_yaw), math.sin(cart_yaw)], chassis["ang"][0, 2]]),
    }
    twin_parts = base_env.tasks[0].policy_observation_parts(base_env.twins[0].physics)
    for name in CART_OBSERVATION.names:
        reference = expected[name]
        np.testing.assert_allclose(twin_parts[name], reference, atol=1e-9, err_msg=f"twin {name}")
        if name in from_genesis:
            np.testing.assert_allclose(from_genesis[name], reference, atol=1e-7, err_msg=f"genesis {name}")
    # Genesis's forward kinematics of every robot body is MuJoCo's (same mount, same kinematic tree).
    poses = scene.robot_body_poses()
    prefix = f"{task.robot.mjcf_model.model}/"  # the robot's namespace inside the task's arena
    robot_bodies = {body.full_identifier.removeprefix(prefix): body for body in task.robot.mjcf_model.find_all("body")}
    assert set(poses) == set(robot_bodies)
    for name, body in robot_bodies.items():
        bound = physics.bind(body)
        position, quat = poses[name]
        np.testing.assert_allclose(position[0], bound.xpos, atol=1e-7, err_msg=name)
        relative = quat_multiply(quat[0] * [1, -1, -1, -1], bound.xquat)  # identity up to sign
        assert abs(abs(relative[0]) - 1.0) < 1e-9, name


# ------------------------------------------------------------------------------------------ behaviour


def test_the_robot_stands_holding_the_handle_for_three_seconds_in_genesis(engines):
    genesis_env, _ = engines
    metrics = []

    def hold(i, tasks):
        return np.stack([t.holding_action for t in tasks])

    td = genesis_env.reset()
    start = td["cart_pose"].numpy().copy()
    tasks = genesis_env.base_env.tasks
    for i in range(180):
        td = genesis_env.step(td.set("action", torch.as_tensor(hold(i, tasks), dtype=torch.float32)))["next"]
        assert not td["done"].any(), [t.termination_reason for t in tasks]
        metrics.append(td["metrics", "gripper_handle_contact"].numpy())
    assert np.all(np.concatenate(metrics) == 1.0)  # the jaws hold the bar the whole time
    assert np.all(td["robot", "base_height"].numpy() > 0.27)
    assert np.all(td["metrics", "ee_pos_error"].numpy() < 0.02)
    assert np.all(np.linalg.norm(td["cart_pose"].numpy()[:, :2] - start[:, :2], axis=1) < 0.05)


def test_a_scripted_trot_pushes_the_cart_forward_in_both_engines(engines):
    distances = {}
    for name, env in zip(("genesis", "mujoco"), engines):
        first, last, _ = _rollout(
            env, lambda i, tasks: np.stack([scripted_trot(t.holding_action, i / 60.0) for t in tasks]), 120
        )
        start, end = first["cart_pose"].numpy(), last["cart_pose"].numpy()
        heading = np.stack([np.cos(start[:, 2]), np.sin(start[:, 2])], axis=1)
        distances[name] = np.sum((end[:, :2] - start[:, :2]) * heading, axis=1)
        assert np.all(last["metrics", "gripper_handle_contact"].numpy() == 1.0), name
    # Forward in both engines, by how much differs: MuJoCo ~0.4 m, Genesis ~0.2 m in 2 s (the sim-to-sim gap).
    for name, moved in distances.items():
        assert np.all(moved > 0.08), (name, moved)


def test_metrics_are_computed_by_the_one_task_implementation(engines, monkeypatch):
    """The Genesis env's metrics come from ``CartPushingTask._tracking_metrics``, the MuJoCo env's code."""
    genesis_env, _ = engines
    td = genesis_env.reset()
    calls = []
    for task in genesis_env.base_env.tasks:
        original = task._tracking_metrics

        def spy(state, original=original):
            result = original(state)
            calls.append(result)
            return result

        monkeypatch.setattr(task, "_tracking_metrics", spy)
    hold = np.stack([t.holding_action for t in genesis_env.base_env.tasks])
    td = genesis_env.step(td.set("action", torch.as_tensor(hold, dtype=torch.float32)))["next"]
    assert len(calls) == N_ENVS
    assert set(td["metrics"].keys()) == set(CART_METRICS)
    for k, result in enumerate(calls):
        for name in CART_METRICS:
            assert td["metrics", name][k, 0].item() == pytest.approx(result[name], rel=1e-6, abs=1e-7)


def test_a_partial_reset_resets_only_the_masked_env(engines):
    genesis_env, _ = engines
    base_env = genesis_env.base_env
    td = genesis_env.reset()
    hold = np.stack([t.holding_action for t in base_env.tasks])
    for _ in range(3):
        td = genesis_env.step(td.set("action", torch.as_tensor(hold, dtype=torch.float32)))["next"]
    before = base_env.engine_state()
    mask = torch.tensor([[False], [True]])
    genesis_env.reset(td.select().set("_reset", mask))
    after = base_env.engine_state()
    np.testing.assert_array_equal(after.robot_qpos[0], before.robot_qpos[0])  # env 0 untouched
    twin = base_env.twins[1]
    reset_state = read_mujoco_state(twin.task, twin.physics)  # env 1: its twin's fresh reset, in Genesis too
    np.testing.assert_allclose(after.robot_qpos[1], reset_state.robot_qpos[0], atol=1e-12)
    assert not np.allclose(after.robot_qpos[1], before.robot_qpos[1])


def test_the_stage1_locomotion_env_runs_on_flat_ground_in_genesis():
    pytest.importorskip("genesis", reason=SKIP_REASON)
    genesis_env = make_genesis_locomotion_env(1, seed=SEED)
    mujoco_env = make_locomotion_env(1, terrain="flat", seed=SEED)
    assert genesis_env.observation_spec["observation"].shape[-1] == 77
    assert set(genesis_env.observation_spec.keys(True, True)) == set(mujoco_env.observation_spec.keys(True, True))
    td = genesis_env.reset()
    default = torch.as_tensor(layout.default_action(), dtype=torch.float32)[None]
    for _ in range(60):  # 1 s standing in the default pose
        td = genesis_env.step(td.set("action", default))["next"]
        assert not td["done"].any()
    assert 0.27 < td["robot", "base_height"].item() < 0.33
    assert set(td["metrics"].keys()) == set(TRACKING_METRICS)

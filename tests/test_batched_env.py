"""BatchedComposerEnv: bit-identical to a SerialEnv of ComposerWrapper, batched fast paths, errors."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
import torch
from dm_control import composer
from tensordict import TensorDict
from torchrl.envs import DoubleToFloat, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from pamp.envs import (
    BatchedComposerEnv,
    make_cart_env,
    make_composer_environment,
    make_locomotion_env,
    wrap_composer_task,
)
from pamp.envs.batched import FastComposerEnvironment, is_time_out
from pamp.physics import ArrayGather, element_addresses, sensordata_indices
from pamp.robots import LeggedManipulator, layout
from pamp.robots.legged_manipulator import RobotStateGather, _BlockOrders, force_magnitudes
from pamp.tasks.base import RobotTask, stack_rows
from pamp.tasks.cart_pushing import (
    CartCommandConfig,
    CartCurriculum,
    CartPushingConfig,
    CartPushingTask,
    CurriculumConfig,
    CurriculumStage,
)
from pamp.tasks.locomotion import LocomotionConfig, LocomotionStepReader, LocomotionTask

NUM_ENVS = 3
SEED = 5
# Short episodes and actions beyond [-1, 1] (clipped by the robot): time-outs, falls and resets
# within a couple of hundred steps, so every branch of the step is compared.
CONFIG = dataclasses.replace(LocomotionConfig(), episode_length=1.5)


def _actions(steps: int, num_envs: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(0)
    return torch.rand(steps, num_envs, layout.NUM_ACTIONS, generator=generator) * 2.4 - 1.2


def _rollout(env, actions: torch.Tensor) -> list:
    """Every reset/step output of a step_and_maybe_reset loop."""
    td = env.reset()
    records = [td.clone()]
    for action in actions:
        td["action"] = action.clone()
        stepped, td = env.step_and_maybe_reset(td)
        records.append(stepped["next"].clone())
        records.append(td.exclude("action").clone())
    return records


def _assert_identical(reference: list, other: list) -> None:
    assert len(reference) == len(other)
    for index, (a, b) in enumerate(zip(reference, other)):
        assert set(a.keys(True, True)) == set(b.keys(True, True)), index
        for key in a.keys(True, True):
            assert a[key].dtype == b[key].dtype, (index, key)
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True, msg=f"record {index} {key}")


def _serial_env(make_task, num_envs: int, time_limit: float = CONFIG.episode_length) -> TransformedEnv:
    """The former make_batched_env: a SerialEnv of ComposerWrapper, cast to float32."""
    factories = [lambda i=i: wrap_composer_task(make_task(i), time_limit) for i in range(num_envs)]
    env = TransformedEnv(SerialEnv(num_envs, factories), DoubleToFloat())
    env.set_seed(SEED)
    return env


@pytest.fixture(scope="module")
def serial_reference():
    """Rollout of the SerialEnv reference on the rough terrain (its tile heights are queried)."""
    env = _serial_env(lambda i: LocomotionTask(CONFIG, env_index=i, num_envs=NUM_ENVS), NUM_ENVS)
    actions = _actions(200, NUM_ENVS)
    records = _rollout(env, actions)
    specs = {name: getattr(env, name).clone() for name in
             ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec")}
    env.close()
    done = torch.stack([r["done"] for r in records[1::2]])
    assert done.any(0).all(), "every env should finish an episode in the reference rollout"
    truncated = torch.stack([r["truncated"] for r in records[1::2]])
    assert truncated.any() and (done & ~truncated).any(), "the reference rollout should hold time-outs and failures"
    return actions, records, specs


def test_batched_env_matches_serial_env_in_float64():
    """Without the float32 cast: composer's float64 values, reductions over envs' rows included, bit for bit."""
    make_task = lambda i: LocomotionTask(CONFIG, env_index=i, num_envs=NUM_ENVS)  # noqa: E731
    reference_env = SerialEnv(NUM_ENVS, [lambda i=i: wrap_composer_task(make_task(i), CONFIG.episode_length)
                                         for i in range(NUM_ENVS)])
    reference_env.set_seed(SEED)
    actions = _actions(40, NUM_ENVS)
    reference = _rollout(reference_env, actions)
    reference_env.close()
    assert reference[1]["reward_terms", "joint_vel"].dtype == torch.float64
    env = BatchedComposerEnv(make_task, list(range(NUM_ENVS)), CONFIG.episode_length)
    env.set_seed(SEED)
    _assert_identical(reference, _rollout_batched_hooks(LocomotionTask, env, actions, batched_resets=True))
    env.close()


@pytest.mark.parametrize("physics_threads", [1, 2])
def test_batched_env_matches_serial_env(serial_reference, physics_threads):
    actions, reference, specs = serial_reference
    env = make_locomotion_env(NUM_ENVS, config=CONFIG, seed=SEED, physics_threads=physics_threads)
    assert isinstance(env.base_env, BatchedComposerEnv)
    for name, spec in specs.items():
        assert getattr(env, name) == spec, name
    records = _rollout_batched_hooks(LocomotionTask, env, actions, batched_resets=True)
    _assert_identical(reference, records)
    assert [type(t) for t in env.tasks] == [LocomotionTask] * NUM_ENVS
    env.close()


def _rollout_batched_hooks(task_class: type, env, actions: torch.Tensor, *, batched_resets: bool = False) -> list:
    """:func:`_rollout`, checking that every step took the task's batched hooks (no silent per-env fallback) and
    its step reader where every env stepped (the steps after a step_and_maybe_reset), and with ``batched_resets``
    that every fast reset (all but the first, which binds the fast path) was observed in the task's batched pass
    (none through the per-env observables)."""
    calls = {"before": 0, "after": 0, "reset": 0, "reset_envs": 0, "per_env_reset": 0, "read": 0}
    before, after = task_class.batched_before_step, task_class.batched_after_step
    reset, per_env_reset = task_class.batched_reset_observations, FastComposerEnvironment._observe_reset

    def count(kind, method, size=None):
        def wrapped(*args, **kwargs):
            result = method(*args, **kwargs)
            calls[kind] += result is not False and result is not None
            calls["read"] += kind == "after" and kwargs.get("reader") is not None
            if size is not None:
                calls[size] += len(args[0])
            return result
        return wrapped

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(task_class, "batched_before_step", count("before", before))
        patch.setattr(task_class, "batched_after_step", count("after", after))
        patch.setattr(task_class, "batched_reset_observations", count("reset", reset, size="reset_envs"))
        patch.setattr(FastComposerEnvironment, "_observe_reset", count("per_env_reset", per_env_reset))
        records = _rollout(env, actions)
    assert calls["before"] > 0 and calls["after"] == calls["before"] == calls["read"], calls
    if batched_resets:
        assert calls["per_env_reset"] == 0, calls
        if any(record["done"].any() for record in records[1::2]):  # some episode ended: its env reset
            assert calls["reset_envs"] > 0, calls
    return records


#: Stage 2 with half-second episodes and commands resampled every 0.1-0.2 s (randomization and
#: observation noise on): time-outs, failures and resampling within a hundred steps.
CART_CONFIG = CartPushingConfig(commands=CartCommandConfig(resampling_time=(0.1, 0.2)))
CART_STAGES = CurriculumConfig(stages=(CurriculumStage("short", episode_length=0.5, max_yaw_rate=0.8),))
#: Two stages; the shared curriculum moves on at its second finished episode, so envs reset together see
#: different stages (a batched reset must report each env's stage as of its own reset).
CART_TWO_STAGES = CurriculumConfig(
    stages=(CART_STAGES.stages[0], CurriculumStage("straight", episode_length=0.5, max_yaw_rate=0.0)),
    window=2, min_success_rate=0.0,
)


def _cart_sources(num_envs: int) -> list:
    """External command sources, one per env: beyond the policy range at times (clipped and counted)."""
    return [lambda pose, k=k: (0.4 * k + pose.x, 0.5 * np.sin(pose.yaw)) for k in range(num_envs)]


@pytest.mark.parametrize("commands, physics_threads", [("sampled", 1), ("external", 2)])
def test_batched_cart_env_matches_per_env_composer_steps(commands, physics_threads):
    """The cart task's batched hooks give the SerialEnv-of-composer rollout bit for bit, resets included (with a
    shared curriculum that moves on while envs reset together)."""
    actions = _actions(100, NUM_ENVS)
    sources = _cart_sources(NUM_ENVS) if commands == "external" else [None] * NUM_ENVS
    curriculum = CartCurriculum(CART_TWO_STAGES)  # shared by the envs, as make_cart_env shares one
    reference_env = _serial_env(
        lambda i: CartPushingTask(CART_CONFIG, curriculum=curriculum, command_source=sources[i]), NUM_ENVS,
        CART_TWO_STAGES.max_episode_length,
    )
    reference = _rollout(reference_env, actions)
    reference_env.close()
    steps = reference[1::2]
    assert torch.stack([r["terminated"] for r in steps]).any(), "the reference rollout should include a failure"
    assert torch.stack([r["truncated"] for r in steps]).any(), "the reference rollout should include a time-out"
    stages = torch.cat([r["curriculum_stage"].flatten() for r in steps])
    assert {0.0, 1.0} <= set(stages.tolist()), "the curriculum should move on within the rollout"

    env = make_cart_env(NUM_ENVS, config=CART_CONFIG, curriculum=CartCurriculum(CART_TWO_STAGES), seed=SEED,
                        physics_threads=physics_threads, command_source=None if commands == "sampled" else sources)
    assert isinstance(env.base_env, BatchedComposerEnv)
    records = _rollout_batched_hooks(CartPushingTask, env, actions, batched_resets=True)
    _assert_identical(reference, records)
    assert ("reward_terms", "feet_slide") in records[1].keys(True, True)
    if commands == "external":
        assert any(r["commands", "num_clipped"].sum() > 0 for r in steps)
    env.close()


def test_batched_cart_resets_report_each_envs_curriculum_stage():
    """Envs that time out together reset in one batched pass; the shared curriculum moves on at the second
    one's reset, so the first still reports stage 0, as env-by-env resets report it."""
    actions = torch.zeros(40, NUM_ENVS, layout.NUM_ACTIONS)  # the default pose: every episode times out
    curriculum = CartCurriculum(CART_TWO_STAGES)
    reference_env = _serial_env(lambda i: CartPushingTask(CART_CONFIG, curriculum=curriculum), NUM_ENVS,
                                CART_TWO_STAGES.max_episode_length)
    reference = _rollout(reference_env, actions)
    reference_env.close()
    stages = [r["curriculum_stage"].flatten().tolist() for r in reference[2::2]]
    assert [0.0] + [1.0] * (NUM_ENVS - 1) in stages
    env = make_cart_env(NUM_ENVS, config=CART_CONFIG, curriculum=CartCurriculum(CART_TWO_STAGES), seed=SEED)
    _assert_identical(reference, _rollout_batched_hooks(CartPushingTask, env, actions, batched_resets=True))
    env.close()


def test_mixed_batched_and_per_env_resets_start_the_episodes_in_order():
    """An env with a corruptor (per-env path) among batched ones: the envs that reset together start their episodes
    in env order, so the shared curriculum moves on at the same env's reset as env by env."""
    actions = torch.zeros(40, NUM_ENVS, layout.NUM_ACTIONS)  # every episode times out, all together
    curriculum = CartCurriculum(CART_TWO_STAGES)
    reference_env = _serial_env(lambda i: CartPushingTask(CART_CONFIG, curriculum=curriculum), NUM_ENVS,
                                CART_TWO_STAGES.max_episode_length)
    reference = _rollout(reference_env, actions)
    reference_env.close()
    env = make_cart_env(NUM_ENVS, config=CART_CONFIG, curriculum=CartCurriculum(CART_TWO_STAGES), seed=SEED)
    # On env 0: the curriculum moves on at env 1's reset, which a batched pass run first would move to env 2's.
    env.tasks[0].observables["commands/lin_vel"].corruptor = lambda value, random_state: value
    records = _rollout(env, actions)
    assert [e.batchable for e in env.base_env.composer_envs] == [False] + [True] * (NUM_ENVS - 1)
    _assert_identical(reference, records)
    env.close()


def test_envs_stepped_after_their_episode_ended_reset_in_the_step_as_composer_does():
    """``step`` without TorchRL's reset: an env whose episode ended resets inside the next step (composer's
    step-through reset, reward 0, not done), the batched observations included."""
    actions = torch.zeros(40, NUM_ENVS, layout.NUM_ACTIONS)
    curriculum = CartCurriculum(CART_TWO_STAGES)
    reference_env = _serial_env(lambda i: CartPushingTask(CART_CONFIG, curriculum=curriculum), NUM_ENVS,
                                CART_TWO_STAGES.max_episode_length)
    env = make_cart_env(NUM_ENVS, config=CART_CONFIG, curriculum=CartCurriculum(CART_TWO_STAGES), seed=SEED)
    results = []
    for each in (reference_env, env):
        td, records = each.reset(), []
        for action in actions:
            stepped = each.step(td.set("action", action.clone()))
            records.append(stepped["next"].clone())
            td = step_mdp(stepped, keep_other=False)
        results.append(records)
        each.close()
    done_steps = [t for t, r in enumerate(results[0]) if r["done"].any()]
    assert done_steps and done_steps[-1] + 1 < len(actions), "some episode should end and be stepped through"
    through = results[0][done_steps[0] + 1]
    assert not through["done"].any() and (through["reward"] == 0).all()
    _assert_identical(results[0], results[1])


def test_per_env_path_matches_serial_env():
    """A task without batched hooks (the base RobotTask) goes through the per-env fast path."""
    actions = _actions(40, 2)
    reference = _rollout(_serial_env(lambda i: RobotTask(), 2), actions)
    env = TransformedEnv(
        BatchedComposerEnv(lambda i: RobotTask(), range(2), CONFIG.episode_length, dtype=torch.float32)
    )
    env.set_seed(SEED)
    assert RobotTask.batched_after_step(env.tasks, [e.hook_physics for e in env.base_env.composer_envs], ()) is None
    _assert_identical(reference, _rollout(env, actions))
    check_env_specs(env)
    env.close()


def test_partial_reset_resets_only_masked_envs():
    env = make_locomotion_env(2, terrain="flat", seed=1)
    td = env.reset()
    for action in _actions(5, 2):
        _, td = env.step_and_maybe_reset(td.set("action", action))
    before = td["observation"].clone()
    reset = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    assert not torch.equal(reset["observation"][0], before[0])
    torch.testing.assert_close(reset["observation"][1], before[1], rtol=0, atol=0)
    assert env.tasks[0].command is not None
    with pytest.raises(NotImplementedError, match="partial steps"):
        env.step(reset.set("action", torch.zeros(2, layout.NUM_ACTIONS)).set("_step", torch.tensor([True, False])))
    env.close()


def test_divergence_replay_matches_composer():
    """A MuJoCo warning in the first substep ends the step where composer's Environment.step ends it."""
    config = dataclasses.replace(CONFIG, terrain=dataclasses.replace(CONFIG.terrain, flat=True))

    def build(environment_class):
        env = make_composer_environment(LocomotionTask(config), config.episode_length,
                                        environment_class=environment_class)
        env._random_state = np.random.RandomState(3)
        return env

    reference, fast = build(composer.Environment), build(FastComposerEnvironment)
    outputs = [np.zeros(s.shape, s.dtype) for s in fast.observation_spec().values()]
    first = reference.reset()
    fast.reset_into(outputs)
    for value, output in zip(first.observation.values(), outputs):
        np.testing.assert_array_equal(value, output)
    rng = np.random.default_rng(0)
    for step in range(6):
        action = rng.uniform(-1, 1, layout.NUM_ACTIONS)
        if step == 3:  # a velocity beyond MuJoCo's limit: mj_step1 of the first substep warns and resets
            for env in (reference, fast):
                env.physics.data.qvel[8] = 1e12
        timestep = reference.step(action)
        fast.begin_step(action)
        fast.simulate(action)
        reward, discount, over = fast.finish_step(outputs)
        assert (reward, discount, over) == (timestep.reward, timestep.discount, timestep.last()), step
        for value, output in zip(timestep.observation.values(), outputs):
            np.testing.assert_array_equal(value, output)
        np.testing.assert_array_equal(reference.physics.data.qpos, fast.physics.data.qpos)
        if over:
            break
    assert step == 3 and over and discount == 0.0  # the divergent step ended the episode


def test_robot_batch_reader_matches_single_env_readers():
    env = make_composer_environment(LocomotionTask(CONFIG), CONFIG.episode_length)
    env.reset()
    for _ in range(3):
        env.step(np.zeros(layout.NUM_ACTIONS))
    physics, robot = env.physics, env.task.robot
    batch = LeggedManipulator.read_batch([robot], [physics])
    np.testing.assert_array_equal(batch.qpos[0], robot.joint_positions(physics))
    np.testing.assert_array_equal(batch.rotation[0], robot.base_rotation(physics))
    np.testing.assert_array_equal(batch.torque[0], robot.actuator_forces(physics))
    observations = batch.observations()
    for name, observable in robot.observables.as_dict(fully_qualified=False).items():
        np.testing.assert_array_equal(observations[name][0], observable(physics), err_msg=name)


def test_robot_batch_reader_rows_are_each_envs_own_read_across_stages():
    """One batch read over a stage-1 and a stage-2 env (the cart shifts the robot's ids in the model) gives each env
    the rows its own read gives, and PD targets written as a batch are those written env by env."""
    envs = [make_composer_environment(LocomotionTask(CONFIG), CONFIG.episode_length),
            make_composer_environment(CartPushingTask(CART_CONFIG, curriculum=CartCurriculum(CART_STAGES)),
                                      CART_STAGES.max_episode_length)]
    rng = np.random.default_rng(0)
    for steps, env in zip((3, 5), envs):
        env.reset()
        for _ in range(steps):
            env.step(rng.uniform(-1.0, 1.0, layout.NUM_ACTIONS))
    robots, physics = [env.task.robot for env in envs], [env.physics for env in envs]
    assert physics[0].model.nq != physics[1].model.nq  # the cart's joints: different ids, same ordering
    batch = LeggedManipulator.read_batch(robots, physics)
    for field in dataclasses.fields(batch):  # C-ordered, as np.stack of the rows would be: row sums round alike
        assert getattr(batch, field.name).flags.c_contiguous, field.name
    for k, (robot, env_physics) in enumerate(zip(robots, physics)):
        single_readers = {
            "qpos": robot.joint_positions, "qvel": robot.joint_velocities, "rotation": robot.base_rotation,
            "base_position": robot.base_position, "gyro": robot.base_angular_velocity,
            "velocimeter": robot.base_linear_velocity, "foot_force": robot.foot_contact_forces,
            "ee_pos": lambda p: robot.ee_pose_in_base(p)[0], "ee_quat": lambda p: robot.ee_pose_in_base(p)[1],
            "torque": robot.actuator_forces, "foot_position": lambda p: p.bind(robot.foot_geoms).xpos,
        }
        assert set(single_readers) == {field.name for field in dataclasses.fields(batch)}
        for name, read in single_readers.items():
            np.testing.assert_array_equal(getattr(batch, name)[k], read(env_physics), err_msg=f"env {k} {name}")
    actions = rng.uniform(-1.0, 1.0, (2, layout.NUM_ACTIONS))
    LeggedManipulator.apply_action_batch(robots, physics, actions)
    batched_ctrl = [p.data.ctrl.copy() for p in physics]
    for robot, env_physics, action, ctrl in zip(robots, physics, actions, batched_ctrl):
        env_physics.data.ctrl[:] = 0.0
        robot.apply_action(env_physics, action)
        np.testing.assert_array_equal(env_physics.data.ctrl, ctrl)


def test_robot_state_gather_reads_what_read_batch_reads_as_the_physics_move():
    """One gather over a stage-1 and a stage-2 env (different ids in their models), built once, reads what read_batch
    reads (C-ordered arrays) at every later step (it reads the live arrays), and writes the PD targets that
    apply_action writes."""
    envs = [make_composer_environment(LocomotionTask(CONFIG), CONFIG.episode_length),
            make_composer_environment(CartPushingTask(CART_CONFIG, curriculum=CartCurriculum(CART_STAGES)),
                                      CART_STAGES.max_episode_length)]
    rng = np.random.default_rng(1)
    for env in envs:
        env.reset()
    robots, physics = [env.task.robot for env in envs], [env.physics for env in envs]
    gather = RobotStateGather(robots, physics)
    for _ in range(3):
        for env in envs:
            env.step(rng.uniform(-1.0, 1.0, layout.NUM_ACTIONS))
        expected, read = LeggedManipulator.read_batch(robots, physics), gather.read()
        assert np.abs(expected.qvel).max() > 0  # the robots move between reads
        for field in dataclasses.fields(expected):
            value = getattr(read, field.name)
            assert value.flags.c_contiguous, field.name
            np.testing.assert_array_equal(value, getattr(expected, field.name), err_msg=field.name)
    actions = rng.uniform(-1.0, 1.0, (2, layout.NUM_ACTIONS))
    LeggedManipulator.apply_action_batch(robots, physics, actions, ctrl=gather.ctrl)  # the one-pass write
    assert all(env_physics.is_dirty for env_physics in physics)
    written = [env_physics.data.ctrl.copy() for env_physics in physics]
    for robot, env_physics, action, ctrl in zip(robots, physics, actions, written):
        env_physics.data.ctrl[:] = 0.0
        robot.apply_action(env_physics, action)
        np.testing.assert_array_equal(env_physics.data.ctrl, ctrl)
    with pytest.raises(ValueError, match="one physics per robot"):
        RobotStateGather(robots, physics[:1])


def test_array_gather_reads_strided_blocks_of_several_arrays_live():
    values, more = np.arange(12.0).reshape(3, 4), np.arange(100.0, 106.0)
    gather = ArrayGather([[element_addresses(values[:, 1]), element_addresses(more[::2])],
                          [element_addresses(values[0, :3]), element_addresses(more[3:])]], owners=[values, more])
    first, second = gather.read()
    np.testing.assert_array_equal(first, [[1.0, 5.0, 9.0], [0.0, 1.0, 2.0]])
    np.testing.assert_array_equal(second, [[100.0, 102.0, 104.0], [103.0, 104.0, 105.0]])
    values[0, 1] = -1.0  # the gather reads the arrays as they are now
    np.testing.assert_array_equal(gather.read()[0], [[-1.0, 5.0, 9.0], [0.0, -1.0, 2.0]])
    with pytest.raises(ValueError, match="env 1's blocks have shapes"):
        ArrayGather([[element_addresses(values[:, 1])], [element_addresses(values[0])]], owners=[values])
    with pytest.raises(TypeError, match="float64 values, not float32"):
        element_addresses(values.astype(np.float32))


def test_batched_env_keeps_its_step_reader_until_a_reset_recompiles():
    """The stage-1 step reader (in the env's step context) is built once and kept across steps and resets; a reset
    that recompiles an env's model (a new MjData) makes the env build a new one, which reads the new MjData."""
    env = BatchedComposerEnv(lambda i: LocomotionTask(CONFIG), [0, 1], CONFIG.episode_length)
    env.set_seed(SEED)
    td = env.reset()
    zeros = torch.zeros(2, layout.NUM_ACTIONS, dtype=torch.float64)
    for _ in range(2):
        td["action"] = zeros
        _, td = env.step_and_maybe_reset(td)
    reader = env._context.reader
    assert isinstance(reader, LocomotionStepReader)
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))  # no recompile
    td["action"] = zeros
    env.step(td)
    assert env._context.reader is reader
    recompiling = env._envs[1]
    old_data = recompiling.hook_physics.data.ptr
    recompiling._recompile_mjcf_every_episode = True
    env.reset(TensorDict({"_reset": torch.tensor([[False], [True]])}, batch_size=[2]))
    assert recompiling.hook_physics.data.ptr is not old_data and env._context is None
    td["action"] = zeros
    stepped = env.step(td)["next"]
    assert env._context.reader is not reader
    env.set_seed(SEED)  # new random states: the context, which holds them, is dropped
    assert env._context is None
    robot = recompiling.task.robot
    expected = robot.joint_positions(recompiling.hook_physics) - layout.DEFAULT_JOINT_POS
    np.testing.assert_array_equal(stepped[robot.mjcf_model.model, "joint_pos"][1].numpy(), expected)
    env.close()


def test_robot_batch_reader_refuses_robots_whose_models_order_them_differently(monkeypatch):
    envs = [make_composer_environment(RobotTask(), 1.0) for _ in range(2)]
    robots, physics = [env.task.robot for env in envs], [env.physics for env in envs]
    LeggedManipulator.read_batch(robots, physics)  # caches each robot's views
    views = robots[1]._views(physics[1])
    other = _BlockOrders.interned({**views.spans.orders, "feet": (1, 0, 2, 3)})
    monkeypatch.setattr(robots[1], "_data_views", dataclasses.replace(views, spans=other))
    with pytest.raises(ValueError, match="robot 1's model orders its joints"):
        LeggedManipulator.read_batch(robots, physics)
    with pytest.raises(ValueError, match="robot 1's model orders its joints"):
        LeggedManipulator.apply_action_batch(robots, physics, np.zeros((2, layout.NUM_ACTIONS)))


def test_block_orders_put_rows_in_pamps_order_and_back():
    orders = _BlockOrders.interned({"joints": (2, 0, 1), "feet": (0, 1)})
    assert _BlockOrders.interned({"feet": (0, 1), "joints": (2, 0, 1)}) is orders
    block = np.array([[10.0, 11.0, 12.0], [20.0, 21.0, 22.0]])  # (envs, block rows)
    np.testing.assert_array_equal(orders.reorder(block, "joints"), [[12.0, 10.0, 11.0], [22.0, 20.0, 21.0]])
    np.testing.assert_array_equal(orders.to_block(orders.reorder(block, "joints"), "joints"), block)
    assert orders.reorder(block, "feet") is block and orders.to_block(block, "feet") is block  # no gather
    feet = np.arange(2 * 3 * 2.0).reshape(2, 3, 2)  # (envs, block rows, xyz-like)
    assert orders.reorder(feet, "joints").flags.c_contiguous
    np.testing.assert_array_equal(orders.reorder(feet, "joints")[:, 0], feet[:, 2])


@pytest.mark.parametrize("discount", [1.0, 1.0 - 5e-6, 1.0 + 1e-5, 1.0 - 2e-5, 0.99, 0.0, np.nan, np.inf,
                                      1.0 + 1.001e-5, np.nextafter(1.0 + 1.001e-5, 2.0), 1.0 - 1.001e-5,
                                      np.nextafter(1.0 - 1.001e-5, 0.0)])
def test_time_out_reading_is_torchrls_isclose(discount):
    assert is_time_out(discount) == bool(np.isclose(discount, 1))
    values = np.array([discount, 1.0, 0.0])
    np.testing.assert_array_equal(is_time_out(values), np.isclose(values, 1))


def test_stack_rows_is_np_stack():
    rows = [np.arange(3.0) + k for k in range(4)]
    stacked = stack_rows(rows)
    np.testing.assert_array_equal(stacked, np.stack(rows))
    assert stacked.dtype == np.float64 and stacked.shape == (4, 3)
    assert not np.shares_memory(stacked, rows[0])
    assert stack_rows([np.array([True, False])] * 2).dtype == bool
    with pytest.raises(ValueError):
        stack_rows([np.zeros(3), np.zeros(2)])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="env_indices"):
        BatchedComposerEnv(lambda i: RobotTask(), [], 1.0)
    with pytest.raises(ValueError, match="dtype"):
        BatchedComposerEnv(lambda i: RobotTask(), [0], 1.0, dtype=torch.float16)
    with pytest.raises(ValueError, match="num_workers"):
        make_locomotion_env(2, num_workers=2)
    robots, physics = [], []
    for _ in range(2):
        env = make_composer_environment(RobotTask(), 1.0)
        robots.append(env.task.robot)
        physics.append(env.physics)
    actions = np.zeros((2, layout.NUM_ACTIONS))
    actions[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"env 1 .*indices \[4\]"):
        LeggedManipulator.apply_action_batch(robots, physics, actions)


@pytest.mark.slow
def test_parallel_env_matches_in_process_env():
    """Two worker processes of two envs each: the same rollout as one in-process env of four."""
    actions = _actions(150, 4)
    reference_env = make_locomotion_env(4, config=CONFIG, seed=SEED)
    reference = _rollout(reference_env, actions)
    reference_env.close()
    env = make_locomotion_env(4, config=CONFIG, seed=SEED, parallel=True, num_workers=2)
    assert env.batch_size == torch.Size([4])
    _assert_identical(reference, _rollout(env, actions))
    check_env_specs(env)
    env.close()


# -- acc_refresh=False: acceleration-stage quantities of the last substep -------------------------------------

#: Output keys computed from acceleration-stage quantities (foot contact-force sensors, actuator forces): the only
#: ones that may differ between the two acc_refresh modes.
ACC_STAGE_KEYS = {
    ("robot", "foot_contact_force"), ("reward_terms", "torque"), ("reward_terms", "mechanical_power"),
    ("reward_terms", "foot_contact_force"), ("reward_terms", "feet_slide"), ("reward_terms", "feet_air_time"),
    ("reward_terms", "diagonal_contact_mismatch"), ("reward_terms", "trot_stance"), ("reward_terms", "swing_height_shortfall"),
    "reward",
}
_INTEGRATION_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def _acc_stage(model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
    """The acceleration-stage arrays the tasks read: contact-force sensors, actuator forces, qacc."""
    contact = np.flatnonzero(model.sensor_type == mujoco.mjtSensor.mjSENS_CONTACT)
    entries = sensordata_indices(model, contact)
    return {"foot_force": np.array(data.sensordata[entries]),
            "actuator_force": np.array(data.actuator_force), "qacc": np.array(data.qacc)}


def _replay(model: mujoco.MjModel, state: np.ndarray, ctrl: np.ndarray | None, substeps: int) -> mujoco.MjData | None:
    """A fresh MjData at ``state`` with ``ctrl``, stepped by raw ``mj_step`` ``substeps`` times (None without ctrl)."""
    if ctrl is None:
        return None
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state, _INTEGRATION_STATE)
    data.ctrl[:] = ctrl
    mujoco.mj_step(model, data, substeps)
    return data


def test_mj_step1_leaves_the_acc_stage_arrays_alone():
    """acc_refresh=False relies on it: after ``mj_step2``, ``mj_step1`` rewrites none of the arrays the tasks read
    (acceleration-stage sensors, actuator forces, qacc), so the last substep's solve stays readable."""
    env = make_locomotion_env(2, config=CONFIG, seed=SEED, acc_refresh=False)
    env.reset()
    physics = env.base_env.composer_envs[0].physics
    model, data = physics.model.ptr, physics.data.ptr
    acc_sensors = np.flatnonzero(model.sensor_needstage == mujoco.mjtStage.mjSTAGE_ACC)
    entries = sensordata_indices(model, acc_sensors)
    assert len(acc_sensors) == 4, "the four foot contact-force sensors"
    rng = np.random.default_rng(0)
    for substep in range(300):
        data.ctrl[:] = rng.uniform(model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1])
        mujoco.mj_step2(model, data)
        before = (data.sensordata[entries].copy(), data.actuator_force.copy(), data.qacc.copy())
        mujoco.mj_step1(model, data)
        for name, old, new in zip(("sensors", "actuator_force", "qacc"), before,
                                  (data.sensordata[entries], data.actuator_force, data.qacc)):
            np.testing.assert_array_equal(new, old, err_msg=f"substep {substep}: mj_step1 changed {name}")
    assert data.ncon > 0  # the robot fell or stood: contacts were solved
    env.close()


def test_without_acc_refresh_acc_stage_is_the_last_solver_pass():
    """acc_refresh=False: every step, resets between them included, gives the raw ``mj_step`` x4 positions,
    and the contact-force sensors, actuator forces and qacc of its 4th substep's solve (not of the final state)."""
    env = make_locomotion_env(2, config=CONFIG, seed=SEED, acc_refresh=False)
    assert env.base_env.acc_refresh is False
    composer_env = env.base_env.composer_envs[0]
    physics = composer_env.physics
    model, data = physics.model.ptr, physics.data.ptr
    substeps = composer_env.task.physics_steps_per_control_step
    state = np.empty(mujoco.mj_stateSize(model, _INTEGRATION_STATE))
    td, resets, after_reset = env.reset(), 0, True
    for t, action in enumerate(_actions(120, 2)):
        mujoco.mj_getState(model, data, state, _INTEGRATION_STATE)  # after the previous step
        stepped, td = env.step_and_maybe_reset(td.set("action", action))
        done = bool(stepped["next", "done"][0])
        replay = _replay(model, state, None if done or after_reset else np.array(data.ctrl), substeps)
        # A reset leaves derived arrays of its last mj_forward (composer's reset, in both modes), which a
        # replay from the integration state cannot rebuild: the step after a reset is not replayed.
        after_reset = done
        if replay is None:
            resets += done  # env 0 was reset after its step: its data now holds the new episode
            continue
        assert not physics.is_dirty  # the task's readers must not recompute the acceleration stage
        np.testing.assert_array_equal(data.qpos, replay.qpos, err_msg=f"step {t}")
        np.testing.assert_array_equal(data.qvel, replay.qvel, err_msg=f"step {t}")
        for name, value in _acc_stage(model, replay).items():
            np.testing.assert_array_equal(_acc_stage(model, data)[name], value, err_msg=f"step {t}: {name}")
        replay_forces = force_magnitudes(_acc_stage(model, replay)["foot_force"].reshape(-1, 3))
        torch.testing.assert_close(stepped["next", "robot", "foot_contact_force"][0],
                                   torch.from_numpy(replay_forces).float(), rtol=0, atol=0)
        # The default mode's values are the final state's: another solve, so other numbers.
        mujoco.mj_forward(model, replay)
        assert not np.array_equal(_acc_stage(model, replay)["actuator_force"], data.actuator_force), t
    assert resets > 0, "env 0 should end an episode (and step on from a reset) within the rollout"
    env.close()


@pytest.mark.parametrize("stage", ["locomotion", "cart"])
def test_without_acc_refresh_only_acc_stage_outputs_differ(stage):
    """Same seed and actions, resets included: every output but the acceleration-stage ones is bit-identical."""
    actions = _actions(150 if stage == "locomotion" else 100, NUM_ENVS)
    records = {}
    for acc_refresh in (True, False):
        if stage == "locomotion":
            env = make_locomotion_env(NUM_ENVS, config=CONFIG, seed=SEED, acc_refresh=acc_refresh)
        else:
            env = make_cart_env(NUM_ENVS, config=CART_CONFIG, curriculum=CartCurriculum(CART_STAGES), seed=SEED,
                                acc_refresh=acc_refresh)
        records[acc_refresh] = _rollout(env, actions)
        env.close()
    default, fast = records[True], records[False]
    assert torch.stack([r["done"] for r in default[1::2]]).any()
    differing = set()
    for index, (a, b) in enumerate(zip(default, fast)):
        assert set(a.keys(True, True)) == set(b.keys(True, True)), index
        for key in a.keys(True, True):
            if not torch.equal(a[key], b[key]):
                differing.add(key)
    assert differing <= ACC_STAGE_KEYS, differing - ACC_STAGE_KEYS
    assert {("reward_terms", "foot_contact_force"), ("reward_terms", "torque")} <= differing


def test_without_acc_refresh_standing_feet_carry_the_weight_and_lag_one_substep():
    """A standing robot: the feet carry m g (tests/test_robot.py's check), and the actuator
    forces trail the default mode's by about one substep (a quarter of their change per control step)."""
    config = dataclasses.replace(CONFIG, episode_length=20.0, terrain=dataclasses.replace(CONFIG.terrain, flat=True))
    action = torch.as_tensor(layout.default_action(), dtype=torch.float32).expand(2, -1)
    torques, outputs = {}, {}
    for acc_refresh in (True, False):
        env = make_locomotion_env(2, config=config, seed=SEED, acc_refresh=acc_refresh)
        robots, physics = [task.robot for task in env.tasks], [e.physics for e in env.base_env.composer_envs]
        td, history = env.reset(), []
        for _ in range(120):  # 0.5 s
            stepped, td = env.step_and_maybe_reset(td.set("action", action.clone()))
            history.append(np.stack([r.actuator_forces(p) for r, p in zip(robots, physics)]))
        assert not stepped["next", "done"].any()
        torques[acc_refresh], outputs[acc_refresh] = np.array(history), stepped["next"]
        if not acc_refresh:
            for k, (robot, env_physics) in enumerate(zip(robots, physics)):
                mass = float(np.sum(env_physics.bind(robot.mjcf_model.find_all("body")).mass))
                weight = mass * float(np.linalg.norm(env_physics.model.opt.gravity))
                # Net force magnitudes: their vertical parts carry m g, the friction that holds the splayed
                # (randomized) stance adds a little, so the sum lies within [0.98, 1.1] m g.
                total = stepped["next", "robot", "foot_contact_force"][k].sum().item()
                assert 0.98 * weight <= total <= 1.1 * weight, (k, total, weight)
                # The vertical parts alone carry m g within 5 % (the sensors' net forces are world-aligned;
                # with geom1 = the foot, MuJoCo reports them pointing down, measured).
                vectors = _acc_stage(env_physics.model.ptr, env_physics.data.ptr)["foot_force"].reshape(-1, 3)
                np.testing.assert_allclose(-vectors[:, 2].sum(), weight, rtol=0.05, err_msg=f"env {k}")
        env.close()
    torch.testing.assert_close(outputs[True]["observation"], outputs[False]["observation"], rtol=0, atol=0)
    lag = np.abs(torques[False] - torques[True])[40:]  # once standing (the first steps settle the robot)
    per_control_step = np.abs(np.diff(torques[True], axis=0))[39:]
    assert lag.max() > 0
    assert np.median(lag) < 0.5 * np.median(per_control_step), (np.median(lag), np.median(per_control_step))


def test_hooks_added_after_the_first_reset_run_or_are_refused():
    """The first reset decides the fast and batched paths from the hooks: a later step hook takes the env off the
    batched path and runs; a later substep hook, which the fast path would skip, is refused."""
    env = make_locomotion_env(2, config=CONFIG, seed=SEED)
    td = env.reset()
    composer_env = env.base_env.composer_envs[0]
    assert composer_env.batchable
    calls = []
    composer_env.add_extra_hook("after_step", lambda physics, random_state: calls.append(1))
    assert not composer_env.batchable
    env.step(td.set("action", torch.zeros(2, layout.NUM_ACTIONS)))
    assert calls == [1]
    with pytest.raises(RuntimeError, match="add_extra_hook\\('before_substep', ...\\) after the first reset"):
        composer_env.add_extra_hook("before_substep", lambda physics, action, random_state: None)
    env.close()


def test_bad_acc_refresh_is_named():
    with pytest.raises(ValueError, match="acc_refresh='off'"):
        BatchedComposerEnv(lambda i: RobotTask(), [0], 1.0, acc_refresh="off")
    with pytest.raises(ValueError, match="acc_refresh=0"):
        make_locomotion_env(2, acc_refresh=0)
    with pytest.raises(ValueError, match="acc_refresh=False needs a BatchedComposerEnv"):
        make_locomotion_env(1, acc_refresh=False)
    with pytest.raises(ValueError, match="acc_refresh=False is a MuJoCo option"):
        make_cart_env(1, engine="genesis", acc_refresh=False)
    env = make_composer_environment(RobotTask(), 1.0, environment_class=FastComposerEnvironment)
    with pytest.raises(ValueError, match="acc_refresh=None"):
        env.acc_refresh = None
    env.close()


def test_fast_path_reset_refuses_composers_step_until_composer_resets():
    """After a fast-path reset composer's observation buffers are stale: its own step() says so."""
    env = make_locomotion_env(2, terrain="flat", render_meshes=False, seed=SEED)
    env.reset()
    env.reset()  # the second reset takes the fast path (the first binds it)
    composer_env = env.base_env.composer_envs[0]
    action = layout.default_action()
    with pytest.raises(RuntimeError, match="fast path"):
        composer_env.step(action)
    first = composer_env.reset()
    assert composer_env.step(action).observation["observation"].shape == first.observation["observation"].shape
    env.close()


def test_fast_path_reset_falls_back_when_observables_change_and_keeps_reset_forward_unless_opted_in(monkeypatch):
    """The fast reset runs only while the observables are those it was bound with; the reset state's forward is
    skipped only for tasks that read through bindings."""
    env = make_locomotion_env(2, terrain="flat", render_meshes=False, seed=SEED)
    composer_env = env.base_env.composer_envs[0]
    calls = {"fast": 0, "composer": 0, "reset_context": 0}
    fast, composer_reset = FastComposerEnvironment._initialize_fast, FastComposerEnvironment.reset

    def counting(kind, method, owner=composer_env):
        def wrapped(self, *args):
            if self is owner:
                calls[kind] += 1
            return method(self, *args)
        return wrapped

    monkeypatch.setattr(FastComposerEnvironment, "_initialize_fast", counting("fast", fast))
    monkeypatch.setattr(FastComposerEnvironment, "reset", counting("composer", composer_reset))
    env.reset()
    env.reset()
    assert calls == {"fast": 1, "composer": 1, "reset_context": 0}
    # A corruptor added between episodes: composer's reset (which applies it), then the fast path again.
    observable = composer_env.task.observables["commands/lin_vel"]
    observable.corruptor = lambda value, random_state: value
    env.reset()
    assert calls["composer"] == 2 and calls["fast"] == 1
    env.reset()
    assert calls["fast"] == 2
    # A task that does not promise binding-only reads keeps Physics.reset_context (both forwards).
    physics = composer_env._physics  # composer hands out a weak proxy; the class is the real one's
    monkeypatch.setattr(LocomotionTask, "RESET_READS_THROUGH_BINDINGS", False)
    monkeypatch.setattr(type(physics), "reset_context", counting("reset_context", type(physics).reset_context, physics))
    env.reset()
    assert calls["fast"] == 3 and calls["reset_context"] == 1
    env.close()

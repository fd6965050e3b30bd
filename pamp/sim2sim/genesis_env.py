"""TorchRL envs whose dynamics run in Genesis, with the MuJoCo task's MDP unchanged.

How one implementation of the MDP serves both engines. Every env ``k`` keeps a *twin*: the very
composer task that ``pamp.envs.make_cart_env`` (or ``make_locomotion_env``) builds, with its compiled
MuJoCo model, but MuJoCo never integrates it. Per control step:

1. the twin's ``before_step`` validates the action and writes the PD targets (``ctrl``), exactly as in
   MuJoCo; the targets go to Genesis's position controllers;
2. Genesis simulates 4 substeps of 1/240 s for all envs at once;
3. Genesis's state (:class:`~pamp.sim2sim.state.EngineState`) is written into the twin's MuJoCo data and
   ``mj_forward`` recomputes poses, sensors and contacts of that state (no integration);
4. the twin's ``after_step`` and observables compute the observation, reward terms, metrics,
   terminations and the next command (sampled, or from the external command source).

Resets run the twin's own ``initialize_episode`` (curriculum, the robot holding the handle through
MuJoCo's IK, the first command) and copy the resulting state into Genesis. Observation layout, action
layout, command interface, reset distribution, terminations and metrics are therefore those of the
MuJoCo env by construction, and the output keys and specs are the MuJoCo env's (float32 after
``DoubleToFloat``, as ``make_cart_env``).

What stays simulator specific: the dynamics (all of it Genesis's) and the contact quantities that the
twin reads from MuJoCo's collision pass on Genesis's state: the foot contact forces of the
``foot_contact_force`` / ``feet_slide`` reward terms, the trunk-ground contact of the fall termination,
and the jaw-handle distance of the grasp check (both geometric: they depend on the state only).

Domain randomization of physical parameters (masses, friction, PD gains, pushes, cart mass and wheel
damping) is not transferred to Genesis: the envs require ``config.randomization.enabled=False`` and
simulate the nominal robot and cart.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np
import torch
from dm_control import composer
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.envs import DoubleToFloat, EnvBase, TransformedEnv

from pamp import physics as pamp_physics
from pamp.envs.batched import (FastComposerEnvironment, allocate_step_buffers, record_step_outcome,
                               set_batched_specs)
from pamp.envs.cart import _per_env_sources
from pamp.envs.composer_wrapper import ComposerWrapper, nest_by_separator
from pamp.envs.factory import make_composer_environment
from pamp.sim2sim.genesis_scene import GenesisScene, require_genesis
from pamp.sim2sim.state import EngineState, MujocoStateIndex, read_mujoco_state, write_mujoco_state
from pamp.tasks.cart_pushing import CartCurriculum, CartPushingConfig, CartPushingTask, CommandCallable
from pamp.tasks.locomotion import LocomotionConfig, LocomotionTask
from pamp.tasks.randomization import RandomizationConfig

__all__ = [
    "GenesisMirrorEnv",
    "check_policy_observation_size",
    "make_genesis_cart_env",
    "make_genesis_locomotion_env",
    "policy_observation_size",
]

#: The nominal stage-2 MDP (parameter randomization off), the Genesis cart env's default config.
NOMINAL_CART_CONFIG = CartPushingConfig(randomization=RandomizationConfig(enabled=False))


def _require_nominal(randomization: RandomizationConfig, owner: str) -> None:
    if randomization.enabled:
        raise ValueError(
            f"{owner}.randomization.enabled=True: the Genesis env does not transfer the randomized physical "
            "parameters (masses, friction, PD gains, pushes) to Genesis; pass a config with "
            "randomization=RandomizationConfig(enabled=False)"
        )


class GenesisMirrorEnv(EnvBase):
    """``n_envs`` pamp composer tasks whose physics is one batched Genesis scene (batch size ``[n_envs]``).

    Outputs are float64 with the keys and specs of :class:`~pamp.envs.ComposerWrapper` for the same
    task, stacked over envs. Seeding follows :class:`~pamp.envs.BatchedComposerEnv` (env ``k`` gets
    the ``k``-th seed of TorchRL's chain), so a Genesis env and a MuJoCo env made with the same seed
    start their episodes from the same states. Partial resets (``"_reset"``) reset the masked envs.
    """

    def __init__(
        self,
        make_task: Callable[[int], composer.Task],
        n_envs: int,
        time_limit: float,
        *,
        physics: str | pamp_physics.PhysicsConfig = "training",
        precision: str = "64",
        device: str | torch.device = "cpu",
    ) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs={n_envs!r} must be a positive int")
        require_genesis()  # before the MuJoCo twins are compiled: a missing extra fails fast
        super().__init__(device=device, batch_size=torch.Size([n_envs]))
        config = pamp_physics.get_physics_config(physics)
        self._twins: list[FastComposerEnvironment] = [
            make_composer_environment(make_task(i), time_limit, environment_class=FastComposerEnvironment)
            for i in range(n_envs)
        ]
        tasks = [twin.task for twin in self._twins]
        if any(task.physics_config != config for task in tasks):
            raise ValueError(f"every task must be built for physics {config.name!r}, the Genesis scene's")
        with_cart = getattr(tasks[0], "cart", None) is not None
        self._genesis = GenesisScene(n_envs, physics=config, with_cart=with_cart, precision=precision)

        self._spec_wrapper = ComposerWrapper(self._twins[0], device=device)  # owns twin 0 (closing it closes that twin)
        set_batched_specs(self, self._spec_wrapper, n_envs)

        flat_spec = self._twins[0].observation_spec()
        self._observation_names = tuple(flat_spec)
        self._observations, self._rows, self._reward, self._terminated, self._truncated = allocate_step_buffers(
            flat_spec, n_envs, self.reward_spec.shape[1:])
        self._diverged = np.zeros(n_envs, dtype=bool)
        self._state_index = [MujocoStateIndex.of(twin.task, twin.physics) for twin in self._twins]
        self._actuator_ids = [
            np.array(twin.physics.bind(twin.task.robot.actuators).element_id) for twin in self._twins
        ]
        model = self._twins[0].physics.model
        # MuJoCo clamps ctrl to the actuators' ctrlrange (the joint ranges) when it applies it; Genesis does not.
        self._ctrl_range = model.actuator_ctrlrange[self._actuator_ids[0]].copy()
        self._ctrl_range[~model.actuator_ctrllimited[self._actuator_ids[0]].astype(bool)] = (-np.inf, np.inf)
        self.is_closed = False

    # -- accessors ----------------------------------------------------------------------------------
    @property
    def tasks(self) -> list[composer.Task]:
        """The composer task of every env (the twins'), in batch order."""
        return [twin.task for twin in self._twins]

    @property
    def twins(self) -> list[FastComposerEnvironment]:
        """The MuJoCo twins (their physics holds Genesis's latest state, never integrated)."""
        return list(self._twins)

    @property
    def genesis(self) -> GenesisScene:
        """The batched Genesis scene."""
        return self._genesis

    @property
    def observation_size(self) -> int:
        """Length of the policy observation vector."""
        return int(self.observation_spec["observation"].shape[-1])

    def engine_state(self) -> EngineState:
        """Genesis's current state of every env."""
        return self._genesis.get_state()

    def load_state(self, state: EngineState, envs_idx: Sequence[int] | None = None) -> None:
        """Puts envs into a given state in Genesis and in their twins (for consistency checks).

        The twins' tasks keep their episode bookkeeping (command, targets, step count); only the
        physical state changes.
        """
        envs = list(range(self.batch_size[0])) if envs_idx is None else [int(k) for k in envs_idx]
        if state.num_envs != len(envs):
            raise ValueError(f"state holds {state.num_envs} envs, envs_idx selects {len(envs)}")
        self._genesis.set_state(state, envs)
        for j, k in enumerate(envs):
            twin = self._twins[k]
            write_mujoco_state(twin.task, twin.physics, state.row(j), self._state_index[k])

    # -- EnvBase ------------------------------------------------------------------------------------
    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seeds env ``k`` with the ``k``-th seed of TorchRL's chain from ``seed``; returns the next."""
        for twin in self._twins:
            if seed is not None:
                twin._random_state = np.random.RandomState(seed)  # what ComposerWrapper._set_seed does
                if not static_seed:
                    seed = seed_generator(seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:
        self.set_seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"GenesisMirrorEnv.reset takes no keyword arguments, got {sorted(kwargs)}")
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            to_reset = list(range(self.batch_size[0]))
        else:
            to_reset = np.flatnonzero(mask.reshape(self.batch_size[0], -1).any(-1).cpu().numpy()).tolist()
        self._reset_envs(to_reset)
        return self._output()

    def _reset_envs(self, envs: list[int]) -> None:
        """Twin resets (the MuJoCo task's reset distribution), then their states and PD targets into Genesis."""
        if not envs:
            return
        states = []
        for k in envs:
            twin = self._twins[k]
            twin.reset_into(self._rows[k])
            states.append(read_mujoco_state(twin.task, twin.physics, self._state_index[k]))
            self._reward[k] = 0.0
            self._terminated[k] = self._truncated[k] = False
            self._diverged[k] = False
        self._genesis.set_state(EngineState.stack(states), envs)
        self._genesis.set_joint_targets(np.stack([self._targets(k) for k in envs]), envs)

    def _targets(self, k: int) -> np.ndarray:
        """The PD targets the twin's task wrote into MuJoCo's ``ctrl``, clamped as MuJoCo applies them."""
        ctrl = self._twins[k].physics.data.ctrl[self._actuator_ids[k]]
        return np.clip(ctrl, self._ctrl_range[:, 0], self._ctrl_range[:, 1])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        partial = tensordict.get("_step", None)
        if partial is not None and not bool(partial.all()):
            raise NotImplementedError("GenesisMirrorEnv steps all envs together; partial steps are not supported")
        # A copy: tasks keep the action as the next step's previous action.
        actions = np.array(tensordict.get(self.action_key).detach().cpu().numpy(), dtype=np.float64)
        stepping, resetting = [], []
        for k, twin in enumerate(self._twins):
            if twin.needs_reset or self._diverged[k]:
                resetting.append(k)  # composer steps through a reset before the first / after the last step
            else:
                twin.begin_step(actions[k])
                stepping.append(k)
        if stepping:
            self._genesis.set_joint_targets(np.stack([self._targets(k) for k in stepping]), stepping)
        self._genesis.step()
        state = self._genesis.get_state()
        control_timestep = self._twins[0].task.control_timestep
        for k in stepping:
            twin, row = self._twins[k], state.row(k)
            if not all(np.isfinite(a).all() for a in (row.robot_qpos, row.robot_qvel, row.cart_qpos, row.cart_qvel)
                       if a is not None):
                # What composer does on a MuJoCo physics error: reward 0, discount 0, episode over.
                self._diverged[k] = True
                self._reward[k], self._terminated[k], self._truncated[k] = 0.0, True, False
                continue
            write_mujoco_state(twin.task, twin.physics, row, self._state_index[k])
            twin.physics.data.time += control_timestep  # composer's time limit reads physics time
            twin.run_after_step()
            twin.write_observations(self._rows[k])
            record_step_outcome(self._reward, self._terminated, self._truncated, k, *twin.step_outcome())
        self._reset_envs(resetting)  # after the Genesis step, which advanced these envs too
        return self._output(with_reward=True)

    def _output(self, *, with_reward: bool = False) -> TensorDictBase:
        arrays = zip(self._observation_names, self._observations)
        flat = {name: torch.from_numpy(array.copy()) for name, array in arrays}
        source = dict(nest_by_separator(flat))
        terminated = torch.from_numpy(self._terminated.copy())
        truncated = torch.from_numpy(self._truncated.copy())
        source.update(terminated=terminated, truncated=truncated, done=terminated | truncated)
        if with_reward:
            source["reward"] = torch.from_numpy(self._reward.copy())
        return TensorDict(source, batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Closes the twins (Genesis scenes live until the process ends)."""
        if self.is_closed:
            return
        for twin in self._twins[1:]:
            twin.close()
        self._spec_wrapper.close(raise_if_closed=False)
        self.is_closed = True


# ================================================================================================ factories


def make_genesis_cart_env(
    n_envs: int = 1,
    *,
    physics: str | pamp_physics.PhysicsConfig = "training",
    config: CartPushingConfig | None = None,
    curriculum: CartCurriculum | None = None,
    seed: int | None = 0,
    device: str | torch.device = "cpu",
    command_source: CommandCallable | Sequence[CommandCallable] | None = None,
    precision: str = "64",
) -> EnvBase:
    """The stage-2 cart env of :func:`pamp.envs.make_cart_env`, simulated by Genesis (batch ``[n_envs]``).

    Same keys, specs, command interface (``command_source``: one callable for one env, or one per env),
    reset distribution, terminations and metrics as the MuJoCo env for the same ``config`` (default:
    :data:`NOMINAL_CART_CONFIG`; parameter randomization must be off, see the module docstring). Raises
    :class:`~pamp.sim2sim.GenesisNotInstalledError` without the ``genesis`` extra.
    """
    config = config if config is not None else NOMINAL_CART_CONFIG
    if not isinstance(config, CartPushingConfig):
        raise TypeError(f"config must be a CartPushingConfig, got {type(config).__name__}")
    _require_nominal(config.randomization, "CartPushingConfig")
    curriculum = curriculum if curriculum is not None else CartCurriculum()
    if not isinstance(curriculum, CartCurriculum):
        raise TypeError(f"curriculum must be a CartCurriculum, got {type(curriculum).__name__}")
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs={n_envs!r} must be a positive int")
    sources = _per_env_sources(command_source, n_envs)
    physics_config = pamp_physics.get_physics_config(physics)
    return _mirror_env(
        lambda i: CartPushingTask(
            config, physics_config=physics_config, curriculum=curriculum, command_source=sources[i]
        ),
        n_envs,
        # The task ends each episode at its curriculum stage's length; composer's limit is the longest.
        curriculum.config.max_episode_length,
        physics_config, precision=precision, device=device, seed=seed,
    )


def make_genesis_locomotion_env(
    n_envs: int = 1,
    *,
    physics: str | pamp_physics.PhysicsConfig = "training",
    config: LocomotionConfig | None = None,
    seed: int | None = 0,
    device: str | torch.device = "cpu",
    precision: str = "64",
) -> EnvBase:
    """The stage-1 locomotion env of :func:`pamp.envs.make_locomotion_env` on flat ground, simulated by Genesis.

    ``config`` defaults to the nominal stage-1 MDP (parameter randomization off); its terrain is made flat.
    """
    config = config if config is not None else LocomotionConfig(randomization=RandomizationConfig(enabled=False))
    if not isinstance(config, LocomotionConfig):
        raise TypeError(f"config must be a LocomotionConfig, got {type(config).__name__}")
    _require_nominal(config.randomization, "LocomotionConfig")
    if not config.terrain.flat:
        config = dataclasses.replace(config, terrain=dataclasses.replace(config.terrain, flat=True))
    physics_config = pamp_physics.get_physics_config(physics)
    return _mirror_env(
        lambda i: LocomotionTask(config, physics_config=physics_config, env_index=i, num_envs=n_envs),
        n_envs, config.episode_length, physics_config, precision=precision, device=device, seed=seed,
    )


def _mirror_env(
    make_task: Callable[[int], composer.Task],
    n_envs: int,
    time_limit: float,
    physics_config: pamp_physics.PhysicsConfig,
    *,
    precision: str,
    device: str | torch.device,
    seed: int | None,
) -> EnvBase:
    """A :class:`GenesisMirrorEnv` with observations cast to float32 (as the MuJoCo envs), seeded."""
    env = TransformedEnv(
        GenesisMirrorEnv(make_task, n_envs, time_limit, physics=physics_config, precision=precision, device=device),
        DoubleToFloat(),
    )
    if seed is not None:
        env.set_seed(seed)
    return env


# ================================================================================================ policies


def policy_observation_size(policy: torch.nn.Module) -> int:
    """Input size of a policy network: ``in_features`` of its first ``nn.Linear`` (lazy layers have none)."""
    if not isinstance(policy, torch.nn.Module):
        raise TypeError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
    for module in policy.modules():
        if isinstance(module, torch.nn.modules.lazy.LazyModuleMixin) and module.has_uninitialized_params():
            raise ValueError(f"policy's first layer {type(module).__name__} is lazy and uninitialized: no input size")
        if isinstance(module, torch.nn.Linear):
            return int(module.in_features)
    raise ValueError(f"policy {type(policy).__name__} has no nn.Linear layer to read its observation size from")


def check_policy_observation_size(policy: torch.nn.Module | int, env: EnvBase) -> None:
    """Raises ValueError, naming both sizes, when a policy (or a size) does not fit ``env``'s observation."""
    expected = policy if isinstance(policy, int) and not isinstance(policy, bool) else policy_observation_size(policy)
    actual = int(env.observation_spec["observation"].shape[-1])
    if expected != actual:
        raise ValueError(
            f"the policy takes {expected}-d observations but the env produces {actual}-d observations "
            "(a stage-1 policy has 77 inputs, 79 with a gait clock, 30 more per step of proprioceptive history; the "
            "Genesis env observes neither; "
            "a stage-2 cart policy 83)"
        )

"""The stage-2 cart-pushing env as a batched TorchRL env."""

from __future__ import annotations

from typing import Sequence

import torch
from torchrl.envs import EnvBase

from pamp import physics as pamp_physics
from pamp.envs.factory import make_batched_env
from pamp.tasks.cart_pushing import CartCurriculum, CartOverrides, CartPushingConfig, CartPushingTask, CommandCallable


def _per_env_sources(
    command_source: CommandCallable | Sequence[CommandCallable] | None, num_envs: int
) -> list[CommandCallable | None]:
    """One command source per env (a stateful controller must not be shared between envs)."""
    if command_source is None:
        return [None] * num_envs
    if callable(command_source):
        if num_envs != 1:
            raise ValueError(
                f"a single command_source drives one env, got num_envs={num_envs}; pass a sequence of "
                f"{num_envs} sources (one controller per env)"
            )
        return [command_source]
    sources = list(command_source)
    if len(sources) != num_envs or not all(callable(s) for s in sources):
        raise ValueError(
            f"command_source must be a callable or a sequence of {num_envs} callables, got {command_source!r}"
        )
    return sources


#: Physics engines :func:`make_cart_env` can simulate the cart task in.
ENGINES: tuple[str, ...] = ("mujoco", "genesis")


def _make_genesis_cart_env(num_envs, physics, config, curriculum, overrides, seed, physics_threads, acc_refresh,
                           render_meshes, device, command_source) -> EnvBase:
    """``make_cart_env(engine="genesis")``: the Genesis env, refusing the MuJoCo-only arguments."""
    if overrides is not None:
        raise ValueError("overrides are not supported with engine='genesis' (robustness sweeps run in MuJoCo)")
    if physics_threads != 1:
        raise ValueError(f"physics_threads={physics_threads!r} is a MuJoCo option; engine='genesis' needs 1")
    if acc_refresh is not True:
        raise ValueError(f"acc_refresh={acc_refresh!r} is a MuJoCo option; engine='genesis' needs True")
    if render_meshes is not True:
        raise ValueError(f"render_meshes={render_meshes!r} is a MuJoCo option; engine='genesis' needs True")
    from pamp.sim2sim import make_genesis_cart_env  # imports no Genesis until a scene is built

    return make_genesis_cart_env(
        num_envs, physics=physics, config=config, curriculum=curriculum, seed=seed, device=device,
        command_source=command_source,
    )


def make_cart_env(
    num_envs: int = 1,
    *,
    physics: str | pamp_physics.PhysicsConfig = "training",
    config: CartPushingConfig | None = None,
    curriculum: CartCurriculum | None = None,
    overrides: CartOverrides | None = None,
    seed: int | None = 0,
    physics_threads: int = 1,
    acc_refresh: bool = True,
    render_meshes: bool = True,
    device: str | torch.device = "cpu",
    command_source: CommandCallable | Sequence[CommandCallable] | None = None,
    engine: str = "mujoco",
) -> EnvBase:
    """Batched stage-2 env (``SerialEnv`` of :class:`~pamp.tasks.cart_pushing.CartPushingTask`).

    Output keys: ``"observation"`` (83-d policy input, :data:`~pamp.tasks.cart_pushing.CART_OBSERVATION`),
    ``("robot", ...)`` ground-truth state for the AMP projection (``base_ang_vel``, ``joint_pos``,
    ``joint_vel``, ``projected_gravity``, ``ee_pos``, ``ee_quat``), ``("commands", ...)`` (``lin_vel``,
    ``yaw_rate``, ``heading``, ``ee_pos``, ``ee_quat``, ``num_clipped``), ``("reward_terms", NAME)``,
    ``("metrics", NAME)``, ``"cart_pose"`` (x, y, yaw, forward speed) and ``"curriculum_stage"``.

    ``curriculum`` is shared by all envs (one is made when None): keep a handle on it to save
    ``curriculum.state_dict()`` with checkpoints. The envs therefore run in this process
    (:func:`~pamp.envs.make_batched_env` without ``parallel``: worker processes would each advance a
    copy); ``physics_threads`` threads step their physics; ``acc_refresh=False`` skips the per-step
    acceleration-stage refresh (see :func:`~pamp.envs.make_batched_env`); ``render_meshes=False`` leaves
    the robot's visual meshes out (same dynamics, no rendering: training envs). ``overrides`` fix the
    robustness-sweep parameters. ``command_source`` replaces sampled commands: a callable ``CartPose -> (v, w)`` for one
    env, or a sequence of one per env (a :class:`pamp.control.StanleyController` is one). The tasks
    are ``env.base_env.tasks`` (``env.base_env.task`` for one env).

    ``engine="genesis"`` simulates the same MDP in Genesis (:func:`pamp.sim2sim.make_genesis_cart_env`;
    needs the ``genesis`` extra, nominal physical parameters, no ``overrides``, batch ``[num_envs]``).
    """
    if engine not in ENGINES:
        raise ValueError(f"engine={engine!r}; valid: {ENGINES}")
    if engine == "genesis":
        return _make_genesis_cart_env(num_envs, physics, config, curriculum, overrides, seed, physics_threads,
                                      acc_refresh, render_meshes, device, command_source)
    config = config if config is not None else CartPushingConfig()
    curriculum = curriculum if curriculum is not None else CartCurriculum()
    if not isinstance(curriculum, CartCurriculum):
        raise TypeError(f"curriculum must be a CartCurriculum, got {type(curriculum).__name__}")
    if overrides is not None and not isinstance(overrides, CartOverrides):
        raise TypeError(f"overrides must be a CartOverrides or None, got {type(overrides).__name__}")
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs={num_envs!r} must be a positive int")
    sources = _per_env_sources(command_source, num_envs)
    physics_config = pamp_physics.get_physics_config(physics)
    return make_batched_env(
        lambda i: CartPushingTask(
            config, physics_config=physics_config, curriculum=curriculum, overrides=overrides, command_source=sources[i],
            render_meshes=render_meshes,
        ),
        # The task ends each episode at its curriculum stage's length; composer's limit is the longest.
        time_limit=curriculum.config.max_episode_length,
        num_envs=num_envs,
        seed=seed,
        physics_threads=physics_threads,
        acc_refresh=acc_refresh,
        device=device,
    )

"""The stage-1 locomotion env as a batched TorchRL env."""

from __future__ import annotations

import dataclasses

import torch
from torchrl.envs import EnvBase

from pamp import physics as pamp_physics
from pamp.envs.factory import make_batched_env
from pamp.tasks.locomotion import LocomotionConfig, LocomotionTask


def make_locomotion_env(
    num_envs: int = 1,
    *,
    terrain: str = "rough",
    physics: str | pamp_physics.PhysicsConfig = "training",
    config: LocomotionConfig | None = None,
    seed: int | None = 0,
    parallel: bool = False,
    num_workers: int | None = None,
    physics_threads: int = 1,
    acc_refresh: bool = True,
    render_meshes: bool = True,
    device: str | torch.device = "cpu",
) -> EnvBase:
    """Batched stage-1 env (see :func:`~pamp.envs.make_batched_env` for ``parallel``, ``num_workers``,
    ``physics_threads`` and ``acc_refresh``; ``env.tasks`` lists the composer tasks of an in-process env).
    ``render_meshes=False`` leaves the robot's visual meshes out: same dynamics, ~16 instead of ~85 MB per
    env (benchmarks/README.md), no rendering (training envs).

    Output keys: ``"observation"`` (77-d policy input; 79 with a gait clock; 30 more per step of
    ``LocomotionConfig.observation_history``), ``("robot", ...)`` ground-truth state for the
    AMP projection (``base_ang_vel``, ``joint_pos``, ``joint_vel``, ``projected_gravity``, ``ee_pos``,
    ``ee_quat``), ``("commands", ...)``, ``("reward_terms", NAME)``, ``("metrics", NAME)`` per-step
    tracking errors and ``"terrain_level"``. ``terrain`` is ``"rough"`` (the paper's tile mix with
    curriculum) or ``"flat"``.
    """
    config = config if config is not None else LocomotionConfig()
    if terrain not in ("rough", "flat"):
        raise ValueError(f"terrain={terrain!r}; valid: 'rough', 'flat'")
    if terrain == "flat" and not config.terrain.flat:
        config = dataclasses.replace(config, terrain=dataclasses.replace(config.terrain, flat=True))
    physics_config = pamp_physics.get_physics_config(physics)
    return make_batched_env(
        lambda i: LocomotionTask(config, physics_config=physics_config, env_index=i, num_envs=num_envs,
                                 render_meshes=render_meshes),
        time_limit=config.episode_length,
        num_envs=num_envs,
        seed=seed,
        parallel=parallel,
        num_workers=num_workers,
        physics_threads=physics_threads,
        acc_refresh=acc_refresh,
        device=device,
    )

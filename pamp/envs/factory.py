"""Builders of batched TorchRL envs over pamp's composer tasks."""

from __future__ import annotations

from typing import Callable

import torch
from dm_control import composer
from torchrl.envs import DoubleToFloat, EnvBase, ParallelEnv, SerialEnv, TransformedEnv

from pamp.envs.composer_wrapper import ComposerWrapper
from pamp.physics import SIM_TIMESTEP


def wrap_composer_task(task: composer.Task, time_limit: float, device: str | torch.device = "cpu") -> ComposerWrapper:
    """One composer task as a TorchRL env (float64, as composer emits it)."""
    env = composer.Environment(
        task,
        # composer ends an episode once physics time >= time_limit; summed 1/240 s steps land a hair
        # under whole seconds, so a 20 s limit would otherwise give 1201 control steps instead of 1200.
        time_limit=time_limit - 0.5 * SIM_TIMESTEP,
        strip_singleton_obs_buffer_dim=True,
        recompile_mjcf_every_episode=False,
        raise_exception_on_physics_error=False,
    )
    return ComposerWrapper(env, device=device)


def make_batched_env(
    make_task: Callable[[int], composer.Task],
    time_limit: float,
    num_envs: int,
    *,
    seed: int | None,
    parallel: bool = False,
    device: str | torch.device = "cpu",
) -> EnvBase:
    """``num_envs`` copies of a task (``make_task(i)``), batched, cast to float32 once.

    ``parallel=True`` runs the envs in worker processes (``ParallelEnv``); the default steps them
    in this process (``SerialEnv``), which is faster for a handful of envs on two cores.
    """
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs={num_envs!r} must be a positive int")
    factories = [lambda i=i: wrap_composer_task(make_task(i), time_limit, device) for i in range(num_envs)]
    batch_cls = ParallelEnv if parallel else SerialEnv
    batched = batch_cls(num_envs, factories, device=device) if num_envs > 1 or parallel else factories[0]()
    env = TransformedEnv(batched, DoubleToFloat())
    if seed is not None:
        env.set_seed(seed)
    return env

"""Builders of batched TorchRL envs over pamp's composer tasks."""

from __future__ import annotations

import functools
import os
import time
from typing import Callable

import torch
from dm_control import composer
from torchrl.envs import BatchSizeTransform, Compose, DoubleToFloat, EnvBase, ParallelEnv, TransformedEnv

from pamp.envs.batched import (
    BatchedComposerEnv,
    UnpackObservations,
    cast_float64_specs,
    check_acc_refresh,
    observation_packing,
)
from pamp.envs.composer_wrapper import ComposerWrapper
from pamp.physics import SIM_TIMESTEP


def make_composer_environment(
    task: composer.Task,
    time_limit: float,
    *,
    environment_class: type[composer.Environment] = composer.Environment,
) -> composer.Environment:
    """One composer environment around ``task``, configured as every pamp env is."""
    return environment_class(
        task,
        # composer ends an episode once physics time >= time_limit; summed 1/240 s steps land a hair
        # under whole seconds, so a 20 s limit would otherwise give 1201 control steps instead of 1200.
        time_limit=time_limit - 0.5 * SIM_TIMESTEP,
        strip_singleton_obs_buffer_dim=True,
        recompile_mjcf_every_episode=False,
        raise_exception_on_physics_error=False,
    )


def wrap_composer_task(task: composer.Task, time_limit: float, device: str | torch.device = "cpu") -> ComposerWrapper:
    """One composer task as a TorchRL env (float64, as composer emits it)."""
    return ComposerWrapper(make_composer_environment(task, time_limit), device=device)


def _flatten_workers(data):
    """``[workers, envs per worker]`` -> ``[num_envs]`` (env ``k`` of worker ``w`` is env ``w * M + k``)."""
    return data.flatten(0, 1)


class SleepingParallelEnv(ParallelEnv):
    """A ``ParallelEnv`` whose parent process sleeps, instead of spinning, while its workers step.

    TorchRL's shared-memory mode polls the workers' done flags in a busy loop: on a machine with
    as many cores as workers, that third busy process takes a core's worth of time from them.
    Polling every 50 us costs nothing next to a step of several milliseconds.
    """

    #: Seconds between two looks at the workers' done flags.
    poll_interval = 5e-5

    @property
    def tasks(self):
        """Not available: the composer tasks live in the worker processes (TypeError)."""
        raise TypeError("the composer tasks of a ParallelEnv live in its worker processes; reach them with "
                        "call_with_tasks (which runs a function on them there), or build the env with parallel=False")

    def _wait_for_workers(self, workers_range) -> None:
        if not self._use_buffers:
            return super()._wait_for_workers(workers_range)
        flags, indices = self._shm_done_flags, self._worker_indices
        deadline = time.monotonic() + self.BATCHED_PIPE_TIMEOUT
        polls = 0
        while not all(flags[indices[i]] for i in workers_range):
            time.sleep(self.poll_interval)
            polls += 1
            if polls % 2000 == 0:  # about every 0.1 s: the same timeout and health checks as TorchRL's
                if time.monotonic() > deadline:
                    raise RuntimeError(f"workers {list(workers_range)} did not finish within "
                                       f"{self.BATCHED_PIPE_TIMEOUT} s (BATCHED_PIPE_TIMEOUT)")
                dead = [i for i in workers_range if not flags[indices[i]] and not self._workers[i].is_alive()]
                if dead:
                    self._shutdown_workers()
                    raise RuntimeError(f"ParallelEnv workers {dead} died")
        for i in workers_range:
            flags[indices[i]] = 0


class FlattenWorkers(BatchSizeTransform):
    """Presents a ``ParallelEnv`` of batched envs (batch ``[workers, M]``) as batch ``[workers * M]``.

    ``BatchSizeTransform`` reshapes step inputs back to the workers' layout but not reset inputs;
    a partial reset's ``"_reset"`` mask must be reshaped too, hence ``enable_inv_on_reset``.
    """

    enable_inv_on_reset = True

    def __init__(self) -> None:
        super().__init__(reshape_fn=_flatten_workers)

    def _inv_call(self, tensordict):
        # Only the workers' inputs travel: reshaping (and the ParallelEnv copying) the whole root
        # TensorDict, observations included, cost more than the step's data exchange.
        parent = self.parent
        if parent is not None:
            inputs = [*parent.full_action_spec.keys(True, True), *parent.full_state_spec.keys(True, True),
                      *parent.reset_keys, "_step"]
            tensordict = tensordict.select(*inputs, strict=False)
        return super()._inv_call(tensordict)


def make_batched_env(
    make_task: Callable[[int], composer.Task],
    time_limit: float,
    num_envs: int,
    *,
    seed: int | None,
    parallel: bool = False,
    num_workers: int | None = None,
    physics_threads: int = 1,
    acc_refresh: bool = True,
    device: str | torch.device = "cpu",
) -> EnvBase:
    """``num_envs`` copies of a task (``make_task(i)``), batched, cast to float32 once.

    The default steps every env in this process in one :class:`~pamp.envs.BatchedComposerEnv`
    (``physics_threads`` threads run the MuJoCo substeps); one env alone is a plain
    :class:`~pamp.envs.ComposerWrapper` (batch size ``[]``). ``parallel=True`` splits the envs over
    ``num_workers`` worker processes (default: one per CPU core), each a ``BatchedComposerEnv``
    of ``num_envs / num_workers`` envs, in a :class:`SleepingParallelEnv` flattened back to batch
    ``[num_envs]``; workers send one packed observation tensor per step (:class:`FlattenWorkers`,
    :class:`~pamp.envs.batched.UnpackObservations`). Both give bit-identical rollouts for a seed.
    ``acc_refresh=False`` (batched envs only) skips the acceleration-stage refresh of every step: touch
    sensors, actuator forces and ``qacc`` are the last substep's (:class:`~pamp.envs.BatchedComposerEnv`).
    """
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs={num_envs!r} must be a positive int")
    if num_workers is not None and not parallel:
        raise ValueError(f"num_workers={num_workers!r} needs parallel=True")
    check_acc_refresh(acc_refresh)
    single = not parallel and num_envs == 1 and physics_threads == 1
    if single and not acc_refresh:
        raise ValueError("acc_refresh=False needs a BatchedComposerEnv: num_envs=1 with physics_threads=1 gives "
                         "composer's own step (use num_envs > 1, physics_threads > 1 or parallel=True)")
    if not parallel:
        if single:
            batched = wrap_composer_task(make_task(0), time_limit, device)
            env = TransformedEnv(batched, DoubleToFloat())
        else:
            # float32 straight from the one TensorDict built per step (a DoubleToFloat pass would cast
            # every key again); the empty TransformedEnv keeps append_transform working in place.
            batched = BatchedComposerEnv(make_task, range(num_envs), time_limit, physics_threads=physics_threads,
                                         dtype=torch.float32, acc_refresh=acc_refresh, device=device)
            env = TransformedEnv(batched)
    else:
        num_workers = min(num_envs, os.cpu_count() or 1) if num_workers is None else num_workers
        if not isinstance(num_workers, int) or num_workers < 1 or num_envs % num_workers:
            raise ValueError(f"num_workers={num_workers!r} must be a positive int dividing num_envs={num_envs}")
        per_worker = num_envs // num_workers
        factories = [
            functools.partial(
                BatchedComposerEnv, make_task, range(w * per_worker, (w + 1) * per_worker), time_limit,
                physics_threads=physics_threads, dtype=torch.float32, packed=True, acc_refresh=acc_refresh,
                device=device,
            )
            for w in range(num_workers)
        ]
        workers = SleepingParallelEnv(num_workers, factories, device=device)
        # The unpacked observation layout and specs, read from one env compiled here.
        composer_env = make_composer_environment(make_task(0), time_limit)
        slots = observation_packing(composer_env.observation_spec())
        spec_source = ComposerWrapper(composer_env, device=device)
        unpacked_spec = cast_float64_specs(spec_source.observation_spec, torch.float32)
        spec_source.close()
        unpacked = TransformedEnv(workers, Compose(FlattenWorkers(), UnpackObservations(slots, unpacked_spec)))
        # Transforms appended later go to an outer layer: FlattenWorkers strips the step input down
        # to the workers' keys, and transforms of the same Compose would see that stripped input
        # (StepCounter reads its count from it).
        env = TransformedEnv(unpacked, auto_unwrap=False)
    if seed is not None:
        env.set_seed(seed)
    return env

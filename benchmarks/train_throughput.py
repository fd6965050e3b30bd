"""Env steps per second of the full stage-1 PPO loop, against the raw MuJoCo physics limit.

One iteration is what ``recipes/train_reference.py`` does, with the recipe's own config
(``recipes/config_reference.toml``: models, GAE, ``ClipPPOLoss``, Adam): a batch of ``num_envs x
steps_per_env`` frames from :func:`pamp.envs.make_locomotion_env`, GAE, ``ppo_epochs`` x
``num_minibatches`` loss steps, then the observation normalizer update. Frames per second count
all of it.

The physics limit is measured in the same run, after every iteration: raw ``mj_step(model, data,
4)`` on copies of the envs' compiled models, replaying that iteration's own actions and resets,
in 1 thread and in 2 threads (see :mod:`benchmarks.env_throughput`). ``ratio 1`` / ``ratio 2`` are
the loop's rate over each, per iteration, then the median.

Loops (``--loops``):

* ``sync``: the recipe's. A TorchRL ``Collector`` batch, then the update; collection always runs
  the current policy (on-policy data).
* ``thread``: the update of batch k runs in a second Python thread while the main thread collects
  batch k+1 (``mj_step`` and torch's kernels release the GIL; ``--switch-interval`` sets how long
  one thread may keep it from the other). The collector runs a copy of the actor whose weights are
  replaced between iterations (``collector.update_policy_weights_(weights)``), so batch k+1 comes
  from the weights before update k: the update always sees data exactly one policy version stale.
* ``async``: TorchRL's ``AsyncCollector`` (a ``MultiAsyncCollector`` of one worker process that
  builds its own env) collects the next batch while this process updates; the new weights are
  pushed after each update with ``collector.update_policy_weights_(weights)``. The worker applies
  them when they arrive, in the middle of its batch: the batch an update gets was collected partly
  with the previous and partly with the current weights (at most one version stale). The worker
  gets a copy of the actor: TorchRL puts the policy it is given into shared memory, so without the
  copy the worker would see every optimizer step of the update.
* ``overlap``: the recipe's ``collector.overlap_update``: its ``LearnerProcess`` (the recipe's update in
  a worker process, float32, index minibatches) updates batch k while this process collects batch k+1
  with the weights from before that update, taken between batches only: one version stale,
  deterministic. The minibatch and dtype levers do not apply to it (the Adam one does: the worker's Adam
  takes the ``fused`` flag with the optimizer state).
* ``multisync``: TorchRL's ``MultiSyncCollector`` of 2 worker processes, each an env of half the
  envs (seeded ``seed`` and ``seed + 1``) running its own copy of the policy; the workers collect
  one batch together and wait during the update, so the data stay on-policy, as in ``sync``.

The stale data of ``thread`` and ``async`` are exact for PPO's importance ratio (each frame
stores the log-probability of the weights that acted), but the clipping then starts one version
away from the behaviour policy: a change of the algorithm, unlike the other levers. In ``thread``
both threads also draw from torch's global RNG (action sampling, minibatch permutations, the
entropy estimate) in an order set by the scheduler, so its runs are not reproducible.

CPU figures (load-independent, since the dev machine is shared): the CPU seconds of the
collecting side (env, policy, collector; the worker processes' for ``async`` and ``multisync``)
and of the learning side per iteration; ``CPU ratio`` = raw physics CPU time over the loop's CPU
time per frame (what the wall-clock ratio is on an idle core; no layout can beat it against raw
physics run on as many cores); ``two-core bound`` = frames over the CPU time of the longest chain
of work if every concurrent part had a core of its own (GIL and memory bandwidth aside), against
the raw physics CPU rate of 1 core and twice that.

Other levers: ``--minibatches`` (the recipe's ``num_minibatches``; fewer and larger minibatches
mean fewer gradient steps: also an algorithm change), ``--minibatch`` (``index``: the recipe's
fresh permutation indexed per minibatch; ``shuffle``: one gathered copy per epoch, minibatches are
slices of it), ``--update-dtype bfloat16`` (CPU autocast of the loss), ``--adam fused`` (torch's
fused CPU Adam: the same update in one kernel), ``--torch-threads``
(intra-op threads), ``--layouts`` (physics in 2 threads, or 2 worker processes). The ``sync`` loop
also prints the collection cost split: env step, policy forward (TensorDict modules under
``no_grad``, under ``inference_mode``, and the bare tensor computation), collector overhead.

    python -m benchmarks.train_throughput              # full run (minutes)
    python -m benchmarks.train_throughput --quick      # seconds; what tests/test_benchmarks.py runs
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import itertools
import os
import pathlib
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterator, Sequence

if __package__ in (None, ""):  # run as a script: the repository root holds benchmarks/ and recipes/
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import AsyncCollector, Collector, MultiSyncCollector
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from benchmarks._report import benchmark_parser, comma_list, format_load, load_average, on_off, run_benchmark
from benchmarks.env_throughput import LAYOUTS, RawPhysics, ReferenceEnv, make_stage_env, measure_raw
from pamp.robots import layout as robot_layout
from recipes._common import PPOModels, load_config, make_ppo_models
from recipes.train_reference import (DEFAULT_CONFIG, LearnerProcess, ReferenceTrainConfig, epoch_minibatches,
                                     make_ppo_loss, minibatch_source, ppo_step, with_overrides)

LOOPS = ("sync", "thread", "async", "overlap", "multisync")
MINIBATCH_LAYOUTS = ("index", "shuffle")
UPDATE_DTYPES = ("float32", "bfloat16")
ADAM_IMPLEMENTATIONS = ("default", "fused")
MULTISYNC_WORKERS = 2


def recipe_config(
    *, num_envs: int, steps_per_env: int, minibatches: int, terrain: str, physics: str, seed: int
) -> ReferenceTrainConfig:
    """The recipe's config with the benchmark's batch shape, minibatch count and env."""
    return with_overrides(
        load_config(DEFAULT_CONFIG, ReferenceTrainConfig),
        **{"env.num_envs": num_envs, "collector.steps_per_env": steps_per_env, "loss.num_minibatches": minibatches,
           "env.terrain": terrain, "env.physics": physics, "seed": seed},
    )


@dataclasses.dataclass
class Learner:
    """The recipe's actor, critic, normalizer, GAE, ``ClipPPOLoss`` and Adam, and how it updates."""

    config: ReferenceTrainConfig
    actor: torch.nn.Module
    critic: torch.nn.Module
    normalizer: torch.nn.Module
    advantage: GAE
    loss_module: ClipPPOLoss
    optimizer: torch.optim.Optimizer
    minibatch_layout: str = "index"
    bfloat16: bool = False
    #: The in-process collectors run a ``torch.compile``d actor (TorchRL's ``compile_policy``; the recipe does not).
    compile_policy: bool = False

    @classmethod
    def build(
        cls, config: ReferenceTrainConfig, action_spec, minibatch_layout: str, update_dtype: str, adam: str = "default",
        compile_policy: bool = False,
    ) -> "Learner":
        """Models and loss as ``recipes/train_reference.py`` builds them from ``config``.

        ``adam="fused"``: torch's fused CPU Adam kernel (the same update, one kernel for all
        parameters instead of a loop over them); the recipe uses the default.
        """
        if minibatch_layout not in MINIBATCH_LAYOUTS:
            raise ValueError(f"minibatch layout {minibatch_layout!r}; valid: {list(MINIBATCH_LAYOUTS)}")
        if update_dtype not in UPDATE_DTYPES:
            raise ValueError(f"update dtype {update_dtype!r}; valid: {list(UPDATE_DTYPES)}")
        if adam not in ADAM_IMPLEMENTATIONS:
            raise ValueError(f"adam {adam!r}; valid: {list(ADAM_IMPLEMENTATIONS)}")
        torch.manual_seed(config.seed)
        observation_size = config.task.locomotion_config(config.env.episode_length).observation_layout.size
        actor, critic, normalizer = make_ppo_models(config.model, observation_size, action_spec)
        advantage, loss_module, optimizer = make_ppo_loss(config, actor, critic, fused_adam=adam == "fused")
        return cls(config, actor, critic, normalizer, advantage, loss_module, optimizer, minibatch_layout,
                   update_dtype == "bfloat16", compile_policy)

    def update(self, data: TensorDictBase) -> tuple[float, float]:
        """GAE, the PPO epochs and the normalizer update on ``data``; wall and CPU seconds of this thread."""
        start, cpu_start = time.perf_counter(), time.thread_time()
        ppo_update(data, self.advantage, self.loss_module, self.optimizer, self.config, self.minibatch_layout,
                   bfloat16=self.bfloat16)
        self.normalizer.update(data["observation"])
        return time.perf_counter() - start, time.thread_time() - cpu_start

    def weights(self) -> TensorDictBase:
        """The actor's current parameters and buffers (normalizer statistics included)."""
        return TensorDict.from_module(self.actor)


def ppo_update(
    data: TensorDictBase, advantage: GAE, loss_module: ClipPPOLoss, optimizer: torch.optim.Optimizer,
    config: ReferenceTrainConfig, layout: str = "index", bfloat16: bool = False,
) -> None:
    """The recipe's update (GAE, then ``ppo_epochs`` x ``num_minibatches`` of its ``ppo_step``) with two levers.

    ``layout="shuffle"`` gathers the permuted batch once per epoch and slices it; ``bfloat16`` runs
    the loss under CPU autocast. Both are speed levers measured here, not used by the recipe.
    """
    with torch.no_grad():
        advantage(data)
    flat = minibatch_source(data, loss_module)
    minibatches = config.loss.num_minibatches
    parameters = [p for group in optimizer.param_groups for p in group["params"]]
    loss_context = functools.partial(torch.autocast, "cpu", dtype=torch.bfloat16, enabled=bfloat16)
    for _ in range(config.loss.ppo_epochs):
        if layout == "index":
            batches = epoch_minibatches(flat, minibatches)
        else:
            batches = flat[torch.randperm(flat.numel())].split(flat.numel() // minibatches)  # layout "shuffle"
        for batch in batches:
            ppo_step(batch, loss_module, optimizer, parameters, config, loss_context=loss_context)


# ----------------------------------------------------------------------------------------------- loops


@dataclasses.dataclass
class Iteration:
    """One training iteration's batch, wall times and CPU times (s)."""

    data: TensorDictBase
    seconds: float  # the whole iteration
    collection: float  # spent collecting (sync, thread) or waiting for the worker's batch (async)
    update: float  # the update's own wall time (in its thread, concurrent with collection, for thread)
    collection_cpu: float  # CPU time of the collecting side (env, policy, collector; the workers' sum)
    update_cpu: float  # CPU time of the learning side (the update; for the worker loops all of this process)
    critical_cpu: float  # CPU time of the longest chain if every concurrent part had a core of its own


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds used so far by process ``pid`` (Linux ``/proc``)."""
    stat = pathlib.Path(f"/proc/{pid}/stat")
    if not stat.exists():
        raise RuntimeError(f"no {stat}: the CPU time of another process is only read on Linux")
    fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (name)": fields 3, 4, ...
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime (fields 14, 15)


def sync_loop(env: EnvBase, learner: Learner, frames: int) -> Iterator[Iteration]:
    """The recipe's loop: collect a batch with the current policy, then update."""
    collector = Collector(env, learner.actor, frames_per_batch=frames, total_frames=-1, max_frames_per_traj=-1,
                          compile_policy=learner.compile_policy or None, auto_register_policy_transforms=False)
    try:
        iterator = iter(collector)
        while True:
            start, cpu_start = time.perf_counter(), time.process_time()
            data = next(iterator)
            collected, collection_cpu = time.perf_counter(), time.process_time() - cpu_start
            update, update_cpu = learner.update(data)
            collector.update_policy_weights_()
            yield Iteration(data, time.perf_counter() - start, collected - start, update, collection_cpu, update_cpu,
                            collection_cpu + update_cpu)
    finally:
        collector.shutdown(close_env=False)


def thread_loop(env: EnvBase, learner: Learner, frames: int, switch_interval: float) -> Iterator[Iteration]:
    """Update of batch k in a second thread while batch k+1 is collected with the weights before it.

    ``switch_interval`` (s, ``sys.setswitchinterval`` while the loop runs): how long a thread may
    hold the GIL while the other waits; both threads give it up at every MuJoCo and torch call
    and need it back right after, so a short interval cuts their waits.
    """
    # The collector's own copy: its weights change only between iterations, never during a batch.
    collector = Collector(env, copy.deepcopy(learner.actor), frames_per_batch=frames, total_frames=-1,
                          max_frames_per_traj=-1, compile_policy=learner.compile_policy or None,
                          auto_register_policy_transforms=False)
    pool = ThreadPoolExecutor(1, thread_name_prefix="ppo-update")
    previous_interval = sys.getswitchinterval()
    sys.setswitchinterval(switch_interval)
    try:
        iterator = iter(collector)
        previous = None
        while True:
            start, cpu_start = time.perf_counter(), time.process_time()
            pending = pool.submit(learner.update, previous) if previous is not None else None
            data = next(iterator)
            collected = time.perf_counter()
            update, update_cpu = pending.result() if pending is not None else (0.0, 0.0)
            collector.update_policy_weights_(learner.weights())
            collection_cpu = time.process_time() - cpu_start - update_cpu  # the rest of the process: collection
            yield Iteration(data, time.perf_counter() - start, collected - start, update, collection_cpu, update_cpu,
                            max(collection_cpu, update_cpu))
            previous = data
    finally:
        pool.shutdown(wait=True)
        sys.setswitchinterval(previous_interval)
        collector.shutdown(close_env=False)


def overlap_loop(env: EnvBase, learner: Learner, frames: int) -> Iterator[Iteration]:
    """The recipe's ``collector.overlap_update``: a ``LearnerProcess`` updates batch k while batch k+1 is collected."""
    collector = Collector(env, learner.actor, frames_per_batch=frames, total_frames=-1, max_frames_per_traj=-1,
                          compile_policy=learner.compile_policy or None, auto_register_policy_transforms=False)
    config = with_overrides(learner.config, torch_num_threads=torch.get_num_threads())
    process = LearnerProcess(config, PPOModels(learner.actor, learner.critic, learner.normalizer), learner.optimizer,
                             collector, learner.normalizer.size, env.action_spec_unbatched, torch.get_rng_state(),
                             learner.advantage, learner.loss_module)
    try:
        iterator = iter(collector)
        data = next(iterator)
        while True:
            start, cpu_start, learner_start = time.perf_counter(), time.process_time(), process_cpu_seconds(process.pid)
            process.submit(data)
            following = next(iterator)  # with the weights from before the update
            collected = time.perf_counter()
            stats = process.result()
            collection_cpu, update_cpu = time.process_time() - cpu_start, process_cpu_seconds(process.pid) - learner_start
            yield Iteration(data, time.perf_counter() - start, collected - start, stats["time/learner_update_s"],
                            collection_cpu, update_cpu, max(collection_cpu, update_cpu))
            data = following
    finally:
        process.close()
        collector.shutdown(close_env=False)


def async_loop(make_env: Callable[[], EnvBase], learner: Learner, frames: int) -> Iterator[Iteration]:
    """TorchRL's ``AsyncCollector`` collects in a worker process while this process updates."""
    collector = AsyncCollector(make_env, copy.deepcopy(learner.actor), frames_per_batch=frames, total_frames=-1,
                               max_frames_per_traj=-1, num_threads=torch.get_num_threads())
    yield from _worker_loop(collector, learner, concurrent=True)


def multisync_loop(make_envs: Sequence[Callable[[], EnvBase]], learner: Learner, frames: int) -> Iterator[Iteration]:
    """TorchRL's ``MultiSyncCollector``: the workers collect one batch together, then wait for the update."""
    collector = MultiSyncCollector(list(make_envs), copy.deepcopy(learner.actor), frames_per_batch=frames,
                                   total_frames=-1, max_frames_per_traj=-1, num_threads=torch.get_num_threads())
    yield from _worker_loop(collector, learner, concurrent=False)


def _worker_loop(collector, learner: Learner, *, concurrent: bool) -> Iterator[Iteration]:
    """Batches from a multi-process collector, each followed by the update and a weight push.

    ``concurrent``: the workers collect the next batch during the update (``AsyncCollector``), or
    wait for it (``MultiSyncCollector``, whose workers start when the next batch is asked for).
    """
    try:
        iterator = iter(collector)
        workers = [process.pid for process in collector.procs]
        while True:
            start, cpu_start = time.perf_counter(), time.process_time()
            worker_start = [process_cpu_seconds(pid) for pid in workers]
            data = next(iterator)
            collected = time.perf_counter()
            update, _ = learner.update(data)
            # The workers hold a copy of the actor: they see new weights only when pushed.
            collector.update_policy_weights_(learner.weights())
            main_cpu = time.process_time() - cpu_start
            worker_cpu = [process_cpu_seconds(pid) - before for pid, before in zip(workers, worker_start)]
            critical = max(max(worker_cpu), main_cpu) if concurrent else max(worker_cpu) + main_cpu
            yield Iteration(data.reshape(-1, data.shape[-1]), time.perf_counter() - start, collected - start, update,
                            sum(worker_cpu), main_cpu, critical)
    finally:
        collector.shutdown()


def replay_of(data: TensorDictBase, num_envs: int, steps_per_env: int) -> tuple[np.ndarray, np.ndarray]:
    """The PD targets (T, N, nu) and resets (T, N) that reproduce a batch's physics."""
    actions = data["action"].reshape(num_envs, steps_per_env, -1).transpose(0, 1).double().numpy()
    done = data["next", "done"].reshape(num_envs, steps_per_env).T.numpy()
    resets = np.zeros_like(done)
    resets[1:] = done[:-1]
    return robot_layout.action_to_joint_targets(np.clip(actions, -1.0, 1.0)), resets


def measure_raw_with_cpu(raw: RawPhysics, targets: np.ndarray, resets: np.ndarray) -> tuple[float, float, float]:
    """Raw physics steps/s of one replay: wall rate in 1 thread, in 2 threads, and CPU rate (1 thread)."""
    cpu_start = time.process_time()
    one = measure_raw(raw, targets, resets, 1, 1)
    cpu = time.process_time() - cpu_start
    return one, measure_raw(raw, targets, resets, 1, 2), targets.shape[0] * targets.shape[1] / cpu


def measure_training(
    loop: str, env: EnvBase, make_envs: Sequence[Callable[[], EnvBase]], raw: RawPhysics, learner: Learner, *,
    num_envs: int, steps_per_env: int, iterations: int, warmup: int, switch_interval: float = 5e-3,
) -> dict:
    """Medians over ``iterations`` (after ``warmup``) of one loop, and of the raw physics replays.

    ``env`` runs the in-process loops; ``make_envs`` builds the worker processes' envs (one for
    ``async``, one per worker for ``multisync``); ``raw`` holds copies of the envs that ran.
    Besides wall-clock rates, the CPU seconds of each side (collection, update) give load-independent
    figures: ``cpu_ratio`` (raw physics CPU over the loop's CPU per frame: the rate ratio on an idle
    core) and ``two_core_bound`` (frames over the busier side's CPU time: the rate if each side had
    a core of its own, GIL and memory bandwidth aside; for ``sync`` the sides run one after the other).
    """
    frames = num_envs * steps_per_env
    if loop == "sync":
        generator = sync_loop(env, learner, frames)
    elif loop == "thread":
        generator = thread_loop(env, learner, frames, switch_interval)
    elif loop == "async":
        (make_env,) = make_envs
        generator = async_loop(make_env, learner, frames)
    elif loop == "overlap":
        generator = overlap_loop(env, learner, frames)
    elif loop == "multisync":
        generator = multisync_loop(make_envs, learner, frames)
    else:
        raise ValueError(f"loop {loop!r}; valid: {list(LOOPS)}")
    timed: list[Iteration] = []
    raws: list[tuple[float, float, float]] = []
    replays = []
    try:
        for index, iteration in enumerate(generator):
            if index < warmup:
                continue
            timed.append(iteration)
            replay = replay_of(iteration.data, num_envs, steps_per_env)
            if loop == "async":
                replays.append(replay)  # the worker is collecting now: replay once it has stopped
            else:
                raws.append(measure_raw_with_cpu(raw, *replay))
            if len(timed) == iterations:
                break
    finally:
        generator.close()
    raws += [measure_raw_with_cpu(raw, *replay) for replay in replays]
    rates = [frames / it.seconds for it in timed]
    cpu_rates = [frames / (it.collection_cpu + it.update_cpu) for it in timed]
    bounds = [frames / it.critical_cpu for it in timed]

    def median_of(values) -> float:
        return statistics.median(list(values))

    return {
        "env_steps_per_s": median_of(rates),
        "update_share": median_of(it.update / it.seconds for it in timed),
        "collection_share": median_of(it.collection / it.seconds for it in timed),
        "raw_1_thread_steps_per_s": median_of(r[0] for r in raws),
        "raw_2_threads_steps_per_s": median_of(r[1] for r in raws),
        "ratio_1_thread": median_of(rate / r[0] for rate, r in zip(rates, raws)),
        "ratio_2_threads": median_of(rate / r[1] for rate, r in zip(rates, raws)),
        "collection_cpu_s": median_of(it.collection_cpu for it in timed),
        "update_cpu_s": median_of(it.update_cpu for it in timed),
        "raw_cpu_steps_per_s": median_of(r[2] for r in raws),
        "cpu_ratio": median_of(rate / r[2] for rate, r in zip(cpu_rates, raws)),
        "two_core_bound_steps_per_s": median_of(bounds),
        "two_core_bound_ratio_1_thread": median_of(bound / r[2] for bound, r in zip(bounds, raws)),
        "two_core_bound_ratio_2_threads": median_of(bound / (2 * r[2]) for bound, r in zip(bounds, raws)),
        "load_average": list(load_average()),
    }


def collection_split(env: EnvBase, actor: torch.nn.Module, steps: int, repeats: int = 3) -> dict[str, float]:
    """Seconds per batch step of collection, by part: medians over ``repeats`` back-to-back pairs of
    a ``Collector`` batch and a bare ``step_and_maybe_reset`` + policy loop of as many steps.

    The policy is timed as the collector runs it (TensorDict modules under ``no_grad`` and random
    exploration), under ``inference_mode``, and as the bare tensor computation of the same
    actor (normalizer, MLP, ``TanhNormal`` sample and log-probability): the last two bound what a
    leaner collection policy could save. The collector overhead is the collector's batch minus the
    bare loop (env step and policy).
    """
    params, sampler = actor.module  # ProbabilisticActor: (loc/scale modules, distribution module)
    normalizer, net = (module.module for module in params.module)
    collector = Collector(env, actor, frames_per_batch=env.batch_size.numel() * steps, total_frames=-1,
                          max_frames_per_traj=-1, auto_register_policy_transforms=False)
    parts = ("env step", "policy (TensorDict, no_grad)", "policy (TensorDict, inference_mode)",
             "policy (bare tensors)")
    runs: list[dict[str, float]] = []
    try:
        iterator = iter(collector)
        next(iterator)  # warm-up
        for _ in range(repeats):
            start = time.perf_counter()
            next(iterator)
            collector_step = (time.perf_counter() - start) / steps
            timings = dict.fromkeys(parts, 0.0)
            td = env.reset()
            with set_exploration_type(ExplorationType.RANDOM):
                for _ in range(steps):
                    observation = td["observation"]
                    with torch.inference_mode():
                        start = time.perf_counter()
                        actor(td.copy())
                        timings[parts[2]] += time.perf_counter() - start
                    with torch.no_grad():
                        start = time.perf_counter()
                        loc, scale = net(normalizer(observation))
                        distribution = sampler.distribution_class(loc, scale, **sampler.distribution_kwargs)
                        distribution.log_prob(distribution.rsample())
                        timings[parts[3]] += time.perf_counter() - start
                        start = time.perf_counter()
                        td = actor(td)
                        timings[parts[1]] += time.perf_counter() - start
                    start = time.perf_counter()
                    _, td = env.step_and_maybe_reset(td)
                    timings[parts[0]] += time.perf_counter() - start
            run = {name: value / steps for name, value in timings.items()}
            run["collector overhead (difference)"] = collector_step - run[parts[0]] - run[parts[1]]
            run["collector batch step (total)"] = collector_step
            runs.append(run)
    finally:
        collector.shutdown(close_env=False)
    return {name: statistics.median(run[name] for run in runs) for name in runs[0]}


# ---------------------------------------------------------------------------------------------- driver


@dataclasses.dataclass
class HalfEnvs:
    """What the ``multisync`` workers run: ``MULTISYNC_WORKERS`` envs of ``num_envs / workers`` each,
    seeded ``seed + w`` (pamp builds a batched env from env index 0, so the halves differ by seed),
    and the raw physics copies of all of them, in the collector's batch order."""

    num_envs: int
    terrain: str
    physics: str
    seed: int
    acc_refresh: bool
    raw: RawPhysics

    @classmethod
    def build(cls, num_envs: int, terrain: str, physics: str, seed: int, acc_refresh: bool) -> "HalfEnvs":
        """Builds each half once in this process to copy its models, then closes it."""
        parts = []
        for w in range(MULTISYNC_WORKERS):
            half = ReferenceEnv.build("locomotion", num_envs // MULTISYNC_WORKERS, terrain, physics, seed + w)
            half.env.close()
            parts.append(half.raw)
        return cls(num_envs, terrain, physics, seed, acc_refresh, RawPhysics.concatenate(parts))

    def factories(self, layout: str) -> list[Callable[[], EnvBase]]:
        """One env factory per worker."""
        return [functools.partial(make_stage_env, "locomotion", self.num_envs // MULTISYNC_WORKERS, layout,
                                  self.terrain, self.physics, self.seed + w, self.acc_refresh)
                for w in range(MULTISYNC_WORKERS)]


def run(
    *,
    loops: Sequence[str] = LOOPS,
    layouts: Sequence[str] = ("serial",),
    torch_threads: Sequence[int] = (1,),
    minibatch_counts: Sequence[int] = (4,),
    minibatch_layouts: Sequence[str] = ("index",),
    update_dtypes: Sequence[str] = ("float32",),
    adams: Sequence[str] = ("default",),
    compile_policies: Sequence[bool] = (False,),
    switch_intervals: Sequence[float] = (5e-3,),
    num_envs: int = 32,
    steps_per_env: int = 24,
    iterations: int = 3,
    warmup: int = 2,
    terrain: str = "rough",
    physics: str = "training",
    seed: int = 0,
    out=sys.stdout,
) -> dict:
    """Runs the benchmark and prints a report; returns the figures as a dict."""
    for name, values, valid in (("loops", loops, LOOPS), ("layouts", layouts, LAYOUTS),
                                ("minibatch layouts", minibatch_layouts, MINIBATCH_LAYOUTS),
                                ("update dtypes", update_dtypes, UPDATE_DTYPES),
                                ("adam implementations", adams, ADAM_IMPLEMENTATIONS)):
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise ValueError(f"unknown {name} {unknown}; valid: {list(valid)}")
    if "legacy" in layouts:
        raise ValueError("layout 'legacy' is not measured in the training loop")
    if {"async", "multisync"} & set(loops) and "processes" in layouts:
        raise ValueError("the async and multisync workers build in-process envs: use layouts 'serial' or 'threads'")
    if True in compile_policies and {"async", "multisync"} & set(loops):
        raise ValueError(f"a compiled policy is measured in the in-process loops only, not in "
                         f"{sorted({'async', 'multisync'} & set(loops))}")
    if "multisync" in loops and num_envs % MULTISYNC_WORKERS:
        raise ValueError(f"num_envs={num_envs} must split evenly over the {MULTISYNC_WORKERS} multisync workers")
    configs = {m: recipe_config(num_envs=num_envs, steps_per_env=steps_per_env, minibatches=m, terrain=terrain,
                                physics=physics, seed=seed) for m in minibatch_counts}
    first = configs[minibatch_counts[0]]
    acc_refresh = first.env.acc_refresh  # the recipe's (config_reference.toml [env])
    report: dict = {"num_envs": num_envs, "steps_per_env": steps_per_env, "iterations": iterations, "warmup": warmup,
                    "epochs": first.loss.ppo_epochs, "terrain": terrain, "acc_refresh": acc_refresh, "results": [],
                    "collection_split_ms": {}}
    print(f"# train throughput: {num_envs} envs x {steps_per_env} steps per iteration, {iterations} timed iterations "
          f"(+{warmup} warm-up), {first.loss.ppo_epochs} epochs, MLPs {list(first.model.actor_hidden_sizes)}, "
          f"{terrain} terrain, acc refresh {'on' if acc_refresh else 'off'} (the recipe's), {format_load(load_average())}",
          file=out, flush=True)
    print(f"building {num_envs} envs ...", file=out, flush=True)
    reference = ReferenceEnv.build("locomotion", num_envs, terrain, physics, seed)
    raw = reference.raw
    halves = None  # the multisync workers' envs, built when first needed
    for layout in layouts:
        env = reference.env_for(layout, out, acc_refresh=acc_refresh)
        # The async worker builds the same envs (same seed: same tasks, terrain, randomization).
        make_env = functools.partial(make_stage_env, "locomotion", num_envs, layout, terrain, physics, seed,
                                     acc_refresh)
        try:
            for (loop, threads, minibatches, minibatch_layout, update_dtype, adam, compile_policy,
                 switch_interval) in itertools.product(loops, torch_threads, minibatch_counts, minibatch_layouts,
                                                       update_dtypes, adams, compile_policies, switch_intervals):
                if loop != "thread" and switch_interval != switch_intervals[0]:
                    continue  # only the thread loop depends on it
                torch.set_num_threads(threads)
                learner = Learner.build(configs[minibatches], env.action_spec_unbatched, minibatch_layout,
                                        update_dtype, adam, compile_policy)
                if loop == "multisync":
                    if halves is None:
                        halves = HalfEnvs.build(num_envs, terrain, physics, seed, acc_refresh)
                    make_envs, loop_raw = halves.factories(layout), halves.raw
                else:
                    make_envs, loop_raw = [make_env], raw
                result = measure_training(loop, env, make_envs, loop_raw, learner, num_envs=num_envs,
                                          steps_per_env=steps_per_env, iterations=iterations, warmup=warmup,
                                          switch_interval=switch_interval)
                result = {"loop": loop, "layout": layout, "torch_threads": threads, "minibatches": minibatches,
                          "minibatch": minibatch_layout, "update_dtype": update_dtype, "adam": adam,
                          "compile_policy": compile_policy,
                          "switch_interval_s": switch_interval if loop == "thread" else None, **result}
                report["results"].append(result)
                print(f"[train] {loop:9s} {layout:9s} torch threads {threads} minibatches {minibatches} "
                      f"{minibatch_layout:7s} {update_dtype:8s} adam {adam:7s} policy "
                      f"{'compiled' if compile_policy else 'eager'}"
                      + (f" GIL switch {switch_interval * 1e3:g} ms" if loop == "thread" else "")
                      + f": {result['env_steps_per_s']:7.1f} env steps/s, "
                      f"update {result['update_share']:5.1%} of the time, collection {result['collection_share']:5.1%}"
                      f" | raw physics {result['raw_1_thread_steps_per_s']:7.1f} (1 thread) "
                      f"{result['raw_2_threads_steps_per_s']:7.1f} (2 threads) steps/s | ratio "
                      f"{result['ratio_1_thread']:.2f} (1 thread) {result['ratio_2_threads']:.2f} (2 threads) | "
                      f"{format_load(result['load_average'])}", file=out, flush=True)
                print(f"    CPU s per iteration: collection {result['collection_cpu_s']:.3f}, update "
                      f"{result['update_cpu_s']:.3f} | CPU ratio {result['cpu_ratio']:.2f} | two-core bound "
                      f"{result['two_core_bound_steps_per_s']:7.1f} env steps/s, ratio "
                      f"{result['two_core_bound_ratio_1_thread']:.2f} (1 thread) "
                      f"{result['two_core_bound_ratio_2_threads']:.2f} (2 threads)", file=out, flush=True)
                if loop == "sync" and env is reference.env and layout not in report["collection_split_ms"]:
                    split = collection_split(env, learner.actor, steps_per_env, repeats=min(iterations, 3))
                    report["collection_split_ms"][layout] = {name: value * 1e3 for name, value in split.items()}
                    print(f"[split] {layout}: ms per batch step of {num_envs} envs:", file=out, flush=True)
                    for name, value in split.items():
                        print(f"    {name:40s} {value * 1e3:8.2f}", file=out, flush=True)
        finally:
            reference.release(env)
    reference.env.close()
    return report


def main(argv: Sequence[str] | None = None) -> dict:
    """Command-line entry point."""
    parser = benchmark_parser(__doc__, "4 envs, a few steps, flat terrain, all loops (for tests)")
    parser.add_argument("--loops", type=comma_list, default=",".join(LOOPS),
                        help=f"comma-separated: {', '.join(LOOPS)}")
    parser.add_argument("--layouts", type=comma_list, default="serial", help="comma-separated: serial, threads, "
                        "processes")
    parser.add_argument("--torch-threads", type=functools.partial(comma_list, cast=int), default="1")
    parser.add_argument("--minibatches", type=functools.partial(comma_list, cast=int), default="4",
                        help="comma-separated minibatch counts per epoch (the recipe: 4)")
    parser.add_argument("--minibatch", type=comma_list, default="index", help="comma-separated: index, shuffle")
    parser.add_argument("--update-dtype", type=comma_list, default="float32", help="comma-separated: float32, "
                        "bfloat16")
    parser.add_argument("--adam", type=comma_list, default="default", help="comma-separated: default, fused")
    parser.add_argument("--compile-policy", type=functools.partial(comma_list, cast=on_off), default="off",
                        help="comma-separated: off (the eager policy, the recipe's), on (torch.compile'd in "
                        "the collector: TorchRL's compile_policy)")
    parser.add_argument("--switch-interval", type=functools.partial(comma_list, cast=float), default="0.005",
                        help="comma-separated GIL switch intervals (s) of the thread loop (Python's default: 0.005)")
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument("--steps-per-env", type=int, default=24)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--terrain", choices=("rough", "flat"), default="rough")
    args = parser.parse_args(argv)
    options = dict(loops=args.loops, layouts=args.layouts, torch_threads=args.torch_threads,
                   minibatch_counts=args.minibatches, minibatch_layouts=args.minibatch,
                   update_dtypes=args.update_dtype, adams=args.adam, compile_policies=args.compile_policy,
                   switch_intervals=args.switch_interval,
                   num_envs=args.num_envs,
                   steps_per_env=args.steps_per_env, iterations=args.iterations, warmup=args.warmup,
                   terrain=args.terrain)
    quick = dict(layouts=["serial"], torch_threads=[1], minibatch_counts=[4], num_envs=4, steps_per_env=4,
                 iterations=1, warmup=1, terrain="flat")
    return run_benchmark(run, args, options, quick)


if __name__ == "__main__":
    main()

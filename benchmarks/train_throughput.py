"""Env steps per second of the full stage-1 PPO loop, against the raw MuJoCo physics limit.

One iteration is what ``recipes/train_reference.py`` does: a TorchRL ``Collector`` batch of
``num_envs x steps_per_env`` frames from :func:`pamp.envs.make_locomotion_env`, GAE, then
``epochs`` x ``minibatches`` ``ClipPPOLoss`` steps (Adam, gradient clipping) on the recipe's
actor and critic (``recipes._common.make_ppo_models``, MLPs [512, 256, 128]), then the observation
normalizer update. Frames per second count all of it.

The physics limit is measured in the same run after every iteration: raw ``mj_step(model, data,
4)`` on copies of the envs' compiled models, replaying that iteration's own actions and resets,
with the same number of threads or processes (see :mod:`benchmarks.env_throughput`).

Levers measured by ``--torch-threads`` (intra-op threads of the update) and ``--minibatch``
(``index``: the recipe's fresh permutation indexed per minibatch; ``shuffle``: one gathered copy
of the permuted batch per epoch, minibatches are contiguous slices of it).

    python -m benchmarks.train_throughput              # full run (minutes)
    python -m benchmarks.train_throughput --quick      # seconds; what tests/test_benchmarks.py runs
"""

from __future__ import annotations

import argparse
import itertools
import json
import pathlib
import statistics
import sys
import time
from typing import Sequence

if __package__ in (None, ""):  # run as a script: the repository root holds benchmarks/ and recipes/
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np
import torch
from torchrl.collectors import Collector
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from benchmarks.env_throughput import LAYOUTS, RawPhysics, base_batched_env, make_stage_env, measure_raw
from pamp.robots import layout as robot_layout
from pamp.tasks.observation_layout import LOCOMOTION_OBSERVATION

#: The recipe's PPO settings (recipes/config_reference.toml: paper values and rsl_rl defaults).
HIDDEN_SIZES = (512, 256, 128)
GAMMA, GAE_LAMBDA, CLIP_EPSILON, ENTROPY_COEFF, LEARNING_RATE, MAX_GRAD_NORM = 0.99, 0.95, 0.2, 0.01, 1e-4, 1.0


def make_models(action_spec):
    """The recipe's actor, critic and normalizer."""
    from recipes._common import ModelConfig, make_ppo_models

    config = ModelConfig(actor_hidden_sizes=HIDDEN_SIZES, critic_hidden_sizes=HIDDEN_SIZES, activation="elu",
                         init_action_std=1.0, observation_clip=10.0)
    return make_ppo_models(config, LOCOMOTION_OBSERVATION.size, action_spec)


def ppo_update(
    data, advantage, loss_module, optimizer, parameters, epochs: int, minibatches: int, layout: str,
    bfloat16: bool = False,
) -> None:
    """GAE on the batch, then ``epochs`` passes of ``minibatches`` ClipPPOLoss steps.

    ``bfloat16`` runs the loss (the MLPs' matrix products) under CPU autocast: a speed lever on
    CPUs with bf16 matrix units, measured here but not used by the recipe (its numerics differ).
    """
    with torch.no_grad():
        advantage(data)
    flat = data.reshape(-1)
    size = flat.numel() // minibatches
    for _ in range(epochs):
        permutation = torch.randperm(flat.numel())
        if layout == "index":
            batches = (flat[indices] for indices in permutation.split(size))
        elif layout == "shuffle":
            batches = flat[permutation].split(size)
        else:
            raise ValueError(f"minibatch layout {layout!r}; valid: 'index', 'shuffle'")
        for batch in batches:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bfloat16):
                losses = loss_module(batch)
            total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(parameters, MAX_GRAD_NORM)
            optimizer.step()


def measure_training(
    env, raw: RawPhysics, layout: str, *, torch_threads: int, minibatch_layout: str, update_dtype: str,
    num_envs: int, steps_per_env: int, iterations: int, epochs: int, minibatches: int, seed: int,
) -> dict:
    """Medians over ``iterations`` (after one warm-up) of one training-loop configuration."""
    if update_dtype not in ("float32", "bfloat16"):
        raise ValueError(f"update dtype {update_dtype!r}; valid: 'float32', 'bfloat16'")
    processes, threads = LAYOUTS[layout]
    torch.set_num_threads(torch_threads)
    torch.manual_seed(seed)
    actor, critic, normalizer = make_models(env.action_spec_unbatched)
    advantage = GAE(gamma=GAMMA, lmbda=GAE_LAMBDA, value_network=critic, average_gae=False)
    loss_module = ClipPPOLoss(actor, critic, clip_epsilon=CLIP_EPSILON, entropy_coeff=ENTROPY_COEFF, critic_coeff=1.0,
                              loss_critic_type="l2", normalize_advantage=True, clip_value=True)
    parameters = list(loss_module.parameters())
    optimizer = torch.optim.Adam(parameters, lr=LEARNING_RATE)
    frames = num_envs * steps_per_env
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=-1, max_frames_per_traj=-1,
                          auto_register_policy_transforms=False)
    iterator = iter(collector)
    rates, update_shares, raw_rates, ratios = [], [], [], []
    try:
        for iteration in range(iterations + 1):
            start = time.perf_counter()
            data = next(iterator)
            collected = time.perf_counter()
            ppo_update(data, advantage, loss_module, optimizer, parameters, epochs, minibatches, minibatch_layout,
                       bfloat16=update_dtype == "bfloat16")
            updated = time.perf_counter()
            normalizer.update(data["observation"])
            collector.update_policy_weights_()
            end = time.perf_counter()
            if iteration == 0:
                continue  # warm-up: first collection and first optimizer steps
            # The physics limit replays this iteration's own actions and resets.
            actions = data["action"].reshape(num_envs, steps_per_env, -1).transpose(0, 1).double().numpy()
            done = data["next", "done"].reshape(num_envs, steps_per_env).T.numpy()
            resets = np.zeros_like(done)
            resets[1:] = done[:-1]
            targets = robot_layout.action_to_joint_targets(np.clip(actions, -1.0, 1.0))
            raw_rate = measure_raw(raw, targets, resets, processes, threads)
            rates.append(frames / (end - start))
            update_shares.append((updated - collected) / (end - start))
            raw_rates.append(raw_rate)
            ratios.append(rates[-1] / raw_rate)
    finally:
        collector.shutdown(close_env=False)
    return {
        "layout": layout, "torch_threads": torch_threads, "minibatch": minibatch_layout, "update_dtype": update_dtype,
        "env_steps_per_s": statistics.median(rates), "update_share": statistics.median(update_shares),
        "raw_steps_per_s": statistics.median(raw_rates), "ratio": statistics.median(ratios),
    }


def run(
    *,
    layouts: Sequence[str] = ("serial", "processes"),
    torch_threads: Sequence[int] = (1, 2),
    minibatch_layouts: Sequence[str] = ("index",),
    update_dtypes: Sequence[str] = ("float32",),
    num_envs: int = 32,
    steps_per_env: int = 24,
    iterations: int = 3,
    epochs: int = 5,
    minibatches: int = 4,
    terrain: str = "rough",
    physics: str = "training",
    seed: int = 0,
    out=sys.stdout,
) -> dict:
    """Runs the benchmark and prints a report; returns the figures as a dict."""
    report: dict = {"num_envs": num_envs, "steps_per_env": steps_per_env, "iterations": iterations,
                    "epochs": epochs, "minibatches": minibatches, "terrain": terrain, "results": []}
    print(f"# train throughput: {num_envs} envs x {steps_per_env} steps per iteration, {iterations} timed "
          f"iterations (+1 warm-up), {epochs} epochs x {minibatches} minibatches, MLPs {list(HIDDEN_SIZES)}, "
          f"{terrain} terrain", file=out, flush=True)
    print(f"building {num_envs} envs ...", file=out, flush=True)
    reference = make_stage_env("locomotion", num_envs, "serial", terrain, physics, seed)
    reference_base = base_batched_env(reference)
    reference.reset()
    raw = RawPhysics.from_env(reference_base)
    for layout in layouts:
        if layout in ("serial", "threads"):
            env = reference
            reference_base.physics_threads = LAYOUTS[layout][1]
        else:
            print(f"building the {layout!r} env ...", file=out, flush=True)
            env = make_stage_env("locomotion", num_envs, layout, terrain, physics, seed)
        try:
            for threads_for_torch, minibatch_layout, update_dtype in itertools.product(
                torch_threads, minibatch_layouts, update_dtypes
            ):
                result = measure_training(
                    env, raw, layout, torch_threads=threads_for_torch, minibatch_layout=minibatch_layout,
                    update_dtype=update_dtype, num_envs=num_envs, steps_per_env=steps_per_env,
                    iterations=iterations, epochs=epochs, minibatches=minibatches, seed=seed,
                )
                report["results"].append(result)
                print(f"[train] {layout:9s} torch threads {threads_for_torch} minibatch {minibatch_layout:7s} "
                      f"{update_dtype:8s}: {result['env_steps_per_s']:7.1f} env steps/s, update "
                      f"{result['update_share']:5.1%} of the time | raw physics {result['raw_steps_per_s']:7.1f} "
                      f"steps/s | ratio {result['ratio']:.2f}", file=out, flush=True)
        finally:
            if env is not reference:
                env.close()
    reference.close()
    return report


def main(argv: Sequence[str] | None = None) -> dict:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="two envs, a few steps, flat terrain (for tests)")
    parser.add_argument("--layouts", default="serial,processes")
    parser.add_argument("--torch-threads", default="1,2")
    parser.add_argument("--minibatch", default="index", help="comma-separated: index, shuffle")
    parser.add_argument("--update-dtype", default="float32", help="comma-separated: float32, bfloat16")
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument("--steps-per-env", type=int, default=24)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--terrain", choices=("rough", "flat"), default="rough")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    options = dict(layouts=args.layouts.split(","), torch_threads=[int(t) for t in args.torch_threads.split(",")],
                   minibatch_layouts=args.minibatch.split(","), update_dtypes=args.update_dtype.split(","),
                   num_envs=args.num_envs,
                   steps_per_env=args.steps_per_env, iterations=args.iterations, terrain=args.terrain)
    if args.quick:
        options.update(layouts=["serial"], torch_threads=[1], num_envs=2, steps_per_env=4, iterations=1,
                       terrain="flat")
    report = run(**options)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    return report


if __name__ == "__main__":
    main()

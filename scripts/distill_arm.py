"""Moves a stage-1 policy's arm onto the IK solution of its EE commands by supervised regression, outside PPO.

Inside PPO the arm imitation loss (``[loss.arm_imitation]``) moves the arm's mean only as fast as the KL-adaptive
learning rate lets the policy move, and the arm's small std (~0.22 before the tanh, against the legs' ~0.5) makes
arm moves expensive in KL: in runs v42-v44 (session 15) the imitation error fell to an RMSE of ~0.16 action units
and stalled there. This script rolls out the checkpoint's own policy (sampled actions, as in training, with the
config's arm scaffold share) in its training env, then fits the actor's deterministic arm actions to the env's
``("commands", "arm_ik_action")`` while a second term holds the legs' and the gripper's deterministic actions where
they were. The action std and the observation normalizer are left as they were. The result is a checkpoint for
``train_reference.py --init-from`` (its optimizer state is the source's, so it is not for ``--resume``)::

    python scripts/distill_arm.py runs/reference_v44/checkpoints/latest.pt --out runs/distilled/v44.pt
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import torch
import tqdm
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pamp.robots import layout  # noqa: E402
from recipes import train_reference  # noqa: E402
from recipes._common import (  # noqa: E402
    ACTION_STD_PARAMETER,
    bounded_action_spec,
    config_from_dict,
    load_checkpoint,
    make_ppo_models,
    save_checkpoint,
)

ARM = list(layout.ARM_ACTUATORS)
OTHERS = [k for k in range(layout.NUM_ACTIONS) if k not in ARM]  # legs and gripper


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a train_reference.py checkpoint")
    parser.add_argument("--out", type=Path, required=True, help="where the distilled checkpoint goes")
    parser.add_argument("--steps-per-env", type=int, default=400, help="rollout length per env and round")
    parser.add_argument("--rounds", type=int, default=3, help="rollouts of the config's num_envs envs")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=2048)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--keep-weight", type=float, default=10.0,
                        help="weight of the legs' and gripper's squared action change against the arm's error")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for name in ("steps_per_env", "rounds", "epochs", "batch_size"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    if not (args.lr > 0 and args.keep_weight >= 0):
        parser.error(f"--lr={args.lr} must be > 0 and --keep-weight={args.keep_weight} >= 0")
    return args


def _imitating_config(checkpoint: dict[str, Any], source: str) -> train_reference.ReferenceTrainConfig:
    """The checkpoint's config, with the env reporting the arm's IK actions (the imitation section switched on)."""
    saved = train_reference.with_legacy_defaults(checkpoint["meta"]["config"])
    config = config_from_dict(saved, train_reference.ReferenceTrainConfig, source=f"{source} (meta.config)")
    imitation = train_reference.ArmImitationSection(coeff=1.0, iterations=(0, 1))
    return dataclasses.replace(config, loss=dataclasses.replace(config.loss, arm_imitation=imitation))


def collect(config: train_reference.ReferenceTrainConfig, actor: torch.nn.Module, steps_per_env: int,
            rounds: int) -> TensorDictBase:
    """``rounds`` rollouts of ``actor`` (sampled actions) in ``config``'s env: observations and IK actions, flat."""
    env = train_reference.make_train_env(config)
    try:
        collector = Collector(env, actor, frames_per_batch=config.env.num_envs * steps_per_env, total_frames=-1,
                              max_frames_per_traj=-1, auto_register_policy_transforms=False)
        batches = []
        for data in tqdm.tqdm(collector, total=rounds, desc="collect"):
            batches.append(data.select("observation", train_reference.ARM_IK_ACTION_KEY).reshape(-1).clone())
            if len(batches) == rounds:
                break
        collector.shutdown(close_env=False)
    finally:
        env.close()
    return torch.cat(batches)


def deterministic_actions(actor: torch.nn.Module, observation: torch.Tensor) -> torch.Tensor:
    """The actor's deterministic actions (its distribution's ``deterministic_sample``) for ``observation``."""
    return actor.get_dist(TensorDict(observation=observation, batch_size=observation.shape[:1])).deterministic_sample


def distill(actor: torch.nn.Module, data: TensorDictBase, *, epochs: int, batch_size: int, lr: float,
            keep_weight: float, seed: int) -> dict[str, float]:
    """Fits ``actor``'s arm to ``data``'s IK actions (90 % of the steps; 10 % held out), keeping its other actions."""
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(data.numel(), generator=generator)
    held_out, train = order[: data.numel() // 10], order[data.numel() // 10:]
    observation, target = data["observation"], data[train_reference.ARM_IK_ACTION_KEY].to(torch.float32)
    with torch.no_grad():
        kept = deterministic_actions(actor, observation)[:, OTHERS]

    def errors(indices: torch.Tensor) -> tuple[float, float]:
        with torch.no_grad():
            actions = deterministic_actions(actor, observation[indices])
        arm = (actions[:, ARM] - target[indices]).pow(2).mean().sqrt().item()
        return arm, (actions[:, OTHERS] - kept[indices]).pow(2).mean().sqrt().item()

    before = errors(held_out)
    parameters = [p for name, p in actor.named_parameters() if not name.endswith(ACTION_STD_PARAMETER)]
    optimizer = torch.optim.Adam(parameters, lr=lr)
    for _ in tqdm.trange(epochs, desc="distill"):
        for batch in train[torch.randperm(train.numel(), generator=generator)].split(batch_size):
            actions = deterministic_actions(actor, observation[batch])
            loss = (actions[:, ARM] - target[batch]).pow(2).mean() \
                + keep_weight * (actions[:, OTHERS] - kept[batch]).pow(2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    after = errors(held_out)
    return {"steps": int(data.numel()), "held_out_steps": int(held_out.numel()),
            "arm_rmse_before": before[0], "arm_rmse_after": after[0], "other_actions_rmse_change": after[1]}


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    """Distills, writes the checkpoint and prints (and returns) the held-out figures."""
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    checkpoint = load_checkpoint(args.checkpoint)
    meta = checkpoint["meta"]
    config = _imitating_config(checkpoint, str(args.checkpoint))
    models = make_ppo_models(config.model, meta["observation_size"], bounded_action_spec(meta["action_low"], meta["action_high"]),
                             value_size=train_reference.value_size(config))
    models.actor.load_state_dict(checkpoint["actor"])
    start = time.perf_counter()
    data = collect(config, models.actor, args.steps_per_env, args.rounds)
    figures = distill(models.actor, data, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                      keep_weight=args.keep_weight, seed=args.seed)
    figures["wall_time_s"] = time.perf_counter() - start
    distilled = copy.copy(checkpoint)
    distilled["actor"] = models.actor.state_dict()
    distilled["meta"] = {**meta, "distilled_arm": {"source": str(args.checkpoint), **{k: v for k, v in vars(args).items()
                                                                                       if k not in ("checkpoint", "out")},
                                                   **figures}}
    save_checkpoint(args.out, distilled)
    print(json.dumps(figures, indent=1))
    print(f"wrote {args.out} (for train_reference.py --init-from)")
    return figures


if __name__ == "__main__":
    main()

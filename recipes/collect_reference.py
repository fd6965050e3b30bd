"""Rolls out the reference policy on flat ground and stores its AMP state transitions (phi(s), phi(s')).

Usage::

    python recipes/collect_reference.py runs/reference/checkpoints/latest.pt --output data/reference \\
        --num-envs 8 --steps-per-env 6000

The policy acts with its mean action in the stage-1 MDP on flat ground (commands resampled from
the paper's command table every 4-8 s, so the data covers the command distribution; domain
randomization as in training). Both AMP projections of ``transforms.StateProjection`` are
stored, each as a ``losses.ReferenceTransitions`` directory: ``OUTPUT/partial`` (base angular
velocity, leg joint positions and velocities) and ``OUTPUT/full`` (the whole proprioceptive state).

Left out: the first ``--warmup-steps`` transitions of every episode (the robot drops from its
spawn pose with randomized joint offsets: not gait) and transitions that end in a termination.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from torchrl.collectors import Collector
from torchrl.envs import StepCounter

from losses import ReferenceProvenance, ReferenceTransitions, check_projection_spec
from pamp import physics as pamp_physics
from pamp.envs import make_locomotion_env
from pamp.tasks.locomotion import LocomotionConfig
from recipes._common import amp_state_layout, checkpoint_locomotion_config, load_checkpoint, policy_from_checkpoint
from transforms import StateProjection

PROJECTIONS = ("partial", "full")
_METADATA_FILE = "metadata.json"  # what ReferenceTransitions.save writes into its directory


def observation_description(config: LocomotionConfig) -> str:
    """What the policy observes beyond the paper's 77 entries, for the dataset's provenance ('' for the paper's)."""
    clock, history = config.gait_clock, config.observation_history
    return ("" if clock is None else f", gait clock {clock.frequency:g} Hz duty {clock.duty_factor:g}") + (
        f", {history} steps of proprioceptive history" if history else "")


def make_projection(name: str) -> StateProjection:
    """The AMP projection preset ``name`` over pamp's ``("robot", ...)`` entries, written to ``amp_state_NAME``."""
    if name not in PROJECTIONS:
        raise ValueError(f"projection {name!r} unknown; valid: {list(PROJECTIONS)}")
    factory = StateProjection.partial if name == "partial" else StateProjection.full
    return factory(amp_state_layout(), out_key=f"amp_state_{name}")


def check_output_directory(path: Path, projection: StateProjection) -> None:
    """Refuses a directory that already holds reference data; names a projection mismatch when there is one."""
    metadata = path / _METADATA_FILE
    if not metadata.exists():
        return
    stored = ReferenceTransitions.load(path)
    check_projection_spec(projection.spec, stored.projection_spec, context=f"existing reference data in {path}")
    raise FileExistsError(f"{path} already holds {len(stored)} reference transitions of this projection; "
                          "choose a new --output")


def dir_size(path: Path) -> int:
    """Bytes of all files under ``path``."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


@torch.no_grad()
def collect(
    checkpoint: str | Path,
    output: str | Path,
    *,
    projections: Sequence[str] = PROJECTIONS,
    num_envs: int = 8,
    steps_per_env: int = 6000,
    steps_per_batch: int = 200,
    warmup_steps: int = 30,
    physics: str = "training",
    seed: int = 0,
) -> dict[str, Any]:
    """Collects and saves the reference transitions; returns a summary per projection."""
    if num_envs < 1 or steps_per_env < 1 or steps_per_batch < 1 or warmup_steps < 0:
        raise ValueError(f"num_envs={num_envs}, steps_per_env={steps_per_env}, steps_per_batch={steps_per_batch} "
                         f"must be >= 1 and warmup_steps={warmup_steps} >= 0")
    checkpoint, output = Path(checkpoint), Path(output)
    modules = {name: make_projection(name) for name in dict.fromkeys(projections)}
    for name, projection in modules.items():
        check_output_directory(output / name, projection)
    loaded = load_checkpoint(checkpoint)
    meta = loaded["meta"]
    config = checkpoint_locomotion_config(meta)
    policy = policy_from_checkpoint(loaded, source=str(checkpoint))  # checks the layout against the checkpoint's config

    start = time.perf_counter()
    env = make_locomotion_env(num_envs, terrain="flat", physics=physics, config=config, seed=seed,
                              render_meshes=False)  # never rendered; same dynamics bit for bit
    env.append_transform(StepCounter())
    steps_per_batch = min(steps_per_batch, steps_per_env)
    total_frames = num_envs * steps_per_batch * -(-steps_per_env // steps_per_batch)
    collector = Collector(env, policy, frames_per_batch=num_envs * steps_per_batch, total_frames=total_frames,
                          auto_register_policy_transforms=False)
    provenance = ReferenceProvenance(
        source_policy=f"{checkpoint} (iteration {meta.get('iterations')}, git {meta.get('git_commit')})",
        env=f"pamp locomotion, flat, physics={physics}" + observation_description(config),
        num_steps=total_frames,
        extra={"num_envs": num_envs, "warmup_steps": warmup_steps, "seed": seed, "action": "deterministic (mean)",
               "excluded": "first warmup_steps of each episode, terminating transitions"},
    )
    references = {name: ReferenceTransitions(p.spec, provenance, max_size=total_frames) for name, p in modules.items()}
    terminations = 0
    for batch in collector:
        nxt = batch["next"]
        terminations += int(nxt["terminated"].sum())
        keep = (batch["step_count"].squeeze(-1) >= warmup_steps) & ~nxt["terminated"].squeeze(-1)
        kept = batch[keep]
        if kept.numel() == 0:
            continue
        for name, projection in modules.items():
            projection(kept)
            references[name].extend(kept, state_key=projection.out_key, next_state_key=("next", projection.out_key))
    collector.shutdown()  # closes the env too
    collection_time = time.perf_counter() - start

    summary: dict[str, Any] = {}
    for name, reference in references.items():
        path = reference.save(output / name)
        summary[name] = {"path": str(path), "transitions": len(reference), "state_dim": reference.state_dim,
                         "bytes": dir_size(path)}
    summary["_run"] = {"env_steps": total_frames, "terminations": terminations, "seconds": collection_time,
                       "env_steps_per_second": total_frames / collection_time}
    return summary


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Entry point: collects, saves, prints the summary."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--output", type=Path, required=True, help="directory; one sub-directory per projection")
    parser.add_argument("--projection", choices=[*PROJECTIONS, "both"], default="both")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--steps-per-env", type=int, default=6000, help="env steps per env (6000 = 100 s)")
    parser.add_argument("--steps-per-batch", type=int, default=200, help="env steps per env per collector batch")
    parser.add_argument("--warmup-steps", type=int, default=30, help="transitions left out after each reset")
    parser.add_argument("--physics", default="training", choices=sorted(pamp_physics.PHYSICS_CONFIGS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    projections = PROJECTIONS if args.projection == "both" else (args.projection,)
    summary = collect(args.checkpoint, args.output, projections=projections, num_envs=args.num_envs,
                      steps_per_env=args.steps_per_env, steps_per_batch=args.steps_per_batch,
                      warmup_steps=args.warmup_steps, physics=args.physics, seed=args.seed)
    run = summary.pop("_run")
    for name, info in summary.items():
        print(f"{name}: {info['transitions']} transitions of {info['state_dim']} entries, "
              f"{info['bytes'] / 2**20:.2f} MiB on disk in {info['path']}")
    print(f"{run['env_steps']} env steps ({run['terminations']} terminations) in {run['seconds']:.1f} s "
          f"({run['env_steps_per_second']:.0f} steps/s)")
    summary["_run"] = run
    return summary


if __name__ == "__main__":
    main()

"""Renders the robot holding its default pose on flat ground: a still PNG and a short mp4.

Run: ``MUJOCO_GL=egl python scripts/render_standing.py --out outputs/standing``
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

import imageio.v2 as imageio
import numpy as np
from dm_control import composer
from tqdm import tqdm

from pamp.robots import layout
from pamp.tasks.commands import CommandConfig
from pamp.tasks.locomotion import LocomotionConfig, LocomotionTask
from pamp.tasks.randomization import RandomizationConfig
from pamp.viz import render_frame, write_video


def main() -> None:
    """Renders the standing check."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs/standing"))
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--physics", default="evaluation", choices=["training", "evaluation"])
    args = parser.parse_args()
    base = LocomotionConfig()
    config = dataclasses.replace(
        base,
        terrain=dataclasses.replace(base.terrain, flat=True),
        randomization=RandomizationConfig(enabled=False),
        commands=CommandConfig(zero_velocity_probability=1.0, heading_offset=(0.0, 0.0)),
        observation_noise=False,
    )
    env = composer.Environment(LocomotionTask(config, physics_config=args.physics), time_limit=args.seconds,
                               strip_singleton_obs_buffer_dim=True, random_state=np.random.RandomState(0))
    env.reset()
    frames, heights = [], []
    action = layout.default_action()
    steps = int(round(args.seconds * 60))
    for step in tqdm(range(steps), desc="standing"):
        env.step(action)
        heights.append(env.task.robot.base_position(env.physics)[2])
        if step % 2 == 0:  # 30 fps video of the 60 Hz control loop
            frames.append(render_frame(env.physics))
    args.out.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(args.out / "standing.png", frames[-1])
    video = write_video(args.out / "standing.mp4", frames, fps=30)
    print(f"base height after {args.seconds:.0f} s: {heights[-1]:.3f} m (nominal {layout.NOMINAL_BASE_HEIGHT} m)")
    print(f"wrote {args.out / 'standing.png'} and {video}")


if __name__ == "__main__":
    main()

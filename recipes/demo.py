"""The main-job demo: the shipped reference policy follows a short command sequence on flat ground.

Writes ``demo.mp4`` (follow camera) and ``tracking.png`` (commanded vs measured forward speed, yaw
rate, heading and end-effector error) to ``--out``. Takes a few minutes on 2 CPU cores, most of it
software rendering; ``--no-video`` skips the video.

Run: ``MUJOCO_GL=egl python recipes/demo.py --out outputs/demo``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from torchrl.envs import DoubleToFloat, TransformedEnv  # noqa: E402

from pamp.envs import wrap_composer_task  # noqa: E402
from pamp.tasks.commands import LocomotionCommand  # noqa: E402
from pamp.tasks.geometry import quat_from_euler, wrap_angle, yaw_from_rotation  # noqa: E402
from pamp.tasks.locomotion import LocomotionTask  # noqa: E402
from pamp.tasks.randomization import RandomizationConfig  # noqa: E402
from pamp.viz import render_frame, write_video  # noqa: E402
from recipes._common import checkpoint_locomotion_config, load_checkpoint, policy_from_checkpoint  # noqa: E402

DEFAULT_CHECKPOINT = REPO_ROOT / "checkpoints" / "reference" / "policy.pt"


@dataclasses.dataclass(frozen=True)
class DemoSegment:
    """One leg of the demo: forward speed and heading change (relative to the start), for some seconds."""

    seconds: float
    speed: float
    heading_change: float
    ee_pos: tuple[float, float, float] = (0.45, 0.0, 0.25)


#: Stand, walk, turn left while walking, walk faster, stop.
DEMO_SEQUENCE: tuple[DemoSegment, ...] = (
    DemoSegment(2.0, 0.0, 0.0),
    DemoSegment(4.0, 0.5, 0.0),
    DemoSegment(4.0, 0.5, np.pi / 2, ee_pos=(0.4, 0.1, 0.3)),
    DemoSegment(3.0, 0.8, np.pi / 2),
    DemoSegment(2.0, 0.0, np.pi / 2),
)


def main() -> None:
    """Runs the demo."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=pathlib.Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("outputs/demo"))
    parser.add_argument("--physics", default="training", choices=["training", "evaluation"])
    parser.add_argument("--no-video", action="store_true", help="skip rendering (much faster)")
    parser.add_argument("--fps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if not args.checkpoint.is_file():
        raise FileNotFoundError(
            f"checkpoint {args.checkpoint} not found; train one with recipes/train_reference.py or pass --checkpoint"
        )
    checkpoint = load_checkpoint(args.checkpoint)
    meta = checkpoint["meta"]
    policy = policy_from_checkpoint(checkpoint, source=str(args.checkpoint))  # checks the layout against the config

    base = checkpoint_locomotion_config(meta)  # the policy's observation layout
    config = dataclasses.replace(
        base,
        terrain=dataclasses.replace(base.terrain, flat=True),
        randomization=RandomizationConfig(enabled=False),
        episode_length=sum(s.seconds for s in DEMO_SEQUENCE) + 1.0,
    )
    task = LocomotionTask(config, physics_config=args.physics)
    env = TransformedEnv(wrap_composer_task(task, time_limit=config.episode_length), DoubleToFloat())
    env.set_seed(args.seed)
    td = env.reset()
    physics = env.base_env.physics  # composer hands out a weak proxy: take it after the reset
    start_yaw = float(yaw_from_rotation(task.robot.base_rotation(physics)))

    log: dict[str, list[float]] = {k: [] for k in ("t", "v_cmd", "v", "w_cmd", "w", "heading_err", "ee_err")}
    frames = []
    steps_per_frame = max(1, round(60 / args.fps))
    step = 0
    fell_at = None
    total_steps = int(sum(round(s.seconds * 60) for s in DEMO_SEQUENCE))
    progress = tqdm(total=total_steps, desc="demo")
    for segment in DEMO_SEQUENCE:
        task.set_command(
            LocomotionCommand(
                lin_vel=np.array([segment.speed, 0.0]),
                heading=float(wrap_angle(start_yaw + segment.heading_change)),
                ee_pos=np.array(segment.ee_pos),
                ee_quat=quat_from_euler(np.pi / 2, 0.0, 0.0),
            )
        )
        for _ in range(int(round(segment.seconds * 60))):
            with torch.no_grad():
                td = policy(td)
            out = env.step(td)
            nxt = out["next"]
            log["t"].append(step / 60)
            log["v_cmd"].append(segment.speed)
            log["v"].append(float(nxt["robot", "base_lin_vel"][0]))
            log["w_cmd"].append(float(nxt["commands", "yaw_rate"][0]))
            log["w"].append(float(nxt["robot", "base_ang_vel"][2]))
            log["heading_err"].append(float(nxt["metrics", "heading_error"][0]))
            log["ee_err"].append(float(nxt["metrics", "ee_pos_error"][0]))
            if not args.no_video and step % steps_per_frame == 0:
                frames.append(render_frame(physics, height=360, width=480))
            step += 1
            progress.update(1)
            if bool(nxt["done"]):
                fell_at = step / 60
                break
            td = nxt.clone()
        if fell_at is not None:
            break
    progress.close()

    args.out.mkdir(parents=True, exist_ok=True)
    figure = _plot(log)
    figure.savefig(args.out / "tracking.png", dpi=120)
    summary = {
        "checkpoint": str(args.checkpoint),
        "physics": args.physics,
        "seconds": step / 60,
        "fell_at_s": fell_at,
        "mean_abs_speed_error": float(np.mean(np.abs(np.subtract(log["v_cmd"], log["v"])))),
        "mean_abs_yaw_rate_error": float(np.mean(np.abs(np.subtract(log["w_cmd"], log["w"])))),
        "mean_ee_pos_error": float(np.mean(log["ee_err"])),
    }
    if frames:
        summary["video"] = str(write_video(args.out / "demo.mp4", frames, fps=args.fps))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))


def _plot(log: dict[str, list[float]]):
    """Commanded vs measured speed and yaw rate, heading and EE errors over time."""
    t = np.asarray(log["t"])
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(t, log["v_cmd"], "k--", label="commanded")
    axes[0].plot(t, log["v"], label="measured")
    axes[0].set_ylabel("forward speed (m/s)")
    axes[0].legend(loc="upper right")
    axes[1].plot(t, log["w_cmd"], "k--", label="commanded")
    axes[1].plot(t, log["w"], label="measured")
    axes[1].set_ylabel("yaw rate (rad/s)")
    axes[2].plot(t, log["heading_err"], label="|heading error| (rad)")
    axes[2].plot(t, log["ee_err"], label="EE position error (m)")
    axes[2].set_ylabel("error")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="upper right")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle("pamp demo: reference policy on flat ground")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()

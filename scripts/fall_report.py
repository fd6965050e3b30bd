"""Why a stage-1 policy falls, and how high it lifts its feet: a diagnostic rollout on flat ground or the rough mix.

Rolls the checkpoint out (mean actions, domain randomization on, the evaluation's env) and reports, for each env's
first episode that ends early:

* the termination test that fired (``tilt`` over the limit, base ``low`` over the ground, ``trunk_contact``), the
  trunk's roll and pitch then (pitch < 0: nose down), the terrain type;
* what touched the ground in the 0.5 s before it: the trunk, the arm, a leg's hip, thigh or calf (``leg``), a foot
  against a box side (a foot contact whose normal is within 60 deg of horizontal);

* the commands in the second before it (forward speed, yaw rate, EE position in the trunk frame) and the speed walked,
  beside the same means over every step of every episode (``commands_at_falls_vs_all_steps``): which commands the
  falls come with;

and for every swing while walking (command >= 0.3 m/s; a foot off the ground for 3 control steps or more) the peak
height of the foot sphere's bottom above the ground under it::

    python scripts/fall_report.py checkpoints/reference/policy.pt --terrain rough --num-envs 64 --seconds 20

A diagnostic, not the evaluation protocol (``recipes/evaluate_reference.py``): one episode per env, Python contact
loops every step.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torchrl.envs.utils import step_mdp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.env_throughput import base_batched_env  # noqa: E402
from pamp import physics as pamp_physics  # noqa: E402
from pamp.arenas import TerrainArena  # noqa: E402
from pamp.tasks import rewards  # noqa: E402
from pamp.tasks.locomotion import pose_terminations  # noqa: E402
from recipes import evaluate_reference  # noqa: E402
from recipes._common import (  # noqa: E402
    checkpoint_locomotion_config,
    get_tasks,
    load_checkpoint,
    policy_from_checkpoint,
    terrain_types,
)

#: Seconds of contacts kept before a fall.
HISTORY_S = 0.5
#: s of commands averaged before each fall.
COMMAND_HISTORY_S = 1.0
#: The columns averaged before each fall and over all steps (:func:`_command_columns` reads them from a step).
COMMAND_COLUMNS = ("speed_command", "abs_yaw_rate_command", "ee_x_command", "abs_ee_y_command", "ee_z_command",
                   "forward_speed")
#: |normal z| below this: a foot pressed against a vertical face (cos 60 deg).
SIDE_CONTACT_NORMAL_Z = 0.5
#: Commands at least this fast count as walking for the swing heights (m/s).
WALKING_SPEED = 0.3
#: Control steps a foot must be off the ground for a swing to count.
MIN_SWING_STEPS = 3


class _GeomClasses:
    """Which geoms of one env are ground, trunk, arm, legs (hip, thigh, calf), feet or other robot parts."""

    def __init__(self, task: Any, physics: Any) -> None:
        robot = task.robot
        ids = lambda elements: set(np.atleast_1d(physics.bind(list(elements)).element_id).tolist())  # noqa: E731
        feet = physics.bind(list(robot.foot_geoms))
        self.foot_ids = np.atleast_1d(feet.element_id)
        self.foot_radius = np.asarray(feet.size)[:, 0]  # spheres: size[0] is the radius
        self.ground, self.trunk, self.feet = ids(task.terrain.ground_geoms), ids(robot.trunk_geoms), set(self.foot_ids.tolist())
        self.arm = ids(geom for body in robot.arm_bodies for geom in body.find_all("geom"))
        self.legs = ids(robot.leg_geoms)  # the geoms of the task's leg_ground_contact term

    def ground_contacts(self, data: Any) -> list[str]:
        """The kinds of robot-ground contacts active in ``data``."""
        kinds = []
        for contact in data.contact[: data.ncon]:
            first, second = int(contact.geom1), int(contact.geom2)
            if first not in self.ground and second not in self.ground:
                continue
            other = second if first in self.ground else first
            if other in self.feet:
                if abs(contact.frame[2]) < SIDE_CONTACT_NORMAL_Z:
                    kinds.append("foot_side")
            elif other in self.trunk:
                kinds.append("trunk")
            elif other in self.arm:
                kinds.append("arm")
            elif other in self.legs:
                kinds.append("leg")
            else:
                kinds.append("other")
        return kinds


def run(checkpoint_path: str, terrain: str, num_envs: int, seconds: float, seed: int) -> dict[str, Any]:
    """Rolls the policy out and returns the report (falls, their causes, swing heights)."""
    checkpoint = load_checkpoint(checkpoint_path)
    policy = policy_from_checkpoint(checkpoint, source=checkpoint_path)
    env = evaluate_reference.make_eval_env(terrain, num_envs, seconds, "training", seed,
                                           checkpoint_locomotion_config(checkpoint["meta"]))
    composer_envs, tasks = base_batched_env(env).composer_envs, get_tasks(env)
    types = terrain_types(env) if terrain == "rough" else ["flat"] * num_envs
    classes = [_GeomClasses(task, e.physics) for task, e in zip(tasks, composer_envs)]
    history = [collections.deque(maxlen=round(HISTORY_S / pamp_physics.CONTROL_TIMESTEP)) for _ in range(num_envs)]
    swing_peak = np.zeros((num_envs, 4))
    swing_steps = np.zeros((num_envs, 4), dtype=int)
    swing_walking = np.ones((num_envs, 4), dtype=bool)
    peaks: list[float] = []
    falls: list[dict[str, Any]] = []
    command_history = [collections.deque(maxlen=round(COMMAND_HISTORY_S / pamp_physics.CONTROL_TIMESTEP))
                       for _ in range(num_envs)]
    command_sums, command_steps = np.zeros(len(COMMAND_COLUMNS)), 0
    ended = np.zeros(num_envs, dtype=bool)
    td = env.reset()
    for step in range(round(seconds / pamp_physics.CONTROL_TIMESTEP) + 2):
        with torch.no_grad():
            td = env.step(policy(td))
        nxt = td["next"]
        gravity = nxt["robot", "projected_gravity"].numpy()
        in_air = nxt["robot", "foot_contact_force"].numpy() < rewards.FOOT_CONTACT_THRESHOLD
        walking = nxt["commands", "lin_vel"].numpy()[:, 0] >= WALKING_SPEED
        commands = _command_columns(nxt)
        alive = np.flatnonzero(~ended)
        command_sums += commands[alive].sum(axis=0)
        command_steps += len(alive)
        for k in alive:
            command_history[k].append(commands[k])
            physics = composer_envs[k].physics
            history[k].append(classes[k].ground_contacts(physics.data))
            feet = physics.data.geom_xpos[classes[k].foot_ids]
            clearance = feet[:, 2] - tasks[k].terrain.height_at(feet[:, 0], feet[:, 1]) - classes[k].foot_radius
            for foot in range(4):
                if in_air[k, foot]:
                    swing_peak[k, foot] = max(swing_peak[k, foot], clearance[foot])
                    swing_steps[k, foot] += 1
                    swing_walking[k, foot] &= walking[k]
                else:
                    if swing_steps[k, foot] >= MIN_SWING_STEPS and swing_walking[k, foot]:
                        peaks.append(float(swing_peak[k, foot]))
                    swing_peak[k, foot], swing_steps[k, foot], swing_walking[k, foot] = 0.0, 0, True
            if bool(nxt["terminated"][k]):
                g = gravity[k]
                base = tasks[k].robot.base_position(physics)
                # The task's own tests; the env's robot/base_height is the world height, the test's is above the ground.
                too_low, tilted = pose_terminations(tasks[k].config.termination, g[None],
                                                    np.array([base[2] - tasks[k].terrain.height_at(base[0], base[1])]))
                reason = "tilt" if tilted[0] else "low" if too_low[0] else "trunk_contact"
                touched = collections.Counter(kind for step in history[k] for kind in set(step))
                falls.append({"env": int(k), "terrain_type": types[k],
                              "time_s": (step + 1) * pamp_physics.CONTROL_TIMESTEP, "reason": reason,
                              "start_tile": list(tasks[k].curriculum_tile),
                              "fall_tile": _fall_tile(tasks[k].terrain, base[0], base[1]),
                              "roll_rad": float(np.arctan2(g[1], -g[2])), "pitch_rad": float(np.arctan2(-g[0], -g[2])),
                              "touched_in_last_0.5s": dict(touched),
                              "commands_before": dict(zip(COMMAND_COLUMNS, np.mean(command_history[k], axis=0).tolist()))})
        ended |= nxt["done"].numpy()[:, 0]
        if ended.all():
            break
        td = step_mdp(td)
    env.close()
    episodes = collections.Counter(types)
    fell = collections.Counter(fall["terrain_type"] for fall in falls)
    touched = collections.Counter(kind for fall in falls for kind in fall["touched_in_last_0.5s"])
    peaks_array = np.array(peaks) if peaks else np.full(1, np.nan)
    return {
        "checkpoint": checkpoint_path, "terrain": terrain, "episodes": num_envs, "seconds": seconds, "seed": seed,
        "falls": len(falls), "falls_by_terrain_type": {t: [fell[t], episodes[t]] for t in sorted(episodes)},
        "falls_by_reason": dict(collections.Counter(fall["reason"] for fall in falls)),
        # Falls where the robot had walked onto the flat border around the tile grid, or beyond it (off the heightfield).
        "falls_off_the_grid": dict(collections.Counter(fall["fall_tile"] for fall in falls
                                                       if fall["fall_tile"] in ("border", "beyond"))),
        "falls_on_another_tile": sum(isinstance(fall["fall_tile"], list) and fall["fall_tile"] != fall["start_tile"]
                                     for fall in falls),
        "nose_down_falls": sum(fall["pitch_rad"] < -abs(fall["roll_rad"]) for fall in falls),
        "falls_touching_before": dict(touched),
        "commands_at_falls_vs_all_steps": {
            name: [float(np.mean([fall["commands_before"][name] for fall in falls])) if falls else float("nan"),
                   float(command_sums[i] / max(command_steps, 1))]
            for i, name in enumerate(COMMAND_COLUMNS)},
        "swings": len(peaks), "swing_clearance_m": {"median": float(np.median(peaks_array)),
                                                    "p10": float(np.percentile(peaks_array, 10)),
                                                    "p90": float(np.percentile(peaks_array, 90))},
        "fall_records": falls,
    }


def _command_columns(step: Any) -> np.ndarray:
    """(N, len(COMMAND_COLUMNS)) of one step's ``next`` tensordict: the commands and the forward speed walked."""
    ee = step["commands", "ee_pos"].numpy()
    return np.column_stack([step["commands", "lin_vel"].numpy()[:, 0], np.abs(step["commands", "yaw_rate"].numpy()[:, 0]),
                            ee[:, 0], np.abs(ee[:, 1]), ee[:, 2], step["robot", "base_lin_vel"].numpy()[:, 0]])


def _fall_tile(terrain: TerrainArena, x: float, y: float) -> list[int] | str:
    """[level, column] of the tile under (x, y), ``"border"`` on the flat border around the grid, ``"beyond"`` past it
    (``"flat"`` in a flat arena)."""
    if terrain.config.flat:
        return "flat"
    if not terrain.height_map.contains(x, y):
        return "beyond"
    try:
        return list(terrain.tile_of(x, y))
    except ValueError:  # over the border
        return "border"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point: prints the summary, writes ``--output`` (JSON) if given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--terrain", choices=("flat", "rough"), default="rough")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--output", default=None, help="also write the report (with every fall) to this JSON file")
    args = parser.parse_args(argv)
    if args.num_envs < 1 or not args.seconds > 0:
        parser.error(f"--num-envs={args.num_envs} must be >= 1 and --seconds={args.seconds} positive")
    report = run(args.checkpoint, args.terrain, args.num_envs, args.seconds, args.seed)
    clearance = report["swing_clearance_m"]
    print(f"{report['falls']} of {args.num_envs} episodes ended early; by terrain type (falls, episodes): "
          f"{report['falls_by_terrain_type']}")
    print(f"  reasons {report['falls_by_reason']}, nose down in {report['nose_down_falls']}; touching the ground "
          f"in the last {HISTORY_S} s: {report['falls_touching_before']}")
    print(f"  where: off the tile grid {report['falls_off_the_grid']}, on another tile than the start "
          f"{report['falls_on_another_tile']}")
    print("  commands in the second before a fall / over all steps: " + ", ".join(
        f"{name} {at_falls:.2f} / {overall:.2f}" for name, (at_falls, overall) in report["commands_at_falls_vs_all_steps"].items()))
    print(f"  {report['swings']} walking swings: foot clearance median {100 * clearance['median']:.1f} cm, "
          f"10th percentile {100 * clearance['p10']:.1f}, 90th {100 * clearance['p90']:.1f}")
    if args.output:
        Path(args.output).write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()

"""Sim-to-sim consistency report: one initial state and one open-loop action sequence in every engine.

The initial state is a reset of the nominal MuJoCo cart task (robot holding the handle, training
physics, ``--seed``). It is written into MuJoCo with both physics configurations and into Genesis
(``--genesis-physics``), and each engine integrates the same action sequences from it:

- ``stand``: the reset's holding action for ``--duration`` s;
- ``trot``: the open-loop trot of :func:`pamp.sim2sim.scripted_trot` around it (the robot pushes the cart).

The reference is MuJoCo with the training configuration. Printed (and saved as JSON): the trunk
position error (m), trunk orientation error (rad) and cart position error (m, ground plane) of each
engine after 0.5, 1 and 2 s of the trot, and the standing trunk height of each engine (mean over the
last 0.5 s of the stand). The plot shows the divergences over time and the standing heights.

    MENAGERIE_ROOT=... python scripts/sim2sim_report.py --out-dir outputs/sim2sim

Genesis runs on the CPU here; its first scene build in a fresh environment compiles kernels (minutes).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from pamp import physics as pamp_physics
from pamp.envs.factory import make_composer_environment
from pamp.robots import layout
from pamp.sim2sim import EngineState, GenesisScene, read_mujoco_state, scripted_trot, write_mujoco_state
from pamp.tasks.cart_pushing import CartPushingConfig, CartPushingTask
from pamp.tasks.geometry import quat_distance
from pamp.tasks.randomization import RandomizationConfig

NOMINAL = CartPushingConfig(randomization=RandomizationConfig(enabled=False), observation_noise=False)
REFERENCE = "mujoco/training"
REPORT_TIMES = (0.5, 1.0, 2.0)


class MujocoRunner:
    """Open-loop stepping of a nominal cart task's MuJoCo physics (no task logic: no terminations, no resets)."""

    def __init__(self, physics: str, seed: int) -> None:
        self.task = CartPushingTask(NOMINAL, physics_config=physics)
        self.env = make_composer_environment(self.task, self.task.curriculum.config.max_episode_length)
        self.env._random_state = np.random.RandomState(seed)
        self.env.reset()
        self.physics = self.env.physics
        self._ctrl = self.physics.bind(self.task.robot.actuators)
        #: The actuators' (lower, upper) target bounds, MuJoCo's ctrlrange (the joint ranges).
        self.ctrl_range = (np.array(self._ctrl.ctrlrange[:, 0]), np.array(self._ctrl.ctrlrange[:, 1]))

    def run(self, state: EngineState, actions: np.ndarray) -> np.ndarray:
        """Trunk pose and cart position after each control step: (T, 7 + 3) rows, starting from ``state``."""
        write_mujoco_state(self.task, self.physics, state)
        rows = []
        for action in actions:
            self._ctrl.ctrl = layout.action_to_joint_targets(np.clip(action, -1.0, 1.0))
            for _ in range(pamp_physics.CONTROL_SUBSTEPS):
                self.physics.step()
            now = read_mujoco_state(self.task, self.physics)
            rows.append(np.concatenate([now.robot_qpos[0, :7], now.cart_qpos[0, :3]]))
        return np.array(rows)


class GenesisRunner:
    """The same open-loop stepping in a one-env Genesis scene."""

    def __init__(self, physics: str, ctrl_range: tuple[np.ndarray, np.ndarray]) -> None:
        self.scene = GenesisScene(1, physics=physics)
        self._low, self._high = ctrl_range
        self.step_seconds: list[float] = []

    def run(self, state: EngineState, actions: np.ndarray) -> np.ndarray:
        """As :meth:`MujocoRunner.run`."""
        self.scene.set_state(state)
        rows = []
        for action in actions:
            # MuJoCo clamps position targets to ctrlrange (the joint range); give Genesis the same targets.
            targets = np.clip(layout.action_to_joint_targets(np.clip(action, -1.0, 1.0)), self._low, self._high)
            start = time.perf_counter()
            self.scene.set_joint_targets(targets[None])
            self.scene.step()
            now = self.scene.get_state()
            self.step_seconds.append(time.perf_counter() - start)
            rows.append(np.concatenate([now.robot_qpos[0, :7], now.cart_qpos[0, :3]]))
        return np.array(rows)


def action_sequences(holding_action: np.ndarray, duration: float) -> dict[str, np.ndarray]:
    """The open-loop sequences, one action per 60 Hz control step."""
    steps = int(round(duration / pamp_physics.CONTROL_TIMESTEP))
    times = np.arange(steps) * pamp_physics.CONTROL_TIMESTEP
    return {
        "stand": np.tile(holding_action, (steps, 1)),
        "trot": np.stack([scripted_trot(holding_action, t) for t in times]),
    }


def divergence(trajectory: np.ndarray, reference: np.ndarray) -> dict[str, np.ndarray]:
    """Per-step trunk position (m), trunk orientation (rad) and cart ground-plane position (m) errors."""
    return {
        "base_position": np.linalg.norm(trajectory[:, :3] - reference[:, :3], axis=1),
        "base_orientation": quat_distance(trajectory[:, 3:7], reference[:, 3:7]),
        "cart_position": np.linalg.norm(trajectory[:, 7:9] - reference[:, 7:9], axis=1),
    }


def main(argv: list[str] | None = None) -> dict:
    """Runs every engine, prints the table, writes ``report.json`` and ``divergence.png`` to ``--out-dir``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the reference reset")
    parser.add_argument("--duration", type=float, default=2.0, help="seconds of each open-loop sequence")
    parser.add_argument(
        "--genesis-physics", nargs="+", default=["training"], choices=sorted(pamp_physics.PHYSICS_CONFIGS),
        help="pamp physics configurations whose solver settings Genesis uses (one scene each)",
    )
    parser.add_argument("--out-dir", type=pathlib.Path, default=pathlib.Path("outputs/sim2sim"))
    args = parser.parse_args(argv)
    if args.duration < max(REPORT_TIMES):
        parser.error(f"--duration={args.duration} must reach the last report time {max(REPORT_TIMES)} s")

    reference = MujocoRunner("training", args.seed)
    initial = read_mujoco_state(reference.task, reference.physics)
    sequences = action_sequences(reference.task.holding_action, args.duration)
    runners: dict[str, MujocoRunner | GenesisRunner] = {
        REFERENCE: reference,
        "mujoco/evaluation": MujocoRunner("evaluation", args.seed),
    }
    build_seconds = {}
    for physics in args.genesis_physics:
        start = time.perf_counter()
        runners[f"genesis/{physics}"] = GenesisRunner(physics, reference.ctrl_range)
        build_seconds[f"genesis/{physics}"] = time.perf_counter() - start

    trajectories = {name: {seq: runner.run(initial, actions) for seq, actions in sequences.items()}
                    for name, runner in runners.items()}
    dt = pamp_physics.CONTROL_TIMESTEP
    times = (np.arange(len(sequences["trot"])) + 1) * dt
    report: dict = {"seed": args.seed, "reference": REFERENCE, "initial_trunk_height": float(initial.robot_qpos[0, 2]),
                    "engines": {}}
    for name, runs in trajectories.items():
        errors = divergence(runs["trot"], trajectories[REFERENCE]["trot"])
        stand = runs["stand"]
        last = max(1, int(round(0.5 / dt)))
        trot_moved = runs["trot"][-1, 7:9] - initial.cart_qpos[0, :2]
        entry = {
            "standing_height": float(stand[-last:, 2].mean()),
            "stand_cart_drift": float(np.linalg.norm(stand[-1, 7:9] - initial.cart_qpos[0, :2])),
            "trot_cart_distance": float(np.linalg.norm(trot_moved)),
            "divergence": {
                f"{t:g}s": {key: float(value[int(round(t / dt)) - 1]) for key, value in errors.items()}
                for t in REPORT_TIMES
            },
        }
        runner = runners[name]
        if isinstance(runner, GenesisRunner):
            entry["control_step_ms"] = 1e3 * float(np.median(runner.step_seconds))
            entry["scene_build_s"] = build_seconds[name]
        report["engines"][name] = entry
    print_table(report)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "report.json").write_text(json.dumps(report, indent=2))
    plot(trajectories, times, args.out_dir / "divergence.png")
    print(f"wrote {args.out_dir / 'report.json'} and {args.out_dir / 'divergence.png'}")
    return report


def print_table(report: dict) -> None:
    """The consistency table: divergence from the reference after each report time, standing height."""
    header = f"{'engine':<20} {'t':>5} {'base pos (m)':>13} {'base ori (rad)':>15} {'cart pos (m)':>13}"
    print(f"Trot from the same state, divergence from {report['reference']}:")
    print(header)
    print("-" * len(header))
    for name, entry in report["engines"].items():
        if name == report["reference"]:
            continue
        for label, errors in entry["divergence"].items():
            print(f"{name:<20} {label:>5} {errors['base_position']:>13.4f} {errors['base_orientation']:>15.4f} "
                  f"{errors['cart_position']:>13.4f}")
    print()
    print(f"{'engine':<20} {'standing height (m)':>20} {'stand cart drift (m)':>21} {'trot cart travel (m)':>21}")
    for name, entry in report["engines"].items():
        print(f"{name:<20} {entry['standing_height']:>20.4f} {entry['stand_cart_drift']:>21.4f} "
              f"{entry['trot_cart_distance']:>21.4f}")
    for name, entry in report["engines"].items():
        if "control_step_ms" in entry:
            print(f"{name}: scene build {entry['scene_build_s']:.1f} s, one 60 Hz control step (4 substeps, 1 env) "
                  f"{entry['control_step_ms']:.2f} ms")


def plot(trajectories: dict, times: np.ndarray, path: pathlib.Path) -> None:
    """Divergence curves of the trot and trunk height of the stand, one line per engine."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    reference = trajectories[REFERENCE]["trot"]
    titles = {
        "base_position": "trot: trunk position error (m)",
        "base_orientation": "trot: trunk orientation error (rad)",
        "cart_position": "trot: cart position error (m)",
    }
    for name, runs in trajectories.items():
        errors = divergence(runs["trot"], reference)
        for ax, key in zip(axes.flat[:3], titles):
            ax.plot(times, errors[key], label=name)
        axes.flat[3].plot(times, runs["stand"][:, 2], label=name)
    for ax, title in zip(axes.flat[:3], titles.values()):
        ax.set_title(title)
    axes.flat[3].set_title("stand: trunk height (m)")
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    for t in REPORT_TIMES:
        for ax in axes.flat[:3]:
            ax.axvline(t, color="0.8", lw=0.8, zorder=0)
    axes.flat[0].legend()
    fig.suptitle(f"Same initial state, same open-loop actions; reference {REFERENCE}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()

"""How far the training physics drifts from the evaluation physics, and whether it stays stable.

* **Divergence**: the same open-loop action sequence, from the same reset state (same seed, so
  the same terrain, spawn and domain randomization), stepped in each physics configuration;
  reported: base position difference (m) and base orientation difference (rad) after 1, 2 and 5 s,
  relative to the ``evaluation`` configuration. Sequences: ``stand`` (the default pose),
  ``sway`` (smooth sinusoidal joint targets around it) and ``random`` (uniform actions, held for
  0.1 s each: a robot that falls over).
* **Stability**: the largest joint acceleration (``|qacc|``) of a few hundred control steps of
  uniform random actions; the training configuration must keep it below 1e8 (the lead found
  MuJoCo's Newton solver capped at 10/50 iterations exceeding it once the robot collapses).

* **Cost**: CPU time of the physics (``mj_step`` x 4) per control step in the stability rollout.
* **acc_refresh** (``--acc-refresh``): the same open-loop sequences through the batched stage-1 env
  with ``acc_refresh=True`` and ``False``; base position/orientation difference after 1, 2, 5 s and
  the difference of the summed foot contact forces (the acceleration-stage quantity the mode changes).

Besides pamp's two configurations, ``--variants`` names candidate training settings
(:data:`VARIANTS`: no arm-ground contacts, fewer line-search iterations, a looser solver
tolerance, fewer convex-collision iterations, the CG solver). Only the physics runs: PD targets set
through the robot, ``mj_step`` 4 times per control step, no task logic and no early termination.

    python -m benchmarks.fidelity              # the two pamp configurations
    python -m benchmarks.fidelity --quick      # seconds; what tests/test_benchmarks.py runs
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Sequence

import mujoco
import numpy as np

from benchmarks._report import benchmark_parser, comma_list, run_benchmark
from pamp import physics as pamp_physics
from pamp.envs import make_composer_environment
from pamp.robots import layout as robot_layout
from pamp.tasks.geometry import quat_distance
from pamp.tasks.locomotion import LocomotionConfig, LocomotionTask

REPORT_TIMES = (1.0, 2.0, 5.0)
STABILITY_LIMIT = 1e8  # rad/s^2


def _no_arm_ground_contacts(task: LocomotionTask) -> None:
    """Arm geoms stop colliding with the ground (they still touch the cart, for stage 2)."""
    arm_bodies = set(task.robot.arm_bodies)
    for geom in task.robot.mjcf_model.find_all("geom"):
        if geom.parent in arm_bodies and geom.contype:
            geom.contype = 0
            geom.conaffinity = pamp_physics.CART_BIT


def _option(**values):
    def apply(task: LocomotionTask) -> None:
        task.root_entity.mjcf_model.option.set_attributes(**values)
    return apply


@dataclasses.dataclass(frozen=True)
class PhysicsVariant:
    """A physics configuration, optionally with an MJCF edit applied to the task before compiling."""

    name: str
    config: pamp_physics.PhysicsConfig
    edit: object = None  # callable(task) or None

    def build_task(self, config: LocomotionConfig) -> LocomotionTask:
        """The stage-1 task compiled with this variant."""
        task = LocomotionTask(config, physics_config=self.config)
        if self.edit is not None:
            self.edit(task)
        return task


#: Candidate training settings, each measured for cost, stability and drift (README: "levers").
VARIANTS: dict[str, PhysicsVariant] = {
    v.name: v
    for v in (
        PhysicsVariant("training", pamp_physics.TRAINING),
        PhysicsVariant("evaluation", pamp_physics.EVALUATION),
        PhysicsVariant("no-arm-ground", pamp_physics.TRAINING, _no_arm_ground_contacts),
        PhysicsVariant("ls10", pamp_physics.TRAINING.with_overrides(ls_iterations=10)),
        PhysicsVariant("tol1e-6", pamp_physics.TRAINING, _option(tolerance=1e-6)),
        PhysicsVariant("ccd10", pamp_physics.TRAINING, _option(ccd_iterations=10)),
        PhysicsVariant("cg", pamp_physics.TRAINING.with_overrides(solver="CG")),
    )
}


def action_sequence(kind: str, num_steps: int, seed: int = 0) -> np.ndarray:
    """(T, 19) open-loop actions of one of the sequences described in the module docstring."""
    default = robot_layout.default_action()
    if kind == "stand":
        return np.tile(default, (num_steps, 1))
    if kind == "sway":
        t = np.arange(num_steps)[:, None] * pamp_physics.CONTROL_TIMESTEP
        phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, robot_layout.NUM_ACTIONS)
        return np.clip(default + 0.3 * np.sin(2 * np.pi * 1.5 * t + phase), -1.0, 1.0)
    if kind == "random":
        hold = max(1, round(0.1 / pamp_physics.CONTROL_TIMESTEP))
        draws = np.random.default_rng(seed).uniform(-1, 1, (num_steps // hold + 1, robot_layout.NUM_ACTIONS))
        return np.repeat(draws, hold, axis=0)[:num_steps]
    raise ValueError(f"action sequence {kind!r}; valid: 'stand', 'sway', 'random'")


def rollout(variant: PhysicsVariant, actions: np.ndarray, *, terrain_flat: bool, seed: int) -> dict:
    """Base positions (T, 3), quaternions (T, 4), the largest |qacc| and the CPU time per control step."""
    config = LocomotionConfig()
    config = dataclasses.replace(config, terrain=dataclasses.replace(config.terrain, flat=terrain_flat))
    env = make_composer_environment(variant.build_task(config), config.episode_length)
    env.random_state.seed(seed)
    env.reset()
    physics, robot = env.physics, env.task.robot
    positions, quaternions, max_qacc, cpu = [], [], 0.0, 0.0
    base = physics.bind(robot.base_body)
    model, data = physics.model.ptr, physics.data.ptr
    for action in actions:
        robot.apply_action(physics, action)
        start = time.thread_time()
        for _ in range(env.task.physics_steps_per_control_step):
            mujoco.mj_step(model, data)
            max_qacc = max(max_qacc, float(np.abs(data.qacc).max()))
        cpu += time.thread_time() - start
        mujoco.mj_kinematics(model, data)  # mj_step leaves the poses of the state before its last integration
        positions.append(np.array(base.xpos))
        quaternions.append(np.array(base.xquat))
    env.close()
    return {"position": np.array(positions), "quaternion": np.array(quaternions), "max_qacc": max_qacc,
            "cpu_per_step": cpu / len(actions)}


def run(
    *,
    variants: Sequence[str] = ("training", "evaluation"),
    sequences: Sequence[str] = ("stand", "sway", "random"),
    duration: float = 5.0,
    stability_steps: int = 300,
    terrain_flat: bool = True,
    seed: int = 0,
    out=sys.stdout,
) -> dict:
    """Runs both checks for every variant (drift is measured against ``evaluation``) and prints a report."""
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise ValueError(f"unknown physics variants {unknown}; valid: {sorted(VARIANTS)}")
    chosen = [VARIANTS[name] for name in variants]
    if "evaluation" not in variants:
        chosen.append(VARIANTS["evaluation"])
    reference = VARIANTS["evaluation"]
    num_steps = int(round(duration / pamp_physics.CONTROL_TIMESTEP))
    times = [t for t in REPORT_TIMES if t <= duration + 1e-9] or [duration]
    report: dict = {"reference": reference.name, "divergence": {}, "max_qacc": {}, "cpu_us_per_step": {}}
    print(f"# physics fidelity vs '{reference.name}' ({'flat' if terrain_flat else 'rough'} terrain, seed {seed})",
          file=out, flush=True)
    for kind in sequences:
        actions = action_sequence(kind, num_steps, seed)
        runs = {v.name: rollout(v, actions, terrain_flat=terrain_flat, seed=seed) for v in chosen}
        ref = runs[reference.name]
        for variant in chosen:
            if variant is reference:
                continue
            run_ = runs[variant.name]
            rows = {}
            for t in times:
                i = int(round(t / pamp_physics.CONTROL_TIMESTEP)) - 1
                rows[t] = {
                    "position_m": float(np.linalg.norm(run_["position"][i] - ref["position"][i])),
                    "orientation_rad": float(quat_distance(run_["quaternion"][i], ref["quaternion"][i])),
                }
            report["divergence"].setdefault(variant.name, {})[kind] = rows
            cells = "  ".join(f"{t:.0f} s: {r['position_m'] * 100:6.2f} cm {np.degrees(r['orientation_rad']):6.2f} deg"
                              for t, r in rows.items())
            print(f"[{kind:6s}] {variant.name:>13s} vs {reference.name}: {cells}", file=out, flush=True)
    actions = action_sequence("random", stability_steps, seed + 1)
    for variant in chosen:
        result = rollout(variant, actions, terrain_flat=terrain_flat, seed=seed)
        report["max_qacc"][variant.name] = result["max_qacc"]
        report["cpu_us_per_step"][variant.name] = result["cpu_per_step"] * 1e6
        verdict = "stable" if result["max_qacc"] < STABILITY_LIMIT else "UNSTABLE"
        print(f"[stability] {variant.name:>13s}: max |qacc| over {stability_steps} random-action steps "
              f"{result['max_qacc']:.3g} rad/s^2 ({verdict}, limit {STABILITY_LIMIT:.0e}); physics "
              f"{result['cpu_per_step'] * 1e6:6.0f} us CPU per control step", file=out, flush=True)
    return report


def acc_refresh_rollout(actions: np.ndarray, acc_refresh: bool, *, terrain_flat: bool, seed: int) -> dict:
    """Base positions (T, 3), quaternions (T, 4) and summed foot forces (T,) of env 0 of a 2-env batched
    stage-1 env driven open loop by ``actions`` (T, 19) (resets, if any, as the env makes them)."""
    import torch

    from pamp.envs import make_locomotion_env

    env = make_locomotion_env(2, terrain="flat" if terrain_flat else "rough", seed=seed, acc_refresh=acc_refresh)
    physics, robot = env.base_env.composer_envs[0].physics, env.tasks[0].robot
    td, positions, quaternions, forces = env.reset(), [], [], []
    for action in torch.as_tensor(actions, dtype=torch.float32):
        stepped, td = env.step_and_maybe_reset(td.set("action", action.expand(2, -1).clone()))
        positions.append(robot.base_position(physics))
        quaternions.append(np.array(physics.bind(robot.base_body).xquat))
        forces.append(float(stepped["next", "robot", "foot_contact_force"][0].sum()))
    env.close()
    return {"position": np.array(positions), "quaternion": np.array(quaternions), "foot_force": np.array(forces)}


def compare_acc_refresh(sequences: Sequence[str], duration: float, *, terrain_flat: bool, seed: int,
                        out=sys.stdout) -> dict:
    """acc_refresh=False against the default mode, per sequence: drift after 1, 2, 5 s, foot-force difference."""
    num_steps = int(round(duration / pamp_physics.CONTROL_TIMESTEP))
    times = [t for t in REPORT_TIMES if t <= duration + 1e-9] or [duration]
    report = {}
    for kind in sequences:
        actions = action_sequence(kind, num_steps, seed)
        on, off = (acc_refresh_rollout(actions, mode, terrain_flat=terrain_flat, seed=seed) for mode in (True, False))
        rows = {}
        for t in times:
            i = int(round(t / pamp_physics.CONTROL_TIMESTEP)) - 1
            rows[t] = {"position_m": float(np.linalg.norm(off["position"][i] - on["position"][i])),
                       "orientation_rad": float(quat_distance(off["quaternion"][i], on["quaternion"][i]))}
        force = np.abs(off["foot_force"] - on["foot_force"])
        report[kind] = {"drift": rows, "foot_force_diff_median_n": float(np.median(force)),
                        "foot_force_diff_max_n": float(force.max()),
                        "foot_force_median_n": float(np.median(on["foot_force"]))}
        cells = "  ".join(f"{t:.0f} s: {r['position_m'] * 100:6.2f} cm {np.degrees(r['orientation_rad']):6.2f} deg"
                          for t, r in rows.items())
        print(f"[{kind:6s}] acc_refresh off vs on: {cells} | summed foot force |diff| median "
              f"{np.median(force):.2f} N, max {force.max():.1f} N (median force {np.median(on['foot_force']):.1f} N)",
              file=out, flush=True)
    return report


def main(argv: Sequence[str] | None = None) -> dict:
    """Command-line entry point."""
    parser = benchmark_parser(__doc__, "1 s, one sequence, 60 stability steps (for tests)")
    parser.add_argument("--variants", type=comma_list, default="training,evaluation",
                        help=f"comma-separated physics variants; all: {','.join(VARIANTS)}")
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--sequences", type=comma_list, default="stand,sway,random")
    parser.add_argument("--stability-steps", type=int, default=300)
    parser.add_argument("--terrain", choices=("flat", "rough"), default="flat")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--acc-refresh", action="store_true",
                        help="instead: compare the batched env's acc_refresh=False mode with the default")
    args = parser.parse_args(argv)
    if args.acc_refresh:
        options = dict(sequences=args.sequences, duration=args.duration, terrain_flat=args.terrain == "flat",
                       seed=args.seed)
        return run_benchmark(lambda **kw: {"acc_refresh": compare_acc_refresh(**kw)}, args, options,
                             dict(sequences=["sway"], duration=1.0))
    options = dict(variants=args.variants, sequences=args.sequences, duration=args.duration,
                   stability_steps=args.stability_steps, terrain_flat=args.terrain == "flat", seed=args.seed)
    return run_benchmark(run, args, options, dict(sequences=["sway"], duration=1.0, stability_steps=60))


if __name__ == "__main__":
    main()

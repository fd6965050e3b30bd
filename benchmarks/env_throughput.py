"""Control steps per second of pamp's batched envs against the raw MuJoCo physics limit.

Both are measured in the same run; the dev machine is shared and its speed drifts over seconds, so
in the serial layout the env and the raw physics alternate every control step (one env step of all
envs, then the same step of the raw copies), the other layouts alternate repeat by repeat; the
figures are medians over repeats and the ratio is taken within each repeat.

* **env**: ``env.step_and_maybe_reset`` (what a collector calls) of
  :func:`pamp.envs.make_locomotion_env` and of the stage-2 :func:`pamp.envs.make_cart_env`,
  with uniform random actions in [-1, 1] (``--actions random``) or the default pose (``default``).
* **raw physics**: ``mujoco.mj_step(model, data, 4)`` on copies of the same compiled and
  randomized models, the same PD targets written into ``ctrl``, the same resets (each env's reset
  state restored at the steps where the env was reset), the same number of threads or processes,
  and no Python task logic.

Layouts (``--layouts``): ``serial`` (one process, one thread), ``threads`` (one process, the
physics in 2 threads), ``processes`` (a ``ParallelEnv`` of 2 workers, each a
``BatchedComposerEnv`` of N/2 envs), ``legacy`` (the former ``SerialEnv`` of ``ComposerWrapper``,
one thread: the "before" figure).

``--acc-refresh on,off`` measures both modes of ``BatchedComposerEnv(acc_refresh=...)`` in the
same run (``on``: composer-identical, the acceleration-stage refresh after every step; ``off``: the
acceleration-stage quantities of the last substep), each repeat stepping the env in every mode
with the raw physics beside it; the ``legacy`` layout exists in ``on`` only.

The cost split (serial layout, microseconds per env step) comes from the batched env's phase
timer (``BatchedComposerEnv.enable_phase_timing``) during the timed loop: the physics is the raw
figure, "acc-stage refresh + step glue" the env's physics phase minus it, TorchRL (step wrapper,
transforms, ``step_mdp``) and inter-process transfer (``processes`` step time minus the serial step
time divided by the workers) are differences.

    python -m benchmarks.env_throughput              # full run (a few minutes)
    python -m benchmarks.env_throughput --quick      # seconds; what tests/test_benchmarks.py runs
"""

from __future__ import annotations

import copy
import dataclasses
import multiprocessing
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import mujoco
import numpy as np
import torch
from torchrl.envs import DoubleToFloat, EnvBase, SerialEnv, TransformedEnv

from benchmarks._report import benchmark_parser, comma_list, run_benchmark
from pamp.envs import BatchedComposerEnv, make_locomotion_env, wrap_composer_task
from pamp.robots import layout as robot_layout

#: The state a raw env is reset to: everything mj_step integrates from (incl. the disturbance wrench).
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
LAYOUTS: dict[str, tuple[int, int]] = {  # name -> (processes, threads per process)
    "serial": (1, 1),
    "threads": (1, 2),
    "processes": (2, 1),
    "legacy": (1, 1),
}


# ----------------------------------------------------------------------------------------- raw physics


@dataclasses.dataclass
class RawPhysics:
    """Copies of the envs' compiled models and reset states, stepped without any task logic."""

    models: list[mujoco.MjModel]
    datas: list[mujoco.MjData]
    initial_states: list[np.ndarray]
    actuator_ids: list[np.ndarray]
    substeps: int

    @classmethod
    def from_env(cls, batched: BatchedComposerEnv) -> "RawPhysics":
        """Snapshots every env of an in-process batched env as it is now (call after a reset)."""
        models, datas, states, ids = [], [], [], []
        for env in batched.composer_envs:
            model = copy.deepcopy(env.physics.model.ptr)
            data = mujoco.MjData(model)
            state = np.empty(mujoco.mj_stateSize(model, _STATE_SPEC))
            mujoco.mj_getState(env.physics.model.ptr, env.physics.data.ptr, state, _STATE_SPEC)
            mujoco.mj_setState(model, data, state, _STATE_SPEC)
            models.append(model)
            datas.append(data)
            states.append(state)
            ids.append(np.array(env.physics.bind(env.task.robot.actuators).element_id))
        substeps = batched.composer_envs[0].task.physics_steps_per_control_step
        return cls(models, datas, states, ids, substeps)

    @classmethod
    def concatenate(cls, parts: Sequence["RawPhysics"]) -> "RawPhysics":
        """The envs of several snapshots, in order, as one (same substeps required)."""
        substeps = {part.substeps for part in parts}
        if len(substeps) != 1:
            raise ValueError(f"cannot concatenate raw physics with different substeps {sorted(substeps)}")
        return cls(*(sum((getattr(part, name) for part in parts), []) for name in
                     ("models", "datas", "initial_states", "actuator_ids")), substeps.pop())

    def restore(self) -> None:
        """Puts every raw env back into its snapshot state."""
        for model, data, state in zip(self.models, self.datas, self.initial_states):
            mujoco.mj_setState(model, data, state, _STATE_SPEC)


def _step_raw(raw: RawPhysics, envs: Sequence[int], targets: np.ndarray, resets: np.ndarray) -> float:
    """Steps envs ``envs`` through ``targets`` (T, N, nu), restoring reset states where ``resets``; seconds."""
    models, datas, states, ids, substeps = raw.models, raw.datas, raw.initial_states, raw.actuator_ids, raw.substeps
    start = time.perf_counter()
    for t in range(targets.shape[0]):
        for k in envs:
            model, data = models[k], datas[k]
            if resets[t, k]:
                mujoco.mj_setState(model, data, states[k], _STATE_SPEC)
            data.ctrl[ids[k]] = targets[t, k]
            mujoco.mj_step(model, data, substeps)
    return time.perf_counter() - start


def _raw_process(raw, envs, targets, resets, barrier, results) -> None:
    barrier.wait()
    results.put(_step_raw(raw, envs, targets, resets))


def measure_raw(raw: RawPhysics, targets: np.ndarray, resets: np.ndarray, processes: int, threads: int) -> float:
    """Raw control steps per second over all envs, split over ``processes`` x ``threads`` workers."""
    if processes > 1 and threads > 1:
        raise ValueError("measure processes or threads, not both")
    raw.restore()
    chunks = [list(c) for c in np.array_split(np.arange(len(raw.models)), max(processes, threads)) if len(c)]
    steps = targets.shape[0] * len(raw.models)
    if processes > 1:
        context = multiprocessing.get_context("fork")  # the children inherit the models; nothing is pickled
        barrier, results = context.Barrier(len(chunks)), context.Queue()
        workers = [context.Process(target=_raw_process, args=(raw, c, targets, resets, barrier, results))
                   for c in chunks]
        for worker in workers:
            worker.start()
        elapsed = max(results.get() for _ in workers)
        for worker in workers:
            worker.join()
    elif threads > 1:
        start = time.perf_counter()
        with ThreadPoolExecutor(len(chunks)) as pool:
            list(pool.map(lambda c: _step_raw(raw, c, targets, resets), chunks))
        elapsed = time.perf_counter() - start
    else:
        elapsed = _step_raw(raw, range(len(raw.models)), targets, resets)
    return steps / elapsed


# ------------------------------------------------------------------------------------------------ envs


def make_actions(num_steps: int, num_envs: int, mode: str, seed: int = 0) -> torch.Tensor:
    """(T, N, 19) float32 actions: uniform in [-1, 1] (``random``) or the default pose (``default``)."""
    if mode == "random":
        generator = torch.Generator().manual_seed(seed)
        return torch.rand(num_steps, num_envs, robot_layout.NUM_ACTIONS, generator=generator) * 2 - 1
    if mode == "default":
        default = torch.as_tensor(robot_layout.default_action(), dtype=torch.float32)
        return default.expand(num_steps, num_envs, -1).clone()
    raise ValueError(f"actions={mode!r}; valid: 'random', 'default'")


def measure_env(
    env: EnvBase, actions: torch.Tensor, warmup: int, timed: BatchedComposerEnv | None = None,
    after_step: Callable[[int, np.ndarray], float] | None = None,
) -> tuple[float, np.ndarray, dict | None]:
    """Env control steps per second of a reset + ``step_and_maybe_reset`` loop, its resets (T, N),
    and, if ``timed`` (the env's in-process base) is given, its step phases (s per env step).

    ``after_step(t, resets)``, if given, runs after env step t and returns the seconds it took, which
    the env's rate leaves out (:func:`measure_interleaved` steps the raw physics there).
    """
    td = env.reset()
    for t in range(warmup):
        td["action"] = actions[t % len(actions)]
        _, td = env.step_and_maybe_reset(td)
    td = env.reset()
    timer = timed.enable_phase_timing() if timed is not None else None
    resets = np.zeros(actions.shape[:2], dtype=bool)
    excluded = 0.0
    start = time.perf_counter()
    for t in range(len(actions)):
        td["action"] = actions[t]
        stepped, td = env.step_and_maybe_reset(td)
        if t + 1 < len(actions):
            resets[t + 1] = stepped["next", "done"].reshape(-1).numpy()
        if after_step is not None:
            excluded += after_step(t, resets)
    elapsed = time.perf_counter() - start - excluded
    phases = None
    if timed is not None:
        timed.disable_phase_timing()
        phases = {name: timer[name] / timer["env_steps"] for name in timer if name != "env_steps"}
    return actions.shape[0] * actions.shape[1] / elapsed, resets, phases


def measure_interleaved(
    env: EnvBase, raw: RawPhysics, actions: torch.Tensor, targets: np.ndarray, warmup: int,
    timed: BatchedComposerEnv | None = None,
) -> tuple[float, float, np.ndarray, dict | None]:
    """:func:`measure_env` and :func:`measure_raw` (one thread) alternating every control step.

    Env step t, then raw step t of every env (restoring the raw envs the env reset before step t): a
    shared machine's speed drifts over seconds, and this way the drift hits both rates alike.
    Returns env and raw control steps per second, the resets (T, N) and the env's step phases.
    """
    raw.restore()
    envs = range(len(raw.models))
    raw_times = []

    def step_raw(t: int, resets: np.ndarray) -> float:
        raw_times.append(_step_raw(raw, envs, targets[t:t + 1], resets[t:t + 1]))
        return raw_times[-1]

    env_rate, resets, phases = measure_env(env, actions, warmup, timed, after_step=step_raw)
    return env_rate, actions.shape[0] * actions.shape[1] / sum(raw_times), resets, phases


def base_batched_env(env: EnvBase) -> BatchedComposerEnv:
    """The ``BatchedComposerEnv`` under an env's transforms (however deeply nested)."""
    base = env
    while hasattr(base, "base_env"):
        base = base.base_env
    if not isinstance(base, BatchedComposerEnv):
        raise TypeError(f"expected a BatchedComposerEnv under the transforms, got {type(base).__name__}")
    return base


def make_legacy_env(make_task: Callable[[int], object], num_envs: int, time_limit: float, seed: int) -> EnvBase:
    """The former env: a ``SerialEnv`` of ``ComposerWrapper`` (the "before" figure)."""
    factories = [lambda i=i: wrap_composer_task(make_task(i), time_limit) for i in range(num_envs)]
    env = TransformedEnv(SerialEnv(num_envs, factories), DoubleToFloat())
    env.set_seed(seed)
    return env


#: ``--acc-refresh`` values -> ``BatchedComposerEnv(acc_refresh=...)``.
ACC_REFRESH_MODES: dict[str, bool] = {"on": True, "off": False}


def make_stage_env(stage: str, num_envs: int, layout: str, terrain: str, physics: str, seed: int,
                   acc_refresh: bool = True) -> EnvBase:
    """The stage-1 (``locomotion``) or stage-2 (``cart``) env in one of the LAYOUTS."""
    processes, threads = LAYOUTS[layout]
    if layout == "legacy" and not acc_refresh:
        raise ValueError("the legacy layout (composer's own step) has no acc_refresh=False mode")
    if stage == "locomotion":
        if layout == "legacy":
            from pamp.tasks.locomotion import LocomotionConfig, LocomotionTask
            from pamp.physics import get_physics_config

            config = LocomotionConfig()
            if terrain == "flat":
                config = dataclasses.replace(config, terrain=dataclasses.replace(config.terrain, flat=True))
            physics_config = get_physics_config(physics)
            return make_legacy_env(
                lambda i: LocomotionTask(config, physics_config=physics_config, env_index=i, num_envs=num_envs,
                                         render_meshes=False),
                num_envs, config.episode_length, seed)
        # Without the render meshes, as train_reference.py builds its envs (same dynamics, less memory).
        return make_locomotion_env(num_envs, terrain=terrain, physics=physics, seed=seed,
                                   parallel=processes > 1, num_workers=processes if processes > 1 else None,
                                   physics_threads=threads, acc_refresh=acc_refresh, render_meshes=False)
    if stage == "cart":
        if layout in ("processes", "legacy"):
            raise ValueError(f"layout {layout!r} is not measured for the cart env")
        from pamp.envs import make_cart_env

        env = make_cart_env(num_envs, physics=physics, seed=seed, acc_refresh=acc_refresh, render_meshes=False)
        base_batched_env(env).physics_threads = threads
        return env
    raise ValueError(f"stage={stage!r}; valid: 'locomotion', 'cart'")


@dataclasses.dataclass
class ReferenceEnv:
    """An in-process env of a stage, reset, and raw physics copies of its envs.

    The serial and threads layouts run this env itself; the others are built with the same seed,
    which gives them the same tasks, terrain and randomization as the raw copies.
    """

    stage: str
    num_envs: int
    terrain: str
    physics: str
    seed: int
    env: EnvBase
    raw: RawPhysics

    @classmethod
    def build(cls, stage: str, num_envs: int, terrain: str, physics: str, seed: int) -> "ReferenceEnv":
        """Builds and resets the serial env, then snapshots its physics."""
        env = make_stage_env(stage, num_envs, "serial", terrain, physics, seed)
        env.reset()
        return cls(stage, num_envs, terrain, physics, seed, env, RawPhysics.from_env(base_batched_env(env)))

    @property
    def base(self) -> BatchedComposerEnv:
        """The batched env under the transforms."""
        return base_batched_env(self.env)

    def env_for(self, layout: str, out=sys.stdout, *, acc_refresh: bool = True) -> EnvBase:
        """This env with the layout's physics threads and ``acc_refresh``, or a new env of ``layout``
        (close it after use)."""
        if layout in ("serial", "threads"):
            self.base.physics_threads = LAYOUTS[layout][1]
            self.base.acc_refresh = acc_refresh
            return self.env
        print(f"[{self.stage}] building the {layout!r} env (acc_refresh={acc_refresh}) ...", file=out, flush=True)
        return make_stage_env(self.stage, self.num_envs, layout, self.terrain, self.physics, self.seed, acc_refresh)

    def release(self, env: EnvBase) -> None:
        """Closes ``env`` unless it is this one (worker processes must not outlive a run)."""
        if env is not self.env:
            env.close()


# ---------------------------------------------------------------------------------------------- driver


def _split_name(stage: str, mode: str) -> str:
    """Key of a stage's cost split in the report: the stage, with the mode unless acc refresh is on."""
    return stage if mode == "on" else f"{stage} (acc refresh off)"


@dataclasses.dataclass
class LayoutResult:
    """Medians over repeats for one stage and layout."""

    stage: str
    layout: str
    env_steps_per_s: float
    raw_steps_per_s: float
    ratio: float  # median over repeats of env / raw (serial: alternating every step; else back to back)
    acc_refresh: bool = True
    speedup_vs_refresh: float | None = None  # median over repeats of env rate / the acc_refresh=True env rate


def run(
    *,
    stages: Sequence[str] = ("locomotion", "cart"),
    layouts: Sequence[str] = ("serial", "threads", "processes"),
    num_envs: int = 32,
    steps: int = 200,
    warmup: int = 20,
    repeats: int = 3,
    actions: str = "random",
    terrain: str = "rough",
    physics: str = "training",
    seed: int = 0,
    acc_refresh: Sequence[str] = ("on",),
    out=sys.stdout,
) -> dict:
    """Runs the benchmark and prints a report; returns the figures as a dict."""
    unknown = sorted(set(layouts) - set(LAYOUTS))
    if unknown:
        raise ValueError(f"unknown layouts {unknown}; valid: {sorted(LAYOUTS)}")
    bad_modes = sorted(set(acc_refresh) - set(ACC_REFRESH_MODES))
    if bad_modes or not acc_refresh or len(set(acc_refresh)) != len(acc_refresh):
        raise ValueError(f"acc_refresh={list(acc_refresh)!r}; valid: distinct values of {sorted(ACC_REFRESH_MODES)}")
    report: dict = {"num_envs": num_envs, "steps": steps, "repeats": repeats, "actions": actions,
                    "terrain": terrain, "physics": physics, "acc_refresh": list(acc_refresh), "results": [],
                    "cost_split_us": {}}
    print(f"# env throughput: {num_envs} envs, {steps} steps x {repeats} repeats, {actions} actions, "
          f"{terrain} terrain, '{physics}' physics, torch threads {torch.get_num_threads()}", file=out, flush=True)
    for stage in stages:
        if stage == "cart":
            try:
                from pamp.envs import make_cart_env  # noqa: F401
            except ImportError as error:
                print(f"[cart] skipped: make_cart_env is not available ({error})", file=out, flush=True)
                continue
        # The in-process env provides the raw models (and the cost split); the same seed gives
        # every layout the same tasks.
        print(f"[{stage}] building {num_envs} envs ...", file=out, flush=True)
        reference = ReferenceEnv.build(stage, num_envs, terrain, physics, seed)
        reference_base, raw = reference.base, reference.raw
        action_seq = make_actions(steps, num_envs, actions, seed)
        targets = robot_layout.action_to_joint_targets(np.clip(action_seq.double().numpy(), -1.0, 1.0))
        serial = {}  # mode -> (env time per step, raw time per step, phases) of the serial layout
        for layout in layouts:
            if stage == "cart" and layout in ("processes", "legacy"):
                print(f"[cart] layout {layout!r} skipped (make_cart_env has no parallel or legacy variant)", file=out,
                      flush=True)
                continue
            modes = [mode for mode in acc_refresh if layout != "legacy" or mode == "on"]
            processes, threads = LAYOUTS[layout]
            envs = {}
            rates = {mode: {"env": [], "raw": [], "ratio": [], "phases": []} for mode in modes}
            speedups = []
            try:
                for mode in modes:
                    envs[mode] = reference.env_for(layout, out, acc_refresh=ACC_REFRESH_MODES[mode])
                for _ in range(repeats):
                    for mode in modes:  # modes interleaved within a repeat, raw physics after each
                        env = envs[mode]
                        if env is reference.env:
                            reference.base.acc_refresh = ACC_REFRESH_MODES[mode]
                        if layout == "serial":
                            env_rate, raw_rate, resets, phases = measure_interleaved(
                                env, raw, action_seq, targets, warmup, reference_base)
                        else:
                            env_rate, resets, phases = measure_env(env, action_seq, warmup)
                            raw_rate = measure_raw(raw, targets, resets, processes, threads)
                        record = rates[mode]
                        record["env"].append(env_rate)
                        record["raw"].append(raw_rate)
                        record["ratio"].append(env_rate / raw_rate)
                        if phases is not None:
                            record["phases"].append(phases)
                    if "on" in rates and "off" in rates:
                        speedups.append(rates["off"]["env"][-1] / rates["on"]["env"][-1])
            finally:
                for env in envs.values():
                    reference.release(env)  # worker processes must not outlive an error
                reference.base.acc_refresh = True
            for mode in modes:
                record = rates[mode]
                result = LayoutResult(stage, layout, statistics.median(record["env"]), statistics.median(record["raw"]),
                                      statistics.median(record["ratio"]), ACC_REFRESH_MODES[mode],
                                      statistics.median(speedups) if mode == "off" and speedups else None)
                report["results"].append(dataclasses.asdict(result))
                if layout == "serial":
                    serial[mode] = (1.0 / result.env_steps_per_s, 1.0 / result.raw_steps_per_s,
                                    {name: statistics.median(run[name] for run in record["phases"])
                                     for name in record["phases"][0]})
                speedup = "" if result.speedup_vs_refresh is None else \
                    f" | {result.speedup_vs_refresh:.3f}x the acc-refresh-on env"
                print(f"[{stage}] {layout:9s} (processes {processes}, threads {threads}, acc refresh {mode:3s}): "
                      f"env {result.env_steps_per_s:8.1f} steps/s | raw physics {result.raw_steps_per_s:8.1f} steps/s "
                      f"| ratio {result.ratio:.2f}{speedup}", file=out, flush=True)
                if layout == "processes" and mode in serial:
                    transfer = 1.0 / result.env_steps_per_s - serial[mode][0] / processes
                    report.setdefault("transfer_us", {})[_split_name(stage, mode)] = transfer * 1e6
        reference_base.physics_threads = 1
        for mode, (serial_time, serial_raw_time, serial_phases) in serial.items():
            name = _split_name(stage, mode)
            refresh = "acc-stage refresh + step glue" if mode == "on" else "step glue (no refresh)"
            split = {
                "physics (raw mj_step x4)": serial_raw_time,
                f"{refresh} (physics phase - raw)": serial_phases["physics"] - serial_raw_time,
                "before_step (commands, PD targets)": serial_phases["before_step_and_resets"],
                "task: after_step, observations, reward": serial_phases["task"],
                "output TensorDict": serial_phases["tensordict"],
                "env resets (step_and_maybe_reset)": serial_phases["resets"],
            }
            split["TorchRL step/transforms/step_mdp (difference)"] = serial_time - sum(split.values())
            if name in report.get("transfer_us", {}):
                split["inter-process transfer (difference, processes layout)"] = report["transfer_us"][name] / 1e6
            report["cost_split_us"][name] = {part: value * 1e6 for part, value in split.items()}
            print(f"[{stage}] cost split, serial layout, acc refresh {mode}, us per env step "
                  f"(total {serial_time * 1e6:.0f}):", file=out, flush=True)
            for part, value in split.items():
                print(f"    {part:55s} {value * 1e6:8.1f}  ({value / serial_time:5.1%})", file=out, flush=True)
        reference.env.close()
    return report


def main(argv: Sequence[str] | None = None) -> dict:
    """Command-line entry point."""
    parser = benchmark_parser(__doc__, "2 envs, a few steps, flat terrain, serial and threads layouts (for tests)")
    parser.add_argument("--stages", type=comma_list, default="locomotion,cart")
    parser.add_argument("--layouts", type=comma_list, default="serial,threads,processes")
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--actions", choices=("random", "default"), default="random")
    parser.add_argument("--terrain", choices=("rough", "flat"), default="rough")
    parser.add_argument("--physics", default="training")
    parser.add_argument("--acc-refresh", type=comma_list, default="on",
                        help="comma-separated BatchedComposerEnv acc_refresh modes to measure: on, off")
    args = parser.parse_args(argv)
    options = dict(stages=args.stages, layouts=args.layouts, num_envs=args.num_envs, steps=args.steps,
                   warmup=args.warmup, repeats=args.repeats, actions=args.actions, terrain=args.terrain,
                   physics=args.physics, acc_refresh=args.acc_refresh)
    # A ParallelEnv start (worker spawn) alone takes tens of seconds: processes are left out.
    quick = dict(num_envs=2, steps=8, warmup=2, repeats=1, terrain="flat", layouts=["serial", "threads"])
    return run_benchmark(run, args, options, quick)


if __name__ == "__main__":
    main()

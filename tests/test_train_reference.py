"""The stage-1 PPO recipe: smoke training, exact resume, the policy loader, evaluation, reference collection, bad input."""

from __future__ import annotations

import collections
import copy
import csv
import dataclasses
import json
import math
import multiprocessing
import os
import re
import shutil
import signal
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import matplotlib.image
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale
from torchrl.collectors import Collector
from dm_control import composer
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss

from losses import ReferenceProvenance, ReferenceTransitions
from pamp.arenas import TerrainConfig, TerrainCurriculum
from pamp.robots import layout
from pamp.tasks.commands import CommandConfig
from pamp.tasks.observation_layout import LOCOMOTION_CLOCK_OBSERVATION, LOCOMOTION_OBSERVATION, locomotion_observation
from pamp.tasks.locomotion import (LOCOMOTION_REWARD_WEIGHTS, TRACKING_METRICS, GaitClockConfig, LocomotionConfig,
                                   LocomotionTask)
from recipes import _common, collect_reference, evaluate_reference, train_reference
from recipes._common import GracefulShutdown, RunningMeanStd, load_checkpoint, load_config, load_policy

RECIPES = Path(train_reference.__file__).parent
sys.path.insert(0, str(RECIPES.parent / "scripts"))
import package_reference  # noqa: E402  (scripts/ is not a package)
import plot_checkpoint_evaluations  # noqa: E402
SMOKE_CONFIG = RECIPES / "config_reference_smoke.toml"
WEIGHT_PARTS = ("actor", "critic", "normalizer")


def smoke_config(output_dir: Path, **overrides) -> train_reference.ReferenceTrainConfig:
    """The CI smoke config, writing into ``output_dir``."""
    config = load_config(SMOKE_CONFIG, train_reference.ReferenceTrainConfig)
    return train_reference.with_overrides(config, output_dir=str(output_dir), **overrides)


def read_scalar(run_dir: Path, name: str) -> list[tuple[int, float]]:
    """Rows (env step, value) of one CSVLogger scalar."""
    with open(run_dir / "logs" / "reference" / "scalars" / f"{name}.csv") as f:
        return [(int(step), float(value)) for step, value in csv.reader(f)]


def assert_same_training_state(a: dict, b: dict) -> None:
    """Weights, optimizer, counters, curriculum and RNG of two checkpoints are bit-for-bit equal."""
    for part in WEIGHT_PARTS:
        assert a[part].keys() == b[part].keys()
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), f"{part}.{key} differs"
    for state_a, state_b in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        for key in state_a:
            assert torch.equal(state_a[key], state_b[key]), f"optimizer {key} differs"
    counters_a, counters_b = dict(a["counters"]), dict(b["counters"])
    counters_a.pop("wall_time"), counters_b.pop("wall_time")
    assert counters_a == counters_b
    assert a["curriculum"] == b["curriculum"]
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> tuple[Path, train_reference.TrainSummary]:
    """The smoke config trained uninterrupted: 3 iterations, checkpoints at 2 (interval) and 3 (final)."""
    run_dir = tmp_path_factory.mktemp("smoke")
    summary = train_reference.train(smoke_config(run_dir), config_source=str(SMOKE_CONFIG))
    return run_dir, summary


def test_smoke_run_logs_every_term_and_finite_losses(smoke_run):
    run_dir, summary = smoke_run
    assert summary.counters.iterations == 3 and summary.counters.env_steps == 96 and not summary.interrupted
    assert summary.counters.network_updates == 3 * 2 * 2  # iterations x epochs x minibatches
    for name in ("loss/loss_objective", "loss/loss_critic", "loss/loss_entropy", "loss/kl_approx", "optim/grad_norm"):
        values = [v for _, v in read_scalar(run_dir, name)]
        assert len(values) == 3 and all(math.isfinite(v) for v in values), (name, values)
    steps = [s for s, _ in read_scalar(run_dir, "train/reward")]
    assert steps == [32, 64, 96]
    for name in LOCOMOTION_REWARD_WEIGHTS:
        assert len(read_scalar(run_dir, f"train/reward_terms/{name}")) == 3
    for name in TRACKING_METRICS:
        assert all(v >= 0 for _, v in read_scalar(run_dir, f"train/metrics/{name}"))
    # 0.5 s episodes (30 steps) end during the second 16-step iteration of each env.
    lengths = [v for _, v in read_scalar(run_dir, "train/episode_length")]
    assert lengths and all(1 <= v <= 30 for v in lengths)
    assert read_scalar(run_dir, "train/terrain_level")
    assert all(v > 0 for _, v in read_scalar(run_dir, "throughput/env_steps_per_s"))
    assert summary.seconds_per_iteration > 0 and 0 < summary.collection_fraction < 1

    checkpoint = load_checkpoint(run_dir / "checkpoints" / "latest.pt")  # weights_only
    meta = checkpoint["meta"]
    assert meta["observation_size"] == 77 and meta["action_size"] == 19
    assert meta["env_steps"] == 96 and meta["iterations"] == 3 and meta["reason"] == "final"
    assert meta["config"] == _common.config_to_dict(smoke_config(run_dir))
    assert "git_commit" in meta and meta["wall_time"] > 0
    assert len(checkpoint["curriculum"]) == 2
    interval = load_checkpoint(run_dir / "checkpoints" / "iteration_000002.pt")
    assert interval["meta"]["reason"] == "interval" and interval["meta"]["segment_boundary"]


def test_interrupted_run_resumes_exactly(smoke_run, tmp_path, monkeypatch):
    """N iterations (stopped by SIGINT), then resume M: same numbers as N + M uninterrupted iterations."""
    run_dir, _ = smoke_run
    original_update = train_reference.ppo_update
    calls = []

    def update_then_interrupt(*args, **kwargs):
        calls.append(None)
        stats = original_update(*args, **kwargs)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGINT)  # arrives mid-iteration 2: the run stops after it
        return stats

    monkeypatch.setattr(train_reference, "ppo_update", update_then_interrupt)
    first = train_reference.train(smoke_config(tmp_path / "first"), config_source=str(SMOKE_CONFIG))
    monkeypatch.undo()
    assert first.interrupted and first.counters.iterations == 2
    interrupt_checkpoint = load_checkpoint(first.checkpoint)
    assert interrupt_checkpoint["meta"]["reason"] == "interrupt"
    assert_same_training_state(interrupt_checkpoint, load_checkpoint(run_dir / "checkpoints" / "iteration_000002.pt"))

    resumed = train_reference.main(["--resume", str(first.checkpoint), "--output-dir", str(tmp_path / "resumed")])
    assert resumed.counters.iterations == 3 and not resumed.interrupted
    assert_same_training_state(load_checkpoint(resumed.checkpoint),
                               load_checkpoint(run_dir / "checkpoints" / "iteration_000003.pt"))


def test_resume_in_the_runs_directory_replaces_the_rows_logged_after_its_checkpoint(smoke_run, tmp_path):
    """Resuming iteration 2 where iteration 3 was logged: every step once, the resumed rows equal to the originals."""
    run_dir, _ = smoke_run
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    train_reference.main(["--resume", str(copy / "checkpoints" / "iteration_000002.pt"), "--output-dir", str(copy)])
    assert [s for s, _ in read_scalar(copy, "train/reward")] == [32, 64, 96]
    assert read_scalar(copy, "train/reward") == read_scalar(run_dir, "train/reward")  # an exact resume
    scalars = copy / "logs" / "reference" / "scalars"
    for path in scalars.rglob("*.csv"):
        steps = [s for s, _ in read_scalar(copy, path.relative_to(scalars).with_suffix("").as_posix())]
        assert steps == sorted(set(steps)), path


def test_drop_csv_rows_after_keeps_rows_up_to_the_step_and_refuses_other_files(tmp_path):
    scalars = tmp_path / "scalars"
    (scalars / "train").mkdir(parents=True)
    (scalars / "train" / "reward.csv").write_text("32,1.0\n64,2.0\n96,3.0\n64,2.5\n")
    (scalars / "lr.csv").write_text("32,0.1\n")
    assert _common.drop_csv_rows_after(scalars, 64) == 1  # the 96 row; both 64 rows stay
    assert (scalars / "train" / "reward.csv").read_text() == "32,1.0\n64,2.0\n64,2.5\n"
    assert (scalars / "lr.csv").read_text() == "32,0.1\n"
    (scalars / "notes.csv").write_text("step,value\n")
    with pytest.raises(ValueError, match=r"notes\.csv:1: step 'step' is not an integer"):
        _common.drop_csv_rows_after(scalars, 64)
    with pytest.raises(ValueError, match="step must be a non-negative int, got -1"):
        _common.drop_csv_rows_after(scalars, -1)


def test_two_worker_processes_train_exactly_like_one_process(smoke_run, tmp_path):
    """env.num_workers = 2 (a ParallelEnv; curriculum saved and restored in the workers) repeats the smoke run."""
    run_dir, _ = smoke_run
    summary = train_reference.train(smoke_config(tmp_path, **{"env.num_workers": 2}), config_source="two workers")
    assert summary.counters.iterations == 3
    parallel, serial = (load_checkpoint(d / "checkpoints" / "latest.pt") for d in (tmp_path, run_dir))
    assert_same_training_state(parallel, serial)
    assert parallel["meta"]["config"]["env"]["num_workers"] == 2
    # Episode statistics come from transforms appended to the parallel env (StepCounter, RewardSum).
    for name in ("train/episode_length", "train/episode_return"):
        assert read_scalar(tmp_path, name) == read_scalar(run_dir, name)
    # A run may resume with another worker count: 2 iterations in one process, the third in two workers.
    resumed = train_reference.main(["--resume", str(run_dir / "checkpoints" / "iteration_000002.pt"),
                                    "--num-workers", "2", "--output-dir", str(tmp_path / "resumed")])
    assert_same_training_state(load_checkpoint(resumed.checkpoint), serial)


def test_worker_errors_come_back_and_leave_the_workers_alive():
    env = train_reference.make_train_env(smoke_config(Path("unused"), **{"env.num_workers": 2}))
    try:
        states = _common.curriculum_states(env)
        with pytest.raises(ValueError, match=r"ckpt\.pt: curriculum of env 1: .*num_levels=3"):
            _common.load_curriculum_states(env, [states[0], {**states[1], "num_levels": 3}], source="ckpt.pt")
        with pytest.raises(TypeError, match="commands=.*must be a CommandConfig"):
            _common.call_with_tasks(env, _common.set_command_config, {"lin_vel_x": (0.0, 1.0)})
        assert _common.curriculum_states(env) == states  # both workers still answer
    finally:
        env.close()


def test_command_curriculum_widens_the_ranges_with_the_iteration(smoke_run):
    run_dir, _ = smoke_run
    task = load_config(SMOKE_CONFIG, train_reference.ReferenceTrainConfig).task
    assert [task.command_curriculum.progress(i) for i in range(4)] == [0.0, 0.5, 1.0, 1.0]
    assert task.commands_at(0).heading_offset == (-0.2, 0.2)
    assert task.commands_at(1).heading_offset == pytest.approx(((-0.2 - np.pi) / 2, (0.2 + np.pi) / 2))
    assert task.commands_at(2) == CommandConfig()  # the smoke config's [task.commands]: the paper's
    assert [v for _, v in read_scalar(run_dir, "progress/command_curriculum")] == [0.0, 0.5, 1.0]
    step = dataclasses.replace(task.command_curriculum, iterations=(5, 5))  # a step change at iteration 5
    assert [step.progress(i) for i in (0, 4, 5, 6)] == [0.0, 0.0, 1.0, 1.0]
    env = train_reference.make_train_env(smoke_config(run_dir))
    try:
        _common.call_with_tasks(env, _common.set_command_config, task.commands_at(2))
        tasks = _common.get_tasks(env)
        assert all(t.config is tasks[0].config for t in tasks)  # still one shared config (batched hooks)
        assert tasks[0].config.commands == task.commands_at(2)
    finally:
        env.close()


def test_cli_resumes_a_checkpoint_written_before_newer_settings(smoke_run, tmp_path):
    """``--resume`` alone fills the settings an older checkpoint predates with what it ran with."""
    run_dir, _ = smoke_run
    old = load_checkpoint(run_dir / "checkpoints" / "iteration_000002.pt")
    del old["meta"]["config"]["env"]["num_workers"]  # the run's value is the legacy one, 1
    path = _common.save_checkpoint(tmp_path / "old.pt", old)
    resumed = train_reference.main(["--resume", str(path), "--output-dir", str(tmp_path / "resumed")])
    assert_same_training_state(load_checkpoint(resumed.checkpoint),
                               load_checkpoint(run_dir / "checkpoints" / "iteration_000003.pt"))
    assert load_checkpoint(resumed.checkpoint)["meta"]["config"]["env"]["num_workers"] == 1


def test_load_policy_acts_deterministically_with_the_frozen_normalizer(smoke_run):
    run_dir, _ = smoke_run
    path = run_dir / "checkpoints" / "latest.pt"
    checkpoint = load_checkpoint(path)
    policy = load_policy(path)
    observation = torch.randn(5, 77)
    with set_exploration_type(ExplorationType.RANDOM):  # what a collector sets
        first = policy(TensorDict({"observation": observation}, [5]))["action"]
    second = policy(TensorDict({"observation": observation}, [5]))["action"]
    assert torch.equal(first, second) and first.shape == (5, 19)
    assert first.abs().max() < 1.0

    # The mean action of the trained actor: tanh(loc) of its MLP on the normalized observation, scaled
    # into the policy's box (the leg joints bounded by meta.model.leg_action_bound, the arm the env's).
    model = checkpoint["meta"]["model"]
    normalizer = RunningMeanStd(77, clip=model["observation_clip"])
    normalizer.load_state_dict(checkpoint["normalizer"])
    assert normalizer.count.item() == 96  # every collected observation, once
    loc = policy(TensorDict({"observation": observation}, [5]))["loc"]
    half_width = torch.tensor(list(model["leg_action_bound"]) * 4 + [1.0] * 7)
    assert torch.allclose(first, half_width * torch.tanh(loc))
    assert (first[:, :12].abs() <= half_width[:12]).all()
    normalized = policy(TensorDict({"observation": observation}, [5]))["observation_normalized"]
    assert torch.allclose(normalized, normalizer(observation))
    with pytest.raises(RuntimeError, match="frozen"):
        (frozen,) = [m for m in policy.modules() if isinstance(m, RunningMeanStd)]
        frozen.update(observation)


def test_adaptive_learning_rate_follows_the_kl():
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(2))], lr=1e-4)
    assert train_reference.adapt_learning_rate(optimizer, kl=0.05, desired_kl=0.01) == pytest.approx(1e-4 / 1.5)
    assert train_reference.adapt_learning_rate(optimizer, kl=0.01, desired_kl=0.01) == pytest.approx(1e-4 / 1.5)
    assert train_reference.adapt_learning_rate(optimizer, kl=0.001, desired_kl=0.01) == pytest.approx(1e-4)
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)
    for _ in range(50):
        train_reference.adapt_learning_rate(optimizer, kl=1.0, desired_kl=0.01)
    assert optimizer.param_groups[0]["lr"] == train_reference.ADAPTIVE_LR_BOUNDS[0]
    # A lower floor lets the lr follow the KL further down.
    for _ in range(50):
        train_reference.adapt_learning_rate(optimizer, kl=1.0, desired_kl=0.01, bounds=(1e-6, 1e-2))
    assert optimizer.param_groups[0]["lr"] == 1e-6
    # A group marked adaptive: False (the velocity estimator's) keeps its lr, first or not; the others follow group 0's.
    for fixed_first in (True, False):
        fixed = {"params": [torch.nn.Parameter(torch.zeros(1))], "lr": 1e-3, "adaptive": False}
        adaptive = {"params": [torch.nn.Parameter(torch.zeros(1))]}
        mixed = torch.optim.Adam([fixed, adaptive] if fixed_first else [adaptive, fixed], lr=1e-4)
        assert train_reference.adapt_learning_rate(mixed, kl=0.001, desired_kl=0.01) == pytest.approx(1.5e-4)
        assert sorted(group["lr"] for group in mixed.param_groups) == [pytest.approx(1.5e-4), 1e-3]
    settings = dict(lr=1e-4, desired_kl=0.01, adam_eps=1e-8, max_grad_norm=1.0, adaptive_lr_bounds=(1e-5, 1e-2),
                    velocity_estimator_lr=1e-3)
    with pytest.raises(ValueError, match="lr_schedule='cosine'"):
        train_reference.OptimSection(lr_schedule="cosine", **settings)
    with pytest.raises(ValueError, match=r"adaptive_lr_bounds=\[0.001, 1e-05\]"):
        train_reference.OptimSection(lr_schedule="adaptive", **{**settings, "adaptive_lr_bounds": (1e-3, 1e-5)})


def test_session1_checkpoint_resumes_only_with_its_own_config():
    shipped = RECIPES.parent / "checkpoints" / "reference_session1" / "policy.pt"
    saved = train_reference.with_legacy_defaults(load_checkpoint(shipped)["meta"]["config"])
    assert saved["task"]["lin_vel_tracking_sharpness"] == 16.0 and saved["optim"]["lr_schedule"] == "fixed"
    session1 = load_config(RECIPES / "config_reference_session1.toml", train_reference.ReferenceTrainConfig)
    train_reference.check_resume_config(saved, _common.config_to_dict(session1), checkpoint=shipped, source="session1")
    current = load_config(RECIPES / "config_reference.toml", train_reference.ReferenceTrainConfig)
    with pytest.raises(ValueError, match=r"policy.pt.*task.lin_vel_tracking_sharpness: checkpoint 16.0 vs 4.0"):
        train_reference.check_resume_config(saved, _common.config_to_dict(current), checkpoint=shipped, source="current")
    # It predates the leg-action bound: it acted over the whole box (the parametrized test below checks
    # that load_policy rebuilds each shipped policy's box from its bound).
    assert saved["model"]["leg_action_bound"] == [1.0, 1.0, 1.0]


def _policy_box_high(leg_action_bound) -> torch.Tensor:
    """Upper corner of the policy box in the env's [-1, 1] box: (hip, thigh, calf) bounds per leg, the arm's whole range."""
    return torch.tensor(list(leg_action_bound) * 4 + [1.0] * 7)


SHIPPED_REFERENCE_POLICIES = sorted((RECIPES.parent / "checkpoints").glob("reference*/policy.pt"))


def test_the_main_reference_policy_is_shipped():
    assert RECIPES.parent / "checkpoints" / "reference" / "policy.pt" in SHIPPED_REFERENCE_POLICIES


@pytest.mark.parametrize("shipped", SHIPPED_REFERENCE_POLICIES, ids=lambda path: path.parent.name)
def test_shipped_reference_resumes_with_its_cards_config_and_acts_within_its_leg_bound(shipped):
    checkpoint = load_checkpoint(shipped)
    card = json.loads((shipped.parent / "policy.json").read_text())
    # The card's resume command names the config file that continues the run.
    resume_args = card["resume"].split()
    config_path = RECIPES.parent / resume_args[resume_args.index("--config") + 1]
    saved = train_reference.with_legacy_defaults(checkpoint["meta"]["config"])
    current = load_config(config_path, train_reference.ReferenceTrainConfig)
    train_reference.check_resume_config(saved, _common.config_to_dict(current), checkpoint=shipped, source=str(config_path))
    assert checkpoint["meta"]["segment_boundary"]  # an interval checkpoint: a resume repeats the run exactly
    bound = _policy_box_high(saved["model"]["leg_action_bound"])
    policy_box = load_policy(shipped).actor.spec["action"].space
    assert torch.equal(policy_box.high, bound) and torch.equal(policy_box.low, -bound)
    assert card["env_steps"] == checkpoint["meta"]["env_steps"] and card["iterations"] == checkpoint["meta"]["iterations"]
    for terrain in ("flat", "rough"):
        assert card["evaluation"]["results_mean_ci95"][terrain]["episodes"] >= 500


@pytest.mark.parametrize("path", sorted(RECIPES.glob("config_reference*.toml")), ids=lambda path: path.stem)
def test_every_shipped_stage1_config_loads(path):
    """Each experiment config (and its ``base`` chain) parses strictly and builds the recipe's policy box."""
    config = load_config(path, train_reference.ReferenceTrainConfig)
    box = config.model.policy_action_spec(_common.bounded_action_spec([-1.0] * 19, [1.0] * 19)).space
    assert torch.equal(box.high, _policy_box_high(config.model.leg_action_bound))


def test_reward_weight_overrides_reach_the_training_envs(tmp_path):
    """``[task.reward_weight_overrides]`` replaces those weights in every env; the others keep their defaults."""
    config = smoke_config(tmp_path, **{"task.reward_weight_overrides": {"track_ee_pos": 60.0},
                                        "task.feet_air_time_target": 0.4})
    env = train_reference.make_train_env(config)
    try:
        for task in _common.get_tasks(env):
            assert task._config.feet_air_time_target == 0.4
            weights = task._config.reward_weights
            assert weights["track_ee_pos"] == 60.0
            assert {k: v for k, v in weights.items() if k != "track_ee_pos"} == {
                k: v for k, v in LOCOMOTION_REWARD_WEIGHTS.items() if k != "track_ee_pos"}
    finally:
        env.close()
    arm = load_config(RECIPES / "config_reference_arm_weight.toml", train_reference.ReferenceTrainConfig)
    assert arm.task.reward_weight_overrides == {"track_ee_pos": 60.0}
    assert load_config(RECIPES / "config_reference.toml", train_reference.ReferenceTrainConfig).task.reward_weight_overrides == {}


def test_arm_init_std_factor_scales_the_arm_and_gripper_std_only():
    arm_std = load_config(RECIPES / "config_reference_arm_std.toml", train_reference.ReferenceTrainConfig).model
    default = load_config(RECIPES / "config_reference.toml", train_reference.ReferenceTrainConfig).model
    box = _common.bounded_action_spec([-1.0] * 19, [1.0] * 19)
    observation = TensorDict({"observation": torch.randn(3, 77)}, [3])
    torch.manual_seed(0)
    scaled = _common.make_ppo_models(arm_std, 77, box).actor(observation.clone())  # the actor writes in place
    torch.manual_seed(0)
    plain = _common.make_ppo_models(default, 77, box).actor(observation.clone())
    legs = layout.NUM_LEG_JOINTS
    assert torch.allclose(scaled["scale"][:, :legs], torch.full((3, legs), 0.5))
    assert torch.allclose(scaled["scale"][:, legs:], torch.full((3, 19 - legs), 0.2))
    assert torch.equal(plain["scale"], torch.full((3, 19), 0.5))
    assert torch.equal(scaled["loc"], plain["loc"])  # the same networks: the factor draws no random numbers


def test_min_action_std_floors_the_policy_scale():
    config = load_config(RECIPES / "config_reference_std_floor.toml", train_reference.ReferenceTrainConfig).model
    assert config.min_action_std == 0.2
    models = _common.make_ppo_models(config, 77, _common.bounded_action_spec([-1.0] * 19, [1.0] * 19))
    (scale_module,) = [m for m in models.actor.modules() if isinstance(m, AddStateIndependentNormalScale)]
    with torch.no_grad():
        scale_module.state_independent_scale.fill_(-10.0)  # std e^-10, as a collapsed policy would reach
    scale = models.actor(TensorDict({"observation": torch.randn(3, 77)}, [3]))["scale"]
    assert torch.allclose(scale, torch.full_like(scale, 0.2))


def test_leg_action_bound_shrinks_only_the_leg_joints_of_the_policy_box():
    config = load_config(RECIPES / "config_reference.toml", train_reference.ReferenceTrainConfig).model
    config = dataclasses.replace(config, leg_action_bound=(0.25, 0.5, 0.75))
    env_box = _common.bounded_action_spec([0.0] * layout.NUM_ACTIONS, [2.0] * layout.NUM_ACTIONS)
    box = config.policy_action_spec(env_box).space
    for index, name in enumerate(layout.ACTUATED_JOINT_NAMES):
        fraction = {"hip": 0.25, "thigh": 0.5, "calf": 0.75}.get(name.split("_")[1], 1.0)
        fraction = fraction if name in layout.LEG_JOINT_NAMES else 1.0
        assert box.low[index].item() == pytest.approx(1.0 - fraction), name
        assert box.high[index].item() == pytest.approx(1.0 + fraction), name
    with pytest.raises(ValueError, match=r"leg_action_bound=\[0.5, 1.5, 0.5\]"):
        dataclasses.replace(config, leg_action_bound=(0.5, 1.5, 0.5))
    with pytest.raises(ValueError, match=r"leg_action_bound=\[0.5, 0.5\]"):
        dataclasses.replace(config, leg_action_bound=(0.5, 0.5))


def test_gaussian_kl_matches_torch_distributions():
    config = load_config(SMOKE_CONFIG, train_reference.ReferenceTrainConfig)
    action_spec = _common.bounded_action_spec([-1.0] * layout.NUM_ACTIONS, [1.0] * layout.NUM_ACTIONS)
    models = _common.make_ppo_models(config.model, 77, action_spec)
    batch = TensorDict({"observation": torch.randn(6, 77), "loc": torch.randn(6, layout.NUM_ACTIONS),
                        "scale": torch.rand(6, layout.NUM_ACTIONS) + 0.1}, [6])
    current = models.actor.get_dist_params(batch.select("observation").clone())
    expected = torch.distributions.kl_divergence(
        torch.distributions.Normal(batch["loc"], batch["scale"]), torch.distributions.Normal(current["loc"], current["scale"])
    ).sum(-1).mean().item()
    assert train_reference.gaussian_kl(batch, models.actor) == pytest.approx(expected, rel=1e-5)
    same = batch.update({"loc": current["loc"], "scale": current["scale"]})
    assert train_reference.gaussian_kl(same, models.actor) == pytest.approx(0.0, abs=1e-6)


def test_running_mean_std_merges_batches_exactly():
    normalizer = RunningMeanStd(3, clip=10.0)
    generator = torch.Generator().manual_seed(0)
    batches = [torch.randn(n, 3, generator=generator) * 4 + 2 for n in (7, 1, 12)]
    for batch in batches:
        normalizer.update(batch)
    data = torch.cat(batches).double().numpy()
    np.testing.assert_allclose(normalizer.mean.numpy(), data.mean(0), rtol=1e-12)
    np.testing.assert_allclose(normalizer.var.numpy(), data.var(0), rtol=1e-12)
    expected = np.clip((data - data.mean(0)) / np.sqrt(data.var(0) + RunningMeanStd.EPS), -10, 10)
    np.testing.assert_allclose(normalizer(torch.as_tensor(data)).numpy(), expected, rtol=1e-10)
    with pytest.raises(ValueError, match="size 4"):
        normalizer.update(torch.zeros(2, 4))


def test_graceful_shutdown_flags_the_first_signal_and_restores_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with GracefulShutdown() as shutdown:
        os.kill(os.getpid(), signal.SIGTERM)
        assert shutdown.requested is signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before


# ------------------------------------------------------------------------------------- evaluation


def test_gait_statistics_of_a_trot_a_pace_and_of_standing():
    period = np.arange(200) % 20 < 10  # 10 steps down, 10 up
    trot = np.stack([period, ~period, ~period, period], axis=1)  # FL, FR, RL, RR: FL+RR vs FR+RL
    stats = evaluate_reference.gait_statistics(trot)
    for foot in layout.FOOT_NAMES:
        assert stats[f"duty_factor/{foot}"] == pytest.approx(0.5)
    assert stats["correlation/FL_RR"] == pytest.approx(1.0)
    assert stats["correlation/FR_RL"] == pytest.approx(1.0)
    assert stats["correlation/diagonal_pairs"] == pytest.approx(-1.0)
    assert stats["correlation/FL_RL"] == pytest.approx(-1.0) and stats["correlation/FR_RR"] == pytest.approx(-1.0)
    pace = evaluate_reference.gait_statistics(np.stack([period, ~period, period, ~period], axis=1))  # left vs right
    assert pace["correlation/FL_RL"] == pytest.approx(1.0) and pace["correlation/FR_RR"] == pytest.approx(1.0)
    assert pace["correlation/FL_RR"] == pytest.approx(-1.0) and math.isnan(pace["correlation/diagonal_pairs"])
    standing = evaluate_reference.gait_statistics(np.ones((50, 4), dtype=bool))
    assert standing["duty_factor/FL"] == 1.0 and math.isnan(standing["correlation/FL_RR"])
    assert math.isnan(standing["phase/FL_RR"]) and math.isnan(standing["phase_regularity/FL_RR"])  # no touchdown
    with pytest.raises(ValueError, match="bool array"):
        evaluate_reference.gait_statistics(np.ones((50, 3), dtype=bool))
    with pytest.raises(ValueError, match=r"steps must be a \(200,\) bool mask"):
        evaluate_reference.gait_statistics(trot, np.ones(199, dtype=bool))


def test_relative_phases_tell_a_trot_a_pace_and_a_bound_apart_whatever_the_duty_factor():
    """Diagonal / lateral / front phases: trot 0 / 0.5 / 0.5, pace 0.5 / 0 / 0.5, bound 0.5 / 0.5 / 0; a lag shows."""
    for duty in (10, 14):  # of a 20-step stride: duty factors 0.5 and 0.7
        stance = np.arange(400) % 20 < duty
        late = np.roll(stance, 10)  # half a stride later
        gaits = {"trot": (stance, late, late, stance), "pace": (stance, late, stance, late),
                 "bound": (stance, stance, late, late)}
        expected = {"trot": (0.0, 0.5, 0.5), "pace": (0.5, 0.0, 0.5), "bound": (0.5, 0.5, 0.0)}
        for gait, feet in gaits.items():
            phases = evaluate_reference.relative_phases(np.stack(feet, axis=1))
            diagonal, lateral, front = expected[gait]
            assert phases["phase/FL_RR"] == pytest.approx(diagonal) and phases["phase/FR_RL"] == pytest.approx(diagonal)
            assert phases["phase/FL_RL"] == pytest.approx(lateral) and phases["phase/FR_RR"] == pytest.approx(lateral)
            assert phases["phase/FL_FR"] == pytest.approx(front)
            assert all(phases[f"phase_regularity/{pair}"] == pytest.approx(1.0)
                       for pair in ("FL_RR", "FR_RL", "FL_RL", "FR_RR", "FL_FR"))
        # RR two steps behind FL: a tenth of a stride, however long the stance.
        lagged = evaluate_reference.relative_phases(np.stack([stance, late, late, np.roll(stance, 2)], axis=1))
        assert lagged["phase/FL_RR"] == pytest.approx(0.1)
    # A phase that wanders has a low regularity; strides that leave the mask do not count.
    rng = np.random.default_rng(0)
    stance = np.arange(400) % 20 < 10
    wandering = np.stack([stance] * 4, axis=1)  # RR's stance is redrawn per stride below
    for start in range(0, 400, 20):
        wandering[start:start + 20, 3] = np.roll(stance[:20], int(rng.integers(0, 20)))
    assert evaluate_reference.relative_phases(wandering)["phase_regularity/FL_RR"] < 0.6
    trot = np.stack([stance, ~stance, ~stance, stance], axis=1)
    mask = np.zeros(400, dtype=bool)
    mask[100:115] = True  # shorter than a 20-step stride: no stride lies inside it
    assert math.isnan(evaluate_reference.relative_phases(trot, mask)["phase/FL_RR"])
    mask[100:141] = True  # two strides of RR, each with a touchdown of FL
    assert evaluate_reference.relative_phases(trot, mask)["phase/FL_RR"] == pytest.approx(0.0)


def test_walking_gait_leaves_out_standing_slow_and_settling_steps():
    """``gait_walking``: the contacts of the settled steps commanded >= 0.5 m/s only (a trot here, four feet down else)."""
    settle, minimum = evaluate_reference.SPEED_SETTLE_STEPS, evaluate_reference.WALKING_GAIT_MIN_STEPS
    command = np.r_[np.zeros(2 * settle), np.full(settle + 2 * minimum, 0.6), np.full(2 * settle, 0.3)]
    np.testing.assert_array_equal(np.flatnonzero(evaluate_reference.walking_steps(command)),
                                  np.arange(3 * settle, 3 * settle + 2 * minimum))
    steps = command.size
    period = np.arange(steps) % 20 < 10
    contact = np.ones((steps, 4), dtype=bool)
    walking = evaluate_reference.walking_steps(command)
    contact[walking] = np.stack([period, ~period, ~period, period], axis=1)[walking]  # a trot while walking
    contact[~walking] = np.stack([period, ~period, period, ~period], axis=1)[~walking]  # a pace elsewhere
    forces = torch.as_tensor(contact, dtype=torch.float32)[None] * 50.0
    lin_vel_command = torch.zeros(1, steps, 2)
    lin_vel_command[0, :, 0] = torch.as_tensor(command, dtype=torch.float32)
    zeros = torch.zeros(1, steps, 1)
    rollout = TensorDict({
        "terrain_level": zeros,
        "next": {"done": zeros.bool(), "terminated": zeros.bool(),
                 "robot": {"foot_contact_force": forces, "ee_pos": torch.zeros(1, steps, 3),
                           "base_lin_vel": torch.zeros(1, steps, 3)},
                 "commands": {"ee_pos": torch.zeros(1, steps, 3), "lin_vel": lin_vel_command},
                 "metrics": {name: zeros for name in TRACKING_METRICS}},
    }, [1, steps])
    (record,) = evaluate_reference.episode_records(rollout, contact_threshold=1.0)
    assert record["walking/correlation/FL_RR"] == pytest.approx(1.0)  # the trot
    assert record["walking/correlation/FL_RL"] == pytest.approx(-1.0)
    assert record["walking/phase/FL_RR"] == pytest.approx(0.0) and record["walking/phase/FL_RL"] == pytest.approx(0.5)
    assert record["phase/FL_RL"] < 0.25  # the whole episode is mostly the pace
    assert record["correlation/FL_RL"] > 0.3  # the whole episode is mostly the pace
    summary = evaluate_reference.summarize([record], gait_available=True)
    assert summary["gait_walking"]["correlation/FR_RL"]["mean"] == pytest.approx(1.0)
    # Too few walking steps: no walking statistics for that episode (left out of the means).
    (short,) = evaluate_reference.episode_records(rollout[:, :3 * settle + minimum - 1], contact_threshold=1.0)
    assert math.isnan(short["walking/duty_factor/FL"])
    assert evaluate_reference.summarize([short], gait_available=True)["gait_walking"]["duty_factor/FL"]["n"] == 0


def test_correlation_of_a_float32_constant_is_nan_without_a_warning():
    held = np.full(7, 0.1, dtype=np.float32)
    assert held.std() != 0  # float32 rounding: the case np.corrcoef turns into 0/0
    moving = np.linspace(0.0, 1.0, 7, dtype=np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert math.isnan(evaluate_reference._correlation(held, moving))
        assert evaluate_reference._correlation(moving, 2 * moving) == pytest.approx(1.0)


def test_episode_records_take_each_envs_first_episode(monkeypatch):
    monkeypatch.setattr(evaluate_reference, "SPEED_SETTLE_STEPS", 1)  # speed bins from the second step on
    steps = 6
    done = torch.zeros(2, steps, 1, dtype=torch.bool)
    terminated = torch.zeros_like(done)
    done[0, 2] = terminated[0, 2] = True  # env 0 falls at its third step, then a second episode starts
    done[1, 5] = True  # env 1 reaches the time limit
    metric = torch.arange(2 * steps, dtype=torch.float32).reshape(2, steps, 1)
    forces = torch.zeros(2, steps, 4)
    forces[..., 0] = 50.0
    # Env 0's arm follows its commands along x and y (two commands: at steps 0 and 2), holds z still.
    ee_command = torch.zeros(2, steps, 3)
    ee_command[0, :, 0] = ee_command[0, :, 1] = ee_command[0, :, 2] = torch.tensor([0.2, 0.2, 0.5, 0.5, 0.5, 0.5])
    ee_reached = ee_command.clone()
    ee_reached[0, :, 1] = 0.8 - 0.5 * ee_command[0, :, 1]  # moves the other way: correlation -1
    ee_reached[0, :, 2] = 0.3
    # Env 1 is commanded 0.4 m/s forward and walks at 0.5 m/s with 0.05 m/s of side drift.
    lin_vel_command = torch.zeros(2, steps, 2)
    lin_vel_command[1, :, 0] = 0.4
    base_lin_vel = torch.zeros(2, steps, 3)
    base_lin_vel[1, :, 0], base_lin_vel[1, :, 1] = 0.5, 0.05
    rollout = TensorDict({
        "terrain_level": torch.tensor([3.0, 5.0])[:, None, None].expand(2, steps, 1),
        "next": {"done": done, "terminated": terminated,
                 "robot": {"foot_contact_force": forces, "ee_pos": ee_reached, "base_lin_vel": base_lin_vel},
                 "commands": {"ee_pos": ee_command, "lin_vel": lin_vel_command},
                 "metrics": {name: metric for name in TRACKING_METRICS}},
    }, [2, steps])
    first, second = evaluate_reference.episode_records(rollout, contact_threshold=1.0,
                                                       terrain_types=["grid_boxes", "pyramids"])
    assert (first["terrain_type"], second["terrain_type"]) == ("grid_boxes", "pyramids")
    np.testing.assert_allclose(second["speed_bins"][2], [5, 5 * 0.4, 5 * 0.5, 5 * 0.25])  # bin 0.30-0.50
    np.testing.assert_allclose(first["speed_bins"][0], [2, 0, 0, 0])  # stand, steps 2-3 of its 3
    assert second["speed_bins"].sum() == pytest.approx(5 + 2.0 + 2.5 + 1.25)
    assert (first["survived"], first["length"], first["lin_vel_error"]) == (False, 3, pytest.approx(1.0))
    assert (second["survived"], second["length"], second["lin_vel_error"]) == (True, 6, pytest.approx(8.5))
    assert first["duty_factor/FL"] == 1.0 and first["duty_factor/FR"] == 0.0
    assert (first["terrain_level"], second["terrain_level"]) == (3, 5)
    assert first["ee_command_correlation/x"] == pytest.approx(1.0)
    # Settled steps (SPEED_SETTLE_STEPS = 1 here): env 0's EE command changes at step 2, so of its 3 steps only
    # step 1 is settled (metric 1.0); env 1 holds one command, so every step but its first is.
    assert first["settled/lin_vel_error"] == pytest.approx(1.0)
    assert second["settled/lin_vel_error"] == pytest.approx(np.mean([7, 8, 9, 10, 11]))  # all but the first step
    assert first["ee_command_correlation/y"] == pytest.approx(-1.0)
    assert math.isnan(first["ee_command_correlation/z"])  # a still arm: undefined
    assert math.isnan(second["ee_command_correlation/x"])  # a constant command: undefined
    summary = evaluate_reference.summarize([first, second], gait_available=True)
    assert summary["ee_command_correlation"]["x"] == {"mean": pytest.approx(1.0), "ci95": None, "n": 1}
    assert summary["survival_rate"]["mean"] == 0.5 and summary["survival_rate"]["n"] == 2
    assert summary["survival_rate"]["ci95"] == pytest.approx(0.98, abs=0.01)
    low, high = summary["survival_rate"]["wilson95"]
    assert low == pytest.approx(0.0945, abs=1e-3) and high == pytest.approx(0.9055, abs=1e-3)  # Wilson, 1 of 2
    assert summary["terrain_levels"] == {"3": 1, "5": 1}
    assert summary["survival_by_level"]["3"]["mean"] == 0.0 and summary["survival_by_level"]["5"]["mean"] == 1.0
    assert summary["survival_by_level"]["5"]["wilson95"] == [pytest.approx(0.2065, abs=1e-3), 1.0]  # 1 of 1
    assert {t: (stat["mean"], stat["n"]) for t, stat in summary["survival_by_terrain_type"].items()} == {
        "grid_boxes": (0.0, 1), "pyramids": (1.0, 1)}
    by_type_and_level = {t: {level: (stat["mean"], stat["n"]) for level, stat in by_level.items()}
                         for t, by_level in summary["survival_by_terrain_type_and_level"].items()}
    assert by_type_and_level == {"grid_boxes": {"3": (0.0, 1)}, "pyramids": {"5": (1.0, 1)}}
    assert summary["speed_by_command"]["0.30-0.50"] == {"steps": 5, "command_mean": pytest.approx(0.4),
                                                        "speed_mean": pytest.approx(0.5), "speed_std": pytest.approx(0.0, abs=1e-6)}
    with pytest.raises(ValueError, match="terrain_types has 1 entries for a rollout of 2 envs"):
        evaluate_reference.episode_records(rollout, contact_threshold=1.0, terrain_types=["slope"])


def test_proportion_ci95_rejects_values_other_than_0_and_1():
    assert _common.proportion_ci95([]) == {"mean": None, "ci95": None, "n": 0, "wilson95": None}
    assert _common.proportion_ci95([True] * 10)["wilson95"][0] == pytest.approx(0.722, abs=1e-3)
    with pytest.raises(ValueError, match=r"outcomes must be a 1-d sequence of 0/1 or bool values, got array\(\[0\. , 0\.5\]\)"):
        _common.proportion_ci95([0.0, 0.5])


def test_speed_bins_leave_out_the_second_after_each_command_change():
    settle = evaluate_reference.SPEED_SETTLE_STEPS
    # 0.2 m/s for 2 s (walked at 0.1 and 0.3 alternately), then 0.9 m/s for 1.5 s (walked at 1.2).
    command = np.r_[np.full(2 * settle, 0.2), np.full(3 * settle // 2, 0.9)]
    speed = np.r_[np.tile([0.1, 0.3], settle), np.full(3 * settle // 2, 1.2)]
    speed[:settle] = 5.0  # the settling steps: left out
    speed[2 * settle:3 * settle] = -5.0
    sums = evaluate_reference.speed_bin_sums(command, speed)
    np.testing.assert_allclose(sums[1], [settle, 0.2 * settle, 0.2 * settle, 0.05 * settle])  # bin 0.10-0.30
    np.testing.assert_allclose(sums[6 - 1], [settle // 2, 0.9 * (settle // 2), 1.2 * (settle // 2), 1.44 * (settle // 2)])
    assert sums[[0, 2, 3, 4]].sum() == 0
    table = evaluate_reference._speed_by_command([{"speed_bins": sums}, {"speed_bins": sums}])
    assert list(table) == ["stand", "0.10-0.30", "0.30-0.50", "0.50-0.70", "0.70-0.85", "0.85-1.00"]
    assert table["0.10-0.30"] == {"steps": 2 * settle, "command_mean": pytest.approx(0.2),
                                  "speed_mean": pytest.approx(0.2), "speed_std": pytest.approx(0.1)}
    assert table["0.85-1.00"]["speed_mean"] == pytest.approx(1.2) and table["0.85-1.00"]["speed_std"] == pytest.approx(0.0, abs=1e-6)
    assert table["0.30-0.50"] == {"steps": 0, "command_mean": None, "speed_mean": None, "speed_std": None}
    with pytest.raises(ValueError, match=r"command \(3,\) and speed \(2,\)"):
        evaluate_reference.speed_bin_sums(np.zeros(3), np.zeros(2))
    # Bin edges belong to the bin above them, also as float32 (0.7 is 0.69999999 there); 1.0 to the last bin.
    edges = np.array([0.0, 0.1, 0.3, 0.5, 0.7, 0.85, 1.0], dtype=np.float32)
    per_edge = [evaluate_reference.speed_bin_sums(np.full(settle + 1, edge), np.zeros(settle + 1))[:, 0] for edge in edges]
    assert [int(np.flatnonzero(counts)[0]) for counts in per_edge] == [0, 1, 2, 3, 4, 5, 5]
    with pytest.raises(ValueError, match=r"commanded speeds \[1\.2\] lie outside the bins \[0\.0, 1\.0\]"):
        evaluate_reference.speed_bin_sums(np.full(3, 1.2), np.zeros(3))
    with pytest.raises(ValueError, match=r"non-finite entries at steps \[1\]"):
        evaluate_reference.speed_bin_sums(np.zeros(3), np.array([0.0, np.nan, 0.0]))


def test_ee_reach_bins_pool_the_error_after_each_ee_command_change():
    settle = evaluate_reference.SPEED_SETTLE_STEPS
    # A near command (x 0.2 m) held 2 s and missed by 0.3 m, then a far one (x 0.5 m) held 1.5 s and missed by 0.1 m.
    near, far = np.array([0.2, 0.1, 0.3]), np.array([0.5, -0.2, 0.2])
    command = np.r_[np.tile(near, (2 * settle, 1)), np.tile(far, (3 * settle // 2, 1))]
    reached = command + np.r_[np.tile([0.0, 0.3, 0.0], (2 * settle, 1)), np.tile([0.0, 0.0, -0.1], (3 * settle // 2, 1))]
    reached[:settle] = 9.0  # the settling steps: left out
    reached[2 * settle:3 * settle] = -9.0
    sums = evaluate_reference.ee_reach_bin_sums(command, reached)
    np.testing.assert_allclose(sums, [[settle, 0.2 * settle, 0.3 * settle], [0, 0, 0],
                                      [settle // 2, 0.5 * (settle // 2), 0.1 * (settle // 2)]])
    # A change on any axis restarts the settling second: y alone moves here.
    moved = command.copy()
    moved[settle + 5:2 * settle, 1] += 0.05
    assert evaluate_reference.ee_reach_bin_sums(moved, moved)[0, 0] == 5
    table = evaluate_reference.ee_error_by_reach([{"ee_reach_bins": sums}] * 2)
    assert list(table) == ["<0.25", "0.25-0.40", ">=0.40"]
    assert table["<0.25"] == {"steps": 2 * settle, "command_x_mean": pytest.approx(0.2),
                              "ee_pos_error_mean": pytest.approx(0.3)}
    assert table["0.25-0.40"] == {"steps": 0, "command_x_mean": None, "ee_pos_error_mean": None}
    # The outer bins are open (a config may widen the paper's 0.1-0.6 m); an edge belongs to the bin above it.
    per_x = [evaluate_reference.ee_reach_bin_sums(np.full((settle + 1, 3), x), np.zeros((settle + 1, 3)))[:, 0]
             for x in (0.0, 0.25, 0.4, 0.9)]
    assert [int(np.flatnonzero(counts)[0]) for counts in per_x] == [0, 1, 2, 2]
    # A one-step episode (done at its first step) has nothing settled, and no change to find.
    assert evaluate_reference.ee_reach_bin_sums(np.full((1, 3), 0.3), np.zeros((1, 3))).sum() == 0
    assert evaluate_reference.speed_bin_sums(np.full(1, 0.5), np.zeros(1)).sum() == 0
    with pytest.raises(ValueError, match=r"command \(4, 3\) and reached \(4, 2\) must both be \(T, 3\)"):
        evaluate_reference.ee_reach_bin_sums(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"non-finite entries at steps \[2\]"):
        evaluate_reference.ee_reach_bin_sums(np.zeros((4, 3)), np.array([[0.0] * 3, [0.0] * 3, [np.nan, 0, 0], [0.0] * 3]))


def _evaluate_smoke_run(smoke_run, tmp_path: Path, terrain: str, *, episodes: int, num_envs: int) -> dict:
    """``evaluate_reference.py`` on the smoke run's latest checkpoint, 0.25 s episodes: the terrain's results."""
    run_dir, _ = smoke_run
    output = tmp_path / "eval.json"
    evaluate_reference.main([str(run_dir / "checkpoints" / "latest.pt"), "--episodes", str(episodes), "--num-envs",
                             str(num_envs), "--episode-length", "0.25", "--terrains", terrain, "--output", str(output)])
    return json.loads(output.read_text())["results"][terrain]


def test_evaluate_writes_a_report_on_flat_ground(smoke_run, tmp_path):
    flat = _evaluate_smoke_run(smoke_run, tmp_path, "flat", episodes=4, num_envs=2)
    # 0.25 s episodes end within the settling second: every speed bin is empty.
    assert [stat["steps"] for stat in flat["speed_by_command"].values()] == [0] * 6
    assert [stat["steps"] for stat in flat["ee_error_by_reach"].values()] == [0] * 3
    assert not {"survival_by_level", "survival_by_terrain_type", "survival_by_terrain_type_and_level"} & set(flat)  # one level
    assert flat["episodes"] == 4 and "distinct_tiles" not in flat
    assert 0.0 <= flat["survival_rate"]["mean"] <= 1.0
    assert 1 <= flat["episode_length_steps"]["mean"] <= 15  # 0.25 s at 60 Hz
    for name in TRACKING_METRICS:
        assert flat[name]["n"] == 4 and flat[name]["mean"] >= 0 and flat[name]["ci95"] >= 0
    # Within the settling second throughout: no settled step, so the settled errors are undefined (n = 0).
    assert all(stat["n"] == 0 for stat in flat["settled"].values())
    # 0.25 s episodes hold one command each: its correlation with the reached position is undefined.
    assert flat["ee_command_correlation"] == {axis: {"mean": None, "ci95": None, "n": 0} for axis in "xyz"}
    if flat["gait"] is None:  # pamp's env does not output the foot contact forces (yet)
        assert "foot_contact_force" in flat["gait_unavailable"]
    else:
        assert 0.0 <= flat["gait"]["duty_factor/FL"]["mean"] <= 1.0


def test_evaluate_reports_survival_by_level_and_terrain_type_on_the_rough_mix(smoke_run, tmp_path):
    rough = _evaluate_smoke_run(smoke_run, tmp_path, "rough", episodes=8, num_envs=4)
    by_type, by_level = rough["survival_by_terrain_type"], rough["survival_by_level"]
    # Two rounds of 4 envs on the schedule's first 8 tiles (seed 0): their types and levels.
    config = LocomotionConfig().terrain
    tiles = evaluate_reference.tile_schedule(config.num_levels, config.num_columns, 2, 4, 0).reshape(-1, 2)
    expected_types = collections.Counter(config.column_types[column] for _, column in tiles)
    assert {t: stat["n"] for t, stat in by_type.items()} == expected_types
    assert rough["terrain_levels"] == {str(level): count for level, count in
                                       sorted(collections.Counter(tiles[:, 0].tolist()).items())}
    assert rough["distinct_tiles"] == 8
    assert sum(stat["n"] for stat in by_level.values()) == 8
    cells = rough["survival_by_terrain_type_and_level"]
    assert {t: sum(stat["n"] for stat in levels.values()) for t, levels in cells.items()} == {
        t: stat["n"] for t, stat in by_type.items()}
    assert all(0.0 <= stat["mean"] <= 1.0 for stat in (*by_type.values(), *by_level.values()))


def test_tile_schedule_visits_every_tile_alike():
    schedule = evaluate_reference.tile_schedule(10, 20, 8, 64, seed=1)
    assert schedule.shape == (8, 64, 2)
    tiles, visits = np.unique(schedule.reshape(-1, 2), axis=0, return_counts=True)
    assert len(tiles) == 200 and visits.min() == 2 and visits.max() == 3  # 512 episodes over 200 tiles
    assert (schedule[..., 0] < 10).all() and (schedule[..., 1] < 20).all()
    np.testing.assert_array_equal(schedule, evaluate_reference.tile_schedule(10, 20, 8, 64, seed=1))
    assert not np.array_equal(schedule, evaluate_reference.tile_schedule(10, 20, 8, 64, seed=2))
    with pytest.raises(ValueError, match="rounds must be an int >= 1, got 0"):
        evaluate_reference.tile_schedule(10, 20, 0, 64, seed=1)


def test_every_rough_round_runs_on_its_scheduled_tiles(smoke_run, monkeypatch):
    """Each round puts the envs on the next tiles of the schedule (levels and terrain types), not the last round's."""
    run_dir, _ = smoke_run
    captured = []
    original = evaluate_reference.episode_records
    monkeypatch.setattr(evaluate_reference, "episode_records",
                        lambda rollout, threshold, types: captured.append(
                            (rollout["terrain_level"][:, 0, 0].int().tolist(), list(types)))
                        or original(rollout, threshold, types))
    policy = load_policy(run_dir / "checkpoints" / "latest.pt")
    evaluate_reference.evaluate_terrain(policy, "rough", num_episodes=24, num_envs=8, episode_length=0.25,
                                        physics="training", seed=3, contact_threshold=1.0)
    config = LocomotionConfig().terrain
    schedule = evaluate_reference.tile_schedule(config.num_levels, config.num_columns, 3, 8, 3)
    assert len(captured) == 3 and captured[0] != captured[1]
    for (levels, types), tiles in zip(captured, schedule):
        assert levels == tiles[:, 0].tolist()
        assert types == [config.column_types[column] for column in tiles[:, 1]]


def test_evaluate_refuses_a_partial_last_round_and_a_bad_contact_threshold(smoke_run):
    run_dir, _ = smoke_run
    checkpoint = run_dir / "checkpoints" / "latest.pt"
    with pytest.raises(ValueError, match=r"num_episodes=500 is not a multiple of num_envs=64.*use 512 episodes"):
        evaluate_reference.evaluate(checkpoint, terrains=["flat"], num_episodes=500, num_envs=64)
    for threshold in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="contact_threshold=.* N must be finite and > 0"):
            evaluate_reference.evaluate(checkpoint, terrains=["flat"], num_episodes=2, num_envs=2,
                                        contact_threshold=threshold)


def test_mean_ci95_leaves_out_undefined_values_only_when_told():
    assert _common.mean_ci95([1.0, float("nan"), 3.0], allow_undefined=True) == {
        "mean": 2.0, "ci95": pytest.approx(1.96 * math.sqrt(2) / math.sqrt(2)), "n": 2}
    with pytest.raises(ValueError, match=r"1 of 3 values are not finite \(at \[1\]\)"):
        _common.mean_ci95([1.0, float("nan"), 3.0])


def test_checkpoint_evaluations_plot_against_iteration(smoke_run, tmp_path, capsys):
    run_dir, _ = smoke_run
    reports = []
    for name in ("iteration_000002.pt", "latest.pt"):  # iterations 2 and 3
        reports.append(tmp_path / f"{name}.json")
        evaluate_reference.main([str(run_dir / "checkpoints" / name), "--episodes", "2", "--num-envs", "2",
                                 "--episode-length", "0.25", "--terrains", "flat", "--output", str(reports[-1])])
    out = tmp_path / "survival.png"
    capsys.readouterr()  # the evaluations' printout
    plot_checkpoint_evaluations.main([str(reports[1]), str(reports[0]), "--terrain", "flat", "--out", str(out)])
    table = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in table[1:3]] == ["2", "3"]  # sorted by iteration
    for line, report in zip(table[1:3], reports):
        flat = json.loads(report.read_text())["results"]["flat"]
        assert line.split()[1:2] == [f"{100 * flat['survival_rate']['mean']:.1f}"]
        assert line.split()[-2:] == [f"{flat['lin_vel_error']['mean']:.3f}", f"{flat['ee_pos_error']['mean']:.3f}"]
    height, width, _ = matplotlib.image.imread(out).shape
    assert width > 3 * height  # three panels side by side
    other_seed = json.loads(reports[1].read_text())
    other_seed["settings"]["seed"] = 7
    (tmp_path / "seed7.json").write_text(json.dumps(other_seed))
    with pytest.raises(ValueError, match=r"seed = 7 in .*seed7.json but 0 in"):
        plot_checkpoint_evaluations.load_evaluations([reports[0], tmp_path / "seed7.json"], "flat")
    with pytest.raises(ValueError, match=r"more than one evaluation of one iteration: \{2: \[.*iteration_000002"):
        plot_checkpoint_evaluations.load_evaluations([reports[0], reports[0]], "flat")
    with pytest.raises(ValueError, match="has no 'rough' results; it has \\['flat'\\]"):
        plot_checkpoint_evaluations.load_evaluations(reports, "rough")


def test_package_reference_merges_reports_from_before_and_after_the_history_setting(tmp_path):
    """A report written before ``settings.observation_history`` existed ran without a history: it merges with a new
    one that says 0, and not with one that says 5."""
    meta = {"iterations": 7}
    old = {"checkpoint_meta": meta, "settings": {"seed": 1}, "results": {"flat": {"episodes": 4}}}
    new = {"checkpoint_meta": meta, "settings": {"seed": 1, "observation_history": 0}, "results": {"rough": {}}}
    merged = package_reference.merge_evaluations([old, new], tmp_path / "policy.pt")
    assert merged["settings"] == {"seed": 1, "observation_history": 0} and set(merged["results"]) == {"flat", "rough"}
    with pytest.raises(ValueError, match=r"reports disagree on settings: .*'observation_history': 5"):
        package_reference.merge_evaluations([old, {**new, "settings": {"seed": 1, "observation_history": 5}}],
                                            tmp_path / "policy.pt")


def test_package_reference_ships_an_interval_checkpoint_with_its_card(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    interval = run_dir / "checkpoints" / "iteration_000002.pt"
    report = tmp_path / "eval_flat.json"
    evaluate_reference.main([str(interval), "--episodes", "2", "--num-envs", "2", "--episode-length", "0.25",
                             "--terrains", "flat", "--output", str(report)])
    out = tmp_path / "shipped"
    card = package_reference.package(interval, [report], run_dir / "logs" / "reference", out, "smoke")
    assert {p.name for p in out.iterdir()} == {"policy.pt", "policy.json", "evaluation.json", "training_curves.png", "logs"}
    assert json.loads((out / "policy.json").read_text()) == card
    assert card["iterations"] == 2 and card["env_steps"] == 64 and card["config"]["env"]["num_envs"] == 2
    assert "--episodes 2" in card["evaluation"]["commands"][0]
    assert card["evaluation"]["results_mean_ci95"]["flat"]["episodes"] == 2
    assert_same_training_state(torch.load(out / "policy.pt", weights_only=False), torch.load(interval, weights_only=False))
    # The run went on to iteration 3; the shipped logs end at the shipped iteration 2.
    assert [s for s, _ in read_scalar(run_dir, "train/reward")] == [32, 64, 96]
    shipped_rows = (out / "logs" / "scalars" / "train" / "reward.csv").read_text().splitlines()
    assert [int(row.split(",")[0]) for row in shipped_rows] == [32, 64]
    # A corrected warm-start record on the card (here a made-up one of the same source) survives re-packaging.
    card["init_from"] = {"path": "moved/policy.pt", "git_commit": "abc", "iterations": 7, "env_steps": 70}
    (out / "policy.json").write_text(json.dumps(card))
    checkpoint = torch.load(out / "policy.pt", weights_only=False)
    checkpoint["meta"]["init_from"] = {"path": "/old/policy.pt", "git_commit": "abc", "iterations": 7, "env_steps": 70}
    torch.save(checkpoint, out / "policy.pt")
    repackaged = package_reference.package(out / "policy.pt", [report], out / "logs", out, "again",
                                           resume_config="recipes/other.toml", additional_evaluations=[report])
    assert repackaged["iterations"] == 2 and "recipes/other.toml" in repackaged["resume"]
    assert repackaged["init_from"]["path"] == "moved/policy.pt"
    assert repackaged["additional_evaluation"]["results_mean_ci95"]["flat"]["episodes"] == 2
    assert (out / "logs" / "scalars").is_dir() and (out / "evaluation_additional.json").is_file()
    with pytest.raises(ValueError, match="latest.pt is not an interval checkpoint"):
        package_reference.package(run_dir / "checkpoints" / "latest.pt", [report], run_dir / "logs" / "reference",
                                  tmp_path / "other", "final checkpoints do not resume exactly")
    with pytest.raises(ValueError, match="flat.*more than one report"):
        package_reference.merge_evaluations([json.loads(report.read_text())] * 2, interval)


# -------------------------------------------------------------------------------- reference data


def test_collect_reference_writes_both_projections(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    summary = collect_reference.collect(run_dir / "checkpoints" / "latest.pt", tmp_path / "ref", num_envs=1,
                                        steps_per_env=40, steps_per_batch=20, warmup_steps=5)
    partial = ReferenceTransitions.load(tmp_path / "ref" / "partial",
                                        expected_spec=collect_reference.make_projection("partial").spec)
    full = ReferenceTransitions.load(tmp_path / "ref" / "full",
                                     expected_spec=collect_reference.make_projection("full").spec)
    assert len(partial) == len(full) == summary["partial"]["transitions"]
    if summary["_run"]["terminations"] == 0:  # one episode (20 s), less its 5 warm-up steps
        assert len(partial) == 40 - 5
    else:  # a fall ends a transition that is left out, and the next episode has its own warm-up
        assert len(partial) < 40 - 5
    assert (partial.state_dim, full.state_dim) == (3 + 12 + 12, 3 + 3 + 20 + 20 + 3 + 4)
    # The partial state is a sub-vector of the full one: base ang. vel. and the leg joints' pos./vel.
    legs = list(range(12))
    full_states = full.transitions()["amp_state"]
    expected = torch.cat([full_states[:, 0:3], full_states[:, 6:26][:, legs], full_states[:, 26:46][:, legs]], dim=1)
    assert torch.equal(partial.transitions()["amp_state"], expected)
    assert summary["partial"]["bytes"] > 0


def test_collect_reference_refuses_existing_or_mismatched_data(tmp_path):
    partial = collect_reference.make_projection("partial")
    stored = ReferenceTransitions(partial.spec, ReferenceProvenance("test", "test", 1), max_size=4)
    states = torch.zeros(4, partial.out_size)
    stored.extend(TensorDict({"amp_state": states, "next": {"amp_state": states}}, [4]))
    stored.save(tmp_path / "data")
    with pytest.raises(ValueError, match="projection spec mismatch.*data"):
        collect_reference.check_output_directory(tmp_path / "data", collect_reference.make_projection("full"))
    with pytest.raises(FileExistsError, match="already holds 4"):
        collect_reference.check_output_directory(tmp_path / "data", partial)
    with pytest.raises(ValueError, match="'half'"):
        collect_reference.make_projection("half")


# -------------------------------------------------------------------------------------- bad input


BAD_CONFIGS = [  # (TOML text, error type, message pattern)
    (f'base = "{SMOKE_CONFIG}"\n[loss]\nclip_eps = 0.1\n', KeyError, r"bad\.toml.*loss\.clip_eps"),
    (f'base = "{SMOKE_CONFIG}"\n[env]\nnum_envs = "two"\n', TypeError, r"bad\.toml.*env\.num_envs.*int"),
    ('seed = 0\n[env]\nnum_envs = 2\n', KeyError, r"bad\.toml.*missing.*device"),
    (f'base = "{SMOKE_CONFIG}"\n[loss]\nnum_minibatches = 5\n', ValueError,
     r"bad\.toml.*not divisible by loss\.num_minibatches=5"),
    (f'base = "{SMOKE_CONFIG}"\n[task.command_curriculum.start]\nee_pos_z = [0.4, 0.15]\n', ValueError,
     r"bad\.toml: \[task\.command_curriculum\.start\] .*ee_pos_z"),
    (f'base = "{SMOKE_CONFIG}"\n[task.command_curriculum]\niterations = [1, 2, 3]\n', TypeError,
     r"bad\.toml.*task\.command_curriculum\.iterations.*2 values"),
    (f'base = "{SMOKE_CONFIG}"\n[env]\nnum_workers = 3\n', ValueError, r"bad\.toml.*env\.num_workers=3.*num_envs=2"),
    (f'base = "{SMOKE_CONFIG}"\n[model]\nmin_action_std = 0.8\n', ValueError,
     r"bad\.toml: \[model\] model\.min_action_std=0\.8 must lie in \(0, 0\.5\].*init_action_std=0\.5"),
    (f'base = "{SMOKE_CONFIG}"\n[model]\narm_init_std_factor = 0.0\n', ValueError,
     r"bad\.toml: \[model\] model\.arm_init_std_factor=0\.0 must be positive and finite"),
    (f'base = "{SMOKE_CONFIG}"\n[model]\narm_init_std_factor = 0.1\nmin_action_std = 0.1\n', ValueError,
     r"bad\.toml: \[model\] model\.min_action_std=0\.1 must lie in \(0, 0\.05\].*arm_init_std_factor=0\.1"),
    (f'base = "{SMOKE_CONFIG}"\n[model]\nleg_action_bound = [0.5, 0.0, 0.5]\n', ValueError,
     r"bad\.toml: \[model\] model\.leg_action_bound=\[0\.5, 0\.0, 0\.5\]"),
    (f'base = "{SMOKE_CONFIG}"\n[task.reward_weight_overrides]\ntrack_ee = 60.0\n', ValueError,
     r"bad\.toml: \[task\] task\.reward_weight_overrides has unknown terms \['track_ee'\]; valid: .*'track_ee_pos'"),
    (f'base = "{SMOKE_CONFIG}"\n[task.reward_weight_overrides]\ntrack_ee_pos = "high"\n', ValueError,
     r"bad\.toml.*reward_weight_overrides must map terms to finite numbers, got \{'track_ee_pos': 'high'\}"),
    (f'base = "{SMOKE_CONFIG}"\n[task.reward_weight_overrides]\ntrack_ee_pos = nan\n', ValueError,
     r"bad\.toml.*reward_weight_overrides must map terms to finite numbers, got \{'track_ee_pos': nan\}"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\nreward_weight_overrides = 5\n', TypeError,
     r"bad\.toml.*task\.reward_weight_overrides must be a table, got 5"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\nfeet_air_time_target = 0\n', ValueError,
     r"bad\.toml.*task\.feet_air_time_target=0\.0 must be a positive number of seconds"),
    (f'base = "{SMOKE_CONFIG}"\n[model]\narm_init_std_factor = inf\n', ValueError,
     r"bad\.toml: \[model\] model\.arm_init_std_factor=inf must be positive and finite"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\ngait_clock_frequency = -2.0\n', ValueError,
     r"bad\.toml.*task\.gait_clock_frequency=-2\.0 must be 0 \(no clock\) or a positive number of Hz"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\ngait_swing_lift = 0.3\n', ValueError,
     r"bad\.toml.*task\.gait_swing_lift=0\.3 needs a gait clock \(task\.gait_clock_frequency is 0\)"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\ngait_clock_frequency = 2.0\ngait_swing_lift = 0.3\n', ValueError,
     r"bad\.toml.*task\.gait_swing_lift=0\.3 with task\.gait_swing_lift_iterations=\[0, 0\] would never act"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\narm_ik_share = 0.5\n', ValueError,
     r"bad\.toml.*task\.arm_ik_share=0\.5 with task\.arm_ik_share_iterations=\[0, 0\] would never act"),
    (f'base = "{SMOKE_CONFIG}"\n[loss.arm_imitation]\ncoeff = 1.0\n', ValueError,
     r"bad\.toml.*loss\.arm_imitation\.coeff=1\.0 with loss\.arm_imitation\.iterations=\[0, 0\] would never act"),
    (f'base = "{SMOKE_CONFIG}"\n[loss.arm_imitation]\ncoeff = -0.5\niterations = [0, 10]\n', ValueError,
     r"bad\.toml.*loss\.arm_imitation\.coeff=-0\.5 must be a finite number >= 0"),
    (f'base = "{SMOKE_CONFIG}"\n[loss.arm_imitation]\ncoeff = 1.0\niterations = [9, 3]\n', ValueError,
     r"bad\.toml.*loss\.arm_imitation\.iterations=\[9, 3\] must be 0 <= first <= last"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\narm_ik_share = 1.5\narm_ik_share_iterations = [0, 10]\n', ValueError,
     r"bad\.toml.*task\.arm_ik_share=1\.5 must be a number in \[0, 1\]"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\ngait_clock_frequency = 2.0\ngait_swing_lift_iterations = [5, 2]\n',
     ValueError, r"bad\.toml.*task\.gait_swing_lift_iterations=\[5, 2\] must be 0 <= first <= last"),
    (f'base = "{SMOKE_CONFIG}"\n[task]\ngait_clock_frequency = 2.0\ngait_duty_factor = 1.2\n', ValueError,
     r"bad\.toml.*task\.gait_clock_frequency / task\.gait_duty_factor: .*duty_factor=1\.2 must lie in \(0, 1\)"),
]


@pytest.mark.parametrize("text, error, pattern", BAD_CONFIGS)
def test_config_errors_name_the_file_and_the_key(tmp_path, text, error, pattern):
    config_file = tmp_path / "bad.toml"
    config_file.write_text(text)
    with pytest.raises(error, match=pattern):
        load_config(config_file, train_reference.ReferenceTrainConfig)


def test_command_ranges_reach_the_env_and_old_checkpoints_get_the_papers(tmp_path):
    easy = load_config(RECIPES / "config_reference_easy_commands.toml", train_reference.ReferenceTrainConfig)
    commands = easy.task.locomotion_config(20.0).commands
    assert commands.heading_offset == (-0.5, 0.5) and commands.ee_pos_y == (-0.1, 0.1)
    assert commands.zero_velocity_probability == CommandConfig().zero_velocity_probability
    current = load_config(RECIPES / "config_reference.toml", train_reference.ReferenceTrainConfig)
    assert current.task.locomotion_config(20.0).commands == CommandConfig()  # the paper's table
    saved = _common.config_to_dict(current)
    del saved["task"]["commands"], saved["env"]["num_workers"]  # as written before session 3
    del saved["task"]["feet_air_time_target"]  # before session 10
    del saved["loss"]["arm_imitation"]  # before session 15
    for key in ("gait_clock_frequency", "gait_duty_factor", "gait_swing_lift", "gait_swing_lift_iterations"):
        del saved["task"][key]  # before session 11
    assert current.task.feet_air_time_target == 0.25  # what the legacy default fills in
    filled = train_reference.with_legacy_defaults(saved)
    assert filled == _common.config_to_dict(current)


def test_checkpoint_errors_name_the_file_and_the_mismatch(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    missing = tmp_path / "nothing.pt"
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        load_policy(missing)
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        train_reference.train(smoke_config(tmp_path / "out"), resume=missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pt"):
        load_policy(garbage)

    checkpoint = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    checkpoint["meta"]["observation_size"] = 78
    wrong_size = tmp_path / "wrong_size.pt"
    torch.save(checkpoint, wrong_size)
    with pytest.raises(ValueError, match=r"wrong_size\.pt.*observation_size=78.*77"):
        load_policy(wrong_size)


def test_resume_into_a_different_config_is_refused(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    path = run_dir / "checkpoints" / "latest.pt"
    changed = smoke_config(tmp_path, **{"optim.lr": 3e-4, "env.num_envs": 4})
    with pytest.raises(ValueError, match=r"latest\.pt.*env\.num_envs: checkpoint 2 vs 4.*optim\.lr"):
        train_reference.train(changed, resume=path, config_source="changed.toml")
    # Settings that do not change the learning problem may differ.
    train_reference.check_resume_config(
        _common.config_to_dict(smoke_config(run_dir)),
        _common.config_to_dict(smoke_config(tmp_path, **{"collector.total_frames": 10_000})),
        checkpoint=path, source="longer run",
    )


def test_get_tasks_and_curriculum_states_round_trip():
    config = TerrainConfig()
    tasks = [SimpleNamespace(curriculum=TerrainCurriculum(config, num_envs=2, max_initial_level=3, seed=s))
             for s in (1, 2)]
    batched = SimpleNamespace(tasks=tasks, batch_size=torch.Size([2]))  # a batched env exposing its tasks
    assert _common.get_tasks(batched) == tasks
    assert _common.get_tasks(SimpleNamespace(task=tasks[0])) == [tasks[0]]
    with pytest.raises(TypeError, match="SimpleNamespace"):
        _common.get_tasks(SimpleNamespace())

    saved = _common.curriculum_states(batched)
    tasks[0].curriculum.update([0], [100.0], [1.0], [False])  # promote env 0
    assert _common.curriculum_states(batched) != saved
    _common.load_curriculum_states(batched, saved, source="ckpt.pt")
    assert _common.curriculum_states(batched) == saved
    with pytest.raises(ValueError, match="ckpt.pt.*1 envs.*has 2"):
        _common.load_curriculum_states(batched, saved[:1], source="ckpt.pt")
    with pytest.raises(ValueError, match="ckpt.pt: curriculum of env 1: .*num_levels=3"):
        _common.load_curriculum_states(batched, [saved[0], {**saved[1], "num_levels": 3}], source="ckpt.pt")


def test_init_from_starts_a_new_run_from_another_runs_weights(smoke_run, tmp_path, monkeypatch):
    """``--init-from``: the source's actor, critic and normalizer; a fresh optimizer and counters; provenance in meta."""
    run_dir, _ = smoke_run
    source_path = run_dir / "checkpoints" / "latest.pt"
    source = load_checkpoint(source_path)
    # Without the PPO step the weights after one iteration are the loaded ones.
    monkeypatch.setattr(train_reference, "ppo_update", lambda *args, **kwargs: {})
    summary = train_reference.main(["--config", str(SMOKE_CONFIG), "--init-from", str(source_path),
                                    "--total-frames", "32", "--output-dir", str(tmp_path / "warm")])
    warm = load_checkpoint(summary.checkpoint)
    assert warm["counters"]["iterations"] == 1 and warm["counters"]["env_steps"] == 32
    for part in ("actor", "critic"):
        for name, value in source[part].items():
            if name.endswith(("count", "mean", "var")):  # the normalizer inside the modules absorbed a batch
                continue
            assert torch.equal(warm[part][name], value), (part, name)
    assert warm["normalizer"]["count"].item() == source["normalizer"]["count"].item() + 32
    assert warm["optimizer"]["state"] == {}  # no step taken: Adam's moments were not carried over
    record = warm["meta"]["init_from"]
    assert record["path"] == str(source_path.resolve()) and record["env_steps"] == 96 and record["iterations"] == 3
    # A resume of the warm-started run keeps the record.
    monkeypatch.undo()
    resumed = train_reference.main(["--resume", str(summary.checkpoint), "--total-frames", "64",
                                    "--output-dir", str(tmp_path / "warm_resumed")])
    assert load_checkpoint(resumed.checkpoint)["meta"]["init_from"] == record


SCHEDULES = {"loss.advantage_mixing.arm_terms": ["track_ee_pos"], "loss.advantage_mixing.beta": [0.0, 1.0],
             "loss.advantage_mixing.iterations": [0, 6], "loss.arm_imitation.coeff": 1.0,
             "loss.arm_imitation.iterations": [0, 6], "task.arm_ik_share": 1.0, "task.arm_ik_share_iterations": [0, 6],
             "task.command_curriculum.iterations": [0, 6], "task.gait_clock_frequency": 2.0,
             "task.gait_swing_lift": 0.3, "task.gait_swing_lift_iterations": [0, 6]}


def test_continue_schedules_starts_a_warm_run_where_the_sources_schedules_stood(tmp_path, monkeypatch):
    """``--init-from --continue-schedules``: every iteration-indexed schedule goes on from the source's iteration
    (here 3 of 6: beta, the imitation weight, the IK share, the swing lift and the command curriculum at one half),
    in the update and in the envs, through a resume and a second warm start; without the flag they start again."""
    source = train_reference.train(smoke_config(tmp_path / "source", **SCHEDULES)).checkpoint
    reached: dict[str, list] = {"share": [], "lift": [], "lin_vel_x": []}  # what the warm run's envs were given

    def recording(name: str, setter, value_of):
        def record(indices, tasks, value):
            reached[name].append(value_of(value))
            setter(indices, tasks, value)
        return record

    monkeypatch.setattr(train_reference, "set_arm_ik_share", recording("share", _common.set_arm_ik_share, float))
    monkeypatch.setattr(train_reference, "set_swing_lift", recording("lift", _common.set_swing_lift, float))
    monkeypatch.setattr(train_reference, "set_command_config",
                        recording("lin_vel_x", _common.set_command_config, lambda commands: commands.lin_vel_x))
    assert load_checkpoint(source)["counters"]["iterations"] == 3
    warm_dir = tmp_path / "warm"
    config_file = tmp_path / "schedules.toml"  # the smoke config with SCHEDULES, for the command line
    config_file.write_text(f"base = {json.dumps(str(SMOKE_CONFIG))}\n"
                           + "".join(f"{name} = {json.dumps(value)}\n" for name, value in SCHEDULES.items()))
    warm = train_reference.main(["--config", str(config_file), "--init-from", str(source), "--continue-schedules",
                                 "--total-frames", "64", "--output-dir", str(warm_dir)])
    config = smoke_config(warm_dir, **SCHEDULES, **{"collector.total_frames": 64})
    checkpoint = load_checkpoint(warm.checkpoint)
    assert checkpoint["counters"]["iterations"] == 2 and checkpoint["counters"]["schedule_offset"] == 3
    assert checkpoint["meta"]["init_from"]["schedules_continued_from"] == 3
    expected = {"progress/schedule_iteration": [3, 4], "loss/advantage_mixing_beta": [3 / 6, 4 / 6],
                "loss/arm_imitation_coeff": [3 / 6, 2 / 6], "progress/arm_ik_share": [3 / 6, 2 / 6],
                "progress/command_curriculum": [3 / 6, 4 / 6]}
    for name, values in expected.items():
        assert [value for _, value in read_scalar(warm_dir, name)] == pytest.approx(values), name
    curriculum = smoke_config(warm_dir, **SCHEDULES).task
    assert reached == {"share": pytest.approx([3 / 6, 2 / 6]), "lift": pytest.approx([0.15, 0.1]),
                       "lin_vel_x": [curriculum.commands_at(3).lin_vel_x, curriculum.commands_at(4).lin_vel_x]}
    monkeypatch.undo()
    # The run's own counters start at 0: its segment seeds and checkpoint names are those of a fresh run.
    assert (warm_dir / "checkpoints" / "iteration_000002.pt").exists()
    # A resume keeps the offset.
    resumed_dir = tmp_path / "resumed"
    resumed = train_reference.train(train_reference.with_overrides(config, output_dir=str(resumed_dir),
                                                                   **{"collector.total_frames": 96}),
                                    resume=warm_dir / "checkpoints" / "iteration_000002.pt")
    assert load_checkpoint(resumed.checkpoint)["counters"]["schedule_offset"] == 3
    assert [value for _, value in read_scalar(resumed_dir, "progress/schedule_iteration")] == [5]
    # A warm start from the warm run goes on from its schedules' iteration (3 + 2), not from its own count.
    again = train_reference.train(smoke_config(tmp_path / "again", **SCHEDULES, **{"collector.total_frames": 32}),
                                  init_from=warm.checkpoint, continue_schedules=True)
    assert load_checkpoint(again.checkpoint)["meta"]["init_from"]["schedules_continued_from"] == 5
    assert [value for _, value in read_scalar(tmp_path / "again", "loss/advantage_mixing_beta")] == \
        pytest.approx([5 / 6])
    # Without the flag the schedules start again.
    restarted = tmp_path / "restarted"
    train_reference.train(smoke_config(restarted, **SCHEDULES, **{"collector.total_frames": 32}), init_from=source)
    assert [value for _, value in read_scalar(restarted, "progress/schedule_iteration")] == [0]
    assert [value for _, value in read_scalar(restarted, "loss/advantage_mixing_beta")] == [0.0]
    with pytest.raises(ValueError, match=r"continue_schedules=True applies to a warm start only"):
        train_reference.train(config, continue_schedules=True)


def test_keep_terrain_curriculum_starts_a_warm_run_at_the_sources_terrain_levels(smoke_run, tmp_path):
    """``--init-from --keep-terrain-curriculum``: the warm run's envs start at the source's terrain levels (and its
    curriculum RNG) instead of level 0; settings under which the levels mean something else are refused by name."""
    run_dir, _ = smoke_run
    source = load_checkpoint(run_dir / "checkpoints" / "latest.pt")
    levels = [3, 7]  # what no fresh smoke run starts at (max_initial_level 0)
    source["curriculum"] = [{**state, "levels": [level] * len(state["levels"])}
                            for state, level in zip(source["curriculum"], levels)]
    source_file = tmp_path / "source.pt"
    torch.save(source, source_file)
    # One iteration of 16 steps: no 30-step episode ends, so the curriculum is still the one it started from.
    one_iteration = {"collector.total_frames": 32}
    warm = train_reference.main(["--config", str(SMOKE_CONFIG), "--init-from", str(source_file),
                                 "--keep-terrain-curriculum", "--total-frames", "32",
                                 "--output-dir", str(tmp_path / "warm")])
    checkpoint = load_checkpoint(warm.checkpoint)
    assert checkpoint["curriculum"] == source["curriculum"]
    assert checkpoint["meta"]["init_from"]["terrain_curriculum_from"] == source["meta"]["iterations"] == 3
    assert [value for _, value in read_scalar(tmp_path / "warm", "train/terrain_level")] == [pytest.approx(5.0)]
    fresh = train_reference.train(smoke_config(tmp_path / "fresh", **one_iteration), init_from=source_file)
    fresh_checkpoint = load_checkpoint(fresh.checkpoint)
    assert all(set(state["levels"]) == {0} for state in fresh_checkpoint["curriculum"])
    assert "terrain_curriculum_from" not in fresh_checkpoint["meta"]["init_from"]
    # Another env count or tile mix: the saved levels would belong to other envs or other terrain.
    for setting, value in (("env.num_envs", 3), ("task.terrain_proportions", {"flat": 0.5, "rough": 0.5})):
        with pytest.raises(ValueError, match=rf"source.pt: its terrain curriculum was trained under other settings "
                                             rf"\({re.escape(setting)}: checkpoint"):
            train_reference.train(smoke_config(tmp_path / "other", **one_iteration, **{setting: value}),
                                  init_from=source_file, keep_terrain_curriculum=True)
    with pytest.raises(ValueError, match=r"keep_terrain_curriculum=True applies to a warm start only"):
        train_reference.train(smoke_config(tmp_path / "plain"), keep_terrain_curriculum=True)


def warm_start_without_updates(smoke_run, monkeypatch, output_dir: Path, **overrides) -> tuple[dict, dict]:
    """(the smoke run's latest checkpoint, one iteration of a run warm-started from it under ``overrides``), with the
    PPO update switched off so that the weights after the iteration are the loaded ones."""
    run_dir, _ = smoke_run
    source_path = run_dir / "checkpoints" / "latest.pt"
    monkeypatch.setattr(train_reference, "ppo_update", lambda *args, **kwargs: {})
    config = smoke_config(output_dir, **overrides, **{"collector.total_frames": 32})
    warm = load_checkpoint(train_reference.train(config, init_from=source_path).checkpoint)
    return load_checkpoint(source_path), warm


def test_init_from_with_another_initial_std_resets_the_actors_std(smoke_run, tmp_path, monkeypatch):
    """A warm start whose config sets another arm std keeps the source's networks but starts from the new std."""
    source, warm = warm_start_without_updates(smoke_run, monkeypatch, tmp_path / "warm",
                                              **{"model.arm_init_std_factor": 0.4})
    (std_name,) = [name for name in source["actor"] if name.endswith(_common.ACTION_STD_PARAMETER)]
    std = warm["actor"][std_name].exp()
    legs = layout.NUM_LEG_JOINTS
    init_std = smoke_config(tmp_path).model.init_action_std
    torch.testing.assert_close(std[:legs], torch.full((legs,), init_std))
    torch.testing.assert_close(std[legs:], torch.full((std.numel() - legs,), 0.4 * init_std))
    assert not torch.allclose(source["actor"][std_name].exp(), std)  # the smoke run's PPO steps moved it
    for name, value in source["actor"].items():
        if name != std_name and not name.endswith(("count", "mean", "var")):
            assert torch.equal(warm["actor"][name], value), name
    assert warm["meta"]["init_from"]["action_std_reset"] == ["model.arm_init_std_factor: checkpoint 1.0 vs 0.4"]


def test_init_from_refuses_other_networks_and_a_resume(smoke_run, tmp_path):
    run_dir, _ = smoke_run
    source_path = run_dir / "checkpoints" / "latest.pt"
    other_bound = smoke_config(tmp_path, **{"model.leg_action_bound": [0.75, 0.75, 0.75]})
    with pytest.raises(ValueError, match=r"init_from .*latest\.pt.*model\.leg_action_bound: checkpoint \[0\.5, 0\.5, 0\.5\] vs \[0\.75"):
        train_reference.train(other_bound, init_from=source_path)
    with pytest.raises(ValueError, match=r"init_from=.*latest\.pt.*resume=.*give one of them"):
        train_reference.train(smoke_config(tmp_path), init_from=source_path, resume=source_path)
    with pytest.raises(ValueError, match=r"init_from .*latest\.pt lies inside the new run's output_dir"):
        train_reference.train(smoke_config(run_dir), init_from=source_path)
    other_recipe = load_checkpoint(source_path)
    other_recipe["meta"]["recipe"] = "train_cart"
    torch.save(other_recipe, tmp_path / "cart.pt")
    with pytest.raises(ValueError, match=r"init_from .*cart\.pt: written by recipe 'train_cart'"):
        train_reference.train(smoke_config(tmp_path / "out"), init_from=tmp_path / "cart.pt")
    other_box = load_checkpoint(source_path)
    other_box["meta"]["action_low"] = [-2.0] * len(other_box["meta"]["action_low"])
    torch.save(other_box, tmp_path / "box.pt")
    with pytest.raises(ValueError, match=r"init_from .*box\.pt: action box low \[-2\.0, .*the env's: low \[-1\.0"):
        train_reference.train(smoke_config(tmp_path / "out"), init_from=tmp_path / "box.pt")


def test_init_from_appends_the_gait_clock_inputs_and_evaluates_with_the_clock(smoke_run, tmp_path, monkeypatch):
    """A 77-d policy warm-starts a gait-clock run (79 inputs, the clock's weights 0); the tools read its layout."""
    run_dir, _ = smoke_run
    source_path = run_dir / "checkpoints" / "latest.pt"
    source = load_checkpoint(source_path)
    monkeypatch.setattr(train_reference, "ppo_update", lambda *args, **kwargs: {})
    config = smoke_config(tmp_path / "clock", **{"task.gait_clock_frequency": 2.0, "collector.total_frames": 32,
                                                 "task.reward_weight_overrides": {"gait_schedule": -40.0}})
    summary = train_reference.train(config, init_from=source_path)
    warm = load_checkpoint(summary.checkpoint)
    assert warm["meta"]["observation_size"] == 79
    assert warm["meta"]["init_from"]["observation_appended"] == ["gait_clock"]
    assert _common.checkpoint_gait_clock(warm["meta"]) == GaitClockConfig(2.0, 0.5)
    inputs = [name for name, value in source["actor"].items() if value.ndim == 2 and value.shape[1] == 77]
    assert len(inputs) == 1
    weight = warm["actor"][inputs[0]]
    assert torch.equal(weight[:, :77], source["actor"][inputs[0]]) and torch.equal(weight[:, 77:], torch.zeros(512, 2))
    assert warm["meta"]["init_from"]["appended_input_scale"] == 0.0
    # With an init scale the actor starts with a random dependence on the clock, the critic without one.
    scaled = load_checkpoint(train_reference.train(train_reference.with_overrides(config, output_dir=str(tmp_path / "s")),
                                                   init_from=source_path, appended_input_scale=1.0).checkpoint)
    clock_weights = scaled["actor"][inputs[0]][:, 77:]
    assert 0 < clock_weights.abs().max() <= 1 / math.sqrt(79) and clock_weights.std() > 0.5 / math.sqrt(3 * 79)
    (critic_input,) = [name for name, value in scaled["critic"].items() if value.ndim == 2 and value.shape[1] == 79]
    assert torch.equal(scaled["critic"][critic_input][:, 77:], torch.zeros(512, 2))
    assert torch.equal(scaled["actor"][inputs[0]][:, :77], source["actor"][inputs[0]])
    assert scaled["meta"]["init_from"]["appended_input_scale"] == 1.0
    with pytest.raises(ValueError, match=r"appended_input_scale=1\.0 applies to a warm start only"):
        train_reference.train(config, appended_input_scale=1.0)
    with pytest.raises(ValueError, match=r"appended_input_scale=nan must be a finite number >= 0"):
        train_reference.train(config, init_from=source_path, appended_input_scale=float("nan"))
    with pytest.raises(ValueError, match=r"appended_input_scale=1\.0: init_from .*has this config's observation layout"):
        train_reference.train(smoke_config(tmp_path / "same"), init_from=source_path, appended_input_scale=1.0)
    with pytest.raises(ValueError, match=r"init_scale=-1\.0 must be a finite number >= 0"):
        _common.extend_observation_inputs(source["actor"], LOCOMOTION_OBSERVATION, LOCOMOTION_CLOCK_OBSERVATION,
                                          init_scale=-1.0)
    logged = read_scalar(tmp_path / "clock", "train/reward_terms/gait_schedule")
    assert logged and 0.0 < logged[-1][1] <= 1.0
    # The evaluation builds the env the policy was trained on: 79 inputs.
    monkeypatch.undo()
    output = tmp_path / "eval.json"
    evaluate_reference.main([str(summary.checkpoint), "--episodes", "2", "--num-envs", "2", "--episode-length",
                             "0.25", "--terrains", "flat", "--output", str(output)])
    assert json.loads(output.read_text())["results"]["flat"]["episodes"] == 2
    # A clock policy cannot warm-start the paper's 77-d layout (inputs can be appended, not dropped).
    with pytest.raises(ValueError, match=r"init_from .*\.pt: its observation layout .*'gait_clock'\] is not the start"):
        train_reference.train(smoke_config(tmp_path / "back"), init_from=summary.checkpoint)
    # meta.observation_size must fit the checkpoint's config.
    edited = dict(warm, meta={**warm["meta"], "observation_size": 77})
    torch.save(edited, tmp_path / "edited.pt")
    with pytest.raises(ValueError, match=r"edited\.pt: meta\.observation_size=77, but its config's layout"):
        evaluate_reference.evaluate(tmp_path / "edited.pt", terrains=["flat"], num_episodes=1, num_envs=1)


def test_init_from_appends_a_proprio_history_whose_normalizer_starts_from_its_sources(smoke_run, tmp_path, monkeypatch):
    """A 77-d policy warm-starts a run with two steps of history (137 inputs, their weights 0, their normalizer
    statistics those of the entries they repeat); evaluation and the policy loader build the history too."""
    source, warm = warm_start_without_updates(smoke_run, monkeypatch, tmp_path / "history",
                                              **{"task.observation_history": 2})
    layout_ = locomotion_observation(False, 2)
    assert warm["meta"]["observation_size"] == 137 and _common.checkpoint_observation_history(warm["meta"]) == 2
    assert warm["meta"]["init_from"]["observation_appended"] == ["proprio_history"]
    (inputs,) = [name for name, value in source["actor"].items() if value.ndim == 2 and value.shape[1] == 77]
    assert torch.equal(warm["actor"][inputs][:, :77], source["actor"][inputs])
    assert torch.equal(warm["actor"][inputs][:, 77:], torch.zeros(512, 60))
    # The normalizer then absorbed one batch; before it, the history's statistics repeated their sources'.
    extended = _common.extend_observation_inputs(source["normalizer"], LOCOMOTION_OBSERVATION, layout_)
    sources = [*range(12), *range(20, 32), *range(40, 46)]
    for statistic in ("mean", "var"):
        assert torch.equal(extended[statistic][77:], source["normalizer"][statistic][sources].repeat(2))
    assert 0 < warm["normalizer"]["var"][77:].min()
    monkeypatch.undo()
    output = tmp_path / "eval.json"
    evaluate_reference.main([str(tmp_path / "history" / "checkpoints" / "latest.pt"), "--episodes", "2", "--num-envs",
                             "2", "--episode-length", "0.25", "--terrains", "flat", "--output", str(output)])
    report = json.loads(output.read_text())
    assert report["settings"]["observation_history"] == 2 and report["results"]["flat"]["episodes"] == 2
    policy = load_policy(tmp_path / "history" / "checkpoints" / "latest.pt")
    assert policy(TensorDict({"observation": torch.zeros(137)}, []))["action"].shape == (19,)
    with pytest.raises(ValueError, match=r"task\.observation_history=-1 must be an integer >= 0"):
        smoke_config(tmp_path / "bad", **{"task.observation_history": -1})
    # A critic with privileged inputs (the shipped policy's) reads them after the observation: the history's
    # columns go between, at 0, and the privileged ones keep their weights.
    privileged = {"model.critic_privileged_inputs": ["robot.base_lin_vel"], "collector.total_frames": 32}
    monkeypatch.setattr(train_reference, "ppo_update", lambda *args, **kwargs: {})
    source_critic = load_checkpoint(train_reference.train(smoke_config(tmp_path / "privileged", **privileged))
                                    .checkpoint)["critic"]
    warm_critic = load_checkpoint(train_reference.train(
        smoke_config(tmp_path / "privileged_history", **privileged, **{"task.observation_history": 2}),
        init_from=tmp_path / "privileged" / "checkpoints" / "latest.pt").checkpoint)["critic"]
    first = "module.2.module.0.weight"
    assert source_critic[first].shape == (512, 80) and warm_critic[first].shape == (512, 140)
    assert torch.equal(warm_critic[first][:, :77], source_critic[first][:, :77])
    assert torch.equal(warm_critic[first][:, 77:137], torch.zeros(512, 60))
    assert torch.equal(warm_critic[first][:, 137:], source_critic[first][:, 77:])
    # Checkpoints from before the history observe the present only.
    assert _common.checkpoint_observation_history({"config": {"task": {}}}) == 0


def test_checkpoint_locomotion_config_observes_what_the_checkpoints_policy_observes():
    """The gait clock and the history come from the checkpoint's config, every other field from ``base``; the
    evaluation env built from it has the checkpoint's observation size."""
    meta = {"config": {"task": {"gait_clock_frequency": 2.0, "gait_duty_factor": 0.6, "observation_history": 3}},
            "observation_size": 79 + 3 * 30}
    base = dataclasses.replace(LocomotionConfig(), episode_length=3.0, observation_noise=False)
    config = _common.checkpoint_locomotion_config(meta, base)
    assert config.gait_clock == GaitClockConfig(2.0, 0.6) and config.observation_history == 3
    assert config == dataclasses.replace(base, gait_clock=GaitClockConfig(2.0, 0.6), observation_history=3)
    assert _common.checkpoint_observation_layout(meta, source="meta").size == 169
    env = evaluate_reference.make_eval_env("flat", 1, 0.25, "training", 0, config)
    try:
        assert env.observation_spec["observation"].shape[-1] == 169
        assert {task.config.episode_length for task in _common.get_tasks(env)} == {0.25}
    finally:
        env.close()
    # A checkpoint from before both options: the paper's observation, whatever ``base`` held.
    legacy = _common.checkpoint_locomotion_config({"config": {"task": {}}}, config)
    assert legacy.gait_clock is None and legacy.observation_history == 0 and legacy.episode_length == 3.0
    with pytest.raises(ValueError, match=r"meta\.config\.task\.observation_history=-1"):
        _common.checkpoint_locomotion_config({"config": {"task": {"observation_history": -1}}})


def test_swing_lift_anneals_with_the_iteration_and_reaches_the_envs(tmp_path, monkeypatch):
    config = smoke_config(tmp_path / "lift", **{"task.gait_clock_frequency": 2.0, "task.gait_swing_lift": 0.3,
                                                "task.gait_swing_lift_iterations": [1, 3]})
    assert [config.task.swing_lift_at(i) for i in range(5)] == [0.3, 0.3, pytest.approx(0.15), 0.0, 0.0]
    assert config.task.locomotion_config(20.0).gait_clock.swing_lift == 0.3
    applied = []

    def recording(indices, tasks, swing_lift):
        applied.append(swing_lift)
        _common.set_swing_lift(indices, tasks, swing_lift)
        assert {task.config.gait_clock.swing_lift for task in tasks} == {swing_lift}

    monkeypatch.setattr(train_reference, "set_swing_lift", recording)
    train_reference.train(config)
    assert applied == [pytest.approx(0.15)]  # iteration 2's (the smoke run's 3 iterations: 0.3, 0.3, 0.15)
    assert [value for _, value in read_scalar(tmp_path / "lift", "progress/gait_swing_lift")] == \
        [0.3, 0.3, pytest.approx(0.15)]
    # A checkpoint's clock for evaluation never lifts.
    meta = load_checkpoint(tmp_path / "lift" / "checkpoints" / "latest.pt")["meta"]
    assert _common.checkpoint_gait_clock(meta) == GaitClockConfig(2.0, 0.5, swing_lift=0.0)


def test_arm_ik_share_anneals_with_the_iteration_and_reaches_the_envs(tmp_path, monkeypatch):
    config = smoke_config(tmp_path / "arm", **{"task.arm_ik_share": 1.0, "task.arm_ik_share_iterations": [1, 3]})
    assert [config.task.arm_ik_share_at(i) for i in range(5)] == [1.0, 1.0, pytest.approx(0.5), 0.0, 0.0]
    assert config.task.locomotion_config(20.0).arm_ik_share == 1.0
    applied = []

    def recording(indices, tasks, share):
        applied.append(share)
        _common.set_arm_ik_share(indices, tasks, share)
        assert {task.config.arm_ik_share for task in tasks} == {share}

    monkeypatch.setattr(train_reference, "set_arm_ik_share", recording)
    summary = train_reference.train(config)
    assert applied == [pytest.approx(0.5)]  # iteration 2's
    assert [value for _, value in read_scalar(tmp_path / "arm", "progress/arm_ik_share")] == [1.0, 1.0, pytest.approx(0.5)]
    assert all(math.isfinite(v) for _, v in read_scalar(tmp_path / "arm", "loss/loss_objective"))
    # Evaluation builds the paper's MDP: no scaffold.
    assert LocomotionConfig().arm_ik_share == 0.0 and summary.counters.iterations == 3


def test_epoch_minibatches_split_a_permutation_into_equal_parts():
    flat = TensorDict({"x": torch.arange(12)}, [12])
    parts = list(train_reference.epoch_minibatches(flat, 3))
    assert [part.numel() for part in parts] == [4, 4, 4]
    assert sorted(torch.cat([part["x"] for part in parts]).tolist()) == list(range(12))
    for bad in (5, 0, 13):
        with pytest.raises(ValueError, match=f"a batch of 12 steps does not split into {bad} equal minibatches"):
            list(train_reference.epoch_minibatches(flat, bad))


def test_overlapped_update_is_deterministic_and_resumes_exactly(smoke_run, tmp_path):
    """collector.overlap_update: the update in a learner process, the next batch one policy version stale.

    4 iterations, segments [0, 1] and [2, 3]: batches 1 and 3 are collected during updates 0 and 2. A run
    resumed from iteration 2 in a fresh learner process repeats the uninterrupted one bit for bit.
    """
    run_dir, _ = smoke_run
    overrides = {"collector.overlap_update": True, "collector.total_frames": 128}
    summary = train_reference.train(smoke_config(tmp_path / "overlap", **overrides), config_source="overlap")
    assert summary.counters.iterations == 4 and summary.counters.network_updates == 4 * 2 * 2
    values = [v for _, v in read_scalar(tmp_path / "overlap", "loss/loss_objective")]
    assert len(values) == 4 and all(math.isfinite(v) for v in values)
    # Each batch's collection time is logged with the iteration that trains on it, never ~0 (nothing collected then).
    collection = [v for _, v in read_scalar(tmp_path / "overlap", "time/collection_s")]
    assert len(collection) == 4 and all(v > 1e-3 for v in collection), collection
    checkpoints = tmp_path / "overlap" / "checkpoints"
    at_2, final = load_checkpoint(checkpoints / "iteration_000002.pt"), load_checkpoint(checkpoints / "latest.pt")
    assert "learner_rng" in at_2 and not torch.equal(at_2["learner_rng"], final["learner_rng"])
    # Batch 1 came from the weights before update 0, so the weights after update 1 differ from the on-policy run's.
    on_policy = load_checkpoint(run_dir / "checkpoints" / "iteration_000002.pt")
    assert any(not torch.equal(at_2["actor"][key], on_policy["actor"][key]) for key in at_2["actor"])

    resumed = train_reference.main(["--resume", str(checkpoints / "iteration_000002.pt"),
                                    "--output-dir", str(tmp_path / "resumed")])
    assert resumed.counters.iterations == 4
    resumed_state = load_checkpoint(resumed.checkpoint)
    assert_same_training_state(resumed_state, final)
    assert torch.equal(resumed_state["learner_rng"], final["learner_rng"])
    # Resumed in the run's own directory, its rows replace those logged after iteration 2: each step once, same values.
    copy = tmp_path / "overlap_copy"
    shutil.copytree(tmp_path / "overlap", copy)
    train_reference.main(["--resume", str(copy / "checkpoints" / "iteration_000002.pt"), "--output-dir", str(copy)])
    for name in ("loss/loss_objective", "train/reward"):
        assert read_scalar(copy, name) == read_scalar(tmp_path / "overlap", name), name
    # The mode is part of the algorithm: a checkpoint of one does not resume in the other.
    with pytest.raises(ValueError, match="collector.overlap_update"):
        train_reference.train(smoke_config(tmp_path / "sync"), resume=checkpoints / "iteration_000002.pt",
                              config_source="sync")


def fresh_models_and_batch(config: train_reference.ReferenceTrainConfig) -> tuple[_common.PPOModels, TensorDict]:
    """Freshly initialized PPO models and one batch they collected on ``config``'s env (seeded: test order does not matter)."""
    torch.manual_seed(config.seed)
    env = train_reference.make_train_env(config)
    try:
        models = _common.make_ppo_models(config.model, 77, env.action_spec_unbatched)
        collector = Collector(env, models.actor, frames_per_batch=config.frames_per_batch, total_frames=-1,
                              max_frames_per_traj=-1, auto_register_policy_transforms=False)
        data = next(iter(collector))
        collector.shutdown(close_env=False)
    finally:
        env.close()
    return models, data


def test_learner_inputs_hold_everything_the_update_reads(tmp_path):
    """The update on :func:`learner_inputs` of a real batch (what LearnerProcess ships) equals the update on the batch."""
    config = smoke_config(tmp_path)
    models, data = fresh_models_and_batch(config)
    results = []
    for select in (False, True):
        copies = copy.deepcopy(models)  # one deep copy: actor and critic keep sharing the normalizer
        advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, copies.actor, copies.critic)
        batch = train_reference.learner_inputs(data.clone(), advantage, loss_module) if select else data.clone()
        entries = len(batch.keys(True, True))
        torch.manual_seed(0)
        stats = train_reference.ppo_update(batch, advantage, loss_module, optimizer,
                                           train_reference.optimized_parameters(optimizer), config)
        results.append((stats, copies.actor.state_dict(), entries))
    (full_stats, full_actor, full_keys), (selected_stats, selected_actor, selected_keys) = results
    assert selected_stats == full_stats
    assert all(torch.equal(full_actor[key], selected_actor[key]) for key in full_actor)
    assert selected_keys <= 12 < full_keys


def test_update_logs_the_learning_rates_it_ran_with(tmp_path):
    """Under the adaptive schedule the lr moves within an update: the log has its mean, maximum and end value."""
    config = smoke_config(tmp_path, **{"optim.lr_schedule": "adaptive", "loss.ppo_epochs": 3})
    models, data = fresh_models_and_batch(config)
    advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, models.actor, models.critic)
    floor = config.optim.adaptive_lr_bounds[0]
    for group in optimizer.param_groups:
        group["lr"] = floor
    stepped_with = []
    step = optimizer.step
    optimizer.step = lambda: (stepped_with.append(optimizer.param_groups[0]["lr"]), step())[1]
    torch.manual_seed(0)  # the minibatch permutations
    stats = train_reference.ppo_update(data, advantage, loss_module, optimizer,
                                       train_reference.optimized_parameters(optimizer), config)
    assert len(stepped_with) == 3 * config.loss.num_minibatches
    # On-policy data: the first step's KL is 0, so the schedule raises the lr from the floor at once.
    assert stepped_with[0] == pytest.approx(1.5 * floor)
    assert stats["optim/lr"] == pytest.approx(np.mean(stepped_with))
    assert stats["optim/lr_max"] == max(stepped_with)
    assert stats["optim/lr_end"] == optimizer.param_groups[0]["lr"] == stepped_with[-1]
    # The update's KL is the whole batch's after the last step: more than the mean of the KLs before each step.
    assert stats["optim/kl_update"] == pytest.approx(train_reference.gaussian_kl(
        train_reference.minibatch_source(data, loss_module), models.actor))
    assert stats["optim/kl_update"] > stats["optim/kl_gaussian"] > 0


def test_fused_adam_takes_the_same_update_step(tmp_path):
    """``make_ppo_loss(fused_adam=True)`` (the benchmark's lever) moves the parameters as the default Adam does."""
    config = smoke_config(tmp_path)
    models, data = fresh_models_and_batch(config)
    stepped = []
    for fused in (False, True):
        copies = copy.deepcopy(models)
        advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, copies.actor, copies.critic,
                                                                          fused_adam=fused)
        assert optimizer.defaults["fused"] is fused
        torch.manual_seed(0)  # the minibatch permutations
        train_reference.ppo_update(data.clone(), advantage, loss_module, optimizer,
                                   train_reference.optimized_parameters(optimizer), config)
        stepped.append(torch.cat([p.detach().flatten() for p in copies.actor.parameters()]))
    before = torch.cat([p.detach().flatten() for p in models.actor.parameters()])
    assert not torch.equal(stepped[0], before)
    torch.testing.assert_close(stepped[1], stepped[0], rtol=1e-4, atol=1e-6)


def test_ppo_step_reads_the_kl_from_the_losss_own_forward_pass(tmp_path):
    """The adaptive lr's KL comes from the distribution the loss computed, equal to a separate actor pass's."""
    config = smoke_config(tmp_path, **{"optim.lr_schedule": "adaptive"})
    models, data = fresh_models_and_batch(config)
    advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, models.actor, models.critic)
    with torch.no_grad():
        advantage(data)
    minibatch = train_reference.minibatch_source(data, loss_module)
    with torch.no_grad():  # move the policy away from the collecting one, so that the KL is not 0
        for parameter in models.actor.parameters():
            parameter.add_(0.01 * torch.randn_like(parameter))
    loss_module(minibatch)
    kept = loss_module.current_distribution
    assert train_reference.gaussian_kl_of(minibatch, kept) == train_reference.gaussian_kl(minibatch, models.actor) > 0
    stats = train_reference.ppo_step(minibatch, loss_module, optimizer, train_reference.optimized_parameters(optimizer),
                                     config)
    assert stats["optim/kl_gaussian"] == train_reference.gaussian_kl_of(minibatch, kept)
    assert loss_module.current_distribution is not kept  # this step's own forward pass
    with pytest.raises(ValueError, match="did not run the actor"):
        train_reference.gaussian_kl_of(minibatch, None)
    plain = ClipPPOLoss(models.actor, models.critic)
    with pytest.raises(TypeError, match="got ClipPPOLoss"):
        train_reference.ppo_step(minibatch, plain, optimizer, train_reference.optimized_parameters(optimizer), config)


def test_checkpoints_record_repo_relative_paths(tmp_path):
    """Paths inside the repository are recorded relative to its root (a clone elsewhere resolves them), others absolute."""
    assert _common.repo_relative(SMOKE_CONFIG) == "recipes/config_reference_smoke.toml"
    assert _common.repo_relative(tmp_path / "x.pt") == str((tmp_path / "x.pt").resolve())
    _, source = train_reference.config_from_args(train_reference.parse_args(["--config", str(SMOKE_CONFIG)]))
    assert source == "recipes/config_reference_smoke.toml"


def test_learner_process_errors_name_the_request_and_stop_the_worker(tmp_path):
    """A failure inside the learner process comes back as a RuntimeError naming the request; no worker is left."""
    config = smoke_config(tmp_path, **{"collector.overlap_update": True})
    spec = _common.bounded_action_spec([-1.0] * 19, [1.0] * 19)
    models = _common.make_ppo_models(config.model, 77, spec)
    advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, models.actor, models.critic)
    not_an_rng_state = torch.zeros(3, dtype=torch.uint8)
    with pytest.raises(RuntimeError, match=r"learner process failed during 'load'") as error:
        train_reference.LearnerProcess(config, models, optimizer, None, 77, spec, not_an_rng_state, advantage, loss_module)
    assert "set_rng_state" in str(error.value)  # the worker's traceback comes along
    assert not [child for child in multiprocessing.active_children() if child.name == "ppo-learner"]


def test_overlap_update_is_refused_off_the_cpu(tmp_path):
    with pytest.raises(ValueError, match=r"overlap_update needs device 'cpu'.*'cuda'"):
        smoke_config(tmp_path, **{"collector.overlap_update": True, "device": "cuda"})


def test_arm_imitation_pulls_the_arm_towards_the_ik_actions_in_an_update(tmp_path):
    """One update on a real batch with the reported IK actions: the imitation loss moves the arm's deterministic
    actions to them, which PPO alone does not; the weight is the iteration's and the error is logged."""
    config = smoke_config(tmp_path, **{"loss.arm_imitation.coeff": 50.0, "loss.arm_imitation.iterations": [2, 4],
                                       "loss.ppo_epochs": 4, "optim.lr_schedule": "fixed", "optim.lr": 1e-3})
    assert [config.loss.arm_imitation.coeff_at(i) for i in range(5)] == [50.0, 50.0, 50.0, 25.0, 0.0]
    models, data = fresh_models_and_batch(config)
    target = data[train_reference.ARM_IK_ACTION_KEY]
    assert target.shape == (*data.shape, len(layout.ARM_ACTUATORS)) and target.abs().max() <= 1
    # The smoke config's EE commands lie in a 10 cm box near the default pose: small actions, but each env's own.
    assert target.flatten(0, -2).std(0).max() > 0.01

    def arm_rmse(actor) -> float:
        with torch.no_grad():
            mode = _common.DeterministicPolicy(actor)(data.select("observation").clone())["action"]
        return (mode[..., list(layout.ARM_ACTUATORS)] - target).pow(2).mean().sqrt().item()

    before = arm_rmse(models.actor)
    after = {}
    for coeff_on in (False, True):
        torch.manual_seed(1)
        copies = _common.make_ppo_models(config.model, 77, _common.bounded_action_spec([-1.0] * 19, [1.0] * 19))
        copies.actor.load_state_dict(models.actor.state_dict())
        copies.critic.load_state_dict(models.critic.state_dict())
        advantage, loss_module, optimizer = train_reference.make_ppo_loss(config, copies.actor, copies.critic)
        imitation = train_reference.make_arm_imitation_loss(config, copies.actor) if coeff_on else None
        batch = train_reference.learner_inputs(data.clone(), advantage, loss_module,
                                               train_reference.imitation_target_keys(config) if coeff_on else ())
        for _ in range(10):
            stats = train_reference.ppo_update(batch.clone(), advantage, loss_module, optimizer,
                                               train_reference.optimized_parameters(optimizer), config, 3, imitation)
        after[coeff_on] = arm_rmse(copies.actor)
        if coeff_on:
            assert stats["loss/arm_imitation_coeff"] == 25.0  # iteration 3's
            assert math.isfinite(stats["train/arm_imitation_rmse"]) and stats["loss/loss_action_imitation"] > 0
        else:
            assert "train/arm_imitation_rmse" not in stats
    assert after[True] < 0.6 * before and after[True] < 0.6 * after[False], (before, after)
    with pytest.raises(ValueError, match="needs the batch's iteration"):
        train_reference.ppo_update(batch.clone(), advantage, loss_module, optimizer,
                                   train_reference.optimized_parameters(optimizer), config, None, imitation)
    assert train_reference.make_arm_imitation_loss(smoke_config(tmp_path), models.actor) is None  # off by default


def test_overlapped_arm_imitation_run_logs_it_and_resumes_exactly(tmp_path):
    """With the scaffold and the imitation loss, the learner process gets the IK actions; a resume is exact."""
    overrides = {"task.arm_ik_share": 1.0, "task.arm_ik_share_iterations": [1, 3], "loss.arm_imitation.coeff": 1.0,
                 "loss.arm_imitation.iterations": [2, 4], "collector.overlap_update": True, "collector.total_frames": 128}
    summary = train_reference.train(smoke_config(tmp_path / "run", **overrides), config_source="imitation")
    assert summary.counters.iterations == 4
    assert [v for _, v in read_scalar(tmp_path / "run", "loss/arm_imitation_coeff")] == [1.0, 1.0, 1.0, 0.5]
    errors = [v for _, v in read_scalar(tmp_path / "run", "train/arm_imitation_rmse")]
    assert len(errors) == 4 and all(0 < v < 2 for v in errors)
    checkpoints = tmp_path / "run" / "checkpoints"
    resumed = train_reference.main(["--resume", str(checkpoints / "iteration_000002.pt"),
                                    "--output-dir", str(tmp_path / "resumed")])
    assert resumed.counters.iterations == 4
    assert_same_training_state(load_checkpoint(resumed.checkpoint), load_checkpoint(checkpoints / "latest.pt"))


def test_in_process_arm_imitation_run_keeps_measuring_the_error_once_annealed_out(tmp_path):
    """The on-policy learner trains with the loss on the collecting actor; at weight 0 the error is still logged."""
    config = smoke_config(tmp_path, **{"loss.arm_imitation.coeff": 1.0, "loss.arm_imitation.iterations": [0, 2]})
    assert train_reference.train(config).counters.iterations == 3
    assert [v for _, v in read_scalar(tmp_path, "loss/arm_imitation_coeff")] == [1.0, 0.5, 0.0]
    losses = [v for _, v in read_scalar(tmp_path, "loss/loss_action_imitation")]
    errors = [v for _, v in read_scalar(tmp_path, "train/arm_imitation_rmse")]
    assert len(errors) == 3 and all(0 < v < 2 for v in errors)
    assert losses[0] > 0 and losses[2] == 0.0


ALL_PRIVILEGED = list(_common.PRIVILEGED_CRITIC_INPUTS)


def test_privileged_critic_reads_the_simulator_state_and_resumes_exactly(tmp_path):
    """``[model] critic_privileged_inputs``: the critic's value moves with the env's noise-free base velocity (which
    the actor cannot see), its own normalizer absorbs every batch, and an overlapped run resumes bit for bit."""
    overrides = {"model.critic_privileged_inputs": ALL_PRIVILEGED, "collector.overlap_update": True,
                 "collector.total_frames": 128}
    summary = train_reference.train(smoke_config(tmp_path / "run", **overrides), config_source="privileged")
    checkpoints = tmp_path / "run" / "checkpoints"
    final = load_checkpoint(checkpoints / "latest.pt")
    size = sum(_common.PRIVILEGED_CRITIC_INPUTS.values())
    assert size == 72 + 187  # the height scan: 17 x 11 points
    assert final["critic"]["module.1.module.mean"].shape == (size,)
    assert final["critic"]["module.2.module.0.weight"].shape == (512, 77 + size)
    # Four batches of 32 steps: the privileged normalizer has seen them as the observation normalizer has.
    assert final["critic"]["module.1.module.count"].item() == final["normalizer"]["count"].item() == 128
    assert summary.counters.iterations == 4

    config = smoke_config(tmp_path / "run", **overrides)
    models = _common.make_ppo_models(config.model, 77, _common.bounded_action_spec([-1.0] * 19, [1.0] * 19),
                                     value_size=train_reference.value_size(config))
    models.critic.load_state_dict(final["critic"])
    assert ("robot", "base_lin_vel") in models.critic.in_keys and "observation" in models.critic.in_keys
    batch = TensorDict({key: torch.zeros(3, _common.PRIVILEGED_CRITIC_INPUTS[name]) for name in ALL_PRIVILEGED
                        for key in [_common.privileged_input_key(name)]}, batch_size=[3])
    batch["observation"] = torch.zeros(3, 77)
    standing = models.critic(batch.clone())["state_value"]
    batch["robot", "base_lin_vel"][:, 0] = 0.5
    walking = models.critic(batch.clone())["state_value"]
    assert not torch.allclose(standing, walking)

    resumed = train_reference.main(["--resume", str(checkpoints / "iteration_000002.pt"),
                                    "--output-dir", str(tmp_path / "resumed")])
    assert_same_training_state(load_checkpoint(resumed.checkpoint), final)


def test_init_from_adds_privileged_inputs_to_the_critic_only(smoke_run, tmp_path, monkeypatch):
    """A warm start may add privileged critic inputs: the actor and the critic's weights on the observation are the
    source's, the new input columns are drawn, and the list cannot change once a critic has one."""
    run_dir, _ = smoke_run
    source_path = run_dir / "checkpoints" / "latest.pt"
    source = load_checkpoint(source_path)
    monkeypatch.setattr(train_reference, "ppo_update", lambda *args, **kwargs: {})
    names = ["robot.base_lin_vel", "robot.foot_contact_force"]
    config = smoke_config(tmp_path / "warm", **{"model.critic_privileged_inputs": names, "collector.total_frames": 32})
    warm = load_checkpoint(train_reference.train(config, init_from=source_path).checkpoint)
    for name, value in source["actor"].items():
        if not name.endswith(("count", "mean", "var")):
            assert torch.equal(warm["actor"][name], value), name
    first = warm["critic"]["module.2.module.0.weight"]
    assert first.shape == (512, 77 + 7)
    assert torch.equal(first[:, :77], source["critic"]["module.1.module.0.weight"])
    assert first[:, 77:].abs().max() > 0 and first[:, 77:].abs().max() <= 1 / math.sqrt(84)
    for layer in ("2", "4", "6"):
        assert torch.equal(warm["critic"][f"module.2.module.{layer}.weight"], source["critic"][f"module.1.module.{layer}.weight"])
    assert warm["critic"]["module.1.module.count"].item() == 32  # one batch since the fresh start
    assert warm["meta"]["init_from"]["critic_privileged_inputs_added"] == names
    # At once with advantage mixing's second value: the input layer widens, then the one-value head.
    mixing = {"loss.advantage_mixing.arm_terms": ["track_ee_pos"], "loss.advantage_mixing.beta": [0.0, 1.0],
              "loss.advantage_mixing.iterations": [0, 2]}
    both = smoke_config(tmp_path / "both", **{"model.critic_privileged_inputs": names, "collector.total_frames": 32},
                        **mixing)
    critic = load_checkpoint(train_reference.train(both, init_from=source_path).checkpoint)["critic"]
    assert critic["module.2.module.0.weight"].shape == (512, 84) and critic["module.2.module.6.weight"].shape == (2, 128)
    assert torch.equal(critic["module.2.module.6.weight"][:1], source["critic"]["module.1.module.6.weight"])
    # A critic with privileged inputs may get more at the end of its list (the height scan, whose env entry the
    # recipe then switches on): the old columns stay, the privileged normalizer starts again.
    scan = smoke_config(tmp_path / "scan", **{"model.critic_privileged_inputs": [*names, "height_scan"],
                                              "collector.total_frames": 32})
    scanned = load_checkpoint(train_reference.train(scan, init_from=tmp_path / "warm" / "checkpoints" / "latest.pt")
                              .checkpoint)
    first_scan = scanned["critic"]["module.2.module.0.weight"]
    assert first_scan.shape == (512, 84 + 187)
    assert torch.equal(first_scan[:, :84], first)
    assert 0 < first_scan[:, 84:].abs().max() <= 1 / math.sqrt(84 + 187)
    for layer in ("2", "4", "6"):
        assert torch.equal(scanned["critic"][f"module.2.module.{layer}.weight"], warm["critic"][f"module.2.module.{layer}.weight"])
    assert scanned["critic"]["module.1.module.count"].item() == 32
    assert scanned["critic"]["module.1.module.mean"].shape == (7 + 187,)
    assert scanned["meta"]["init_from"]["critic_privileged_inputs_added"] == ["height_scan"]

    monkeypatch.undo()
    other = smoke_config(tmp_path / "other", **{"model.critic_privileged_inputs": ["robot.base_lin_vel"]})
    with pytest.raises(ValueError, match=r"init_from .*latest\.pt.*model\.critic_privileged_inputs: checkpoint "
                                         r"\['robot\.base_lin_vel', 'robot\.foot_contact_force'\] vs \['robot\.base_lin_vel'\]"):
        train_reference.train(other, init_from=tmp_path / "warm" / "checkpoints" / "latest.pt")


@pytest.mark.parametrize("names, pattern", [
    (["robot.base_lin_velocity"], r"unknown entries \['robot\.base_lin_velocity'\]; valid: \["),
    (["terrain_level", "terrain_level"], r"critic_privileged_inputs=\['terrain_level', 'terrain_level'\] repeats"),
])
def test_bad_privileged_inputs_are_named(tmp_path, names, pattern):
    with pytest.raises(ValueError, match=pattern):
        smoke_config(tmp_path, **{"model.critic_privileged_inputs": names})


def test_fall_report_classifies_ground_contacts_and_reports_each_fall(smoke_run, tmp_path):
    """scripts/fall_report.py: a trunk laid on the floor is a trunk contact; a rollout's report adds up."""
    import fall_report  # scripts/ is on sys.path (see package_reference above)

    task = LocomotionTask(dataclasses.replace(LocomotionConfig(), terrain=dataclasses.replace(LocomotionConfig().terrain,
                                                                                              flat=True)),
                          render_meshes=False)
    env = composer.Environment(task, strip_singleton_obs_buffer_dim=True)
    env.reset()
    classes = fall_report._GeomClasses(task, env.physics)
    assert classes.ground_contacts(env.physics.data).count("trunk") == 0
    np.testing.assert_allclose(classes.foot_radius, 0.022, atol=0.005)
    task.robot.set_pose(env.physics, position=[0.0, 0.0, 0.04], quaternion=[1.0, 0.0, 0.0, 0.0])
    env.physics.forward()
    assert "trunk" in classes.ground_contacts(env.physics.data)

    run_dir, _ = smoke_run
    report = fall_report.main([str(run_dir / "checkpoints" / "latest.pt"), "--terrain", "rough", "--num-envs", "2",
                               "--seconds", "1", "--output", str(tmp_path / "falls.json")])
    assert sum(episodes for _, episodes in report["falls_by_terrain_type"].values()) == 2
    assert report["falls"] == len(report["fall_records"]) == sum(report["falls_by_reason"].values()) <= 2
    assert all(record["reason"] in ("tilt", "low", "trunk_contact") and 0 < record["time_s"] <= 1.05
               for record in report["fall_records"])
    assert json.loads((tmp_path / "falls.json").read_text())["falls"] == report["falls"]
    assert report["falls_on_another_tile"] + sum(report["falls_off_the_grid"].values()) <= report["falls"]
    overall = {name: values[1] for name, values in report["commands_at_falls_vs_all_steps"].items()}
    assert set(overall) == set(fall_report.COMMAND_COLUMNS)
    assert 0 <= overall["speed_command"] <= 1.0 and 0.15 <= overall["ee_z_command"] <= 0.4  # the command ranges
    assert all(set(record["commands_before"]) == set(overall) for record in report["fall_records"])
    for name, (at_falls, _) in report["commands_at_falls_vs_all_steps"].items():
        values = [record["commands_before"][name] for record in report["fall_records"]]
        assert (np.isnan(at_falls) and not values) or at_falls == pytest.approx(np.mean(values))
    step = TensorDict({("commands", "lin_vel"): torch.tensor([[0.5, 0.0]]), ("commands", "yaw_rate"): torch.tensor([[-0.3]]),
                       ("commands", "ee_pos"): torch.tensor([[0.4, -0.2, 0.25]]),
                       ("robot", "base_lin_vel"): torch.tensor([[0.45, 0.0, 0.0]])}, batch_size=[1])
    np.testing.assert_allclose(fall_report._command_columns(step), [[0.5, 0.3, 0.4, 0.2, 0.25, 0.45]], rtol=1e-6)
    # Where a fall happened: a tile of the grid, its flat border, or past the heightfield.
    terrain = LocomotionTask(LocomotionConfig(), render_meshes=False).terrain
    level, column = 3, 5
    x, y, _ = terrain.spawn_position(level, column)
    assert fall_report._fall_tile(terrain, x, y) == [level, column]
    half_x, half_y = terrain.height_map.half_extent
    assert fall_report._fall_tile(terrain, half_x - 0.5, half_y - 0.5) == "border"
    assert fall_report._fall_tile(terrain, half_x + 1.0, 0.0) == "beyond"
    assert fall_report._fall_tile(task.terrain, 0.0, 0.0) == "flat"


def test_curriculum_falls_demote_reaches_the_training_envs(tmp_path):
    """``[task] curriculum_falls_demote = false`` gives every training env's curriculum legged_gym's rule."""
    config = smoke_config(tmp_path, **{"task.curriculum_falls_demote": False})
    env = train_reference.make_train_env(config)
    try:
        assert [task.curriculum.falls_demote for task in _common.get_tasks(env)] == [False] * config.env.num_envs
    finally:
        env.close()
    assert load_config(SMOKE_CONFIG, train_reference.ReferenceTrainConfig).task.curriculum_falls_demote is True
    with pytest.raises(TypeError, match="'task.curriculum_falls_demote' must be bool, got 'no'"):
        smoke_config(tmp_path, **{"task.curriculum_falls_demote": "no"})


def test_rough_lin_vel_sharpness_factor_reaches_the_training_envs_and_bad_values_are_named(tmp_path):
    """``[task] rough_lin_vel_sharpness_factor`` sets every training env's ``LocomotionConfig``; 1 in the smoke config."""
    config = smoke_config(tmp_path, **{"task.rough_lin_vel_sharpness_factor": 0.5})
    env = train_reference.make_train_env(config)
    try:
        assert {task.config.rough_lin_vel_sharpness_factor for task in _common.get_tasks(env)} == {0.5}
    finally:
        env.close()
    assert load_config(SMOKE_CONFIG, train_reference.ReferenceTrainConfig).task.rough_lin_vel_sharpness_factor == 1.0
    with pytest.raises(ValueError, match=r"task\.rough_lin_vel_sharpness_factor=-1\.0 must be a positive number"):
        smoke_config(tmp_path, **{"task.rough_lin_vel_sharpness_factor": -1.0})


def test_terrain_proportions_reach_the_training_envs_and_bad_shares_are_named(tmp_path):
    """``[task.terrain_proportions]`` lays out the training terrain (flat columns included); evaluation keeps the paper's."""
    config = smoke_config(tmp_path, **{"env.terrain": "rough", "env.num_envs": 4,
                                       "task.terrain_proportions": {"grid_boxes": 0.5, "flat": 0.5}})
    env = train_reference.make_train_env(config)
    try:
        assert _common.terrain_types(env) == ["grid_boxes", "grid_boxes", "flat", "flat"]
    finally:
        env.close()
    assert "flat" not in set(TerrainConfig().column_types)  # what evaluate_reference's rough mix is built from
    with pytest.raises(ValueError, match=r"task\.terrain_proportions=\{'grid_boxes': 0\.5, 'flat': 0\.4\}: .*sum to 1"):
        smoke_config(tmp_path, **{"task.terrain_proportions": {"grid_boxes": 0.5, "flat": 0.4}})
    with pytest.raises(ValueError, match=r"unknown terrain types \['stairs'\]"):
        smoke_config(tmp_path, **{"task.terrain_proportions": {"stairs": 1.0}})

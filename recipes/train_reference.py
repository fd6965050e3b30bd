"""Stage 1: trains the locomotion reference policy pi_ref with PPO (TorchRL ``sota-implementations/ppo`` style).

Usage::

    python recipes/train_reference.py                                  # recipes/config_reference.toml
    python recipes/train_reference.py --config recipes/config_reference_smoke.toml
    python recipes/train_reference.py --resume runs/reference/checkpoints/latest.pt --total-frames 2e8
    python recipes/train_reference.py --config recipes/config_reference_arm_weight.toml \
        --init-from runs/reference_v10/checkpoints/iteration_001100.pt   # a new run from another's weights
    python recipes/train_reference.py --config recipes/config_reference_rough_lenient_speed_history5.toml \
        --init-from checkpoints/reference/policy.pt --continue-schedules  # ... with the source's schedules going on

Hyper-parameters (``config_reference.toml``): the paper's PPO learning rate 1e-4, discount 0.99,
clipping 0.2 and [512, 256, 128] actor and critic MLPs; the paper does not give the rest, which
follow rsl_rl's legged_gym PPO defaults (GAE lambda 0.95, 5 epochs, 4 minibatches, 24 steps per
env per iteration, value loss 1.0 with value clipping, gradient norm 1.0, the KL-adaptive learning
rate). The config's comments give each departure and the run that motivated it (entropy 0.005, a
softer lin-vel kernel, the policy's leg-action bound, 64 envs, no acceleration-stage refresh).

Each iteration: a ``[num_envs, steps_per_env]`` batch from a TorchRL ``Collector`` (the
single-process synchronous collector, TorchRL's former ``SyncDataCollector``), GAE once, then
``ppo_epochs`` x ``num_minibatches`` ``ClipPPOLoss`` steps with one Adam optimizer, then the
observation normalizer absorbs the batch (so collection and update of one iteration see the same
normalization). With ``collector.overlap_update = true`` the update runs in a worker process
(:class:`LearnerProcess`) while this process collects the next batch with the weights and
normalizer from before that update; every batch but a segment's first is then one policy version
stale, which PPO's importance ratio accounts for (each frame stores the log-probability of the
weights that acted), and the run stays deterministic: the worker has its own torch RNG and the
weights change only between batches. With ``[loss.advantage_mixing]`` arm terms the env also writes the
reward in a locomotion and an arm column (``transforms.RewardSplit``), the critic estimates both, and
``losses.AdvantageMixingPPOLoss`` (a ``ClipPPOLoss``) clips the legs' and the arm's ratios separately
with mixed advantages (``losses.MultiObjectiveGAE``); off by default (the paper's PPO).

Checkpoints (``OUTPUT/checkpoints/iteration_NNNNNN.pt`` and ``latest.pt``) are written every
``checkpoint.interval_iterations``, at the end, and on SIGINT/SIGTERM (after the current
iteration). Exact resume: the env's episodes cannot be saved, so every interval checkpoint is
also a *segment boundary* where the envs are re-seeded from ``(seed, iteration)`` and reset; a run
resumed from an interval (or a final checkpoint whose iteration is a multiple of the interval)
repeats the uninterrupted run's numbers. A run resumed from an interrupt checkpoint restores the
learning state exactly but starts new episodes there.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import math
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterator, Mapping, Sequence

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch
import tqdm
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from tensordict.nn import ProbabilisticTensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import Compose, EnvBase, RewardSum, StepCounter
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from losses.action_imitation import ActionImitationLoss, check_coeff
from losses.advantage_mixing import AdvantageMixingPPOLoss, MultiObjectiveGAE
from losses.state_estimation import StateEstimationLoss
from losses.weighted import WeightedAuxiliaryLoss
from pamp import physics as pamp_physics
from pamp.arenas import TerrainConfig
from pamp.envs import make_locomotion_env
from pamp.robots import layout as robot_layout
from pamp.tasks.commands import CommandConfig
from pamp.tasks.locomotion import LOCOMOTION_REWARD_WEIGHTS, GaitClockConfig, LocomotionConfig
from pamp.tasks.observation_layout import ObservationLayout, check_history_steps
from pamp.tasks.validation import check_unit_share
from recipes._common import (
    ACTION_STD_PARAMETER,
    CHECKPOINT_FORMAT,
    DIST_PARAM_KEYS,
    GAIT_CLOCK_LEGACY_DEFAULTS,
    LOGGER_BACKENDS,
    OBSERVATION_HISTORY_LEGACY_DEFAULTS,
    GracefulShutdown,
    HEIGHT_SCAN_INPUT,
    MODEL_LEGACY_DEFAULTS,
    ModelConfig,
    PPOModels,
    PRIVILEGED_CRITIC_INPUTS,
    VELOCITY_ESTIMATE_KEY,
    VELOCITY_ESTIMATE_TARGET,
    add_privileged_critic_inputs,
    add_velocity_estimator,
    bounded_action_spec,
    call_with_tasks,
    checkpoint_observation_layout,
    config_from_dict,
    config_to_dict,
    curriculum_states,
    extend_actor_observation_inputs,
    extend_observation_inputs,
    flatten_config,
    gait_clock_config,
    git_commit,
    load_checkpoint,
    load_config,
    load_curriculum_states,
    make_logger,
    make_ppo_models,
    privileged_input_key,
    repo_relative,
    restore_rng_states,
    rng_states,
    save_checkpoint,
    saved_model_config,
    set_command_config,
    update_input_normalizers,
    set_arm_ik_share,
    set_swing_lift,
    velocity_estimator,
    widen_value_head,
)
from transforms.reward_split import RewardSplit

DEFAULT_CONFIG = Path(__file__).resolve().parent / "config_reference.toml"
TERRAINS = ("rough", "flat")
PHYSICS = ("training", "evaluation")
CRITIC_LOSSES = ("l2", "l1", "smooth_l1")


# ------------------------------------------------------------------------------------------ config


@dataclass(frozen=True)
class EnvSection:
    """Which stage-1 env to train on."""

    num_envs: int
    #: 1: every env steps in the training process; k > 1: k worker processes of num_envs / k envs
    #: each (a ParallelEnv of batched envs, bit-identical rollouts), so the physics uses k cores.
    num_workers: int
    terrain: str  # "rough" (curriculum tile mix) or "flat"
    physics: str  # pamp physics configuration name
    episode_length: float  # s (the paper: 20 s)
    #: False: foot forces and actuator torques are those of the last physics substep's solver pass, as
    #: IsaacGym reports them, instead of a refresh after it (trajectories bit-identical; see
    #: ``pamp.envs.make_batched_env`` and benchmarks/README.md).
    acc_refresh: bool

    def __post_init__(self) -> None:
        if self.num_envs < 1:
            raise ValueError(f"env.num_envs={self.num_envs} must be >= 1")
        if self.num_workers < 1 or self.num_envs % self.num_workers:
            raise ValueError(f"env.num_workers={self.num_workers} must be >= 1 and divide env.num_envs={self.num_envs}")
        if self.terrain not in TERRAINS:
            raise ValueError(f"env.terrain={self.terrain!r}; valid: {list(TERRAINS)}")
        if self.physics not in PHYSICS:
            raise ValueError(f"env.physics={self.physics!r}; valid: {list(PHYSICS)}")
        if not self.episode_length > 0:
            raise ValueError(f"env.episode_length={self.episode_length} must be positive")


@dataclass(frozen=True)
class CommandSection:
    """The sampled command ranges (the paper's table is ``CommandConfig``'s default)."""

    lin_vel_x: tuple[float, float]  # m/s (plus the share of zero commands)
    heading_offset: tuple[float, float]  # rad, the heading target relative to the current yaw
    ee_pos_x: tuple[float, float]  # m, end-effector target in the trunk frame
    ee_pos_y: tuple[float, float]
    ee_pos_z: tuple[float, float]

    def __post_init__(self) -> None:
        self.command_config()  # CommandConfig's checks, naming the bad range

    def command_config(self) -> CommandConfig:
        """The ``CommandConfig`` with these ranges (every other setting the paper's)."""
        return CommandConfig(**{f.name: tuple(getattr(self, f.name)) for f in dataclasses.fields(self)})


@dataclass(frozen=True)
class CommandCurriculumSection:
    """Command ranges that widen linearly from ``start`` to ``[task.commands]`` over ``iterations``.

    A function of the PPO iteration alone, so a resumed run continues it exactly; ``iterations =
    [0, 0]`` switches it off (the ``[task.commands]`` ranges throughout).
    """

    iterations: tuple[int, int]  # first and last iteration of the widening
    start: CommandSection

    def __post_init__(self) -> None:
        first, last = self.iterations
        if not 0 <= first <= last:
            raise ValueError(f"task.command_curriculum.iterations={list(self.iterations)} must be 0 <= first <= last")

    def progress(self, iteration: int) -> float:
        """0 until the first iteration, 1 from the last one on, linear in between."""
        first, last = self.iterations
        if iteration >= last:
            return 1.0
        if iteration <= first:
            return 0.0
        return (iteration - first) / (last - first)


def _check_positive(name: str, value: object, what: str) -> None:
    """Raises ValueError naming the config key ``name`` unless ``value`` is a finite number (not a bool) > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
        raise ValueError(f"{name}={value!r} must be a positive {what}")


def _check_annealing(name: str, value: float, iterations_name: str, iterations: tuple[int, int]) -> None:
    """A training scaffold's ``value`` and its annealing ``iterations`` (full until the first, 0 from the last);
    the errors name the config keys ``name`` and ``iterations_name``."""
    first, last = iterations
    if not 0 <= first <= last:
        raise ValueError(f"{iterations_name}={list(iterations)} must be 0 <= first <= last")
    if value and last == 0:
        raise ValueError(f"{name}={value} with {iterations_name}={list(iterations)} would never act "
                         f"(0 from the last iteration on)")


def _annealed(value: float, iterations: tuple[int, int], iteration: int) -> float:
    """``value`` until the first of ``iterations``, linearly down to 0 at the last, 0 after it."""
    first, last = iterations
    if iteration >= last:
        return 0.0
    if iteration <= first:
        return float(value)
    return float(value) * (last - iteration) / (last - first)


@dataclass(frozen=True)
class TaskSection:
    """Stage-1 MDP settings that differ from the paper's defaults (see ``LocomotionConfig``)."""

    lin_vel_tracking_sharpness: float  # k of exp(-k |v_cmd - v|^2); paper 16
    yaw_rate_tracking_sharpness: float  # k of exp(-k (w_cmd - w)^2); paper 4
    feet_air_time_target: float  # s of swing the feet_air_time term pays above (legged_gym: 0.5)
    feet_swing_height_target: float  # m of swing peak height from which the swing_height_shortfall term is 0
    gait_clock_frequency: float  # Hz of the trot clock in the observation (GaitClockConfig); 0: no clock, 77-d
    gait_duty_factor: float  # share of the clock's cycle each foot is scheduled to stand
    #: The clock's training scaffold (GaitClockConfig.swing_lift): rad of calf lift on the swinging feet's
    #: targets, in full until the first of ``gait_swing_lift_iterations``, then linearly down to 0 at the last.
    gait_swing_lift: float
    gait_swing_lift_iterations: tuple[int, int]
    #: Control steps of proprioceptive history appended to the policy observation (LocomotionConfig.observation_history).
    observation_history: int
    #: The arm's training scaffold (LocomotionConfig.arm_ik_share): the share of the arm's targets taken from the IK
    #: solution of the EE command, in full until the first of ``arm_ik_share_iterations``, then linearly down to 0.
    arm_ik_share: float
    arm_ik_share_iterations: tuple[int, int]
    #: Reward weights that replace ``LOCOMOTION_REWARD_WEIGHTS`` entries (a TOML table; empty: the defaults).
    reward_weight_overrides: dict[str, float]
    #: Whether a fall moves an env down the terrain curriculum whatever distance it walked (the rule of every run
    #: before session 17); false: legged_gym's rule, the distance alone (``LocomotionConfig.curriculum_falls_demote``).
    curriculum_falls_demote: bool
    #: Factor on the lin-vel kernel's k on the hardest level of a non-flat tile, from 1 at level 0
    #: (``LocomotionConfig.rough_lin_vel_sharpness_factor``; 1: one k everywhere, every run before session 18).
    rough_lin_vel_sharpness_factor: float
    #: Column shares of the training terrain's types (a TOML table of ``pamp.arenas.TERRAIN_TYPES`` names summing to
    #: 1; empty: the paper's mix). Evaluation's rough mix stays the paper's whatever a run trained on.
    terrain_proportions: dict[str, float]
    commands: CommandSection  # the ranges trained on (at the end of the command curriculum)
    command_curriculum: CommandCurriculumSection

    def __post_init__(self) -> None:
        if not (self.lin_vel_tracking_sharpness > 0 and self.yaw_rate_tracking_sharpness > 0):
            raise ValueError(f"task tracking sharpness must be positive, got {self}")
        _check_positive("task.feet_air_time_target", self.feet_air_time_target, "number of seconds")
        _check_positive("task.feet_swing_height_target", self.feet_swing_height_target, "height in m")
        clock = gait_clock_config(self.gait_clock_frequency, self.gait_duty_factor)  # ValueError naming the bad value
        check_history_steps(self.observation_history, "task.observation_history")
        check_unit_share("task.gait_swing_lift", self.gait_swing_lift, "rad")
        if self.gait_swing_lift and clock is None:
            raise ValueError(f"task.gait_swing_lift={self.gait_swing_lift} needs a gait clock "
                             f"(task.gait_clock_frequency is 0)")
        _check_annealing("task.gait_swing_lift", self.gait_swing_lift, "task.gait_swing_lift_iterations",
                         self.gait_swing_lift_iterations)
        check_unit_share("task.arm_ik_share", self.arm_ik_share)
        _check_annealing("task.arm_ik_share", self.arm_ik_share, "task.arm_ik_share_iterations",
                         self.arm_ik_share_iterations)
        if not isinstance(self.terrain_proportions, dict):
            raise TypeError(f"task.terrain_proportions must be a table, got {self.terrain_proportions!r}")
        if self.terrain_proportions:
            try:
                self.training_terrain()
            except (TypeError, ValueError) as err:
                raise ValueError(f"task.terrain_proportions={self.terrain_proportions}: {err}") from None
        _check_positive("task.rough_lin_vel_sharpness_factor", self.rough_lin_vel_sharpness_factor, "number")
        if not isinstance(self.curriculum_falls_demote, bool):
            raise TypeError(f"task.curriculum_falls_demote must be true or false, got {self.curriculum_falls_demote!r}")
        if not isinstance(self.reward_weight_overrides, dict):
            raise TypeError(f"task.reward_weight_overrides must be a table, got {self.reward_weight_overrides!r}")
        # LocomotionConfig checks the names too; here the error names the TOML key.
        unknown = sorted(set(self.reward_weight_overrides) - set(LOCOMOTION_REWARD_WEIGHTS))
        if unknown:
            raise ValueError(f"task.reward_weight_overrides has unknown terms {unknown}; "
                             f"valid: {sorted(LOCOMOTION_REWARD_WEIGHTS)}")
        not_numbers = {name: weight for name, weight in self.reward_weight_overrides.items()
                       if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight)}
        if not_numbers:
            raise ValueError(f"task.reward_weight_overrides must map terms to finite numbers, got {not_numbers}")

    def commands_at(self, iteration: int) -> CommandConfig:
        """The command ranges of PPO iteration ``iteration`` (the curriculum's interpolation)."""
        weight = self.command_curriculum.progress(iteration)
        start, final = self.command_curriculum.start, self.commands
        return CommandConfig(**{
            f.name: tuple((1.0 - weight) * a + weight * b for a, b in zip(getattr(start, f.name), getattr(final, f.name)))
            for f in dataclasses.fields(CommandSection)
        })

    def swing_lift_at(self, iteration: int) -> float:
        """The gait clock's swing lift (rad) of PPO iteration ``iteration``: annealed as ``gait_swing_lift_iterations`` say."""
        return _annealed(self.gait_swing_lift, self.gait_swing_lift_iterations, iteration)

    def arm_ik_share_at(self, iteration: int) -> float:
        """The arm scaffold's share of PPO iteration ``iteration``: annealed as ``arm_ik_share_iterations`` say."""
        return _annealed(self.arm_ik_share, self.arm_ik_share_iterations, iteration)

    def locomotion_config(self, episode_length: float) -> LocomotionConfig:
        """The ``LocomotionConfig`` these settings describe, with the command ranges of iteration 0."""
        # Terms left out keep the paper's sharpness (LocomotionConfig.tracking_sharpness).
        sharpness = {"track_lin_vel": self.lin_vel_tracking_sharpness,
                     "track_yaw_rate": self.yaw_rate_tracking_sharpness}
        weights = {**LOCOMOTION_REWARD_WEIGHTS, **{k: float(v) for k, v in self.reward_weight_overrides.items()}}
        return LocomotionConfig(episode_length=episode_length, tracking_sharpness=sharpness,
                                terrain=self.training_terrain(),
                                reward_weights=weights, commands=self.commands_at(0),
                                feet_air_time_target=float(self.feet_air_time_target),
                                feet_swing_height_target=float(self.feet_swing_height_target),
                                gait_clock=self.gait_clock_at(0), arm_ik_share=self.arm_ik_share_at(0),
                                observation_history=self.observation_history,
                                curriculum_falls_demote=self.curriculum_falls_demote,
                                rough_lin_vel_sharpness_factor=float(self.rough_lin_vel_sharpness_factor))

    def training_terrain(self) -> TerrainConfig:
        """The terrain layout trained on: the paper's, with ``terrain_proportions`` if given."""
        if not self.terrain_proportions:
            return TerrainConfig()
        return TerrainConfig(proportions={name: float(share) for name, share in self.terrain_proportions.items()})

    def gait_clock_at(self, iteration: int) -> GaitClockConfig | None:
        """The gait clock of PPO iteration ``iteration`` (its swing lift annealed), or None without one."""
        clock = gait_clock_config(self.gait_clock_frequency, self.gait_duty_factor)
        return None if clock is None else dataclasses.replace(clock, swing_lift=self.swing_lift_at(iteration))


@dataclass(frozen=True)
class CollectorSection:
    """How much data per iteration and in total."""

    steps_per_env: int  # env steps per env per iteration (frames_per_batch = num_envs * steps_per_env)
    total_frames: int  # env steps over all envs; training stops after ceil(total / frames_per_batch) iterations
    #: True: the PPO update runs in a worker process (:class:`LearnerProcess`) while this process collects
    #: the next batch with the weights from before that update, so every batch but a segment's first is
    #: one policy version stale (exact for PPO's importance ratio; still deterministic and exactly resumable).
    overlap_update: bool

    def __post_init__(self) -> None:
        if self.steps_per_env < 1 or self.total_frames < 1:
            raise ValueError(f"collector.steps_per_env={self.steps_per_env} and total_frames={self.total_frames} "
                             "must be >= 1")
        if not isinstance(self.overlap_update, bool):
            raise TypeError(f"collector.overlap_update must be true or false, got {self.overlap_update!r}")


@dataclass(frozen=True)
class AdvantageMixingSection:
    """Advantage mixing (:class:`losses.AdvantageMixingPPOLoss`): the arm's reward terms as their own objective.

    With ``arm_terms`` empty (the paper's PPO) the recipe trains one ``ClipPPOLoss`` ratio on the summed
    reward. Otherwise the critic estimates two values (arm: these terms; locomotion: every other weighted
    term, see :func:`objective_reward_split`), the legs' actions are weighted by the locomotion advantage plus beta times the arm's, the arm's
    and gripper's actions the other way round, and beta rises linearly from ``beta[0]`` to ``beta[1]``
    between the PPO iterations ``iterations`` (a function of the iteration, so resumes stay exact).
    """

    arm_terms: tuple[str, ...]  # reward terms (pamp.tasks.locomotion.LOCOMOTION_REWARD_WEIGHTS) of the arm objective
    beta: tuple[float, float]
    iterations: tuple[int, int]
    standardize: str  # AdvantageMixingPPOLoss's: "groups" (beta 1 = plain PPO's advantage) or "objectives"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.arm_terms) - set(LOCOMOTION_REWARD_WEIGHTS))
        if unknown:
            raise ValueError(f"loss.advantage_mixing.arm_terms has unknown terms {unknown}; "
                             f"valid: {sorted(LOCOMOTION_REWARD_WEIGHTS)}")
        if len(set(self.arm_terms)) != len(self.arm_terms):
            raise ValueError(f"loss.advantage_mixing.arm_terms={list(self.arm_terms)} names a term twice")
        if not all(0.0 <= beta <= 1.0 for beta in self.beta):
            raise ValueError(f"loss.advantage_mixing.beta={list(self.beta)} must lie in [0, 1]")
        first, last = self.iterations
        if not 0 <= first <= last:
            raise ValueError(f"loss.advantage_mixing.iterations={list(self.iterations)} must be 0 <= first <= last")
        if self.standardize not in AdvantageMixingPPOLoss.STANDARDIZE_MODES:
            raise ValueError(f"loss.advantage_mixing.standardize={self.standardize!r}; "
                             f"valid: {list(AdvantageMixingPPOLoss.STANDARDIZE_MODES)}")

    @property
    def enabled(self) -> bool:
        """Whether the recipe mixes advantages (any arm terms)."""
        return bool(self.arm_terms)

    def beta_at(self, iteration: int) -> float:
        """beta of the update at PPO iteration ``iteration``."""
        first, last = self.iterations
        start, end = self.beta
        if iteration >= last:
            return end
        if iteration <= first:
            return start
        return start + (end - start) * (iteration - first) / (last - first)


@dataclass(frozen=True)
class ArmImitationSection:
    """The arm imitation loss (:class:`losses.ActionImitationLoss`): the policy's deterministic arm actions pulled
    towards the IK solution of the EE command (``LocomotionConfig.arm_ik_observation``), ``coeff`` x their mean
    squared error added to PPO's loss, in full until the first of ``iterations``, then linearly down to 0 at the last.

    The arm scaffold (``[task] arm_ik_share``) moves the arm for the policy, so PPO gives the policy's own arm
    actions little gradient while the share is high; this loss teaches them the reach meanwhile. Not in the paper.
    """

    coeff: float
    iterations: tuple[int, int]

    def __post_init__(self) -> None:
        check_coeff(self.coeff, "loss.arm_imitation.coeff")
        _check_annealing("loss.arm_imitation.coeff", self.coeff, "loss.arm_imitation.iterations", self.iterations)

    @property
    def enabled(self) -> bool:
        """Whether the recipe trains with the loss (and the env reports the IK actions)."""
        return self.coeff > 0

    def coeff_at(self, iteration: int) -> float:
        """The loss's weight in the update of PPO iteration ``iteration``."""
        return _annealed(self.coeff, self.iterations, iteration)


@dataclass(frozen=True)
class LossSection:
    """GAE and ClipPPOLoss settings."""

    gamma: float
    gae_lambda: float
    clip_epsilon: float
    ppo_epochs: int
    num_minibatches: int
    entropy_coeff: float
    critic_coeff: float
    loss_critic_type: str
    clip_value: bool  # clip the value loss with clip_epsilon (rsl_rl's use_clipped_value_loss)
    normalize_advantage: bool  # per minibatch
    advantage_mixing: AdvantageMixingSection
    arm_imitation: ArmImitationSection
    #: The weight of the velocity estimator's regression loss (:class:`losses.StateEstimationLoss`: the mean squared
    #: error of ``[model] velocity_estimator_hidden_sizes``' estimate in (m/s)^2), added to PPO's; unused without one.
    velocity_estimation_coeff: float

    def __post_init__(self) -> None:
        check_coeff(self.velocity_estimation_coeff, "loss.velocity_estimation_coeff")
        if not (0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1 and self.clip_epsilon > 0):
            raise ValueError(f"loss.gamma={self.gamma}, gae_lambda={self.gae_lambda}, clip_epsilon={self.clip_epsilon} "
                             "out of range")
        if self.ppo_epochs < 1 or self.num_minibatches < 1:
            raise ValueError(f"loss.ppo_epochs={self.ppo_epochs} and num_minibatches={self.num_minibatches} must be >= 1")
        if self.loss_critic_type not in CRITIC_LOSSES:
            raise ValueError(f"loss.loss_critic_type={self.loss_critic_type!r}; valid: {list(CRITIC_LOSSES)}")


@dataclass(frozen=True)
class OptimSection:
    """Adam over actor and critic."""

    lr: float  # the initial learning rate under the adaptive schedule
    lr_schedule: str  # "fixed" or "adaptive" (rsl_rl's KL-driven schedule, see adapt_learning_rate)
    desired_kl: float  # target KL of the adaptive schedule
    adam_eps: float
    max_grad_norm: float
    adaptive_lr_bounds: tuple[float, float]  # the adaptive schedule's lowest and highest lr (rsl_rl: 1e-5, 1e-2)
    #: The velocity estimator's own learning rate (its parameter group; never adapted: the KL measures the policy).
    velocity_estimator_lr: float

    def __post_init__(self) -> None:
        if not (self.velocity_estimator_lr > 0 and math.isfinite(self.velocity_estimator_lr)):
            raise ValueError(f"optim.velocity_estimator_lr={self.velocity_estimator_lr} must be positive and finite")
        if not (self.lr > 0 and self.adam_eps > 0 and self.max_grad_norm > 0 and self.desired_kl > 0):
            raise ValueError(f"optim.lr={self.lr}, adam_eps={self.adam_eps}, max_grad_norm={self.max_grad_norm}, "
                             f"desired_kl={self.desired_kl} must be positive")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"optim.lr_schedule={self.lr_schedule!r}; valid: {list(LR_SCHEDULES)}")
        low, high = self.adaptive_lr_bounds
        if not 0 < low <= high:
            raise ValueError(f"optim.adaptive_lr_bounds={list(self.adaptive_lr_bounds)} must satisfy 0 < low <= high")


LR_SCHEDULES = ("fixed", "adaptive")
#: Bounds of the adaptive learning rate (rsl_rl's PPO): ``[optim] adaptive_lr_bounds`` of configs before session 13.
ADAPTIVE_LR_BOUNDS = (1.0e-5, 1.0e-2)


def gaussian_kl(minibatch: TensorDictBase, actor: ProbabilisticTensorDictSequential) -> float:
    """Mean analytic KL(collecting || current) of the pre-tanh Gaussians over ``minibatch``.

    The batch holds the collecting policy's ``loc`` and ``scale``. tanh is a bijection, so this is
    also the KL of the ``TanhNormal``s. The sample estimate ``kl_approx`` of ``ClipPPOLoss`` is too
    noisy to drive the schedule: +-0.015 per 192-step minibatch when the true KL was 0.002.
    """
    with torch.no_grad():
        current = actor.get_dist_params(minibatch.select(*actor.in_keys).clone())
        return _gaussian_kl(minibatch, *(current[key] for key in DIST_PARAM_KEYS))


def gaussian_kl_of(minibatch: TensorDictBase, distribution: torch.distributions.Distribution | None) -> float:
    """:func:`gaussian_kl` with the current policy's ``TanhNormal`` already at hand (a loss's forward pass made it)."""
    if distribution is None:
        raise ValueError("no current distribution: the loss's forward pass did not run the actor")
    with torch.no_grad():
        return _gaussian_kl(minibatch, distribution.loc, distribution.scale)


def _gaussian_kl(minibatch: TensorDictBase, loc_new: torch.Tensor, scale_new: torch.Tensor) -> float:
    loc_old, scale_old = (minibatch[key] for key in DIST_PARAM_KEYS)
    kl = (torch.log(scale_new / scale_old)
          + (scale_old.square() + (loc_old - loc_new).square()) / (2.0 * scale_new.square()) - 0.5)
    return kl.sum(-1).mean().item()


class _KeepsCurrentDistribution:
    """Mixin for ``ClipPPOLoss`` classes: keeps the current policy's distribution of the last forward pass.

    ``ppo_step`` reads the adaptive schedule's KL from it instead of running the actor once more per minibatch
    (the same parameters and inputs, so the same values; ~20 % of an update, benchmarks/README.md session 17).
    """

    current_distribution: torch.distributions.Distribution | None = None

    def _get_cur_log_prob(self, tensordict: TensorDictBase, params: Any = None):
        log_prob, distribution, is_composite = super()._get_cur_log_prob(tensordict, params)
        if params is None:  # the current parameters, not a proximal policy's
            self.current_distribution = distribution
        return log_prob, distribution, is_composite


class RecipeClipPPOLoss(_KeepsCurrentDistribution, ClipPPOLoss):
    """``ClipPPOLoss`` that keeps the current policy's distribution of its last forward pass."""


class RecipeAdvantageMixingPPOLoss(_KeepsCurrentDistribution, AdvantageMixingPPOLoss):
    """``AdvantageMixingPPOLoss`` that keeps the current policy's distribution of its last forward pass."""


def policy_learning_rate(optimizer: torch.optim.Optimizer) -> float:
    """The learning rate of the optimizer's adaptive param groups (all but a velocity estimator's)."""
    return next(group["lr"] for group in optimizer.param_groups if group.get("adaptive", True))


def adapt_learning_rate(optimizer: torch.optim.Optimizer, kl: float, desired_kl: float,
                        bounds: tuple[float, float] = ADAPTIVE_LR_BOUNDS) -> float:
    """rsl_rl's schedule: lr / 1.5 when the KL exceeds 2x its target, x 1.5 below half of it, within
    ``bounds``; returns the lr.

    The lr lives in the optimizer's param groups, so checkpoints (and resumes) carry it. A group marked
    ``adaptive: False`` (the velocity estimator's, :func:`make_ppo_loss`) keeps its own.
    """
    lr = policy_learning_rate(optimizer)
    if kl > 2.0 * desired_kl:
        lr = max(lr / 1.5, bounds[0])
    elif 0.0 <= kl < 0.5 * desired_kl:
        lr = min(lr * 1.5, bounds[1])
    for group in optimizer.param_groups:
        if group.get("adaptive", True):
            group["lr"] = lr
    return lr


@dataclass(frozen=True)
class LoggerSection:
    """TorchRL logger and progress bar."""

    backend: str  # "csv" or "tensorboard"
    exp_name: str
    progress_bar: bool

    def __post_init__(self) -> None:
        if self.backend not in LOGGER_BACKENDS:
            raise ValueError(f"logger.backend={self.backend!r}; valid: {list(LOGGER_BACKENDS)}")


@dataclass(frozen=True)
class CheckpointSection:
    """When checkpoints (and env segment boundaries) happen."""

    interval_iterations: int

    def __post_init__(self) -> None:
        if self.interval_iterations < 1:
            raise ValueError(f"checkpoint.interval_iterations={self.interval_iterations} must be >= 1")


@dataclass(frozen=True)
class ReferenceTrainConfig:
    """Everything ``train_reference.py`` reads; ``config_reference.toml`` holds the defaults."""

    seed: int
    device: str
    torch_num_threads: int  # intra-op threads of torch (0: torch's default)
    output_dir: str
    env: EnvSection
    task: TaskSection
    model: ModelConfig
    collector: CollectorSection
    loss: LossSection
    optim: OptimSection
    logger: LoggerSection
    checkpoint: CheckpointSection

    def __post_init__(self) -> None:
        if self.torch_num_threads < 0:
            raise ValueError(f"torch_num_threads={self.torch_num_threads} must be >= 0")
        if self.collector.overlap_update and torch.device(self.device).type != "cpu":
            raise ValueError(f"collector.overlap_update needs device 'cpu' (its shared-memory batch buffer and learner "
                             f"RNG are CPU ones), got device {self.device!r}")
        if self.frames_per_batch % self.loss.num_minibatches:
            raise ValueError(f"frames per batch {self.frames_per_batch} (env.num_envs x collector.steps_per_env) "
                             f"is not divisible by loss.num_minibatches={self.loss.num_minibatches}")

    @property
    def frames_per_batch(self) -> int:
        """Env steps per PPO iteration."""
        return self.env.num_envs * self.collector.steps_per_env

    @property
    def total_iterations(self) -> int:
        """PPO iterations the run makes in total."""
        return -(-self.collector.total_frames // self.frames_per_batch)


#: Settings a resumed run may change; any other difference from the checkpoint's config is an error.
RESUMABLE_CHANGES = ("device", "torch_num_threads", "output_dir", "env.num_workers", "collector.total_frames",
                     "checkpoint.interval_iterations", "logger.backend", "logger.exp_name", "logger.progress_bar")


_PAPER_COMMANDS = config_to_dict(CommandSection(**{f.name: getattr(CommandConfig(), f.name)
                                                   for f in dataclasses.fields(CommandSection)}))

#: What checkpoints written before a setting existed ran with (session 1: the paper's tracking kernels,
#: a fixed learning rate; sessions 1-2: one process); ``recipes/config_reference_session1.toml`` spells
#: these out for resuming.
LEGACY_DEFAULTS: dict[str, dict[str, Any]] = {
    "env": {"num_workers": 1, "acc_refresh": True},
    "task": {"lin_vel_tracking_sharpness": 16.0, "yaw_rate_tracking_sharpness": 4.0, "reward_weight_overrides": {},
             "terrain_proportions": {},  # before session 16: the paper's terrain mix
             "curriculum_falls_demote": True,  # before session 17: a fall always moved the env down
             "rough_lin_vel_sharpness_factor": 1.0,  # before session 18: one lin-vel kernel on every tile
             "feet_air_time_target": 0.25,  # before session 10 not settable: LocomotionConfig's default then
             "feet_swing_height_target": 0.12,  # before session 16 no such term (its weight was 0)
             "arm_ik_share": 0.0, "arm_ik_share_iterations": [0, 0],  # before session 14: no arm scaffold
             **GAIT_CLOCK_LEGACY_DEFAULTS,  # before session 11: no gait clock
             **OBSERVATION_HISTORY_LEGACY_DEFAULTS,  # before session 22: no history
             "commands": _PAPER_COMMANDS, "command_curriculum": {"iterations": [0, 0], "start": _PAPER_COMMANDS}},
    "model": MODEL_LEGACY_DEFAULTS,
    "collector": {"overlap_update": False},
    "optim": {"lr_schedule": "fixed", "desired_kl": 0.01, "adaptive_lr_bounds": list(ADAPTIVE_LR_BOUNDS),
              # Before session 23: no estimator (the lr is then unused). Commit 244b8b9's estimator checkpoints, whose
              # estimator shared the policy's param group, are refused on resume (_train names the group counts).
              "velocity_estimator_lr": 1.0e-3},
    # Before session 13: no advantage mixing.
    "loss": {"advantage_mixing": {"arm_terms": [], "beta": [1.0, 1.0], "iterations": [0, 0], "standardize": "groups"},
             "arm_imitation": {"coeff": 0.0, "iterations": [0, 0]},  # before session 15: no arm imitation
             "velocity_estimation_coeff": 1.0},  # before session 23: no estimator (the weight is then unused)
}


def with_legacy_defaults(saved: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's config with the settings it predates filled in as it actually ran."""
    filled = copy.deepcopy(dict(saved))
    mixing = filled.get("loss", {}).get("advantage_mixing")
    if mixing is not None and "standardize" not in mixing:
        mixing["standardize"] = "objectives"  # the first mixing runs (session 13, v33-v35) standardized objectives
    for section, defaults in LEGACY_DEFAULTS.items():
        filled.setdefault(section, {})
        for key, value in defaults.items():
            filled[section].setdefault(key, copy.deepcopy(value))
    return filled


def config_differences(saved: Mapping[str, Any], requested: Mapping[str, Any], *, prefix: str = "",
                       ignore: Sequence[str] = ()) -> list[str]:
    """``"key: checkpoint X vs Y"`` for every flattened setting that differs (``ignore``: keys that may)."""
    saved_flat, requested_flat = flatten_config(saved, prefix), flatten_config(requested, prefix)
    return [
        f"{key}: checkpoint {saved_flat.get(key, '<absent>')!r} vs {requested_flat.get(key, '<absent>')!r}"
        for key in sorted(set(saved_flat) | set(requested_flat))
        if key not in ignore and saved_flat.get(key, "<absent>") != requested_flat.get(key, "<absent>")
    ]


def check_resume_config(saved: dict[str, Any], requested: dict[str, Any], *, checkpoint: Path, source: str) -> None:
    """Raises ValueError naming the checkpoint, the config source and every differing setting."""
    differences = config_differences(saved, requested, ignore=RESUMABLE_CHANGES)
    if differences:
        raise ValueError(f"cannot resume {checkpoint} with a different config ({source}): " + "; ".join(differences))


def with_overrides(config: ReferenceTrainConfig, **overrides: Any) -> ReferenceTrainConfig:
    """``config`` with dotted-key overrides (``{"env.num_envs": 4}``); None values are skipped."""
    data = config_to_dict(config)
    for dotted, value in overrides.items():
        if value is None:
            continue
        *sections, name = dotted.split(".")
        node = data
        for section in sections:
            node = node[section]
        if name not in node:
            raise KeyError(f"override {dotted!r}: no such config key")
        node[name] = value
    return config_from_dict(data, ReferenceTrainConfig, source="command-line overrides")


# ------------------------------------------------------------------------------------------ training


@dataclass
class Counters:
    """Progress counters saved with checkpoints."""

    iterations: int = 0
    env_steps: int = 0
    network_updates: int = 0
    wall_time: float = 0.0  # s spent training, summed over resumed runs
    # Where the iteration-indexed schedules stand at this run's iteration 0: the warm-start source's schedule
    # iteration under ``continue_schedules``, else 0 (they start with the run).
    schedule_offset: int = 0

    def schedule_iteration(self, iteration: int | None = None) -> int:
        """The schedules' iteration at this run's PPO iteration ``iteration`` (default: the current one)."""
        return self.schedule_offset + (self.iterations if iteration is None else iteration)


@dataclass
class TrainSummary:
    """What :func:`train` did."""

    counters: Counters
    checkpoint: Path | None
    interrupted: bool
    seconds_per_iteration: float
    env_steps_per_second: float
    collection_fraction: float  # share of iteration time spent collecting


def make_train_env(config: ReferenceTrainConfig) -> EnvBase:
    """The stage-1 env of ``config`` with episode return and length counters."""
    env = make_locomotion_env(
        config.env.num_envs,
        terrain=config.env.terrain,
        physics=config.env.physics,
        config=dataclasses.replace(config.task.locomotion_config(config.env.episode_length),
                                   arm_ik_observation=config.loss.arm_imitation.enabled,
                                   height_scan=HEIGHT_SCAN_INPUT in config.model.critic_privileged_inputs),
        seed=config.seed,
        render_meshes=False,  # never rendered; same dynamics (tests/test_robot.py), 16 instead of 85 MB per env
        acc_refresh=config.env.acc_refresh,
        parallel=config.env.num_workers > 1,
        num_workers=config.env.num_workers if config.env.num_workers > 1 else None,
        device=config.device,
    )
    env.append_transform(Compose(StepCounter(), RewardSum()))
    if config.loss.advantage_mixing.enabled:
        env.append_transform(objective_reward_split(config))
    return env


#: The objectives of advantage mixing, in the critic's and the advantage's column order.
MIXING_OBJECTIVES: tuple[str, str] = ("locomotion", "arm")
#: Where :func:`objective_reward_split` writes the per-objective rewards ([..., 2], ``MIXING_OBJECTIVES``).
OBJECTIVE_REWARD_KEY = "objective_reward"
#: The action dimensions of each objective's group: the legs; the arm and the gripper.
MIXING_ACTION_GROUPS: tuple[tuple[int, ...], tuple[int, ...]] = (
    tuple(range(robot_layout.NUM_LEG_JOINTS)), tuple(range(robot_layout.NUM_LEG_JOINTS, robot_layout.NUM_ACTIONS)))


def objective_reward_split(config: ReferenceTrainConfig) -> RewardSplit:
    """The env's weighted reward terms in two columns, the arm's terms and the rest, with the task's own weights.

    Both columns are explicit sums (the task's reward is dt * sum_i w_i term_i), so they add up to the reward
    before ``only_positive_rewards`` clips it: the mixing loss reads only the columns. The arm's share of the
    joint regularizers (action rate, torque, joint velocity) stays in the locomotion column, which holds
    every term but the ``arm_terms``.
    """
    weights = config.task.locomotion_config(config.env.episode_length).reward_weights
    arm_terms = config.loss.advantage_mixing.arm_terms
    unweighted = [name for name in arm_terms if weights[name] == 0]
    if unweighted:
        raise ValueError(f"loss.advantage_mixing.arm_terms {unweighted} have reward weight 0: the arm objective "
                         f"would be all zeros")
    columns = {"locomotion": [name for name, weight in weights.items() if weight != 0 and name not in arm_terms],
               "arm": list(arm_terms)}
    return RewardSplit({objective: {("reward_terms", name): weights[name] * pamp_physics.CONTROL_TIMESTEP
                                    for name in columns[objective]} for objective in MIXING_OBJECTIVES},
                       out_key=OBJECTIVE_REWARD_KEY)


def check_privileged_inputs(env: EnvBase, model: ModelConfig) -> None:
    """Raises ValueError unless ``env`` reports every privileged critic input of ``model`` with its size, and the
    velocity estimator's target when ``model`` has one."""
    spec = env.observation_spec
    wanted = [("model.critic_privileged_inputs", name) for name in model.critic_privileged_inputs]
    if model.estimates_velocity:
        wanted.append(("model.velocity_estimator_hidden_sizes (its target)", VELOCITY_ESTIMATE_TARGET))
    for setting, name in wanted:
        key = privileged_input_key(name)
        if key not in spec.keys(include_nested=True):
            raise ValueError(f"{setting}: the env reports no {name!r} entry")
        size = spec[key].shape[-1]
        if size != PRIVILEGED_CRITIC_INPUTS[name]:
            raise ValueError(f"{setting}: the env's {name!r} has {size} entries, "
                             f"expected {PRIVILEGED_CRITIC_INPUTS[name]}")


def value_size(config: ReferenceTrainConfig) -> int:
    """The critic's outputs: one value, or one per objective under advantage mixing."""
    return len(MIXING_OBJECTIVES) if config.loss.advantage_mixing.enabled else 1


def segment_seed(seed: int, iteration: int) -> int:
    """The env seed of the segment starting at ``iteration`` (a well-mixed function of both)."""
    return int(np.random.SeedSequence([seed, iteration]).generate_state(1)[0] >> 1)


def start_segment(env: EnvBase, collector: Collector, seed: int, iteration: int, curriculum: list[dict]) -> None:
    """Puts the envs into a state that depends only on ``(seed, iteration, curriculum)``.

    The first reset ends whatever episodes were running (in a resumed run: the ones the env
    started when it was built); the curriculum updates it triggers are overwritten with
    ``curriculum``. The env is then re-seeded and reset again: that reset follows a zero-step
    episode in an uninterrupted and in a resumed run alike, so both continue identically.
    (Whether ``env.set_seed`` resets the envs itself, as ``SerialEnv`` does, does not matter.)
    """
    collector.reset()
    load_curriculum_states(env, curriculum, source=f"segment at iteration {iteration}")
    env.set_seed(segment_seed(seed, iteration))
    collector.reset()


def batch_statistics(data: TensorDictBase) -> dict[str, float]:
    """Per-step means of every reward term, tracking metric and the terrain level; finished-episode stats."""
    nxt = data["next"]
    stats = {"train/reward": nxt["reward"].mean().item(), "train/terrain_level": nxt["terrain_level"].mean().item()}
    for group in ("reward_terms", "metrics"):
        for name, value in nxt[group].items():
            stats[f"train/{group}/{name}"] = value.mean().item()
    done = nxt["done"].squeeze(-1)
    stats["train/episodes_finished"] = float(done.sum().item())
    if done.any():
        stats["train/episode_return"] = nxt["episode_reward"][done].mean().item()
        stats["train/episode_length"] = nxt["step_count"][done].float().mean().item()
        stats["train/termination_rate"] = nxt["terminated"].squeeze(-1)[done].float().mean().item()
    return stats


def train(config: ReferenceTrainConfig, *, resume: str | Path | None = None, config_source: str = "config",
          init_from: str | Path | None = None, appended_input_scale: float = 0.0,
          continue_schedules: bool = False, keep_terrain_curriculum: bool = False) -> TrainSummary:
    """Runs (or resumes) PPO training; see the module docstring.

    ``init_from`` starts a new run from another run's actor, critic and normalizer (see
    :func:`load_initial_weights`); its optimizer, counters, terrain curriculum and RNG start afresh. When this
    config's observation appends inputs to the source's (the gait clock, a history), the actor's weights on them start
    at ``appended_input_scale`` times PyTorch's default initialization (0: the source's actions exactly;
    the critic's start at 0 either way; see :func:`extend_observation_inputs`). With ``continue_schedules``
    the config's iteration-indexed schedules (command curriculum, gait swing lift, arm IK share, advantage
    mixing's beta, the arm imitation weight) go on from the source's schedule iteration (its offset plus its
    iterations: the iteration it would have run next) instead of from 0; the
    run's own iteration and step counters, its terrain curriculum and its segment seeds still start at 0.
    With ``keep_terrain_curriculum`` the envs start at the source's terrain levels instead (its curriculum state,
    RNG included; same env count, terrain and tile mix), so that a warm start need not climb the curriculum again.
    """
    if init_from is not None and resume is not None:
        raise ValueError(f"init_from={str(init_from)!r} and resume={str(resume)!r}: a resumed run already "
                         f"has its weights; give one of them")
    if continue_schedules and init_from is None:
        raise ValueError("continue_schedules=True applies to a warm start only (give init_from; a resumed run "
                         "continues its schedules anyway)")
    if keep_terrain_curriculum and init_from is None:
        raise ValueError("keep_terrain_curriculum=True applies to a warm start only (give init_from; a resumed run "
                         "keeps its terrain curriculum anyway)")
    if not (isinstance(appended_input_scale, (int, float)) and 0 <= appended_input_scale < math.inf):
        raise ValueError(f"appended_input_scale={appended_input_scale!r} must be a finite number >= 0")
    if appended_input_scale and init_from is None:
        raise ValueError(f"appended_input_scale={appended_input_scale} applies to a warm start only (give init_from)")
    checkpoint = None
    if resume is not None:
        resume = Path(resume)
        checkpoint = load_checkpoint(resume)
        saved_config = with_legacy_defaults(checkpoint["meta"]["config"])
        check_resume_config(saved_config, config_to_dict(config), checkpoint=resume, source=config_source)
    # Checked before any env exists: a bad file fails fast and leaves no worker processes behind.
    initial = (load_initial_weights(init_from, config, appended_input_scale, continue_schedules=continue_schedules,
                                    keep_terrain_curriculum=keep_terrain_curriculum)
               if init_from is not None else None)
    previous_threads = torch.get_num_threads()
    if config.torch_num_threads:
        torch.set_num_threads(config.torch_num_threads)
    try:
        return _train(config, checkpoint, resume, config_source, initial)
    finally:
        torch.set_num_threads(previous_threads)


@dataclass(frozen=True)
class InitialWeights:
    """The weights a warm-started run begins with (:func:`load_initial_weights`) and where they came from."""

    state: dict[str, Any]  # "actor", "critic", "normalizer" state dicts
    action_low: list[float]
    action_high: list[float]
    provenance: dict[str, Any]  # recorded in the new run's checkpoints as meta.init_from
    reset_action_std: bool  # the new run's config sets another initial std: start from it, not the learned one
    observation_layout: ObservationLayout  # the source's; the new run's may append components (gait clock, history)
    appended_input_scale: float = 0.0  # the actor's initial weights on appended inputs (extend_observation_inputs)
    adds_privileged_inputs: bool = False  # the new run's critic reads privileged inputs after the source's (if any)
    adds_velocity_estimator: bool = False  # the new run's actor has a velocity estimator, the source's none
    schedule_offset: int = 0  # the new run's Counters.schedule_offset: the source's schedule iteration, or 0
    terrain_curriculum: list[dict[str, Any]] | None = None  # the source's curriculum states, to start from; or None


#: ``[model]`` settings a warm start may change: they set only the actor's initial exploration std,
#: which the new run then starts from (session 6: a learned std barely moves in runs of a few M steps,
#: so a walking policy's arm noise can only be lowered by resetting it).
EXPLORATION_STD_SETTINGS: tuple[str, ...] = ("model.init_action_std", "model.arm_init_std_factor")
#: The ``[model]`` setting a warm start may extend at its end (from none, or from the source's list): the critic's
#: privileged inputs (:func:`add_privileged_critic_inputs` widens the source's critic).
PRIVILEGED_INPUTS_SETTING = "model.critic_privileged_inputs"
#: The ``[model]`` setting a warm start may switch on (from ``[]``): the actor's velocity estimator
#: (:func:`add_velocity_estimator` gives the source's actor one, its estimate's weights at 0).
VELOCITY_ESTIMATOR_SETTING = "model.velocity_estimator_hidden_sizes"


#: The settings that decide what a terrain curriculum state means: equal in source and new run for
#: ``keep_terrain_curriculum`` (the env count and the grid are checked again when the state is loaded).
TERRAIN_CURRICULUM_SETTINGS: tuple[str, ...] = ("env.num_envs", "env.terrain", "task.terrain_proportions",
                                                "task.curriculum_falls_demote")


def load_initial_weights(path: str | Path, config: ReferenceTrainConfig, appended_input_scale: float = 0.0,
                         continue_schedules: bool = False, keep_terrain_curriculum: bool = False) -> InitialWeights:
    """The actor, critic and normalizer of a train_reference checkpoint, for a new run under ``config``.

    The checkpoint must come from this recipe, with the same ``[model]`` settings, and lie outside
    the new run's ``output_dir`` (whose checkpoints would overwrite it); else ValueError naming the
    file and the mismatch. The env's action box is compared once the env exists. Only the
    :data:`EXPLORATION_STD_SETTINGS` may differ (then the actor's std starts at the new config's
    initial value, every joint, instead of the source's learned one), :data:`PRIVILEGED_INPUTS_SETTING`
    may grow at its end (then the critic's input layer widens) and :data:`VELOCITY_ESTIMATOR_SETTING` may switch on
    (then the actor gets an estimator and reads its estimate). With ``continue_schedules`` the new run's
    schedules start at the source's schedule iteration (its own offset plus its iterations). With
    ``keep_terrain_curriculum`` the source's terrain curriculum comes along, if its
    :data:`TERRAIN_CURRICULUM_SETTINGS` equal this config's (else ValueError naming them).
    """
    path = Path(path)
    checkpoint = load_checkpoint(path)  # checks the format and the observation and action sizes
    source_layout = checkpoint_observation_layout(checkpoint["meta"], source=str(path))
    target_layout = config.task.locomotion_config(config.env.episode_length).observation_layout
    if target_layout.components[:len(source_layout.components)] != source_layout.components:
        raise ValueError(f"init_from {path}: its observation layout {list(source_layout.names)} is not the start of "
                         f"this config's {list(target_layout.names)} (a warm start can only append inputs)")
    meta = checkpoint["meta"]
    if meta.get("recipe") != "train_reference":
        raise ValueError(f"init_from {path}: written by recipe {meta.get('recipe')!r}, not 'train_reference'")
    output_dir = Path(config.output_dir).resolve()
    if output_dir in path.resolve().parents:
        raise ValueError(f"init_from {path} lies inside the new run's output_dir {config.output_dir!r}, whose "
                         f"checkpoints would overwrite it; give the new run another --output-dir")
    saved_model, requested_model = saved_model_config(meta), config_to_dict(config.model)
    saved_privileged = list(saved_model["critic_privileged_inputs"])
    requested_privileged = list(config.model.critic_privileged_inputs)
    adds_privileged = (len(requested_privileged) > len(saved_privileged)
                       and requested_privileged[:len(saved_privileged)] == saved_privileged)
    adds_estimator = not saved_model["velocity_estimator_hidden_sizes"] and config.model.estimates_velocity
    ignored = (*EXPLORATION_STD_SETTINGS, *((PRIVILEGED_INPUTS_SETTING,) if adds_privileged else ()),
               *((VELOCITY_ESTIMATOR_SETTING,) if adds_estimator else ()))
    differences = config_differences(saved_model, requested_model, prefix="model.", ignore=ignored)
    if differences:
        raise ValueError(f"init_from {path}: its networks were built with other [model] settings: " + "; ".join(differences)
                         + f" (a warm start may append entries to {PRIVILEGED_INPUTS_SETTING} and switch "
                           f"{VELOCITY_ESTIMATOR_SETTING} on, not change or remove them)")
    std_changes = config_differences(saved_model, requested_model, prefix="model.",
                                     ignore=(PRIVILEGED_INPUTS_SETTING, VELOCITY_ESTIMATOR_SETTING))
    provenance = {"path": repo_relative(path), "git_commit": meta.get("git_commit"), "iterations": meta["iterations"],
                  "env_steps": meta["env_steps"], "config_source": meta.get("config_source"),
                  "init_from": meta.get("init_from"), "action_std_reset": std_changes}
    appended = list(target_layout.names[len(source_layout.components):])
    if appended_input_scale and not appended:
        raise ValueError(f"appended_input_scale={appended_input_scale}: init_from {path} has this config's observation "
                         f"layout already ({target_layout.size} entries), no inputs are appended")
    if appended:
        provenance["observation_appended"] = appended
        provenance["appended_input_scale"] = float(appended_input_scale)
    if adds_privileged:
        if appended:
            raise ValueError(f"init_from {path}: a warm start either appends observation inputs ({appended}) or adds "
                             f"privileged critic inputs, not both at once")
        provenance["critic_privileged_inputs_added"] = requested_privileged[len(saved_privileged):]
    if adds_estimator:
        provenance["velocity_estimator_added"] = list(config.model.velocity_estimator_hidden_sizes)
    schedule_iteration = Counters(**checkpoint["counters"]).schedule_iteration()
    if continue_schedules:
        provenance["schedules_continued_from"] = schedule_iteration
    terrain_curriculum = None
    if keep_terrain_curriculum:
        saved, requested = with_legacy_defaults(meta["config"]), config_to_dict(config)
        changed = [f"{name}: checkpoint {_setting(saved, name)!r} vs {_setting(requested, name)!r}"
                   for name in TERRAIN_CURRICULUM_SETTINGS if _setting(saved, name) != _setting(requested, name)]
        if changed:
            raise ValueError(f"init_from {path}: its terrain curriculum was trained under other settings ("
                             + "; ".join(changed) + "); keep_terrain_curriculum needs them equal")
        terrain_curriculum = checkpoint["curriculum"]  # load_curriculum_states copies the states it loads
        provenance["terrain_curriculum_from"] = meta["iterations"]
    return InitialWeights({key: checkpoint[key] for key in ("actor", "critic", "normalizer")},
                          list(meta["action_low"]), list(meta["action_high"]), provenance, bool(std_changes),
                          source_layout, float(appended_input_scale), adds_privileged, adds_estimator,
                          schedule_offset=schedule_iteration if continue_schedules else 0,
                          terrain_curriculum=terrain_curriculum)


def _setting(config: Mapping[str, Any], dotted: str) -> Any:
    """``config["a"]["b"]`` for ``"a.b"``."""
    section, key = dotted.split(".")
    return config[section][key]


def _train(config: ReferenceTrainConfig, checkpoint: dict | None, resume: Path | None, config_source: str,
           initial: InitialWeights | None = None) -> TrainSummary:
    output_dir = Path(config.output_dir)
    checkpoint_dir = output_dir / "checkpoints"
    device = torch.device(config.device)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    env = make_train_env(config)
    observation_size = env.observation_spec["observation"].shape[-1]
    layout = config.task.locomotion_config(config.env.episode_length).observation_layout
    if observation_size != layout.size:
        raise ValueError(f"env observation has size {observation_size}, the config's stage-1 layout {layout.size}")
    check_privileged_inputs(env, config.model)
    action_spec = env.action_spec_unbatched.to(device)
    actor, critic, normalizer = make_ppo_models(config.model, observation_size, action_spec,
                                                value_size=value_size(config))
    actor, critic = actor.to(device), critic.to(device)

    loss_cfg = config.loss
    advantage, loss_module, optimizer = make_ppo_loss(config, actor, critic)
    frames_per_batch = config.frames_per_batch
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1, device=device,
                          storing_device=device, max_frames_per_traj=-1,
                          auto_register_policy_transforms=False)  # a feed-forward policy needs no InitTracker

    # Until the training loop's own try/finally takes over, a failing setup step (a mismatched
    # checkpoint or init_from file) must not leave the collector's worker processes behind.
    try:
        counters = Counters()
        # Where the weights of a warm-started run came from; a resumed run keeps its checkpoint's record.
        initialized_from = checkpoint["meta"].get("init_from") if checkpoint is not None else None
        if initial is not None:
            box = (action_spec.space.low.tolist(), action_spec.space.high.tolist())
            if (initial.action_low, initial.action_high) != box:
                raise ValueError(f"init_from {initial.provenance['path']}: action box low {initial.action_low}, high "
                                 f"{initial.action_high}; the env's: low {box[0]}, high {box[1]}")
            # The actor's new input weights from their own seeded generator: the global RNG stays as it was.
            generator = torch.Generator().manual_seed(config.seed)
            # A critic with privileged inputs reads them after the observation: the new columns go between.
            # (A warm start that appends observation inputs adds no privileged ones: load_initial_weights.)
            state = {"actor": extend_actor_observation_inputs(initial.state["actor"], initial.observation_layout, layout,
                                                              init_scale=initial.appended_input_scale,
                                                              generator=generator)}
            state.update({name: extend_observation_inputs(initial.state[name], initial.observation_layout, layout,
                                                          generator=generator,
                                                          trailing_inputs=config.model.privileged_input_size
                                                          if name == "critic" else 0)
                          for name in ("critic", "normalizer")})
            if initial.adds_privileged_inputs:
                state["critic"] = add_privileged_critic_inputs(state["critic"], critic.state_dict(), observation_size,
                                                               generator=generator)
            if initial.adds_velocity_estimator:
                state["actor"] = add_velocity_estimator(state["actor"], actor.state_dict(), observation_size)
            actor_state = state["actor"]
            if initial.reset_action_std:  # keep this config's freshly initialized std
                actor_state.update({name: value for name, value in actor.state_dict().items()
                                    if name.endswith(ACTION_STD_PARAMETER)})
            actor.load_state_dict(actor_state)
            try:  # a one-value source critic under advantage mixing widens to one value per objective
                critic.load_state_dict(widen_value_head(state["critic"], critic.state_dict()))
            except ValueError as err:
                raise ValueError(f"init_from {initial.provenance['path']}: {err}") from None
            normalizer.load_state_dict(state["normalizer"])
            collector.update_policy_weights_()
            initialized_from = initial.provenance
            counters.schedule_offset = initial.schedule_offset
        if checkpoint is not None:
            actor.load_state_dict(checkpoint["actor"])
            critic.load_state_dict(checkpoint["critic"])
            normalizer.load_state_dict(checkpoint["normalizer"])
            saved_groups, groups = len(checkpoint["optimizer"]["param_groups"]), len(optimizer.param_groups)
            if saved_groups != groups:  # only checkpoints of commit 244b8b9 (its estimator shared the policy's group)
                raise ValueError(f"cannot resume {resume}: its optimizer has {saved_groups} param group(s), this "
                                 f"config's {groups} (a velocity estimator has its own since session 23)")
            optimizer.load_state_dict(checkpoint["optimizer"])
            counters = Counters(**checkpoint["counters"])
            curriculum = checkpoint["curriculum"]
            load_curriculum_states(env, curriculum, source=str(resume))
            restore_rng_states(checkpoint["rng"])
            collector.update_policy_weights_()
        elif initial is not None and initial.terrain_curriculum is not None:
            curriculum = initial.terrain_curriculum
            load_curriculum_states(env, curriculum, source=f"init_from {initial.provenance['path']}")
        else:
            curriculum = curriculum_states(env)
        applied_commands: CommandConfig | None = None
        applied_swing_lift = config.task.swing_lift_at(0)  # what the envs were built with
        applied_arm_ik_share = config.task.arm_ik_share_at(0)

        def apply_curricula(run_iteration: int) -> None:
            # The command ranges and the gait clock's swing lift of the run's ``run_iteration``. Before every
            # collection and segment reset, so that a resumed run samples what the uninterrupted one did; only
            # changes reach the (worker processes') tasks.
            nonlocal applied_commands, applied_swing_lift, applied_arm_ik_share
            iteration = counters.schedule_iteration(run_iteration)
            commands = config.task.commands_at(iteration)
            if commands != applied_commands:
                call_with_tasks(env, set_command_config, commands)
                applied_commands = commands
            swing_lift = config.task.swing_lift_at(iteration)
            if swing_lift != applied_swing_lift:
                call_with_tasks(env, set_swing_lift, swing_lift)
                applied_swing_lift = swing_lift
            arm_ik_share = config.task.arm_ik_share_at(iteration)
            if arm_ik_share != applied_arm_ik_share:
                call_with_tasks(env, set_arm_ik_share, arm_ik_share)
                applied_arm_ik_share = arm_ik_share

        apply_curricula(counters.iterations)
        start_segment(env, collector, config.seed, counters.iterations, curriculum)
        if config.collector.overlap_update:
            if checkpoint is not None and "learner_rng" not in checkpoint:
                raise ValueError(f"{resume}: an overlap_update checkpoint without 'learner_rng' (truncated or edited?)")
            learner_rng = (checkpoint["learner_rng"] if checkpoint is not None
                           else torch.Generator().manual_seed(learner_seed(config.seed)).get_state())
        output_dir.mkdir(parents=True, exist_ok=True)
        (output_dir / "config.json").write_text(json.dumps(config_to_dict(config), indent=2))
        logger = make_logger(config.logger.backend, output_dir / "logs", config.logger.exp_name,
                             resume_step=counters.env_steps if resume is not None else None)
        # Last, so that nothing above can fail with the learner process running.
        if config.collector.overlap_update:
            learner = LearnerProcess(config, PPOModels(actor, critic, normalizer), optimizer, collector,
                                     observation_size, action_spec, learner_rng, advantage, loss_module)
        else:
            learner = InProcessLearner(config, advantage, loss_module, optimizer, normalizer, collector)
    except BaseException:
        collector.shutdown()
        raise

    commit = git_commit()
    meta_static = {
        "format": CHECKPOINT_FORMAT,
        "recipe": "train_reference",
        "config": config_to_dict(config),
        "config_source": config_source,
        "git_commit": commit,
        "observation_size": observation_size,
        "action_size": action_spec.shape[-1],
        "action_low": action_spec.space.low.tolist(),
        "action_high": action_spec.space.high.tolist(),
        "model": config_to_dict(config.model),
        "torch_version": str(torch.__version__),
        "init_from": initialized_from,
    }

    interval = config.checkpoint.interval_iterations

    def write_checkpoint(reason: str) -> Path:
        learner_rng = learner.synchronize()  # a learner process's weights and optimizer into this process's
        meta = {**meta_static, "reason": reason, "iterations": counters.iterations, "env_steps": counters.env_steps,
                "wall_time": counters.wall_time, "segment_boundary": counters.iterations % interval == 0,
                "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        state = {
            "meta": meta,
            "actor": actor.state_dict(),
            "critic": critic.state_dict(),
            "normalizer": normalizer.state_dict(),
            "optimizer": optimizer.state_dict(),
            "curriculum": curriculum_states(env),
            "counters": dataclasses.asdict(counters),
            "rng": rng_states(),
        }
        if learner_rng is not None:
            state["learner_rng"] = learner_rng
        path = save_checkpoint(checkpoint_dir / f"iteration_{counters.iterations:06d}.pt", state)
        save_checkpoint(checkpoint_dir / "latest.pt", state)
        return path

    total_iterations = config.total_iterations
    last_checkpoint: Path | None = resume  # stays the resumed file if no iteration is left to run
    timings: list[tuple[float, float]] = []
    progress = tqdm.tqdm(total=total_iterations, initial=counters.iterations, unit="iter",
                         disable=not config.logger.progress_bar, dynamic_ncols=True)
    shutdown = GracefulShutdown()
    try:
        with shutdown:
            iterator = iter(collector)
            collected: TensorDictBase | None = None  # the next iteration's batch, collected during this update
            collected_in = 0.0  # how long collecting it took
            while counters.iterations < total_iterations and shutdown.requested is None:
                collection_start = time.perf_counter()
                if collected is None:  # on-policy: a segment's first batch, or every batch without overlap
                    apply_curricula(counters.iterations)
                    collected = next(iterator)
                    collected_in = time.perf_counter() - collection_start
                data, collected = collected, None
                batch_collection_time = collected_in  # this batch's, wherever it was collected
                update_start = time.perf_counter()
                log = batch_statistics(data)
                learner.submit(data, counters.schedule_iteration())
                following = counters.iterations + 1
                overlap_start = time.perf_counter()
                if (learner.overlaps and following % interval and following < total_iterations
                        and shutdown.requested is None):
                    # During the update: the next batch, with the weights from before it (one version stale).
                    # Never across a segment boundary, where a resumed run starts from the updated weights.
                    apply_curricula(following)
                    collected = next(iterator)
                overlap_end = time.perf_counter()
                collected_in = overlap_end - overlap_start
                log.update(learner.result())
                counters.network_updates += loss_cfg.ppo_epochs * loss_cfg.num_minibatches
                end = time.perf_counter()
                # Of this iteration's wall time: collecting (this batch or, overlapped, the next) and the update
                # time nothing hid.
                collection_time = (update_start - collection_start) + (overlap_end - overlap_start)
                update_time = (end - collection_start) - collection_time
                timings.append((collection_time, update_time))
                batch_schedule_iteration = counters.schedule_iteration()
                counters.iterations += 1
                counters.env_steps += data.numel()
                counters.wall_time += end - collection_start
                log.update({
                    "time/collection_s": batch_collection_time,
                    "time/update_s": update_time,
                    "time/iteration_s": end - collection_start,
                    "throughput/env_steps_per_s": data.numel() / (end - collection_start),
                    "throughput/collection_steps_per_s": data.numel() / batch_collection_time,
                    "progress/iterations": counters.iterations,
                    "progress/schedule_iteration": batch_schedule_iteration,
                    "progress/command_curriculum": config.task.command_curriculum.progress(batch_schedule_iteration),
                    "progress/gait_swing_lift": config.task.swing_lift_at(batch_schedule_iteration),
                    "progress/arm_ik_share": config.task.arm_ik_share_at(batch_schedule_iteration),
                })
                for name, value in log.items():
                    logger.log_scalar(name, value, step=counters.env_steps)
                progress.update(1)
                progress.set_postfix(ret=f"{log.get('train/episode_return', float('nan')):.2f}",
                                     sps=f"{log['throughput/env_steps_per_s']:.0f}")
                at_boundary = counters.iterations % interval == 0
                if at_boundary or counters.iterations == total_iterations or shutdown.requested is not None:
                    reason = "interrupt" if shutdown.requested is not None else (
                        "final" if counters.iterations == total_iterations else "interval")
                    last_checkpoint = write_checkpoint(reason)
                if at_boundary and counters.iterations < total_iterations and shutdown.requested is None:
                    apply_curricula(counters.iterations)
                    start_segment(env, collector, config.seed, counters.iterations, curriculum_states(env))
    finally:
        progress.close()
        try:
            learner.close()
        finally:
            collector.shutdown()
    return TrainSummary(
        counters=counters,
        checkpoint=last_checkpoint,
        interrupted=shutdown.requested is not None,
        **_timing_summary(timings, frames_per_batch),
    )


def make_ppo_loss(config: ReferenceTrainConfig, actor: torch.nn.Module, critic: torch.nn.Module,
                  fused_adam: bool = False) -> tuple[GAE, ClipPPOLoss, torch.optim.Optimizer]:
    """GAE, ``ClipPPOLoss`` and Adam over ``actor`` and ``critic``, as ``config`` sets them.

    An actor with a velocity estimator has its estimator's parameters in a second param group, at
    ``[optim] velocity_estimator_lr`` and outside the adaptive schedule (``adaptive: False``): the schedule's lr
    follows the policy's KL, which would hold a regression at the policy's ~5e-5. (Once the actor reads the estimate,
    the estimator's steps move the actions too, and the KL that adapts the policy's lr counts that.) ``fused_adam``: torch's fused CPU Adam kernel (the same
    update in one kernel; benchmarks only, the recipe's checkpoints hold the default Adam's state).
    """
    loss_cfg = config.loss
    settings = dict(clip_epsilon=loss_cfg.clip_epsilon, entropy_coeff=loss_cfg.entropy_coeff,
                    critic_coeff=loss_cfg.critic_coeff, loss_critic_type=loss_cfg.loss_critic_type,
                    normalize_advantage=loss_cfg.normalize_advantage, clip_value=loss_cfg.clip_value)
    if loss_cfg.advantage_mixing.enabled:
        advantage = MultiObjectiveGAE(gamma=loss_cfg.gamma, lmbda=loss_cfg.gae_lambda, value_network=critic,
                                      average_gae=False)
        advantage.set_keys(reward=OBJECTIVE_REWARD_KEY)
        loss_module = RecipeAdvantageMixingPPOLoss(actor, critic, action_groups=MIXING_ACTION_GROUPS,
                                                   beta=loss_cfg.advantage_mixing.beta_at(0),
                                                   standardize=loss_cfg.advantage_mixing.standardize, **settings)
    else:
        advantage = GAE(gamma=loss_cfg.gamma, lmbda=loss_cfg.gae_lambda, value_network=critic, average_gae=False)
        loss_module = RecipeClipPPOLoss(actor, critic, **settings)
    parameters: list[Any] = list(loss_module.parameters())
    estimator = velocity_estimator(actor)
    if estimator is not None:
        policy_parameters, estimator_parameters = split_estimator_parameters(parameters, estimator)
        parameters = [{"params": policy_parameters},
                      {"params": estimator_parameters, "adaptive": False, "lr": config.optim.velocity_estimator_lr,
                       "name": "velocity_estimator"}]
    optimizer = torch.optim.Adam(parameters, lr=config.optim.lr, eps=config.optim.adam_eps, fused=fused_adam)
    return advantage, loss_module, optimizer


#: Where the env reports the arm's IK actions (``LocomotionConfig.arm_ik_observation``), the imitation loss's target.
ARM_IK_ACTION_KEY = ("commands", "arm_ik_action")


def make_arm_imitation_loss(config: ReferenceTrainConfig,
                            actor: ProbabilisticTensorDictSequential) -> ActionImitationLoss | None:
    """The arm imitation loss on ``actor`` (the one PPO trains) as ``[loss.arm_imitation]`` sets it; None when off."""
    if not config.loss.arm_imitation.enabled:
        return None
    loss = ActionImitationLoss(actor, action_dims=robot_layout.ARM_ACTUATORS, coeff=config.loss.arm_imitation.coeff_at(0))
    loss.set_keys(target_action=ARM_IK_ACTION_KEY)
    return loss


def make_velocity_estimation_loss(config: ReferenceTrainConfig,
                                  actor: ProbabilisticTensorDictSequential) -> StateEstimationLoss | None:
    """The regression loss of ``actor``'s velocity estimator (the actor PPO trains) at ``[loss]
    velocity_estimation_coeff``; None for an actor without one (``[model] velocity_estimator_hidden_sizes = []``)."""
    estimator = velocity_estimator(actor)
    if estimator is None:
        return None
    loss = StateEstimationLoss(estimator, coeff=config.loss.velocity_estimation_coeff)
    loss.set_keys(estimate=VELOCITY_ESTIMATE_KEY, target=privileged_input_key(VELOCITY_ESTIMATE_TARGET))
    return loss


def optimized_parameters(optimizer: torch.optim.Optimizer) -> list[torch.nn.Parameter]:
    """Every parameter ``optimizer`` updates (what the gradient norm is clipped over)."""
    return [parameter for group in optimizer.param_groups for parameter in group["params"]]


def imitation_target_keys(config: ReferenceTrainConfig) -> tuple[NestedKey, ...]:
    """The batch entries the arm imitation loss reads beyond the actor's inputs: its target, or none when off."""
    return (ARM_IK_ACTION_KEY,) if config.loss.arm_imitation.enabled else ()


def auxiliary_target_keys(config: ReferenceTrainConfig) -> tuple[NestedKey, ...]:
    """The batch entries the losses beside PPO read beyond the actor's inputs: the arm imitation's target and the
    velocity estimator's (the simulator's trunk velocity), each when its loss is on."""
    estimation = (privileged_input_key(VELOCITY_ESTIMATE_TARGET),) if config.model.estimates_velocity else ()
    return (*imitation_target_keys(config), *estimation)


def learner_inputs(data: TensorDictBase, advantage: GAE, loss_module: ClipPPOLoss,
                   extra_keys: Sequence[NestedKey] = ()) -> TensorDictBase:
    """The entries of a collected batch that GAE, ``ClipPPOLoss``, the KL and the normalizer update read, plus
    ``extra_keys`` (the targets of the losses beside PPO, :func:`auxiliary_target_keys`): what :class:`LearnerProcess` ships,
    ~10 of the ~95 entries the collector logs."""
    value_keys, adv, loss = loss_module.critic_network.in_keys, advantage.tensor_keys, loss_module.tensor_keys
    keys = {*loss_module.actor_network.in_keys, *value_keys, loss.action, loss.sample_log_prob, *DIST_PARAM_KEYS,
            *extra_keys,
            *(("next", key) for key in value_keys), ("next", adv.reward), ("next", adv.done), ("next", adv.terminated)}
    return data.select(*keys, strict=True)


def minibatch_source(data: TensorDictBase, loss_module: ClipPPOLoss,
                     imitation: ActionImitationLoss | None = None,
                     estimation: StateEstimationLoss | None = None) -> TensorDictBase:
    """The batch, flattened, with only the entries that ``loss_module``, ``imitation``, ``estimation`` and
    :func:`gaussian_kl` read once the advantage is in: minibatches then gather ~10 entries instead of the ~95 the
    collector logs (6 % of the update)."""
    keys = loss_module.tensor_keys
    extra = (keys.sample_group_log_prob,) if isinstance(loss_module, AdvantageMixingPPOLoss) else ()
    extra += () if imitation is None else (imitation.tensor_keys.target_action,)
    extra += () if estimation is None else (estimation.tensor_keys.target,)
    return data.select(*loss_module.actor_network.in_keys, *loss_module.critic_network.in_keys, keys.action,
                       keys.sample_log_prob, keys.advantage, keys.value_target, keys.value, *DIST_PARAM_KEYS,
                       *extra).reshape(-1)


def epoch_minibatches(flat: TensorDictBase, num_minibatches: int) -> Iterator[TensorDictBase]:
    """One epoch's minibatches: a fresh permutation of ``flat`` (torch RNG) in ``num_minibatches`` equal parts.

    (A replay buffer's ``SamplerWithoutReplacement`` draws its next permutation eagerly and keeps
    it across iterations: state a checkpoint would have to carry for an exact resume.)
    """
    if not 0 < num_minibatches <= flat.numel() or flat.numel() % num_minibatches:
        raise ValueError(f"a batch of {flat.numel()} steps does not split into {num_minibatches} equal minibatches")
    size = flat.numel() // num_minibatches
    for indices in torch.randperm(flat.numel(), device=flat.device).split(size):
        yield flat[indices]


def ppo_step(
    minibatch: TensorDictBase,
    loss_module: ClipPPOLoss,
    optimizer: torch.optim.Optimizer,
    parameters: Sequence[torch.nn.Parameter],
    config: ReferenceTrainConfig,
    loss_context: Callable[[], ContextManager] = contextlib.nullcontext,
    imitation: ActionImitationLoss | None = None,
    estimation: StateEstimationLoss | None = None,
) -> dict[str, float]:
    """One ClipPPOLoss step on ``minibatch`` (the adaptive lr set before the step); its losses, KL and gradient norm.

    ``loss_module``: :func:`make_ppo_loss`'s (it keeps the distribution the KL is read from).
    ``loss_context`` wraps the loss's forward pass (benchmarks/train_throughput.py measures autocast).
    ``imitation`` (at a weight above 0) adds its loss to PPO's, through the same actor.
    ``estimation`` (:func:`make_velocity_estimation_loss`'s) adds the velocity estimator's regression loss; the
    estimator's gradient is clipped on its own (``max_grad_norm`` each), so that its loss never shrinks PPO's step.
    """
    if not isinstance(loss_module, _KeepsCurrentDistribution):
        raise TypeError(f"ppo_step needs make_ppo_loss's loss module (it keeps the current distribution), got "
                        f"{type(loss_module).__name__}")
    stats: dict[str, float] = {}
    loss_module.current_distribution = None  # so that a forward pass that left none fails below, not a stale one
    with loss_context():
        losses = loss_module(minibatch)
    if config.optim.lr_schedule == "adaptive":
        # rsl_rl's order: the KL of the current policy (before this step) from the collecting one sets this step's lr.
        stats["optim/kl_gaussian"] = gaussian_kl_of(minibatch, loss_module.current_distribution)
        adapt_learning_rate(optimizer, stats["optim/kl_gaussian"], config.optim.desired_kl,
                            config.optim.adaptive_lr_bounds)
    stats["optim/lr"] = policy_learning_rate(optimizer)  # this step's
    total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
    if imitation is not None:
        imitated, total = _add_auxiliary_loss(imitation, minibatch, total, loss_context)
        stats["loss/loss_action_imitation"] = imitated["loss_action_imitation"].item()
        stats["train/arm_imitation_rmse"] = imitated["action_imitation_rmse"].item()
    if estimation is not None:
        estimated, total = _add_auxiliary_loss(estimation, minibatch, total, loss_context)
        stats["loss/loss_velocity_estimation"] = estimated["loss_state_estimation"].item()
        stats["train/velocity_estimate_rmse"] = estimated["state_estimation_rmse"].item()
        stats.update({f"train/velocity_estimate_mae/{axis}": value
                      for axis, value in zip("xyz", estimated["state_estimation_mae"].tolist())})
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    if estimation is None:
        grad_norm = torch.nn.utils.clip_grad_norm_(parameters, config.optim.max_grad_norm)
    else:
        policy_parameters, estimator_parameters = split_estimator_parameters(parameters, estimation)
        grad_norm = torch.nn.utils.clip_grad_norm_(policy_parameters, config.optim.max_grad_norm)
        stats["optim/velocity_estimator_grad_norm"] = torch.nn.utils.clip_grad_norm_(
            estimator_parameters, config.optim.max_grad_norm).item()
    optimizer.step()
    for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx", "clip_fraction",
                "explained_variance"):
        if key in losses.keys():
            value = losses[key].detach()
            if value.numel() == len(MIXING_OBJECTIVES) and isinstance(loss_module, AdvantageMixingPPOLoss):
                # The critic's per-objective explained variance.
                stats.update({f"loss/{key}/{name}": v.item() for name, v in zip(MIXING_OBJECTIVES, value)})
            else:
                stats[f"loss/{key}"] = value.item()
    stats["optim/grad_norm"] = grad_norm.item()
    return stats


def _add_auxiliary_loss(loss: WeightedAuxiliaryLoss, minibatch: TensorDictBase, total: torch.Tensor,
                        loss_context: Callable[[], ContextManager]) -> tuple[TensorDictBase, torch.Tensor]:
    """``loss``'s outputs on ``minibatch``, and ``total`` with its weighted loss added. At weight 0 (annealed out) the
    errors are still measured, without a graph: whether the policy keeps what the loss taught it on its own."""
    with loss_context(), torch.set_grad_enabled(loss.coeff > 0):
        out = loss(minibatch)
    if loss.coeff > 0:
        (name,) = [key for key in out.keys() if key.startswith("loss_")]
        total = total + out[name]
    return out, total


def split_estimator_parameters(parameters: Sequence[torch.nn.Parameter], estimator: torch.nn.Module
                               ) -> tuple[list[torch.nn.Parameter], list[torch.nn.Parameter]]:
    """``parameters`` (the PPO loss's or an optimizer's) split into the policy's and critic's, and those of
    ``estimator`` (the velocity estimator, or its loss, which holds the same); a ValueError if ``parameters`` misses
    any of the estimator's."""
    estimator_ids = {id(parameter) for parameter in estimator.parameters()}
    split = ([p for p in parameters if id(p) not in estimator_ids], [p for p in parameters if id(p) in estimator_ids])
    if len(split[1]) != len(estimator_ids):
        raise ValueError(f"{len(split[1])} of the velocity estimator's {len(estimator_ids)} parameters are among the "
                         f"ones given; all of them must be")
    return split


def add_behaviour_group_log_prob(data: TensorDictBase, loss_module: ClipPPOLoss) -> None:
    """Under advantage mixing: the collecting policy's per-group log-probabilities, from the batch's ``loc``
    and ``scale``, before anything replaces those (the overlapped learner's adaptive lr does)."""
    if isinstance(loss_module, AdvantageMixingPPOLoss):
        key = loss_module.tensor_keys.sample_group_log_prob
        if key not in data.keys():
            data.set(key, loss_module.behaviour_group_log_prob(data))


def ppo_update(
    data: TensorDictBase,
    advantage: GAE,
    loss_module: ClipPPOLoss,
    optimizer: torch.optim.Optimizer,
    parameters: Sequence[torch.nn.Parameter],
    config: ReferenceTrainConfig,
    iteration: int | None = None,
    imitation: ActionImitationLoss | None = None,
    estimation: StateEstimationLoss | None = None,
) -> dict[str, float]:
    """GAE once on the batch, then ``ppo_epochs`` passes of ``num_minibatches`` :func:`ppo_step`; mean statistics.

    ``iteration`` (the schedule iteration the batch was collected in: the PPO iteration, plus the offset of a
    warm start with continued schedules) sets advantage mixing's beta and the arm
    imitation loss's weight; only those need it. ``imitation``: :func:`make_arm_imitation_loss`'s, or None;
    ``estimation``: :func:`make_velocity_estimation_loss`'s, or None.
    """
    mixing = isinstance(loss_module, AdvantageMixingPPOLoss)
    if (mixing or imitation is not None) and iteration is None:
        raise ValueError("ppo_update under advantage mixing or arm imitation needs the batch's iteration "
                         "(it sets beta and the imitation weight)")
    if mixing:
        loss_module.set_beta(config.loss.advantage_mixing.beta_at(iteration))
        add_behaviour_group_log_prob(data, loss_module)
    if imitation is not None:
        imitation.set_coeff(config.loss.arm_imitation.coeff_at(iteration))
    with torch.no_grad():
        advantage(data)
    flat = minibatch_source(data, loss_module, imitation, estimation)
    records: dict[str, list[float]] = {}
    for _ in range(config.loss.ppo_epochs):
        for minibatch in epoch_minibatches(flat, config.loss.num_minibatches):
            for key, value in ppo_step(minibatch, loss_module, optimizer, parameters, config,
                                       imitation=imitation, estimation=estimation).items():
                records.setdefault(key, []).append(value)
    stats = {key: float(np.mean(values)) for key, values in records.items()}
    # The adaptive schedule moves the lr within an update: from ~0 the KL to the collecting policy grows step by
    # step, so the lr rises 1.5x per minibatch until the KL reaches the target band, then falls back. The update's
    # mean lr is what it ran with; its last is where the next update starts (all that was logged before session 14).
    stats["optim/lr_max"] = float(np.max(records["optim/lr"]))
    stats["optim/lr_end"] = policy_learning_rate(optimizer)
    # How far the policy now is from the batch's recorded one, over the whole batch: this update's move, except under
    # overlap_update with a fixed lr, where the batch keeps the collecting policy (one version older). optim/kl_gaussian
    # averages the KL before each step, which starts at 0 on every update.
    stats["optim/kl_update"] = gaussian_kl(flat, loss_module.actor_network)
    stats["train/advantage_std"] = data["advantage"].std().item()
    if imitation is not None:
        stats["loss/arm_imitation_coeff"] = imitation.coeff
    if mixing:
        stats["loss/advantage_mixing_beta"] = loss_module.beta
        for column, name in enumerate(MIXING_OBJECTIVES):
            stats[f"train/advantage_std/{name}"] = data["advantage"][..., column].std().item()
            stats[f"train/objective_reward/{name}"] = data["next", OBJECTIVE_REWARD_KEY][..., column].mean().item()
    return stats


# ------------------------------------------------------------------------------------------ learners


class InProcessLearner:
    """The PPO update in the training process, after the batch's collection (the on-policy loop)."""

    overlaps = False

    def __init__(self, config: ReferenceTrainConfig, advantage: GAE, loss_module: ClipPPOLoss,
                 optimizer: torch.optim.Optimizer, normalizer: torch.nn.Module, collector: Collector) -> None:
        """Updates these modules in place; the collector's policy is the updated actor itself."""
        self._config, self._advantage, self._loss_module, self._optimizer = config, advantage, loss_module, optimizer
        self._normalizer, self._collector = normalizer, collector
        self._imitation = make_arm_imitation_loss(config, loss_module.actor_network)
        self._estimation = make_velocity_estimation_loss(config, loss_module.actor_network)
        self._parameters = optimized_parameters(optimizer)
        self._data: TensorDictBase | None = None
        self._iteration: int | None = None

    def submit(self, data: TensorDictBase, iteration: int | None = None) -> None:
        """Queues the update on ``data``, collected in PPO iteration ``iteration``; :meth:`result` runs it."""
        self._data, self._iteration = data, iteration

    def result(self) -> dict[str, float]:
        """Runs the queued update (GAE, PPO epochs, then the normalizer absorbs the batch); its statistics."""
        data, self._data = self._data, None
        stats = ppo_update(data, self._advantage, self._loss_module, self._optimizer, self._parameters, self._config,
                           self._iteration, self._imitation, self._estimation)
        update_input_normalizers(self._normalizer, self._loss_module.critic_network, data)
        self._collector.update_policy_weights_()
        return stats

    def synchronize(self) -> torch.Tensor | None:
        """Nothing to fetch: the training process holds the learning state (no separate learner RNG)."""
        return None

    def close(self) -> None:
        """Nothing to release."""


def learner_seed(seed: int) -> int:
    """The torch seed of a :class:`LearnerProcess` starting a run of ``seed`` (another stream than collection's)."""
    return int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])


class LearnerProcess:
    """The PPO update in a worker process, so that the training process collects the next batch meanwhile.

    The worker builds the same models, ``ClipPPOLoss`` and Adam from the config and receives the training
    process's state once; after each update it sends back the statistics and the actor's weights (normalizer
    included), which the collector's actor then takes. :meth:`synchronize` copies the whole learning state
    back (for checkpoints). Its own torch RNG (minibatch permutations, the entropy estimate) keeps the
    collection's draws, and so the run, independent of timing. Under the adaptive learning rate the KL that
    sets it is measured from the policy before the update, not from the one-version-older collecting policy.
    """

    overlaps = True

    def __init__(self, config: ReferenceTrainConfig, models: PPOModels, optimizer: torch.optim.Optimizer,
                 collector: Collector, observation_size: int, action_spec: Bounded, rng: torch.Tensor,
                 advantage: GAE, loss_module: ClipPPOLoss) -> None:
        """Starts the worker and loads ``models`` and ``optimizer`` (the training process's) and ``rng`` into it.

        ``advantage`` and ``loss_module`` (the training process's) name what the update reads from a batch
        (:func:`learner_inputs`): that travels through one shared-memory buffer, which the worker copies
        before updating.
        """
        self._models, self._optimizer, self._collector = models, optimizer, collector
        self._advantage, self._loss_module = advantage, loss_module
        self._extra_keys = auxiliary_target_keys(config)
        self._buffer: TensorDictBase | None = None
        context = torch.multiprocessing.get_context("spawn")  # forking a process with MuJoCo and torch threads is unsafe
        self._connection, child = context.Pipe()
        self._process = context.Process(
            target=_learner_worker, name="ppo-learner", daemon=True,
            args=(child, config, observation_size, action_spec.space.low.tolist(), action_spec.space.high.tolist()),
        )
        self._process.start()
        child.close()
        self._pending = False
        try:
            self._call("load", {"actor": models.actor.state_dict(), "critic": models.critic.state_dict(),
                                "normalizer": models.normalizer.state_dict(), "optimizer": optimizer.state_dict(),
                                "rng": rng})
        except BaseException:
            self.close()
            raise

    def _call(self, command: str, payload: Any = None) -> Any:
        if self._pending:
            raise RuntimeError(f"{command!r} while an update is running: call result() first")
        self._send(command, payload)
        return self._receive(command)

    def _send(self, command: str, payload: Any = None) -> None:
        try:
            self._connection.send((command, payload))
        except OSError:
            raise RuntimeError(f"the PPO learner process died (exit code {self._process.exitcode}) before "
                               f"{command!r}") from None

    def _receive(self, command: str) -> Any:
        try:
            reply, payload = self._connection.recv()
        except (EOFError, OSError):
            raise RuntimeError(f"the PPO learner process died (exit code {self._process.exitcode}) during "
                               f"{command!r}") from None
        if reply == "error":
            raise RuntimeError(f"the PPO learner process failed during {command!r}:\n{payload}")
        if reply != command:
            raise RuntimeError(f"the PPO learner process answered {reply!r} to {command!r}")
        return payload

    @property
    def pid(self) -> int:
        """The worker's process id."""
        return self._process.pid

    def submit(self, data: TensorDictBase, iteration: int | None = None) -> None:
        """Starts the update on ``data`` (collected in PPO iteration ``iteration``) in the worker; returns at once."""
        if self._pending:
            raise RuntimeError("submit() while an update is running: call result() first")
        inputs = learner_inputs(data, self._advantage, self._loss_module, self._extra_keys)
        if self._buffer is None:
            self._buffer = inputs.clone().share_memory_()
            self._call("buffer", self._buffer)
        else:  # the worker has copied the previous batch out of the buffer (its update finished)
            self._buffer.update_(inputs)
        self._send("update", iteration)
        self._pending = True

    def result(self) -> dict[str, float]:
        """Waits for the submitted update; the collector's actor takes the new weights."""
        if not self._pending:
            raise RuntimeError("result() without a submitted update")
        self._pending = False
        stats, actor_state = self._receive("update")
        self._models.actor.load_state_dict(actor_state)
        self._collector.update_policy_weights_()
        return stats

    def synchronize(self) -> torch.Tensor:
        """Copies the worker's actor, critic, normalizer and optimizer into the training process's; its torch RNG state."""
        state = self._call("state")
        self._models.actor.load_state_dict(state["actor"])
        self._models.critic.load_state_dict(state["critic"])
        self._models.normalizer.load_state_dict(state["normalizer"])
        # Adam's load_state_dict keeps tensors it receives, which map the worker's memory: copy them.
        self._optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        return state["rng"]

    def close(self) -> None:
        """Stops the worker (waiting for an update still running); kills it if it does not stop."""
        try:
            if self._process.is_alive():
                with contextlib.suppress(OSError, EOFError, RuntimeError):  # a worker that failed has closed its end
                    if self._pending:
                        self._pending = False
                        self._receive("update")
                    self._call("close")
        finally:
            self._process.join(timeout=30)
            if self._process.is_alive():
                self._process.kill()
                self._process.join()
            self._connection.close()


def overlapped_update_batch(data: TensorDictBase, actor: ProbabilisticTensorDictSequential, loss_module: ClipPPOLoss,
                            config: ReferenceTrainConfig) -> TensorDictBase:
    """A batch collected one policy version behind, ready for :func:`ppo_update` in the learner process (in place).

    Under advantage mixing the collecting policy's per-group log-probabilities come first, from the batch's
    ``loc`` and ``scale``. Then, under the adaptive learning rate, those are replaced by the current policy's:
    the schedule measures this update's own step from the policy before it (the importance ratio keeps the
    collecting policy's log-probabilities).
    """
    add_behaviour_group_log_prob(data, loss_module)
    if config.optim.lr_schedule == "adaptive":
        with torch.no_grad():
            data.update(actor.get_dist_params(data.select(*actor.in_keys).clone()).select(*DIST_PARAM_KEYS))
    return data


def _learner_worker(connection: Any, config: ReferenceTrainConfig, observation_size: int,
                    action_low: list[float], action_high: list[float]) -> None:
    """:class:`LearnerProcess`'s worker: answers ``load``, ``buffer``, ``update``, ``state`` and ``close`` requests."""
    # Ctrl-C reaches the whole process group: the training process stops the learner itself (SIGTERM,
    # which multiprocessing sends at exit, still ends it).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    command = "start"
    try:
        if config.torch_num_threads:
            torch.set_num_threads(config.torch_num_threads)
        device = torch.device(config.device)
        models = make_ppo_models(config.model, observation_size, bounded_action_spec(action_low, action_high).to(device),
                                 value_size=value_size(config))
        actor, critic = models.actor.to(device), models.critic.to(device)
        advantage, loss_module, optimizer = make_ppo_loss(config, actor, critic)
        imitation = make_arm_imitation_loss(config, actor)
        estimation = make_velocity_estimation_loss(config, actor)
        parameters = optimized_parameters(optimizer)
        buffer: TensorDictBase | None = None
        while True:
            command, payload = connection.recv()
            if command == "load":
                actor.load_state_dict(payload["actor"])
                critic.load_state_dict(payload["critic"])
                models.normalizer.load_state_dict(payload["normalizer"])
                optimizer.load_state_dict(payload["optimizer"])
                torch.set_rng_state(payload["rng"])
                connection.send(("load", None))
            elif command == "buffer":
                buffer = payload
                connection.send(("buffer", None))
            elif command == "update":
                start = time.perf_counter()
                data = overlapped_update_batch(buffer.clone(), actor, loss_module, config)  # the buffer refills meanwhile
                stats = ppo_update(data, advantage, loss_module, optimizer, parameters, config, payload, imitation,
                                   estimation)
                update_input_normalizers(models.normalizer, critic, data)
                stats["time/learner_update_s"] = time.perf_counter() - start
                connection.send(("update", (stats, actor.state_dict())))
            elif command == "state":
                connection.send(("state", {"actor": actor.state_dict(), "critic": critic.state_dict(),
                                           "normalizer": models.normalizer.state_dict(),
                                           "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state()}))
            elif command == "close":
                connection.send(("close", None))
                return
            else:
                raise ValueError(f"unknown learner command {command!r}")
    except Exception:  # report to the training process, which raises it
        with contextlib.suppress(BrokenPipeError, OSError):
            connection.send(("error", f"{command}: {traceback.format_exc()}"))


def _timing_summary(timings: list[tuple[float, float]], frames_per_batch: int) -> dict[str, float]:
    if not timings:
        return {"seconds_per_iteration": float("nan"), "env_steps_per_second": float("nan"),
                "collection_fraction": float("nan")}
    collection, update = np.asarray(timings).T
    per_iteration = float((collection + update).mean())
    return {
        "seconds_per_iteration": per_iteration,
        "env_steps_per_second": frames_per_batch / per_iteration,
        "collection_fraction": float(collection.sum() / (collection + update).sum()),
    }


# ---------------------------------------------------------------------------------------------- CLI


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line options."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--config", type=Path, default=None,
                        help=f"TOML config (default: {DEFAULT_CONFIG.name}, or the checkpoint's config with --resume)")
    parser.add_argument("--resume", type=Path, default=None, help="checkpoint to continue from")
    parser.add_argument("--init-from", type=Path, default=None,
                        help="start a new run from this checkpoint's actor, critic and normalizer (same [model] "
                             "settings but the initial std, which then resets the actor's std; fresh optimizer, "
                             "counters and terrain curriculum (unless --keep-terrain-curriculum); the schedules "
                             "restart unless --continue-schedules)")
    parser.add_argument("--appended-input-scale", type=float, default=0.0,
                        help="with --init-from onto a layout with more inputs (gait clock, history): the actor's initial "
                             "weights on them, as a multiple of PyTorch's default init (default 0: the source's "
                             "actions exactly)")
    parser.add_argument("--continue-schedules", action="store_true",
                        help="with --init-from: the config's iteration-indexed schedules (command curriculum, swing "
                             "lift, arm IK share, advantage-mixing beta, arm imitation weight) go on from the source "
                             "checkpoint's iteration instead of restarting at 0")
    parser.add_argument("--keep-terrain-curriculum", action="store_true",
                        help="with --init-from: the envs start at the source checkpoint's terrain curriculum levels "
                             "(same env count, terrain and tile mix) instead of climbing it again from level 0")
    parser.add_argument("--total-frames", type=lambda s: int(float(s)), default=None, help="override collector.total_frames")
    parser.add_argument("--num-envs", type=int, default=None, help="override env.num_envs")
    parser.add_argument("--num-workers", type=int, default=None,
                        help="override env.num_workers (a resumed run may change it: rollouts are bit-identical)")
    parser.add_argument("--device", default=None, help="override device")
    parser.add_argument("--output-dir", default=None, help="override output_dir")
    return parser.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> tuple[ReferenceTrainConfig, str]:
    """The config the options describe, and where it came from (for error messages and the checkpoint)."""
    if args.config is not None:
        config, source = load_config(args.config, ReferenceTrainConfig), repo_relative(args.config)
    elif args.resume is not None:
        saved = with_legacy_defaults(load_checkpoint(args.resume)["meta"]["config"])
        config, source = config_from_dict(saved, ReferenceTrainConfig, source=f"{args.resume} (meta.config)"), repo_relative(args.resume)
    else:
        config, source = load_config(DEFAULT_CONFIG, ReferenceTrainConfig), repo_relative(DEFAULT_CONFIG)
    overrides = {"collector.total_frames": args.total_frames, "env.num_envs": args.num_envs,
                 "env.num_workers": args.num_workers, "device": args.device, "output_dir": args.output_dir}
    return with_overrides(config, **overrides), source


def main(argv: Sequence[str] | None = None) -> TrainSummary:
    """Entry point: parses options, trains, prints a summary."""
    args = parse_args(argv)
    config, source = config_from_args(args)
    summary = train(config, resume=args.resume, config_source=source, init_from=args.init_from,
                    appended_input_scale=args.appended_input_scale, continue_schedules=args.continue_schedules,
                    keep_terrain_curriculum=args.keep_terrain_curriculum)
    status = "interrupted" if summary.interrupted else "done"
    print(f"{status}: {summary.counters.iterations} iterations, {summary.counters.env_steps} env steps, "
          f"{summary.seconds_per_iteration:.2f} s/iteration, {summary.env_steps_per_second:.0f} env steps/s "
          f"({100 * summary.collection_fraction:.0f} % collecting); checkpoint {summary.checkpoint}")
    return summary


if __name__ == "__main__":
    main()

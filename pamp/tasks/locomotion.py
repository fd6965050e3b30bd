"""Stage-1 MDP: randomized-terrain locomotion with base-velocity, heading and end-effector commands.

The paper's section "Robust Locomotion Policy for Motion Prior Generation": the 77-d observation
of :mod:`pamp.tasks.observation_layout`, the command table of :mod:`pamp.tasks.commands`, the
domain randomization of :mod:`pamp.tasks.randomization`, the terrain of :mod:`pamp.arenas`, and
the stage-1 reward below (every term reported separately under ``reward_terms/NAME``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import mujoco
import numpy as np
from dm_control import mjcf

from pamp import physics as pamp_physics
from pamp.arenas import FLAT, TerrainArena, TerrainConfig, TerrainCurriculum
from pamp.robots import LeggedManipulator, layout
from pamp.robots.legged_manipulator import RobotStateBatch, RobotStateGather
from pamp.tasks import rewards
from pamp.tasks.base import (SPAWN_HEIGHT, BatchedStepOutput, ContactPairs, ContactQuestions, RobotTask,
                             set_ground_collision, stack_rows)
from pamp.tasks.commands import CommandConfig, LocomotionCommand, heading_yaw_rate, planar_speed, sample_command
from pamp.tasks.geometry import quat_distance, wrap_angle, yaw_from_rotation
from pamp.tasks.observation_layout import (HISTORY_COMPONENT_NAME, HISTORY_STEP_SIZE, LOCOMOTION_OBSERVATION,
                                           ObservationLayout, check_history_steps, history_source_indices,
                                           history_steps, locomotion_observation)
from pamp.tasks.randomization import DomainRandomizer, RandomizationConfig
from pamp.tasks.validation import check_unit_share

#: Stage-1 reward weights. Tracking, action-rate, torque, joint-acceleration, joint-velocity,
#: joint-limit, hip, flat-orientation, stand-still and termination weights are the paper's
#: commented-out full reward (eq:full_reward). The paper gives no weights for the stage-1-only terms;
#: ours are set so each is a few percent of the tracking reward at typical values:
#: mechanical power (~60 W when trotting -> -1.2e-3 per unit weight -2e-5 ... see README table),
#: base height (+5, like flat orientation, its sibling posture term), thigh/calf posture (-1.0,
#: half the hip weight: the deadband already leaves the nominal gait free), foot contact force
#: (-0.01 per N above 100 N, legged_gym's feet_contact_forces scale).
LOCOMOTION_REWARD_WEIGHTS: dict[str, float] = {
    "track_lin_vel": 65.0,
    "track_yaw_rate": 7.5,
    "track_heading": 6.0,
    "track_ee_pos": 20.0,
    "track_ee_ori": 10.0,
    "action_rate": -0.35,
    "torque": -5.0e-6,
    "joint_acc": -1.0e-5,
    "joint_vel": -5.0e-5,
    "mechanical_power": -2.0e-5,
    "joint_limit": -0.025,
    "hip_deviation": -2.0,
    "flat_orientation": 5.0,
    "base_height": 5.0,
    "thigh_posture": -1.0,
    "calf_posture": -1.0,
    "foot_contact_force": -0.01,
    "stand_still": -0.4,
    "termination": -1.0,
    # Gait timing (not in the paper, whose gait shaping has no contact-timing term): off by default, so
    # that the shipped configs keep their MDP; config_reference_trot_warm.toml and
    # config_reference_trot_stance_warm.toml weight them.
    "feet_air_time": 0.0,
    "diagonal_contact_mismatch": 0.0,
    "trot_stance": 0.0,
    # The gait clock's contact schedule (LocomotionConfig.gait_clock; 0 without a clock).
    "gait_schedule": 0.0,
    # Swing-foot clearance (not in the paper): off by default; config_reference_swing_height.toml weights it.
    "swing_height_shortfall": 0.0,
    # A hip, thigh or calf on the ground (not in the paper): off by default; config_reference_leg_contact.toml
    # weights it.
    "leg_ground_contact": 0.0,
    # Forward speed above the command (not in the paper): off by default;
    # config_reference_rough_lenient_speed_512envs_96steps_k16_estimator_overshoot.toml weights it.
    "lin_vel_overshoot": 0.0,
}

#: Names of the per-step evaluation metrics (the paper's Table of baseline comparisons).
TRACKING_METRICS: tuple[str, ...] = ("lin_vel_error", "ang_vel_error", "heading_error", "ee_pos_error", "ee_ori_error")


@dataclass(frozen=True)
class TerminationConfig:
    """When an episode ends early."""

    min_base_height: float = 0.15  # m above the terrain under the trunk
    max_tilt: float = 1.0  # rad between the trunk's z axis and the vertical (57 deg)

    def __post_init__(self) -> None:
        if self.min_base_height <= 0 or not 0 < self.max_tilt < np.pi:
            raise ValueError(f"termination thresholds invalid: {self}")


@dataclass(frozen=True)
class GaitClockConfig:
    """A trot clock: its phase is observed (sine, cosine) and sets each foot's scheduled contact.

    Not in the paper (whose reference gait emerges from its rewards). Our warm-started policies kept a
    pace through every contact-timing term without a clock (docs/stage1_training_notes.md, sessions
    9-10); a clock in the observation with a contact schedule in the reward (Walk These Ways, Margolis &
    Agrawal 2022) tells the policy which feet to put down when.
    """

    frequency: float = 2.0  # Hz; the shipped pace steps at ~2 Hz (swings just under 0.25 s)
    duty_factor: float = 0.5  # share of a cycle each foot stands
    #: Training scaffold: rad of extra calf flexion added to the PD target of each foot the schedule swings
    #: (times how much it swings: 1 - scheduled contact, from the previous step), so that the feet lift in
    #: the trot's order before the policy does it itself; an open-loop trajectory generator under the
    #: policy (Iscen et al. 2018, "Policies Modulating Trajectory Generators"). The training recipe anneals
    #: it to 0 (``[task] gait_swing_lift``); evaluation and deployment never use it.
    swing_lift: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.frequency, bool) or not (isinstance(self.frequency, (int, float)) and 0 < self.frequency < 10):
            raise ValueError(f"gait clock frequency={self.frequency!r} must be a number of Hz in (0, 10)")
        if isinstance(self.duty_factor, bool) or not (isinstance(self.duty_factor, (int, float)) and 0 < self.duty_factor < 1):
            raise ValueError(f"gait clock duty_factor={self.duty_factor!r} must lie in (0, 1)")
        check_unit_share("gait clock swing_lift", self.swing_lift, "rad")


@dataclass(frozen=True)
class LocomotionConfig:
    """Everything that defines the stage-1 MDP."""

    episode_length: float = 20.0  # s (the paper's evaluation episodes are 20 s)
    commands: CommandConfig = field(default_factory=CommandConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    termination: TerminationConfig = field(default_factory=TerminationConfig)
    reward_weights: Mapping[str, float] = field(default_factory=lambda: dict(LOCOMOTION_REWARD_WEIGHTS))
    observation_noise: bool = True
    #: Joint limits of the reward are 90 % of the hardware range (legged_gym's soft_dof_pos_limit):
    #: MuJoCo enforces the hard limits, so a penalty only at the hard limit would never fire.
    soft_joint_limit: float = 0.9
    thigh_posture: tuple[float, float] = (0.5, 0.4)  # centre, half-width (paper's gait-shaping term)
    calf_posture: tuple[float, float] = (-1.86, 0.3)
    max_initial_terrain_level: int = 0
    #: Whether a fall moves the env down the terrain curriculum whatever it walked (``TerrainCurriculum.falls_demote``;
    #: False: legged_gym's rule, the distance alone).
    curriculum_falls_demote: bool = True
    #: Clip the total reward at zero (legged_gym's ``only_positive_rewards``). Early in training the
    #: penalties of a jerky policy outweigh the tracking reward; with the paper's small termination
    #: weight (-1) a negative per-step reward would teach the policy to fall as early as possible.
    #: The terms are still reported unclipped under ``reward_terms``.
    only_positive_rewards: bool = True
    #: Sharpness k of the exp(-k error) tracking kernels; missing terms keep the paper's value.
    #: A softer lin-vel kernel (legged_gym's k = 4) still rewards a policy that is 0.5 m/s off,
    #: where the paper's k = 16 gives exp(-4) ~ 0.02 and almost no gradient towards walking.
    tracking_sharpness: Mapping[str, float] = field(default_factory=lambda: dict(rewards.PAPER_TRACKING_SHARPNESS))
    #: Factor on the lin-vel kernel's k for an env whose curriculum tile is the hardest level of a non-flat type,
    #: linearly from 1 at level 0 (flat tiles: 1). Below 1 a robot that walks slower than commanded over rough ground
    #: loses less reward there, so a fall's price can outweigh the speed (the policies fall most at fast commands:
    #: scripts/fall_report.py). Evaluation's metrics measure the error against the command as ever. Not in the paper.
    rough_lin_vel_sharpness_factor: float = 1.0
    #: Swing time (s) above which a touchdown earns the feet-air-time term: legged_gym's 0.5 s is for
    #: ANYmal's ~0.5 m legs; the Go2's ~0.2 m thigh and calf swing in about half that at a trot.
    feet_air_time_target: float = 0.25
    #: m: the foot sphere centre's height above the ground under it from which a swing's ``swing_height_shortfall`` is
    #: 0 (the sphere's radius is 2.2 cm, so 0.12 is ~10 cm of clearance: the grid boxes' steps are 5-20 cm).
    feet_swing_height_target: float = 0.12
    #: A trot clock in the observation (79 entries instead of 77) and the reward's contact schedule;
    #: None: the paper's 77-d observation, ``gait_schedule`` is 0.
    gait_clock: GaitClockConfig | None = None
    #: Control steps of proprioceptive history appended to the observation (:func:`proprio_history_component`:
    #: 30 entries per step, the legs' joints, gravity and angular velocity as observed before; at an episode's
    #: start the first observation stands for the past). Lets the blind policy tell its speed and the ground from
    #: how its body moved. 0: the paper's observation. Not in the paper.
    observation_history: int = 0
    #: Training scaffold for the arm: the share (0-1) of the arm's PD targets taken from the position-IK solution
    #: of the current EE command (:class:`pamp.robots.arm_ik.ArmIK`, solved once per command) instead of the
    #: policy's arm action: targets = (1 - share) * policy's + share * IK's. At 1 the arm reaches whatever the
    #: policy does, so the legs learn to walk with a reaching arm; as the recipe anneals it to 0
    #: (``[task] arm_ik_share``) the policy's arm takes the reach over. 0, the default, is the paper's MDP, which
    #: evaluation and deployment use. Not in the paper.
    arm_ik_share: float = 0.0
    #: Report that IK solution as arm actions, ``("commands", "arm_ik_action")`` (6 entries in [-1, 1]): the target
    #: of the recipe's arm imitation loss (``[loss.arm_imitation]``, :class:`losses.ActionImitationLoss`). Not part
    #: of the policy's observation, and it changes no dynamics. Not in the paper.
    arm_ik_observation: bool = False
    #: Report ``"height_scan"``: the trunk's height above the ground at :data:`HEIGHT_SCAN_OFFSETS` around it (m, one
    #: entry per point), for a privileged critic that sees the terrain ahead (the policy stays blind). Not part of the
    #: policy's observation, and it changes no dynamics. Not in the paper.
    height_scan: bool = False

    def __post_init__(self) -> None:
        check_unit_share("arm_ik_share", self.arm_ik_share)
        for name in ("arm_ik_observation", "curriculum_falls_demote", "height_scan"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name}={getattr(self, name)!r} must be a bool")
        if self.episode_length <= 0:
            raise ValueError(f"episode_length={self.episode_length} must be positive")
        if not self.feet_air_time_target > 0:
            raise ValueError(f"feet_air_time_target={self.feet_air_time_target} must be positive")
        if not 0 < self.feet_swing_height_target < np.inf:
            raise ValueError(f"feet_swing_height_target={self.feet_swing_height_target} must be a positive height (m)")
        unknown = sorted(set(self.reward_weights) - set(LOCOMOTION_REWARD_WEIGHTS))
        if unknown:
            raise ValueError(f"reward_weights has unknown terms {unknown}; valid: {sorted(LOCOMOTION_REWARD_WEIGHTS)}")
        unknown = sorted(set(self.tracking_sharpness) - set(rewards.PAPER_TRACKING_SHARPNESS))
        if unknown:
            raise ValueError(f"tracking_sharpness has unknown terms {unknown}; "
                             f"valid: {sorted(rewards.PAPER_TRACKING_SHARPNESS)}")
        bad = {name: k for name, k in self.tracking_sharpness.items() if not k > 0}
        if bad:
            raise ValueError(f"tracking_sharpness must be positive, got {bad}")
        factor = self.rough_lin_vel_sharpness_factor
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not 0 < factor < np.inf:
            raise ValueError(f"rough_lin_vel_sharpness_factor={self.rough_lin_vel_sharpness_factor!r} must be positive")
        if not 0 < self.soft_joint_limit <= 1:
            raise ValueError(f"soft_joint_limit={self.soft_joint_limit} must be in (0, 1]")
        check_history_steps(self.observation_history)
        if self.gait_clock is not None and not isinstance(self.gait_clock, GaitClockConfig):
            raise TypeError(f"gait_clock must be a GaitClockConfig or None, got {self.gait_clock!r}")
        if self.gait_clock is None and self.reward_weights.get("gait_schedule", 0.0) != 0:
            raise ValueError(f"reward_weights['gait_schedule']={self.reward_weights['gait_schedule']} needs a gait "
                             f"clock (gait_clock is None: the term would be 0)")

    @property
    def observation_layout(self) -> ObservationLayout:
        """The policy observation this MDP produces (:func:`locomotion_observation`)."""
        return locomotion_observation(self.gait_clock is not None, self.observation_history)


#: Where ``"height_scan"`` samples the ground (m, (points, 2) in the trunk's heading frame: x forward, y left):
#: legged_gym's rough-terrain grid, 17 x 11 points 0.1 m apart over 1.6 x 1.0 m centred on the trunk, x-major.
HEIGHT_SCAN_OFFSETS: np.ndarray = np.stack(
    np.meshgrid(np.linspace(-0.8, 0.8, 17), np.linspace(-0.5, 0.5, 11), indexing="ij"), axis=-1).reshape(-1, 2)
HEIGHT_SCAN_OFFSETS.flags.writeable = False
#: Entries of ``"height_scan"``.
HEIGHT_SCAN_SIZE: int = len(HEIGHT_SCAN_OFFSETS)


class LocomotionTask(RobotTask):
    """The stage-1 composer task (one environment; batch several with :func:`make_locomotion_env`)."""

    #: The paper's 77 entries; an instance has its config's layout (79 with a gait clock, 30 more per history step).
    observation_layout: ObservationLayout = LOCOMOTION_OBSERVATION

    def __init__(
        self,
        config: LocomotionConfig | None = None,
        physics_config: str | pamp_physics.PhysicsConfig = "training",
        terrain_seed: int = 0,
        env_index: int = 0,
        num_envs: int = 1,
        render_meshes: bool = True,
    ) -> None:
        """``env_index`` of ``num_envs`` picks this env's terrain column (types in their proportions);
        ``render_meshes=False`` builds the robot without its visual meshes (same dynamics, no rendering)."""
        if not 0 <= env_index < num_envs:
            raise ValueError(f"env_index={env_index} must lie in [0, num_envs={num_envs})")
        self._env_index = env_index
        self._config = config if config is not None else LocomotionConfig()
        self.observation_layout = self._config.observation_layout
        self._gait_phase = 0.0  # cycles in [0, 1); advanced only with a gait clock
        self._scheduled_contact = np.ones(len(layout.FOOT_NAMES))  # the last step's, for the swing lift
        self._history = ProprioHistory(self.observation_layout)
        arena = TerrainArena(config=self._config.terrain, seed=terrain_seed)
        set_ground_collision(arena.ground_geoms)
        super().__init__(arena=arena, physics_config=physics_config, render_meshes=render_meshes)
        self._terrain = arena
        self._curriculum = TerrainCurriculum(
            self._config.terrain, num_envs=num_envs, max_initial_level=self._config.max_initial_terrain_level,
            seed=terrain_seed, falls_demote=self._config.curriculum_falls_demote,
        )
        self._randomizer = DomainRandomizer(self._robot, arena.ground_geoms, self._config.randomization)
        self._noise_scale = self.observation_layout.noise_vector()
        self._heading_noise = self.observation_layout.components[self.observation_layout.names.index("heading_cmd")].noise
        self._noise_scale[self.observation_layout.slice("heading_cmd")] = 0.0  # applied to the angle instead
        self._random = np.random.RandomState(0)
        # A placeholder command until the first episode (composer evaluates observables at compile time).
        self._command = LocomotionCommand(
            lin_vel=np.zeros(2), heading=0.0, ee_pos=np.zeros(3), ee_quat=np.array([1.0, 0.0, 0.0, 0.0])
        )
        self._episode_started = False
        self._steps_in_episode = 0
        self._time = 0.0
        self._next_resample = np.inf
        self._previous_qvel = np.zeros(layout.NUM_JOINTS)
        self._terms = {name: 0.0 for name in LOCOMOTION_REWARD_WEIGHTS}
        self._metrics = {name: 0.0 for name in TRACKING_METRICS}
        self._terminated = False
        self._build_observables()

    # -- observables ------------------------------------------------------------------------------
    def _build_observables(self) -> None:
        commands = {
            "lin_vel": lambda physics: self._command.lin_vel.copy(),
            "yaw_rate": lambda physics: np.array([self._yaw_rate_command(physics)]),
            "ee_pos": lambda physics: self._command.ee_pos.copy(),
            "ee_quat": lambda physics: self._command.ee_quat.copy(),
        }
        if self._config.arm_ik_observation:
            commands["arm_ik_action"] = self._arm_ik_action
        extras = {"terrain_level": lambda physics: np.array([float(self._curriculum.level(self._env_index))])}
        if self._config.height_scan:
            extras["height_scan"] = self._height_scan
        self._task_observables = self._build_task_observables(
            self._policy_observation,
            reward_terms=LOCOMOTION_REWARD_WEIGHTS,
            metrics=TRACKING_METRICS,
            commands=commands,
            extras=extras,
            robot_observables=("ee_pos", "ee_quat", "base_lin_vel", "base_height", "foot_contact_force"),
        )

    @property
    def task_observables(self) -> dict:
        """Policy observation, reward terms, metrics, commands and terrain level."""
        return self._task_observables

    # -- properties --------------------------------------------------------------------------------
    @property
    def config(self) -> LocomotionConfig:
        """The MDP configuration."""
        return self._config

    @property
    def curriculum(self) -> TerrainCurriculum:
        """This env's terrain curriculum (saved with checkpoints)."""
        return self._curriculum

    @property
    def terrain(self) -> TerrainArena:
        """The terrain arena."""
        return self._terrain

    @property
    def curriculum_tile(self) -> tuple[int, int]:
        """(level, column) of this env's curriculum tile, where its episodes start."""
        return self._curriculum.tile(self._env_index)

    @property
    def terrain_type(self) -> str:
        """Tile type of this env's curriculum column (fixed per env), e.g. ``"grid_boxes"``; ``"flat"`` on flat ground."""
        if self._config.terrain.flat:
            return "flat"
        return self._terrain.terrain_type(self.curriculum_tile[1])

    @property
    def randomizer(self) -> DomainRandomizer:
        """The domain randomizer (``randomizer.last`` holds this episode's draw)."""
        return self._randomizer

    @property
    def command(self) -> LocomotionCommand:
        """The current command."""
        return self._command

    def set_command(self, command: LocomotionCommand, hold_for: float = np.inf) -> None:
        """Overrides the sampled command (e.g. a scripted demo); resampling resumes after ``hold_for`` s."""
        self._command = command
        self._next_resample = self._time + hold_for

    @staticmethod
    def set_command_config(tasks: Sequence["LocomotionTask"], commands: CommandConfig) -> None:
        """Gives ``tasks`` the command ranges ``commands``, used from each env's next sampled command on.

        Tasks that shared one config share one again afterwards (the batched step hooks need that).
        """
        LocomotionTask._replace_configs(tasks, lambda config: dataclasses.replace(config, commands=commands))

    # -- episode ------------------------------------------------------------------------------------
    def initialize_episode(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Curriculum update, randomization, spawn on the curriculum's tile, first command."""
        self._random = random_state
        # An episode with at least one step ended: move the env between terrain levels. composer has
        # already reset the physics here, so the distance uses the position recorded in after_step.
        if self._episode_started and self._steps_in_episode > 0:
            walked = float(np.linalg.norm(self._last_base_xy - self._spawn_xy))
            self._curriculum.update([self._env_index], [walked], [self._commanded_distance], [self._terminated])
        draw = self._randomizer.apply(physics, random_state)
        level, column = self.curriculum_tile
        x, y, z = self._terrain.spawn_position(level, column)
        self._spawn_xy = np.array([x, y]) + draw.base_position_offset
        yaw = random_state.uniform(-np.pi, np.pi) + draw.base_yaw_offset
        velocity = np.array([*draw.base_velocity_offset, 0.0])
        self.reset_robot(
            physics,
            position=np.array([*self._spawn_xy, z + SPAWN_HEIGHT]),
            yaw=yaw,
            joint_offsets=draw.joint_position_offset,
            joint_velocities=draw.joint_velocity_offset,
            base_velocity=velocity,
        )
        self._time = 0.0
        self._command = sample_command(self._config.commands, yaw, random_state)
        self._next_resample = random_state.uniform(*self._config.commands.resampling_time)
        self._commanded_distance = 0.0
        self._previous_qvel = self._robot.joint_velocities(physics)
        self._terms = {name: 0.0 for name in LOCOMOTION_REWARD_WEIGHTS}
        self._metrics = {name: 0.0 for name in TRACKING_METRICS}
        self._terminated = False
        self._episode_started = True
        self._steps_in_episode = 0
        self._history.clear()
        self._last_base_xy = self._spawn_xy.copy()
        self._feet_air_time = np.zeros(len(layout.FOOT_NAMES))
        self._feet_peak_height = np.zeros(len(layout.FOOT_NAMES))
        self._scheduled_contact = np.ones(len(layout.FOOT_NAMES))
        if self._config.gait_clock is not None:  # drawn last: this reset's other draws are those without a clock
            self._gait_phase = random_state.uniform(0.0, 1.0)

    def before_step(self, physics: mjcf.Physics, action: np.ndarray, random_state: np.random.RandomState) -> None:
        """Resamples commands when due, then sets the PD targets."""
        self._resample_command_if_due(physics, random_state)
        super().before_step(physics, action, random_state)

    @classmethod
    def batched_before_step(
        cls,
        tasks: Sequence["LocomotionTask"],
        physics: Sequence[mjcf.Physics],
        actions: np.ndarray,
        random_states: Sequence[np.random.RandomState],
        reader: "LocomotionStepReader | None" = None,
    ) -> bool:
        """:meth:`before_step` of several plain ``LocomotionTask``s (see ``RobotTask.batched_before_step``)."""
        if not all(type(task) is LocomotionTask for task in tasks):
            return False
        for task, env_physics, random_state in zip(tasks, physics, random_states):
            task._resample_command_if_due(env_physics, random_state)
        cls._apply_actions_batch(tasks, physics, actions, reader)
        return True

    @staticmethod
    def set_swing_lift(tasks: Sequence["LocomotionTask"], swing_lift: float) -> None:
        """Gives ``tasks`` (with a gait clock) the scaffold's ``swing_lift`` (rad) from their next step on."""
        if any(task._config.gait_clock is None for task in tasks):
            raise ValueError(f"swing_lift={swing_lift!r}: the tasks have no gait clock")
        LocomotionTask._replace_configs(tasks, lambda config: dataclasses.replace(
            config, gait_clock=dataclasses.replace(config.gait_clock, swing_lift=float(swing_lift))))

    @staticmethod
    def _replace_configs(tasks: Sequence["LocomotionTask"], change) -> None:
        """``task._config = change(task._config)``, once per shared config: tasks that shared one still do."""
        replaced: dict[int, LocomotionConfig] = {}
        for task in tasks:
            key = id(task._config)
            if key not in replaced:
                replaced[key] = change(task._config)
            task._config = replaced[key]

    @staticmethod
    def set_arm_ik_share(tasks: Sequence["LocomotionTask"], share: float) -> None:
        """Gives ``tasks`` the arm scaffold's ``share`` (:attr:`LocomotionConfig.arm_ik_share`) from their next step on."""
        LocomotionTask._replace_configs(tasks, lambda config: dataclasses.replace(config, arm_ik_share=float(share)))

    @staticmethod
    def _target_offsets(tasks: Sequence["LocomotionTask"], physics: Sequence[mjcf.Physics],
                        actions: np.ndarray) -> np.ndarray | None:
        """The training scaffolds' PD-target offsets for ``actions`` (N, 19), or None without any: the gait
        clock's swing lift (:attr:`GaitClockConfig.swing_lift`) on the calf targets; on the arm's, the share
        (:attr:`LocomotionConfig.arm_ik_share`) of the way from the actions' targets to the IK solution."""
        config = tasks[0]._config
        clock = config.gait_clock
        lift = clock is not None and clock.swing_lift != 0
        if not lift and config.arm_ik_share == 0:
            return None
        LeggedManipulator.check_action_batch(actions, len(tasks))  # before the offsets broadcast against a bad shape
        offsets = np.zeros((len(tasks), layout.NUM_ACTIONS))
        if lift:
            swing = 1.0 - stack_rows([task._scheduled_contact for task in tasks])
            offsets[:, list(layout.CALF_ACTUATORS)] = -clock.swing_lift * swing  # more negative: a more bent knee
        if config.arm_ik_share:
            arm = list(layout.ARM_ACTUATORS)
            solution = stack_rows([task._arm_ik_solution(env_physics) for task, env_physics in zip(tasks, physics)])
            policy_targets = layout.action_to_joint_targets(np.clip(actions, -1.0, 1.0))[:, arm]
            offsets[:, arm] = config.arm_ik_share * (solution - policy_targets)
        return offsets

    def _arm_ik_solution(self, physics: mjcf.Physics) -> np.ndarray:
        """Arm PD targets (6,) rad that hold the arm at the IK solution of the current EE command (its position, then
        its orientation as far as the position allows; under gravity, :meth:`ArmIK.holding_targets`; session 15),
        solved once per command."""
        return self._arm_ik_entry(physics)[0]

    def _arm_ik_action(self, physics: mjcf.Physics) -> np.ndarray:
        """The IK solution of the current EE command as the 6 arm actions that target it (in [-1, 1])."""
        return self._arm_ik_entry(physics)[1]

    def _arm_ik_entry(self, physics: mjcf.Physics) -> tuple[np.ndarray, np.ndarray]:
        """(PD targets, actions) of the current EE command's IK solution, solved and converted once per command."""
        model = physics.model.ptr
        if getattr(self, "_arm_ik_model", None) is not model:  # a recompile brings a new model
            from pamp.robots.arm_ik import ArmIK  # only the scaffold needs it

            self._arm_ik, self._arm_ik_model, self._arm_ik_solved = ArmIK(physics, self._robot), model, {}
        key = self._command.ee_pos.tobytes() + self._command.ee_quat.tobytes()
        if key not in self._arm_ik_solved:
            if len(self._arm_ik_solved) > 64:  # commands rarely repeat: keep the cache small
                self._arm_ik_solved.clear()
            solution = self._arm_ik.solve(self._command.ee_pos, self._command.ee_quat)[1]
            targets = self._arm_ik.holding_targets(solution)
            action = np.clip(layout.arm_targets_to_action(targets), -1.0, 1.0)  # ArmIK keeps to the box
            self._arm_ik_solved[key] = (targets, action)
        return self._arm_ik_solved[key]

    def _resample_command_if_due(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        if self._time >= self._next_resample:
            yaw = float(yaw_from_rotation(self._robot.base_rotation(physics)))
            self._command = sample_command(self._config.commands, yaw, random_state)
            self._next_resample = self._time + random_state.uniform(*self._config.commands.resampling_time)

    def after_step(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Computes reward terms, metrics and terminations for this control step."""
        dt = self.control_timestep
        self._time += dt
        self._commanded_distance += self._command.speed * dt
        state = self._state(physics)
        clocks = self._advance_gait_clocks([self], state["foot_forces"][None], np.array([self._command.speed]),
                                           np.array([state["yaw_rate_cmd"]]), state["foot_heights"][None])
        state.update({name: value[0] for name, value in clocks.items()})
        self._terminated = self._check_termination(physics, state)
        self._terms = self._reward_terms(state, action=self._last_action, previous_action=self._previous_action, dt=dt)
        self._metrics = self._tracking_metrics(state)
        self._previous_qvel = state["qvel"]
        self._steps_in_episode += 1
        self._last_base_xy = self._robot.base_position(physics)[:2].copy()
        super().after_step(physics, random_state)

    def get_reward(self, physics: mjcf.Physics) -> float:
        """dt * weighted sum of the reward terms (clipped at 0 with ``only_positive_rewards``)."""
        total = float(rewards.weighted_sum(self._terms, self._config.reward_weights, self.control_timestep))
        return max(total, 0.0) if self._config.only_positive_rewards else total

    def should_terminate_episode(self, physics: mjcf.Physics) -> bool:
        """Fall, trunk/head contact, too low or too tilted (time-outs are composer's time limit)."""
        return self._terminated

    def get_discount(self, physics: mjcf.Physics) -> float:
        """0 on termination, so TorchRL reports it as ``terminated`` (time-outs as ``truncated``)."""
        return 0.0 if self._terminated else 1.0

    # -- state, rewards, metrics ----------------------------------------------------------------------
    # Every per-step quantity is computed by a ``*_batch`` function over N envs (leading axis); the
    # single-env methods call them with N = 1. numpy's elementwise ufuncs and last-axis sums give
    # the same bits for a row whatever the batch size, so both paths agree exactly (checked by
    # tests/test_batched_env.py); vector norms are row sums of squares (``row_norms``), not
    # np.linalg.norm, whose 1-d BLAS dot product rounds differently.
    def _yaw_rate_command(self, physics: mjcf.Physics) -> float:
        yaw = float(yaw_from_rotation(self._robot.base_rotation(physics)))
        return heading_yaw_rate(self._config.commands, self._command.heading, yaw)

    def _state(self, physics: mjcf.Physics) -> dict[str, np.ndarray]:
        """The quantities the reward, the metrics and the terminations read."""
        batch = self._state_batch([self], [physics])
        return {name: _row(batch[name], 0) for name in _STATE_KEYS}

    @staticmethod
    def _state_batch(
        tasks: Sequence["LocomotionTask"], physics: Sequence[mjcf.Physics], commands: "_CommandBatch | None" = None,
        control_timesteps: np.ndarray | None = None, reader: "LocomotionStepReader | None" = None,
    ) -> dict[str, np.ndarray]:
        """:meth:`_state` of several envs, stacked (plus the raw ``"robot"`` state batch); ``control_timesteps``: (N,)
        s, read from the tasks when not given; ``reader``: :meth:`step_reader`'s of these envs, their physics just
        stepped (it reads them as they are), else the robots and contacts are read through the physics."""
        if reader is not None:
            robot, contacts = reader.read()
        else:
            robot = LeggedManipulator.read_batch([task._robot for task in tasks], physics)
            contacts = ground_contacts_batch(tasks, physics)
        headings = (commands or _CommandBatch.of(tasks)).heading
        yaw = yaw_from_rotation(robot.rotation)
        # The ground under the trunk and under each foot in one query (height_at works point by point).
        base, feet = robot.base_position, robot.foot_position
        ground = _ground_heights(tasks, np.column_stack([base[:, 0], feet[:, :, 0]]),
                                 np.column_stack([base[:, 1], feet[:, :, 1]]))
        return {
            **robot_state_batch(tasks, robot, control_timesteps),
            "yaw": yaw,
            "heading_error": wrap_angle(headings - yaw),
            # Batched tasks share one config (batched_after_step checks it).
            "yaw_rate_cmd": np.atleast_1d(heading_yaw_rate(tasks[0]._config.commands, headings, yaw)),
            "base_height": base[:, 2] - ground[:, 0],
            "foot_heights": feet[:, :, 2] - ground[:, 1:],
            "trunk_ground_contact": contacts[:, 0],
            "leg_ground_contact": contacts[:, 1],
            "robot": robot,
        }

    def _reward_terms(
        self, state: Mapping[str, np.ndarray], action: np.ndarray, previous_action: np.ndarray, dt: float
    ) -> dict[str, float]:
        """Every stage-1 reward term (unweighted); ``state`` holds :meth:`_state`'s and the gait clocks' entries."""
        batch = {name: np.asarray(value)[None] for name, value in state.items() if name in _STATE_KEYS + _GAIT_KEYS}
        terms = self._reward_terms_batch(
            [self], batch, np.asarray(action)[None], np.asarray(previous_action)[None], np.array([self._terminated])
        )
        return {name: float(value[0]) for name, value in terms.items()}

    @staticmethod
    def _reward_terms_batch(
        tasks: Sequence["LocomotionTask"],
        state: Mapping[str, np.ndarray],
        action: np.ndarray,
        previous_action: np.ndarray,
        terminated: np.ndarray,
        commands: "_CommandBatch | None" = None,
    ) -> dict[str, np.ndarray]:
        """:meth:`_reward_terms` of several envs sharing one config: term name -> (N,) values."""
        cfg = tasks[0]._config
        commands = commands or _CommandBatch.of(tasks)
        qpos = state["qpos"]
        limits = [task._soft_joint_limits() for task in tasks]
        if all(pair is limits[0] for pair in limits):  # the usual case: one shared pair, broadcast (same values)
            lower, upper = limits[0]
        else:
            lower, upper = stack_rows([low for low, _ in limits]), stack_rows([high for _, high in limits])
        tracking = LocomotionTask._tracking_batch(state, commands)
        return {
            **tracking_terms(tracking, LocomotionTask._tracking_sharpness(tasks)),
            "lin_vel_overshoot": rewards.lin_vel_overshoot(tracking.lin_vel_cmd, tracking.lin_vel, commands.speed),
            **shared_regularization_terms(state, action, previous_action, lower, upper, commands.speed, terminated),
            "base_height": rewards.base_height(state["base_height"], layout.NOMINAL_BASE_HEIGHT),
            "thigh_posture": rewards.posture_deadband(qpos.take(_THIGH, axis=1), *cfg.thigh_posture),
            "calf_posture": rewards.posture_deadband(qpos.take(_CALF, axis=1), *cfg.calf_posture),
            "feet_air_time": rewards.feet_air_time(state["feet_swing_time"], state["feet_touchdown"], commands.speed,
                                                   cfg.feet_air_time_target),
            "diagonal_contact_mismatch": rewards.diagonal_contact_mismatch(state["feet_in_contact"], commands.speed),
            "trot_stance": rewards.trot_stance(state["feet_in_contact"], commands.speed),
            "gait_schedule": rewards.gait_schedule_mismatch(state["scheduled_contact"], state["foot_forces"])
            if cfg.gait_clock is not None else np.zeros(len(tasks)),
            "swing_height_shortfall": rewards.swing_height_shortfall(state["feet_swing_peak"], state["feet_touchdown"],
                                                                     commands.speed, cfg.feet_swing_height_target),
            "leg_ground_contact": rewards.leg_ground_contact(state["leg_ground_contact"]),
        }

    @staticmethod
    def _tracking_sharpness(tasks: Sequence["LocomotionTask"]) -> Mapping[str, float | np.ndarray]:
        """The config's tracking kernels, the lin-vel one (N,) per env under ``rough_lin_vel_sharpness_factor``."""
        cfg = tasks[0]._config
        factor = cfg.rough_lin_vel_sharpness_factor
        if factor == 1.0:
            return cfg.tracking_sharpness
        hardest = max(cfg.terrain.num_levels - 1, 1)
        difficulty = np.array([0.0 if task.terrain_type == FLAT else task.curriculum_tile[0] / hardest for task in tasks])
        k = kernel_sharpness(cfg.tracking_sharpness, "track_lin_vel")
        return {**cfg.tracking_sharpness, "track_lin_vel": k * (1.0 + (factor - 1.0) * difficulty)}

    @staticmethod
    def _advance_gait_clocks(
        tasks: Sequence["LocomotionTask"], foot_forces: np.ndarray, command_speed: np.ndarray, yaw_rate_cmd: np.ndarray,
        foot_heights: np.ndarray, control_timesteps: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """One control step of every task's per-foot air-time clock, swing peak height and gait-clock phase, from
        (N, 4) net foot forces and foot heights above the ground and the (N,) commanded speeds and yaw rates.

        Returns (N, 4) ``feet_in_contact``, ``feet_touchdown`` (in contact now, in the air before),
        ``feet_swing_time`` (how long each touching-down foot was in the air, s; 0 elsewhere),
        ``feet_swing_peak`` (the highest each touching-down foot was during its swing, m; 0 elsewhere) and
        ``scheduled_contact`` (the gait clock's desired contact per foot: all four down for a stand
        command, i.e. below :data:`rewards.STILL_COMMAND_SPEED` and :data:`rewards.STILL_YAW_RATE_COMMAND`;
        all ones without a clock). Tasks batched together share one config; ``control_timesteps``: (N,) s, read from
        the tasks when not given.
        """
        gait_clock = tasks[0]._config.gait_clock
        dt = control_timesteps_of(tasks, control_timesteps)
        if gait_clock is None:
            scheduled = np.ones((len(tasks), len(layout.FOOT_NAMES)))
        else:
            phase = np.mod(np.array([task._gait_phase for task in tasks]) + gait_clock.frequency * dt, 1.0)
            for task, value in zip(tasks, phase.tolist()):
                task._gait_phase = value
            still = (command_speed < rewards.STILL_COMMAND_SPEED) & (np.abs(yaw_rate_cmd) < rewards.STILL_YAW_RATE_COMMAND)
            scheduled = np.where(still[:, None], 1.0, rewards.scheduled_foot_contact(phase, gait_clock.duty_factor))
            for task, row in zip(tasks, scheduled):
                task._scheduled_contact = row
        in_contact = np.asarray(foot_forces) > rewards.FOOT_CONTACT_THRESHOLD
        air_time = stack_rows([task._feet_air_time for task in tasks])
        touchdown = in_contact & (air_time > 0)
        elapsed = air_time + dt[:, None]
        peak = np.maximum(stack_rows([task._feet_peak_height for task in tasks]), foot_heights)
        clocks = zip(tasks, np.where(in_contact, 0.0, elapsed), np.where(in_contact, 0.0, peak))
        for task, air_clock, swing_peak in clocks:
            task._feet_air_time = air_clock
            task._feet_peak_height = swing_peak
        return {"feet_in_contact": in_contact, "feet_touchdown": touchdown,
                "feet_swing_time": np.where(touchdown, elapsed, 0.0),
                "feet_swing_peak": np.where(touchdown, peak, 0.0), "scheduled_contact": scheduled}

    @staticmethod
    def _tracking_batch(state: Mapping[str, np.ndarray], commands: "_CommandBatch") -> "TrackingBatch":
        """What the stage-1 tracking terms and metrics compare: the base against the commands."""
        return TrackingBatch(
            lin_vel_cmd=commands.lin_vel,
            lin_vel=state["base_lin_vel"][:, :2],
            yaw_rate_cmd=state["yaw_rate_cmd"],
            yaw_rate=state["base_ang_vel"][:, 2],
            heading_error=state["heading_error"],
            ee_pos_cmd=commands.ee_pos,
            ee_pos=state["ee_pos"],
            ee_quat_cmd=commands.ee_quat,
            ee_quat=state["ee_quat"],
        )

    def _soft_joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) soft joint limits (20,) rad; tasks whose limits are equal share one (read-only) pair."""
        if not hasattr(self, "_joint_limits"):
            ranges = np.array([self._robot._joint_range(j) for j in self._robot.joints])
            centre = ranges.mean(axis=1)
            half = 0.5 * (ranges[:, 1] - ranges[:, 0]) * self._config.soft_joint_limit
            lower, upper = centre - half, centre + half
            lower.flags.writeable = upper.flags.writeable = False
            key = (lower.tobytes(), upper.tobytes())
            self._joint_limits = _SOFT_JOINT_LIMITS.setdefault(key, (lower, upper))
        return self._joint_limits

    def _tracking_metrics(self, state: Mapping[str, np.ndarray]) -> dict[str, float]:
        """The paper's evaluation errors for this step."""
        batch = {name: np.asarray(value)[None] for name, value in state.items() if name in _STATE_KEYS}
        return {name: float(value[0]) for name, value in self._tracking_metrics_batch([self], batch).items()}

    @staticmethod
    def _tracking_metrics_batch(
        tasks: Sequence["LocomotionTask"], state: Mapping[str, np.ndarray], commands: "_CommandBatch | None" = None
    ) -> dict[str, np.ndarray]:
        """:meth:`_tracking_metrics` of several envs: metric name -> (N,) values."""
        return tracking_metrics(LocomotionTask._tracking_batch(state, commands or _CommandBatch.of(tasks)))

    def _check_termination(self, physics: mjcf.Physics, state: Mapping[str, np.ndarray]) -> bool:
        batch = {name: np.asarray(state[name])[None] for name in ("base_height", "projected_gravity", "trunk_ground_contact")}
        return bool(self._termination_batch([self], batch)[0])

    @staticmethod
    def _termination_batch(tasks: Sequence["LocomotionTask"], state: Mapping[str, np.ndarray]) -> np.ndarray:
        """:meth:`_check_termination` of several envs sharing one config: (N,) bool."""
        too_low, tilted = pose_terminations(tasks[0]._config.termination, state["projected_gravity"], state["base_height"])
        return too_low | tilted | np.asarray(state["trunk_ground_contact"], dtype=bool)

    def _ground_contacts(self, physics: mjcf.Physics) -> tuple[bool, bool]:
        """(the trunk touches the ground, a leg's hip, thigh or calf does): :func:`ground_contacts_batch` of this env."""
        trunk, leg = ground_contacts_batch([self], [physics])[0].tolist()
        return trunk, leg

    def _contact_questions(self, physics: mjcf.Physics, data: mujoco.MjData) -> ContactQuestions:
        """The trunk-ground and leg-ground pair tables of ``physics``'s model (``data``: its MjData), built once per
        compiled model: a recompile brings a new MjData."""
        cached = self.__dict__.get("_contact_questions_cache")
        if cached is None or cached[0] is not data:
            ngeom = physics.model.ptr.ngeom
            ground = physics.bind(self._terrain.ground_geoms).element_id
            questions = ContactQuestions.of(
                ContactPairs.between(ngeom, physics.bind(self._robot.trunk_geoms).element_id, ground),
                ContactPairs.between(ngeom, physics.bind(self._robot.leg_geoms).element_id, ground),
            )
            cached = self._contact_questions_cache = (data, questions)
        return cached[1]

    # -- policy observation -------------------------------------------------------------------------
    def policy_observation_parts(self, physics: mjcf.Physics) -> dict[str, np.ndarray]:
        """Noise-free components of the policy observation (77-d, 79 with a gait clock), by layout name; a
        proprioceptive history is not among them (:func:`noisy_policy_observations` fills it in)."""
        robot = LeggedManipulator.read_batch([self._robot], [physics])
        return {name: value[0] for name, value in self._policy_observation_parts_batch([self], robot).items()}

    @staticmethod
    def _policy_observation_parts_batch(
        tasks: Sequence["LocomotionTask"],
        robot: RobotStateBatch,
        state: Mapping[str, np.ndarray] | None = None,
        commands: "_CommandBatch | None" = None,
        previous_actions: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """:meth:`policy_observation_parts` of several envs, stacked; the heading terms from ``state``
        (:meth:`_state_batch` of the same step) and the previous actions (N, 19) if already computed."""
        commands = commands or _CommandBatch.of(tasks)
        if state is None:
            _, heading_error, yaw_rate_cmd = LocomotionTask._heading_terms(tasks, robot, commands)
        else:
            heading_error, yaw_rate_cmd = state["heading_error"], state["yaw_rate_cmd"]
        return {
            **proprioception_parts(tasks, robot, previous_actions),
            "lin_vel_cmd": commands.lin_vel,
            "yaw_rate_cmd": yaw_rate_cmd[:, None],
            "heading_cmd": np.stack([np.sin(heading_error), np.cos(heading_error)], axis=-1),
            "ee_pos_cmd": commands.ee_pos,
            "ee_quat_cmd": commands.ee_quat,
            **LocomotionTask._gait_clock_parts(tasks),
        }

    @staticmethod
    def _heading_terms(
        tasks: Sequence["LocomotionTask"], robot: RobotStateBatch, commands: "_CommandBatch"
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(yaw, heading error, yaw-rate command), (N,) each, from the robots' poses and their heading commands."""
        yaw = yaw_from_rotation(robot.rotation)
        heading_error = wrap_angle(commands.heading - yaw)
        return yaw, heading_error, np.atleast_1d(heading_yaw_rate(tasks[0]._config.commands, commands.heading, yaw))

    @staticmethod
    def _gait_clock_parts(tasks: Sequence["LocomotionTask"]) -> dict[str, np.ndarray]:
        """``{"gait_clock": (N, 2) sine and cosine of the phase}`` with a gait clock, else nothing."""
        if tasks[0]._config.gait_clock is None:
            return {}
        angle = 2.0 * np.pi * np.array([task._gait_phase for task in tasks])
        return {"gait_clock": np.stack([np.sin(angle), np.cos(angle)], axis=-1)}

    def _height_scan(self, physics: mjcf.Physics) -> np.ndarray:
        return height_scans([self], LeggedManipulator.read_batch([self._robot], [physics]))[0]

    def _policy_observation(self, physics: mjcf.Physics) -> np.ndarray:
        robot = LeggedManipulator.read_batch([self._robot], [physics])
        return noisy_policy_observations([self], self._policy_observation_parts_batch([self], robot))[0]

    # -- batched step ---------------------------------------------------------------------------------
    @classmethod
    def batched_after_step(
        cls,
        tasks: Sequence["LocomotionTask"],
        physics: Sequence[mjcf.Physics],
        observation_names: Sequence[str],
        reader: "LocomotionStepReader | None" = None,
    ) -> BatchedStepOutput | None:
        """``after_step``, every observable, reward, discount and termination of N envs at once (``reader``:
        :meth:`step_reader`'s of these envs, whose physics have just stepped).

        Bit-identical to calling them env by env; None (nothing done) unless every task is a plain
        ``LocomotionTask`` of one shared config and every name in ``observation_names`` is covered.
        """
        if not cls._can_batch_after_step(tasks, LocomotionTask, observation_names):
            return None
        first = tasks[0]
        commands = _CommandBatch.of(tasks)  # before_step has run: the commands of this step
        timesteps = [task.control_timestep for task in tasks]  # read once: composer's property checks the root entity
        for task, speed, dt in zip(tasks, commands.speed.tolist(), timesteps):
            task._time += dt
            task._commanded_distance += speed * dt
        dt = np.array(timesteps)
        state = cls._state_batch(tasks, physics, commands, control_timesteps=dt, reader=reader)
        state.update(cls._advance_gait_clocks(tasks, state["foot_forces"], commands.speed, state["yaw_rate_cmd"],
                                              state["foot_heights"], control_timesteps=dt))
        terminated = cls._termination_batch(tasks, state)
        action = stack_rows([task._last_action for task in tasks])
        previous_action = stack_rows([task._previous_action for task in tasks])
        terms = cls._reward_terms_batch(tasks, state, action, previous_action, terminated, commands)
        metrics = cls._tracking_metrics_batch(tasks, state, commands)
        cls._record_terms_batch(tasks, terms, metrics)
        base_xy = state["robot"].base_position[:, :2].copy()  # each task keeps a row (a view) of this step's copy
        qvel = state["qvel"]
        for k, (task, env_physics, over) in enumerate(zip(tasks, physics, terminated.tolist())):
            task._terminated = over
            task._previous_qvel = qvel[k]
            task._steps_in_episode += 1
            task._last_base_xy = base_xy[k]
            RobotTask.after_step(task, env_physics, task._random)

        robot = state["robot"]
        # RobotTask.after_step (above) made this step's action every task's previous action.
        parts = cls._policy_observation_parts_batch(tasks, robot, state=state, commands=commands,
                                                    previous_actions=action)
        observations = cls._task_observations_batch(tasks, physics, robot, commands,
                                                    noisy_policy_observations(tasks, parts), state["yaw"],
                                                    state["yaw_rate_cmd"])
        total = rewards.weighted_sum(terms, first._config.reward_weights, first.control_timestep).tolist()
        if first._config.only_positive_rewards:
            total = [max(value, 0.0) for value in total]
        return cls._batched_output(tasks, observation_names, robot, observations, terms, metrics, total,
                                   terminated, terminated.tolist())

    @classmethod
    def step_reader(cls, tasks: Sequence["LocomotionTask"],
                    physics: Sequence[mjcf.Physics]) -> "LocomotionStepReader | None":
        """What :meth:`batched_after_step` reads of these envs' physics, set up once for many steps
        (``RobotTask.step_reader``); for plain ``LocomotionTask``s, as the batched step (a subclass may change it)."""
        return LocomotionStepReader(tasks, physics) if cls is LocomotionTask else None

    @classmethod
    def can_batch_reset_observations(cls, tasks: Sequence["RobotTask"], observation_names: Sequence[str]) -> bool:
        """Where the batched step applies (``RobotTask._can_batch_after_step``): an env's first observation reads its
        own state only (its terrain level from its own curriculum)."""
        return cls._can_batch_after_step(tasks, LocomotionTask, observation_names)

    @classmethod
    def batched_reset_observations(
        cls,
        tasks: Sequence["LocomotionTask"],
        physics: Sequence[mjcf.Physics],
        observation_names: Sequence[str],
        sizing_names: Sequence[str],
    ) -> dict[str, np.ndarray]:
        """The first observations of N envs just initialized (``RobotTask.batched_reset_observations``), from one
        read of the batch."""
        robot = LeggedManipulator.read_batch([task._robot for task in tasks], physics)
        commands = _CommandBatch.of(tasks)
        yaw, heading_error, yaw_rate_cmd = cls._heading_terms(tasks, robot, commands)
        parts = cls._policy_observation_parts_batch(
            tasks, robot, state={"heading_error": heading_error, "yaw_rate_cmd": yaw_rate_cmd}, commands=commands)
        policy_observations = reset_policy_observations(tasks, parts, sizing_names)
        observations = cls._task_observations_batch(tasks, physics, robot, commands, policy_observations, yaw,
                                                    yaw_rate_cmd)
        return cls._named_observations(tasks, observation_names, robot, observations,
                                       *cls._recorded_terms_batch(tasks))

    @staticmethod
    def _task_observations_batch(
        tasks: Sequence["LocomotionTask"], physics: Sequence[mjcf.Physics], robot: RobotStateBatch,
        commands: "_CommandBatch", policy_observations: np.ndarray, yaw: np.ndarray, yaw_rate_cmd: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """The task's observables other than the reward terms and metrics, (N, ...) each, given the (noisy)
        ``policy_observations``, the commands, the trunks' yaw and the yaw-rate commands, (N,) each."""
        observations = {
            "observation": policy_observations,
            "commands/lin_vel": commands.lin_vel,
            "commands/yaw_rate": yaw_rate_cmd[:, None],
            "commands/ee_pos": commands.ee_pos,
            "commands/ee_quat": commands.ee_quat,
            "terrain_level": np.array([[float(task._curriculum.level(task._env_index))] for task in tasks]),
        }
        first = tasks[0]
        if first._config.height_scan:
            observations["height_scan"] = height_scans(tasks, robot, yaw=yaw)
        if first._config.arm_ik_observation:
            observations["commands/arm_ik_action"] = np.stack(
                [task._arm_ik_action(env_physics) for task, env_physics in zip(tasks, physics)])
        return observations


#: Interned soft joint limits (:meth:`LocomotionTask._soft_joint_limits`), by their bytes.
_SOFT_JOINT_LIMITS: dict[tuple[bytes, bytes], tuple[np.ndarray, np.ndarray]] = {}
#: The keys of :meth:`LocomotionTask._state`.
_STATE_KEYS = ("yaw", "heading_error", "yaw_rate_cmd", "base_lin_vel", "base_ang_vel", "projected_gravity",
               "base_height", "foot_heights", "trunk_ground_contact", "leg_ground_contact",
               "qpos", "qvel", "qacc", "torque", "actuated_qvel", "foot_forces", "ee_pos",
               "ee_quat")
#: The gait-clock entries :meth:`LocomotionTask._advance_gait_clocks` adds to a step's state.
_GAIT_KEYS = ("feet_in_contact", "feet_touchdown", "feet_swing_time", "feet_swing_peak", "scheduled_contact")
# Column selections of (N, 20) batches are ``batch.take(columns, axis=1)``: C-ordered like a single env's row, so
# that row sums round as they do env by env (``batch[:, columns]`` is Fortran-ordered; numpy sums its rows in
# another order, and float64 results differ in the last bit).
_ACTUATED = np.array(layout.ACTUATED_INDICES)
_HIP = np.array(layout.HIP_INDICES)
_THIGH = np.array(layout.THIGH_INDICES)
_CALF = np.array(layout.CALF_INDICES)
_LEG = np.array(layout.LEG_INDICES)


def pose_terminations(
    termination: TerminationConfig, projected_gravity: np.ndarray, base_height: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(too low, tilted): the termination tests on the trunk's pose, (N,) bool each, from (N, 3) projected gravity and
    (N,) base heights above the ground under the trunk (the third test, a trunk contact, is ``_state_batch``'s
    ``trunk_ground_contact``)."""
    too_low = np.asarray(base_height) < termination.min_base_height
    tilted = np.arccos(np.clip(-np.asarray(projected_gravity)[:, 2], -1.0, 1.0)) > termination.max_tilt
    return too_low, tilted


def height_scans(tasks: Sequence["LocomotionTask"], robot: RobotStateBatch, yaw: np.ndarray | None = None) -> np.ndarray:
    """(N, :data:`HEIGHT_SCAN_SIZE`): each env's trunk height above the ground at :data:`HEIGHT_SCAN_OFFSETS`, the
    offsets turned by the trunk's yaw (``yaw``: (N,), computed from ``robot`` when not given)."""
    yaw = yaw_from_rotation(robot.rotation) if yaw is None else yaw
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    forward, left = HEIGHT_SCAN_OFFSETS[:, 0], HEIGHT_SCAN_OFFSETS[:, 1]
    base = robot.base_position
    x = base[:, 0:1] + cos * forward - sin * left
    y = base[:, 1:2] + sin * forward + cos * left
    return base[:, 2:3] - _ground_heights(tasks, x, y)


class LocomotionStepReader:
    """What a stage-1 step reads of the physics of a fixed set of N envs (the robots' state, the ground contacts),
    set up once for many steps (``RobotTask.step_reader``): the robots in one gather, the contact questions looked up
    once. Its owner replaces it when an env's ``MjData`` is replaced (a recompile)."""

    def __init__(self, tasks: Sequence["LocomotionTask"], physics: Sequence[mjcf.Physics]) -> None:
        self.robot = RobotStateGather([task._robot for task in tasks], physics)
        self._datas = self.robot.datas
        self._questions = [task._contact_questions(env_physics, data)
                           for task, env_physics, data in zip(tasks, physics, self._datas)]

    def read(self) -> tuple[RobotStateBatch, np.ndarray]:
        """(the robots' state, (N, 2) bool trunk-ground and leg-ground contacts) now, as the physics are."""
        return self.robot.read(), ContactQuestions.answer_batch(self._datas, self._questions)


def ground_contacts_batch(tasks: Sequence["LocomotionTask"], physics: Sequence[mjcf.Physics]) -> np.ndarray:
    """(N, 2) bool: :meth:`LocomotionTask._ground_contacts` of every env (trunk-ground, leg-ground)."""
    datas = [env_physics.data.ptr for env_physics in physics]
    questions = [task._contact_questions(env_physics, data) for task, env_physics, data in zip(tasks, physics, datas)]
    return ContactQuestions.answer_batch(datas, questions)


def _ground_heights(tasks: Sequence["LocomotionTask"], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``task.terrain.height_at(x[k], y[k])`` of every env (``x``, ``y``: (N,) or (N, points) world coordinates).

    Envs whose arenas hold the same heights (same terrain config and seed, the default) share one
    vectorized query; the content comparison runs only when an arena's height map changes.
    """
    heights = np.empty(np.shape(x))  # (N,) or (N, points)
    groups: dict[int, list[int]] = {}
    representatives: dict[int, TerrainArena] = {}
    for k, task in enumerate(tasks):
        arena = task._terrain
        cached = getattr(task, "_ground_twin", None)
        # (own height map, twin arena, twin's height map) stays valid while neither map is replaced.
        if cached is not None and cached[0] is arena.height_map and cached[1].height_map is cached[2]:
            twin = cached[1]
        else:
            twin = next((rep for rep in representatives.values() if _same_ground(rep, arena)), arena)
            task._ground_twin = (arena.height_map, twin, twin.height_map)
        representatives.setdefault(id(twin), twin)
        groups.setdefault(id(twin), []).append(k)
    for key, members in groups.items():
        heights[members] = representatives[key].height_at(x[members], y[members])
    return heights


def _same_ground(a: TerrainArena, b: TerrainArena) -> bool:
    """Whether two arenas answer ``height_at`` identically everywhere."""
    return a is b or (
        a.floor_height == b.floor_height
        and a.height_map.config == b.height_map.config
        and np.array_equal(a.height_map.heights, b.height_map.heights)
    )


def _row(value: np.ndarray, k: int):
    """Row ``k`` of a batched value: a float for per-env scalars, an array otherwise."""
    return float(value[k]) if value.ndim == 1 else value[k]


@dataclass(frozen=True)
class _CommandBatch:
    """The current commands of several tasks, stacked."""

    lin_vel: np.ndarray  # (N, 2)
    heading: np.ndarray  # (N,)
    ee_pos: np.ndarray  # (N, 3)
    ee_quat: np.ndarray  # (N, 4)
    speed: np.ndarray  # (N,) LocomotionCommand.speed, per env

    @classmethod
    def of(cls, tasks: Sequence["LocomotionTask"]) -> "_CommandBatch":
        """Stacks ``task.command`` of every task."""
        commands = [task._command for task in tasks]
        lin_vel = stack_rows([c.lin_vel for c in commands])
        return cls(
            lin_vel=lin_vel,
            heading=np.array([c.heading for c in commands], dtype=np.float64),
            ee_pos=stack_rows([c.ee_pos for c in commands]),
            ee_quat=stack_rows([c.ee_quat for c in commands]),
            speed=planar_speed(lin_vel),
        )


# ---------------------------------------------------------------------- shared with stage 2 (cart pushing)
# The reward terms, metrics and observation parts both stages compute the same way, over N envs
# (leading axis); :mod:`pamp.tasks.cart_pushing` tracks the cart where stage 1 tracks the base.


@dataclass(frozen=True)
class TrackingBatch:
    """What the tracking reward terms and metrics compare, for N envs: commands and measured values."""

    lin_vel_cmd: np.ndarray  # (N, 2)
    lin_vel: np.ndarray  # (N, 2)
    yaw_rate_cmd: np.ndarray  # (N,)
    yaw_rate: np.ndarray  # (N,)
    heading_error: np.ndarray  # (N,) wrapped, target - measured
    ee_pos_cmd: np.ndarray  # (N, 3)
    ee_pos: np.ndarray  # (N, 3)
    ee_quat_cmd: np.ndarray  # (N, 4)
    ee_quat: np.ndarray  # (N, 4)


def kernel_sharpness(sharpness: Mapping[str, float | np.ndarray], term: str) -> float | np.ndarray:
    """The k of tracking term ``term``: ``sharpness``'s entry, else the paper's."""
    return sharpness.get(term, rewards.PAPER_TRACKING_SHARPNESS[term])


def tracking_terms(
    tracking: TrackingBatch, sharpness: Mapping[str, float | np.ndarray] = rewards.PAPER_TRACKING_SHARPNESS
) -> dict[str, np.ndarray]:
    """The five tracking reward terms, (N,) each; kernels missing from ``sharpness`` keep the paper's k (a kernel's k
    may be (N,), one per env)."""

    def sharp(term: str) -> float | np.ndarray:
        return kernel_sharpness(sharpness, term)

    return {
        "track_lin_vel": rewards.track_lin_vel(tracking.lin_vel_cmd, tracking.lin_vel, k=sharp("track_lin_vel")),
        "track_yaw_rate": rewards.track_yaw_rate(tracking.yaw_rate_cmd, tracking.yaw_rate, k=sharp("track_yaw_rate")),
        "track_heading": rewards.track_heading(tracking.heading_error, k=sharp("track_heading")),
        "track_ee_pos": rewards.track_ee_pos(tracking.ee_pos_cmd, tracking.ee_pos, k=sharp("track_ee_pos")),
        "track_ee_ori": rewards.track_ee_ori(tracking.ee_quat_cmd, tracking.ee_quat),
    }


def row_norms(vectors: np.ndarray) -> np.ndarray:
    """Euclidean norm of each row of ``(N, d)``: a sum over each row alone, so any N rounds alike."""
    return np.sqrt(np.sum(vectors * vectors, axis=-1))


def tracking_metrics(tracking: TrackingBatch) -> dict[str, np.ndarray]:
    """The paper's evaluation errors (:data:`TRACKING_METRICS`), (N,) each."""
    return {
        "lin_vel_error": row_norms(tracking.lin_vel_cmd - tracking.lin_vel),
        "ang_vel_error": np.abs(tracking.yaw_rate_cmd - tracking.yaw_rate),
        "heading_error": np.abs(tracking.heading_error),
        "ee_pos_error": row_norms(tracking.ee_pos_cmd - tracking.ee_pos),
        "ee_ori_error": quat_distance(tracking.ee_quat_cmd, tracking.ee_quat),
    }


def shared_regularization_terms(
    state: Mapping[str, np.ndarray],
    action: np.ndarray,
    previous_action: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    command_speed: np.ndarray,
    terminated: np.ndarray,
) -> dict[str, np.ndarray]:
    """The non-tracking terms of both stages' rewards, (N,) each.

    ``state`` holds (N, ...) ``qpos``, ``qvel``, ``qacc``, ``torque``, ``actuated_qvel``,
    ``projected_gravity`` and ``foot_forces``; ``lower``/``upper`` are the soft joint limits, (N, 20) or one (20,)
    pair for all.
    """
    qpos = state["qpos"]
    return {
        "action_rate": rewards.action_rate(action, previous_action),
        "torque": rewards.squared_norm(state["torque"]),
        "joint_acc": rewards.squared_norm(state["qacc"]),
        "joint_vel": rewards.squared_norm(state["qvel"]),
        "mechanical_power": rewards.mechanical_power(state["torque"], state["actuated_qvel"]),
        "joint_limit": rewards.joint_limit(qpos, lower, upper),
        "hip_deviation": rewards.squared_norm(qpos.take(_HIP, axis=1)),
        "flat_orientation": rewards.flat_orientation(state["projected_gravity"]),
        "foot_contact_force": rewards.foot_contact_force(state["foot_forces"]),
        "stand_still": rewards.stand_still((qpos - layout.DEFAULT_JOINT_POS).take(_LEG, axis=1), command_speed),
        "termination": np.asarray(terminated, dtype=np.float64),
    }


def control_timesteps_of(tasks: Sequence[RobotTask], given: np.ndarray | None = None) -> np.ndarray:
    """(N,) s: ``given`` (a step's batch has read them once already), else each task's ``control_timestep``."""
    return given if given is not None else np.array([task.control_timestep for task in tasks])


def robot_state_batch(tasks: Sequence[RobotTask], robot: RobotStateBatch,
                      control_timesteps: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The robot quantities both stages' rewards, metrics and terminations read, stacked over envs.

    The joint accelerations difference the joint velocities with each task's ``_previous_qvel`` over
    ``control_timesteps`` ((N,) s, read from the tasks when not given).
    """
    dt = control_timesteps_of(tasks, control_timesteps)[:, None]
    previous_qvel = stack_rows([task._previous_qvel for task in tasks])
    return {
        "base_lin_vel": robot.velocimeter,
        "base_ang_vel": robot.gyro,
        "projected_gravity": -robot.rotation[:, 2, :],
        "qpos": robot.qpos,
        "qvel": robot.qvel,
        "qacc": (robot.qvel - previous_qvel) / dt,
        "torque": robot.torque,
        "actuated_qvel": robot.qvel.take(_ACTUATED, axis=1),
        "foot_forces": robot.foot_force,
        "ee_pos": robot.ee_pos,
        "ee_quat": robot.ee_quat,
    }


def proprioception_parts(tasks: Sequence[RobotTask], robot: RobotStateBatch,
                         previous_actions: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The robot-state components of the policy observation (both stages' layouts), stacked over envs
    (``previous_actions``: the tasks' ``previous_action`` rows, (N, 19), where the caller has them stacked)."""
    return {
        "joint_pos": robot.qpos - layout.DEFAULT_JOINT_POS,
        "joint_vel": robot.qvel,
        "projected_gravity": -robot.rotation[:, 2, :],
        "base_ang_vel": robot.gyro,
        "prev_action": (previous_actions if previous_actions is not None
                        else stack_rows([task.previous_action for task in tasks])),
    }


def noisy_policy_observations(tasks: Sequence[RobotTask], parts: Mapping[str, np.ndarray]) -> np.ndarray:
    """The (noisy) policy observations of several envs sharing one config, (N, layout size).

    Each task has an ``observation_layout``, ``_config.observation_noise``, ``_random`` (its episode's
    random state), ``_heading_noise`` and ``_noise_scale`` (the layout's noise, heading entries zeroed); with a
    ``_history`` (:class:`ProprioHistory` of the layout) and, with a history in it, ``_steps_in_episode``.
    """
    first = tasks[0]
    layout_ = first.observation_layout
    history = first._history  # where the layout's history goes and comes from, resolved once per task
    if history.steps:  # filled in last, from the observations before this one (already noised)
        parts = {**parts, HISTORY_COMPONENT_NAME: np.zeros((len(tasks), history.size))}
    if not first._config.observation_noise:
        observation = layout_.assemble(parts)
    else:
        # Each env draws from its own random state, in the single-env order: heading, then the vector, as
        # uniform(-1, 1) then uniform(-1, 1, size=n) would, in one call per env: numpy's uniform(-1, 1, size) is
        # -1 + 2 * random_sample(size), bit for bit, and random_sample costs half the call.
        # The history (last in the layout) draws nothing, so the entries before it are noised as without it.
        noised = layout_.size - history.size
        samples = np.empty((len(tasks), 1 + noised))
        for k, task in enumerate(tasks):
            samples[k] = task._random.random_sample(1 + noised)
        draws = -1.0 + 2.0 * samples
        heading_draws, vector_draws = draws[:, 0], draws[:, 1:]
        # The heading command is noised as an angle, before its sine/cosine encoding.
        heading = parts["heading_cmd"]
        angle = np.arctan2(heading[:, 0], heading[:, 1]) + heading_draws * first._heading_noise
        parts = {**parts, "heading_cmd": np.stack([np.sin(angle), np.cos(angle)], axis=-1)}
        observation = layout_.assemble(parts)
        observation[:, :noised] += vector_draws * first._noise_scale[:noised]
    if history.steps:
        for k, task in enumerate(tasks):
            observation[k, history.columns] = task._history.observe(observation[k, history.sources],
                                                                    task._steps_in_episode)
    return observation


def reset_policy_observations(tasks: Sequence[RobotTask], parts: Mapping[str, np.ndarray],
                              sizing_names: Sequence[str]) -> np.ndarray:
    """:func:`noisy_policy_observations` of envs just reset, as composer's updater reset evaluates the observable:
    once more before, the result unused, where ``"observation"`` is in its sizing pass (``sizing_names``).

    Of the tasks' observables only the policy observation draws random numbers (its noise), so this leaves every
    env's random state, and its history (keyed by the episode's step: filled from the second evaluation), as the
    env-by-env observables do.
    """
    if "observation" in sizing_names:
        noisy_policy_observations(tasks, parts)
    return noisy_policy_observations(tasks, parts)


class ProprioHistory:
    """One env's last observed :data:`~pamp.tasks.observation_layout.HISTORY_SOURCES` rows, oldest first, for an
    observation ``layout`` (which may hold no history: then ``steps`` is 0 and nothing is kept).

    :meth:`observe` is keyed by the episode's step count, so an observation evaluated twice in one step
    (composer evaluates the first one of an episode twice, with fresh noise each time) does not shift the
    history twice, and the history of a first observation always repeats the observation returned last.
    """

    def __init__(self, layout: ObservationLayout) -> None:
        self.steps = history_steps(layout)
        self.size = self.steps * HISTORY_STEP_SIZE  # entries at the end of the layout
        # Resolved here, not on every step: the history's columns and the columns each of its rows repeats.
        self.columns = layout.slice(HISTORY_COMPONENT_NAME) if self.steps else None
        self.sources = history_source_indices(layout) if self.steps else None
        self.clear()

    def clear(self) -> None:
        """Forgets the episode's past (a reset)."""
        self._rows: np.ndarray | None = None
        self._pending: np.ndarray | None = None  # this step's row, part of the history from the next step on
        self._step = -1
        self._padded = False  # the rows are the padding of this step's own observation

    def observe(self, current: np.ndarray, step: int) -> np.ndarray:
        """The history part of step ``step``'s observation (flat), given its own ``current`` row."""
        if self._rows is None or (self._padded and step == self._step):
            # An episode's first observation: the past is taken to look like the present.
            self._rows, self._padded = np.tile(current, (self.steps, 1)), True
        elif step != self._step:
            self._rows, self._padded = np.concatenate([self._rows[1:], self._pending[None]]), False
        self._pending, self._step = current.copy(), step
        return self._rows.ravel()

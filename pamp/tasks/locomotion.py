"""Stage-1 MDP: randomized-terrain locomotion with base-velocity, heading and end-effector commands.

The paper's section "Robust Locomotion Policy for Motion Prior Generation": the 77-d observation
of :mod:`pamp.tasks.observation_layout`, the command table of :mod:`pamp.tasks.commands`, the
domain randomization of :mod:`pamp.tasks.randomization`, the terrain of :mod:`pamp.arenas`, and
the stage-1 reward below (every term reported separately under ``reward_terms/NAME``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from pamp import physics as pamp_physics
from pamp.arenas import TerrainArena, TerrainConfig, TerrainCurriculum
from pamp.robots import layout
from pamp.tasks import rewards
from pamp.tasks.base import SPAWN_HEIGHT, RobotTask, set_ground_collision
from pamp.tasks.commands import CommandConfig, LocomotionCommand, heading_yaw_rate, sample_command
from pamp.tasks.geometry import quat_distance, wrap_angle, yaw_from_rotation
from pamp.tasks.observation_layout import LOCOMOTION_OBSERVATION, ObservationLayout
from pamp.tasks.randomization import DomainRandomizer, RandomizationConfig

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
    #: Clip the total reward at zero (legged_gym's ``only_positive_rewards``). Early in training the
    #: penalties of a jerky policy outweigh the tracking reward; with the paper's small termination
    #: weight (-1) a negative per-step reward would teach the policy to fall as early as possible.
    #: The terms are still reported unclipped under ``reward_terms``.
    only_positive_rewards: bool = True

    def __post_init__(self) -> None:
        if self.episode_length <= 0:
            raise ValueError(f"episode_length={self.episode_length} must be positive")
        unknown = sorted(set(self.reward_weights) - set(LOCOMOTION_REWARD_WEIGHTS))
        if unknown:
            raise ValueError(f"reward_weights has unknown terms {unknown}; valid: {sorted(LOCOMOTION_REWARD_WEIGHTS)}")
        if not 0 < self.soft_joint_limit <= 1:
            raise ValueError(f"soft_joint_limit={self.soft_joint_limit} must be in (0, 1]")


class LocomotionTask(RobotTask):
    """The stage-1 composer task (one environment; batch several with :func:`make_locomotion_env`)."""

    observation_layout: ObservationLayout = LOCOMOTION_OBSERVATION

    def __init__(
        self,
        config: LocomotionConfig | None = None,
        physics_config: str | pamp_physics.PhysicsConfig = "training",
        terrain_seed: int = 0,
        env_index: int = 0,
        num_envs: int = 1,
    ) -> None:
        """``env_index`` of ``num_envs`` picks this env's terrain column (types in their proportions)."""
        if not 0 <= env_index < num_envs:
            raise ValueError(f"env_index={env_index} must lie in [0, num_envs={num_envs})")
        self._env_index = env_index
        self._config = config if config is not None else LocomotionConfig()
        arena = TerrainArena(config=self._config.terrain, seed=terrain_seed)
        set_ground_collision(arena.ground_geoms)
        super().__init__(arena=arena, physics_config=physics_config)
        self._terrain = arena
        self._curriculum = TerrainCurriculum(
            self._config.terrain, num_envs=num_envs, max_initial_level=self._config.max_initial_terrain_level, seed=terrain_seed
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
        robot_obs = self._robot.observables
        for obs in (robot_obs.ee_pos, robot_obs.ee_quat, robot_obs.base_lin_vel, robot_obs.base_height,
                    robot_obs.foot_contact_force):
            obs.enabled = True
        self._task_observables = {"observation": observable.Generic(self._policy_observation)}
        for name in LOCOMOTION_REWARD_WEIGHTS:
            self._task_observables[f"reward_terms/{name}"] = observable.Generic(
                lambda physics, name=name: np.array([self._terms[name]])
            )
        for name in TRACKING_METRICS:
            self._task_observables[f"metrics/{name}"] = observable.Generic(
                lambda physics, name=name: np.array([self._metrics[name]])
            )
        self._task_observables["commands/lin_vel"] = observable.Generic(lambda physics: self._command.lin_vel.copy())
        self._task_observables["commands/yaw_rate"] = observable.Generic(
            lambda physics: np.array([self._yaw_rate_command(physics)])
        )
        self._task_observables["commands/ee_pos"] = observable.Generic(lambda physics: self._command.ee_pos.copy())
        self._task_observables["commands/ee_quat"] = observable.Generic(lambda physics: self._command.ee_quat.copy())
        self._task_observables["terrain_level"] = observable.Generic(
            lambda physics: np.array([float(self._curriculum.levels[self._env_index])])
        )
        for obs in self._task_observables.values():
            obs.enabled = True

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
        level, column = self._curriculum.tile(self._env_index)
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
        self._previous_qvel = np.array(physics.bind(self._robot.joints).qvel)
        self._terms = {name: 0.0 for name in LOCOMOTION_REWARD_WEIGHTS}
        self._metrics = {name: 0.0 for name in TRACKING_METRICS}
        self._terminated = False
        self._episode_started = True
        self._steps_in_episode = 0
        self._last_base_xy = self._spawn_xy.copy()

    def before_step(self, physics: mjcf.Physics, action: np.ndarray, random_state: np.random.RandomState) -> None:
        """Resamples commands when due, then sets the PD targets."""
        if self._time >= self._next_resample:
            yaw = float(yaw_from_rotation(self._robot.base_rotation(physics)))
            self._command = sample_command(self._config.commands, yaw, random_state)
            self._next_resample = self._time + random_state.uniform(*self._config.commands.resampling_time)
        super().before_step(physics, action, random_state)

    def after_step(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Computes reward terms, metrics and terminations for this control step."""
        dt = self.control_timestep
        self._time += dt
        self._commanded_distance += self._command.speed * dt
        state = self._state(physics)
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
    def _yaw_rate_command(self, physics: mjcf.Physics) -> float:
        yaw = float(yaw_from_rotation(self._robot.base_rotation(physics)))
        return heading_yaw_rate(self._config.commands, self._command.heading, yaw)

    def _state(self, physics: mjcf.Physics) -> dict[str, np.ndarray]:
        """The quantities the reward, the metrics and the terminations read."""
        robot = self._robot
        rotation = robot.base_rotation(physics)
        yaw = float(yaw_from_rotation(rotation))
        base_pos = robot.base_position(physics)
        ee_pos, ee_quat = robot.ee_pose_in_base(physics)
        qvel = robot.joint_velocities(physics)
        actuated = list(layout.ACTUATED_INDICES)
        return {
            "yaw": yaw,
            "heading_error": float(wrap_angle(self._command.heading - yaw)),
            "yaw_rate_cmd": heading_yaw_rate(self._config.commands, self._command.heading, yaw),
            "base_lin_vel": robot.base_linear_velocity(physics),
            "base_ang_vel": robot.base_angular_velocity(physics),
            "projected_gravity": -rotation[2, :],
            "base_height": base_pos[2] - float(self._terrain.height_at(base_pos[0], base_pos[1])),
            "qpos": robot.joint_positions(physics),
            "qvel": qvel,
            "qacc": (qvel - self._previous_qvel) / self.control_timestep,
            "torque": np.array(physics.bind(robot.actuators).force),
            "actuated_qvel": qvel[actuated],
            "foot_forces": robot.foot_contact_forces(physics),
            "ee_pos": ee_pos,
            "ee_quat": ee_quat,
        }

    def _reward_terms(
        self, state: Mapping[str, np.ndarray], action: np.ndarray, previous_action: np.ndarray, dt: float
    ) -> dict[str, float]:
        """Every stage-1 reward term (unweighted)."""
        cfg = self._config
        cmd = self._command
        qpos = state["qpos"]
        lower, upper = self._soft_joint_limits()
        terms = {
            "track_lin_vel": rewards.track_lin_vel(cmd.lin_vel, state["base_lin_vel"][:2]),
            "track_yaw_rate": rewards.track_yaw_rate(state["yaw_rate_cmd"], state["base_ang_vel"][2]),
            "track_heading": rewards.track_heading(state["heading_error"]),
            "track_ee_pos": rewards.track_ee_pos(cmd.ee_pos, state["ee_pos"]),
            "track_ee_ori": rewards.track_ee_ori(cmd.ee_quat, state["ee_quat"]),
            "action_rate": rewards.action_rate(action, previous_action),
            "torque": rewards.squared_norm(state["torque"]),
            "joint_acc": rewards.squared_norm(state["qacc"]),
            "joint_vel": rewards.squared_norm(state["qvel"]),
            "mechanical_power": rewards.mechanical_power(state["torque"], state["actuated_qvel"]),
            "joint_limit": rewards.joint_limit(qpos, lower, upper),
            "hip_deviation": rewards.squared_norm(qpos[list(layout.HIP_INDICES)]),
            "flat_orientation": rewards.flat_orientation(state["projected_gravity"]),
            "base_height": rewards.base_height(state["base_height"], layout.NOMINAL_BASE_HEIGHT),
            "thigh_posture": rewards.posture_deadband(qpos[list(layout.THIGH_INDICES)], *cfg.thigh_posture),
            "calf_posture": rewards.posture_deadband(qpos[list(layout.CALF_INDICES)], *cfg.calf_posture),
            "foot_contact_force": rewards.foot_contact_force(state["foot_forces"]),
            "stand_still": rewards.stand_still(
                (qpos - layout.DEFAULT_JOINT_POS)[list(layout.LEG_INDICES)], cmd.speed
            ),
            "termination": float(self._terminated),
        }
        return {name: float(value) for name, value in terms.items()}

    def _soft_joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "_joint_limits"):
            ranges = np.array([self._robot._joint_range(j) for j in self._robot.joints])
            centre = ranges.mean(axis=1)
            half = 0.5 * (ranges[:, 1] - ranges[:, 0]) * self._config.soft_joint_limit
            self._joint_limits = (centre - half, centre + half)
        return self._joint_limits

    def _tracking_metrics(self, state: Mapping[str, np.ndarray]) -> dict[str, float]:
        """The paper's evaluation errors for this step."""
        cmd = self._command
        return {
            "lin_vel_error": float(np.linalg.norm(cmd.lin_vel - state["base_lin_vel"][:2])),
            "ang_vel_error": float(abs(state["yaw_rate_cmd"] - state["base_ang_vel"][2])),
            "heading_error": float(abs(state["heading_error"])),
            "ee_pos_error": float(np.linalg.norm(cmd.ee_pos - state["ee_pos"])),
            "ee_ori_error": float(quat_distance(cmd.ee_quat, state["ee_quat"])),
        }

    def _check_termination(self, physics: mjcf.Physics, state: Mapping[str, np.ndarray]) -> bool:
        cfg = self._config.termination
        if state["base_height"] < cfg.min_base_height:
            return True
        if np.arccos(np.clip(-state["projected_gravity"][2], -1.0, 1.0)) > cfg.max_tilt:
            return True
        return self._trunk_touches_ground(physics)

    def _trunk_touches_ground(self, physics: mjcf.Physics) -> bool:
        if not hasattr(self, "_trunk_ids"):
            self._trunk_ids = np.array(physics.bind(self._robot.trunk_geoms).element_id)
            self._ground_ids = np.array(physics.bind(self._terrain.ground_geoms).element_id)
        contact = physics.data.contact
        if len(contact) == 0:
            return False
        g1, g2 = np.asarray(contact.geom1), np.asarray(contact.geom2)
        trunk_ground = (np.isin(g1, self._trunk_ids) & np.isin(g2, self._ground_ids)) | (
            np.isin(g2, self._trunk_ids) & np.isin(g1, self._ground_ids)
        )
        return bool(trunk_ground.any())

    # -- policy observation -------------------------------------------------------------------------
    def policy_observation_parts(self, physics: mjcf.Physics) -> dict[str, np.ndarray]:
        """Noise-free components of the 77-d observation, by layout name."""
        robot = self._robot
        yaw = float(yaw_from_rotation(robot.base_rotation(physics)))
        heading_error = float(wrap_angle(self._command.heading - yaw))
        return {
            "joint_pos": robot.joint_positions(physics) - layout.DEFAULT_JOINT_POS,
            "joint_vel": robot.joint_velocities(physics),
            "projected_gravity": robot.projected_gravity(physics),
            "base_ang_vel": robot.base_angular_velocity(physics),
            "lin_vel_cmd": self._command.lin_vel,
            "yaw_rate_cmd": np.array([heading_yaw_rate(self._config.commands, self._command.heading, yaw)]),
            "heading_cmd": np.array([np.sin(heading_error), np.cos(heading_error)]),
            "ee_pos_cmd": self._command.ee_pos,
            "ee_quat_cmd": self._command.ee_quat,
            "prev_action": self._previous_action,
        }

    def _policy_observation(self, physics: mjcf.Physics) -> np.ndarray:
        parts = self.policy_observation_parts(physics)
        if self._config.observation_noise:
            # The heading command is noised as an angle, before its sine/cosine encoding.
            angle = np.arctan2(*parts["heading_cmd"]) + self._random.uniform(-1, 1) * self._heading_noise
            parts["heading_cmd"] = np.array([np.sin(angle), np.cos(angle)])
            vector = self.observation_layout.assemble(parts)
            return vector + self._random.uniform(-1.0, 1.0, size=vector.shape) * self._noise_scale
        return self.observation_layout.assemble(parts)

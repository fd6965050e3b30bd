"""Stage-2 MDP: pushing the shopping cart with the gripper closed on its handle, on flat ground.

The paper's section "Loco-Manipulation Policy with Partial Adversarial Motion Priors": the task
reward (its commented-out full reward ``eq:full_reward``, every term reported separately under
``reward_terms/NAME``), a curriculum from straight-line pushing with short episodes to curved
pushing with long ones, and the stage-1 domain randomization plus the cart's mass and wheel
damping. Terrain is removed (flat floor), as in the paper.

Commands are for the **cart**: forward speed v in {0} U [0.1, 1.0] m/s and yaw rate w in
[-0.8, 0.8] rad/s (the ranges of :mod:`pamp.control.config`, shared with the Stanley controller),
plus a heading target that integrates the yaw-rate command (see :class:`CartCommand`). Commands
are sampled, or taken each control step from an external :class:`pamp.control.CommandSource`
(:meth:`CartPushingTask.set_command_source`), the path-tracking interface.

Observation (:data:`CART_OBSERVATION`, 83 entries) = the stage-1 77-d layout, read for the cart,
plus the cart state relative to the robot (the paper assumes reliable cart position estimation):

====================  =======  ====  ============================================================
component             indices  size  meaning in stage 2
====================  =======  ====  ============================================================
joint_pos             0:20     20    as stage 1
joint_vel             20:40    20    as stage 1
projected_gravity     40:43    3     as stage 1
base_ang_vel          43:46    3     as stage 1
lin_vel_cmd           46:48    2     (v_cmd, 0): cart forward-speed command
yaw_rate_cmd          48:49    1     cart yaw-rate command
heading_cmd           49:51    2     sin, cos of (heading target - cart yaw)
ee_pos_cmd            51:54    3     grasp point on the handle, trunk frame
ee_quat_cmd           54:58    4     grasp orientation on the handle, trunk frame (w, x, y, z)
prev_action           58:77    19    as stage 1
cart_pos              77:79    2     cart frame origin - trunk, in the robot's heading frame (m)
cart_yaw              79:81    2     sin, cos of (cart yaw - robot yaw)
cart_vel              81:83    2     cart forward speed (m/s), cart yaw rate (rad/s)
====================  =======  ====  ============================================================

Noise on the cart entries (the paper gives none): 0.02 m, 0.05 and 0.1 (m/s, rad/s), a
position estimate's and the base velocity command's scale.

Grasp. The WidowX AI jaws close along the gripper's y axis, which the default arm pose (roll pi/2)
points up: the jaws close on the horizontal bar from above and below. The bar sits between the
finger pads, between the palm (its face at 0.081 m along the gripper's approach axis x in Menagerie's
``link_6``) and the fingertip hooks (from 0.141 m; their gap is 2 q, narrower than the 22 mm bar for
any q below 11 mm): pushing and pulling along the approach axis are held by form, only sideways
(along the bar) and twisting loads by friction. The grasp point is therefore the bar centre
:data:`GRASP_DEPTH` behind the tip site ``ee_gripper_link`` (0.156 m). The handle contact gets
condim 4 (:data:`HANDLE_CONDIM`): see the constant for what it does and does not buy.

Reset. The robot stands in its settled stance (simulated once, nominal parameters) plus the
randomized leg offsets, lowest foot on the floor, at a random yaw; the cart stands in front, its
handle at a pose drawn from :class:`GraspResetConfig`. A damped Gauss-Newton IK on MuJoCo's site
Jacobian puts the tip on the grasp pose, the carriages close until their pads touch the bar, and
the arm's PD targets carry gravity compensation, so :attr:`CartPushingTask.holding_action` holds
the handle standing still (tests/test_cart_pushing.py: 3 s, randomized).

Pushing force. Rolling the cart at v against its wheel damping d takes 4 d v / r^2 (r = 0.04 m):
12.5 N at 1 m/s with the nominal 0.005 N m s/rad, 50 N at the sweep's 0.02 (a 3 N push has a
terminal speed of only 0.24 m/s). The 19 kg robot's feet give at least 37 N of traction at the
lowest randomized friction (0.2) and the arm pushes along its approach axis by form closure, so
1 m/s is feasible with the nominal cart; no change to the cart was needed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields
from typing import Any, Callable, ClassVar, Mapping, Sequence

import mujoco
import numpy as np
from dm_control import mjcf

from pamp import physics as pamp_physics
from pamp.control.config import V_CMD_MAX, V_CMD_MIN, YAW_RATE_CMD_MAX, YAW_RATE_CMD_MIN, CartPose
from pamp.props.cart import DEFAULT_WHEEL_DAMPING, FRAME_HALF_WIDTH, HANDLE_X, REAR_AXLE_X, ShoppingCart
from pamp.robots import LeggedManipulator, layout
from pamp.robots.legged_manipulator import RobotStateBatch, RobotStateGather
from pamp.tasks import rewards
from pamp.tasks.validation import check_interval
from pamp.tasks.base import (SPAWN_HEIGHT, BatchedStepOutput, ContactPairs, ContactQuestions, RobotTask, make_floor,
                             stack_rows)
from pamp.tasks.geometry import quat_conjugate, quat_from_euler, quat_multiply, wrap_angle, yaw_from_rotation
from pamp.tasks.locomotion import (
    TRACKING_METRICS,
    TerminationConfig,
    TrackingBatch,
    ProprioHistory,
    control_timesteps_of,
    noisy_policy_observations,
    pose_terminations,
    proprioception_parts,
    reset_policy_observations,
    robot_state_batch,
    shared_regularization_terms,
    tracking_metrics,
    tracking_terms,
)
from pamp.tasks.observation_layout import LOCOMOTION_OBSERVATION, ObservationComponent, ObservationLayout
from pamp.tasks.randomization import DomainRandomizer, RandomizationConfig

#: Stage-2 task reward weights: the paper's commented-out full reward (eq:full_reward) for every
#: term it weights. Three terms of the typeset r_task have no weight there; ours:
#: ``foot_contact_force`` and ``mechanical_power`` keep their stage-1 weights (same terms, same
#: scale), ``gripper_closure`` (exp(-40 q_grip), ~0.8 with the bar clamped) gets 10, the
#: weight of its sibling arm-tracking term ``track_ee_ori``.
CART_REWARD_WEIGHTS: dict[str, float] = {
    "track_lin_vel": 65.0,
    "track_yaw_rate": 7.5,
    "track_heading": 6.0,
    "track_ee_pos": 20.0,
    "track_ee_ori": 10.0,
    "termination": -1.0,
    "action_rate": -0.35,
    "torque": -5.0e-6,
    "joint_acc": -1.0e-5,
    "vertical_velocity": -1.0,
    "hip_deviation": -2.0,
    "joint_limit": -0.025,
    "joint_vel": -5.0e-5,
    "flat_orientation": 5.0,
    "stand_still": -0.4,
    "feet_slide": -0.25,
    "arm_joint_vel": -0.25,
    "cart_height": -5.0,
    "foot_contact_force": -0.01,
    "mechanical_power": -2.0e-5,
    "gripper_closure": 10.0,
}

#: Per-step evaluation metrics: the stage-1 tracking errors (for the cart) plus the grasp and survival.
CART_METRICS: tuple[str, ...] = TRACKING_METRICS + ("gripper_handle_contact", "survival")

#: The failures that end an episode early (``CartPushingTask.termination_reason``).
TERMINATION_REASONS: tuple[str, ...] = ("robot_fall", "grasp_lost", "cart_tipped")

#: The stage-2 policy observation (83 entries; the table in the module docstring).
CART_OBSERVATION: ObservationLayout = LOCOMOTION_OBSERVATION.extend(
    ObservationComponent("cart_pos", 2, 0.02),
    ObservationComponent("cart_yaw", 2, 0.05),
    ObservationComponent("cart_vel", 2, 0.1),
)

#: Bar centre behind the gripper tip site along the approach axis (m): midway between the palm
#: face (0.081 + bar radius) and the fingertip hooks (0.141 - bar radius) of Menagerie's link_6.
GRASP_DEPTH = 0.045
#: Where the bar centre may be, along the approach axis from the tip site (m), for the bar to count
#: as between the jaws: from the palm face (-0.075) to the fingertip hooks (-0.015).
JAW_REGION = (-0.075, -0.015)
#: Distance of each jaw's pad face from the gripper's centre plane with the carriages shut (m):
#: Menagerie's pads sit 0.01436 m inboard of their carriage (at +-0.023 m), 0.005 m half-thick.
JAW_FACE_OFFSET = 0.023 - 0.01436 - 0.005
#: Half-length of the handle bar (m): the gripper past it has slid off the end.
HANDLE_HALF_LENGTH = FRAME_HALF_WIDTH
#: Gripper orientation in the handle frame (x forward, y along the bar, z up): roll pi/2, so the
#: jaw axis (gripper y) is vertical and the approach axis (gripper x) points forward.
GRASP_QUAT: np.ndarray = quat_from_euler(np.pi / 2, 0.0, 0.0)
GRASP_QUAT.setflags(write=False)
#: Contact dimensionality of the handle (MuJoCo uses the larger condim of a pair, so this sets the
#: finger-handle contacts). condim 4 adds torsional friction about the contact normal, i.e. about the
#: vertical jaw axis, which condim 3 lacks entirely. Measured (robot holding, 1 N m yaw torque on the
#: cart for 1 s): the cart turns 0.44 rad relative to the gripper with condim 3, 0.43 rad with
#: condim 4 at 0.01 m; holding 1 N m needs ~0.1 m, a contact patch no pad on a 22 mm bar has. So
#: the single-gripper grasp stays close to a pivot about the jaw axis, as a real one would: the
#: policy steers with sideways force on the handle, 6 cm behind the rear axle the cart turns about.
HANDLE_CONDIM = 4
#: Handle friction (slide, torsional, rolling): torsional 0.01 m is a ~1 cm rubber-pad patch
#: (MuJoCo's default 0.005 m is for hard point contacts).
HANDLE_FRICTION = (1.0, 0.01, 0.0001)
#: A jaw within this distance of the handle (m) counts as touching it (see ``_holds_handle_batch``): the
#: jaws bounce by a millimetre or so while the robot settles, without letting go.
GRASP_CONTACT_DISTANCE = 0.002
#: IK convergence tolerance on the position (m) and orientation (rad) residuals, and the residual
#: beyond which a reset is refused (the sampled relative pose is out of the arm's reach).
_IK_TOLERANCE = 1e-5
_IK_MAX_RESIDUAL = 5e-3
_IK_ITERATIONS = 30
_IK_DAMPING = 1e-3
#: Nominal stance: the robot alone holding the default pose settles within this time (s).
_STANCE_SETTLE_TIME = 1.5
_FINGER_INDICES = tuple(layout.JOINT_NAMES.index(n) for n in layout.FINGER_JOINT_NAMES)
#: Where the cart waits while the nominal stance is simulated (m): far enough not to touch anything.
_CART_PARKING_X = 50.0


def _check_interval(owner: str, name: str, interval: tuple[float, float], *, nonnegative: bool = False) -> None:
    check_interval(f"{owner}.{name}", interval, nonnegative=nonnegative)


# ============================================================================================ config


@dataclass(frozen=True)
class CartCommandConfig:
    """Cart command ranges (the policy's, :mod:`pamp.control.config`) and resampling."""

    lin_vel: tuple[float, float] = (V_CMD_MIN, V_CMD_MAX)  # m/s, plus the zero command below
    zero_velocity_probability: float = 0.1  # share of "stand still" commands (v = w = 0)
    #: Sampled |w| is capped by the curriculum stage; commands (sampled or external) are clipped
    #: to this policy range.
    yaw_rate: tuple[float, float] = (YAW_RATE_CMD_MIN, YAW_RATE_CMD_MAX)
    resampling_time: tuple[float, float] = (4.0, 8.0)  # s
    #: The heading target integrates the yaw-rate command but stays within this much of the cart's
    #: yaw (rad), so a cart that falls behind is not asked to catch up an unbounded angle.
    max_heading_lag: float = 0.5

    def __post_init__(self) -> None:
        for name in ("lin_vel", "yaw_rate", "resampling_time"):
            _check_interval("CartCommandConfig", name, getattr(self, name))
        if self.lin_vel[0] < 0:
            raise ValueError(f"CartCommandConfig.lin_vel={self.lin_vel} must be non-negative (forward only)")
        if not self.yaw_rate[0] <= 0.0 <= self.yaw_rate[1]:
            raise ValueError(f"CartCommandConfig.yaw_rate={self.yaw_rate} must contain 0")
        if not 0.0 <= self.zero_velocity_probability <= 1.0:
            raise ValueError(
                f"CartCommandConfig.zero_velocity_probability={self.zero_velocity_probability} not in [0, 1]"
            )
        if self.resampling_time[0] <= 0 or self.max_heading_lag <= 0:
            raise ValueError(
                f"CartCommandConfig.resampling_time={self.resampling_time} and max_heading_lag="
                f"{self.max_heading_lag} must be positive"
            )


@dataclass(frozen=True)
class GraspResetConfig:
    """Range of the handle pose relative to the robot at reset (robot heading frame).

    The centre (0.405, 0, -) is the default arm pose's grasp point: the gripper tip at 0.45 m in front
    of the trunk (``pamp.robots.layout``) minus :data:`GRASP_DEPTH`; the handle height is the cart's.
    """

    handle_x: tuple[float, float] = (0.38, 0.43)  # m ahead of the trunk
    handle_y: tuple[float, float] = (-0.03, 0.03)  # m
    relative_yaw: tuple[float, float] = (-0.1, 0.1)  # rad, cart yaw - robot yaw

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_interval("GraspResetConfig", f.name, getattr(self, f.name))


@dataclass(frozen=True)
class CartRandomizationConfig:
    """Cart parameters drawn at every reset on top of the stage-1 table (the paper gives no ranges).

    Around the nominal 3 kg cart and 0.005 N m s/rad wheels, inside the robustness sweep's
    0.5-1.5 x and 0-0.02 N m s/rad, so the sweep also tests generalisation.
    """

    cart_mass_scale: tuple[float, float] = (0.8, 1.2)
    wheel_damping: tuple[float, float] = (0.0, 0.01)  # N m s/rad

    def __post_init__(self) -> None:
        _check_interval("CartRandomizationConfig", "cart_mass_scale", self.cart_mass_scale, nonnegative=True)
        _check_interval("CartRandomizationConfig", "wheel_damping", self.wheel_damping, nonnegative=True)
        if self.cart_mass_scale[0] <= 0:
            raise ValueError(f"CartRandomizationConfig.cart_mass_scale={self.cart_mass_scale} must be positive")


@dataclass(frozen=True)
class CartOverrides:
    """Fixed values for the paper's robustness sweep; ``None`` leaves a parameter randomized.

    The sweep's ranges: slide friction 0.0-2.0 (feet and floor, ``geom_friction[0]``), robot mass
    scale 0.5-1.5 (every robot body's mass and inertia, replacing the per-link randomization),
    cart mass scale 0.5-1.5 and wheel damping 0.0-0.02 N m s/rad. Everything else stays randomized.
    """

    slide_friction: float | None = None
    robot_mass_scale: float | None = None
    cart_mass_scale: float | None = None
    wheel_damping: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise TypeError(f"CartOverrides.{f.name} must be a real number or None, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"CartOverrides.{f.name} must be finite, got {value!r}")
            if f.name.endswith("mass_scale") and value <= 0:
                raise ValueError(f"CartOverrides.{f.name} must be positive, got {value!r}")
            if value < 0:
                raise ValueError(f"CartOverrides.{f.name} must be non-negative, got {value!r}")


@dataclass(frozen=True)
class CartTerminationConfig:
    """When a cart-pushing episode ends early."""

    robot: TerminationConfig = field(default_factory=TerminationConfig)  # the stage-1 fall criteria
    #: No grasp (no jaw touching the bar, or the bar out of the jaws) for longer than this ends the
    #: episode (s); a few control steps of slip are forgiven. The paper's most common failure.
    max_contact_loss_time: float = 0.25
    #: Handle height off its nominal value (lifted or tipped cart, m), and cart tilt (rad).
    max_handle_height_deviation: float = 0.10
    max_cart_tilt: float = 0.5

    def __post_init__(self) -> None:
        if (
            self.max_contact_loss_time < 0
            or self.max_handle_height_deviation <= 0
            or not 0 < self.max_cart_tilt < np.pi
        ):
            raise ValueError(f"termination thresholds invalid: {self}")


@dataclass(frozen=True)
class CurriculumStage:
    """One curriculum stage: episode length (s) and the largest sampled |yaw rate| (0 = straight)."""

    name: str
    episode_length: float
    max_yaw_rate: float

    def __post_init__(self) -> None:
        if self.episode_length <= 0:
            raise ValueError(f"CurriculumStage {self.name!r}: episode_length={self.episode_length} must be positive")
        if not 0.0 <= self.max_yaw_rate <= YAW_RATE_CMD_MAX:
            raise ValueError(
                f"CurriculumStage {self.name!r}: max_yaw_rate={self.max_yaw_rate} must lie in [0, {YAW_RATE_CMD_MAX}]"
            )


@dataclass(frozen=True)
class CurriculumConfig:
    """The paper's stage-2 curriculum: straight pushing in short episodes, then curves in long ones.

    The paper gives no numbers. Ours: 10 s straight, then 20 s (the evaluation length) with the full
    yaw-rate range. A stage is passed when, over its last ``window`` finished episodes, at least
    ``min_success_rate`` survived with a mean cart linear-velocity error of at most
    ``max_lin_vel_error`` m/s.
    """

    stages: tuple[CurriculumStage, ...] = (
        CurriculumStage("straight", episode_length=10.0, max_yaw_rate=0.0),
        CurriculumStage("curved", episode_length=20.0, max_yaw_rate=YAW_RATE_CMD_MAX),
    )
    window: int = 100
    min_success_rate: float = 0.8
    max_lin_vel_error: float = 0.25

    def __post_init__(self) -> None:
        if not self.stages or not all(isinstance(s, CurriculumStage) for s in self.stages):
            raise ValueError(
                f"CurriculumConfig.stages must be a non-empty tuple of CurriculumStage, got {self.stages!r}"
            )
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"CurriculumConfig.window={self.window!r} must be an int >= 1")
        if not 0.0 <= self.min_success_rate <= 1.0:
            raise ValueError(f"CurriculumConfig.min_success_rate={self.min_success_rate} must be in [0, 1]")
        if self.max_lin_vel_error <= 0:
            raise ValueError(f"CurriculumConfig.max_lin_vel_error={self.max_lin_vel_error} must be positive")

    @property
    def max_episode_length(self) -> float:
        """The longest episode of any stage (s): the composer time limit of the env."""
        return max(s.episode_length for s in self.stages)


class CartCurriculum:
    """Stage of the cart-pushing curriculum, advanced from finished episodes (numpy only).

    One instance may be shared by every env of a batch (``make_cart_env`` does), so the whole batch
    moves on together; save it with checkpoints through :meth:`state_dict`.
    """

    def __init__(self, config: CurriculumConfig | None = None, stage_index: int = 0) -> None:
        self._config = config if config is not None else CurriculumConfig()
        if not isinstance(self._config, CurriculumConfig):
            raise TypeError(f"config must be a CurriculumConfig, got {type(self._config).__name__}")
        self._set_stage(stage_index)

    def _set_stage(self, stage_index: int) -> None:
        if isinstance(stage_index, bool) or not isinstance(stage_index, (int, np.integer)):
            raise TypeError(f"stage_index must be an int, got {stage_index!r}")
        if not 0 <= stage_index < len(self._config.stages):
            raise ValueError(f"stage_index={stage_index} must lie in [0, {len(self._config.stages)})")
        self._stage_index = int(stage_index)
        self._successes: list[bool] = []

    @property
    def config(self) -> CurriculumConfig:
        """The stages and the promotion criterion."""
        return self._config

    @property
    def stage_index(self) -> int:
        """Index of the current stage."""
        return self._stage_index

    @property
    def stage(self) -> CurriculumStage:
        """The current stage."""
        return self._config.stages[self._stage_index]

    @property
    def success_rate(self) -> float:
        """Share of successful episodes in the current window (nan before the first episode)."""
        return float(np.mean(self._successes)) if self._successes else float("nan")

    def record_episode(self, survived: bool, mean_lin_vel_error: float) -> bool:
        """Adds one finished episode; returns whether it moved the curriculum to the next stage."""
        if not math.isfinite(mean_lin_vel_error) or mean_lin_vel_error < 0:
            raise ValueError(f"mean_lin_vel_error={mean_lin_vel_error!r} must be finite and >= 0")
        cfg = self._config
        self._successes.append(bool(survived) and mean_lin_vel_error <= cfg.max_lin_vel_error)
        self._successes = self._successes[-cfg.window :]
        last_stage = self._stage_index == len(cfg.stages) - 1
        if not last_stage and len(self._successes) == cfg.window and self.success_rate >= cfg.min_success_rate:
            self._set_stage(self._stage_index + 1)
            return True
        return False

    def state_dict(self) -> dict[str, Any]:
        """Stage and the current window, as plain Python values (safe for ``torch.load(weights_only=True)``)."""
        return {
            "stage_names": [s.name for s in self._config.stages],
            "stage_index": self._stage_index,
            "successes": list(self._successes),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores a :meth:`state_dict` taken from a curriculum with the same stages."""
        missing = {"stage_names", "stage_index", "successes"} - set(state)
        if missing:
            raise KeyError(f"curriculum state is missing keys {sorted(missing)}")
        names = [s.name for s in self._config.stages]
        if list(state["stage_names"]) != names:
            raise ValueError(f"curriculum state has stages {list(state['stage_names'])}, this curriculum has {names}")
        successes = list(state["successes"])
        if len(successes) > self._config.window or not all(isinstance(s, bool) for s in successes):
            raise ValueError(
                f"curriculum state successes must be at most {self._config.window} bools, got {successes!r}"
            )
        self._set_stage(state["stage_index"])
        self._successes = successes


@dataclass(frozen=True)
class CartPushingConfig:
    """Everything that defines the stage-2 MDP (the episode length comes from the curriculum)."""

    commands: CartCommandConfig = field(default_factory=CartCommandConfig)
    grasp: GraspResetConfig = field(default_factory=GraspResetConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    cart_randomization: CartRandomizationConfig = field(default_factory=CartRandomizationConfig)
    termination: CartTerminationConfig = field(default_factory=CartTerminationConfig)
    reward_weights: Mapping[str, float] = field(default_factory=lambda: dict(CART_REWARD_WEIGHTS))
    observation_noise: bool = True
    soft_joint_limit: float = 0.9  # as stage 1 (legged_gym's soft_dof_pos_limit)
    #: Handle height deviation (m) that counts as a cart-height violation in the reward. Lifting the
    #: handle 2 cm raises the rear wheels ~2 cm; pressing it 2 cm down (it is 6 cm behind the rear
    #: axle) raises the front wheels ~15 cm.
    cart_height_tolerance: float = 0.02

    def __post_init__(self) -> None:
        unknown = sorted(set(self.reward_weights) - set(CART_REWARD_WEIGHTS))
        if unknown:
            raise ValueError(f"reward_weights has unknown terms {unknown}; valid: {sorted(CART_REWARD_WEIGHTS)}")
        if not 0 < self.soft_joint_limit <= 1:
            raise ValueError(f"soft_joint_limit={self.soft_joint_limit} must be in (0, 1]")
        if self.cart_height_tolerance <= 0:
            raise ValueError(f"cart_height_tolerance={self.cart_height_tolerance} must be positive")


# ============================================================================================ commands


@dataclass
class CartCommand:
    """The current cart command: forward speed (m/s), yaw rate (rad/s), world heading target (rad).

    The heading target starts at the cart's yaw and integrates the yaw-rate command every control
    step, clamped to ``CartCommandConfig.max_heading_lag`` around the cart's yaw.
    """

    speed: float
    yaw_rate: float
    heading: float


def sample_cart_command(
    config: CartCommandConfig, max_yaw_rate: float, rng: np.random.RandomState
) -> tuple[float, float]:
    """Draws (speed, yaw rate): stand still (0, 0), or a forward speed with |w| <= max_yaw_rate."""
    if rng.uniform() < config.zero_velocity_probability:
        return 0.0, 0.0
    low, high = max(config.yaw_rate[0], -max_yaw_rate), min(config.yaw_rate[1], max_yaw_rate)
    yaw_rate = float(rng.uniform(low, high)) if high > low else 0.0
    return float(rng.uniform(*config.lin_vel)), yaw_rate


def clip_cart_command(config: CartCommandConfig, speed: float, yaw_rate: float) -> tuple[float, float, bool]:
    """(speed, yaw rate) clipped to the policy's range [0, v_max] x [w_min, w_max], and whether it was clipped."""
    clipped_speed = float(np.clip(speed, 0.0, config.lin_vel[1]))
    clipped_yaw_rate = float(np.clip(yaw_rate, *config.yaw_rate))
    return clipped_speed, clipped_yaw_rate, (clipped_speed != speed or clipped_yaw_rate != yaw_rate)


CommandCallable = Callable[[CartPose], "tuple[float, float]"]


# ============================================================================================ task


@dataclass(frozen=True)
class _Stance:
    """The robot's settled standing state under its default PD targets (nominal parameters)."""

    height: float  # trunk height (m)
    tilt_quat: np.ndarray  # trunk orientation with its yaw removed
    leg_qpos: np.ndarray  # (12,)


@dataclass(frozen=True, eq=False)
class _CartIndices:
    """Where the cart step's quantities lie in one model layout's arrays.

    One shared instance per distinct layout (:meth:`interned`), so that a batched read checks with ``is`` that
    every env's arrays line up with the first env's.
    """

    nsite: int  # the model's site and sensordata counts: the shapes of the arrays copied whole
    nsensordata: int
    cart_frame: int  # site ids
    handle_site: int
    ee_site: int
    base: int  # the trunk's body id
    handle: int  # the handle bar's geom id
    fingers: tuple[int, ...]  # the carriages' collision geom ids
    cart_linvel: np.ndarray  # (3,) sensordata entries
    cart_angvel: np.ndarray  # (3,)
    foot_linvel: np.ndarray  # (4, 3) sensordata entries, FL, FR, RL, RR

    _interned: ClassVar[dict[tuple, "_CartIndices"]] = {}

    @classmethod
    def interned(cls, **ids: Any) -> "_CartIndices":
        """The shared instance for these ids (integers or integer arrays)."""
        arrays = {name: np.array(ids[name], dtype=np.intp) for name in ("cart_linvel", "cart_angvel", "foot_linvel")}
        scalars = {name: int(value) for name, value in ids.items() if name not in arrays and name != "fingers"}
        fingers = tuple(int(geom) for geom in np.ravel(ids["fingers"]))
        key = (tuple(sorted(scalars.items())), fingers,
               tuple((name, array.shape, array.tobytes()) for name, array in sorted(arrays.items())))
        shared = cls._interned.get(key)
        if shared is None:
            for array in arrays.values():
                array.setflags(write=False)
            shared = cls._interned.setdefault(key, cls(**scalars, **arrays, fingers=fingers))
        return shared


@dataclass(frozen=True, eq=False)
class _CartViews:
    """One ``MjData``'s arrays that the cart step copies whole (numpy views, current while the ``MjData`` lives)."""

    data: Any  # the ``mujoco.MjData`` viewed
    model: Any  # its ``mujoco.MjModel``
    indices: _CartIndices
    site_xpos: np.ndarray  # (nsite, 3)
    site_xmat: np.ndarray  # (nsite, 9)
    sensordata: np.ndarray
    base_xquat: np.ndarray  # (4,) view of the trunk's row of xquat

    @classmethod
    def of(cls, model, data, indices: _CartIndices) -> "_CartViews":
        """The views of ``data`` (of ``model``, where ``indices`` hold)."""
        return cls(data=data, model=model, indices=indices, site_xpos=data.site_xpos, site_xmat=data.site_xmat,
                   sensordata=data.sensordata, base_xquat=data.xquat[indices.base])


@dataclass(frozen=True)
class _CartReads:
    """What the cart step reads of N envs: each env's site poses, sensors and trunk orientation, copied once, and
    the robots' state (:meth:`LeggedManipulator.read_batch`, on first use).

    Copying the whole (small) arrays as they lie costs less per env than gathering the few rows used;
    the columns are then selected for the whole batch.
    """

    tasks: Sequence["CartPushingTask"]
    physics: Sequence[mjcf.Physics]
    synced: bool  # read after the recompute of a dirty physics (``read``'s ``sync``)
    indices: _CartIndices
    views: list[_CartViews]  # per env
    site_xpos: np.ndarray  # (N, nsite, 3)
    site_xmat: np.ndarray  # (N, nsite, 9)
    sensordata: np.ndarray  # (N, nsensordata)
    base_xquat: np.ndarray  # (N, 4)

    @classmethod
    def read(cls, tasks: Sequence["CartPushingTask"], physics: Sequence[mjcf.Physics], *,
             sync: bool = True) -> "_CartReads":
        """The arrays of every env; ``sync``: after the recompute a binding read would trigger (``mjcf.Physics``
        semantics), else as they are (the caller has just computed the poses)."""
        count = len(tasks)
        if count == 0 or len(physics) != count:
            raise ValueError(f"cart reads need one physics per task and at least one env: got {count} tasks and "
                             f"{len(physics)} physics")
        views = [task._cart_views(env_physics, sync=sync) for task, env_physics in zip(tasks, physics)]
        first = views[0]
        indices = first.indices
        site_xpos = np.empty((count, *first.site_xpos.shape))
        site_xmat = np.empty((count, *first.site_xmat.shape))
        sensordata, base_xquat = np.empty((count, first.sensordata.size)), np.empty((count, 4))
        for k, env_views in enumerate(views):
            if env_views.indices is not indices:
                raise ValueError(f"env {k}'s model lays out the cart, the gripper or the sensors unlike env 0's "
                                 f"({env_views.indices} against {indices}): one cart model per batch")
            site_xpos[k] = env_views.site_xpos
            site_xmat[k] = env_views.site_xmat
            sensordata[k] = env_views.sensordata
            base_xquat[k] = env_views.base_xquat
        return cls(tasks=tasks, physics=physics, synced=sync, indices=indices, views=views, site_xpos=site_xpos,
                   site_xmat=site_xmat, sensordata=sensordata, base_xquat=base_xquat)

    def site(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (N, 3) and row-major rotation (N, 9) of the site ``indices.<name>`` in every env."""
        site = getattr(self.indices, name)
        return self.site_xpos[:, site], self.site_xmat[:, site]

    @functools.cached_property
    def robot(self) -> RobotStateBatch:
        """The robots' state in every env (synced as the rest of the reads)."""
        return LeggedManipulator.read_batch([task._robot for task in self.tasks], self.physics, sync=self.synced)

    @functools.cached_property
    def cart(self) -> "_CartKinematics":
        """The cart's planar state in every env."""
        return _CartKinematics.of(self)


class CartStepReader:
    """What a stage-2 step reads of the physics of a fixed set of N envs, set up once for many steps
    (``RobotTask.step_reader``): the arrays :class:`_CartReads` copies and the robots' state, each in one
    :class:`~pamp.physics.ArrayGather`, read as they are. Its owner replaces it when an env's ``MjData`` is
    replaced (a recompile)."""

    def __init__(self, tasks: Sequence["CartPushingTask"], physics: Sequence[mjcf.Physics]) -> None:
        if len(tasks) == 0 or len(physics) != len(tasks):
            raise ValueError(f"cart reads need one physics per task and at least one env: got {len(tasks)} tasks and "
                             f"{len(physics)} physics")
        self._tasks, self._physics = list(tasks), list(physics)
        self._views = [task._cart_views(env_physics, sync=False) for task, env_physics in zip(tasks, physics)]
        self._indices = self._views[0].indices
        for k, env_views in enumerate(self._views):
            if env_views.indices is not self._indices:
                raise ValueError(f"env {k}'s model lays out the cart, the gripper or the sensors unlike env 0's "
                                 f"({env_views.indices} against {self._indices}): one cart model per batch")
        blocks = [[pamp_physics.element_addresses(array) for array in
                   (env_views.site_xpos, env_views.site_xmat, env_views.sensordata, env_views.base_xquat)]
                  for env_views in self._views]
        self._gather = pamp_physics.ArrayGather(blocks, owners=[env_views.data for env_views in self._views])
        self.robot = RobotStateGather([task._robot for task in tasks], physics)

    def read(self) -> _CartReads:
        """The envs' reads now, as ``_CartReads.read(..., sync=False)`` gives them (the robots' state included)."""
        site_xpos, site_xmat, sensordata, base_xquat = self._gather.read()
        reads = _CartReads(tasks=self._tasks, physics=self._physics, synced=False, indices=self._indices,
                           views=self._views, site_xpos=site_xpos, site_xmat=site_xmat, sensordata=sensordata,
                           base_xquat=base_xquat)
        reads.__dict__["robot"] = self.robot.read()  # the cached property, filled from the gather
        return reads


@dataclass(frozen=True)
class _CartKinematics:
    """The cart's planar state (world frame) and its height/tilt in N physics states, (N,) each."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray  # along the heading (m/s)
    skid: np.ndarray  # sideways velocity of the rear-axle midpoint (m/s)
    yaw_rate: np.ndarray  # rad/s
    tilt: np.ndarray  # angle of the cart's up axis from the vertical (rad)
    handle_height: np.ndarray  # m above the floor

    @classmethod
    def read(cls, tasks: Sequence["CartPushingTask"], physics: Sequence[mjcf.Physics]) -> "_CartKinematics":
        """The cart state of every env, read from the raw MuJoCo arrays (as they are: no recompute)."""
        return _CartReads.read(tasks, physics, sync=False).cart

    @classmethod
    def of(cls, reads: _CartReads) -> "_CartKinematics":
        """The cart state in ``reads``."""
        indices = reads.indices
        position, xmat = reads.site("cart_frame")  # xmat row-major 3x3: xmat[3 * i + j] = R[i, j]
        linear = reads.sensordata[:, indices.cart_linvel]
        yaw_rate = reads.sensordata[:, indices.cart_angvel[2]]
        yaw = np.arctan2(xmat[:, 3], xmat[:, 0])
        cos, sin = np.cos(yaw), np.sin(yaw)
        return cls(
            x=position[:, 0],
            y=position[:, 1],
            yaw=yaw,
            speed=linear[:, 0] * cos + linear[:, 1] * sin,
            # The rear-axle midpoint's sideways velocity: the skid of the fixed rear wheels (a rolling
            # cart turning at w has none there, while its centre moves sideways at w * |REAR_AXLE_X|).
            skid=(linear[:, 0] * -sin + linear[:, 1] * cos) + yaw_rate * REAR_AXLE_X,
            yaw_rate=yaw_rate,
            tilt=np.arccos(np.clip(xmat[:, 8], -1.0, 1.0)),
            handle_height=reads.site_xpos[:, indices.handle_site, 2],
        )


@dataclass(frozen=True)
class _CartCommandBatch:
    """The current cart commands and grasp targets of several tasks, stacked."""

    speed: np.ndarray  # (N,)
    yaw_rate: np.ndarray  # (N,)
    heading: np.ndarray  # (N,)
    ee_pos: np.ndarray  # (N, 3) grasp point, trunk frame
    ee_quat: np.ndarray  # (N, 4)

    @classmethod
    def of(cls, tasks: Sequence["CartPushingTask"]) -> "_CartCommandBatch":
        """Stacks ``task.command`` and the grasp target of every task."""
        commands = [task._command for task in tasks]
        return cls(
            speed=np.array([c.speed for c in commands], dtype=np.float64),
            yaw_rate=np.array([c.yaw_rate for c in commands], dtype=np.float64),
            heading=np.array([c.heading for c in commands], dtype=np.float64),
            ee_pos=stack_rows([task._ee_target[0] for task in tasks]),
            ee_quat=stack_rows([task._ee_target[1] for task in tasks]),
        )

    @property
    def lin_vel(self) -> np.ndarray:
        """(v_cmd, 0): the commanded cart velocity in its heading frame, (N, 2)."""
        return np.stack([self.speed, np.zeros_like(self.speed)], axis=-1)


def _sensor_slice(physics: mjcf.Physics, sensor: mjcf.Element) -> slice:
    """Where a sensor's values lie in ``physics.data.sensordata``."""
    bound = physics.bind(sensor)
    return slice(int(bound.adr), int(bound.adr) + int(bound.dim))


@dataclass
class EpisodeCartDraw:
    """This episode's cart parameters and reset pose (for logging and tests)."""

    cart_mass_scale: float
    wheel_damping: float
    handle_offset: np.ndarray  # (x, y) of the handle in the robot heading frame
    relative_yaw: float


class CartPushingTask(RobotTask):
    """The stage-2 composer task (one environment; batch several with :func:`pamp.envs.make_cart_env`)."""

    observation_layout: ObservationLayout = CART_OBSERVATION

    def __init__(
        self,
        config: CartPushingConfig | None = None,
        physics_config: str | pamp_physics.PhysicsConfig = "training",
        curriculum: CartCurriculum | None = None,
        overrides: CartOverrides | None = None,
        command_source: CommandCallable | None = None,
        render_meshes: bool = True,
    ) -> None:
        """``curriculum`` may be shared between tasks; ``overrides`` and ``command_source`` can be changed later;
        ``render_meshes=False`` builds the robot without its visual meshes (same dynamics, no rendering)."""
        self._config = config if config is not None else CartPushingConfig()
        if not isinstance(self._config, CartPushingConfig):
            raise TypeError(f"config must be a CartPushingConfig, got {type(self._config).__name__}")
        super().__init__(arena=make_floor(), physics_config=physics_config, render_meshes=render_meshes)
        self._cart = ShoppingCart()
        self._arena.add_free_entity(self._cart)
        self._cart.handle.condim = HANDLE_CONDIM
        self._cart.handle.friction = HANDLE_FRICTION
        self._curriculum = curriculum if curriculum is not None else CartCurriculum()
        if not isinstance(self._curriculum, CartCurriculum):
            raise TypeError(f"curriculum must be a CartCurriculum, got {type(self._curriculum).__name__}")
        self.overrides = overrides
        self._command_source: CommandCallable | None = None
        self.set_command_source(command_source)
        self._randomizer = DomainRandomizer(self._robot, self._arena.ground_geoms, self._config.randomization)
        self._robot_bodies = tuple(self._robot.mjcf_model.find_all("body"))
        # The geoms whose slide friction the randomizer draws (feet and floor) and the sweep overrides.
        self._friction_geoms = tuple(self._robot.foot_geoms) + tuple(self._arena.ground_geoms)
        self._arm_joints = tuple(self._robot.joints[i] for i in layout.ARM_INDICES)
        self._leg_joints = tuple(self._robot.joints[i] for i in layout.LEG_INDICES)
        self._foot_velocimeters = tuple(
            self._arena.mjcf_model.sensor.add(
                "framelinvel", name=f"{geom.name}_foot_linvel", objtype="geom", objname=geom
            )
            for geom in self._robot.foot_geoms
        )
        self._noise_scale = self.observation_layout.noise_vector()
        self._history = ProprioHistory(self.observation_layout)  # none in the cart layout: noisy_policy_observations'
        layout_names = self.observation_layout.names
        self._heading_noise = self.observation_layout.components[layout_names.index("heading_cmd")].noise
        self._noise_scale[self.observation_layout.slice("heading_cmd")] = 0.0  # applied to the angle instead
        self._random = np.random.RandomState(0)
        self._stance: _Stance | None = None
        self._ids: dict[str, Any] | None = None
        self._cart_indices: _CartIndices | None = None
        self._cart_data_views: _CartViews | None = None
        # Placeholders until the first episode (composer evaluates observables at compile time).
        self._command = CartCommand(speed=0.0, yaw_rate=0.0, heading=0.0)
        self._ee_target = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
        self._holding_action = layout.default_action()
        self._episode_started = False
        self._episode_done = False
        self._terminated = False
        self._termination: str | None = None
        self._steps = 0
        self._episode_steps = 0
        self._next_resample = np.inf
        self._contact_loss_time = 0.0
        self._lin_vel_error_sum = 0.0
        self._num_clipped_commands = 0
        self._previous_qvel = np.zeros(layout.NUM_JOINTS)
        self._terms = {name: 0.0 for name in CART_REWARD_WEIGHTS}
        self._metrics = {name: 0.0 for name in CART_METRICS}
        self.last_draw: EpisodeCartDraw | None = None
        self._build_observables()

    # -- observables ------------------------------------------------------------------------------
    def _build_observables(self) -> None:
        self._task_observables = self._build_task_observables(
            self._policy_observation,
            reward_terms=CART_REWARD_WEIGHTS,
            metrics=CART_METRICS,
            commands={
                "lin_vel": lambda physics: np.array([self._command.speed, 0.0]),
                "yaw_rate": lambda physics: np.array([self._command.yaw_rate]),
                "heading": lambda physics: np.array([self._command.heading]),
                "ee_pos": lambda physics: self._ee_target[0].copy(),
                "ee_quat": lambda physics: self._ee_target[1].copy(),
                "num_clipped": lambda physics: np.array([float(self._num_clipped_commands)]),
            },
            extras={
                "cart_pose": lambda physics: np.array(self.cart_pose(physics)),
                "curriculum_stage": lambda physics: np.array([float(self._curriculum.stage_index)]),
            },
            robot_observables=_ROBOT_OBSERVABLES,
        )

    @property
    def task_observables(self) -> dict:
        """Policy observation, reward terms, metrics, commands, cart pose and curriculum stage."""
        return self._task_observables

    # -- properties ---------------------------------------------------------------------------------
    @property
    def config(self) -> CartPushingConfig:
        """The MDP configuration."""
        return self._config

    @property
    def cart(self) -> ShoppingCart:
        """The shopping cart."""
        return self._cart

    @property
    def curriculum(self) -> CartCurriculum:
        """The curriculum (possibly shared with other envs; saved with checkpoints)."""
        return self._curriculum

    @property
    def randomizer(self) -> DomainRandomizer:
        """The stage-1 domain randomizer (``randomizer.last`` holds this episode's draw)."""
        return self._randomizer

    @property
    def overrides(self) -> CartOverrides | None:
        """Fixed robustness-sweep values, applied from the next reset on."""
        return self._overrides

    @overrides.setter
    def overrides(self, value: CartOverrides | None) -> None:
        if value is not None and not isinstance(value, CartOverrides):
            raise TypeError(f"overrides must be a CartOverrides or None, got {type(value).__name__}")
        self._overrides = value

    @property
    def command(self) -> CartCommand:
        """The current cart command."""
        return self._command

    @property
    def command_source(self) -> CommandCallable | None:
        """This episode's external command source, or None when commands are sampled."""
        return self._command_source

    @property
    def num_clipped_commands(self) -> int:
        """External commands clipped to the policy's range this episode."""
        return self._num_clipped_commands

    @property
    def termination_reason(self) -> str | None:
        """Why the episode failed (one of :data:`TERMINATION_REASONS`), None while it runs or after a time-out."""
        return self._termination

    @property
    def holding_action(self) -> np.ndarray:
        """The action that holds this episode's reset pose (legs default, arm on the handle, gripper closed)."""
        return self._holding_action.copy()

    @property
    def episode_length(self) -> float:
        """This episode's length (s), from the curriculum stage at its reset."""
        if not self._episode_started:
            return self._curriculum.stage.episode_length
        return self._episode_steps * self.control_timestep

    def set_command_source(self, source: CommandCallable | None) -> None:
        """Takes commands from ``source(CartPose) -> (v, w)`` each control step (None: sample them).

        A source with a ``reset(pose)`` method (a :class:`pamp.control.CommandSource`) is reset at
        every episode start. Takes effect at the next reset, so a controller is never called unreset.
        """
        if source is not None and not callable(source):
            raise TypeError(
                f"command_source must be callable (CartPose -> (v, w)) or None, got {type(source).__name__}"
            )
        self._next_command_source = source

    # -- cart state -----------------------------------------------------------------------------------
    def cart_pose(self, physics: mjcf.Physics) -> tuple[float, float, float, float]:
        """Cart (x, y, yaw, forward speed) in the world: what the path-tracking evaluation reads.

        The same quantities as ``ShoppingCart.cart_pose_2d`` / ``cart_velocity_2d``, read from the raw
        MuJoCo arrays (this runs several times per control step).
        """
        cart = _CartKinematics.read([self], [physics])
        return float(cart.x[0]), float(cart.y[0]), float(cart.yaw[0]), float(cart.speed[0])

    def _cart_pose_message(self, physics: mjcf.Physics) -> CartPose:
        return CartPose(*self.cart_pose(physics))

    # -- episode ------------------------------------------------------------------------------------
    def initialize_episode(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Curriculum update, randomization, robot holding the cart's handle, first command."""
        self._random = random_state
        self._cache_ids(physics)
        if self._episode_started and self._episode_done:
            mean_error = self._lin_vel_error_sum / max(self._steps, 1)
            self._curriculum.record_episode(not self._terminated, mean_error)
        if self._stance is None:
            self._stance = self._settle_nominal_stance(physics)
        if not self._config.randomization.enabled:
            self._restore_nominal_robot(physics)  # undo a previous episode's overrides
        draw = self._randomizer.apply(physics, random_state)
        cart_draw = self._apply_cart_parameters(physics, random_state)
        self._apply_overrides(physics)
        self._place_robot_and_cart(physics, draw, cart_draw, random_state)
        stage = self._curriculum.stage
        self._episode_steps = int(round(stage.episode_length / self.control_timestep))
        self._steps = 0
        self._terminated = False
        self._termination = None
        self._episode_done = False
        self._contact_loss_time = 0.0
        self._lin_vel_error_sum = 0.0
        self._num_clipped_commands = 0
        self._previous_qvel = self._robot.joint_velocities(physics)
        self._terms = {name: 0.0 for name in CART_REWARD_WEIGHTS}
        self._metrics = {name: 0.0 for name in CART_METRICS}
        _, _, cart_yaw, _ = self.cart_pose(physics)
        self._command = CartCommand(speed=0.0, yaw_rate=0.0, heading=cart_yaw)
        self._command_source = self._next_command_source
        if self._command_source is not None and hasattr(self._command_source, "reset"):
            self._command_source.reset(self._cart_pose_message(physics))
        self._next_resample = 0.0
        self._update_command(physics, random_state)
        # The poses are those of _place_robot_and_cart's last mj_forward (only ctrl was written since).
        self._ee_target = self._grasp_target_in_base(physics, kinematics_current=True)
        self._episode_started = True
        # What a first observation right after this shows; the curriculum may be shared, so another env's
        # reset can move it on before a batched reset observes this env (batched_reset_observations).
        self._stage_index_at_reset = self._curriculum.stage_index

    def _cache_ids(self, physics: mjcf.Physics) -> None:
        if self._ids is not None:
            return
        bind = physics.bind
        self._ids = {
            "trunk": np.array(bind(self._robot.trunk_geoms).element_id),
            "ground": np.array(bind(self._arena.ground_geoms).element_id),
            "arm_qadr": np.array(bind(self._arm_joints).qposadr),
            "arm_dofadr": np.array(bind(self._arm_joints).dofadr),
            "arm_range": np.array(bind(self._arm_joints).range),
            "arm_kp": np.array(
                [layout.PD_GAINS[layout.ACTUATED_JOINT_NAMES.index(j.name)].kp for j in self._arm_joints]
            ),
            "foot_geoms": np.array(bind(self._robot.foot_geoms).element_id),
        }
        model = physics.model
        self._cart_indices = _CartIndices.interned(
            nsite=model.nsite, nsensordata=model.nsensordata,
            cart_frame=int(bind(self._cart.cart_frame).element_id),
            handle_site=int(bind(self._cart.handle_site).element_id),
            ee_site=int(bind(self._robot.ee_site).element_id),
            base=int(bind(self._robot.base_body).element_id),
            handle=int(bind(self._cart.handle).element_id),
            fingers=np.array(bind(self._robot.finger_geoms).element_id),
            cart_linvel=np.r_[_sensor_slice(physics, self._cart.sensors["linear_velocity"])],
            cart_angvel=np.r_[_sensor_slice(physics, self._cart.sensors["angular_velocity"])],
            foot_linvel=np.array([np.r_[_sensor_slice(physics, s)] for s in self._foot_velocimeters]),
        )
        # A pair table over all geoms, looked up for all envs' contacts at once (as stage 1's ground contacts).
        self._ids["trunk_ground_questions"] = ContactQuestions.of(ContactPairs.between(
            physics.model.ngeom, self._ids["trunk"], self._ids["ground"]))
        ranges = np.array(bind(self._robot.joints).range)
        centre = ranges.mean(axis=1)
        half = 0.5 * (ranges[:, 1] - ranges[:, 0]) * self._config.soft_joint_limit
        self._soft_limits = (centre - half, centre + half)
        self._nominal_robot_mass = np.array(bind(self._robot_bodies).mass)
        self._nominal_robot_inertia = np.array(bind(self._robot_bodies).inertia)
        self._nominal_friction = np.array(bind(self._friction_geoms).friction[:, 0])

    def _cart_views(self, physics: mjcf.Physics, *, sync: bool) -> _CartViews:
        """Views of ``physics.data``'s arrays that :class:`_CartReads` copies, cached while the ``MjData`` lives
        (``sync``: after the recompute a binding read would trigger).

        An ``MjData`` never reallocates its arrays, and a recompile (a new model) brings a new ``MjData``.
        """
        self._cache_ids(physics)  # observables may run before the first episode
        data = LeggedManipulator._synced(physics) if sync else physics.data.ptr
        views = self._cart_data_views
        if views is None or views.data is not data:
            views = _CartViews.of(physics.model.ptr, data, self._cart_indices)
            self._cart_data_views = views
        return views

    def _restore_nominal_robot(self, physics: mjcf.Physics) -> None:
        """The compiled robot masses and foot/floor friction (what an override may have changed)."""
        bodies = physics.bind(self._robot_bodies)
        bodies.mass, bodies.inertia = self._nominal_robot_mass, self._nominal_robot_inertia
        physics.bind(self._friction_geoms).friction[:, 0] = self._nominal_friction

    def _settle_nominal_stance(self, physics: mjcf.Physics) -> _Stance:
        """Lets the robot (cart parked far away) settle under its default targets once."""
        self._cart.set_pose(
            physics, position=np.array([_CART_PARKING_X, 0.0, 0.0]), quaternion=np.array([1.0, 0.0, 0.0, 0.0])
        )
        self.reset_robot(physics, position=np.zeros(3), yaw=0.0)
        self._set_trunk_pose(physics, np.array([0.0, 0.0, SPAWN_HEIGHT]), np.array([1.0, 0.0, 0.0, 0.0]))
        physics.forward()  # dm_control's step() assumes mj_step1 already ran for the current state
        start_time = physics.data.time
        for _ in range(int(round(_STANCE_SETTLE_TIME / self.physics_timestep))):
            physics.step()
        # The settling is not part of the episode: composer's time limit counts the physics time from the reset.
        physics.data.time = start_time
        quat = np.array(physics.bind(self._robot.base_body).xquat)
        yaw = math.atan2(2 * (quat[0] * quat[3] + quat[1] * quat[2]), 1 - 2 * (quat[2] ** 2 + quat[3] ** 2))
        tilt = quat_multiply(quat_from_euler(0.0, 0.0, -yaw), quat)
        return _Stance(
            height=float(physics.bind(self._robot.base_body).xpos[2]),
            tilt_quat=tilt / np.linalg.norm(tilt),
            leg_qpos=np.array(physics.bind(self._leg_joints).qpos),
        )

    def _set_trunk_pose(self, physics: mjcf.Physics, position: np.ndarray, quat: np.ndarray) -> None:
        """Places the trunk body itself (Menagerie's Go2 trunk sits 0.445 m above the entity's root frame)."""
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, quat)
        offset = self._robot.base_body_offset(physics)
        self._robot.set_pose(physics, position=position - rotation.reshape(3, 3) @ offset, quaternion=quat)

    def _apply_cart_parameters(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> EpisodeCartDraw:
        cfg = self._config.cart_randomization
        if self._config.randomization.enabled:
            mass_scale = random_state.uniform(*cfg.cart_mass_scale)
            damping = random_state.uniform(*cfg.wheel_damping)
        else:
            mass_scale, damping = 1.0, DEFAULT_WHEEL_DAMPING
        grasp = self._config.grasp
        draw = EpisodeCartDraw(
            cart_mass_scale=float(mass_scale),
            wheel_damping=float(damping),
            handle_offset=np.array([random_state.uniform(*grasp.handle_x), random_state.uniform(*grasp.handle_y)]),
            relative_yaw=float(random_state.uniform(*grasp.relative_yaw)),
        )
        self._cart.set_mass_scale(physics, draw.cart_mass_scale)
        self._cart.set_wheel_damping(physics, draw.wheel_damping)
        self.last_draw = draw
        return draw

    def _apply_overrides(self, physics: mjcf.Physics) -> None:
        overrides = self._overrides
        if overrides is None:
            return
        if overrides.slide_friction is not None:
            physics.bind(self._friction_geoms).friction[:, 0] = overrides.slide_friction
        if overrides.robot_mass_scale is not None:
            bodies = physics.bind(self._robot_bodies)
            bodies.mass = self._nominal_robot_mass * overrides.robot_mass_scale
            bodies.inertia = self._nominal_robot_inertia * overrides.robot_mass_scale
        if overrides.cart_mass_scale is not None:
            self._cart.set_mass_scale(physics, overrides.cart_mass_scale)
            self.last_draw.cart_mass_scale = float(overrides.cart_mass_scale)
        if overrides.wheel_damping is not None:
            self._cart.set_wheel_damping(physics, overrides.wheel_damping)
            self.last_draw.wheel_damping = float(overrides.wheel_damping)

    def _place_robot_and_cart(self, physics, draw, cart_draw: EpisodeCartDraw, random_state) -> None:
        """Robot in its settled stance (plus leg offsets), cart in front, arm IK onto the handle, jaws shut."""
        stance = self._stance
        yaw = random_state.uniform(-np.pi, np.pi)
        leg_offsets = draw.joint_position_offset[list(layout.LEG_INDICES)]
        qpos = np.array(layout.DEFAULT_JOINT_POS)
        qpos[list(layout.LEG_INDICES)] = stance.leg_qpos + leg_offsets
        qpos[list(_FINGER_INDICES)] = layout.GRIPPER_STROKE  # open while the arm is placed
        qvel = np.zeros(layout.NUM_JOINTS)
        qvel[list(layout.LEG_INDICES)] = draw.joint_velocity_offset[list(layout.LEG_INDICES)]
        quat = quat_multiply(quat_from_euler(0.0, 0.0, yaw), stance.tilt_quat)
        self._set_trunk_pose(physics, np.array([0.0, 0.0, stance.height]), quat)
        self._robot.set_joint_positions(physics, qpos, qvel)
        self._robot.set_velocity(
            physics, velocity=np.array([*draw.base_velocity_offset, 0.0]), angular_velocity=np.zeros(3)
        )
        # Leg offsets move the feet: put the lowest foot exactly on the floor. The poses are read raw
        # after mj_kinematics: a binding read would run a full mj_forward of this intermediate state
        # (the robot may overlap the previous episode's cart: a costly contact solve), and every
        # forward before the reset's last one is superseded by it.
        model, data = physics.model.ptr, physics.data.ptr
        mujoco.mj_kinematics(model, data)
        feet = self._ids["foot_geoms"]
        foot_bottom = data.geom_xpos[feet, 2] - model.geom_size[feet, 0]
        base_position = np.array([0.0, 0.0, stance.height - float(foot_bottom.min())])
        self._set_trunk_pose(physics, base_position, quat)

        heading = np.array([math.cos(yaw), math.sin(yaw)])
        left = np.array([-heading[1], heading[0]])
        handle_xy = base_position[:2] + cart_draw.handle_offset[0] * heading + cart_draw.handle_offset[1] * left
        cart_yaw = yaw + cart_draw.relative_yaw
        cart_heading = np.array([math.cos(cart_yaw), math.sin(cart_yaw)])
        cart_xy = handle_xy - HANDLE_X * cart_heading
        self._cart.set_pose(
            physics, position=np.array([*cart_xy, 0.0]), quaternion=quat_from_euler(0.0, 0.0, cart_yaw)
        )
        self._cart.set_velocity(physics, velocity=np.zeros(3), angular_velocity=np.zeros(3))
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)

        target_pos, target_quat = self._grasp_target_world(physics, kinematics_current=True)
        arm_qpos = self._solve_arm_ik(physics, target_pos, target_quat)
        self._close_jaws_on_handle(physics)
        mujoco.mj_forward(physics.model.ptr, physics.data.ptr)
        # Hold the solved arm pose against gravity: target = q + tau_gravity / kp.
        gravity = np.array(physics.data.qfrc_bias[self._ids["arm_dofadr"]])
        targets = layout.action_to_joint_targets(layout.default_action())
        arm_actuated = [layout.ACTUATED_JOINT_NAMES.index(n) for n in layout.ARM_JOINT_NAMES]
        targets[arm_actuated] = arm_qpos + gravity / self._ids["arm_kp"]
        action = layout.joint_targets_to_action(targets)
        action[-1] = -1.0  # gripper closed: squeezes the bar
        self._holding_action = np.clip(action, -1.0, 1.0)
        self._previous_action = self._holding_action.copy()
        self._robot.set_joint_targets(physics, layout.action_to_joint_targets(self._holding_action))

    # -- grasp geometry -------------------------------------------------------------------------------
    def _grasp_target_world(
        self, physics: mjcf.Physics, *, kinematics_current: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where the gripper tip site must be to hold the handle: world position and quaternion.

        ``kinematics_current``: the caller has just computed the poses (``mj_kinematics``), so the
        recompute that a dirty physics would otherwise get first is skipped.
        """
        reads = _CartReads.read([self], [physics], sync=not kinematics_current)
        position, quat = self._grasp_targets_world_batch(reads)
        return position[0], quat[0]

    @staticmethod
    def _grasp_targets_world_batch(reads: _CartReads) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_grasp_target_world` of the envs in ``reads``: (N, 3) positions, (N, 4) quaternions."""
        position, xmat = reads.site("handle_site")
        quat, handle_quat = np.empty((len(position), 4)), np.empty(4)
        for k in range(len(position)):
            # MuJoCo's quaternion routines: a numpy product costs more than the rest of the step's geometry.
            mujoco.mju_mat2Quat(handle_quat, xmat[k])
            mujoco.mju_mulQuat(quat[k], handle_quat, GRASP_QUAT)
        return position + GRASP_DEPTH * xmat[:, _X_AXIS], quat

    def _grasp_target_in_base(
        self, physics: mjcf.Physics, *, kinematics_current: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """The EE command: the grasp pose on the handle in the trunk frame (``kinematics_current``: as
        for :meth:`_grasp_target_world`)."""
        reads = _CartReads.read([self], [physics], sync=not kinematics_current)
        position, quat = self._grasp_targets_in_base_batch(reads)
        return position[0], quat[0]

    @classmethod
    def _grasp_targets_in_base_batch(cls, reads: _CartReads) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_grasp_target_in_base` of the envs in ``reads``: (N, 3) positions, (N, 4) quaternions."""
        position, quat = cls._grasp_targets_world_batch(reads)
        count = len(position)
        relative_quat, inverse = np.empty((count, 4)), np.empty(4)
        for k in range(count):
            mujoco.mju_negQuat(inverse, reads.base_xquat[k])
            mujoco.mju_mulQuat(relative_quat[k], inverse, quat[k])
        # One sign convention, like MuJoCo's framequat sensor output.
        relative_quat = np.where(relative_quat[:, :1] < 0, -relative_quat, relative_quat)
        # R^T (p - p_base) as an elementwise product and sum: the same bits for a row whatever N.
        robot = reads.robot
        return np.sum(robot.rotation * (position - robot.base_position)[:, :, None], axis=1), relative_quat

    def _solve_arm_ik(self, physics: mjcf.Physics, target_pos: np.ndarray, target_quat: np.ndarray) -> np.ndarray:
        """Damped Gauss-Newton on MuJoCo's site Jacobian: the arm joints that put the tip site on the target."""
        model, data = physics.model.ptr, physics.data.ptr
        ids = self._ids
        qadr, dofadr, site = ids["arm_qadr"], ids["arm_dofadr"], self._cart_indices.ee_site
        lower, upper = ids["arm_range"][:, 0], ids["arm_range"][:, 1]
        q = np.array(layout.DEFAULT_JOINT_POS[list(layout.ARM_INDICES)])
        jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        site_quat, rotation_error = np.zeros(4), np.zeros(3)
        damping = _IK_DAMPING**2 * np.eye(6)
        residual = np.inf
        for _ in range(_IK_ITERATIONS):
            data.qpos[qadr] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mju_mat2Quat(site_quat, data.site_xmat[site])
            error_quat = quat_multiply(target_quat, quat_conjugate(site_quat))
            mujoco.mju_quat2Vel(rotation_error, error_quat if error_quat[0] >= 0 else -error_quat, 1.0)
            error = np.concatenate([target_pos - data.site_xpos[site], rotation_error])
            residual = float(np.abs(error).max())
            if residual < _IK_TOLERANCE:
                break
            mujoco.mj_jacSite(model, data, jacp, jacr, site)
            jac = np.vstack([jacp[:, dofadr], jacr[:, dofadr]])
            step = jac.T @ np.linalg.solve(jac @ jac.T + damping, error)
            q = np.clip(q + step, lower, upper)
        if residual > _IK_MAX_RESIDUAL:
            raise RuntimeError(
                f"arm IK did not reach the handle (residual {residual:.4f} > {_IK_MAX_RESIDUAL}); "
                f"the GraspResetConfig ranges {self._config.grasp} leave the arm's reach"
            )
        data.qpos[qadr] = q
        return q

    def _close_jaws_on_handle(self, physics: mjcf.Physics) -> None:
        """Closes both carriages until their pads touch the bar (no interpenetration)."""
        model, data = physics.model.ptr, physics.data.ptr
        finger_qpos = self._robot.joint_qpos_addresses(physics)[list(_FINGER_INDICES)]
        q = float(layout.GRIPPER_STROKE)
        for _ in range(3):  # the pads are slightly tilted: iterate the gap measurement
            data.qpos[finger_qpos] = q
            mujoco.mj_kinematics(model, data)
            gap = self._jaw_handle_distance(physics, max_distance=layout.GRIPPER_STROKE)
            q = float(np.clip(q - gap, 0.0, layout.GRIPPER_STROKE))
        data.qpos[finger_qpos] = q
        physics.mark_as_dirty()  # what a binding write of qpos does

    # -- stepping -------------------------------------------------------------------------------------
    def _update_command(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """The command for the next control step: from the external source, or resampled when due."""
        command = self._command
        time = self._steps * self.control_timestep
        if self._command_source is not None:
            speed, yaw_rate = self._command_source(self._cart_pose_message(physics))
            if not (math.isfinite(speed) and math.isfinite(yaw_rate)):
                raise ValueError(f"command source returned a non-finite command ({speed!r}, {yaw_rate!r})")
            command.speed, command.yaw_rate, clipped = clip_cart_command(self._config.commands, speed, yaw_rate)
            self._num_clipped_commands += int(clipped)
        elif time >= self._next_resample:
            command.speed, command.yaw_rate = sample_cart_command(
                self._config.commands, self._curriculum.stage.max_yaw_rate, random_state
            )
            self._next_resample = time + random_state.uniform(*self._config.commands.resampling_time)

    def after_step(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Reward terms, metrics and terminations of this control step, then the next command."""
        self._steps += 1
        reads = _CartReads.read([self], [physics])
        self._advance_heading_targets([self], reads.cart.yaw)
        position, quat = self._grasp_targets_in_base_batch(reads)
        self._ee_target = (position[0], quat[0])
        state = self._state(physics, reads)
        self._update_grasp_timer(state["grasped"])
        self._set_termination(self._termination_reason(physics, state))
        self._terms = self._reward_terms(state, action=self._last_action, previous_action=self._previous_action)
        self._metrics = self._tracking_metrics(state)
        self._end_step(physics, random_state, state["qvel"])

    # The parts of after_step that stay per env in the batched step too.
    def _update_grasp_timer(self, grasped: bool, control_timestep: float | None = None) -> None:
        """How long the handle has been out of the jaws (s; ``control_timestep``: this task's, where the caller
        has read it)."""
        dt = self.control_timestep if control_timestep is None else control_timestep
        self._contact_loss_time = 0.0 if grasped else self._contact_loss_time + dt

    def _set_termination(self, reason: str | None) -> None:
        """Records this step's failure (or None) and whether the episode is over (failure or time-out)."""
        self._termination = reason
        self._terminated = reason is not None
        self._episode_done = self._terminated or self._steps >= self._episode_steps

    def _end_step(self, physics: mjcf.Physics, random_state: np.random.RandomState, qvel: np.ndarray) -> None:
        """Episode statistics, the previous action and joint velocities, then the next step's command."""
        self._lin_vel_error_sum += self._metrics["lin_vel_error"]
        self._previous_qvel = qvel
        super().after_step(physics, random_state)
        if not self._episode_done:
            self._update_command(physics, random_state)

    @staticmethod
    def _advance_heading_targets(tasks: Sequence["CartPushingTask"], cart_yaw: np.ndarray,
                                 control_timesteps: np.ndarray | None = None) -> None:
        """The heading targets follow the commanded yaw rates, lagging the carts by at most max_heading_lag."""
        commands = [task._command for task in tasks]
        heading = np.array([c.heading for c in commands], dtype=np.float64)
        yaw_rate = np.array([c.yaw_rate for c in commands], dtype=np.float64)
        dt = control_timesteps_of(tasks, control_timesteps)
        max_lag = np.array([task._config.commands.max_heading_lag for task in tasks])
        lag = wrap_angle(heading + yaw_rate * dt - cart_yaw)
        for command, value in zip(commands, wrap_angle(cart_yaw + np.clip(lag, -max_lag, max_lag)).tolist()):
            command.heading = value

    def get_reward(self, physics: mjcf.Physics) -> float:
        """dt * weighted sum of the reward terms."""
        return float(rewards.weighted_sum(self._terms, self._config.reward_weights, self.control_timestep))

    def should_terminate_episode(self, physics: mjcf.Physics) -> bool:
        """A failure, or the curriculum stage's episode length reached (a time-out: discount 1)."""
        return self._episode_done

    def get_discount(self, physics: mjcf.Physics) -> float:
        """0 on failure (TorchRL ``terminated``), 1 otherwise (time-outs become ``truncated``)."""
        return 0.0 if self._terminated else 1.0

    # -- state, rewards, metrics ----------------------------------------------------------------------
    # As in stage 1, every per-step quantity is computed by a ``*_batch`` function over N envs and
    # the single-env methods call it with N = 1, so the per-env and batched steps agree bit for bit.
    def _state(self, physics: mjcf.Physics, reads: _CartReads | None = None) -> dict[str, Any]:
        """The quantities the reward, the metrics and the terminations read (``reads``: this physics', if read)."""
        batch = self._state_batch([self], [physics], reads)
        return {name: batch[name][0].item() if batch[name].ndim == 1 else batch[name][0] for name in _STATE_KEYS}

    @staticmethod
    def _state_batch(
        tasks: Sequence["CartPushingTask"],
        physics: Sequence[mjcf.Physics],
        reads: _CartReads | None = None,
        commands: _CartCommandBatch | None = None,
        control_timesteps: np.ndarray | None = None,
    ) -> dict[str, Any]:
        """:meth:`_state` of several envs, stacked (plus the raw ``"robot"`` and ``"cart"`` states;
        ``control_timesteps``: the tasks', (N,) s, where the caller has read them)."""
        reads = reads if reads is not None else _CartReads.read(tasks, physics)
        robot, cart = reads.robot, reads.cart
        heading = commands.heading if commands is not None else np.array([task._command.heading for task in tasks])
        foot_velocity = reads.sensordata[:, reads.indices.foot_linvel]  # (N, 4, 3)
        return {
            **robot_state_batch(tasks, robot, control_timesteps),
            "cart_velocity": np.stack([cart.speed, cart.skid], axis=-1),
            "cart_yaw_rate": cart.yaw_rate,
            "heading_error": wrap_angle(heading - cart.yaw),
            "handle_height": cart.handle_height,
            "cart_tilt": cart.tilt,
            "grasped": CartPushingTask._holds_handle_batch(reads),
            "base_height": robot.base_position[:, 2],  # flat floor at z = 0
            "foot_speeds": np.linalg.norm(foot_velocity[..., :2], axis=-1),
            "robot": robot,
            "cart": cart,
        }

    def _jaw_handle_distance(self, physics: mjcf.Physics, max_distance: float) -> float:
        """Smallest signed distance between a finger collision geom and the handle bar (m), at most ``max_distance``."""
        model, data, indices = physics.model.ptr, physics.data.ptr, self._cart_indices
        return min(mujoco.mj_geomDistance(model, data, finger, indices.handle, max_distance, None)
                   for finger in indices.fingers)

    @staticmethod
    def _holds_handle_batch(reads: _CartReads) -> np.ndarray:
        """Whether a jaw touches the handle with the bar between the jaws (a grasp, not a finger resting on it),
        in each env of ``reads``, (N,) bool.

        Only one jaw need touch (within :data:`GRASP_CONTACT_DISTANCE`): the two carriages are
        coupled by a soft equality constraint in Menagerie's model, so a clamped bar can sit a few
        millimetres off centre, against one jaw only.
        """
        indices = reads.indices
        tip, gripper = reads.site("ee_site")
        bar_centre, bar_frame = reads.site("handle_site")
        count = len(tip)
        gripper = gripper.reshape(count, 3, 3)
        bar_axis = bar_frame.reshape(count, 3, 3)[:, :, 1]
        # The point of the bar axis level with the jaws' centre, in the gripper frame (R^T v as a sum
        # over rows: the same bits for a row whatever N).
        along_bar = np.sum((tip - GRASP_DEPTH * gripper[:, :, 0] - bar_centre) * bar_axis, axis=-1)
        in_gripper = np.sum(gripper * (bar_centre + along_bar[:, None] * bar_axis - tip)[:, :, None], axis=1)
        # The jaws close along the gripper's y axis: the left carriage on +y, the right one on -y.
        fingers_q = reads.robot.qpos
        q_left, q_right = fingers_q[:, _FINGER_INDICES[0]], fingers_q[:, _FINGER_INDICES[1]]
        between = (-(JAW_FACE_OFFSET + q_right) <= in_gripper[:, 1]) & (in_gripper[:, 1] <= JAW_FACE_OFFSET + q_left)
        in_jaws = (JAW_REGION[0] <= in_gripper[:, 0]) & (in_gripper[:, 0] <= JAW_REGION[1])
        holds = (np.abs(along_bar) <= HANDLE_HALF_LENGTH) & between & in_jaws
        # The distance queries, the costliest part, only where the bar lies between the jaws.
        for k in np.flatnonzero(holds).tolist():
            views = reads.views[k]
            holds[k] = any(
                mujoco.mj_geomDistance(views.model, views.data, finger, indices.handle, GRASP_CONTACT_DISTANCE, None)
                < GRASP_CONTACT_DISTANCE
                for finger in indices.fingers
            )
        return holds

    def _reward_terms(
        self, state: Mapping[str, Any], action: np.ndarray, previous_action: np.ndarray
    ) -> dict[str, float]:
        """Every stage-2 reward term (unweighted)."""
        terms = self._reward_terms_batch(
            [self], _batch_of_one(state), np.asarray(action)[None], np.asarray(previous_action)[None],
            np.array([self._terminated]), _CartCommandBatch.of([self]),
        )
        return {name: float(value[0]) for name, value in terms.items()}

    @staticmethod
    def _reward_terms_batch(
        tasks: Sequence["CartPushingTask"],
        state: Mapping[str, Any],
        action: np.ndarray,
        previous_action: np.ndarray,
        terminated: np.ndarray,
        commands: _CartCommandBatch,
    ) -> dict[str, np.ndarray]:
        """:meth:`_reward_terms` of several envs sharing one config: term name -> (N,) values."""
        first = tasks[0]
        qpos, qvel = state["qpos"], state["qvel"]
        lower = stack_rows([task._soft_limits[0] for task in tasks])
        upper = stack_rows([task._soft_limits[1] for task in tasks])
        return {
            **tracking_terms(CartPushingTask._tracking_batch(state, commands)),
            **shared_regularization_terms(state, action, previous_action, lower, upper, commands.speed, terminated),
            "vertical_velocity": rewards.vertical_velocity(state["base_lin_vel"][:, 2]),
            "feet_slide": rewards.feet_slide(state["foot_speeds"], state["foot_forces"] > rewards.FOOT_CONTACT_THRESHOLD),
            "arm_joint_vel": rewards.squared_norm(qvel.take(_ARM, axis=1)),
            "cart_height": rewards.cart_height_violation(
                state["handle_height"], first._cart.nominal_handle_height, first._config.cart_height_tolerance
            ),
            "gripper_closure": rewards.gripper_closure(qpos[:, layout.GRIPPER_INDEX]),
        }

    @staticmethod
    def _tracking_batch(state: Mapping[str, Any], commands: _CartCommandBatch) -> TrackingBatch:
        """What the stage-2 tracking terms and metrics compare: the cart and the gripper against the commands."""
        return TrackingBatch(
            lin_vel_cmd=commands.lin_vel,
            lin_vel=state["cart_velocity"],
            yaw_rate_cmd=commands.yaw_rate,
            yaw_rate=state["cart_yaw_rate"],
            heading_error=state["heading_error"],
            ee_pos_cmd=commands.ee_pos,
            ee_pos=state["ee_pos"],
            ee_quat_cmd=commands.ee_quat,
            ee_quat=state["ee_quat"],
        )

    def _tracking_metrics(self, state: Mapping[str, Any]) -> dict[str, float]:
        """The paper's evaluation errors (for the cart), the grasp and survival of this step."""
        metrics = self._tracking_metrics_batch(_batch_of_one(state), np.array([self._terminated]),
                                               _CartCommandBatch.of([self]))
        return {name: float(value[0]) for name, value in metrics.items()}

    @staticmethod
    def _tracking_metrics_batch(
        state: Mapping[str, Any], terminated: np.ndarray, commands: _CartCommandBatch
    ) -> dict[str, np.ndarray]:
        """:meth:`_tracking_metrics` of several envs: metric name -> (N,) values."""
        return {
            **tracking_metrics(CartPushingTask._tracking_batch(state, commands)),
            "gripper_handle_contact": np.asarray(state["grasped"], dtype=np.float64),
            "survival": np.where(terminated, 0.0, 1.0),
        }

    def _termination_reason(self, physics: mjcf.Physics, state: Mapping[str, Any]) -> str | None:
        """Which failure ended the episode at this step (one of :data:`TERMINATION_REASONS`), or None."""
        return self._termination_batch([self], [physics], _batch_of_one(state))[0]

    @staticmethod
    def _termination_batch(
        tasks: Sequence["CartPushingTask"], physics: Sequence[mjcf.Physics], state: Mapping[str, Any],
        reads: _CartReads | None = None,
    ) -> list[str | None]:
        """:meth:`_termination_reason` of several envs sharing one config (after their grasp timers' update;
        ``reads``: these envs', if read)."""
        first = tasks[0]
        cfg = first._config.termination
        too_low, tilted = pose_terminations(cfg.robot, state["projected_gravity"], state["base_height"])
        fallen = too_low | tilted
        grasp_lost = np.array([task._contact_loss_time for task in tasks]) > cfg.max_contact_loss_time
        height_error = np.abs(state["handle_height"] - first._cart.nominal_handle_height)
        tipped = (height_error > cfg.max_handle_height_deviation) | (state["cart_tilt"] > cfg.max_cart_tilt)
        datas = ([views.data for views in reads.views] if reads is not None
                 else [env_physics.data.ptr for env_physics in physics])
        questions = [task._ids["trunk_ground_questions"] for task in tasks]
        trunk_on_ground = ContactQuestions.answer_batch(datas, questions)[:, 0]
        reasons: list[str | None] = []
        for k in range(len(tasks)):
            if fallen[k] or trunk_on_ground[k]:
                reasons.append("robot_fall")
            elif grasp_lost[k]:
                reasons.append("grasp_lost")
            elif tipped[k]:
                reasons.append("cart_tipped")
            else:
                reasons.append(None)
        return reasons

    # -- policy observation -------------------------------------------------------------------------
    def policy_observation_parts(self, physics: mjcf.Physics) -> dict[str, np.ndarray]:
        """Noise-free components of the 83-d observation, by layout name."""
        return {name: value[0] for name, value in self._own_policy_observation_parts(physics).items()}

    def _own_policy_observation_parts(self, physics: mjcf.Physics) -> dict[str, np.ndarray]:
        """:meth:`_policy_observation_parts_batch` of this env alone (a batch of one)."""
        reads = _CartReads.read([self], [physics])
        return self._policy_observation_parts_batch([self], reads.robot, reads.cart, _CartCommandBatch.of([self]))

    @staticmethod
    def _policy_observation_parts_batch(
        tasks: Sequence["CartPushingTask"], robot: RobotStateBatch, cart: _CartKinematics, commands: _CartCommandBatch
    ) -> dict[str, np.ndarray]:
        """:meth:`policy_observation_parts` of several envs, stacked."""
        robot_yaw = yaw_from_rotation(robot.rotation)
        heading_error = wrap_angle(commands.heading - cart.yaw)
        offset_x, offset_y = cart.x - robot.base_position[:, 0], cart.y - robot.base_position[:, 1]
        cos, sin = np.cos(robot_yaw), np.sin(robot_yaw)
        relative_yaw = cart.yaw - robot_yaw
        return {
            **proprioception_parts(tasks, robot),
            "lin_vel_cmd": commands.lin_vel,
            "yaw_rate_cmd": commands.yaw_rate[:, None],
            "heading_cmd": np.stack([np.sin(heading_error), np.cos(heading_error)], axis=-1),
            "ee_pos_cmd": commands.ee_pos,
            "ee_quat_cmd": commands.ee_quat,
            # The cart's offset from the trunk in the robot's heading frame.
            "cart_pos": np.stack([cos * offset_x + sin * offset_y, -sin * offset_x + cos * offset_y], axis=-1),
            "cart_yaw": np.stack([np.sin(relative_yaw), np.cos(relative_yaw)], axis=-1),
            "cart_vel": np.stack([cart.speed, cart.yaw_rate], axis=-1),
        }

    def _policy_observation(self, physics: mjcf.Physics) -> np.ndarray:
        return noisy_policy_observations([self], self._own_policy_observation_parts(physics))[0]

    # -- batched step ---------------------------------------------------------------------------------
    @classmethod
    def batched_after_step(
        cls, tasks: Sequence["CartPushingTask"], physics: Sequence[mjcf.Physics], observation_names: Sequence[str],
        reader: "CartStepReader | None" = None,
    ) -> BatchedStepOutput | None:
        """The stage-2 step of N envs in one pass (see ``RobotTask.batched_after_step``; ``reader``:
        :meth:`step_reader`'s of these envs, whose physics have just stepped), bit-identical to env-by-env hooks and
        observables; None unless ``RobotTask._can_batch_after_step`` holds.

        The next commands (sampled, or from each env's command source) are still drawn env by env.
        """
        if not cls._can_batch_after_step(tasks, CartPushingTask, observation_names):
            return None
        first = tasks[0]
        for task in tasks:
            task._steps += 1
        reads = reader.read() if reader is not None else _CartReads.read(tasks, physics)
        cart = reads.cart
        dt = control_timesteps_of(tasks)  # composer's property, read once per env and step
        cls._advance_heading_targets(tasks, cart.yaw, dt)
        ee_pos, ee_quat = cls._grasp_targets_in_base_batch(reads)
        for task, position, quat in zip(tasks, ee_pos, ee_quat):
            task._ee_target = (position, quat)
        commands = _CartCommandBatch.of(tasks)  # this step's commands
        state = cls._state_batch(tasks, physics, reads, commands, dt)
        for task, grasped, control_timestep in zip(tasks, state["grasped"].tolist(), dt.tolist()):
            task._update_grasp_timer(grasped, control_timestep)
        reasons = cls._termination_batch(tasks, physics, state, reads)
        for task, reason in zip(tasks, reasons):
            task._set_termination(reason)
        terminated = np.array([reason is not None for reason in reasons])
        action = stack_rows([task._last_action for task in tasks])
        previous_action = stack_rows([task._previous_action for task in tasks])
        terms = cls._reward_terms_batch(tasks, state, action, previous_action, terminated, commands)
        metrics = cls._tracking_metrics_batch(state, terminated, commands)
        cls._record_terms_batch(tasks, terms, metrics)
        for task, env_physics, qvel in zip(tasks, physics, state["qvel"]):
            task._end_step(env_physics, task._random, qvel)

        commands = _CartCommandBatch.of(tasks)  # the observables see the next step's commands
        parts = cls._policy_observation_parts_batch(tasks, state["robot"], cart, commands)
        observations = cls._task_observations_batch(tasks, cart, commands, noisy_policy_observations(tasks, parts),
                                                    [task._curriculum.stage_index for task in tasks])
        total = rewards.weighted_sum(terms, first._config.reward_weights, first.control_timestep).tolist()
        return cls._batched_output(tasks, observation_names, state["robot"], observations, terms, metrics, total,
                                   terminated, [task._episode_done for task in tasks])

    @classmethod
    def step_reader(cls, tasks: Sequence["CartPushingTask"],
                    physics: Sequence[mjcf.Physics]) -> "CartStepReader | None":
        """What :meth:`batched_after_step` reads of these envs' physics, set up once for many steps
        (``RobotTask.step_reader``); for plain ``CartPushingTask``s, as the batched step."""
        return CartStepReader(tasks, physics) if cls is CartPushingTask else None

    @classmethod
    def can_batch_reset_observations(cls, tasks: Sequence["RobotTask"], observation_names: Sequence[str]) -> bool:
        """Where the batched step applies (``RobotTask._can_batch_after_step``); the curriculum stage, which the
        envs share, is reported as of each env's reset."""
        return cls._can_batch_after_step(tasks, CartPushingTask, observation_names)

    @classmethod
    def batched_reset_observations(
        cls,
        tasks: Sequence["CartPushingTask"],
        physics: Sequence[mjcf.Physics],
        observation_names: Sequence[str],
        sizing_names: Sequence[str],
    ) -> dict[str, np.ndarray]:
        """The first observations of N envs just initialized (``RobotTask.batched_reset_observations``), from one
        read of the batch."""
        reads = _CartReads.read(tasks, physics)
        commands = _CartCommandBatch.of(tasks)
        parts = cls._policy_observation_parts_batch(tasks, reads.robot, reads.cart, commands)
        observations = cls._task_observations_batch(tasks, reads.cart, commands,
                                                    reset_policy_observations(tasks, parts, sizing_names),
                                                    [task._stage_index_at_reset for task in tasks])
        return cls._named_observations(tasks, observation_names, reads.robot, observations,
                                       *cls._recorded_terms_batch(tasks))

    @staticmethod
    def _task_observations_batch(
        tasks: Sequence["CartPushingTask"], cart: _CartKinematics, commands: _CartCommandBatch,
        policy_observations: np.ndarray, stage_indices: Sequence[int],
    ) -> dict[str, np.ndarray]:
        """The task's observables other than the reward terms and metrics, (N, ...) each, given the (noisy)
        ``policy_observations``, the commands the observables show and the curriculum stages they report."""
        return {
            "observation": policy_observations,
            "commands/lin_vel": commands.lin_vel,
            "commands/yaw_rate": commands.yaw_rate[:, None],
            "commands/heading": commands.heading[:, None],
            "commands/ee_pos": commands.ee_pos,
            "commands/ee_quat": commands.ee_quat,
            "commands/num_clipped": np.array([[float(task._num_clipped_commands)] for task in tasks]),
            "cart_pose": np.stack([cart.x, cart.y, cart.yaw, cart.speed], axis=-1),
            "curriculum_stage": np.array([[float(stage)] for stage in stage_indices]),
        }


#: The robot observables the stage-2 task enables besides the proprioception.
_ROBOT_OBSERVABLES = ("ee_pos", "ee_quat", "base_lin_vel", "base_height")
#: The keys of :meth:`CartPushingTask._state`.
_STATE_KEYS = ("cart_velocity", "cart_yaw_rate", "heading_error", "handle_height", "cart_tilt", "grasped",
               "base_lin_vel", "projected_gravity", "base_height", "qpos", "qvel", "qacc", "torque", "actuated_qvel",
               "foot_forces", "foot_speeds", "ee_pos", "ee_quat")
_ARM = np.array(layout.ARM_INDICES)  # taken with axis=1, C-ordered (see pamp.tasks.locomotion._ACTUATED)
_X_AXIS = [0, 3, 6]  # the first column of a row-major 3x3 rotation (xmat)


def _batch_of_one(state: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """A single-env state (:meth:`CartPushingTask._state`) as a batch of one env."""
    return {name: np.asarray(value)[None] for name, value in state.items() if name in _STATE_KEYS}

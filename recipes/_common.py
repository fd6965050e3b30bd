"""Shared pieces of pamp's training recipes: config files, PPO models, checkpoints, loggers, env access.

The recipes follow TorchRL's ``sota-implementations/ppo`` layout (a script plus a config file);
hydra is not a dependency, so configs are TOML files read into frozen dataclasses by
:func:`load_config`, which rejects unknown and missing keys. A config may name a ``base`` file
whose values it overrides (the smoke config extends the reference config).

Checkpoints are ``torch.save`` dicts loadable with ``torch.load(..., weights_only=True)``; their
``meta`` section says what produced them (config, git commit, env steps, observation/action sizes).
:func:`load_policy` is the one loader evaluation, reference collection and demos use.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import signal
import subprocess
import sys
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    InteractionType,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import EnvBase, ExplorationType, ParallelEnv, SerialEnv, TransformedEnv, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger

from pamp.robots import layout as robot_layout
from pamp.tasks.commands import CommandConfig
from pamp.tasks.locomotion import HEIGHT_SCAN_SIZE, GaitClockConfig, LocomotionConfig
from pamp.tasks.observation_layout import (
    GAIT_CLOCK_COMPONENT,
    HISTORY_COMPONENT_NAME,
    HISTORY_STEP_SIZE,
    ObservationComponent,
    ObservationLayout,
    check_history_steps,
    history_source_indices,
    is_locomotion_observation_size,
)
from transforms import AMPStateLayout

__all__ = [
    "ACTION_STD_PARAMETER",
    "CHECKPOINT_FORMAT",
    "DIST_PARAM_KEYS",
    "DeterministicPolicy",
    "GAIT_CLOCK_LEGACY_DEFAULTS",
    "OBSERVATION_HISTORY_LEGACY_DEFAULTS",
    "LOGGER_BACKENDS",
    "GracefulShutdown",
    "MODEL_LEGACY_DEFAULTS",
    "ModelConfig",
    "NORMALIZED_OBSERVATION_KEY",
    "OBSERVATION_KEY",
    "PPOModels",
    "VELOCITY_ESTIMATE_KEY",
    "VELOCITY_ESTIMATE_SIZE",
    "VELOCITY_ESTIMATE_TARGET",
    "DetachedConcat",
    "HEIGHT_SCAN_INPUT",
    "PRIVILEGED_CRITIC_INPUTS",
    "PRIVILEGED_NORMALIZED_KEY",
    "PrivilegedInputNormalizer",
    "add_privileged_critic_inputs",
    "add_velocity_estimator",
    "privileged_input_key",
    "update_input_normalizers",
    "RunningMeanStd",
    "amp_state_layout",
    "bounded_action_spec",
    "checkpoint_gait_clock",
    "checkpoint_locomotion_config",
    "checkpoint_observation_history",
    "checkpoint_observation_layout",
    "config_from_dict",
    "config_to_dict",
    "curriculum_states",
    "extend_actor_observation_inputs",
    "extend_observation_inputs",
    "flatten_config",
    "gait_clock_config",
    "get_tasks",
    "git_commit",
    "repo_relative",
    "load_checkpoint",
    "load_config",
    "load_curriculum_states",
    "load_policy",
    "policy_from_checkpoint",
    "drop_csv_rows_after",
    "make_logger",
    "make_ppo_models",
    "velocity_estimator",
    "widen_value_head",
    "mean_ci95",
    "restore_rng_states",
    "rng_states",
    "save_checkpoint",
    "saved_model_config",
]

OBSERVATION_KEY = "observation"
NORMALIZED_OBSERVATION_KEY = "observation_normalized"
#: Where the critic's privileged-input normalizer writes the normalized, concatenated privileged inputs.
PRIVILEGED_NORMALIZED_KEY = "privileged_normalized"
#: The env entries a critic may read beside the policy observation (``[model] critic_privileged_inputs``), with
#: their sizes: noise-free simulator state that the paper's proprioceptive actor does not observe (an asymmetric
#: actor-critic: the critic only exists during training, so it may see what deployment cannot). The stage-1 env
#: reports all of them (its ``robot``, ``commands``, ``terrain_level`` and, on request, ``height_scan`` entries); a dot
#: separates nesting.
#: The :data:`PRIVILEGED_CRITIC_INPUTS` entry that switches the env's ``LocomotionConfig.height_scan`` on.
HEIGHT_SCAN_INPUT = "height_scan"
PRIVILEGED_CRITIC_INPUTS: dict[str, int] = {
    "robot.base_lin_vel": 3,  # what lin-vel tracking pays for, and no proprioceptive entry measures
    "robot.base_ang_vel": 3,
    "robot.projected_gravity": 3,
    "robot.base_height": 1,  # above the ground under the trunk
    "robot.foot_contact_force": 4,  # N, per foot (the gait's phase)
    "robot.joint_pos": robot_layout.NUM_JOINTS,
    "robot.joint_vel": robot_layout.NUM_JOINTS,  # the observation's copy carries +-1.5 rad/s of noise
    "robot.ee_pos": 3,
    "robot.ee_quat": 4,
    "commands.lin_vel": 2,  # the commands without the observation's noise
    "commands.yaw_rate": 1,
    "commands.ee_pos": 3,
    "commands.ee_quat": 4,
    "terrain_level": 1,
    # the trunk's height above 17 x 11 ground points around it; the env reports it only when a critic reads it
    HEIGHT_SCAN_INPUT: HEIGHT_SCAN_SIZE,
}


def privileged_input_key(name: str) -> str | tuple[str, ...]:
    """The tensordict key of a :data:`PRIVILEGED_CRITIC_INPUTS` name (``"robot.base_lin_vel"`` -> a nested key)."""
    if name not in PRIVILEGED_CRITIC_INPUTS:
        raise KeyError(f"unknown privileged critic input {name!r}; valid: {sorted(PRIVILEGED_CRITIC_INPUTS)}")
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts


#: What a velocity estimator (``[model] velocity_estimator_hidden_sizes``) regresses: the trunk's linear velocity in
#: its own frame (m/s), the env's noise-free ``("robot", "base_lin_vel")``.
VELOCITY_ESTIMATE_TARGET = "robot.base_lin_vel"
VELOCITY_ESTIMATE_SIZE = PRIVILEGED_CRITIC_INPUTS[VELOCITY_ESTIMATE_TARGET]
#: Where the actor's velocity estimator writes its estimate (m/s, trunk frame), and where the actor's MLP reads the
#: normalized observation with the estimate, detached, after it.
VELOCITY_ESTIMATE_KEY = "estimated_lin_vel"
ACTOR_INPUT_KEY = "actor_input"
#: Where the actor writes its pre-tanh Gaussian parameters (the collector stores them with each step).
DIST_PARAM_KEYS: tuple[str, str] = ("loc", "scale")
#: Version tag of the checkpoint dict layout written by :func:`save_checkpoint`.
CHECKPOINT_FORMAT = "pamp.ppo_checkpoint/1"
REPO_ROOT = Path(__file__).resolve().parents[1]

ConfigT = TypeVar("ConfigT")


# ----------------------------------------------------------------------------------- config files


def load_config(path: str | Path, schema: type[ConfigT]) -> ConfigT:
    """Reads a TOML config into the dataclass ``schema``; ``base = "other.toml"`` inherits another file.

    Every field of ``schema`` must be given (by the file or its bases); unknown keys, missing keys
    and values of the wrong type raise errors naming the file and the dotted key.
    """
    return config_from_dict(_read_toml_with_bases(Path(path), seen=()), schema, source=str(path))


def _read_toml_with_bases(path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    resolved = path.resolve()
    if resolved in seen:
        raise ValueError(f"config file {path}: 'base' files form a cycle: {[str(p) for p in (*seen, resolved)]}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"config file {path} is not valid TOML: {err}") from None
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise TypeError(f"config file {path}: 'base' must be a file name, got {base!r}")
    return _deep_merge(_read_toml_with_bases(path.parent / base, (*seen, resolved)), data)


def _deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def config_from_dict(data: Mapping[str, Any], schema: type[ConfigT], *, source: str, prefix: str = "") -> ConfigT:
    """Builds the (nested) dataclass ``schema`` from ``data``, strictly: see :func:`load_config`."""
    if not isinstance(data, Mapping):
        raise TypeError(f"{source}: [{prefix.rstrip('.') or 'top level'}] must be a table, got {data!r}")
    hints = typing.get_type_hints(schema)
    names = [f.name for f in dataclasses.fields(schema)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise KeyError(
            f"{source}: unknown config key(s) {[prefix + k for k in unknown]}; "
            f"valid keys{' in [' + prefix.rstrip('.') + ']' if prefix else ''}: {names}"
        )
    missing = [prefix + n for n in names if n not in data]
    if missing:
        raise KeyError(f"{source}: missing config key(s) {missing}")
    values = {name: _coerce(data[name], hints[name], source=source, key=prefix + name) for name in names}
    try:
        return schema(**values)
    except (TypeError, ValueError) as err:
        section = f"[{prefix.rstrip('.')}] " if prefix else ""
        raise type(err)(f"{source}: {section}{err}") from None


def _coerce(value: Any, annotation: Any, *, source: str, key: str) -> Any:
    """``value`` checked against (and converted to) a field annotation; only the types configs use."""
    if dataclasses.is_dataclass(annotation):
        return config_from_dict(value, annotation, source=source, prefix=key + ".")
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(value, inner, source=source, key=key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{source}: config key {key!r} must be a list, got {value!r}")
        if Ellipsis not in args and len(value) != len(args):
            raise TypeError(f"{source}: config key {key!r} must be a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, args[0], source=source, key=f"{key}[{i}]") for i, v in enumerate(value))
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation in (int, float, str, bool) and (type(value) is not annotation):
        raise TypeError(f"{source}: config key {key!r} must be {annotation.__name__}, got {value!r}")
    return value


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as plain JSON/TOML-friendly values (tuples become lists)."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(config)


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, Mapping):
            flat.update(flatten_config(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


# ----------------------------------------------------------------------------------------- models


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Actor and critic MLPs (the paper: hidden sizes [512, 256, 128] for both) and the input normalizer."""

    actor_hidden_sizes: tuple[int, ...]
    critic_hidden_sizes: tuple[int, ...]
    activation: str  # a name of ACTIVATIONS
    init_action_std: float  # initial pre-tanh std of the TanhNormal policy
    #: The initial pre-tanh std of the arm's six joints and of the gripper is ``init_action_std`` times
    #: this. The arm's actions are scaled by 1.5 rad (layout.ACTION_SCALE) instead of the legs' 0.5-1 rad,
    #: so the same std jerks it harder, and every jerk shakes the trunk; the gripper (0.022 m per unit
    #: action) does nothing in stage 1 and follows the arm.
    arm_init_std_factor: float
    #: Floor of the pre-tanh std (the scale is clamped to it): keeps PPO exploring where the entropy would
    #: collapse (session-4 run v7). 1e-4 is TensorDict's default, what checkpoints before it ran with.
    min_action_std: float
    observation_clip: float  # normalized observations are clipped to +-this
    #: The policy's leg actions are bounded to +-this (hip, thigh, calf) inside the env's [-1, 1]
    #: box, i.e. PD targets within bound x ``layout.ACTION_SCALE`` of the default pose; 1 = the whole box.
    leg_action_bound: tuple[float, float, float]
    #: Env entries the critic reads beside the observation (names of :data:`PRIVILEGED_CRITIC_INPUTS`), normalized
    #: by a second normalizer of their own; empty: the critic reads what the actor does. Not in the paper.
    critic_privileged_inputs: tuple[str, ...]
    #: Hidden sizes of a velocity estimator: an MLP on the normalized observation that regresses the trunk's linear
    #: velocity (:data:`VELOCITY_ESTIMATE_TARGET`, the simulator's) and whose estimate, detached, the actor reads after
    #: the observation (concurrent state estimation; its loss is ``[loss] velocity_estimation_coeff``). Empty (the
    #: default): none, the paper's actor. Not in the paper.
    velocity_estimator_hidden_sizes: tuple[int, ...]

    def __post_init__(self) -> None:
        for name in ("actor_hidden_sizes", "critic_hidden_sizes"):
            sizes = getattr(self, name)
            if not sizes or any(s <= 0 for s in sizes):
                raise ValueError(f"model.{name}={list(sizes)} must be a non-empty list of positive ints")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"model.activation={self.activation!r}; valid: {sorted(ACTIVATIONS)}")
        if not self.init_action_std > 0:
            raise ValueError(f"model.init_action_std={self.init_action_std} must be positive")
        if not (self.arm_init_std_factor > 0 and math.isfinite(self.arm_init_std_factor)):
            raise ValueError(f"model.arm_init_std_factor={self.arm_init_std_factor} must be positive and finite")
        smallest_std = self.init_action_std * min(1.0, self.arm_init_std_factor)
        if not 0 < self.min_action_std <= smallest_std:
            raise ValueError(f"model.min_action_std={self.min_action_std} must lie in (0, {smallest_std:g}], "
                             f"the smallest initial std (init_action_std={self.init_action_std}, "
                             f"arm_init_std_factor={self.arm_init_std_factor})")
        if not self.observation_clip > 0:
            raise ValueError(f"model.observation_clip={self.observation_clip} must be positive")
        if len(self.leg_action_bound) != 3 or not all(0 < bound <= 1 for bound in self.leg_action_bound):
            raise ValueError(f"model.leg_action_bound={list(self.leg_action_bound)} must lie in (0, 1] "
                             f"(hip, thigh, calf)")
        if any(isinstance(s, bool) or not isinstance(s, int) or s <= 0 for s in self.velocity_estimator_hidden_sizes):
            raise ValueError(f"model.velocity_estimator_hidden_sizes={list(self.velocity_estimator_hidden_sizes)} must "
                             f"be positive ints ([] for no estimator)")
        unknown = [name for name in self.critic_privileged_inputs if name not in PRIVILEGED_CRITIC_INPUTS]
        if unknown:
            raise ValueError(f"model.critic_privileged_inputs has unknown entries {unknown}; "
                             f"valid: {sorted(PRIVILEGED_CRITIC_INPUTS)}")
        if len(set(self.critic_privileged_inputs)) != len(self.critic_privileged_inputs):
            raise ValueError(f"model.critic_privileged_inputs={list(self.critic_privileged_inputs)} repeats an entry")

    @property
    def estimates_velocity(self) -> bool:
        """Whether the actor has a velocity estimator (and reads its estimate)."""
        return bool(self.velocity_estimator_hidden_sizes)

    @property
    def actor_extra_inputs(self) -> int:
        """How many inputs the actor's MLP reads after the observation: the velocity estimate's, or none."""
        return VELOCITY_ESTIMATE_SIZE if self.estimates_velocity else 0

    @property
    def privileged_input_size(self) -> int:
        """How many privileged entries the critic reads beside the observation (0: none)."""
        return sum(PRIVILEGED_CRITIC_INPUTS[name] for name in self.critic_privileged_inputs)

    def policy_action_spec(self, env_action_spec: Bounded) -> Bounded:
        """The box the policy acts in: the env's, with each leg joint's range shrunk by its bound about the centre."""
        if env_action_spec.shape[-1] != robot_layout.NUM_ACTIONS:
            raise ValueError(f"the action spec has {env_action_spec.shape[-1]} entries, "
                             f"the robot {robot_layout.NUM_ACTIONS}")
        kinds = (robot_layout.HIP_INDICES, robot_layout.THIGH_INDICES, robot_layout.CALF_INDICES)
        bound_by_joint = {joint: bound for joints, bound in zip(kinds, self.leg_action_bound) for joint in joints}
        fraction = torch.tensor(  # action k drives joint ACTUATED_INDICES[k]; the arm keeps the whole box
            [bound_by_joint.get(joint, 1.0) for joint in robot_layout.ACTUATED_INDICES],
            dtype=env_action_spec.dtype, device=env_action_spec.device,
        )
        low, high = env_action_spec.space.low, env_action_spec.space.high
        centre, half_width = (high + low) / 2, (high - low) / 2
        return Bounded(low=centre - fraction * half_width, high=centre + fraction * half_width,
                       shape=env_action_spec.shape, dtype=env_action_spec.dtype, device=env_action_spec.device)


#: ``[model]`` settings that checkpoints written before them predate, as those checkpoints ran.
MODEL_LEGACY_DEFAULTS: dict[str, Any] = {"leg_action_bound": [1.0, 1.0, 1.0], "min_action_std": 1e-4,
                                         "arm_init_std_factor": 1.0, "critic_privileged_inputs": [],
                                         "velocity_estimator_hidden_sizes": []}


ACTIVATIONS: dict[str, type[nn.Module]] = {"elu": nn.ELU, "relu": nn.ReLU, "tanh": nn.Tanh}


class RunningMeanStd(nn.Module):
    """Observation normalizer ``clip((x - mean) / sqrt(var + eps))`` with running statistics.

    The statistics change only through :meth:`update` (called by the training loop on each
    collected batch), never in :meth:`forward`, so collection and the PPO update of one iteration
    see the same normalization. They are float64 buffers: saved and restored bit-exactly with the
    module's ``state_dict``. :meth:`freeze` makes :meth:`update` an error (evaluation).
    """

    #: Variance floor: a component that never varies (std 0) maps to 0 instead of dividing by ~0.
    EPS = 1e-4

    def __init__(self, size: int, *, clip: float) -> None:
        super().__init__()
        self.size = int(size)
        self.clip = float(clip)
        self.frozen = False
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(self.size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(self.size, dtype=torch.float64))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """The normalized, clipped observation, in the observation's dtype."""
        scale = torch.rsqrt(self.var + self.EPS)
        normalized = (observation.to(torch.float64) - self.mean) * scale
        return normalized.clamp(-self.clip, self.clip).to(observation.dtype)

    @torch.no_grad()
    def update(self, observations: torch.Tensor) -> None:
        """Merges a batch ``(..., size)`` into the statistics (Chan et al.'s parallel mean/variance)."""
        if self.frozen:
            raise RuntimeError("RunningMeanStd is frozen (evaluation); its statistics cannot be updated")
        if observations.shape[-1] != self.size:
            raise ValueError(f"observations have size {observations.shape[-1]}, the normalizer {self.size}")
        batch = observations.reshape(-1, self.size).to(torch.float64)
        n = batch.shape[0]
        if n == 0:
            return
        batch_mean = batch.mean(0)
        batch_var = batch.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta.square() * self.count * n / total
        # In place: ClipPPOLoss and GAE hold references to these buffers.
        self.mean.add_(delta * n / total)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def freeze(self) -> "RunningMeanStd":
        """Forbids further updates; returns ``self``."""
        self.frozen = True
        return self

    def extra_repr(self) -> str:
        return f"size={self.size}, clip={self.clip}, count={int(self.count)}, frozen={self.frozen}"


class PrivilegedInputNormalizer(RunningMeanStd):
    """A :class:`RunningMeanStd` over several inputs, concatenated in order (the critic's privileged entries)."""

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        """The concatenated inputs, normalized and clipped."""
        return super().forward(torch.cat(inputs, dim=-1))


def update_input_normalizers(normalizer: RunningMeanStd, critic: TensorDictModuleBase, data: TensorDictBase) -> None:
    """Merges a collected batch into the observation normalizer and into the critic's privileged-input one, if any."""
    normalizer.update(data[OBSERVATION_KEY])
    for module in critic.modules():
        if isinstance(module, TensorDictModule) and isinstance(module.module, PrivilegedInputNormalizer):
            module.module.update(torch.cat([data[key] for key in module.in_keys], dim=-1))


#: The actor's log-std parameter (``AddStateIndependentNormalScale``'s), as named in its state dict.
ACTION_STD_PARAMETER = "state_independent_scale"


class PPOModels(NamedTuple):
    """The actor, the critic and the observation normalizer both of them start with."""

    actor: ProbabilisticActor
    critic: TensorDictSequential
    normalizer: RunningMeanStd


class DetachedConcat(nn.Module):
    """Concatenates its inputs on the last axis, all but the first detached: the actor reads an estimate without
    sending PPO's gradient into the estimator (which its own regression loss trains)."""

    def forward(self, first: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        """``cat([first, *(r.detach() for r in rest)], -1)``."""
        return torch.cat([first, *(tensor.detach().to(first.dtype) for tensor in rest)], dim=-1)


def velocity_estimator(actor: ProbabilisticActor) -> TensorDictSequential | None:
    """The part of ``actor`` that computes its velocity estimate (normalizer and estimator, the actor's own modules,
    written to :data:`VELOCITY_ESTIMATE_KEY`); None for an actor without one."""
    network = actor.module[0]  # ProbabilisticActor: [the network that writes loc and scale, the distribution module]
    if VELOCITY_ESTIMATE_KEY not in network.out_keys:
        return None
    return network.select_subsequence(out_keys=[VELOCITY_ESTIMATE_KEY])


def make_ppo_models(
    config: ModelConfig,
    observation_size: int,
    action_spec: Bounded,
    *,
    return_log_prob: bool = True,
    value_size: int = 1,
) -> PPOModels:
    """A ``TanhNormal`` actor inside the env's ``action_spec`` box and a value critic, sharing one normalizer.

    Actor: normalizer -> MLP -> (loc, state-independent scale) -> ``TanhNormal(low, high)`` over
    ``config.policy_action_spec(action_spec)``; its deterministic action is ``tanh(loc)`` mapped into
    that box. With ``config.velocity_estimator_hidden_sizes`` an estimator MLP on the normalized observation
    writes :data:`VELOCITY_ESTIMATE_KEY`, and the actor's MLP reads the normalized observation with the estimate
    (detached) after it (:func:`velocity_estimator` returns the estimator's part, for its regression loss). Critic: normalizer -> MLP -> state value (``value_size`` of them: one per objective under
    advantage mixing); with ``config.critic_privileged_inputs`` the MLP also reads those entries, concatenated and
    normalized by a :class:`PrivilegedInputNormalizer` of the critic's own (in its state dict).
    """
    if isinstance(value_size, bool) or not isinstance(value_size, int) or value_size < 1:
        raise ValueError(f"value_size={value_size!r} must be a positive int")
    if not isinstance(action_spec, Bounded):
        raise TypeError(f"the policy needs a Bounded action spec, got {type(action_spec).__name__}")
    action_spec = config.policy_action_spec(action_spec)
    action_size = action_spec.shape[-1]
    activation = ACTIVATIONS[config.activation]
    normalizer = RunningMeanStd(observation_size, clip=config.observation_clip)
    normalize = TensorDictModule(normalizer, in_keys=[OBSERVATION_KEY], out_keys=[NORMALIZED_OBSERVATION_KEY])
    scale = AddStateIndependentNormalScale(action_size, scale_mapping="exp", init_value=math.log(config.init_action_std),
                                           scale_lb=config.min_action_std)
    with torch.no_grad():  # actions past the legs' drive the arm and the gripper (layout.ACTUATED_JOINT_NAMES)
        getattr(scale, ACTION_STD_PARAMETER)[robot_layout.NUM_LEG_JOINTS:] += math.log(config.arm_init_std_factor)
    actor_net = nn.Sequential(
        MLP(in_features=observation_size + config.actor_extra_inputs, out_features=action_size,
            num_cells=list(config.actor_hidden_sizes), activation_class=activation),
        scale,
    )
    actor_modules: list[TensorDictModuleBase] = [normalize]
    actor_input = NORMALIZED_OBSERVATION_KEY
    if config.estimates_velocity:
        estimator = MLP(in_features=observation_size, out_features=VELOCITY_ESTIMATE_SIZE,
                        num_cells=list(config.velocity_estimator_hidden_sizes), activation_class=activation)
        actor_modules += [
            TensorDictModule(estimator, in_keys=[NORMALIZED_OBSERVATION_KEY], out_keys=[VELOCITY_ESTIMATE_KEY]),
            TensorDictModule(DetachedConcat(), in_keys=[NORMALIZED_OBSERVATION_KEY, VELOCITY_ESTIMATE_KEY],
                             out_keys=[ACTOR_INPUT_KEY]),
        ]
        actor_input = ACTOR_INPUT_KEY
    actor = ProbabilisticActor(
        TensorDictSequential(
            *actor_modules, TensorDictModule(actor_net, in_keys=[actor_input], out_keys=list(DIST_PARAM_KEYS))
        ),
        in_keys=list(DIST_PARAM_KEYS),
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=return_log_prob,
        default_interaction_type=InteractionType.DETERMINISTIC,
    )
    critic_modules: list[TensorDictModuleBase] = [normalize]
    critic_in_keys = [NORMALIZED_OBSERVATION_KEY]
    if config.critic_privileged_inputs:
        privileged = PrivilegedInputNormalizer(config.privileged_input_size, clip=config.observation_clip)
        critic_modules.append(TensorDictModule(privileged, out_keys=[PRIVILEGED_NORMALIZED_KEY],
                                               in_keys=[privileged_input_key(n) for n in config.critic_privileged_inputs]))
        critic_in_keys.append(PRIVILEGED_NORMALIZED_KEY)
    critic = TensorDictSequential(
        *critic_modules,
        ValueOperator(  # torchrl's MLP concatenates its inputs
            MLP(in_features=observation_size + config.privileged_input_size, out_features=value_size,
                num_cells=list(config.critic_hidden_sizes), activation_class=activation),
            in_keys=critic_in_keys,
        ),
    )
    return PPOModels(actor, critic, normalizer)


def bounded_action_spec(low: Sequence[float], high: Sequence[float]) -> Bounded:
    """The unbatched action box ``[low, high]`` (float32)."""
    low_t = torch.as_tensor(low, dtype=torch.float32)
    high_t = torch.as_tensor(high, dtype=torch.float32)
    return Bounded(low=low_t, high=high_t, shape=low_t.shape, dtype=torch.float32)


class DeterministicPolicy(TensorDictModuleBase):
    """Runs a probabilistic actor with its deterministic action, whatever exploration type is set outside.

    Collectors call their policy under ``set_exploration_type(RANDOM)``; this wrapper makes
    evaluation and reference collection use the mean action (``tanh(loc)`` for ``TanhNormal``).
    """

    def __init__(self, actor: ProbabilisticActor) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the deterministic action (and the actor's intermediate outputs) into ``tensordict``."""
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(tensordict)


def saved_model_config(meta: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's ``meta.model`` with the settings it predates filled in as it ran."""
    return {**MODEL_LEGACY_DEFAULTS, **meta["model"]}


def load_policy(checkpoint_path: str | Path, device: str | torch.device = "cpu") -> DeterministicPolicy:
    """The checkpoint's actor with its frozen observation normalizer, acting deterministically.

    Its observation layout (77-d, or 79 with the gait clock :func:`checkpoint_gait_clock` names, plus 30 per step
    of :func:`checkpoint_observation_history`) is checked against the checkpoint's config.

    Reads ``"observation"`` (the 77-d policy input, 79 with a gait clock, more with a history) and writes
    ``"action"`` (19, in [-1, 1]), with the actor's intermediate entries (the normalized observation, ``loc`` and
    ``scale``; with a velocity estimator also :data:`VELOCITY_ESTIMATE_KEY`, which evaluation reports on).
    """
    return policy_from_checkpoint(load_checkpoint(checkpoint_path), source=str(checkpoint_path), device=device)


def policy_from_checkpoint(checkpoint: Mapping[str, Any], *, source: str,
                           device: str | torch.device = "cpu") -> DeterministicPolicy:
    """:func:`load_policy` of a checkpoint already read with :func:`load_checkpoint` (``source`` names it in errors)."""
    meta = checkpoint["meta"]
    checkpoint_observation_layout(meta, source=source)
    model_config = config_from_dict(saved_model_config(meta), ModelConfig, source=f"{source} (meta.model)")
    action_spec = bounded_action_spec(meta["action_low"], meta["action_high"])
    models = make_ppo_models(model_config, meta["observation_size"], action_spec, return_log_prob=False)
    try:
        models.actor.load_state_dict(checkpoint["actor"])
    except RuntimeError as err:
        raise ValueError(f"checkpoint {source}: actor weights do not fit meta.model: {err}") from None
    models.normalizer.freeze()
    return DeterministicPolicy(models.actor).to(device).eval()


# ------------------------------------------------------------------------------------ checkpoints


def save_checkpoint(path: str | Path, checkpoint: Mapping[str, Any]) -> Path:
    """Writes ``checkpoint`` (which needs a ``meta`` dict) atomically: a crash never leaves half a file."""
    if "meta" not in checkpoint:
        raise KeyError("a checkpoint needs a 'meta' entry")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(dict(checkpoint), tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(
    path: str | Path,
    *,
    observation_size: int | None = None,
    action_size: int = robot_layout.NUM_ACTIONS,
) -> dict[str, Any]:
    """Loads a :func:`save_checkpoint` file (``weights_only``) and checks its format and sizes against the env's.

    ``observation_size`` None accepts any stage-1 layout's size (:func:`is_locomotion_observation_size`); the
    size that goes with the checkpoint's config is checked by :func:`checkpoint_observation_layout`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises pickle/zip errors of many types for a file that is no checkpoint
        raise ValueError(f"checkpoint {path} cannot be read as a torch checkpoint: {err}") from None
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("meta"), dict):
        raise ValueError(f"checkpoint {path} has no 'meta' section: not a pamp checkpoint")
    meta = checkpoint["meta"]
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path}: format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    if observation_size is None and not is_locomotion_observation_size(meta.get("observation_size")):
        raise ValueError(f"checkpoint {path}: meta.observation_size={meta.get('observation_size')!r} is no stage-1 "
                         f"layout's size (77, or 79 with a gait clock, plus 30 per step of history)")
    for key, expected in (("observation_size", observation_size), ("action_size", action_size)):
        if expected is not None and meta.get(key) != expected:
            raise ValueError(f"checkpoint {path}: meta.{key}={meta.get(key)!r}, but the env has {expected}")
    for key in ("model", "action_low", "action_high"):
        if key not in meta:
            raise KeyError(f"checkpoint {path}: meta has no {key!r} entry")
    if "actor" not in checkpoint:
        raise KeyError(f"checkpoint {path} has no 'actor' weights")
    return checkpoint


#: A ``[task]`` without gait-clock settings (every checkpoint before session 11) ran without a clock.
GAIT_CLOCK_LEGACY_DEFAULTS: dict[str, Any] = {"gait_clock_frequency": 0.0, "gait_duty_factor": 0.5,
                                              "gait_swing_lift": 0.0, "gait_swing_lift_iterations": [0, 0]}


def gait_clock_config(frequency: float, duty_factor: float) -> GaitClockConfig | None:
    """The ``[task]`` gait-clock settings as a :class:`GaitClockConfig`; frequency 0 means no clock (None)."""
    if isinstance(frequency, bool) or not isinstance(frequency, (int, float)) or frequency < 0:
        raise ValueError(f"task.gait_clock_frequency={frequency!r} must be 0 (no clock) or a positive number of Hz")
    try:
        # Checked also without a clock: a bad duty factor is a typo either way.
        clock = GaitClockConfig(frequency=float(frequency) or GaitClockConfig.frequency, duty_factor=duty_factor)
    except ValueError as err:
        raise ValueError(f"task.gait_clock_frequency / task.gait_duty_factor: {err}") from None
    return clock if frequency else None


def checkpoint_gait_clock(meta: Mapping[str, Any]) -> GaitClockConfig | None:
    """The gait clock a train_reference checkpoint's policy was trained with (None for the paper's 77-d policy)."""
    task = {**GAIT_CLOCK_LEGACY_DEFAULTS, **meta.get("config", {}).get("task", {})}
    return gait_clock_config(task["gait_clock_frequency"], task["gait_duty_factor"])


#: A ``[task]`` without ``observation_history`` (every checkpoint before session 22) observed the present step only.
OBSERVATION_HISTORY_LEGACY_DEFAULTS: dict[str, Any] = {"observation_history": 0}


def checkpoint_observation_history(meta: Mapping[str, Any]) -> int:
    """The steps of proprioceptive history a train_reference checkpoint's policy observes (0: the paper's present);
    a bad value is a ValueError naming ``meta.config.task.observation_history``."""
    task = {**OBSERVATION_HISTORY_LEGACY_DEFAULTS, **meta.get("config", {}).get("task", {})}
    return check_history_steps(task["observation_history"], "checkpoint meta.config.task.observation_history")


def checkpoint_locomotion_config(meta: Mapping[str, Any], base: LocomotionConfig | None = None) -> LocomotionConfig:
    """``base`` (default ``LocomotionConfig()``) observing what a train_reference checkpoint's policy observes.

    The one place that knows which env options shape the policy's observation (its gait clock and its steps of
    proprioceptive history): every script that rolls a checkpoint out builds its env config through here.
    """
    return dataclasses.replace(LocomotionConfig() if base is None else base,
                               gait_clock=checkpoint_gait_clock(meta),
                               observation_history=checkpoint_observation_history(meta))


def checkpoint_observation_layout(meta: Mapping[str, Any], *, source: str) -> ObservationLayout:
    """The observation layout of a checkpoint's policy, checked against its recorded ``observation_size``."""
    layout = checkpoint_locomotion_config(meta).observation_layout
    if meta.get("observation_size") != layout.size:
        raise ValueError(f"checkpoint {source}: meta.observation_size={meta.get('observation_size')!r}, but its "
                         f"config's layout {list(layout.names)} has {layout.size} entries")
    return layout


#: Initial statistics of an input a warm start appends: the gait clock's sine and cosine of a uniform
#: phase have mean 0 and variance 1/2.
APPENDED_INPUT_MEAN, APPENDED_INPUT_VAR = 0.0, 0.5


def widen_value_head(state: Mapping[str, torch.Tensor], template: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A one-value critic's state dict for the critic ``template`` (a state dict) with more value outputs.

    The output layer's row and bias are kept for the first value (locomotion under advantage mixing:
    it starts at the source's value of the whole reward) and the further values start at 0; the
    critic re-fits both within a few iterations. Any other shape difference is a ValueError.
    """
    widened = {}
    for name, value in state.items():
        if name not in template:
            raise ValueError(f"critic state entry {name!r} is not in the target critic")
        target = template[name]
        if value.shape != target.shape:
            if value.shape[0] != 1 or value.shape[1:] != target.shape[1:]:
                raise ValueError(f"critic entry {name!r}: shape {tuple(value.shape)} cannot become "
                                 f"{tuple(target.shape)} (only a single value output widens)")
            value = torch.cat([value, value.new_zeros((target.shape[0] - 1, *value.shape[1:]))])
        widened[name] = value
    return widened


def _with_input_columns(weight: torch.Tensor, extra: int, scale: float,
                        generator: torch.Generator | None, at: int | None = None) -> torch.Tensor:
    """An input layer's ``weight`` (out, in) with ``extra`` new input columns before column ``at`` (None: at the end):
    ``scale`` times PyTorch's default ``nn.Linear`` initialization for the widened layer (uniform in
    +-1/sqrt(inputs)), drawn from ``generator``."""
    at = weight.shape[1] if at is None else at
    bound = scale / math.sqrt(weight.shape[1] + extra)
    columns = torch.rand(weight.shape[0], extra, generator=generator, dtype=weight.dtype) * 2 - 1
    return torch.cat([weight[:, :at], bound * columns, weight[:, at:]], dim=1)


def add_privileged_critic_inputs(state: Mapping[str, torch.Tensor], template: Mapping[str, torch.Tensor],
                                 observation_size: int, *, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """A critic's state dict for the critic ``template`` (a state dict) that reads more privileged inputs than it.

    The source reads none, or a list that the template's extends at its end. The observation normalizer (the
    sequence's first module) is kept; the privileged normalizer starts as the template's (no statistics yet: the
    first batch sets them; its sample count is shared by all its columns, so appended columns could not start from
    their own); the value MLP (the second module of a critic without privileged inputs, the third with them) keeps
    its weights, and its input layer gets columns for the new entries, drawn like PyTorch's default ``nn.Linear``
    initialization from ``generator``: the critic re-fits its values within a few updates, and zero columns would
    grow only as fast as the learning rate allows (session 11). The other layers pass through as they are
    (:func:`widen_value_head` then widens a one-value head for advantage mixing); entries that match neither kind
    of source critic are a ValueError.
    """
    source_reads_privileged = any(name.startswith("module.2.") for name in state)
    source_prefix = "module.2." if source_reads_privileged else "module.1."
    source_value = [name for name in state if name.startswith(source_prefix)]
    target_value = [name for name in template if name.startswith("module.2.")]
    renamed = {"module.2." + name[len(source_prefix):]: name for name in source_value}
    modules = ("module.0.", "module.1.", "module.2.") if source_reads_privileged else ("module.0.", "module.1.")
    if set(renamed) != set(target_value) or any(not name.startswith(modules) for name in state):
        raise ValueError(f"critic entries {sorted(state)} do not match a critic with fewer privileged inputs than "
                         f"{sorted(template)}")
    result = {}
    for name, target in template.items():
        if name.startswith("module.0."):
            value = state[name]
        elif name.startswith("module.1."):
            value = target.clone()
        else:
            value = state[renamed[name]]
            if value.ndim == 2 and value.shape[1] >= observation_size and target.shape[1] > value.shape[1]:
                value = _with_input_columns(value, target.shape[1] - value.shape[1], 1.0, generator)
        if name.startswith(("module.0.", "module.1.")) and value.shape != target.shape:
            raise ValueError(f"critic entry {name!r}: shape {tuple(value.shape)} cannot become {tuple(target.shape)}")
        result[name] = value
    return result


#: State-dict prefixes of an actor's modules: the network's sequence without a velocity estimator is [normalizer, MLP],
#: with one [normalizer, estimator, DetachedConcat, MLP] (:func:`make_ppo_models`).
_ACTOR_NORMALIZER_PREFIX, _ACTOR_MLP_PREFIX = "module.0.module.0.", "module.0.module.1."
_ACTOR_ESTIMATOR_PREFIX, _ESTIMATOR_ACTOR_MLP_PREFIX = "module.0.module.1.", "module.0.module.3."


def add_velocity_estimator(state: Mapping[str, torch.Tensor], template: Mapping[str, torch.Tensor],
                           observation_size: int) -> dict[str, torch.Tensor]:
    """An actor's state dict (``state``, without a velocity estimator) for ``template``'s actor, which has one.

    The normalizer and the MLP keep their weights; the MLP's input layer gets :data:`VELOCITY_ESTIMATE_SIZE` columns
    at 0 for the estimate, after the observation's, so the actor acts as it did (up to float rounding) until training
    moves them; the estimator starts as the template's (freshly initialized: its regression loss fits it within
    a few hundred updates, while the actor does not read it yet). Entries that match no such actor are a ValueError.
    """
    mlp = {_ESTIMATOR_ACTOR_MLP_PREFIX + name[len(_ACTOR_MLP_PREFIX):]: name
           for name in state if name.startswith(_ACTOR_MLP_PREFIX)}
    unknown = [name for name in state if not name.startswith((_ACTOR_NORMALIZER_PREFIX, _ACTOR_MLP_PREFIX))]
    if unknown or set(mlp) != {name for name in template if name.startswith(_ESTIMATOR_ACTOR_MLP_PREFIX)}:
        raise ValueError(f"actor entries {sorted(state)} do not match an actor without a velocity estimator for the "
                         f"actor {sorted(template)}")
    result, widened = {}, 0
    for name, target in template.items():
        if name.startswith(_ESTIMATOR_ACTOR_MLP_PREFIX):
            value = state[mlp[name]]
            if value.ndim == 2 and value.shape[1] == observation_size:  # the MLP's input layer (out, in)
                value = _with_input_columns(value, VELOCITY_ESTIMATE_SIZE, 0.0, None)
                widened += 1
        elif name.startswith(_ACTOR_ESTIMATOR_PREFIX):
            value = target.clone()
        else:
            value = state[name]
        if value.shape != target.shape:
            raise ValueError(f"actor entry {name!r}: shape {tuple(value.shape)} cannot become {tuple(target.shape)}")
        result[name] = value
    if widened != 1:
        raise ValueError(f"{widened} of the actor MLP's weight matrices take {observation_size} inputs; expected one")
    return result


def extend_observation_inputs(state: Mapping[str, torch.Tensor], source: ObservationLayout,
                              target: ObservationLayout, *, init_scale: float = 0.0,
                              generator: torch.Generator | None = None,
                              trailing_inputs: int = 0) -> dict[str, torch.Tensor]:
    """A PPO module's state dict (actor, critic or normalizer) for ``target``, a layout that appends inputs to ``source``.

    The first layer's weights (``trailing_inputs``: how many inputs it reads after the observation, a critic's
    privileged entries) get new columns for the new inputs, after the observation's: ``init_scale`` times PyTorch's default
    ``nn.Linear`` initialization (uniform in +-1/sqrt(inputs), drawn from ``generator``). At 0 (the default)
    the networks compute what they did (up to float rounding: the sums run over more terms) until
    training moves them; but a column grows only as fast
    as the learning rate lets it (session 11: ~5 % of a trained column's norm in 0.6 M steps), so a policy
    that should act on the new inputs starts from a random dependence on them instead. The normalizer's
    statistics for the new entries come from :func:`_appended_statistic` (its sample count is shared, so the
    new entries adapt slowly).
    """
    if not (init_scale >= 0 and math.isfinite(init_scale)):
        raise ValueError(f"init_scale={init_scale!r} must be a finite number >= 0")
    if target.components[:len(source.components)] != source.components:
        raise ValueError(f"layout {list(target.names)} does not extend {list(source.names)}")
    old, extra = source.size, target.size - source.size
    if extra == 0:
        return dict(state)
    extended, first_layers = {}, 0
    for name, value in state.items():
        if value.ndim == 2 and value.shape[1] == old + trailing_inputs:  # an MLP's input layer (out, in)
            value = _with_input_columns(value, extra, init_scale, generator, at=old)
            first_layers += 1
        elif value.ndim == 1 and value.shape[0] == old and name.rsplit(".", 1)[-1] in ("mean", "var"):
            value = torch.cat([value, _appended_statistic(value, target.components[len(source.components):],
                                                          target, name.endswith("mean"))])
        extended[name] = value
    if first_layers > 1:
        raise ValueError(f"{first_layers} weight matrices take {old + trailing_inputs} inputs; expected at most one "
                         f"(the input layer)")
    if first_layers == 0 and any(value.ndim == 2 for value in state.values()):  # a network, not a normalizer
        raise ValueError(f"no weight matrix takes {old} + {trailing_inputs} inputs (the observation and the inputs "
                         f"after it): not a network of layout {list(source.names)}")
    return extended


def extend_actor_observation_inputs(state: Mapping[str, torch.Tensor], source: ObservationLayout,
                                    target: ObservationLayout, *, init_scale: float = 0.0,
                                    generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """:func:`extend_observation_inputs` for an actor's state dict, with or without a velocity estimator.

    With one, the MLP's input layer reads the estimate after the observation (the new columns go between, at
    ``init_scale``), and the estimator's own input layer gets columns at 0 for the new inputs: it computes what it did
    until its regression loss teaches it to use them.
    """
    if not any(name.startswith(_ESTIMATOR_ACTOR_MLP_PREFIX) for name in state):
        return extend_observation_inputs(state, source, target, init_scale=init_scale, generator=generator)
    estimator = {name: value for name, value in state.items() if name.startswith(_ACTOR_ESTIMATOR_PREFIX)}
    rest = {name: value for name, value in state.items() if not name.startswith(_ACTOR_ESTIMATOR_PREFIX)}
    return {**extend_observation_inputs(rest, source, target, init_scale=init_scale, generator=generator,
                                        trailing_inputs=VELOCITY_ESTIMATE_SIZE),
            **extend_observation_inputs(estimator, source, target, generator=generator)}


def _appended_statistic(statistic: torch.Tensor, appended: Sequence[ObservationComponent], layout: ObservationLayout,
                        is_mean: bool) -> torch.Tensor:
    """A normalizer's initial mean or variance for the ``appended`` components of ``layout``, given the source's
    ``statistic`` over the entries before them: a history step repeats its source entries' statistics, which it
    shares (the normalizer's count is shared, so a poor start would adapt slowly); the gait clock gets
    :data:`APPENDED_INPUT_MEAN` and :data:`APPENDED_INPUT_VAR`."""
    parts = []
    for component in appended:
        if component.name == HISTORY_COMPONENT_NAME:
            parts.append(statistic[torch.as_tensor(history_source_indices(layout))].repeat(
                component.size // HISTORY_STEP_SIZE))
        elif component.name == GAIT_CLOCK_COMPONENT.name:
            parts.append(statistic.new_full((component.size,), APPENDED_INPUT_MEAN if is_mean else APPENDED_INPUT_VAR))
        else:
            raise ValueError(f"no initial normalizer statistics for the appended observation component "
                             f"{component.name!r} (known: {GAIT_CLOCK_COMPONENT.name!r}, {HISTORY_COMPONENT_NAME!r})")
    return torch.cat(parts)


def rng_states() -> dict[str, Any]:
    """torch, numpy and Python global RNG states as ``weights_only``-loadable values."""
    name, keys, position, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"name": name, "keys": keys.tolist(), "pos": int(position), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached)},
        "python": random.getstate(),
    }


def restore_rng_states(states: Mapping[str, Any]) -> None:
    """Inverse of :func:`rng_states`."""
    torch.set_rng_state(states["torch"])
    numpy_state = states["numpy"]
    np.random.set_state((numpy_state["name"], np.asarray(numpy_state["keys"], dtype=np.uint32), numpy_state["pos"],
                         numpy_state["has_gauss"], numpy_state["cached_gaussian"]))
    python_state = states["python"]
    random.setstate((python_state[0], tuple(python_state[1]), python_state[2]))


def repo_relative(path: str | Path) -> str:
    """``path`` relative to the repository root when it lies inside it (as recorded in checkpoints), else absolute."""
    resolved = Path(path).resolve()
    try:
        return str(resolved.relative_to(REPO_ROOT))
    except ValueError:
        return str(resolved)


def git_commit(repo: Path = REPO_ROOT) -> str | None:
    """``git describe --always --dirty`` of the repository (None outside a git checkout)."""
    try:
        result = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=40"], cwd=repo,
                                capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None


# ------------------------------------------------------------------------------ env and curriculum


def get_tasks(env: EnvBase) -> list:
    """The composer task of every sub-env of a (transformed) pamp env, in batch order.

    Handles an env exposing ``.tasks`` (a batched env), a ``SerialEnv`` of pamp wrappers, and a
    single wrapper (``.task``). Tasks of a ``ParallelEnv`` live in worker processes: TypeError (reach
    them with :func:`call_with_tasks`).
    """
    base = _untransformed(env)
    if hasattr(base, "tasks"):
        return list(base.tasks)
    if isinstance(base, ParallelEnv):
        raise TypeError("the tasks of a ParallelEnv live in its worker processes; reach them with "
                        "recipes._common.call_with_tasks, or build the env with parallel=False")
    if isinstance(base, SerialEnv):
        if base.is_closed:
            base.start()
        # SerialEnv keeps its sub-envs in the private ``_envs``; TorchRL has no public accessor.
        return [sub_env.task for sub_env in base._envs]
    if hasattr(base, "task"):
        return [base.task]
    raise TypeError(f"cannot find composer tasks in a {type(base).__name__}")


def _untransformed(env: EnvBase) -> EnvBase:
    """The env under all of ``env``'s ``TransformedEnv`` layers."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _parallel_base(env: EnvBase) -> ParallelEnv | None:
    """The ``ParallelEnv`` under ``env``'s transforms, if it is one."""
    base = _untransformed(env)
    return base if isinstance(base, ParallelEnv) else None


@dataclasses.dataclass(frozen=True)
class _TaskCallError:
    """An exception raised by a :func:`call_with_tasks` function in a worker process, sent back."""

    kind: str
    message: str


#: Exception types a worker's error is raised again as in the parent (others: RuntimeError).
_WORKER_ERROR_TYPES = {error.__name__: error for error in (KeyError, ValueError, TypeError)}


@dataclasses.dataclass(frozen=True)
class _ReturnErrors:
    """Wraps a :func:`call_with_tasks` function for ``ParallelEnv`` workers, where an exception would kill
    the worker (TorchRL re-raises it in the worker loop): the error comes back as a ``_TaskCallError``."""

    fn: Callable[..., Any]

    def __call__(self, indices: Sequence[int], tasks: Sequence[Any], *args: Any) -> Any:
        try:
            return self.fn(indices, tasks, *args)
        except Exception as err:  # noqa: BLE001 (re-raised in the parent)
            return _TaskCallError(type(err).__name__, err.args[0] if len(err.args) == 1 else str(err))


def call_with_tasks(env: EnvBase, fn: Callable[..., Any], *args: Any) -> list[Any]:
    """``fn(env_indices, tasks, *args)`` on the tasks of ``env``: one result per worker process (one in all
    for an in-process env); ``fn`` must pickle for a ``ParallelEnv``, whose workers' errors are raised here."""
    parallel = _parallel_base(env)
    if parallel is None:
        tasks = get_tasks(env)
        return [fn(range(len(tasks)), tasks, *args)]
    results = parallel.call_with_tasks(_ReturnErrors(fn), *args)
    for result in results:
        if isinstance(result, _TaskCallError):
            raise _WORKER_ERROR_TYPES.get(result.kind, RuntimeError)(result.message)
    return results


def _curriculum_state_dicts(indices: Sequence[int], tasks: Sequence[Any]) -> list[dict[str, Any]]:
    return [task.curriculum.state_dict() for task in tasks]


def _load_curriculum_state_dicts(indices: Sequence[int], tasks: Sequence[Any], states: Sequence[Mapping[str, Any]]) -> None:
    for index, task in zip(indices, tasks):
        try:
            task.curriculum.load_state_dict(states[index])
        except (KeyError, ValueError) as err:
            raise type(err)(f"curriculum of env {index}: {err.args[0] if err.args else err}") from None


def set_command_config(indices: Sequence[int], tasks: Sequence[Any], commands: CommandConfig) -> None:
    """``call_with_tasks`` function: the stage-1 tasks sample commands from ``commands``."""
    from pamp.tasks.locomotion import LocomotionTask  # dm_control; the rest of this module does not need it

    if not isinstance(commands, CommandConfig):
        raise TypeError(f"commands={commands!r} must be a CommandConfig")
    LocomotionTask.set_command_config(tasks, commands)


def set_swing_lift(indices: Sequence[int], tasks: Sequence[Any], swing_lift: float) -> None:
    """``call_with_tasks`` function: the stage-1 tasks' gait clocks lift the swinging feet by ``swing_lift`` rad."""
    from pamp.tasks.locomotion import LocomotionTask

    LocomotionTask.set_swing_lift(tasks, swing_lift)


def set_arm_ik_share(indices: Sequence[int], tasks: Sequence[Any], share: float) -> None:
    """``call_with_tasks`` function: the stage-1 tasks' arm targets take ``share`` of their IK reach (the scaffold)."""
    from pamp.tasks.locomotion import LocomotionTask

    LocomotionTask.set_arm_ik_share(tasks, share)


def curriculum_states(env: EnvBase) -> list[dict[str, Any]]:
    """``task.curriculum.state_dict()`` of every sub-env (also inside ``ParallelEnv`` workers), in batch order."""
    return [state for worker in call_with_tasks(env, _curriculum_state_dicts) for state in worker]


def terrain_types(env: EnvBase) -> list[str]:
    """``task.terrain_type`` of every sub-env (also inside ``ParallelEnv`` workers), in batch order."""
    return [terrain_type for worker in call_with_tasks(env, _terrain_types) for terrain_type in worker]


def _terrain_types(indices: Sequence[int], tasks: Sequence[Any]) -> list[str]:
    return [task.terrain_type for task in tasks]


def load_curriculum_states(env: EnvBase, states: Sequence[Mapping[str, Any]], *, source: str) -> None:
    """Restores :func:`curriculum_states`; ``source`` (e.g. the checkpoint file) is named in errors."""
    num_tasks = env.batch_size.numel()  # one task per sub-env, however the env batches them
    if len(states) != num_tasks:
        raise ValueError(f"{source}: holds the curriculum of {len(states)} envs, this env has {num_tasks}")
    try:
        call_with_tasks(env, _load_curriculum_state_dicts, [dict(state) for state in states])
    except (KeyError, ValueError) as err:
        raise type(err)(f"{source}: {err.args[0] if err.args else err}") from None


def amp_state_layout() -> AMPStateLayout:
    """Where pamp's envs keep the quantities of the AMP state projections (``("robot", ...)`` entries)."""
    return AMPStateLayout(
        base_ang_vel_key=("robot", "base_ang_vel"),
        projected_gravity_key=("robot", "projected_gravity"),
        joint_pos_key=("robot", "joint_pos"),
        joint_vel_key=("robot", "joint_vel"),
        ee_pos_key=("robot", "ee_pos"),
        ee_quat_key=("robot", "ee_quat"),
        joint_names=robot_layout.JOINT_NAMES,
        leg_joint_names=robot_layout.LEG_JOINT_NAMES,
    )


# -------------------------------------------------------------------------------- logging, signals

LOGGER_BACKENDS = ("csv", "tensorboard")


def make_logger(backend: str, log_dir: str | Path, exp_name: str, *, resume_step: int | None = None) -> Logger:
    """A TorchRL ``CSVLogger`` (appends on resume) or ``TensorboardLogger`` writing under ``log_dir/exp_name``.

    ``resume_step``: the env steps of the checkpoint a run resumes from. CSV rows logged after it (by the run's
    continuation past that checkpoint, which the resume replaces) are dropped first, so that every step appears
    once; TensorBoard keeps such points (its event files are append-only).
    """
    if backend == "csv":
        if resume_step is not None:
            drop_csv_rows_after(Path(log_dir) / exp_name / "scalars", resume_step)
        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    if backend == "tensorboard":
        return TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
    raise ValueError(f"logger backend {backend!r}; valid: {list(LOGGER_BACKENDS)}")


def drop_csv_rows_after(scalars_dir: Path, step: int) -> int:
    """Removes the rows logged after ``step`` from every ``CSVLogger`` file under ``scalars_dir``; returns how many.

    The files hold ``step,value`` lines (TorchRL's CSV format); a line whose step is not an integer is an error
    naming the file, not a row to guess about.
    """
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step must be a non-negative int, got {step!r}")
    dropped = 0
    for path in sorted(Path(scalars_dir).rglob("*.csv")):
        lines = path.read_text().splitlines(keepends=True)
        kept = []
        for number, line in enumerate(lines, 1):
            field = line.split(",", 1)[0]
            try:
                logged_step = int(field)
            except ValueError:
                raise ValueError(f"{path}:{number}: step {field!r} is not an integer (not a CSVLogger file?)") from None
            if logged_step <= step:
                kept.append(line)
        if len(kept) < len(lines):
            dropped += len(lines) - len(kept)
            path.write_text("".join(kept))
    if dropped:
        print(f"resume at env step {step}: dropped {dropped} CSV log row(s) logged after it under {scalars_dir}")
    return dropped


class GracefulShutdown:
    """Context manager: the first SIGINT/SIGTERM sets :attr:`requested`; a second one interrupts at once.

    A training loop checks :attr:`requested` between iterations, writes a checkpoint and returns.
    Outside the main thread (where handlers cannot be installed) it only holds the flag.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested: signal.Signals | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested is not None:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}: stopping without a checkpoint")
        self.requested = signal.Signals(signum)
        print(f"\n{self.requested.name} received: finishing this iteration, writing a checkpoint "
              "(send it again to stop at once)", file=sys.stderr, flush=True)

    def __enter__(self) -> "GracefulShutdown":
        try:
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not the main thread
            self._previous.clear()
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def proportion_ci95(outcomes: Sequence[bool] | np.ndarray) -> dict[str, Any]:
    """:func:`mean_ci95` of 0/1 outcomes (e.g. survival) plus ``wilson95``, the Wilson score interval [low, high].

    The normal approximation's half-width is 0 at a rate of 0 or 1 and undefined for one outcome; the Wilson
    interval stays inside [0, 1] and is honest for small groups (a survival rate per terrain level).
    """
    array = np.asarray(outcomes)
    if array.ndim != 1 or not np.isin(array, (0, 1)).all():
        raise ValueError(f"outcomes must be a 1-d sequence of 0/1 or bool values, got {array!r}")
    summary: dict[str, Any] = dict(mean_ci95(array.astype(np.float64)))
    n = array.size
    if n == 0:
        summary["wilson95"] = None
        return summary
    z, rate = 1.96, float(array.mean())
    centre = (rate + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(rate * (1 - rate) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    summary["wilson95"] = [max(centre - half, 0.0), min(centre + half, 1.0)]
    return summary


def mean_ci95(values: Sequence[float] | np.ndarray, *, allow_undefined: bool = False) -> dict[str, float | int | None]:
    """Mean, 95 % confidence half-width (normal approximation: 1.96 standard errors) and count.

    With ``allow_undefined`` non-finite values (e.g. an undefined correlation) are left out and not
    counted; without it they raise ValueError. ``mean`` is None without values and ``ci95`` None with
    fewer than two.
    """
    array = np.asarray(values, dtype=np.float64)
    undefined = ~np.isfinite(array)
    if undefined.any() and not allow_undefined:
        raise ValueError(f"{int(undefined.sum())} of {array.size} values are not finite (at {np.flatnonzero(undefined)[:10].tolist()}"
                         f"{' ...' if undefined.sum() > 10 else ''}); pass allow_undefined=True where that is expected")
    array = array[~undefined]
    if array.size == 0:
        return {"mean": None, "ci95": None, "n": 0}
    half_width = 1.96 * float(array.std(ddof=1)) / math.sqrt(array.size) if array.size > 1 else None
    return {"mean": float(array.mean()), "ci95": half_width, "n": int(array.size)}

"""Domain randomization of the paper's Table "Domain randomization parameters", resampled at
every reset, independently per env, written in place through ``physics.bind`` (no recompiles).

Mapping onto MuJoCo:

- *Static / dynamic friction.* MuJoCo's soft-contact Coulomb cone has one coefficient for sticking
  and sliding. We sample both (dynamic <= static, as PhysX requires) and write the **dynamic** one
  into ``geom_friction[0]`` of the feet and the ground: the policy then never relies on grip it
  might not get. MuJoCo combines two geoms' friction with ``max``, so both sides get the sample.
- *Restitution* e in [0, 0.2]. MuJoCo contacts are mass-spring-dampers set by ``solref =
  (timeconst, dampratio)``; a damped oscillator rebounds with e = exp(-zeta pi / sqrt(1 - zeta^2)),
  so we write dampratio zeta = -ln(e) / sqrt(pi^2 + ln(e)^2) (zeta = 1, no bounce, at e = 0).
- *Link masses* x[0.9, 1.1]: each body's mass and inertia scaled by its own factor
  (a ``composer.variation.PhysicsVariator`` with multiplicative noise).
- *PD gains* x[0.9, 1.1]: kp (``gainprm[0]`` and ``-biasprm[1]``) and kd (``-biasprm[2]``), one
  factor per actuator for each.
- *External disturbance*: a constant base force (+-10 N per axis) and torque (+-2 N m per axis) on
  the trunk for the whole episode (``xfrc_applied``), as IsaacLab's reset-time wrench event.
- *Initial state* offsets are sampled here and applied by the task's reset.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from dm_control.composer import variation
from dm_control.composer.variation import distributions, noises

from pamp.physics import cached_for_model
from pamp.robots import LeggedManipulator
from pamp.tasks.validation import check_interval


@dataclass(frozen=True)
class RandomizationConfig:
    """Ranges of the paper's domain-randomization table (``enabled=False`` turns all of it off)."""

    enabled: bool = True
    static_friction: tuple[float, float] = (0.4, 1.2)
    dynamic_friction: tuple[float, float] = (0.2, 1.0)
    restitution: tuple[float, float] = (0.0, 0.2)
    base_force: tuple[float, float] = (-10.0, 10.0)  # N, per axis
    base_torque: tuple[float, float] = (-2.0, 2.0)  # N m, per axis
    link_mass_scale: tuple[float, float] = (0.9, 1.1)
    kp_scale: tuple[float, float] = (0.9, 1.1)
    kd_scale: tuple[float, float] = (0.9, 1.1)
    base_position_offset: float = 0.05  # m, x and y
    base_yaw_offset: float = 0.1  # rad
    base_velocity_offset: float = 0.05  # m/s, x and y
    joint_position_offset: float = 0.1  # rad
    joint_velocity_offset: float = 0.1  # rad/s

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                nonnegative = f.name not in ("base_force", "base_torque")
                check_interval(f.name, value, nonnegative=nonnegative)
            elif isinstance(value, float) and value < 0:
                raise ValueError(f"randomization offset {f.name}={value} must be non-negative")
        if self.restitution[1] >= 1.0:
            raise ValueError(f"restitution={self.restitution} must stay below 1")


def restitution_to_dampratio(restitution: np.ndarray | float) -> np.ndarray:
    """MuJoCo solref damping ratio that rebounds with the given coefficient of restitution."""
    e = np.asarray(restitution, dtype=np.float64)
    log_e = np.log(np.clip(e, 1e-300, 1.0 - 1e-12))
    # e = 0 (no rebound) is the critically damped limit zeta = 1.
    return np.where(e > 0.0, -log_e / np.sqrt(np.pi**2 + log_e**2), 1.0)


@dataclass
class EpisodeRandomization:
    """The values drawn for one episode (kept for logging and tests)."""

    friction: float
    static_friction: float
    restitution: float
    base_force: np.ndarray
    base_torque: np.ndarray
    kp_scale: np.ndarray
    kd_scale: np.ndarray
    base_position_offset: np.ndarray
    base_yaw_offset: float
    base_velocity_offset: np.ndarray
    joint_position_offset: np.ndarray
    joint_velocity_offset: np.ndarray


@dataclass(frozen=True)
class _RandomizedIds:
    """Where :class:`DomainRandomizer` writes, in one compiled model."""

    contact_geoms: np.ndarray  # the feet and the ground
    bodies: np.ndarray  # every robot body
    actuators: np.ndarray
    base: int  # the trunk, which the disturbance wrench pushes


class DomainRandomizer:
    """Applies :class:`RandomizationConfig` to a robot (and the ground geoms it walks on)."""

    def __init__(self, robot: LeggedManipulator, ground_geoms, config: RandomizationConfig) -> None:
        self._robot = robot
        self._config = config
        self._contact_geoms = tuple(robot.foot_geoms) + tuple(ground_geoms)
        self._bodies = tuple(b for b in robot.mjcf_model.find_all("body"))
        # One binding of all bodies (physics.bind takes a sequence): the Uniform then draws one factor
        # per body in a single call, the same numbers, in the same order, as one binding per body, at
        # a twentieth of dm_control's per-variation cost.
        self._mass_variator = variation.PhysicsVariator()
        low, high = config.link_mass_scale
        self._mass_variator.bind_attributes(self._bodies, mass=noises.Multiplicative(distributions.Uniform(low, high)))
        self._nominal_gains: tuple[np.ndarray, np.ndarray] | None = None
        self.last: EpisodeRandomization | None = None

    @property
    def config(self) -> RandomizationConfig:
        """The ranges in use."""
        return self._config

    def _record_nominal(self, physics) -> None:
        if self._nominal_gains is None:
            actuators = physics.bind(self._robot.actuators)
            self._nominal_gains = (np.array(actuators.gainprm[:, 0]), np.array(-actuators.biasprm[:, 2]))
            self._nominal_inertia = np.array(physics.bind(self._bodies).inertia)
            self._nominal_mass = np.array(physics.bind(self._bodies).mass)

    def apply(self, physics, random_state: np.random.RandomState) -> EpisodeRandomization:
        """Draws one episode's parameters and writes them into ``physics`` in place."""
        self._record_nominal(physics)
        cfg = self._config
        n_act = len(self._robot.actuators)
        n_joints = len(self._robot.joints)
        if not cfg.enabled:
            draw = EpisodeRandomization(
                friction=float("nan"), static_friction=float("nan"), restitution=0.0,
                base_force=np.zeros(3), base_torque=np.zeros(3), kp_scale=np.ones(n_act),
                kd_scale=np.ones(n_act), base_position_offset=np.zeros(2), base_yaw_offset=0.0,
                base_velocity_offset=np.zeros(2), joint_position_offset=np.zeros(n_joints),
                joint_velocity_offset=np.zeros(n_joints),
            )
            physics.bind(self._robot.base_body).xfrc_applied = 0.0
            self.last = draw
            return draw
        static = random_state.uniform(*cfg.static_friction)
        dynamic = min(random_state.uniform(*cfg.dynamic_friction), static)
        restitution = random_state.uniform(*cfg.restitution)
        draw = EpisodeRandomization(
            friction=dynamic,
            static_friction=static,
            restitution=restitution,
            base_force=random_state.uniform(*cfg.base_force, size=3),
            base_torque=random_state.uniform(*cfg.base_torque, size=3),
            kp_scale=random_state.uniform(*cfg.kp_scale, size=n_act),
            kd_scale=random_state.uniform(*cfg.kd_scale, size=n_act),
            base_position_offset=random_state.uniform(-1, 1, size=2) * cfg.base_position_offset,
            base_yaw_offset=random_state.uniform(-1, 1) * cfg.base_yaw_offset,
            base_velocity_offset=random_state.uniform(-1, 1, size=2) * cfg.base_velocity_offset,
            joint_position_offset=random_state.uniform(-1, 1, size=n_joints) * cfg.joint_position_offset,
            joint_velocity_offset=random_state.uniform(-1, 1, size=n_joints) * cfg.joint_velocity_offset,
        )
        model = physics.model.ptr
        # Ids looked up once per compiled model: the per-episode writes below skip ``physics.bind``.
        ids = cached_for_model(self, "_model_ids", physics, lambda: _RandomizedIds(
            contact_geoms=np.array(physics.bind(self._contact_geoms).element_id),
            bodies=np.array(physics.bind(self._bodies).element_id),
            actuators=np.array(physics.bind(self._robot.actuators).element_id),
            base=int(physics.bind(self._robot.base_body).element_id),
        ))
        geoms = ids.contact_geoms
        model.geom_friction[geoms, 0] = draw.friction
        model.geom_solref[geoms, 1] = restitution_to_dampratio(draw.restitution)
        physics.mark_as_dirty()  # as the binding writes of these fields would, before the variator runs
        self._mass_variator.apply_variations(physics, random_state)
        # Inertia follows each body's mass factor, so the bodies stay physically consistent.
        mass = model.body_mass[ids.bodies]
        ratio = np.divide(mass, self._nominal_mass, out=np.ones_like(mass), where=self._nominal_mass > 0)
        model.body_inertia[ids.bodies] = self._nominal_inertia * ratio[:, None]
        kp0, kd0 = self._nominal_gains
        actuators = ids.actuators
        model.actuator_gainprm[actuators, 0] = kp0 * draw.kp_scale
        model.actuator_biasprm[actuators, 1] = -kp0 * draw.kp_scale
        model.actuator_biasprm[actuators, 2] = -kd0 * draw.kd_scale
        physics.data.ptr.xfrc_applied[ids.base] = np.concatenate([draw.base_force, draw.base_torque])
        physics.mark_as_dirty()
        self.last = draw
        return draw

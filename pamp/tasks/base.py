"""Shared composer task plumbing: the robot in an arena at 240 Hz physics / 60 Hz control."""

from __future__ import annotations

import dataclasses
from collections import abc
from typing import Callable, Iterable, Mapping, Sequence

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable
from dm_control.locomotion.arenas import floors

from pamp import physics as pamp_physics
from pamp.robots import LeggedManipulator, layout
from pamp.robots.legged_manipulator import RobotStateBatch

#: Robot observables a batched step computes for every env (``RobotStateBatch.observations``).
BATCHED_ROBOT_OBSERVABLES: tuple[str, ...] = (
    "joint_pos", "joint_vel", "base_ang_vel", "projected_gravity", "base_lin_vel", "base_height",
    "foot_contact_force", "ee_pos", "ee_quat",
)
#: Height at which a robot in its default pose is spawned above the ground (m): the feet then drop
#: a few millimetres onto the ground instead of starting interpenetrated.
SPAWN_HEIGHT = 0.345


def stack_rows(rows: Sequence[np.ndarray]) -> np.ndarray:
    """``np.stack(rows)`` of equal-shape per-env arrays, as one ``np.array`` call: the same array, 3-4x faster at
    hundreds of rows (no per-row ``expand_dims``); rows of different shapes raise numpy's ValueError."""
    return np.array(rows)


def make_floor(size: tuple[float, float] = (20.0, 20.0)) -> composer.Arena:
    """A flat checkered floor arena, its ground geom in pamp's ground collision group."""
    arena = floors.Floor(size=size)
    set_ground_collision(arena.ground_geoms)
    return arena


def set_ground_collision(ground_geoms) -> None:
    """Puts ground geoms into the ground collision group (they collide with the robot and the cart)."""
    for geom in ground_geoms:
        geom.contype = pamp_physics.GROUND_BIT
        geom.conaffinity = pamp_physics.ROBOT_BIT | pamp_physics.CART_BIT


@dataclasses.dataclass(frozen=True, eq=False)
class ContactPairs:
    """The geom pairs a contact test looks for, as a set of pair codes ``geom1 * ngeom + geom2`` of one compiled model."""

    codes: frozenset[int]  # both orders of every pair
    ngeom: int

    @classmethod
    def between(cls, ngeom: int, geoms_a: Iterable[int], geoms_b: Iterable[int]) -> "ContactPairs":
        """Pairs of one geom id from ``geoms_a`` with one from ``geoms_b``, in a model of ``ngeom`` geoms."""
        a, b = [int(g) for g in geoms_a], [int(g) for g in geoms_b]
        return cls(frozenset(x * ngeom + y for x in a for y in b) | frozenset(y * ngeom + x for x in a for y in b),
                   ngeom)

    def active_in(self, data: mujoco.MjData) -> bool:
        """Whether an active contact of ``data`` is one of these pairs."""
        return self.any_of(self.active_codes(data, self.ngeom))

    def any_of(self, codes: Iterable[int]) -> bool:
        """Whether one of ``codes`` (:meth:`active_codes` of a step) is one of these pairs."""
        return not self.codes.isdisjoint(codes)

    @staticmethod
    def active_codes(data: mujoco.MjData, ngeom: int) -> list[int]:
        """The pair codes of ``data``'s active contacts, to test against several :class:`ContactPairs` at once.

        A Python list over the few contacts of a step (4-12) is ~1.5x faster than numpy's gather, whose
        per-call overhead dominates at that size.
        """
        if data.ncon == 0:
            return []
        return [g1 * ngeom + g2 for g1, g2 in data.contact.geom.tolist()]


@dataclasses.dataclass(frozen=True, eq=False)
class ContactQuestions:
    """Several :class:`ContactPairs` of one compiled model as one flat table, to answer them for many envs at once:
    entry ``geom1 * ngeom + geom2`` holds bit ``i`` when that pair is one of question ``i``'s."""

    table: np.ndarray  # (ngeom * ngeom,) uint8
    ngeom: int
    count: int  # questions

    @classmethod
    def of(cls, *questions: ContactPairs) -> "ContactQuestions":
        """The table of ``questions`` (at most 8, all of one model); equal questions give the same object, so that the
        envs of one model layout share one table and :meth:`answer_batch` one lookup."""
        if not 1 <= len(questions) <= 8:
            raise ValueError(f"ContactQuestions holds 1 to 8 questions (one bit each), got {len(questions)}")
        ngeom = questions[0].ngeom
        if any(question.ngeom != ngeom for question in questions):
            raise ValueError(f"questions of models with {sorted({q.ngeom for q in questions})} geoms: one model only")
        key = (ngeom, tuple(question.codes for question in questions))
        interned = _CONTACT_QUESTIONS.get(key)
        if interned is None:
            table = np.zeros(ngeom * ngeom, dtype=np.uint8)
            for bit, question in enumerate(questions):
                table[list(question.codes)] |= np.uint8(1 << bit)
            table.flags.writeable = False  # shared by every env of the layout
            interned = _CONTACT_QUESTIONS.setdefault(key, cls(table, ngeom, len(questions)))
        return interned

    @staticmethod
    def answer_batch(datas: Sequence[mujoco.MjData], questions: Sequence["ContactQuestions"]) -> np.ndarray:
        """(N, count) bool: whether an active contact of ``datas[k]`` is one of the pairs of each of ``questions[k]``
        (:meth:`ContactPairs.active_in` of each question, for N envs; each ``questions[k]`` of ``datas[k]``'s model,
        all with the same number of questions, else ValueError). A contact without two geoms (a flex's, geom id -1)
        is a pair of no question, as for :class:`ContactPairs`.

        The contacts of envs sharing a table are looked up together; per env only its contact list is read.
        """
        count = questions[0].count
        bits = np.zeros(len(datas), dtype=np.uint8)
        groups: dict[int, tuple[ContactQuestions, list[int], list[int], list[np.ndarray]]] = {}
        for k, (data, question) in enumerate(zip(datas, questions)):
            ncon = data.ncon
            if ncon:
                group = groups.get(id(question))
                if group is None:
                    group = groups[id(question)] = (question, [], [], [])
                group[1].append(k)
                group[2].append(ncon)
                group[3].append(data.contact.geom)
        for question, rows, counts, geoms in groups.values():
            if question.count != count:
                raise ValueError(f"questions of {question.count} and {count} questions in one batch: one kind only")
            pairs = np.concatenate(geoms)
            codes = pairs[:, 0] * question.ngeom + pairs[:, 1]
            flags = np.where((pairs >= 0).all(axis=1), question.table[np.maximum(codes, 0)], 0)
            starts = np.zeros(len(counts), dtype=np.intp)
            np.cumsum(counts[:-1], out=starts[1:])
            bits[rows] = np.bitwise_or.reduceat(flags, starts)
        return (bits[:, None] >> np.arange(count, dtype=np.uint8)) & 1 == 1


#: The interned :class:`ContactQuestions`, by (ngeom, the questions' pair codes).
_CONTACT_QUESTIONS: dict[tuple, ContactQuestions] = {}


class BatchRow(abc.Mapping):
    """Row ``k`` of a name -> per-env list mapping, as a read-only name -> value mapping."""

    __slots__ = ("_columns", "_row")

    def __init__(self, columns: Mapping[str, Sequence], row: int) -> None:
        self._columns, self._row = columns, row

    def __getitem__(self, name: str):
        return self._columns[name][self._row]

    def __iter__(self):
        return iter(self._columns)

    def __len__(self) -> int:
        return len(self._columns)

    def __repr__(self) -> str:
        return f"BatchRow({dict(self)!r})"


@dataclasses.dataclass(frozen=True)
class BatchedStepOutput:
    """What N envs' ``after_step`` hooks, observables and reward/discount/termination give, stacked."""

    observations: dict[str, np.ndarray]  # composer observation name -> (N, ...) values
    reward: list[float]  # get_reward of each env
    discount: list[float]  # get_discount of each env
    terminate: list[bool]  # should_terminate_episode of each env


class RobotTask(composer.Task):
    """Base task: the legged manipulator in an arena, actions are normalized PD targets (19)."""

    #: ``initialize_episode`` (and every entity's) reads derived quantities (poses, sensors) only through
    #: ``physics.bind`` or the robot's readers, which recompute a dirty physics: the batched env's fast
    #: reset may then skip the forward of the freshly reset state (``FastComposerEnvironment.reset_into``).
    RESET_READS_THROUGH_BINDINGS: bool = True

    def __init__(
        self,
        arena: composer.Arena | None = None,
        physics_config: str | pamp_physics.PhysicsConfig = "training",
        render_meshes: bool = True,
    ) -> None:
        """The robot in ``arena`` (a flat floor by default); ``render_meshes=False`` leaves its visual meshes out."""
        self._physics_config = pamp_physics.get_physics_config(physics_config)
        self._arena = arena if arena is not None else make_floor()
        self._robot = LeggedManipulator(physics_config=self._physics_config, render_meshes=render_meshes)
        self._arena.add_free_entity(self._robot)
        pamp_physics.apply_to_mjcf(self._arena.mjcf_model, self._physics_config)
        self.set_timesteps(
            control_timestep=pamp_physics.CONTROL_TIMESTEP, physics_timestep=pamp_physics.SIM_TIMESTEP
        )
        self._previous_action = layout.default_action()
        for obs in self._robot.observables.proprioception:
            obs.enabled = True

    # -- composer API ---------------------------------------------------------------------------
    @property
    def root_entity(self) -> composer.Entity:
        """The arena (composer's root entity)."""
        return self._arena

    @property
    def robot(self) -> LeggedManipulator:
        """The legged manipulator."""
        return self._robot

    @property
    def physics_config(self) -> pamp_physics.PhysicsConfig:
        """The physics configuration this task was compiled with."""
        return self._physics_config

    def action_spec(self, physics: mjcf.Physics):
        """19 normalized PD targets in [-1, 1] (see ``pamp.robots.layout``)."""
        from dm_env import specs

        names = "\t".join(layout.ACTUATED_JOINT_NAMES)
        return specs.BoundedArray(
            shape=(layout.NUM_ACTIONS,), dtype=np.float64, minimum=-1.0, maximum=1.0, name=names
        )

    def initialize_episode(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Places the robot standing in its default pose at the arena origin."""
        self.reset_robot(physics, position=np.array([0.0, 0.0, SPAWN_HEIGHT]), yaw=0.0)

    def reset_robot(
        self,
        physics: mjcf.Physics,
        position: np.ndarray,
        yaw: float,
        joint_offsets: np.ndarray | None = None,
        joint_velocities: np.ndarray | None = None,
        base_velocity: np.ndarray | None = None,
    ) -> None:
        """Puts the robot in its default pose (plus offsets) at a position and yaw."""
        quat = np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])
        self._robot.set_pose(physics, position=position, quaternion=quat)
        qpos = layout.DEFAULT_JOINT_POS + (0.0 if joint_offsets is None else joint_offsets)
        self._robot.set_joint_positions(physics, qpos, joint_velocities)
        self._robot.set_velocity(
            physics,
            velocity=np.zeros(3) if base_velocity is None else base_velocity,
            angular_velocity=np.zeros(3),
        )
        self._previous_action = layout.default_action()
        self._robot.set_joint_targets(physics, layout.action_to_joint_targets(self._previous_action))

    def before_step(self, physics: mjcf.Physics, action: np.ndarray, random_state: np.random.RandomState) -> None:
        """Validates the action and sets the PD targets."""
        offsets = self._target_offsets([self], [physics], np.asarray(action, dtype=np.float64)[None])
        self._robot.apply_action(physics, action, target_offsets=None if offsets is None else offsets[0])
        self._last_action = np.asarray(action, dtype=np.float64)

    @staticmethod
    def _target_offsets(tasks: Sequence["RobotTask"], physics: Sequence[mjcf.Physics],
                        actions: np.ndarray) -> np.ndarray | None:
        """(N, 19) rad added to the PD targets that ``actions`` (N, 19) set, or None (none; the base task's)."""
        return None

    @classmethod
    def batched_before_step(
        cls,
        tasks: Sequence["RobotTask"],
        physics: Sequence[mjcf.Physics],
        actions: np.ndarray,
        random_states: Sequence[np.random.RandomState],
        reader: object | None = None,
    ) -> bool:
        """Optional fast path for batched envs: ``before_step`` of every task (``actions`` (N, 19)
        float64, row k for task k), exactly as env-by-env calls would do it; False (and nothing done)
        when the task cannot batch. This one batches tasks of one class that keeps the base
        ``before_step`` (the PD targets only); a task that extends ``before_step`` overrides it.
        ``reader``: :meth:`step_reader`'s of these envs (its ``robot.ctrl`` writes the PD targets), if it gave one."""
        if not all(type(task) is cls for task in tasks) or cls.before_step is not RobotTask.before_step:
            return False
        cls._apply_actions_batch(tasks, physics, actions, reader)
        return True

    @staticmethod
    def _apply_actions_batch(tasks: Sequence["RobotTask"], physics: Sequence[mjcf.Physics], actions: np.ndarray,
                             reader: object | None = None) -> None:
        """The PD-target part of :meth:`before_step` for several tasks (of one type; ``reader``: their step reader,
        whose ``robot.ctrl`` writes the targets of all envs in one pass)."""
        LeggedManipulator.apply_action_batch([task._robot for task in tasks], physics, actions,
                                             target_offsets=tasks[0]._target_offsets(tasks, physics, actions),
                                             ctrl=None if reader is None else reader.robot.ctrl)
        for task, action in zip(tasks, actions):
            task._last_action = action

    def after_step(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Remembers the action for the next observation's previous-action entry."""
        self._previous_action = self._last_action

    def get_reward(self, physics: mjcf.Physics) -> float:
        """No reward in the base task."""
        return 0.0

    @classmethod
    def batched_after_step(
        cls, tasks: Sequence["RobotTask"], physics: Sequence[mjcf.Physics], observation_names: Sequence[str],
        reader: object | None = None,
    ) -> BatchedStepOutput | None:
        """Optional fast path for batched envs: ``after_step`` of every task, then the named observations
        and each env's reward, discount and termination, exactly as env-by-env calls would give them.

        ``reader`` (passed only where :meth:`step_reader` gave one, for exactly these envs) reads the physics as
        they are: the env passes it right after every env's substeps, none dirty. Returns None (and does nothing)
        when the task cannot batch these envs; the env then calls the hooks and observables one env at a time.
        The base task never batches.
        """
        return None

    @classmethod
    def step_reader(cls, tasks: Sequence["RobotTask"], physics: Sequence[mjcf.Physics]) -> object | None:
        """Optional, for batched envs: what :meth:`batched_after_step` reads of these envs' physics, set up once and
        passed to it at every step while no env's ``MjData`` is replaced (the env builds a new one after a recompile);
        None (the base task): the batched step reads through the physics."""
        return None

    @classmethod
    def can_batch_reset_observations(cls, tasks: Sequence["RobotTask"], observation_names: Sequence[str]) -> bool:
        """Whether :meth:`batched_reset_observations` covers these envs (the base task: never).

        Asked before the envs are initialized: where it holds, the batched env initializes each in its turn and
        observes them together afterwards, so the task must make each env's first observation independent of the
        later envs' initialization (state shared between envs, such as a curriculum, read as of the env's own reset).
        """
        return False

    @classmethod
    def batched_reset_observations(
        cls,
        tasks: Sequence["RobotTask"],
        physics: Sequence[mjcf.Physics],
        observation_names: Sequence[str],
        sizing_names: Sequence[str],
    ) -> dict[str, np.ndarray]:
        """Optional fast path for batched envs (where :meth:`can_batch_reset_observations` holds): the first
        observations of N envs whose ``initialize_episode`` has just run, name -> (N, ...), exactly as
        composer's updater reset gives them env by env.

        composer evaluates the observables in ``sizing_names`` (those without an array spec) once to size its
        buffers, then every observable in ``observation_names``: an implementation must advance each env's
        random state as those calls would.
        """
        raise NotImplementedError(f"{cls.__name__} does not batch its reset observations")

    def _build_task_observables(
        self,
        policy_observation: Callable[[mjcf.Physics], np.ndarray],
        reward_terms: Iterable[str],
        metrics: Iterable[str],
        commands: Mapping[str, Callable[[mjcf.Physics], np.ndarray]],
        extras: Mapping[str, Callable[[mjcf.Physics], np.ndarray]],
        robot_observables: Iterable[str] = (),
    ) -> dict[str, observable.Generic]:
        """The task observables every pamp task reports, enabled, in spec order.

        ``"observation"`` (the policy input), ``reward_terms/NAME`` and ``metrics/NAME`` (read from
        ``self._terms`` and ``self._metrics``, the name -> float mappings a task's ``after_step`` fills),
        ``commands/NAME`` for each of ``commands``, then ``extras`` under their own names. The
        robot's ``robot_observables`` (names of :class:`LeggedManipulatorObservables`) are enabled too.
        """
        for name in robot_observables:
            getattr(self._robot.observables, name).enabled = True
        observables = {"observation": observable.Generic(policy_observation)}
        for name in reward_terms:
            observables[f"reward_terms/{name}"] = observable.Generic(
                lambda physics, name=name: np.array([self._terms[name]])
            )
        for name in metrics:
            observables[f"metrics/{name}"] = observable.Generic(
                lambda physics, name=name: np.array([self._metrics[name]])
            )
        observables.update({f"commands/{name}": observable.Generic(read) for name, read in commands.items()})
        observables.update({name: observable.Generic(read) for name, read in extras.items()})
        for obs in observables.values():
            obs.enabled = True
        return observables

    # -- shared by the batched_after_step of the subclasses --------------------------------------------
    @staticmethod
    def _can_batch_after_step(
        tasks: Sequence["RobotTask"], task_class: type, observation_names: Sequence[str]
    ) -> bool:
        """Whether ``task_class.batched_after_step`` covers these envs: every task a plain ``task_class``
        (not a subclass, which may change the hooks) of one shared ``_config``, every observation named
        one of the task's observables or a robot observable of :data:`BATCHED_ROBOT_OBSERVABLES`, the policy
        observation among them (the batched passes always draw its noise)."""
        first = tasks[0]
        if not all(type(task) is task_class and task._config is first._config for task in tasks):
            return False
        prefix = first._robot_observation_prefix
        covered = set(first.task_observables) | {prefix + name for name in BATCHED_ROBOT_OBSERVABLES}
        return "observation" in observation_names and set(observation_names) <= covered

    @property
    def _robot_observation_prefix(self) -> str:
        """How composer names the robot's observables (``robot/joint_pos``)."""
        return self._robot.mjcf_model.model + "/"

    @staticmethod
    def _record_terms_batch(
        tasks: Sequence["RobotTask"], terms: Mapping[str, np.ndarray], metrics: Mapping[str, np.ndarray]
    ) -> None:
        """Row k of the batched reward terms and metrics as task k's ``_terms`` and ``_metrics`` (name -> float).

        Read-only views of the batch: the batched path itself reads the arrays, so no per-env dict is built.
        """
        term_values = {name: values.tolist() for name, values in terms.items()}
        metric_values = {name: values.tolist() for name, values in metrics.items()}
        for k, task in enumerate(tasks):
            task._terms = BatchRow(term_values, k)
            task._metrics = BatchRow(metric_values, k)

    @staticmethod
    def _batched_output(
        tasks: Sequence["RobotTask"],
        observation_names: Sequence[str],
        robot: RobotStateBatch,
        observations: Mapping[str, np.ndarray],
        terms: Mapping[str, np.ndarray],
        metrics: Mapping[str, np.ndarray],
        reward: Sequence[float],
        terminated: np.ndarray,
        episode_over: Sequence[bool],
    ) -> BatchedStepOutput:
        """The named observations (robot observables, the task's ``observations``, reward terms and
        metrics, each (N, ...)) with reward, discount (0 on ``terminated``) and ``episode_over``."""
        return BatchedStepOutput(
            observations=RobotTask._named_observations(tasks, observation_names, robot, observations, terms, metrics),
            reward=list(reward),
            discount=[0.0 if value else 1.0 for value in np.asarray(terminated).tolist()],
            terminate=list(episode_over),
        )

    @staticmethod
    def _named_observations(
        tasks: Sequence["RobotTask"],
        observation_names: Sequence[str],
        robot: RobotStateBatch,
        observations: Mapping[str, np.ndarray],
        terms: Mapping[str, np.ndarray],
        metrics: Mapping[str, np.ndarray],
    ) -> dict[str, np.ndarray]:
        """The observations named in ``observation_names``, (N, ...) each: the robot observables, the task's
        ``observations``, and the reward terms and metrics ((N,) each, name -> values)."""
        prefix = tasks[0]._robot_observation_prefix
        values = {prefix + name: value for name, value in robot.observations().items()}
        values.update(observations)
        values.update({f"reward_terms/{name}": value[:, None] for name, value in terms.items()})
        values.update({f"metrics/{name}": value[:, None] for name, value in metrics.items()})
        return {name: values[name] for name in observation_names}

    @staticmethod
    def _recorded_terms_batch(tasks: Sequence["RobotTask"]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The tasks' ``_terms`` and ``_metrics`` (name -> float each) stacked: (reward terms, metrics), (N,) each."""
        first = tasks[0]
        terms = {name: np.array([task._terms[name] for task in tasks]) for name in first._terms}
        metrics = {name: np.array([task._metrics[name] for task in tasks]) for name in first._metrics}
        return terms, metrics

    @property
    def previous_action(self) -> np.ndarray:
        """The last applied action (the default action right after a reset)."""
        return self._previous_action


def previous_action_observable(task: RobotTask) -> observable.Generic:
    """Observable exposing the task's previous action."""
    return observable.Generic(lambda physics: task.previous_action.copy())

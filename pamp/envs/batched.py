"""One TorchRL env that steps N dm_control composer environments in one process.

A ``SerialEnv`` of :class:`~pamp.envs.ComposerWrapper` pays TorchRL's per-env overhead (spec
encoding per key, ``TensorDict`` construction, ``update_`` into shared buffers) and composer's
observation machinery (update schedules, buffers, aggregation) on every env step, several times
the cost of the physics. :class:`BatchedComposerEnv` keeps the composer environments, steps them
in a loop and writes every result into preallocated numpy arrays, then builds one ``TensorDict``
of batch size ``[N]`` per step.

Each environment is a :class:`FastComposerEnvironment`: a ``composer.Environment`` whose step
does exactly what ``composer.Environment.step`` does (same hooks, same MuJoCo calls in the same
order, same observable callables), without the observation buffers. Rollouts are bit-identical
to a ``SerialEnv`` of ``ComposerWrapper`` for the same seed and actions (tests/test_batched_env.py).
Environments whose observables use composer's delays, buffers, update intervals or aggregators,
or whose task has per-substep hooks, fall back to ``composer.Environment.step``.

A task class may also step all its envs at once: ``RobotTask.batched_before_step`` and
``RobotTask.batched_after_step`` (implemented by :class:`~pamp.tasks.locomotion.LocomotionTask` and
:class:`~pamp.tasks.cart_pushing.CartPushingTask`) replace the per-env hooks and observables with
one vectorized pass over the N envs, again bit-identical; other tasks use the per-env path. The envs reset
in one call are likewise observed together (``RobotTask.batched_reset_observations``, implemented by both).

The physics of a step can run in a thread pool (``physics_threads``): MuJoCo's Python bindings
release the GIL inside ``mj_step1``/``mj_step2``, so two threads advance two models at once.
Outputs are float64 as composer emits them, or float32 (``dtype``), cast while building the one
output TensorDict instead of in a ``DoubleToFloat`` pass.

``acc_refresh=False`` (opt-in, not composer-identical) skips the acceleration-stage recompute at
the end of each control step (a full constraint solve, about a fifth of the physics cost). The
acceleration-stage quantities the tasks read -- foot contact-force sensors, actuator
forces, ``qacc`` -- are then those of the last substep's solver pass (its ``mj_step2``), as
IsaacGym/legged_gym report the forces of the last physics step: ``mj_step1`` recomputes none of them, so
they are still in ``data`` after it (``tests/test_batched_env.py`` checks this against the installed
MuJoCo, since the mode relies on it); positions,
velocities and kinematics still come from after the last ``mj_step1``, so the trajectory is the
default mode's. ``data.efc_force`` (and ``mj_contactForce``) then no longer lines up with the contact
list, which ``mj_step1`` rebuilt for the new positions: read contact forces from sensors.
"""

from __future__ import annotations

import dataclasses
import logging
import operator
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Mapping, Sequence

import mujoco
import numpy as np
import torch
from dm_control import composer
from dm_control.composer import environment as composer_environment
from dm_control.composer.observation import updater as composer_updater
from dm_control.rl import control
from dm_env import specs
from tensordict import TensorDict, TensorDictBase
from torchrl._utils import seed_generator
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, Transform

from pamp.envs.composer_wrapper import ComposerWrapper

__all__ = [
    "BatchedComposerEnv", "FastComposerEnvironment", "UnpackObservations", "allocate_step_buffers", "cast_float64_specs",
    "check_acc_refresh", "observation_packing", "set_batched_specs",
]

_LOG = logging.getLogger(__name__)
#: The observable settings composer's updater builds its schedule from (one C-level getter per observable).
_OBSERVABLE_SETTINGS = operator.attrgetter("enabled", "update_interval", "delay", "buffer_size", "aggregator",
                                           "corruptor")
#: composer hooks the fast path never calls (FastComposerEnvironment._bind_fast_path decides on them).
_SUBSTEP_HOOKS = ("before_substep", "after_substep")
#: One tuple per distinct list of observable names (the enabled ones and the sizing pass's; see ``_bind_fast_path``).
_OBSERVATION_NAMES: dict[tuple[str, ...], tuple[str, ...]] = {}
_WARNING_NAMES = tuple(mujoco.mjtWarning.__members__)[: int(mujoco.mjtWarning.mjNWARNING)]


def check_acc_refresh(acc_refresh: object) -> None:
    """Raises a ValueError naming ``acc_refresh`` unless it is a bool."""
    if not isinstance(acc_refresh, bool):
        raise ValueError(f"acc_refresh={acc_refresh!r} must be a bool (True: composer-identical refresh, "
                         "False: acceleration-stage quantities of the last substep)")


class FastComposerEnvironment(composer.Environment):
    """A ``composer.Environment`` that can step with its observations written into given arrays.

    :meth:`begin_step`, :meth:`simulate` and :meth:`finish_step` together are
    ``composer.Environment.step`` split at the physics (so a thread pool can run the physics of
    several environments at once), minus the observation updater: every enabled observable is
    evaluated once after ``after_step`` -- what the updater does for observables with composer's
    default schedule -- and written into ``outputs`` in observation-spec order.

    composer compiles the model in ``__init__`` and again at the first reset; the second compile
    is skipped when no entity (nor the task) edits the MJCF in ``initialize_episode_mjcf``, since
    it would build the same model.
    """

    def __init__(self, task: composer.Task, **kwargs) -> None:
        super().__init__(task, **kwargs)
        edits_mjcf = [
            entity
            for entity in task.root_entity.iter_entities()
            if not composer_environment._callable_is_trivial(entity.initialize_episode_mjcf)
        ]
        if not (edits_mjcf or self._recompile_mjcf_every_episode
                or not composer_environment._callable_is_trivial(task.initialize_episode_mjcf)):
            self._mjcf_never_compiled = False
        self._observables: list[Callable[[], np.ndarray]] = []
        self._sizing_observables: list[Callable[[], np.ndarray]] = []
        self._observation_names: tuple[str, ...] = ()
        self._sizing_names: tuple[str, ...] = ()
        self._fast = False
        self._batchable = False
        self._divergent = False
        self._observations_stale = False
        self._acc_refresh = True
        # False after a fast-path reset: composer's buffers then hold the previous episode's values.
        self._updater_current = True
        self._bound_signature: tuple | None = None  # _observables_signature() when the fast path was bound

    @property
    def acc_refresh(self) -> bool:
        """Whether a step ends with composer's acceleration-stage refresh (else: last solver pass; settable)."""
        return self._acc_refresh

    @acc_refresh.setter
    def acc_refresh(self, refresh: bool) -> None:
        check_acc_refresh(refresh)
        self._acc_refresh = refresh

    # -- episode -----------------------------------------------------------------------------------
    @property
    def needs_reset(self) -> bool:
        """True before the first episode and after an episode ended (composer would reset on step)."""
        return self._reset_next_step

    def reset_into(self, outputs: Sequence[np.ndarray]) -> None:
        """``reset()``, with the first observation written into ``outputs``.

        On the fast path (after a first composer reset, no recompile, the same observables enabled with
        the same schedules) this is composer's reset without the observation updater's buffers, which
        the fast step does not read: the observables are called as the updater's reset calls them, so
        the random state advances alike. A task whose ``initialize_episode`` reads derived quantities
        only through ``physics.bind`` (task class attribute ``RESET_READS_THROUGH_BINDINGS``, set by
        pamp's robot tasks) also skips the ``mj_forward`` of the freshly reset state: the physics is
        marked dirty instead, so a binding read recomputes what that forward would have given (raw
        ``physics.data`` reads would see ``mj_resetData``'s zeros). Bit-identical to composer's reset
        for such tasks (tests/test_batched_env.py). Unlike composer's ``reset``, the fast path makes
        one attempt (composer retries an ``EpisodeInitializationError`` ``max_reset_attempts`` times).
        """
        if self.can_fast_reset:
            self._initialize_fast()
            self._observe_reset(outputs)
            return
        timestep = self.reset()
        for output, value in zip(outputs, timestep.observation.values()):
            output[...] = value
        self._bind_fast_path()

    @property
    def can_fast_reset(self) -> bool:
        """Whether :meth:`reset_into` takes the fast path (bound, no recompile, the observables as bound)."""
        return (self._fast and not (self._recompile_mjcf_every_episode or self._mjcf_never_compiled)
                and self._observables_signature() == self._bound_signature)

    def _initialize_fast(self) -> None:
        """The first half of a fast-path reset: the episode's initialization, without the observables.

        The caller then evaluates the observables: :meth:`_observe_reset`, or the task's
        ``batched_reset_observations`` for several envs at once. Only valid where :attr:`can_fast_reset`.
        """
        if self._fixed_initial_state:
            self._random_state.set_state(self._fixed_random_state)
        physics = self._physics
        if getattr(self._task, "RESET_READS_THROUGH_BINDINGS", False):
            mujoco.mj_resetData(self._model, self._data)
            physics.mark_as_dirty()  # stands in for reset_context's first forward
            self._hooks.initialize_episode(self._physics_proxy, self._random_state)
            with physics.model.disable("actuation"):
                physics.forward()  # reset_context's second forward (whose errors it does not swallow either)
        else:
            with physics.reset_context():
                self._hooks.initialize_episode(self._physics_proxy, self._random_state)
        self._updater_current = False
        self._reset_next_step = False

    def _observe_reset(self, outputs: Sequence[np.ndarray]) -> None:
        """The second half of a fast-path reset: the observables as composer's ``Updater.reset`` calls them.

        composer evaluates every observable without an array spec once to size its buffers (results unused),
        then every observable for the first observation: the same calls, in the same order, so that
        observables with side effects (noise draws) leave the random state as composer does.
        """
        with self._physics.suppress_physics_errors():
            for observe in self._sizing_observables:
                observe()
        for output, observe in zip(outputs, self._observables):
            output[...] = observe()

    def _observables_signature(self) -> tuple:
        """What composer's updater builds its schedule from: each observable, enabled or not, and its settings."""
        structure = self._observation_updater._observables
        dicts = structure if isinstance(structure, (list, tuple)) else (structure,)
        settings = _OBSERVABLE_SETTINGS
        return tuple(
            (name, id(item), settings(item)) for observables in dicts for name, item in observables.items()
        )

    def reset(self) -> Any:
        """``composer.Environment.reset`` (rebuilds the observation buffers that ``step`` reads)."""
        timestep = super().reset()
        self._updater_current = True
        return timestep

    def step(self, action):
        """``composer.Environment.step``; refused after a fast-path reset, whose buffers were not rebuilt."""
        if not self._updater_current and not self._reset_next_step:
            raise RuntimeError("this environment was reset by BatchedComposerEnv's fast path: step it through "
                               "begin_step/simulate/finish_step, or reset() it before composer's step()")
        return super().step(action)

    def add_extra_hook(self, hook_name: str, hook_callable: Callable) -> None:
        """``composer.Environment.add_extra_hook``, keeping the fast and batched paths' decisions true.

        A step hook takes this env off the batched path (the per-env path runs it). A substep hook is refused
        once the first reset has put the env on the fast path, which runs no substep hooks.
        """
        if self._fast and hook_name in _SUBSTEP_HOOKS:
            raise RuntimeError(f"add_extra_hook({hook_name!r}, ...) after the first reset: this env steps on the "
                               "fast path, decided then, which runs no substep hooks; add substep hooks before it")
        super().add_extra_hook(hook_name, hook_callable)
        if hook_name in ("before_step", "after_step"):
            self._batchable = False  # the per-env path runs composer's hooks, this one included

    def _bind_fast_path(self) -> None:
        """Caches the observable callables and MuJoCo handles of the current episode."""
        enabled = self._observation_updater._enabled_structure
        self._observables = [item.observation_callable for item in enabled.values()]
        self._bound_signature = self._observables_signature()
        sizing = [name for name, item in enabled.items() if item.observable.array_spec is None]
        self._sizing_observables = [enabled[name].observation_callable for name in sizing]
        self._sizing_names = _OBSERVATION_NAMES.setdefault(tuple(sizing), tuple(sizing))
        # Interned: envs of one task config share one tuple, so the batched step compares names by identity.
        self._observation_names = _OBSERVATION_NAMES.setdefault(tuple(enabled), tuple(enabled))
        default_schedule = all(
            item.update_interval == composer_updater.DEFAULT_UPDATE_INTERVAL
            and item.delay == composer_updater.DEFAULT_DELAY
            and item.buffer_size == 1
            and item.observable.aggregator is None
            for item in enabled.values()
        )
        hooks = self._hooks
        trivial_substeps = (
            composer_environment._callable_is_trivial(self._task.before_substep)
            and composer_environment._callable_is_trivial(self._task.after_substep)
            and not any(getattr(hooks, "_" + name).entity_hooks or getattr(hooks, "_" + name).extra_hooks
                        for name in ("before_substep", "after_substep"))
        )
        physics = self._physics
        self._fast = (
            default_schedule
            and trivial_substeps
            and self._strip_singleton_obs_buffer_dim
            and physics.legacy_step
            and physics.model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4
        )
        # Decided here, with _fast: composer refreshes the entity hooks only when it recompiles (in a reset).
        # The tasks' batched observations apply no corruptor: an env with one takes the per-env path.
        self._batchable = self._fast and not any(
            hook.entity_hooks or hook.extra_hooks for hook in (hooks._before_step, hooks._after_step)
        ) and all(item.observable.corruptor is None for item in enabled.values())
        self._model = physics.model.ptr
        self._data = physics.data.ptr
        self._warnings = physics.data.warning.number
        self._warnings_before = np.empty_like(self._warnings)

    # -- step ------------------------------------------------------------------------------------------
    def begin_step(self, action: np.ndarray) -> None:
        """``before_step`` hooks (the task sets the PD targets)."""
        self._hooks.before_step(self._physics_proxy, action, self._random_state)
        if not self._fast:
            self._observation_updater.prepare_for_next_control_step()

    def simulate(self, action: np.ndarray) -> None:
        """The physics substeps of one control step, then the acceleration-stage refresh.

        ``Physics.step`` with ``legacy_step`` is ``mj_step2`` then ``mj_step1`` under a check for
        new MuJoCo warnings; the same calls and checks are made here without the Python wrappers,
        stopping at the first substep that warns, as composer does. After the last ``mj_step1`` the
        position and velocity stages are current, so the recompute that the first ``physics.bind``
        read would trigger (``mj_forward``, since the task's ctrl write marked the physics dirty)
        reduces to its acceleration stage: bit-identical, a third of the cost.

        With :attr:`acc_refresh` off there is no refresh: the acceleration-stage quantities are the
        last ``mj_step2``'s, which ``mj_step1`` leaves in place (module docstring).
        Envs on composer's own step (not :attr:`_fast`) keep composer's semantics in either mode.
        """
        self._divergent = False
        self._observations_stale = False
        if not self._fast:
            self._simulate_with_composer(action)
            return
        model, data, warnings, before = self._model, self._data, self._warnings, self._warnings_before
        last = self._n_sub_steps - 1
        # One snapshot serves every substep's check: the loop stops at the first substep whose
        # counters rose above it, as composer's per-substep check does. The counters only grow
        # between resets, so "changed" is "rose": a bytes comparison, several times cheaper than numpy's.
        np.copyto(before, warnings)
        snapshot = warnings.tobytes()
        try:
            for substep in range(self._n_sub_steps):
                mujoco.mj_step2(model, data)
                mujoco.mj_step1(model, data)
                if warnings.tobytes() != snapshot:
                    raise control.PhysicsError(_warning_message(warnings, before))
        except control.PhysicsError as error:
            if self._raise_exception_on_physics_error:
                raise
            _LOG.warning(error)
            self._divergent = True
            # composer's observation schedule then misses its update unless this was the last
            # substep: the observables are not evaluated and the previous observation is returned.
            # (The physics stays dirty: readers recompute it, in either mode.)
            self._observations_stale = substep < last
            return
        physics = self._physics
        if not self._acc_refresh:
            physics._dirty = False  # the state is final: binding reads must not recompute it
        elif physics.is_dirty:
            # No substep warned, so ``before`` and ``snapshot`` still hold the current counters.
            mujoco.mj_forwardSkip(model, data, mujoco.mjtStage.mjSTAGE_VEL, 0)
            mujoco.mj_checkAcc(model, data)  # the rest of mj_forward (its pos/vel checks ran in mj_step1)
            if warnings.tobytes() != snapshot:
                raise control.PhysicsError(_warning_message(warnings, before))
            physics._dirty = False  # what mjcf.Physics.forward() does after recomputing

    def _simulate_with_composer(self, action: np.ndarray) -> None:
        try:
            for i in range(self._n_sub_steps):
                self._substep(action)
                if i < self._n_sub_steps - 1:
                    self._observation_updater.update()
        except control.PhysicsError as error:
            if self._raise_exception_on_physics_error:
                raise
            _LOG.warning(error)
            self._divergent = True

    def finish_step(self, outputs: Sequence[np.ndarray]) -> tuple[float, float, bool]:
        """``after_step`` hooks, observations into ``outputs``; returns (reward, discount, episode over)."""
        self.run_after_step()
        self.write_observations(outputs)
        return self.step_outcome()

    # The three parts of finish_step, public so that benchmarks can time them separately.
    def run_after_step(self) -> None:
        """The ``after_step`` hooks (the task computes its state, reward terms and termination)."""
        self._hooks.after_step(self._physics_proxy, self._random_state)
        if not self._fast:
            self._observation_updater.update()

    def write_observations(self, outputs: Sequence[np.ndarray]) -> None:
        """Evaluates every enabled observable once, in observation-spec order, into ``outputs``."""
        if self._observations_stale:
            return  # outputs keep the previous observation, as composer's buffers do
        if self._fast:
            for output, observe in zip(outputs, self._observables):
                output[...] = observe()
        else:
            for output, value in zip(outputs, self._observation_updater.get_observation().values()):
                output[...] = value

    def step_outcome(self) -> tuple[float, float, bool]:
        """(reward, discount, episode over) of the step, as ``composer.Environment.step`` decides them."""
        if self._divergent:
            return self.complete_step(0.0, 0.0, True)
        physics = self._physics_proxy
        task = self._task
        return self.complete_step(
            task.get_reward(physics), task.get_discount(physics), task.should_terminate_episode(physics)
        )

    def complete_step(self, reward: float, discount: float, task_terminates: bool) -> tuple[float, float, bool]:
        """The step's outcome from the task's reward, discount and termination (divergence, time limit)."""
        if self._divergent:
            reward, discount, terminating = 0.0, 0.0, True
        else:
            terminating = task_terminates or self._physics.time() >= self._time_limit
        if terminating:
            self.end_episode()
        return reward, discount, terminating

    def end_episode(self) -> None:
        """Marks the episode over: the next step resets (what ``complete_step`` does on a termination or time-out)."""
        self._reset_next_step = True

    @property
    def time_limit(self) -> float:
        """The episode's time limit (s), as composer checks it against the physics time."""
        return self._time_limit

    # -- batching -------------------------------------------------------------------------------------
    @property
    def hook_physics(self):
        """The physics handle composer passes to task hooks (a weak proxy)."""
        return self._physics_proxy

    @property
    def observation_names(self) -> tuple[str, ...]:
        """Names of the enabled observables, in observation-spec order."""
        return self._observation_names

    @property
    def sizing_names(self) -> tuple[str, ...]:
        """Names of the enabled observables without an array spec (composer's sizing pass), in spec order."""
        return self._sizing_names

    @property
    def divergent(self) -> bool:
        """Whether the last :meth:`simulate` hit a MuJoCo warning (the episode then ends)."""
        return self._divergent

    @property
    def batchable(self) -> bool:
        """Whether the task's step hooks may run batched with other envs' (fast path, task-only hooks, no
        observable corruptors)."""
        return self._batchable

    def count_step(self) -> None:
        """The bookkeeping ``before_step`` hooks do besides calling the task (when the task is batched)."""
        hooks = self._hooks
        hooks._episode_step_count += 1
        if hooks._episode_step_count % composer_environment._STEPS_LOGGING_INTERVAL == 0:
            _LOG.info("The current episode has been running for %d steps.", hooks._episode_step_count)


def complete_steps(envs: Sequence["FastComposerEnvironment"], datas: Sequence[mujoco.MjData], time_limits: np.ndarray,
                   task_terminates: Sequence[bool]) -> np.ndarray:
    """:meth:`FastComposerEnvironment.complete_step` of envs that all stepped without a divergence (``datas``: their
    MjData, ``time_limits`` (N,) s), in one pass: (N,) bool, whether each episode is over (reward and discount pass
    through unchanged)."""
    times = np.array([data.time for data in datas], dtype=np.float64)
    over = np.asarray(task_terminates, dtype=bool) | (times >= time_limits)
    for k in np.flatnonzero(over).tolist():
        envs[k].end_episode()
    return over


def shared_observation_names(envs: Sequence["FastComposerEnvironment"]) -> tuple[str, ...] | None:
    """The observation names every env of ``envs`` has, None where their layouts differ."""
    names = envs[0].observation_names
    # Interned tuples (_bind_fast_path): identity first, a comparison only for envs built apart.
    return names if all(env.observation_names is names or env.observation_names == names for env in envs) else None


def _nested_tensordict(group: dict, batch_size: torch.Size) -> TensorDict:
    """A TensorDict of a nested dict of tensors (built without validation)."""
    return TensorDict._new_unsafe(
        {k: _nested_tensordict(v, batch_size) if isinstance(v, dict) else v for k, v in group.items()},
        batch_size=batch_size,
    )


def cast_float64_specs(spec, dtype: torch.dtype):
    """A copy of ``spec`` with its float64 leaves in ``dtype`` (what DoubleToFloat does to specs)."""
    if dtype == torch.float64:
        return spec.clone()
    if not isinstance(spec, Composite):
        return spec.to(dtype) if spec.dtype == torch.float64 else spec.clone()
    spec = spec.clone()
    for key in list(spec.keys(True, True)):
        if spec[key].dtype == torch.float64:
            spec[key] = spec[key].to(dtype)
    return spec


def set_batched_specs(env: EnvBase, spec_source: ComposerWrapper, num_envs: int,
                      dtype: torch.dtype = torch.float64) -> None:
    """Gives ``env`` the specs of one composer env (``spec_source``) for ``num_envs``, float64 leaves in ``dtype``."""
    env.observation_spec = cast_float64_specs(spec_source.observation_spec, dtype).expand(num_envs)
    action_spec = cast_float64_specs(spec_source.action_spec, dtype)
    env.action_spec = action_spec.expand(num_envs, *action_spec.shape)
    reward_spec = cast_float64_specs(spec_source.reward_spec, dtype)
    env.reward_spec = reward_spec.expand(num_envs, *reward_spec.shape)
    env.full_done_spec = spec_source.full_done_spec.expand(num_envs)


def is_time_out(discount: float | np.ndarray) -> bool | np.ndarray:
    """Whether a LAST timestep's ``discount`` (a float or an array of them) reads as a time-out, as TorchRL's
    ``DMControlWrapper`` decides it: ``np.isclose(discount, 1)``, written out as its formula (a float's test takes
    ~0.1 us against np.isclose's ~25)."""
    return abs(discount - 1.0) <= 1e-8 + 1e-5 * 1.0  # np.isclose's default atol + rtol * |1|


def record_step_outcome(reward_buffer: np.ndarray, terminated_buffer: np.ndarray, truncated_buffer: np.ndarray,
                        k: int, reward: float, discount: float, episode_over: bool) -> None:
    """Env ``k``'s step outcome into the buffers of :func:`allocate_step_buffers`, read as TorchRL's
    ``DMControlWrapper`` reads a LAST timestep: discount 1 is a time-out, else a termination."""
    reward_buffer[k] = reward
    truncated = episode_over and is_time_out(discount)
    truncated_buffer[k] = truncated
    terminated_buffer[k] = episode_over and not truncated


def allocate_step_buffers(
    flat_spec: Mapping[str, specs.Array], num_envs: int, reward_shape: Sequence[int]
) -> tuple[list[np.ndarray], list[list[np.ndarray]], np.ndarray, np.ndarray, np.ndarray]:
    """Per-step outputs of ``num_envs`` composer envs: observation arrays (one per ``flat_spec`` entry),
    their per-env row views (env k writes its values straight into the batch), reward, terminated, truncated."""
    observations = [np.zeros((num_envs, *spec.shape), dtype=spec.dtype) for spec in flat_spec.values()]
    rows = [[array[k] for array in observations] for k in range(num_envs)]
    reward = np.zeros((num_envs, *reward_shape), dtype=np.float64)
    return observations, rows, reward, np.zeros((num_envs, 1), dtype=bool), np.zeros((num_envs, 1), dtype=bool)


#: The one observation key of a ``packed`` BatchedComposerEnv.
PACKED_OBSERVATION_KEY = "packed_observation"


@dataclasses.dataclass(frozen=True)
class PackedSlot:
    """Where one observation lives in the packed observation block: columns ``[start, stop)``."""

    key: tuple[str, ...]  # nested TensorDict key ("robot", "joint_pos")
    start: int
    stop: int
    shape: tuple[int, ...]  # per-env shape of the observation


def observation_packing(observation_spec: Mapping[str, specs.Array]) -> list[PackedSlot]:
    """The packed layout of a composer observation spec (``entity/name`` keys, in spec order)."""
    slots, start = [], 0
    for name, spec in observation_spec.items():
        if np.dtype(spec.dtype) != np.float64:
            raise ValueError(f"observation {name!r} is {spec.dtype}; packing needs float64 observations")
        width = int(np.prod(spec.shape, dtype=int))
        slots.append(PackedSlot(tuple(name.split("/")), start, start + width, tuple(spec.shape)))
        start += width
    return slots


class UnpackObservations(Transform):
    """Splits a packed BatchedComposerEnv's observation block back into its observation keys.

    Worker processes of a ``ParallelEnv`` then exchange one observation tensor per step instead
    of one per key (TorchRL's per-key copies and reshapes cost more than the data).
    ``observation_spec`` is the unbatched, unpacked spec (e.g. a ComposerWrapper's, cast).
    """

    def __init__(self, slots: Sequence[PackedSlot], observation_spec: Composite) -> None:
        super().__init__()
        self._slots = list(slots)
        self._unpacked_spec = observation_spec.clone()

    def _unpack(self, tensordict: TensorDictBase) -> TensorDictBase:
        packed = tensordict.pop(PACKED_OBSERVATION_KEY)
        batch = packed.shape[:-1]
        for slot in self._slots:
            tensordict.set(slot.key, packed[..., slot.start:slot.stop].reshape(*batch, *slot.shape).contiguous())
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._unpack(next_tensordict)

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._unpack(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """The packed entry replaced by the unpacked observation specs, batched like the env."""
        observation_spec = observation_spec.clone()
        del observation_spec[PACKED_OBSERVATION_KEY]
        for key in self._unpacked_spec.keys(True, True):
            leaf = self._unpacked_spec[key]
            observation_spec[key] = leaf.expand(*observation_spec.shape, *leaf.shape)
        return observation_spec


def _warning_message(warnings: np.ndarray, before: np.ndarray) -> str:
    names = [name for name, new in zip(_WARNING_NAMES, warnings > before) if new]
    return f"Physics state is invalid. Warning(s) raised: {', '.join(names)}"


@dataclasses.dataclass
class _StepContext:
    """What the batched step of all envs reuses from step to step: per-env handles looked up once (read after every
    env has stepped, each would come from main memory) and the task's step reader. Built at the first such step,
    dropped when a reset recompiles an env (a new MjData), rebinds it to other observables, or on reseeding."""

    task_class: type
    tasks: list
    physics: list  # the hook physics (composer's proxies)
    datas: list  # their MjData
    random_states: list
    observation_names: tuple[str, ...] | None  # every env's, None where they differ (built apart)
    time_limits: np.ndarray  # (N,) s
    reader: object | None  # task_class.step_reader of all envs

    @classmethod
    def of(cls, task_class: type, envs: Sequence["FastComposerEnvironment"]) -> "_StepContext":
        """The context of ``envs`` (every env, all batchable of ``task_class``, one observation layout)."""
        tasks, physics = [env.task for env in envs], [env.hook_physics for env in envs]
        return cls(task_class=task_class, tasks=tasks, physics=physics,
                   datas=[env_physics.data.ptr for env_physics in physics],
                   random_states=[env.random_state for env in envs],
                   observation_names=shared_observation_names(envs),
                   time_limits=np.array([env.time_limit for env in envs], dtype=np.float64),
                   reader=task_class.step_reader(tasks, physics))

    def reader_argument(self) -> dict[str, object]:
        """The batched hooks' ``reader`` keyword, passed only where the task gave a reader (a task class's own hooks
        may predate the keyword)."""
        return {} if self.reader is None else {"reader": self.reader}

    def holds(self, env: "FastComposerEnvironment", k: int) -> bool:
        """Whether env ``k`` (just reset) still has the MjData and the observation layout this context has."""
        return env.hook_physics.data.ptr is self.datas[k] and (self.observation_names is None
                                                                or env.observation_names is self.observation_names)


class BatchedComposerEnv(EnvBase):
    """``len(env_indices)`` composer tasks ``make_task(i)`` as one TorchRL env of batch size ``[N]``.

    Keys and specs are :class:`~pamp.envs.ComposerWrapper`'s (whose spec conversion is reused),
    stacked over the batch, in ``dtype`` (float64 as composer emits them, or float32 as a
    ``DoubleToFloat`` transform would give them). Seeding follows ``SerialEnv``: env ``k`` gets
    the ``k``-th seed of TorchRL's seed chain started at ``seed``, and :meth:`set_seed` returns the
    next one (so a ``ParallelEnv`` of batched envs seeds like one ``SerialEnv`` of all envs).
    Partial resets (a ``"_reset"`` mask) reset only the masked envs.

    ``physics_threads > 1`` runs the physics substeps of the envs in that many threads.
    ``acc_refresh=False`` skips the acceleration-stage refresh at the end of each step (faster; the
    contact-force sensors, actuator forces and ``qacc`` are then the last substep's, see the module
    docstring); the default ``True`` is bit-identical to composer.
    ``packed=True`` emits every observation in one ``"packed_observation"`` tensor (N, D), the
    transport format of ``ParallelEnv`` workers (:class:`UnpackObservations` restores the keys).
    """

    def __init__(
        self,
        make_task: Callable[[int], composer.Task],
        env_indices: Sequence[int],
        time_limit: float,
        *,
        physics_threads: int = 1,
        dtype: torch.dtype = torch.float64,
        packed: bool = False,
        acc_refresh: bool = True,
        device: str | torch.device = "cpu",
    ) -> None:
        from pamp.envs.factory import make_composer_environment  # factory imports this module

        if dtype not in (torch.float64, torch.float32):
            raise ValueError(f"dtype={dtype!r}; valid: torch.float64 (as composer emits), torch.float32")
        check_acc_refresh(acc_refresh)  # before building the envs

        env_indices = list(env_indices)
        if not env_indices or not all(isinstance(i, int) and i >= 0 for i in env_indices):
            raise ValueError(f"env_indices={env_indices!r} must be a non-empty sequence of ints >= 0")
        num_envs = len(env_indices)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self._env_indices = tuple(env_indices)
        self._envs: list[FastComposerEnvironment] = [
            make_composer_environment(make_task(i), time_limit, environment_class=FastComposerEnvironment)
            for i in env_indices
        ]
        # One wrapper reads the specs; it owns env 0 (closing it closes that env).
        self._spec_wrapper = ComposerWrapper(self._envs[0], device=device)
        self._dtype = dtype
        set_batched_specs(self, self._spec_wrapper, num_envs, dtype)

        flat_spec = self._envs[0].observation_spec()
        self._packing = observation_packing(flat_spec) if packed else None
        if packed:
            width = self._packing[-1].stop
            self.observation_spec = Composite(
                {PACKED_OBSERVATION_KEY: Unbounded(shape=(num_envs, width), dtype=dtype, device=device)},
                shape=(num_envs,),
            )
        self._observation_keys = [tuple(name.split("/")) for name in flat_spec]
        self._observations, self._rows, self._reward, self._terminated, self._truncated = allocate_step_buffers(
            flat_spec, num_envs, self.reward_spec.shape[1:])
        self._pool: ThreadPoolExecutor | None = None
        self.physics_threads = physics_threads
        self.acc_refresh = acc_refresh
        self._phase_timer: dict[str, float] | None = None
        self._context: _StepContext | None = None  # of the steps where every env steps batched
        self.is_closed = False  # EnvBase starts "closed" unless a subclass says otherwise

    # -- accessors ----------------------------------------------------------------------------------
    @property
    def tasks(self) -> list[composer.Task]:
        """The composer task of every env, in batch order."""
        return [env.task for env in self._envs]

    @property
    def env_indices(self) -> tuple[int, ...]:
        """The ``make_task`` index of every env, in batch order."""
        return self._env_indices

    def call_with_tasks(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(env_indices, tasks, *args)``: the ``make_task`` indices and the tasks, in batch order.

        Also reaches the tasks of a ``ParallelEnv`` of batched envs: ``parallel_env.call_with_tasks(fn)``
        runs in every worker process and returns one result per worker (so ``fn`` must pickle).
        """
        return fn(self._env_indices, self.tasks, *args)

    @property
    def composer_envs(self) -> list[FastComposerEnvironment]:
        """The composer environments, in batch order (for rendering and inspection)."""
        return list(self._envs)

    @property
    def acc_refresh(self) -> bool:
        """Whether steps end with composer's acceleration-stage refresh (the ``acc_refresh`` argument; settable)."""
        return self._envs[0].acc_refresh

    @acc_refresh.setter
    def acc_refresh(self, refresh: bool) -> None:
        for env in self._envs:  # the first env's setter refuses a bad value before any env changes
            env.acc_refresh = refresh

    @property
    def physics_threads(self) -> int:
        """Threads stepping the physics (settable)."""
        return self._physics_threads

    @physics_threads.setter
    def physics_threads(self, threads: int) -> None:
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"physics_threads={threads!r} must be a positive int")
        if self._pool is not None:
            self._pool.shutdown()
        self._physics_threads = threads
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="mujoco") if threads > 1 else None
        num_envs = len(self._envs)
        bounds = np.linspace(0, num_envs, min(threads, num_envs) + 1).astype(int)
        self._thread_chunks = [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]

    # -- EnvBase -------------------------------------------------------------------------------------
    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seeds env ``k`` with the ``k``-th seed of TorchRL's chain from ``seed``; returns the next."""
        self._context = None  # it holds the random states
        for env in self._envs:
            if seed is not None:
                # composer hands this RandomState to every hook, as ComposerWrapper._set_seed does.
                env._random_state = np.random.RandomState(seed)
                if not static_seed:
                    seed = seed_generator(seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:
        self.set_seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"BatchedComposerEnv.reset takes no keyword arguments, got {sorted(kwargs)}")
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            to_reset = range(self.batch_size[0])
        else:
            to_reset = np.flatnonzero(mask.reshape(self.batch_size[0], -1).any(-1).cpu().numpy()).tolist()
        start = time.perf_counter()
        self._reset_envs(to_reset)
        for k in to_reset:
            self._terminated[k] = self._truncated[k] = False
        output = self._output(with_reward=False)
        if self._phase_timer is not None:
            self._phase_timer["resets"] += time.perf_counter() - start
        return output

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        partial = tensordict.get("_step", None)
        if partial is not None and not bool(partial.all()):
            raise NotImplementedError("BatchedComposerEnv steps all envs together; partial steps are not supported")
        timer = self._phase_timer
        clock = time.perf_counter
        t0 = clock()
        # A copy: tasks keep the action as the next step's previous action.
        actions = np.array(tensordict.get(self.action_key).detach().cpu().numpy(), dtype=np.float64)
        envs = self._envs
        stepping, resetting = [], []
        for k, env in enumerate(envs):
            (resetting if env.needs_reset else stepping).append(k)
        if resetting:
            self._step_through_resets(resetting)
        # Decided once per step: nothing within a step changes an env's batchability (resets, above, and
        # add_extra_hook, between steps, do).
        task_class = self._batch_class([envs[k] for k in stepping]) if stepping else None
        context = self._context_of(task_class) if len(stepping) == len(envs) and task_class is not None else None
        if stepping and not self._begin_batched(task_class, stepping, actions, context):
            for k in stepping:
                envs[k].begin_step(actions[k])
        t1 = clock()
        if self._pool is None:
            for k in stepping:
                envs[k].simulate(actions[k])
        else:
            selected = set(stepping)

            def simulate(chunk: range) -> None:
                for k in chunk:
                    if k in selected:
                        envs[k].simulate(actions[k])

            for _ in self._pool.map(simulate, self._thread_chunks):
                pass
        t2 = clock()
        # Diverged envs (rare) take the per-env path: their observables may not be evaluated.
        batched, single = [], []
        for k in stepping:
            (single if envs[k].divergent else batched).append(k)
        if batched and not self._finish_batched(task_class, batched, context if len(batched) == len(envs) else None):
            single = stepping
        for k in single:
            self._record(k, *envs[k].finish_step(self._rows[k]))
        t3 = clock()
        output = self._output(with_reward=True)
        if timer is not None:
            timer["before_step_and_resets"] += t1 - t0
            timer["physics"] += t2 - t1
            timer["task"] += t3 - t2
            timer["tensordict"] += clock() - t3
            timer["env_steps"] += len(envs)
        return output

    def enable_phase_timing(self) -> dict[str, float]:
        """Starts accumulating wall time per step phase (seconds) into the returned dict (for benchmarks).

        Phases: ``before_step_and_resets`` (action copy, before_step hooks, auto-resets), ``physics``
        (substeps and, unless ``acc_refresh=False``, the acceleration-stage refresh), ``task``
        (after_step, observables, reward), ``tensordict`` (building the output), ``resets``
        (``reset`` calls, e.g. from ``step_and_maybe_reset``); ``env_steps`` counts env steps.
        """
        self._phase_timer = dict.fromkeys(("before_step_and_resets", "physics", "task", "tensordict", "resets"), 0.0)
        self._phase_timer["env_steps"] = 0
        return self._phase_timer

    def disable_phase_timing(self) -> None:
        """Stops the phase timing."""
        self._phase_timer = None

    def _batch_class(self, envs: list[FastComposerEnvironment]) -> type | None:
        """The task class of ``envs`` if their step hooks may run batched, else None."""
        first = envs[0]
        task_class = type(first.task)
        if all(env.batchable and type(env.task) is task_class for env in envs):
            return task_class
        return None

    def _begin_batched(self, task_class: type | None, stepping: list[int], actions: np.ndarray,
                       context: _StepContext | None = None) -> bool:
        """The task's batched ``before_step`` for the stepped envs (of ``task_class``, :meth:`_batch_class`'s;
        ``context``: every env's, where they all step); False if it cannot batch them."""
        if task_class is None:
            return False
        envs = [self._envs[k] for k in stepping]
        if context is not None:  # every env steps: rows of actions in env order
            batched = task_class.batched_before_step(context.tasks, context.physics, actions, context.random_states,
                                                     **context.reader_argument())
        else:
            batched = task_class.batched_before_step(
                [env.task for env in envs], [env.hook_physics for env in envs], actions[stepping],
                [env.random_state for env in envs],
            )
        if batched:
            for env in envs:
                env.count_step()
        return batched

    def _finish_batched(self, task_class: type | None, stepping: list[int],
                        context: _StepContext | None = None) -> bool:
        """The task's batched ``after_step`` for the stepped envs (of ``task_class``, :meth:`_batch_class`'s, which
        holds for any subset of the envs it was decided for; ``context``: every env's, where they all stepped
        through the fast path's substeps, none diverged); False if it cannot batch them."""
        if task_class is None:
            return False
        envs = [self._envs[k] for k in stepping]
        if context is not None and context.observation_names is not None:
            names = context.observation_names  # every env's (the context is dropped when a reset rebinds one)
            output = task_class.batched_after_step(context.tasks, context.physics, names, **context.reader_argument())
        else:
            names = shared_observation_names(envs)
            if names is None:
                return False
            output = task_class.batched_after_step([env.task for env in envs], [env.hook_physics for env in envs],
                                                   names)
        if output is None:
            return False
        rows = stepping if len(stepping) < len(self._envs) else slice(None)
        for name, array in zip(names, self._observations):
            array[rows] = output.observations[name]
        if context is not None and context.observation_names is not None:
            datas, time_limits = context.datas, context.time_limits
        else:
            datas = [env.hook_physics.data.ptr for env in envs]
            time_limits = np.array([env.time_limit for env in envs], dtype=np.float64)
        over = complete_steps(envs, datas, time_limits, output.terminate)
        self._record_batch(rows, np.array(output.reward, dtype=np.float64), np.array(output.discount, dtype=np.float64),
                           over)
        return True

    def _context_of(self, task_class: type) -> _StepContext:
        """The step context of all envs (of ``task_class``), built once and kept until :meth:`_reset_envs` or
        :meth:`set_seed` drops it."""
        context = self._context
        if context is None or context.task_class is not task_class:
            context = self._context = _StepContext.of(task_class, self._envs)
        return context

    def _step_through_resets(self, indices: Sequence[int]) -> None:
        """What ``composer.Environment.step`` does before the first/after the last step: a reset (of the envs
        at ``indices``)."""
        self._reset_envs(indices)
        for k in indices:
            self._reward[k] = 0.0
            self._terminated[k] = self._truncated[k] = False

    def _reset_envs(self, indices: Sequence[int]) -> None:
        """``reset_into`` of the envs at ``indices``, their first observations into their rows.

        Where the task says it can (``can_batch_reset_observations``), the fast-path envs of one batchable task
        class and one observation layout are observed together: each is initialized in its turn (the other envs
        reset through ``reset_into`` in theirs, so the episodes start in the same order as env by env), then one
        ``batched_reset_observations`` pass gives their first observations, bit-identical to ``reset_into``'s
        (every env draws from its own random state, and the tasks read state shared between envs as of each
        env's own reset).
        """
        envs = self._envs
        batched = [k for k in indices if envs[k].batchable]
        task_class = self._batch_class([envs[k] for k in batched]) if batched else None
        if task_class is not None:
            first = envs[batched[0]]
            names, sizing = first.observation_names, first.sizing_names
            # Interned tuples (_bind_fast_path): identity first, a comparison only for envs built apart.
            same_layout = all((envs[k].observation_names is names or envs[k].observation_names == names)
                              and (envs[k].sizing_names is sizing or envs[k].sizing_names == sizing) for k in batched)
            if same_layout and task_class.can_batch_reset_observations([envs[k].task for k in batched], names):
                # Asked last: it compares every observable's settings, which reset_into would do again.
                batched = [k for k in batched if envs[k].can_fast_reset]
                tasks = [envs[k].task for k in batched]
            else:
                batched = []
        in_batch = set(batched)
        for k in indices:
            if k in in_batch:
                envs[k]._initialize_fast()
            else:
                envs[k].reset_into(self._rows[k])
        context = self._context
        if context is not None and not all(context.holds(envs[k], k) for k in indices):
            self._context = None  # a recompile (the reader holds the old MjData) or other observables
        if batched:
            observations = task_class.batched_reset_observations(
                tasks, [envs[k].hook_physics for k in batched], names, sizing)
            rows = batched if len(batched) < len(envs) else slice(None)
            for name, array in zip(names, self._observations):
                array[rows] = observations[name]

    def _record(self, k: int, reward: float, discount: float, episode_over: bool) -> None:
        record_step_outcome(self._reward, self._terminated, self._truncated, k, reward, discount, episode_over)

    def _record_batch(self, rows: list[int] | slice, reward: np.ndarray, discount: np.ndarray,
                      episode_over: np.ndarray) -> None:
        """:meth:`_record` of the envs at ``rows``, each argument (rows,)."""
        self._reward[rows] = reward.reshape(len(reward), *self._reward.shape[1:])
        truncated = (episode_over & is_time_out(discount))[:, None]
        self._truncated[rows] = truncated
        self._terminated[rows] = episode_over[:, None] & ~truncated

    def _output(self, *, with_reward: bool) -> TensorDictBase:
        cast = np.float32 if self._dtype == torch.float32 else None
        batch_size = self.batch_size

        def tensor(array: np.ndarray) -> torch.Tensor:
            # Casting in numpy rounds exactly as DoubleToFloat's tensor.to(float32) does.
            if cast is not None and array.dtype == np.float64:
                return torch.from_numpy(array.astype(cast))
            return torch.from_numpy(array.copy())

        source: dict = {}
        groups: dict = {}
        if self._packing is not None:
            block = np.concatenate([array.reshape(len(array), -1) for array in self._observations], axis=1)
            source[PACKED_OBSERVATION_KEY] = tensor(block) if cast is not None else torch.from_numpy(block)
        for key, array in zip(self._observation_keys, self._observations if self._packing is None else ()):
            if len(key) == 1:
                source[key[0]] = tensor(array)
            else:
                node = groups.setdefault(key[0], {})
                for part in key[1:-1]:
                    node = node.setdefault(part, {})
                node[key[-1]] = tensor(array)
        for name, group in groups.items():
            source[name] = _nested_tensordict(group, batch_size)
        terminated = torch.from_numpy(self._terminated.copy())
        truncated = torch.from_numpy(self._truncated.copy())
        source["terminated"] = terminated
        source["truncated"] = truncated
        source["done"] = terminated | truncated
        if with_reward:
            source[self.reward_key] = tensor(self._reward)
        # The values are fresh tensors of the spec shapes and dtypes: no validation needed.
        return TensorDict._new_unsafe(source, batch_size=batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Closes every composer environment and the physics thread pool."""
        if self.is_closed:
            if raise_if_closed:
                raise RuntimeError("BatchedComposerEnv is already closed")
            return
        if self._pool is not None:
            self._pool.shutdown()
        self._spec_wrapper.close()  # closes env 0
        for env in self._envs[1:]:
            env.close()
        super().close()

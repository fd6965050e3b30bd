"""The paper's 77-dimensional policy observation o_t, its index ranges and noise ranges, and the optional
components appended after it (a gait clock, a proprioceptive history; neither in the paper).

One place defines the layout; tasks build the vector with :meth:`ObservationLayout.assemble`,
the AMP projection presets and the sim-to-sim envs read the ranges from here.

Stage-1 layout (the paper's eq. for o_t, Table "Observation Specifications"):

=====================  =======  ======  ===========================================
component              indices  size    noise (uniform, +-)
=====================  =======  ======  ===========================================
joint_pos (rel.)       0:20     20      0.02 rad   (12 legs, 6 arm, 2 fingers)
joint_vel              20:40    20      1.5 rad/s
projected_gravity      40:43    3       0.05
base_ang_vel           43:46    3       0.2 rad/s
lin_vel_cmd            46:48    2       0.1 m/s    (v_x, v_y)
yaw_rate_cmd           48:49    1       0.1 rad/s
heading_cmd            49:51    2       0.1 rad    (sin, cos of heading target - yaw)
ee_pos_cmd             51:54    3       0.05 m     (base frame)
ee_quat_cmd            54:58    4       0.05       (w, x, y, z; base frame)
prev_action            58:77    19      none
=====================  =======  ======  ===========================================

How it adds up to 77: the paper lists q, q_dot, g, omega, v_bar, omega_bar, beta_bar, p_ee_bar,
q_ee_bar and the previous action. The WidowX AI has two gripper carriages, both observed
(20 joints, 19 actions since the left carriage is coupled to the right one):
20 + 20 + 3 + 3 + 2 + 1 + 2 + 3 + 4 + 19 = 77. The heading command is observed as the sine and
cosine of the heading error (target heading minus current yaw) because the absolute yaw is not
observable from proprioception and an angle wraps at +-pi; this is the one place where the paper
leaves the encoding open, and the 2-d encoding is what makes the total 77.
"""

from __future__ import annotations

import functools

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from pamp.robots.layout import NUM_ACTIONS, NUM_JOINTS, NUM_LEG_JOINTS


@dataclass(frozen=True)
class ObservationComponent:
    """One named slice of the observation vector."""

    name: str
    size: int
    noise: float  # half-width of the uniform noise added at training time (0 = none)


@dataclass(frozen=True)
class ObservationLayout:
    """An ordered list of components with their index ranges."""

    components: tuple[ObservationComponent, ...]

    @functools.cached_property
    def size(self) -> int:
        """Total length of the vector."""
        return sum(c.size for c in self.components)

    @property
    def names(self) -> tuple[str, ...]:
        """Component names in order."""
        return tuple(c.name for c in self.components)

    def slice(self, name: str) -> slice:
        """Index range of a component."""
        start = 0
        for c in self.components:
            if c.name == name:
                return slice(start, start + c.size)
            start += c.size
        raise KeyError(f"unknown observation component {name!r}; valid: {self.names}")

    def ranges(self) -> dict[str, tuple[int, int]]:
        """``{name: (start, stop)}`` for every component."""
        return {c.name: (self.slice(c.name).start, self.slice(c.name).stop) for c in self.components}

    def noise_vector(self) -> np.ndarray:
        """Per-entry noise half-widths, shape (size,)."""
        return np.concatenate([np.full(c.size, c.noise) for c in self.components])

    def assemble(self, parts: Mapping[str, np.ndarray]) -> np.ndarray:
        """Concatenates ``parts`` (leading batch dims allowed) in layout order, checking sizes."""
        missing = [n for n in self.names if n not in parts]
        if missing:
            raise KeyError(f"observation parts missing: {missing}")
        arrays = []
        for c in self.components:
            a = np.asarray(parts[c.name], dtype=np.float64)
            if a.shape[-1] != c.size:
                raise ValueError(f"observation part {c.name!r} has size {a.shape[-1]}, expected {c.size}")
            arrays.append(a)
        return np.concatenate(arrays, axis=-1)

    def extend(self, *extra: ObservationComponent) -> "ObservationLayout":
        """A new layout with ``extra`` components appended (stage 2 adds the cart state)."""
        return ObservationLayout(self.components + tuple(extra))


#: The stage-1 (locomotion) policy observation, 77 entries.
LOCOMOTION_OBSERVATION = ObservationLayout(
    (
        ObservationComponent("joint_pos", NUM_JOINTS, 0.02),
        ObservationComponent("joint_vel", NUM_JOINTS, 1.5),
        ObservationComponent("projected_gravity", 3, 0.05),
        ObservationComponent("base_ang_vel", 3, 0.2),
        ObservationComponent("lin_vel_cmd", 2, 0.1),
        ObservationComponent("yaw_rate_cmd", 1, 0.1),
        ObservationComponent("heading_cmd", 2, 0.1),
        ObservationComponent("ee_pos_cmd", 3, 0.05),
        ObservationComponent("ee_quat_cmd", 4, 0.05),
        ObservationComponent("prev_action", NUM_ACTIONS, 0.0),
    )
)
assert LOCOMOTION_OBSERVATION.size == 77, LOCOMOTION_OBSERVATION.size

#: The gait clock's observation: sine and cosine of the trot phase (:class:`pamp.tasks.locomotion.GaitClockConfig`).
#: Not in the paper. Appended at the end, so every index range above (the AMP projections' too) stays valid.
GAIT_CLOCK_COMPONENT = ObservationComponent("gait_clock", 2, 0.0)
#: The stage-1 observation of a policy trained with a gait clock, 79 entries.
LOCOMOTION_CLOCK_OBSERVATION = LOCOMOTION_OBSERVATION.extend(GAIT_CLOCK_COMPONENT)


#: What one step of the proprioceptive history holds (:func:`proprio_history_component`): the legs' joint positions
#: and velocities, the projected gravity and the base angular velocity, as the policy observed them (noise included),
#: as (component, entries of it). Not in the paper: its blind MLP sees only the present step.
HISTORY_SOURCES: tuple[tuple[str, slice], ...] = (
    ("joint_pos", slice(0, NUM_LEG_JOINTS)),
    ("joint_vel", slice(0, NUM_LEG_JOINTS)),
    ("projected_gravity", slice(0, 3)),
    ("base_ang_vel", slice(0, 3)),
)
#: Entries per step of history.
HISTORY_STEP_SIZE: int = sum(part.stop - part.start for _, part in HISTORY_SOURCES)
HISTORY_COMPONENT_NAME = "proprio_history"


def check_history_steps(steps: object, name: str = "observation_history") -> int:
    """``steps`` if it is a valid history length (an int >= 0, not a bool), else ValueError naming ``name``."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"{name}={steps!r} must be an integer >= 0 (control steps of history; 0: none)")
    return steps


def proprio_history_component(steps: int) -> ObservationComponent:
    """The previous ``steps`` (>= 1) control steps' :data:`HISTORY_SOURCES` entries, oldest first ((steps x 30)
    entries). Its noise is 0 because its entries were noised when they were observed."""
    if check_history_steps(steps) == 0:
        raise ValueError("observation_history=0 has no history component (the layout then ends without one)")
    return ObservationComponent(HISTORY_COMPONENT_NAME, steps * HISTORY_STEP_SIZE, 0.0)


def history_source_indices(layout: "ObservationLayout") -> np.ndarray:
    """Where in ``layout``'s vector each entry of one history step comes from ((30,) indices into the vector)."""
    return np.concatenate([np.arange(layout.size)[layout.slice(name)][part] for name, part in HISTORY_SOURCES])


def history_steps(layout: "ObservationLayout") -> int:
    """How many steps of proprioceptive history ``layout`` ends with (0: none)."""
    if HISTORY_COMPONENT_NAME not in layout.names:
        return 0
    return layout.components[layout.names.index(HISTORY_COMPONENT_NAME)].size // HISTORY_STEP_SIZE


def locomotion_observation(gait_clock: bool, history: int = 0) -> ObservationLayout:
    """The stage-1 layout: the paper's 77 entries, plus the gait clock's two when ``gait_clock``, plus ``history``
    steps of :func:`proprio_history_component` at the end (0: none); one object per setting."""
    # Checked before the cache, whose keys do not tell True or 1.0 from 1.
    return _locomotion_observation(bool(gait_clock), check_history_steps(history))


@functools.lru_cache(maxsize=None)
def _locomotion_observation(gait_clock: bool, history: int) -> ObservationLayout:
    layout = LOCOMOTION_CLOCK_OBSERVATION if gait_clock else LOCOMOTION_OBSERVATION
    return layout.extend(proprio_history_component(history)) if history else layout


def is_locomotion_observation_size(size: object) -> bool:
    """Whether a stage-1 layout has ``size`` entries: 77 or 79 (the gait clock), plus 30 per step of history."""
    if isinstance(size, bool) or not isinstance(size, int):
        return False
    return any(size >= base and (size - base) % HISTORY_STEP_SIZE == 0
               for base in (LOCOMOTION_OBSERVATION.size, LOCOMOTION_CLOCK_OBSERVATION.size))

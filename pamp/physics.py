"""Physics configurations: 240 Hz simulation, 60 Hz control, a fast one for training and a
high-fidelity one for evaluation (our sim-to-sim target until a second engine exists).

The configurations differ only in solver settings and contact modelling, never in the robot,
so a policy trained in one runs unchanged in the other.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterable, Sequence, TypeVar

import numpy as np

#: Simulation and control rates of the paper ("The policy runs at 60 Hz ... the simulation runs at 240 Hz").
SIM_TIMESTEP = 1.0 / 240.0
CONTROL_SUBSTEPS = 4
CONTROL_TIMESTEP = SIM_TIMESTEP * CONTROL_SUBSTEPS

# Collision bit groups. MuJoCo collides two geoms when (contype_a & conaffinity_b) or
# (contype_b & conaffinity_a) is non-zero.
GROUND_BIT = 1
ROBOT_BIT = 2
CART_BIT = 4


@dataclass(frozen=True)
class PhysicsConfig:
    """MuJoCo solver and contact settings applied to a composer model before compilation."""

    name: str
    cone: str  # "pyramidal" | "elliptic"
    impratio: float
    solver: str  # "Newton" | "CG" | "PGS"
    iterations: int
    ls_iterations: int
    foot_condim: int
    robot_self_collision: bool
    description: str

    def with_overrides(self, **changes) -> "PhysicsConfig":
        """A copy with some fields changed (for fidelity studies)."""
        return replace(self, **changes)


#: Menagerie's Go2 settings (elliptic cones, impratio 100, condim 6 feet) with MuJoCo's default
#: solver budget; self collisions on. Slow, closest to the robot's published model.
EVALUATION = PhysicsConfig(
    name="evaluation",
    cone="elliptic",
    impratio=100.0,
    solver="Newton",
    iterations=100,
    ls_iterations=50,
    foot_condim=6,
    robot_self_collision=True,
    description="Menagerie defaults: elliptic cone, impratio 100, condim-6 feet, 100 Newton iterations",
)

#: Training settings chosen for speed: impratio 1, condim-3 feet (no torsional/rolling friction: a
#: point foot needs none, and it drops 3 constraint rows per contact), robot self collisions off (the
#: legs cannot reach each other in the commanded range; fewer broad-phase pairs). The Newton budget
#: stays at MuJoCo's default: capping it at 10 or 50 iterations made random-action rollouts blow up
#: (joint accelerations > 1e8 rad/s^2 once the robot collapses with many contacts) while saving little,
#: since the solver stops early on converged steps anyway. The cone stays elliptic: pyramidal cones
#: let the loaded robot slide sideways and fall while holding its default pose. See benchmarks/ for
#: the cost and the fidelity check of each shortcut.
TRAINING = PhysicsConfig(
    name="training",
    cone="elliptic",
    impratio=1.0,
    solver="Newton",
    iterations=100,
    ls_iterations=50,
    foot_condim=3,
    robot_self_collision=False,
    description="fast: impratio 1, condim-3 feet, no robot self-collision",
)

PHYSICS_CONFIGS: dict[str, PhysicsConfig] = {c.name: c for c in (TRAINING, EVALUATION)}


def get_physics_config(config: str | PhysicsConfig) -> PhysicsConfig:
    """Looks a configuration up by name (or passes one through)."""
    if isinstance(config, PhysicsConfig):
        return config
    try:
        return PHYSICS_CONFIGS[config]
    except KeyError:
        raise ValueError(
            f"unknown physics configuration {config!r}; valid names: {sorted(PHYSICS_CONFIGS)}"
        ) from None


def apply_to_mjcf(mjcf_root, config: PhysicsConfig) -> None:
    """Writes the solver options of ``config`` and the simulation timestep into an MJCF root."""
    option = mjcf_root.option
    option.timestep = SIM_TIMESTEP
    # implicitfast integrates the PD actuators' damping implicitly: at 240 Hz the arm's stiff
    # Menagerie gains (kp up to 265, joint damping up to 20 on light links) are unstable under
    # explicit Euler with random targets (NaN accelerations within a second).
    option.integrator = "implicitfast"
    option.cone = config.cone
    option.impratio = config.impratio
    option.solver = config.solver
    option.iterations = config.iterations
    option.ls_iterations = config.ls_iterations


def sensordata_indices(model: Any, sensor_ids: Iterable[int]) -> np.ndarray:
    """The ``sensordata`` entries of the given sensors, in order (``model``: an ``MjModel`` or its dm_control wrapper)."""
    ranges = [np.arange(int(model.sensor_adr[i]), int(model.sensor_adr[i]) + int(model.sensor_dim[i])) for i in sensor_ids]
    return np.concatenate(ranges) if ranges else np.zeros(0, dtype=np.intp)


_Cached = TypeVar("_Cached")


def cached_for_model(owner: object, name: str, physics: Any, build: Callable[[], _Cached]) -> _Cached:
    """``build()``, computed once per compiled model of ``physics`` and kept on ``owner`` as ``name``.

    For ids and addresses looked up through ``physics.bind`` (several microseconds a call) and then used to index the
    raw ``MjModel`` / ``MjData`` arrays: a recompile brings a new ``MjModel``, so they are looked up again for it. The
    cache entry is replaced only once ``build`` returned, so a failed lookup leaves no partial entry behind.
    """
    model = physics.model.ptr
    cached = owner.__dict__.get(name)
    if cached is None or cached[0] is not model:
        cached = (model, build())
        setattr(owner, name, cached)
    return cached[1]


class ArrayGather:
    """Float64 values at fixed places in many ``MjData``, read in one numpy index (for the batched steps).

    A batched step that copies each env's arrays in a Python loop after every env has stepped finds each env's
    objects evicted from the CPU caches by the other envs' physics, and pays several times the cost of the copies.
    This gather holds the byte address of every value to read (``blocks[k][j]``: env ``k``'s addresses for block
    ``j``, any shape, the same for every env; :func:`element_addresses` gives a view's) and reads (or writes) them
    all through one flat view of the address range that spans them. It keeps ``owners`` (the ``MjData``) alive, so the
    addresses stay valid while it lives (an ``MjData`` never moves its arrays); a replaced ``MjData`` (a recompile)
    is not seen: its owner builds a new gather then.
    """

    def __init__(self, blocks: Sequence[Sequence[np.ndarray]], owners: Sequence[object]) -> None:
        if len(blocks) == 0:
            raise ValueError("a gather needs at least one env")
        shapes = [tuple(np.shape(block)) for block in blocks[0]]
        for k, env_blocks in enumerate(blocks):
            if [tuple(np.shape(block)) for block in env_blocks] != shapes:
                raise ValueError(f"env {k}'s blocks have shapes {[np.shape(b) for b in env_blocks]}, env 0's {shapes}")
        self.owners = list(owners)
        self._shapes = shapes
        sizes = [int(np.prod(shape, dtype=np.int64)) for shape in shapes]
        self._bounds = np.cumsum([0, *sizes]).tolist()
        addresses = np.stack([np.concatenate([np.ravel(block) for block in env_blocks]).astype(np.int64)
                              for env_blocks in blocks])
        base = int(addresses.min())
        offsets, misaligned = np.divmod(addresses - base, 8)
        if misaligned.any():
            raise ValueError("the gathered float64 values are not 8-byte aligned to one another: "
                             "no flat view spans them")
        self._offsets = offsets  # (N, values) float64 offsets from the lowest address
        self._memory = np.ctypeslib.as_array((ctypes.c_double * (int(offsets.max()) + 1)).from_address(base))

    def write(self, values: np.ndarray) -> None:
        """Writes ``values`` (N, values of all blocks, flat in block order) to every env's places."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape != self._offsets.shape:
            raise ValueError(f"values of shape {values.shape} for a gather of shape {self._offsets.shape}")
        # An index assignment, not ndarray.put: put copies whatever it finds overlapping, and the view spans the heap.
        self._memory[self._offsets] = values

    def read(self) -> list[np.ndarray]:
        """Every block of every env now: one C-ordered (N, *shape) array per block."""
        values = self._memory[self._offsets]
        count = len(values)
        return [np.ascontiguousarray(values[:, start:stop]).reshape(count, *shape)
                for start, stop, shape in zip(self._bounds[:-1], self._bounds[1:], self._shapes)]


def element_addresses(view: np.ndarray) -> np.ndarray:
    """The byte address of every element of a (strided) float64 array, shaped as the array."""
    if view.dtype != np.float64:
        raise TypeError(f"a gathered array must hold float64 values, not {view.dtype}")
    index = np.indices(view.shape, dtype=np.int64)
    return view.ctypes.data + np.tensordot(np.array(view.strides, dtype=np.int64), index, axes=1)

"""The MuJoCo cart scene rebuilt in Genesis: the same MJCF files, pamp's solver settings, 240 Hz.

Nothing about the robot or the cart is re-described here. pamp writes the MJCF of its own entities
(:class:`~pamp.robots.LeggedManipulator`: Menagerie's Go2 with the WidowX AI attached at
``ARM_MOUNT_POS``, arm armature, PD position actuators with ``layout.PD_GAINS`` and torque limits,
collision bits, contact excludes; :class:`~pamp.props.cart.ShoppingCart`; the flat floor of
:func:`~pamp.tasks.base.make_floor`) and Genesis loads those files. Genesis compiles them with
MuJoCo's parser and converts the compiled model (bodies, inertias, joint limits, damping,
armature, geoms with contype/conaffinity/friction/solref, the gripper's joint equality, actuator
gains and force ranges) into its own rigid solver, which then integrates them independently.

Differences a reader must know:

- The arm is part of the robot's MJCF (attached by dm_control, as in the MuJoCo task) instead of a
  second Genesis entity attached at run time: one kinematic tree, the same one MuJoCo simulates.
- Genesis's contact model (its own collision detection, contact pruning, constraint solve) is
  what differs, by design: it is the sim-to-sim gap.
- Genesis's MJCF planes are finite; the floor is exported larger than MuJoCo's (whose planes are
  infinite for collisions) so that a long walk never leaves it.
- The first :meth:`GenesisScene` build in a fresh environment compiles Genesis's kernels (several
  minutes on a loaded 2-core machine, ~20 s afterwards): they are cached under ``~/.cache/quadrants``
  and ``~/.cache/genesis`` (``XDG_CACHE_HOME`` moves them).
"""

from __future__ import annotations

import pathlib
import tempfile
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import torch
from dm_control import mjcf

from pamp import physics as pamp_physics
from pamp.props.cart import ShoppingCart
from pamp.robots import LeggedManipulator, layout
from pamp.sim2sim.state import EngineState, cart_joint_names
from pamp.tasks.base import make_floor
from pamp.tasks.cart_pushing import HANDLE_CONDIM, HANDLE_FRICTION

#: The optional dependency group that installs Genesis.
GENESIS_EXTRA = "genesis"
INSTALL_HINT = "pip install 'pamp[genesis]'  (or: pip install -e '.[genesis]' in a checkout)"
#: Half-size of the exported floor (m): MuJoCo's planes are infinite for collisions, Genesis's are not.
GENESIS_FLOOR_HALF_SIZE = 500.0
PRECISIONS = ("32", "64")


class GenesisNotInstalledError(ImportError):
    """The Genesis engine was asked for but the ``genesis`` extra is not installed."""


def require_genesis() -> ModuleType:
    """The ``genesis`` module, or an error naming the extra to install."""
    try:
        import genesis
    except ImportError as err:
        raise GenesisNotInstalledError(
            f"engine='genesis' needs the optional extra {GENESIS_EXTRA!r} (package genesis-world): {INSTALL_HINT}. "
            f"Importing genesis failed: {err}"
        ) from err
    return genesis


def init_genesis(precision: str = "64") -> ModuleType:
    """Initializes Genesis once per process on the CPU backend; returns the module.

    ``precision`` "64" (default) matches MuJoCo's doubles; Genesis keeps one precision per process,
    so asking for another one later is an error.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r}; valid: {PRECISIONS}")
    gs = require_genesis()
    wanted = np.float64 if precision == "64" else np.float32
    if gs._initialized:
        if gs.np_float is not wanted:
            raise ValueError(
                f"Genesis is already initialized with precision {np.dtype(gs.np_float).itemsize * 8} in this process; "
                f"precision={precision!r} cannot be used as well"
            )
        return gs
    gs.init(backend=gs.cpu, precision=precision, logging_level="warning")
    return gs


@dataclass(frozen=True)
class SceneFiles:
    """MJCF files of one Genesis scene, as pamp's entities write them."""

    floor: pathlib.Path
    robot: pathlib.Path
    cart: pathlib.Path | None


def _export(model: mjcf.RootElement, directory: pathlib.Path, name: str) -> pathlib.Path:
    mjcf.export_with_assets(model, str(directory / name), out_file_name=f"{name}.xml")
    return directory / name / f"{name}.xml"


def export_scene_mjcf(
    directory: str | pathlib.Path, physics: str | pamp_physics.PhysicsConfig = "training", with_cart: bool = True
) -> SceneFiles:
    """Writes the floor, the robot and (optionally) the cart as stand-alone MJCF files with their meshes.

    The robot is a fresh :class:`LeggedManipulator` built for ``physics`` (foot condim, self-collision
    bits), the cart a fresh :class:`ShoppingCart` with the handle contact the cart task sets
    (``HANDLE_CONDIM``, ``HANDLE_FRICTION``). Each gets the free joint that composer's
    ``add_free_entity`` gives it in MuJoCo, on its root body (trunk, chassis).
    """
    directory = pathlib.Path(directory)
    config = pamp_physics.get_physics_config(physics)
    robot = LeggedManipulator(physics_config=config)
    robot.base_body.add("freejoint", name="root")
    floor = make_floor(size=(GENESIS_FLOOR_HALF_SIZE, GENESIS_FLOOR_HALF_SIZE))
    files = {
        "floor": _export(floor.mjcf_model, directory, "floor"),
        "robot": _export(robot.mjcf_model, directory, "robot"),
    }
    if with_cart:
        cart = ShoppingCart()
        cart.handle.condim = HANDLE_CONDIM
        cart.handle.friction = HANDLE_FRICTION
        cart.root_body.add("freejoint", name="root")
        files["cart"] = _export(cart.mjcf_model, directory, "cart")
    return SceneFiles(cart=files.get("cart"), **{k: v for k, v in files.items() if k != "cart"})


def genesis_rigid_options(physics: str | pamp_physics.PhysicsConfig = "training"):
    """Genesis rigid-solver options of a pamp physics configuration (cone, impratio, solver budget, integrator).

    Torsional friction is switched on (Genesis leaves it off by default) because the handle has
    condim 4; rolling friction with condim-6 feet (the evaluation configuration).
    """
    gs = require_genesis()
    config = pamp_physics.get_physics_config(physics)
    solvers = {"Newton": gs.constraint_solver.Newton, "CG": gs.constraint_solver.CG}
    if config.solver not in solvers:
        raise ValueError(f"PhysicsConfig.solver={config.solver!r} has no Genesis counterpart; valid: {sorted(solvers)}")
    cones = {"elliptic": gs.friction_cone.elliptic, "pyramidal": gs.friction_cone.pyramidal}
    if config.cone not in cones:
        raise ValueError(f"PhysicsConfig.cone={config.cone!r}; valid: {sorted(cones)}")
    return gs.options.RigidOptions(
        integrator=gs.integrator.implicitfast,  # pamp.physics.apply_to_mjcf's MuJoCo integrator
        constraint_solver=solvers[config.solver],
        iterations=config.iterations,
        ls_iterations=config.ls_iterations,
        friction_cone=cones[config.cone],
        impratio=config.impratio,
        enable_self_collision=config.robot_self_collision,
        enable_torsional_friction=True,
        enable_rolling_friction=config.foot_condim >= 6,
    )


def _local_name(name: str) -> str:
    """A joint or link name without the attachment prefix dm_control adds (``wxai/joint_0`` -> ``joint_0``)."""
    return name.rsplit("/", 1)[-1]


class _EntityIndex:
    """Canonical coordinate order -> a Genesis entity's local q and dof indices."""

    def __init__(self, entity, joint_names: tuple[str, ...]) -> None:
        joints = {_local_name(j.name): j for j in entity.joints}
        missing = [n for n in ("root", *joint_names) if n not in joints]
        if missing:
            raise KeyError(f"Genesis entity lacks joints {missing}; it has {sorted(joints)}")
        root = joints["root"]
        self.q = np.array(list(root.qs_idx_local) + [joints[n].qs_idx_local[0] for n in joint_names])
        self.dof = np.array(list(root.dofs_idx_local) + [joints[n].dofs_idx_local[0] for n in joint_names])
        if len(self.q) != entity.n_qs or len(self.dof) != entity.n_dofs:
            raise ValueError(
                f"canonical order covers {len(self.q)} of {entity.n_qs} qs and {len(self.dof)} of {entity.n_dofs} dofs"
            )
        self.joint_dof = {n: int(joints[n].dofs_idx_local[0]) for n in joint_names}


class GenesisScene:
    """A batched Genesis scene of the robot (and cart) on the flat floor, stepped at 240 Hz.

    State goes in and out as :class:`~pamp.sim2sim.state.EngineState` (canonical order); the PD targets
    of :meth:`set_joint_targets` drive Genesis's position controllers with the MJCF's actuator gains
    and force ranges.
    """

    def __init__(
        self,
        n_envs: int,
        *,
        physics: str | pamp_physics.PhysicsConfig = "training",
        with_cart: bool = True,
        precision: str = "64",
    ) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs={n_envs!r} must be a positive int")
        gs = init_genesis(precision)
        self._config = pamp_physics.get_physics_config(physics)
        self._files_dir = tempfile.TemporaryDirectory(prefix="pamp_genesis_")
        files = export_scene_mjcf(self._files_dir.name, self._config, with_cart=with_cart)
        self._scene = gs.Scene(
            sim_options=gs.options.SimOptions(dt=pamp_physics.SIM_TIMESTEP, substeps=1),
            rigid_options=genesis_rigid_options(self._config),
            show_viewer=False,
        )
        self._scene.add_entity(gs.morphs.MJCF(file=str(files.floor)))
        self._robot = self._scene.add_entity(gs.morphs.MJCF(file=str(files.robot)))
        self._cart = self._scene.add_entity(gs.morphs.MJCF(file=str(files.cart))) if with_cart else None
        self._scene.build(n_envs=n_envs)
        self._n_envs = n_envs
        self._robot_index = _EntityIndex(self._robot, layout.JOINT_NAMES)
        self._actuated_dofs = np.array([self._robot_index.joint_dof[n] for n in layout.ACTUATED_JOINT_NAMES])
        if with_cart:
            self._cart_joint_names = cart_joint_names(ShoppingCart())
            self._cart_index = _EntityIndex(self._cart, self._cart_joint_names)
        self._dtype = torch.float64 if precision == "64" else torch.float32

    # -- properties -----------------------------------------------------------------------------
    @property
    def n_envs(self) -> int:
        """Number of parallel envs in the scene."""
        return self._n_envs

    @property
    def with_cart(self) -> bool:
        """Whether the scene holds the cart."""
        return self._cart is not None

    @property
    def physics_config(self) -> pamp_physics.PhysicsConfig:
        """The pamp physics configuration the solver options come from."""
        return self._config

    @property
    def scene(self):
        """The Genesis scene."""
        return self._scene

    @property
    def robot(self):
        """The Genesis robot entity."""
        return self._robot

    @property
    def cart(self):
        """The Genesis cart entity (None without cart)."""
        return self._cart

    @property
    def actuated_dofs(self) -> np.ndarray:
        """The robot entity's local dof index of each actuated joint, in ``layout.ACTUATED_JOINT_NAMES`` order."""
        return self._actuated_dofs.copy()

    def _envs(self, envs_idx) -> torch.Tensor:
        envs = torch.as_tensor(np.arange(self._n_envs) if envs_idx is None else np.asarray(envs_idx), dtype=torch.long)
        if envs.ndim != 1 or len(envs) == 0 or envs.min() < 0 or envs.max() >= self._n_envs:
            raise ValueError(f"envs_idx={envs_idx!r} must list env indices in [0, {self._n_envs})")
        return envs

    # -- state ----------------------------------------------------------------------------------
    def get_state(self) -> EngineState:
        """The canonical state of every env."""
        robot_q = self._robot.get_qpos().cpu().numpy()[:, self._robot_index.q]
        robot_v = self._robot.get_dofs_velocity().cpu().numpy()[:, self._robot_index.dof]
        if self._cart is None:
            return EngineState(robot_q.astype(np.float64), robot_v.astype(np.float64))
        cart_q = self._cart.get_qpos().cpu().numpy()[:, self._cart_index.q]
        cart_v = self._cart.get_dofs_velocity().cpu().numpy()[:, self._cart_index.dof]
        return EngineState(*(a.astype(np.float64) for a in (robot_q, robot_v, cart_q, cart_v)))

    def set_state(self, state: EngineState, envs_idx=None) -> None:
        """Writes a canonical state (one row per env of ``envs_idx``, default all) into the scene."""
        envs = self._envs(envs_idx)
        if state.num_envs != len(envs):
            raise ValueError(f"state holds {state.num_envs} envs, envs_idx selects {len(envs)}")
        if (state.cart_qpos is not None) != self.with_cart:
            raise ValueError(f"the scene {'has' if self.with_cart else 'has no'} cart, the state disagrees")
        entities = [(self._robot, self._robot_index, state.robot_qpos, state.robot_qvel)]
        if self.with_cart:
            entities.append((self._cart, self._cart_index, state.cart_qpos, state.cart_qvel))
        for entity, index, qpos, qvel in entities:
            q = np.empty((len(envs), entity.n_qs))
            v = np.empty((len(envs), entity.n_dofs))
            q[:, index.q] = qpos
            v[:, index.dof] = qvel
            entity.set_qpos(torch.as_tensor(q, dtype=self._dtype), envs_idx=envs, zero_velocity=False)
            entity.set_dofs_velocity(torch.as_tensor(v, dtype=self._dtype), envs_idx=envs)

    def set_joint_targets(self, targets: np.ndarray, envs_idx=None) -> None:
        """PD position targets (N, 19), in ``layout.ACTUATED_JOINT_NAMES`` order."""
        envs = self._envs(envs_idx)
        targets = np.asarray(targets, dtype=np.float64)
        if targets.shape != (len(envs), layout.NUM_ACTIONS):
            raise ValueError(f"targets have shape {targets.shape}, expected ({len(envs)}, {layout.NUM_ACTIONS})")
        self._robot.control_dofs_position(
            torch.as_tensor(targets, dtype=self._dtype), self._actuated_dofs, envs_idx=envs
        )

    def step(self, substeps: int = pamp_physics.CONTROL_SUBSTEPS) -> None:
        """Advances every env by ``substeps`` physics steps (default: one 60 Hz control step)."""
        for _ in range(substeps):
            self._scene.step()

    # -- inspection -----------------------------------------------------------------------------
    def robot_body_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World position (N, 3) and quaternion (N, 4) of every robot body, by its name in the robot's MJCF.

        Names are dm_control's full identifiers (the arm's bodies carry the ``wxai/`` prefix, its
        attachment frame is ``wxai/``).
        """
        positions = self._robot.get_links_pos().cpu().numpy()
        quats = self._robot.get_links_quat().cpu().numpy()
        return {
            link.name: (positions[:, i].astype(np.float64), quats[:, i].astype(np.float64))
            for i, link in enumerate(self._robot.links)
        }

    def body_state(self, entity: str, body: str) -> dict[str, np.ndarray]:
        """World pose and velocity of one body of ``entity`` ("robot" or "cart"), as Genesis computes them.

        Keys: ``pos`` (N, 3) and ``quat`` (N, 4, w-x-y-z) of the body frame, ``vel`` (N, 3) linear
        velocity of the body origin and ``ang`` (N, 3) angular velocity, both world frame.
        """
        entities = {"robot": self._robot, "cart": self._cart}
        if entities.get(entity) is None:
            raise ValueError(f"entity={entity!r}; valid: {[k for k, v in entities.items() if v is not None]}")
        target = entities[entity]
        names = [_local_name(link.name) for link in target.links]
        if body not in names:
            raise KeyError(f"{entity} has no body {body!r}; bodies: {names}")
        link = [names.index(body)]
        readers = {"pos": target.get_links_pos, "quat": target.get_links_quat, "vel": target.get_links_vel,
                   "ang": target.get_links_ang}
        return {key: read(link).cpu().numpy()[:, 0].astype(np.float64) for key, read in readers.items()}

    def robot_pd_parameters(self) -> dict[str, np.ndarray]:
        """Genesis's kp, kv and force range (lower, upper) of the actuated dofs, in action order."""
        dofs = self._actuated_dofs
        lower, upper = self._robot.get_dofs_force_range(dofs)
        return {
            "kp": self._robot.get_dofs_kp(dofs).cpu().numpy(),
            "kv": self._robot.get_dofs_kv(dofs).cpu().numpy(),
            "force_lower": lower.cpu().numpy(),
            "force_upper": upper.cpu().numpy(),
        }

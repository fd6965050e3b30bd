"""The engine-independent state of the robot (and cart): what is copied between MuJoCo and Genesis.

Both engines get the same generalized coordinates in the same conventions, in one canonical order:

- robot ``qpos`` (27): trunk position (m, world), trunk quaternion (w, x, y, z), then the 20 joints of
  :data:`pamp.robots.layout.JOINT_NAMES`;
- robot ``qvel`` (26): trunk linear velocity (world frame), trunk angular velocity (**trunk** frame,
  MuJoCo's free-joint convention, which Genesis shares), then the 20 joint velocities;
- cart ``qpos`` (7 + 6) and ``qvel`` (6 + 6): chassis pose and velocity as above, then the cart's
  hinges in the order its MJCF declares them (:func:`cart_joint_names`).

The trunk is the robot entity's root frame (``pamp.robots.legged_manipulator``) and the chassis the
cart's, so a free-joint pose *is* the trunk/chassis pose in both engines. This module needs only
numpy and dm_control.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dm_control import mjcf

from pamp.robots import layout

#: Sizes of the free-joint blocks of qpos (position + quaternion) and qvel (linear + angular).
FREE_QPOS = 7
FREE_QVEL = 6
ROBOT_NQ = FREE_QPOS + layout.NUM_JOINTS
ROBOT_NV = FREE_QVEL + layout.NUM_JOINTS


def cart_joint_names(cart) -> tuple[str, ...]:
    """The cart's hinge names in MJCF order (the canonical order of the cart's joint coordinates)."""
    return tuple(joint.name for joint in cart.mjcf_model.find_all("joint"))


@dataclass(frozen=True)
class EngineState:
    """Generalized coordinates of N envs in the canonical order above (leading env axis)."""

    robot_qpos: np.ndarray  # (N, 27)
    robot_qvel: np.ndarray  # (N, 26)
    cart_qpos: np.ndarray | None = None  # (N, 13), None for a scene without cart
    cart_qvel: np.ndarray | None = None  # (N, 12)

    def __post_init__(self) -> None:
        shapes = {"robot_qpos": ROBOT_NQ, "robot_qvel": ROBOT_NV}
        for name, width in shapes.items():
            value = getattr(self, name)
            if value.ndim != 2 or value.shape[1] != width:
                raise ValueError(f"EngineState.{name} has shape {value.shape}, expected (N, {width})")
        if (self.cart_qpos is None) != (self.cart_qvel is None):
            raise ValueError("EngineState.cart_qpos and cart_qvel must both be given or both be None")
        if self.cart_qpos is not None and self.cart_qpos.shape[1] - FREE_QPOS != self.cart_qvel.shape[1] - FREE_QVEL:
            raise ValueError(
                f"EngineState cart_qpos {self.cart_qpos.shape} and cart_qvel {self.cart_qvel.shape} "
                "disagree on the number of joints"
            )
        count = {len(v) for v in (self.robot_qpos, self.robot_qvel, self.cart_qpos, self.cart_qvel) if v is not None}
        if len(count) != 1:
            raise ValueError(f"EngineState arrays disagree on the number of envs: {sorted(count)}")

    @property
    def num_envs(self) -> int:
        """N, the number of envs held."""
        return len(self.robot_qpos)

    def row(self, k: int) -> "EngineState":
        """The state of env ``k`` alone (N = 1)."""
        pick = slice(k, k + 1)
        cart = (None, None) if self.cart_qpos is None else (self.cart_qpos[pick], self.cart_qvel[pick])
        return EngineState(self.robot_qpos[pick], self.robot_qvel[pick], *cart)

    @staticmethod
    def stack(states: "list[EngineState]") -> "EngineState":
        """Concatenates several states along the env axis."""
        if not states:
            raise ValueError("EngineState.stack needs at least one state")
        with_cart = states[0].cart_qpos is not None
        if any((s.cart_qpos is not None) != with_cart for s in states):
            raise ValueError("EngineState.stack: states disagree on whether a cart is present")

        def cat(name: str):
            return np.concatenate([getattr(s, name) for s in states]) if with_cart or "cart" not in name else None

        return EngineState(cat("robot_qpos"), cat("robot_qvel"), cat("cart_qpos"), cat("cart_qvel"))


@dataclass(frozen=True)
class MujocoStateIndex:
    """Where the canonical coordinates live in one compiled MuJoCo model of a pamp task."""

    qpos: np.ndarray  # qpos addresses of the canonical robot (then cart) coordinates
    qvel: np.ndarray
    robot_nq: int
    robot_nv: int
    with_cart: bool

    @classmethod
    def of(cls, task, physics: mjcf.Physics) -> "MujocoStateIndex":
        """Looks the addresses up for ``task.robot`` (and ``task.cart`` if the task has one)."""
        # The robot's observed joints (the arm's live in the attached arm model), then the cart's hinges.
        entities = [(task.robot, list(task.robot.joints))]
        cart = getattr(task, "cart", None)
        if cart is not None:
            entities.append((cart, [cart.mjcf_model.find("joint", name) for name in cart_joint_names(cart)]))
        qpos, qvel = [], []
        for entity, joints in entities:
            free = mjcf.get_frame_freejoint(entity.mjcf_model)
            if free is None:
                raise ValueError(f"entity {entity.mjcf_model.model!r} is not attached with a free joint")
            bound = physics.bind(free)
            qpos.extend(range(int(bound.qposadr), int(bound.qposadr) + FREE_QPOS))
            qvel.extend(range(int(bound.dofadr), int(bound.dofadr) + FREE_QVEL))
            qpos.extend(int(a) for a in physics.bind(joints).qposadr)
            qvel.extend(int(a) for a in physics.bind(joints).dofadr)
        return cls(np.array(qpos), np.array(qvel), ROBOT_NQ, ROBOT_NV, cart is not None)


def read_mujoco_state(task, physics: mjcf.Physics, index: MujocoStateIndex | None = None) -> EngineState:
    """The canonical state (N = 1) of a pamp composer task's MuJoCo physics."""
    index = index if index is not None else MujocoStateIndex.of(task, physics)
    qpos = np.array(physics.data.qpos[index.qpos])[None]
    qvel = np.array(physics.data.qvel[index.qvel])[None]
    robot = (qpos[:, : index.robot_nq], qvel[:, : index.robot_nv])
    if not index.with_cart:
        return EngineState(*robot)
    return EngineState(*robot, qpos[:, index.robot_nq :], qvel[:, index.robot_nv :])


def write_mujoco_state(
    task, physics: mjcf.Physics, state: EngineState, index: MujocoStateIndex | None = None
) -> None:
    """Writes a one-env canonical state into a task's MuJoCo physics and recomputes everything derived.

    ``mj_forward`` afterwards: poses, sensors, contacts, constraint and actuator forces are those
    of the written state, as after a MuJoCo step.
    """
    index = index if index is not None else MujocoStateIndex.of(task, physics)
    if state.num_envs != 1:
        raise ValueError(f"write_mujoco_state writes one env, got a state of {state.num_envs} envs")
    if index.with_cart != (state.cart_qpos is not None):
        raise ValueError(
            f"the task {'has' if index.with_cart else 'has no'} cart but the state "
            f"{'has none' if state.cart_qpos is None else 'has one'}"
        )
    parts_q = [state.robot_qpos[0]] + ([state.cart_qpos[0]] if index.with_cart else [])
    parts_v = [state.robot_qvel[0]] + ([state.cart_qvel[0]] if index.with_cart else [])
    qpos, qvel = np.concatenate(parts_q), np.concatenate(parts_v)
    if len(qpos) != len(index.qpos) or len(qvel) != len(index.qvel):
        raise ValueError(
            f"state has {len(qpos)} qpos / {len(qvel)} qvel, the task {len(index.qpos)} / {len(index.qvel)}"
        )
    physics.data.qpos[index.qpos] = qpos
    physics.data.qvel[index.qvel] = qvel
    physics.forward()

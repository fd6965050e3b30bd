"""The Go2 + WidowX AI legged manipulator as a dm_control composer ``Entity``.

Both models come from Menagerie through ``mujoco_menagerie``; the arm is attached to the Go2
trunk with ``mjcf`` attach. The arm keeps its own mass and has no gravity compensation, so its
weight loads the trunk, as on the real robot.

Mount pose (base frame of the Go2 trunk): the arm's ``base_link`` origin sits on the top face of
the trunk collision box (z = +0.057 m, Menagerie's box half-height) at x = +0.05 m, centred in y,
with no rotation: the arm's x axis points forward. This matches the usual back-mounted arm
placement slightly ahead of the trunk's centre so the arm's weight sits over the support polygon.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, Sequence

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from pamp import physics as pamp_physics
from pamp.assets import GO2, WXAI, menagerie_xml
from pamp.entity_pose import CachedFreeJointPose
from pamp.robots import layout

#: Arm mount pose on the trunk (base frame), see the module docstring.
ARM_MOUNT_POS = (0.05, 0.0, 0.057)
ARM_MOUNT_QUAT = (1.0, 0.0, 0.0, 0.0)
#: Offset of the follow camera from the trunk (m): front-left, above, looking at the trunk.
FOLLOW_CAMERA_POS = (1.1, -1.3, 0.55)
#: Rotor armature added to the arm joints (kg m^2), Menagerie's Go2 joint value.
ARM_JOINT_ARMATURE = 0.01

#: Go2 trunk and head collision geoms: touching the ground with these ends an episode.
_TRUNK_GEOM_COUNT = 3  # Menagerie's base body: trunk box, head cylinder, head sphere


def _strip_for_attachment(model: mjcf.RootElement) -> None:
    """Removes what composer or the attachment supplies: actuators, keyframes, the root freejoint."""
    for actuator in list(model.actuator.all_children()):
        actuator.remove()
    for key in list(model.keyframe.all_children()):
        key.remove()
    # Solver options belong to the scene (pamp.physics), not to a model; attaching two models with
    # different options (Go2 impratio 100, arm impratio 10) would otherwise be refused.
    for attribute in ("cone", "impratio"):
        setattr(model.option, attribute, None)


class LeggedManipulator(CachedFreeJointPose):
    """Unitree Go2 with a Trossen WidowX AI arm, joint-space PD position control (19 actions)."""

    def _build(
        self, physics_config: str | pamp_physics.PhysicsConfig = "training", name: str = "robot", render_meshes: bool = True
    ) -> None:
        """``render_meshes=False`` leaves out the visual-only geoms and their meshes (see :meth:`_strip_render_meshes`)."""
        if not isinstance(render_meshes, bool):
            raise TypeError(f"render_meshes={render_meshes!r} must be a bool")
        config = pamp_physics.get_physics_config(physics_config)
        self._physics_config = config
        go2 = mjcf.from_path(str(menagerie_xml(*GO2)))
        go2.model = name
        _strip_for_attachment(go2)
        base = go2.find("body", "base")
        base.freejoint.remove()  # composer's add_free_entity adds the free joint
        # Menagerie places the trunk 0.445 m above its model origin; put it at the entity's root frame
        # so that set_pose() positions the trunk itself.
        base.pos = (0.0, 0.0, 0.0)
        self._base = base

        arm = mjcf.from_path(str(menagerie_xml(*WXAI)))
        _strip_for_attachment(arm)
        mount = base.add("site", name="arm_mount", pos=ARM_MOUNT_POS, quat=ARM_MOUNT_QUAT, size=(0.01,), group=5)
        mount.attach(arm)
        # The arm's base plate rests on the trunk: exclude those contacts (they would fight the weld).
        arm_base = arm.find("body", "base_link")
        go2.contact.add("exclude", body1=base, body2=arm_base)
        go2.contact.add("exclude", body1=base, body2=arm.find("body", "link_1"))
        go2.contact.add("exclude", body1=base, body2=arm.find("body", "link_2"))
        # Menagerie's arm has no joint armature: its wrist links (~1e-4 kg m^2) under kp = 37 N m/rad ring
        # at ~370 rad/s, which the 240 Hz step cannot integrate (NaNs within a second of random targets).
        # Give each arm joint the same rotor armature Menagerie gives the Go2's joints (0.01 kg m^2).
        for joint in arm.find_all("joint"):
            if joint.name in layout.ARM_JOINT_NAMES:
                joint.armature = ARM_JOINT_ARMATURE
        self._arm = arm
        self._mjcf_root = go2

        self._joints = tuple(self._find_joint(n) for n in layout.JOINT_NAMES)
        self._actuated_joints = tuple(self._find_joint(n) for n in layout.ACTUATED_JOINT_NAMES)
        self._actuators = tuple(
            go2.actuator.add(
                "position",
                name=f"{joint.name}_pd",
                joint=joint,
                kp=gains.kp,
                kv=gains.kd,
                forcelimited=True,
                forcerange=(-gains.torque_limit, gains.torque_limit),
                ctrllimited=True,
                ctrlrange=self._joint_range(joint),
            )
            for joint, gains in zip(self._actuated_joints, layout.PD_GAINS)
        )

        self._configure_collisions(config)
        self._foot_geoms = tuple(go2.find("geom", n) for n in layout.FOOT_NAMES)
        for geom in self._foot_geoms:
            geom.condim = config.foot_condim
        trunk_geoms = [g for g in base.geom if g.dclass is not None and g.dclass.dclass == "collision"]
        self._trunk_geoms = tuple(trunk_geoms[:_TRUNK_GEOM_COUNT])
        # Hip, thigh and calf collision geoms of each leg; the feet are in the calf bodies but have their own class.
        self._leg_geoms = tuple(
            geom for leg in layout.LEG_PREFIXES for part in layout.LEG_JOINT_KINDS
            for geom in go2.find("body", f"{leg}_{part}").geom
            if geom.dclass is not None and geom.dclass.dclass == "collision"
        )
        self._imu_site = go2.find("site", "imu")
        self._ee_site = arm.find("site", layout.EE_SITE_NAME)

        # A camera that follows the trunk (position only, mode "track") for videos of rollouts.
        base.add("camera", name="follow", mode="track", pos=FOLLOW_CAMERA_POS, xyaxes=_look_at_xyaxes(FOLLOW_CAMERA_POS))

        sensors = go2.sensor
        self._gyro = sensors.add("gyro", name="base_gyro", site=self._imu_site)
        self._velocimeter = sensors.add("velocimeter", name="base_velocimeter", site=self._imu_site)
        # The net contact force on each foot sphere (MuJoCo's contact sensor, netforce reduction), as
        # IsaacGym's net contact forces. Not a touch sensor: that sums the contacts' normal force
        # magnitudes, and a foot wedged in a heightfield crevice gets opposing side contacts of ~6e5 N
        # each (measured on the rough mix) that cancel in the net force but not in the sum.
        self._foot_force_sensors = tuple(
            sensors.add("contact", name=f"{geom.name}_net_force", geom1=geom, num=1, reduce="netforce", data="force")
            for geom in self._foot_geoms
        )
        self._ee_pos_sensor = sensors.add(
            "framepos", name="ee_pos_base", objtype="site", objname=self._ee_site, reftype="xbody", refname=base
        )
        self._ee_quat_sensor = sensors.add(
            "framequat", name="ee_quat_base", objtype="site", objname=self._ee_site, reftype="xbody", refname=base
        )
        if not render_meshes:
            self._strip_render_meshes()

    def _strip_render_meshes(self) -> None:
        """Removes the visual-only geoms and the meshes no geom uses any more.

        Every body of both Menagerie models has an explicit inertial and no collision geom is a mesh,
        so the dynamics do not change (tests/test_robot.py compares trajectories bit for bit), while
        each compiled model loses its 29 meshes (168 k vertices): an env that is never rendered
        (training) holds ~16 instead of ~85 MB.
        """
        for geom in [g for g in self._mjcf_root.find_all("geom") if _is_visual(g)]:
            geom.remove()
        used = {id(g.mesh) for g in self._mjcf_root.find_all("geom") if g.mesh is not None}
        for mesh in [m for m in self._mjcf_root.find_all("mesh") if id(m) not in used]:
            mesh.remove()

    # -- building helpers -----------------------------------------------------------------------
    def _find_joint(self, joint_name: str) -> mjcf.Element:
        for model in (self._mjcf_root, self._arm):
            joint = model.find("joint", joint_name)
            if joint is not None:
                return joint
        raise KeyError(f"joint {joint_name!r} not found in the Go2 or the WidowX AI model")

    @staticmethod
    def _joint_range(joint: mjcf.Element) -> tuple[float, float]:
        joint_range = joint.range
        if joint_range is None and joint.dclass is not None:
            cls = joint.dclass
            while cls is not None and (cls.joint is None or cls.joint.range is None):
                cls = cls.parent if cls.parent is not None and cls.parent.tag == "default" else None
            joint_range = cls.joint.range if cls is not None else None
        if joint_range is None:
            raise ValueError(f"joint {joint.name!r} has no range")
        return float(joint_range[0]), float(joint_range[1])

    def _configure_collisions(self, config: pamp_physics.PhysicsConfig) -> None:
        affinity = pamp_physics.GROUND_BIT | pamp_physics.CART_BIT
        if config.robot_self_collision:
            affinity |= pamp_physics.ROBOT_BIT
        for geom in self._mjcf_root.find_all("geom"):
            if _is_visual(geom):
                continue
            geom.contype = pamp_physics.ROBOT_BIT
            geom.conaffinity = affinity

    # -- composer API ---------------------------------------------------------------------------
    def _build_observables(self) -> "LeggedManipulatorObservables":
        return LeggedManipulatorObservables(self)

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        """The robot's MJCF root."""
        return self._mjcf_root

    @property
    def actuators(self) -> tuple[mjcf.Element, ...]:
        """The 19 position actuators, in ``layout.ACTUATED_JOINT_NAMES`` order."""
        return self._actuators

    @property
    def joints(self) -> tuple[mjcf.Element, ...]:
        """The 20 observed joints, in ``layout.JOINT_NAMES`` order."""
        return self._joints

    @property
    def actuated_joints(self) -> tuple[mjcf.Element, ...]:
        """The 19 actuated joints, in ``layout.ACTUATED_JOINT_NAMES`` order."""
        return self._actuated_joints

    @property
    def base_body(self) -> mjcf.Element:
        """The Go2 trunk body."""
        return self._base

    @property
    def trunk_geoms(self) -> tuple[mjcf.Element, ...]:
        """Trunk and head collision geoms (ground contact with these terminates)."""
        return self._trunk_geoms

    @property
    def leg_geoms(self) -> tuple[mjcf.Element, ...]:
        """Hip, thigh and calf collision geoms of the four legs, not the feet."""
        return self._leg_geoms

    @property
    def foot_geoms(self) -> tuple[mjcf.Element, ...]:
        """Foot collision spheres FL, FR, RL, RR."""
        return self._foot_geoms

    @property
    def ee_site(self) -> mjcf.Element:
        """The gripper tip site ``ee_gripper_link``."""
        return self._ee_site

    @property
    def finger_geoms(self) -> tuple[mjcf.Element, ...]:
        """Collision geoms of both gripper carriages."""
        return tuple(
            g
            for body in ("carriage_left", "carriage_right")
            for g in self._arm.find("body", body).geom
            if not _is_visual(g)
        )

    @property
    def follow_camera(self) -> mjcf.Element:
        """Camera tracking the trunk, for rollout videos."""
        return self._mjcf_root.find("camera", "follow")

    @property
    def arm_bodies(self) -> tuple[mjcf.Element, ...]:
        """Every body of the WidowX AI arm (its mount frame included)."""
        return tuple(self._arm.find_all("body"))

    @property
    def physics_config(self) -> pamp_physics.PhysicsConfig:
        """The physics configuration the model was built for."""
        return self._physics_config

    # -- state access ---------------------------------------------------------------------------
    # The readers below index ``physics.data`` with ids cached once per compiled model instead of
    # going through ``physics.bind`` (several microseconds per call, dozens of calls per control
    # step). They keep ``mjcf.Physics``'s semantics exactly: a binding read of a derived quantity
    # (poses, sensors, actuator forces) first runs ``physics.forward()`` when a write of qpos, qvel,
    # ctrl, ... marked the physics dirty; reads of qpos/qvel never do. ``_synced`` does the same.
    def _indices(self, physics: mjcf.Physics) -> "_ModelIndices":
        """Ids of this robot's joints, actuators, trunk and sensors in ``physics``' compiled model."""
        return pamp_physics.cached_for_model(self, "_model_indices", physics,
                                             lambda: _ModelIndices.from_physics(self, physics))

    def joint_qpos_addresses(self, physics: mjcf.Physics) -> np.ndarray:
        """Where the 20 observed joints' positions lie in ``physics.data.qpos`` (``layout.JOINT_NAMES`` order)."""
        return self._indices(physics).joint_qpos

    def _views(self, physics: mjcf.Physics, data: "mujoco.MjData | None" = None) -> "_DataViews":
        """Views of ``physics.data``'s arrays that the batched readers index, cached while the MjData lives
        (``data``: ``physics.data.ptr``, where the caller has it already).

        An ``MjData`` never reallocates its arrays, and a recompile (a new model) brings a new ``MjData``.
        """
        if data is None:
            data = physics.data.ptr
        views = self.__dict__.get("_data_views")
        if views is None or views.data is not data:
            views = _DataViews.of(data, self._indices(physics))
            self._data_views = views
        return views

    @staticmethod
    def _synced(physics: mjcf.Physics):
        """``physics.data`` (the raw ``MjData``) after the recompute a binding read would trigger."""
        if physics.is_dirty:
            physics.forward()
        return physics.data.ptr

    def apply_action(self, physics: mjcf.Physics, action: np.ndarray, random_state=None,
                     target_offsets: np.ndarray | None = None) -> None:
        """Sets PD targets from a normalized action of shape (19,), with validation, plus ``target_offsets`` (19,) rad."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (layout.NUM_ACTIONS,):
            raise ValueError(f"action has shape {action.shape}, expected ({layout.NUM_ACTIONS},)")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action has non-finite entries at indices {np.flatnonzero(~np.isfinite(action)).tolist()}")
        targets = layout.action_to_joint_targets(np.clip(action, -1.0, 1.0))
        if target_offsets is not None:
            targets = targets + _checked_offsets(target_offsets, (layout.NUM_ACTIONS,))
        self.set_joint_targets(physics, targets)

    @staticmethod
    def check_action_batch(actions: np.ndarray, num_envs: int) -> None:
        """Raises ValueError unless ``actions`` is a finite (num_envs, 19) array, naming the shape or the env."""
        if actions.shape != (num_envs, layout.NUM_ACTIONS):
            raise ValueError(f"actions have shape {actions.shape}, expected ({num_envs}, {layout.NUM_ACTIONS})")
        finite = np.isfinite(actions)
        if not finite.all():
            env = int(np.flatnonzero(~finite.all(axis=1))[0])
            raise ValueError(
                f"action of env {env} has non-finite entries at indices {np.flatnonzero(~finite[env]).tolist()}"
            )

    @staticmethod
    def apply_action_batch(robots: "list[LeggedManipulator]", physics: "list[mjcf.Physics]", actions: np.ndarray,
                           target_offsets: np.ndarray | None = None,
                           ctrl: "pamp_physics.ArrayGather | None" = None) -> None:
        """:meth:`apply_action` for several robots; ``actions`` (and ``target_offsets``) are (N, 19) float64, row k
        for robot k; ``ctrl``: these robots' :attr:`RobotStateGather.ctrl`, to write every target in one pass."""
        LeggedManipulator.check_action_batch(actions, len(robots))
        targets = layout.action_to_joint_targets(np.clip(actions, -1.0, 1.0))
        if target_offsets is not None:
            targets = targets + _checked_offsets(target_offsets, actions.shape)
        if ctrl is not None:
            ctrl.write(targets)
            for env_physics in physics:
                env_physics.mark_as_dirty()
            return
        views = [robot._views(env_physics) for robot, env_physics in zip(robots, physics)]
        spans = views[0].spans
        for k, env_views in enumerate(views):  # before any write
            spans.check_same(env_views.spans, k)
        for env_views, env_physics, row in zip(views, physics, spans.to_block(targets, "actuators")):
            env_views.ctrl_block[...] = row
            env_physics.mark_as_dirty()

    def set_joint_positions(self, physics: mjcf.Physics, qpos: np.ndarray, qvel: np.ndarray | None = None) -> None:
        """Writes the 20 observed joint positions (and velocities) directly."""
        indices, data = self._indices(physics), physics.data.ptr
        data.qpos[indices.joint_qpos] = qpos
        data.qvel[indices.joint_dof] = 0.0 if qvel is None else qvel
        physics.mark_as_dirty()  # what a binding write of qpos does

    def set_joint_targets(self, physics: mjcf.Physics, targets: np.ndarray) -> None:
        """Writes the 19 PD targets (rad, m; ``layout.ACTUATED_JOINT_NAMES`` order) into ``ctrl`` as they are."""
        physics.data.ptr.ctrl[self._indices(physics).actuators] = targets
        physics.mark_as_dirty()  # what a ``physics.bind(...).ctrl`` write does

    def base_body_offset(self, physics: mjcf.Physics) -> np.ndarray:
        """The trunk body's position in the entity's root frame (3,), as compiled."""
        return physics.model.ptr.body_pos[self._indices(physics).base].copy()

    def joint_positions(self, physics: mjcf.Physics) -> np.ndarray:
        """Absolute joint positions (20,)."""
        return physics.data.ptr.qpos[self._indices(physics).joint_qpos]

    def joint_velocities(self, physics: mjcf.Physics) -> np.ndarray:
        """Joint velocities (20,)."""
        return physics.data.ptr.qvel[self._indices(physics).joint_dof]

    def base_rotation(self, physics: mjcf.Physics) -> np.ndarray:
        """Trunk rotation matrix (3, 3), body to world."""
        return self._synced(physics).xmat[self._indices(physics).base].reshape(3, 3).copy()

    def projected_gravity(self, physics: mjcf.Physics) -> np.ndarray:
        """Unit gravity direction expressed in the trunk frame (0, 0, -1 when level)."""
        return -self.base_rotation(physics)[2, :]

    def base_angular_velocity(self, physics: mjcf.Physics) -> np.ndarray:
        """Gyro reading (trunk frame, rad/s)."""
        return self._synced(physics).sensordata[self._indices(physics).gyro]

    def base_linear_velocity(self, physics: mjcf.Physics) -> np.ndarray:
        """Velocimeter reading at the IMU (trunk frame, m/s)."""
        return self._synced(physics).sensordata[self._indices(physics).velocimeter]

    def base_position(self, physics: mjcf.Physics) -> np.ndarray:
        """Trunk position in the world (m)."""
        return self._synced(physics).xpos[self._indices(physics).base].copy()

    def foot_contact_forces(self, physics: mjcf.Physics) -> np.ndarray:
        """Magnitude of the net contact force on each foot FL, FR, RL, RR (N)."""
        vectors = self._synced(physics).sensordata[self._indices(physics).foot_force]
        return force_magnitudes(vectors.reshape(len(layout.FOOT_NAMES), 3))

    def ee_pose_in_base(self, physics: mjcf.Physics) -> tuple[np.ndarray, np.ndarray]:
        """Gripper-tip position (3,) and quaternion (w, x, y, z) in the trunk frame."""
        sensordata = self._synced(physics).sensordata
        indices = self._indices(physics)
        return sensordata[indices.ee_pos], sensordata[indices.ee_quat]

    def actuator_forces(self, physics: mjcf.Physics) -> np.ndarray:
        """Actuator (PD) forces (19,), in ``layout.ACTUATED_JOINT_NAMES`` order (N m, N)."""
        return self._synced(physics).actuator_force[self._indices(physics).actuators]

    @staticmethod
    def read_batch(robots: "list[LeggedManipulator]", physics: "list[mjcf.Physics]",
                   sync: bool = True) -> "RobotStateBatch":
        """The raw state of several robots (one per physics) in one pass, stacked over envs.

        Every row holds exactly what the single-env readers above return for that env. ``sync=False`` reads the
        arrays as they are, without the recompute of a dirty physics (the caller has just computed what it reads).
        """
        count = len(robots)
        spans = robots[0]._views(physics[0]).spans
        qpos, qvel = np.empty((count, spans.size("joint_qpos"))), np.empty((count, spans.size("joint_dof")))
        xmat, xpos = np.empty((count, 9)), np.empty((count, 3))
        sensors = np.empty((count, spans.size("sensors")))
        torque = np.empty((count, spans.size("actuators")))
        foot_pos = np.empty((count, spans.size("feet"), 3))
        # Each env's blocks are copied as they lie (a few times cheaper than a gather per env);
        # the batch is put in pamp's order once at the end.
        for k, (robot, env_physics) in enumerate(zip(robots, physics)):
            # The recompute a binding read would trigger, before the views are read.
            views = robot._views(env_physics, robot._synced(env_physics) if sync else env_physics.data.ptr)
            spans.check_same(views.spans, k)
            qpos[k] = views.qpos_block
            qvel[k] = views.qvel_block
            xmat[k] = views.base_xmat
            xpos[k] = views.base_xpos
            sensors[k] = views.sensor_block
            torque[k] = views.actuator_force_block
            foot_pos[k] = views.feet_block
        qpos, qvel = spans.reorder(qpos, "joint_qpos"), spans.reorder(qvel, "joint_dof")
        sensors, torque = spans.reorder(sensors, "sensors"), spans.reorder(torque, "actuators")
        foot_pos = spans.reorder(foot_pos, "feet")
        return RobotStateBatch.of_blocks(qpos, qvel, xmat, xpos, sensors, torque, foot_pos)


class RobotStateGather:
    """:meth:`LeggedManipulator.read_batch` of a fixed set of robots as one :class:`~pamp.physics.ArrayGather`, for a
    batched step: read after every env has stepped, ``read_batch``'s per-env Python (views, arrays, seven copies)
    finds each env's objects evicted from the CPU caches by the other envs' physics.

    It reads the arrays as they are (``read_batch``'s ``sync=False``), and a replaced ``MjData`` (a recompile) no
    more: its owner builds a new gather then (``BatchedComposerEnv`` does, at the resets that recompile).
    """

    def __init__(self, robots: "Sequence[LeggedManipulator]", physics: "Sequence[mjcf.Physics]") -> None:
        if len(robots) == 0 or len(physics) != len(robots):
            raise ValueError(f"robot reads need one physics per robot and at least one robot: got {len(robots)} "
                             f"robots and {len(physics)} physics")
        self.datas = [env_physics.data.ptr for env_physics in physics]
        views = [robot._views(env_physics, data) for robot, env_physics, data in zip(robots, physics, self.datas)]
        spans = views[0].spans

        def ordered(block: np.ndarray, name: str) -> np.ndarray:
            # The addresses in pamp's ordering (read_batch reorders the values it copies).
            return spans.reorder(pamp_physics.element_addresses(block)[None], name)[0]

        blocks = []
        for k, env_views in enumerate(views):
            spans.check_same(env_views.spans, k)
            blocks.append([ordered(env_views.qpos_block, "joint_qpos"), ordered(env_views.qvel_block, "joint_dof"),
                           pamp_physics.element_addresses(env_views.base_xmat),
                           pamp_physics.element_addresses(env_views.base_xpos),
                           ordered(env_views.sensor_block, "sensors"),
                           ordered(env_views.actuator_force_block, "actuators"), ordered(env_views.feet_block, "feet")])
        self._gather = pamp_physics.ArrayGather(blocks, owners=self.datas)
        #: The robots' PD targets (``data.ctrl``), in pamp's actuator order: where ``apply_action_batch`` writes.
        self.ctrl = pamp_physics.ArrayGather([[ordered(env_views.ctrl_block, "actuators")] for env_views in views],
                                             owners=self.datas)

    def read(self) -> "RobotStateBatch":
        """The raw state of every robot now, as ``read_batch(..., sync=False)`` gives it."""
        return RobotStateBatch.of_blocks(*self._gather.read())


def force_magnitudes(vectors: np.ndarray) -> np.ndarray:
    """Euclidean norms of force vectors (..., 3), written out so that every row rounds alike whatever the batch."""
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return np.sqrt(x * x + y * y + z * z)


#: Columns of the sensor block read by :meth:`LeggedManipulator.read_batch` (field name -> columns).
_SENSOR_LAYOUT: dict[str, slice] = {
    "gyro": slice(0, 3),
    "velocimeter": slice(3, 6),
    "foot_force": slice(6, 18),  # net contact force vectors, 3 per foot
    "ee_pos": slice(18, 21),
    "ee_quat": slice(21, 25),
}


@dataclasses.dataclass(frozen=True)
class RobotStateBatch:
    """Raw state of N robots (leading env axis), as the single-env readers return it row by row."""

    qpos: np.ndarray  # (N, 20) joint positions
    qvel: np.ndarray  # (N, 20) joint velocities
    rotation: np.ndarray  # (N, 3, 3) trunk rotation, body to world
    base_position: np.ndarray  # (N, 3) trunk position (world)
    gyro: np.ndarray  # (N, 3) base angular velocity (trunk frame)
    velocimeter: np.ndarray  # (N, 3) base linear velocity (trunk frame)
    foot_force: np.ndarray  # (N, 4) net contact force magnitudes on the feet
    ee_pos: np.ndarray  # (N, 3) gripper tip position (trunk frame)
    ee_quat: np.ndarray  # (N, 4) gripper tip orientation (trunk frame)
    torque: np.ndarray  # (N, 19) actuator forces
    foot_position: np.ndarray  # (N, 4, 3) centres of the foot spheres FL, FR, RL, RR (world)

    @classmethod
    def of_blocks(cls, qpos: np.ndarray, qvel: np.ndarray, xmat: np.ndarray, xpos: np.ndarray, sensors: np.ndarray,
                  torque: np.ndarray, foot_pos: np.ndarray) -> "RobotStateBatch":
        """The batch from the robots' raw blocks in pamp's order, (N, ...) each: joint qpos and dofs, trunk xmat (9)
        and xpos, the sensor block, actuator forces, foot sphere centres."""
        count = len(qpos)
        columns = {name: np.ascontiguousarray(sensors[:, cols]) for name, cols in _SENSOR_LAYOUT.items()}
        foot_force = force_magnitudes(columns.pop("foot_force").reshape(count, len(layout.FOOT_NAMES), 3))
        return cls(qpos=qpos, qvel=qvel, rotation=xmat.reshape(count, 3, 3), base_position=xpos, torque=torque,
                   foot_force=foot_force, foot_position=foot_pos, **columns)

    def observations(self) -> dict[str, np.ndarray]:
        """Every :class:`LeggedManipulatorObservables` value, by observable name, stacked over envs."""
        return {
            "joint_pos": self.qpos - layout.DEFAULT_JOINT_POS,
            "joint_vel": self.qvel,
            "base_ang_vel": self.gyro,
            "projected_gravity": -self.rotation[:, 2, :],
            "base_lin_vel": self.velocimeter,
            "base_height": self.base_position[:, 2:3],
            "foot_contact_force": self.foot_force,
            "ee_pos": self.ee_pos,
            "ee_quat": self.ee_quat,
        }


@dataclasses.dataclass(frozen=True)
class _ModelIndices:
    """Where a :class:`LeggedManipulator`'s quantities live in one compiled model's arrays.

    Sensor entries are index arrays (not slices) so that every read returns a fresh copy.
    """

    joint_qpos: np.ndarray
    joint_dof: np.ndarray
    actuators: np.ndarray
    base: int
    feet: np.ndarray  # geom ids of the foot spheres FL, FR, RL, RR
    gyro: np.ndarray
    velocimeter: np.ndarray
    foot_force: np.ndarray  # 3 entries per foot
    ee_pos: np.ndarray
    ee_quat: np.ndarray
    sensors: np.ndarray  # all of the above sensor entries, in ``_SENSOR_LAYOUT`` order

    @classmethod
    def from_physics(cls, robot: "LeggedManipulator", physics: mjcf.Physics) -> "_ModelIndices":
        """Looks the ids up once through ``physics.bind``."""
        model = physics.model

        def sensor(*elements: mjcf.Element) -> np.ndarray:
            return pamp_physics.sensordata_indices(model, np.atleast_1d(physics.bind(list(elements)).element_id))

        sensors = {
            "gyro": sensor(robot._gyro),
            "velocimeter": sensor(robot._velocimeter),
            "foot_force": sensor(*robot._foot_force_sensors),
            "ee_pos": sensor(robot._ee_pos_sensor),
            "ee_quat": sensor(robot._ee_quat_sensor),
        }
        return cls(
            joint_qpos=np.array(physics.bind(robot._joints).qposadr),
            joint_dof=np.array(physics.bind(robot._joints).dofadr),
            actuators=np.array(physics.bind(robot._actuators).element_id),
            base=int(physics.bind(robot._base).element_id),
            feet=np.array(physics.bind(list(robot._foot_geoms)).element_id),
            sensors=np.concatenate([sensors[name] for name in _SENSOR_LAYOUT]),
            **sensors,
        )


@dataclasses.dataclass(frozen=True, eq=False)
class _DataViews:
    """One ``MjData``'s arrays (numpy views, always current) as the blocks the batched readers copy.

    A block is a basic-slice view over evenly spaced ids: consecutive ones, or the foot geoms (one per leg, as many
    geoms apart as a leg has: 5 without the render meshes, 12 with them).
    """

    data: object  # the ``mujoco.MjData`` viewed
    spans: "_BlockOrders"  # how the blocks' rows map to pamp's orderings
    qpos_block: np.ndarray  # (20,): qpos over the joints' addresses
    qvel_block: np.ndarray
    ctrl_block: np.ndarray
    sensor_block: np.ndarray
    actuator_force_block: np.ndarray
    feet_block: np.ndarray  # (4, 3): the foot geoms' rows of geom_xpos
    base_xmat: np.ndarray  # (9,) view of the trunk's row of xmat
    base_xpos: np.ndarray  # (3,) view of the trunk's row of xpos

    @classmethod
    def of(cls, data, indices: _ModelIndices) -> "_DataViews":
        """The views of ``data`` for a robot with ``indices`` (ids in ``data``'s model)."""
        orders, views = {}, {}
        for name, arrays in (("joint_qpos", (data.qpos,)), ("joint_dof", (data.qvel,)),
                             ("actuators", (data.ctrl, data.actuator_force)), ("sensors", (data.sensordata,)),
                             ("feet", (data.geom_xpos,))):
            ids = np.asarray(getattr(indices, name))
            ordered = np.sort(ids)
            step = int(ordered[1] - ordered[0]) if len(ids) > 1 else 1
            if step < 1 or not np.all(np.diff(ordered) == step):
                raise ValueError(f"the robot's {name} ids {ids.tolist()} are not evenly spaced in the model")
            start, stop = int(ordered[0]), int(ordered[-1]) + 1
            orders[name] = tuple(((ids - start) // step).tolist())
            views[name] = [array[start:stop:step] for array in arrays]
        return cls(data=data, spans=_BlockOrders.interned(orders),
                   qpos_block=views["joint_qpos"][0], qvel_block=views["joint_dof"][0],
                   ctrl_block=views["actuators"][0], actuator_force_block=views["actuators"][1],
                   sensor_block=views["sensors"][0], feet_block=views["feet"][0],
                   base_xmat=data.xmat[indices.base], base_xpos=data.xpos[indices.base])


class _BlockOrders:
    """Where each of pamp's entries lies in its block (entry ``i`` is block row ``order[i]``), for
    the joints' qpos and dof addresses, the actuators, the sensor entries and the foot geoms.

    One shared instance per distinct set of orderings (:meth:`interned`), so that the batched reader checks
    that every env's blocks line up with ``is``.
    """

    _interned: "dict[tuple, _BlockOrders]" = {}

    def __init__(self, orders: Mapping[str, tuple[int, ...]]) -> None:
        self.orders = dict(orders)
        # None where the block is already in pamp's order: the batch needs no gather.
        self._gathers = {name: None if order == tuple(range(len(order))) else np.array(order)
                         for name, order in self.orders.items()}
        self._inverses = {name: None if gather is None else np.argsort(gather) for name, gather in self._gathers.items()}

    @classmethod
    def interned(cls, orders: Mapping[str, tuple[int, ...]]) -> "_BlockOrders":
        """The shared instance for these orderings."""
        key = tuple(sorted(orders.items()))
        shared = cls._interned.get(key)
        return shared if shared is not None else cls._interned.setdefault(key, cls(orders))

    def size(self, name: str) -> int:
        """Rows of block ``name``."""
        return len(self.orders[name])

    def reorder(self, batch: np.ndarray, name: str) -> np.ndarray:
        """``batch`` (N, rows, ...) of block ``name`` with its rows in pamp's order (``batch`` itself if they are).

        ``take``, not ``batch[:, gather]``: the fancy index returns a Fortran-ordered copy, whose row sums numpy
        accumulates in another order than a C-ordered row's (float64 results would differ in the last bit).
        """
        gather = self._gathers[name]
        return batch if gather is None else batch.take(gather, axis=1)

    def to_block(self, batch: np.ndarray, name: str) -> np.ndarray:
        """The inverse of :meth:`reorder`: ``batch`` (N, rows, ...) in pamp's order with its rows in block order."""
        inverse = self._inverses[name]
        return batch if inverse is None else batch.take(inverse, axis=1)

    def check_same(self, other: "_BlockOrders", robot: int) -> None:
        """Raises ValueError unless robot ``robot``'s orderings (``other``) are these (robot 0's)."""
        if other is not self:
            raise ValueError(f"robot {robot}'s model orders its joints, actuators, sensors or feet unlike robot 0's "
                             f"({other} against {self})")

    def __repr__(self) -> str:
        return f"_BlockOrders({self.orders})"


def _look_at_xyaxes(position: tuple[float, float, float]) -> tuple[float, ...]:
    """Camera x and y axes of a camera at ``position`` looking at the origin with world z up."""
    forward = -np.asarray(position, dtype=float) / np.linalg.norm(position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return tuple(np.concatenate([right, up]).round(6))


def _is_visual(geom: mjcf.Element) -> bool:
    """Whether a geom is visual only (both Menagerie models use a ``visual`` class with contype 0)."""
    cls = geom.dclass
    while cls is not None:
        if cls.dclass == "visual":
            return True
        cls = cls.parent if cls.parent is not None and getattr(cls.parent, "tag", None) == "default" else None
    return geom.contype == 0 and geom.conaffinity == 0


class LeggedManipulatorObservables(composer.Observables):
    """Proprioceptive observables of the legged manipulator (float64, as composer emits them).

    :meth:`RobotStateBatch.observations` computes the same values for many envs at once
    (tests/test_batched_env.py checks that both agree bit for bit).
    """

    _entity: LeggedManipulator

    @composer.observable
    def joint_pos(self):
        """Joint positions relative to the default pose (20)."""
        return observable.Generic(lambda physics: self._entity.joint_positions(physics) - layout.DEFAULT_JOINT_POS)

    @composer.observable
    def joint_vel(self):
        """Joint velocities (20)."""
        return observable.Generic(self._entity.joint_velocities)

    @composer.observable
    def base_ang_vel(self):
        """Gyro, trunk frame (3)."""
        return observable.Generic(self._entity.base_angular_velocity)

    @composer.observable
    def projected_gravity(self):
        """Gravity direction in the trunk frame (3)."""
        return observable.Generic(self._entity.projected_gravity)

    @composer.observable
    def base_lin_vel(self):
        """Trunk linear velocity, trunk frame (3); for rewards, not for the policy."""
        return observable.Generic(self._entity.base_linear_velocity)

    @composer.observable
    def base_height(self):
        """Trunk height above the world origin plane (1)."""
        return observable.Generic(lambda physics: self._entity.base_position(physics)[2:3])

    @composer.observable
    def foot_contact_force(self):
        """Per-foot net contact force magnitude (4)."""
        return observable.Generic(self._entity.foot_contact_forces)

    @composer.observable
    def ee_pos(self):
        """Gripper tip position in the trunk frame (3)."""
        return observable.Generic(lambda physics: self._entity.ee_pose_in_base(physics)[0])

    @composer.observable
    def ee_quat(self):
        """Gripper tip orientation (w, x, y, z) in the trunk frame (4)."""
        return observable.Generic(lambda physics: self._entity.ee_pose_in_base(physics)[1])

    @property
    def proprioception(self) -> list:
        """The observables a policy may see."""
        return [self.joint_pos, self.joint_vel, self.base_ang_vel, self.projected_gravity]


def _checked_offsets(offsets: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """PD-target offsets of exactly ``shape`` with finite entries (no silent broadcasting)."""
    offsets = np.asarray(offsets, dtype=np.float64)
    if offsets.shape != shape:
        raise ValueError(f"target_offsets have shape {offsets.shape}, expected {shape}")
    if not np.isfinite(offsets).all():
        raise ValueError(f"target_offsets have non-finite entries at {np.argwhere(~np.isfinite(offsets)).tolist()}")
    return offsets

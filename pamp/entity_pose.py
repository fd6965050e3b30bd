"""composer ``Entity`` pose and velocity writes through the free joint's cached addresses.

``composer.Entity.set_pose`` / ``set_velocity`` look the entity's free joint up (an MJCF traversal) and bind it on
every call: tens of microseconds each, several times per episode reset. :class:`CachedFreeJointPose` keeps their
semantics (the quaternion normalized by its norm, the physics marked dirty as a binding write of ``qpos`` / ``qvel``
marks it) and looks the addresses up once per compiled model.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from dm_control import composer, mjcf

from pamp.physics import cached_for_model

_Vector = np.ndarray | Sequence[float] | None


class CachedFreeJointPose(composer.Entity):
    """Entity base whose ``set_pose`` / ``set_velocity`` write a free-jointed entity's ``qpos`` / ``qvel`` directly.

    Entities attached without a free joint (or not attached) take ``composer.Entity``'s own methods.
    """

    def _free_joint_addresses(self, physics: mjcf.Physics) -> tuple[int, int] | None:
        """(qpos address, dof address) of the entity's free joint in ``physics``' model, or None (no free joint)."""
        def look_up() -> tuple[int, int] | None:
            joint = mjcf.get_frame_freejoint(self.mjcf_model)
            if joint is None:
                return None
            bound = physics.bind(joint)
            return int(bound.qposadr), int(bound.dofadr)

        return cached_for_model(self, "_free_joint_cache", physics, look_up)

    def set_pose(self, physics: mjcf.Physics, position: _Vector = None, quaternion: _Vector = None) -> None:
        """``composer.Entity.set_pose``: the free joint's position and (normalized) quaternion."""
        addresses = self._free_joint_addresses(physics)
        if addresses is None:
            super().set_pose(physics, position, quaternion)
            return
        qpos, address = physics.data.ptr.qpos, addresses[0]
        if position is not None:
            qpos[address:address + 3] = position
            physics.mark_as_dirty()
        if quaternion is not None:
            qpos[address + 3:address + 7] = quaternion / np.linalg.norm(quaternion)
            physics.mark_as_dirty()

    def set_velocity(self, physics: mjcf.Physics, velocity: _Vector = None, angular_velocity: _Vector = None) -> None:
        """``composer.Entity.set_velocity``: the free joint's linear and angular velocity."""
        addresses = self._free_joint_addresses(physics)
        if addresses is None:
            super().set_velocity(physics, velocity, angular_velocity)
            return
        qvel, address = physics.data.ptr.qvel, addresses[1]
        if velocity is not None:
            qvel[address:address + 3] = velocity
            physics.mark_as_dirty()
        if angular_velocity is not None:
            qvel[address + 3:address + 6] = angular_velocity
            physics.mark_as_dirty()

"""The paper's kid-sized shopping cart (Melissa & Doug toy cart) as a dm_control composer entity.

Built from primitives with ``dm_control.mjcf``. Cart frame: x forward (the robot stands behind the
cart, at -x, and pushes it towards +x), y to the left, z up; the origin is on the ground midway
between the axles, so ``set_pose(physics, position=(x, y, 0.0))`` puts the wheels just on the floor.

The entity owns no freejoint: attach it with ``arena.add_free_entity(cart)``, the composer idiom
that puts the freejoint on the attachment frame, where :meth:`composer.Entity.set_pose` and
:meth:`composer.Entity.get_velocity` find it.

Main dimensions (cart frame, metres): basket x -0.19..0.299, y +-0.175, z 0.28..0.48; handle bar
at x = -0.29, z = handle_height; lower rack at z = 0.12; fixed rear wheels at x = -0.23; caster
swivels at x = 0.23 with the caster wheels trailing 0.03 behind; wheel radius 0.04, track 0.28.
"""

from __future__ import annotations

import math
from typing import Sequence

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from pamp.entity_pose import CachedFreeJointPose
from pamp.physics import CART_BIT, GROUND_BIT, ROBOT_BIT, cached_for_model

# --- Dimensions -----------------------------------------------------------------------------
# The paper's cart is the Melissa & Doug toy shopping cart (paper bib key melissadoug_shoppingcart);
# a retailer review describes it as "about two feet tall" with swivelling front wheels
# (blog.growingtreetoys.com, "Grocery Shop in Style with Melissa & Doug"). The footprint
# (0.6 m x 0.35 m) and the 0.55-0.6 m handle height are the project's figures for that toy.
CART_LENGTH = 0.6  # handle bar to basket front (m)
CART_WIDTH = 0.35  # basket width (m)
WHEEL_RADIUS = 0.04  # 80 mm plastic wheels (our estimate for the toy)
WHEEL_HALF_WIDTH = 0.01
# Wheels are flattened ellipsoids (semi-axes r, w, r): circular in the rolling plane, and they touch
# a plane at a single point. A cylinder touches at its two rim edges, and the scrub torque of that
# point pair (condim 3 has no torsional friction to tune it) kept the casters from swivelling: a
# 1 N m yaw torque turned a cylinder-wheeled cart by 0.018 rad in 1 s, the ellipsoid one by 0.51 rad.
WHEEL_TRACK_HALF = 0.14  # wheel centre planes at y = +-0.14
REAR_AXLE_X = -0.23
CASTER_SWIVEL_X = 0.23
# The caster wheel trails behind its swivel axis, so pushing forward turns it into the direction
# of travel (like any shopping-cart caster).
CASTER_TRAIL = 0.03
CASTER_SWIVEL_Z = 0.11
FRAME_HALF_WIDTH = 0.165  # side rails and uprights, outside the wheels
FRAME_TUBE_RADIUS = 0.006
RACK_Z = 0.12  # lower rack (chassis deck) height
HANDLE_X = -0.29
# A 22 mm bar: the WidowX AI jaws open to ~88 mm (2 x 0.044 m carriage stroke), so the bar fits
# with room for approach errors.
HANDLE_RADIUS = 0.011
# The basket front closes the overall length, measured from the handle bar's rear edge.
BASKET_X = (-0.19, HANDLE_X - HANDLE_RADIUS + CART_LENGTH)
BASKET_Z = (0.28, 0.48)
BASKET_WALL_THICKNESS = 0.004  # thin wire-basket walls
#: Handle bar height above the ground (m); the robot's end-effector command spans 0.15-0.4 m above
#: its 0.31 m base, i.e. 0.46-0.71 m in the world, and 0.575 m sits inside that with margin.
DEFAULT_HANDLE_HEIGHT = 0.575
HANDLE_HEIGHT_RANGE = (BASKET_Z[1] + 0.03, 0.8)  # keep the bar clear of the basket rim

# --- Dynamics -------------------------------------------------------------------------------
#: Total mass (kg): our estimate, as we found no published weight. The toy is a steel-wire basket on
#: a steel-tube frame with plastic wheels: ~0.5 m^2 of basket of 3 mm wire at ~25 mm pitch is ~40 m
#: of wire at 0.055 kg/m (2.2 kg), plus ~3 m of 12 mm thin-wall tube at ~0.2 kg/m (0.6 kg) and the
#: wheels. The paper sweeps the cart mass by 0.5-1.5x around its nominal value (``set_mass_scale``).
DEFAULT_MASS = 3.0
#: Rolling (axle) joint damping (N m s/rad); the paper's robustness sweep spans 0.0-0.02.
DEFAULT_WHEEL_DAMPING = 0.005
#: Caster swivel damping (N m s/rad): a little, so the casters do not flutter once aligned.
DEFAULT_SWIVEL_DAMPING = 0.002
# Share of the total mass in each caster wheel and in each swivel fork; the rest (frame, basket,
# handle) is spread by volume, i.e. one uniform density.
_WHEEL_MASS_FRACTION = 0.02
_FORK_MASS_FRACTION = 0.005

# --- Collision ------------------------------------------------------------------------------
# MuJoCo collides two geoms when (contype_a & conaffinity_b) | (contype_b & conaffinity_a) != 0.
# Cart geoms have contype CART_BIT and conaffinity GROUND_BIT | ROBOT_BIT: between two cart geoms
# both terms are CART_BIT & (GROUND_BIT | ROBOT_BIT) = 0, so the cart never collides with itself
# (wheels against forks and legs, basket against uprights), while the floor and the robot, whose
# contype holds GROUND_BIT or ROBOT_BIT (Menagerie's default contype 1 = GROUND_BIT included), do
# collide with every cart geom - the gripper fingers with the handle in particular.
_CART_CONTYPE = CART_BIT
_CART_CONAFFINITY = GROUND_BIT | ROBOT_BIT
# condim 3 (sliding friction only): a wheel rolls about its axle through its hinge, while the
# tangential friction cone stops it from sliding sideways. MuJoCo takes the larger condim of a
# contact pair, so a floor with condim 6 would add torsional/rolling friction to the wheels.
_WHEEL_CONDIM = 3

_FRAME_RGBA = (0.75, 0.77, 0.8, 1.0)
_BASKET_RGBA = (0.8, 0.1, 0.1, 1.0)
_HANDLE_RGBA = (0.15, 0.15, 0.15, 1.0)
_WHEEL_RGBA = (0.1, 0.1, 0.1, 1.0)

_SIDES = (("left", 1.0), ("right", -1.0))


def _check_finite(name: str, value: float) -> float:
    """``value`` as a float; TypeError/ValueError naming ``name`` when it is not a finite number."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _check_non_negative(name: str, value: float) -> float:
    """``value`` as a float; ValueError naming ``name`` when it is negative (or not finite)."""
    value = _check_finite(name, value)
    if value < 0.0:
        raise ValueError(f"{name} must be non-negative, got {value!r}")
    return value


def _geom_volume(geom_type: str, size: Sequence[float], fromto: Sequence[float] | None) -> float:
    """Volume of a primitive as MuJoCo computes it for mass (box half-sizes, capsule hemispheres)."""
    if geom_type == "box":
        return 8.0 * size[0] * size[1] * size[2]
    radius = size[0]
    if fromto is not None:
        half_length = 0.5 * float(np.linalg.norm(np.subtract(fromto[3:], fromto[:3])))
    else:
        half_length = size[1]
    cylinder = math.pi * radius**2 * 2.0 * half_length
    if geom_type == "cylinder":
        return cylinder
    if geom_type == "capsule":
        return cylinder + 4.0 / 3.0 * math.pi * radius**3
    raise ValueError(f"geom type {geom_type!r} has no volume rule here")


class ShoppingCart(CachedFreeJointPose):
    """A kid-sized shopping cart: chassis, thin-walled basket, handle bar, two fixed rear wheels
    and two swivelling front casters, all passive."""

    def _build(
        self,
        name: str = "shopping_cart",
        handle_height: float = DEFAULT_HANDLE_HEIGHT,
        mass: float = DEFAULT_MASS,
        wheel_damping: float = DEFAULT_WHEEL_DAMPING,
        swivel_damping: float = DEFAULT_SWIVEL_DAMPING,
    ) -> None:
        """Builds the MJCF model.

        Args:
          name: model name (the namespace of every element once attached); no ``/``.
          handle_height: height of the handle bar axis above the ground (m).
          mass: total mass (kg), exact in the compiled model.
          wheel_damping: damping of the four rolling (axle) joints (N m s/rad).
          swivel_damping: damping of the two caster swivel joints (N m s/rad).
        """
        if not isinstance(name, str) or not name or "/" in name:
            raise ValueError(f"name must be a non-empty string without '/', got {name!r}")
        handle_height = _check_finite("handle_height", handle_height)
        low, high = HANDLE_HEIGHT_RANGE
        if not low <= handle_height <= high:
            raise ValueError(
                f"handle_height must lie in [{low:.3f}, {high:.3f}] m (above the basket rim), "
                f"got {handle_height!r}"
            )
        mass = _check_finite("mass", mass)
        if mass <= 0.0:
            raise ValueError(f"mass must be positive, got {mass!r}")
        wheel_damping = _check_non_negative("wheel_damping", wheel_damping)
        swivel_damping = _check_non_negative("swivel_damping", swivel_damping)

        self._mass = mass
        self._handle_height = handle_height
        self._mjcf_root = mjcf.RootElement(model=name)
        self._mjcf_root.default.geom.contype = _CART_CONTYPE
        self._mjcf_root.default.geom.conaffinity = _CART_CONAFFINITY
        self._root_body = self._mjcf_root.worldbody.add("body", name="chassis")
        # (geom, volume) of the chassis geoms, which share the mass left after wheels and forks.
        self._structure: list[tuple[mjcf.Element, float]] = []

        self._build_frame(handle_height)
        self._build_basket()
        self._handle = self._add_tube(
            "handle", (HANDLE_X, -FRAME_HALF_WIDTH, handle_height), (HANDLE_X, FRAME_HALF_WIDTH, handle_height),
            radius=HANDLE_RADIUS, rgba=_HANDLE_RGBA,
        )
        # Identity orientation: the site's y axis is the bar axis, x points forward, z up.
        self._handle_site = self._root_body.add(
            "site", name="handle_site", pos=[HANDLE_X, 0.0, handle_height], size=[0.01], rgba=(0, 1, 0, 1), group=4
        )
        self._cart_frame = self._root_body.add(
            "site", name="cart_frame", pos=[0.0, 0.0, RACK_Z], size=[0.01], rgba=(0, 0, 1, 1), group=4
        )

        self._wheel_joints: list[mjcf.Element] = []
        self._wheel_geoms: list[mjcf.Element] = []
        self._swivel_joints: list[mjcf.Element] = []
        wheel_mass = _WHEEL_MASS_FRACTION * mass
        fork_mass = _FORK_MASS_FRACTION * mass
        for side, sign in _SIDES:
            wheel_body = self._root_body.add(
                "body", name=f"rear_{side}_wheel", pos=[REAR_AXLE_X, sign * WHEEL_TRACK_HALF, WHEEL_RADIUS]
            )
            self._add_wheel(wheel_body, f"rear_{side}_wheel", wheel_mass, wheel_damping)
        for side, sign in _SIDES:
            self._add_caster(side, sign, wheel_mass, fork_mass, wheel_damping, swivel_damping)

        # Spread the remaining mass over the frame, basket and handle with one density.
        structure_mass = mass - 4 * wheel_mass - 2 * fork_mass
        density = structure_mass / sum(volume for _, volume in self._structure)
        for geom, volume in self._structure:
            geom.mass = density * volume

        self._bodies = tuple(self._mjcf_root.find_all("body"))
        self._add_sensors()
        self._store_nominal_inertia()

    def _add_structure(self, name: str, geom_type: str, size, rgba, **placement) -> mjcf.Element:
        """A chassis geom whose mass comes from the common density (``pos`` or ``fromto`` placement)."""
        geom = self._root_body.add("geom", name=name, type=geom_type, size=size, rgba=rgba, **placement)
        self._structure.append((geom, _geom_volume(geom_type, size, placement.get("fromto"))))
        return geom

    def _add_tube(self, name: str, start, end, radius: float = FRAME_TUBE_RADIUS, rgba=_FRAME_RGBA) -> mjcf.Element:
        """A frame tube (capsule) from ``start`` to ``end`` in the cart frame."""
        return self._add_structure(name, "capsule", [radius], rgba, fromto=[*start, *end])

    def _build_frame(self, handle_height: float) -> None:
        """Side rails, lower rack, wheel legs, caster mounts and the uprights carrying the handle."""
        y = FRAME_HALF_WIDTH
        self._add_structure(
            "lower_rack", "box", [0.5 * (CASTER_SWIVEL_X - REAR_AXLE_X), y, 0.002], _FRAME_RGBA, pos=[0, 0, RACK_Z]
        )
        for side, sign in _SIDES:
            s = sign * y
            self._add_tube(f"{side}_rail", (REAR_AXLE_X, s, RACK_Z), (CASTER_SWIVEL_X, s, RACK_Z))
            # Rear leg down to an axle stub, outboard of the wheel.
            self._add_tube(f"rear_{side}_leg", (REAR_AXLE_X, s, RACK_Z), (REAR_AXLE_X, s, WHEEL_RADIUS))
            stub_end_y = sign * (WHEEL_TRACK_HALF + WHEEL_HALF_WIDTH + 0.002)
            self._add_tube(
                f"rear_{side}_axle_stub", (REAR_AXLE_X, s, WHEEL_RADIUS), (REAR_AXLE_X, stub_end_y, WHEEL_RADIUS),
                radius=0.004,
            )
            # Mounting plate of the caster swivel, between the rail and the swivel axis.
            self._add_structure(
                f"front_{side}_caster_mount", "box", [0.02, 0.5 * (y - WHEEL_TRACK_HALF) + 0.02, 0.004], _FRAME_RGBA,
                pos=[CASTER_SWIVEL_X, sign * 0.5 * (y + WHEEL_TRACK_HALF), CASTER_SWIVEL_Z + 0.006],
            )
            self._add_tube(f"front_{side}_post", (CASTER_SWIVEL_X, s, RACK_Z), (BASKET_X[1], s, BASKET_Z[0]))
            # Rear upright: from the rear axle, leaning back to the handle end.
            self._add_tube(f"rear_{side}_upright", (REAR_AXLE_X, s, RACK_Z), (HANDLE_X, s, handle_height))
            # Struts from the upright to the basket's rear bottom and rim corners.
            for level, z in (("bottom", BASKET_Z[0]), ("rim", BASKET_Z[1])):
                upright_x = REAR_AXLE_X + (HANDLE_X - REAR_AXLE_X) * (z - RACK_Z) / (handle_height - RACK_Z)
                self._add_tube(f"rear_{side}_{level}_strut", (upright_x, s, z), (BASKET_X[0], s, z))

    def _build_basket(self) -> None:
        """A thin-walled open box: bottom, front, back and two side walls."""
        half_t = 0.5 * BASKET_WALL_THICKNESS
        x0, x1 = BASKET_X
        z0, z1 = BASKET_Z
        half_x, half_y, half_z = 0.5 * (x1 - x0), 0.5 * CART_WIDTH, 0.5 * (z1 - z0)
        cx, cz = 0.5 * (x0 + x1), 0.5 * (z0 + z1)
        self._add_structure("basket_bottom", "box", [half_x, half_y, half_t], _BASKET_RGBA, pos=[cx, 0, z0 + half_t])
        self._add_structure("basket_front", "box", [half_t, half_y, half_z], _BASKET_RGBA, pos=[x1 - half_t, 0, cz])
        self._add_structure("basket_back", "box", [half_t, half_y, half_z], _BASKET_RGBA, pos=[x0 + half_t, 0, cz])
        for side, sign in _SIDES:
            self._add_structure(
                f"basket_{side}", "box", [half_x, half_t, half_z], _BASKET_RGBA,
                pos=[cx, sign * (half_y - half_t), cz],
            )

    def _add_caster(
        self, side: str, sign: float, wheel_mass: float, fork_mass: float, wheel_damping: float, swivel_damping: float
    ) -> None:
        """A front caster: a fork on a vertical swivel hinge, carrying a wheel that trails the swivel axis."""
        caster = self._root_body.add(
            "body", name=f"front_{side}_caster", pos=[CASTER_SWIVEL_X, sign * WHEEL_TRACK_HALF, CASTER_SWIVEL_Z]
        )
        self._swivel_joints.append(
            caster.add(
                "joint", name=f"front_{side}_caster_swivel", type="hinge", axis=[0, 0, 1], damping=swivel_damping
            )
        )
        axle_z = WHEEL_RADIUS - CASTER_SWIVEL_Z  # wheel centre, in the caster frame
        strut_y = -sign * 0.016  # inboard of the wheel
        caster.add(
            "geom", name=f"front_{side}_fork_plate", type="box", size=[0.025, 0.02, 0.004],
            pos=[-0.5 * CASTER_TRAIL, 0.0, -0.004], mass=0.5 * fork_mass, rgba=_FRAME_RGBA,
        )
        caster.add(
            "geom", name=f"front_{side}_fork_strut", type="capsule", size=[0.004],
            fromto=[-CASTER_TRAIL, strut_y, -0.008, -CASTER_TRAIL, strut_y, axle_z], mass=0.5 * fork_mass,
            rgba=_FRAME_RGBA,
        )
        wheel_body = caster.add("body", name=f"front_{side}_wheel", pos=[-CASTER_TRAIL, 0.0, axle_z])
        self._add_wheel(wheel_body, f"front_{side}_wheel", wheel_mass, wheel_damping)

    def _add_wheel(self, body: mjcf.Element, name: str, mass: float, damping: float) -> None:
        """A wheel hinged about its axle (the body's y axis)."""
        self._wheel_joints.append(
            body.add("joint", name=f"{name}_joint", type="hinge", axis=[0, 1, 0], damping=damping)
        )
        self._wheel_geoms.append(
            body.add(
                "geom",
                name=name,
                type="ellipsoid",
                size=[WHEEL_RADIUS, WHEEL_HALF_WIDTH, WHEEL_RADIUS],
                mass=mass,
                condim=_WHEEL_CONDIM,
                rgba=_WHEEL_RGBA,
            )
        )

    def _add_sensors(self) -> None:
        """World-frame pose and velocity sensors of the cart frame, and the handle position."""
        add = self._mjcf_root.sensor.add
        frame = dict(objtype="site", objname=self._cart_frame)
        self._sensors = {
            "position": add("framepos", name="cart_position", **frame),
            "orientation": add("framequat", name="cart_orientation", **frame),
            "linear_velocity": add("framelinvel", name="cart_linear_velocity", **frame),
            "angular_velocity": add("frameangvel", name="cart_angular_velocity", **frame),
            "handle_position": add("framepos", name="handle_position", objtype="site", objname=self._handle_site),
        }

    def _store_nominal_inertia(self) -> None:
        # Compile the cart on its own once: body masses and principal inertias are local to each
        # body, so they equal those of the cart attached to any arena.
        physics = mjcf.Physics.from_mjcf_model(self._mjcf_root)
        bound = physics.bind(self._bodies)
        self._nominal_body_mass = np.array(bound.mass, dtype=np.float64)
        self._nominal_body_inertia = np.array(bound.inertia, dtype=np.float64)
        self._nominal_body_mass.setflags(write=False)
        self._nominal_body_inertia.setflags(write=False)

    def _build_observables(self) -> "ShoppingCartObservables":
        return ShoppingCartObservables(self)

    # --- Elements -----------------------------------------------------------------------------
    @property
    def mjcf_model(self) -> mjcf.RootElement:
        """The cart's MJCF root."""
        return self._mjcf_root

    @property
    def root_body(self) -> mjcf.Element:
        """The chassis body; everything else hangs from it."""
        return self._root_body

    @property
    def bodies(self) -> tuple[mjcf.Element, ...]:
        """Every body of the cart (chassis, wheels, casters)."""
        return self._bodies

    @property
    def handle(self) -> mjcf.Element:
        """The handle bar geom (a capsule along the cart's y axis)."""
        return self._handle

    @property
    def handle_site(self) -> mjcf.Element:
        """Site at the handle centre; its y axis is the bar axis."""
        return self._handle_site

    @property
    def cart_frame(self) -> mjcf.Element:
        """Site at the chassis centre (lower-rack height), axes aligned with the cart."""
        return self._cart_frame

    @property
    def wheel_joints(self) -> tuple[mjcf.Element, ...]:
        """The four rolling (axle) hinges: rear left, rear right, front left, front right."""
        return tuple(self._wheel_joints)

    @property
    def wheel_geoms(self) -> tuple[mjcf.Element, ...]:
        """The four wheel geoms, in :attr:`wheel_joints` order; the only geoms meant to touch the floor."""
        return tuple(self._wheel_geoms)

    @property
    def swivel_joints(self) -> tuple[mjcf.Element, ...]:
        """The two caster swivel hinges (vertical axes): front left, front right."""
        return tuple(self._swivel_joints)

    @property
    def sensors(self) -> dict[str, mjcf.Element]:
        """The cart's world-frame sensors: position, orientation, linear_velocity, angular_velocity,
        handle_position."""
        return dict(self._sensors)

    @property
    def mass(self) -> float:
        """Nominal total mass (kg), before any :meth:`set_mass_scale`."""
        return self._mass

    @property
    def nominal_handle_height(self) -> float:
        """Handle bar height above the ground with the cart resting on its wheels (m)."""
        return self._handle_height

    # --- Per-episode variation ----------------------------------------------------------------
    def set_mass_scale(self, physics: mjcf.Physics, scale: float) -> None:
        """Sets every cart body's mass and inertia to ``scale`` times its nominal (build-time) value.

        Like other dm_control variations this writes the compiled model only; MuJoCo's qpos0-derived
        constants (``body_invweight0``, used to scale constraint softness) keep their nominal values.
        """
        scale = _check_finite("mass_scale", scale)
        if scale <= 0.0:
            raise ValueError(f"mass_scale must be positive, got {scale!r}")
        bodies, _ = self._model_ids(physics)
        model = physics.model.ptr
        model.body_mass[bodies] = self._nominal_body_mass * scale
        model.body_inertia[bodies] = self._nominal_body_inertia * scale
        physics.mark_as_dirty()  # what a binding write of the model's masses does (a later read recomputes)

    def set_wheel_damping(self, physics: mjcf.Physics, damping: float) -> None:
        """Sets the damping of the four rolling joints (N m s/rad) in the compiled model."""
        damping = _check_non_negative("wheel_damping", damping)
        _, wheel_dofs = self._model_ids(physics)
        physics.model.ptr.dof_damping[wheel_dofs] = damping
        physics.mark_as_dirty()  # as a binding write of the damping does

    def _model_ids(self, physics: mjcf.Physics) -> tuple[np.ndarray, np.ndarray]:
        """The cart bodies' ids and the rolling joints' dof addresses in ``physics``' model (looked up once per model:
        the per-episode writes above skip ``physics.bind``)."""
        def look_up() -> tuple[np.ndarray, np.ndarray]:
            wheels = physics.bind(self._wheel_joints)
            # One dof per joint, so a joint's dof address is its only entry in the dof arrays.
            if not np.all(np.isin(wheels.type, (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)))):
                raise ValueError("the cart's rolling joints must be one-dof (hinge or slide) joints, "
                                 f"got joint types {wheels.type.tolist()}")
            return np.array(physics.bind(self._bodies).element_id), np.array(wheels.dofadr)

        return cached_for_model(self, "_model_id_cache", physics, look_up)

    # --- Planar state -------------------------------------------------------------------------
    def _yaw(self, physics: mjcf.Physics) -> float:
        """Yaw of the cart frame: the z-y-x Euler yaw, atan2 of the x axis projected on the floor."""
        xmat = np.asarray(physics.bind(self._cart_frame).xmat).reshape(3, 3)
        return float(math.atan2(xmat[1, 0], xmat[0, 0]))

    def cart_pose_2d(self, physics: mjcf.Physics) -> tuple[float, float, float]:
        """Planar pose (x, y, yaw) of the cart frame in the world (m, m, rad in (-pi, pi])."""
        position = physics.bind(self._cart_frame).xpos
        return float(position[0]), float(position[1]), self._yaw(physics)

    def cart_velocity_2d(self, physics: mjcf.Physics) -> tuple[float, float]:
        """Forward speed along the cart's heading (m/s) and world yaw rate (rad/s)."""
        linear = physics.bind(self._sensors["linear_velocity"]).sensordata
        angular = physics.bind(self._sensors["angular_velocity"]).sensordata
        yaw = self._yaw(physics)
        return float(linear[0] * math.cos(yaw) + linear[1] * math.sin(yaw)), float(angular[2])

    def handle_height(self, physics: mjcf.Physics) -> float:
        """Current height of the handle centre above the world origin (m)."""
        return float(physics.bind(self._handle_site).xpos[2])


class ShoppingCartObservables(composer.Observables):
    """World-frame cart state; tasks express it relative to the robot."""

    @composer.observable
    def position(self):
        """Position of the cart frame (3)."""
        return observable.MJCFFeature("sensordata", self._entity.sensors["position"])

    @composer.observable
    def orientation(self):
        """Orientation quaternion (w, x, y, z) of the cart frame (4)."""
        return observable.MJCFFeature("sensordata", self._entity.sensors["orientation"])

    @composer.observable
    def linear_velocity(self):
        """Linear velocity of the cart frame (3)."""
        return observable.MJCFFeature("sensordata", self._entity.sensors["linear_velocity"])

    @composer.observable
    def yaw_rate(self):
        """Angular velocity about the world z axis (1)."""
        angular_velocity = self._entity.sensors["angular_velocity"]
        return observable.Generic(lambda physics: physics.bind(angular_velocity).sensordata[2:3])

    @composer.observable
    def handle_position(self):
        """Position of the handle centre (3)."""
        return observable.MJCFFeature("sensordata", self._entity.sensors["handle_position"])

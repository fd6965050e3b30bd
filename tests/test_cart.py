"""Real-physics tests of the shopping cart prop (pamp.props.cart)."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from dm_control import composer, mjcf
from dm_control.locomotion.arenas import floors

from pamp.physics import CART_BIT, GROUND_BIT, ROBOT_BIT, SIM_TIMESTEP
from pamp.props import ShoppingCart, ShoppingCartObservables
from pamp.props.cart import RACK_Z

SETTLE_STEPS = round(1.0 / SIM_TIMESTEP)
PUSH_FORCE = 3.0  # N, "a few N"
PUSH_STEPS = round(1.0 / SIM_TIMESTEP)


def make_scene(**cart_kwargs) -> tuple[floors.Floor, ShoppingCart, mjcf.Physics]:
    """A floor arena with one free cart placed at the origin, wheels on the ground."""
    arena = floors.Floor(size=(6, 6))
    arena.mjcf_model.option.timestep = SIM_TIMESTEP
    arena.mjcf_model.worldbody.add(
        "camera", name="cart_view", pos=[-1.2, 0.9, 1.0], xyaxes=[-0.6, -0.8, 0.0, 0.35, -0.26, 0.9]
    )
    cart = ShoppingCart(**cart_kwargs)
    arena.add_free_entity(cart)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    cart.set_pose(physics, position=[0.0, 0.0, 0.0], quaternion=[1.0, 0.0, 0.0, 0.0])
    return arena, cart, physics


def settle(physics: mjcf.Physics, steps: int = SETTLE_STEPS) -> None:
    """Steps the simulation with no external load."""
    for _ in range(steps):
        physics.step()


def push(cart: ShoppingCart, physics: mjcf.Physics, force_xyz, steps: int = PUSH_STEPS) -> None:
    """Applies a constant world-frame force at the chassis centre of mass for ``steps`` steps."""
    chassis = physics.bind(cart.root_body)
    for _ in range(steps):
        chassis.xfrc_applied[:3] = force_xyz
        physics.step()
    chassis.xfrc_applied[:] = 0.0


def rear_axle_midpoint(cart: ShoppingCart, physics: mjcf.Physics) -> np.ndarray:
    """World position midway between the two fixed rear wheels."""
    return np.mean([physics.bind(g).xpos for g in cart.wheel_geoms[:2]], axis=0)


def up_axis_z(cart: ShoppingCart, physics: mjcf.Physics) -> float:
    """World z component of the cart's up axis (1 = level)."""
    return float(physics.bind(cart.cart_frame).xmat.reshape(3, 3)[2, 2])


def forward_displacement(damping: float | None = None, mass_scale: float | None = None) -> float:
    """Distance the settled cart rolls in 1 s under the standard +x push."""
    _, cart, physics = make_scene()
    if damping is not None:
        cart.set_wheel_damping(physics, damping)
    if mass_scale is not None:
        cart.set_mass_scale(physics, mass_scale)
    settle(physics)
    start = physics.bind(cart.cart_frame).xpos.copy()
    push(cart, physics, [PUSH_FORCE, 0.0, 0.0])
    return float(physics.bind(cart.cart_frame).xpos[0] - start[0])


def test_compiled_mass_equals_parameter():
    for mass in (3.0, 2.2):
        _, cart, physics = make_scene(mass=mass)
        assert cart.mass == mass
        assert physics.bind(cart.bodies).mass.sum() == pytest.approx(mass, rel=1e-12)


def test_names_and_exposed_elements():
    _, cart, physics = make_scene()
    named = [e for e in cart.mjcf_model.find_all("body") + cart.mjcf_model.find_all("geom")
             + cart.mjcf_model.find_all("joint") + cart.mjcf_model.find_all("site")
             + cart.mjcf_model.find_all("sensor") if e.name]
    assert named and all("/" not in e.name for e in named)
    assert cart.handle.type == "capsule"
    assert len(cart.wheel_joints) == 4 and len(cart.wheel_geoms) == 4 and len(cart.swivel_joints) == 2
    assert all(j.type == "hinge" for j in cart.wheel_joints + cart.swivel_joints)
    assert cart.cart_frame.parent is cart.root_body
    # The handle site sits on the bar's centre and its y axis is the bar axis.
    physics.forward()
    bar = np.subtract(cart.handle.fromto[3:], cart.handle.fromto[:3])
    site_y = physics.bind(cart.handle_site).xmat.reshape(3, 3)[:, 1]
    assert abs(np.dot(site_y, bar / np.linalg.norm(bar))) == pytest.approx(1.0)
    np.testing.assert_allclose(
        physics.bind(cart.handle_site).xpos, physics.bind(cart.handle).xpos, atol=1e-9
    )
    # The rear wheels turn about their axle only; the casters swivel about the vertical.
    rear_axes = [physics.bind(j).xaxis for j in cart.wheel_joints[:2]]
    np.testing.assert_allclose(np.abs(rear_axes), [[0, 1, 0]] * 2, atol=1e-9)
    swivel_axes = [physics.bind(j).xaxis for j in cart.swivel_joints]
    np.testing.assert_allclose(np.abs(swivel_axes), [[0, 0, 1]] * 2, atol=1e-9)


def test_settles_level_on_its_four_wheels_only():
    _, cart, physics = make_scene()
    settle(physics)
    wheel_ids = set(physics.bind(cart.wheel_geoms).element_id)
    cart_ids = {physics.bind(g).element_id for g in cart.mjcf_model.find_all("geom")}
    touching = set()
    for contact in physics.data.contact:
        pair = {contact.geom1, contact.geom2}
        cart_geoms = pair & cart_ids
        assert cart_geoms, "only the cart is in the scene, every contact must involve it"
        assert cart_geoms <= wheel_ids, "a cart geom other than a wheel touches something"
        assert len(cart_geoms) == 1, "two cart geoms collide with each other"
        touching |= cart_geoms
    assert touching == wheel_ids
    assert up_axis_z(cart, physics) > 0.9999
    # Placed with the root at z = 0 the wheels just touch: it sinks by contact penetration only.
    assert abs(physics.bind(cart.root_body).xpos[2]) < 2e-3
    assert cart.handle_height(physics) == pytest.approx(cart.nominal_handle_height, abs=2e-3)
    x, y, yaw = cart.cart_pose_2d(physics)
    assert math.hypot(x, y) < 2e-3 and abs(yaw) < 1e-3


def test_collision_filter_spares_cart_internals_but_not_the_gripper():
    arena = floors.Floor(size=(6, 6))
    # Finger-like pads pressing on the bar: one with Menagerie's default contact bits
    # (contype = conaffinity = 1), and two with the project's robot bit, whether or not the robot
    # lists the cart among the things it collides with.
    finger_bits = {
        "menagerie_finger": dict(),
        "robot_bit_finger": dict(contype=ROBOT_BIT, conaffinity=GROUND_BIT | CART_BIT),
        "robot_bit_ground_only_finger": dict(contype=ROBOT_BIT, conaffinity=GROUND_BIT),
    }
    cart = ShoppingCart()
    handle_z = cart.nominal_handle_height
    for (name, bits), y in zip(finger_bits.items(), (-0.05, 0.0, 0.05)):
        pad = arena.mjcf_model.worldbody.add("body", name=name, mocap=True, pos=[-0.29, y, handle_z + 0.012])
        pad.add("geom", name=name, type="box", size=[0.02, 0.01, 0.003], **bits)
    arena.add_free_entity(cart)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.forward()
    handle_id = physics.bind(cart.handle).element_id
    touching_handle = {
        physics.model.id2name(c.geom1 if c.geom2 == handle_id else c.geom2, "geom")
        for c in physics.data.contact
        if handle_id in (c.geom1, c.geom2)
    }
    assert touching_handle == set(finger_bits)

    # No pair of cart geoms passes MuJoCo's contype/conaffinity test, whatever their distance.
    ids = [physics.bind(g).element_id for g in cart.mjcf_model.find_all("geom")]
    contype, conaffinity = physics.model.geom_contype[ids], physics.model.geom_conaffinity[ids]
    assert not np.any((contype[:, None] & conaffinity[None, :]) | (contype[None, :] & conaffinity[:, None]))
    floor = physics.bind(arena.ground_geoms[0])
    assert np.all((contype & floor.conaffinity) | (floor.contype & conaffinity))


def test_rolls_forward_and_resists_sideways_sliding():
    _, cart, physics = make_scene()
    settle(physics)
    start = physics.bind(cart.cart_frame).xpos.copy()
    push(cart, physics, [PUSH_FORCE, 0.0, 0.0])
    moved = physics.bind(cart.cart_frame).xpos - start
    forward = moved[0]
    assert forward > 0.1, f"cart rolled only {forward:.3f} m under {PUSH_FORCE} N for 1 s"
    assert abs(moved[1]) < 0.01 * forward
    assert up_axis_z(cart, physics) > 0.999
    assert cart.cart_velocity_2d(physics)[0] > 0.1

    _, cart, physics = make_scene()
    settle(physics)
    start_frame = physics.bind(cart.cart_frame).xpos.copy()
    start_axle = rear_axle_midpoint(cart, physics)
    push(cart, physics, [0.0, PUSH_FORCE, 0.0])
    # The fixed rear wheels do not slide sideways; the casters let the front swing, so the cart
    # yaws about its rear axle, and even its centre travels clearly less than when pushed forward.
    axle_sideways = rear_axle_midpoint(cart, physics)[1] - start_axle[1]
    frame_sideways = physics.bind(cart.cart_frame).xpos[1] - start_frame[1]
    assert abs(axle_sideways) < 0.1 * forward
    assert abs(frame_sideways) < 0.7 * forward
    assert up_axis_z(cart, physics) > 0.999


def test_casters_trail_into_the_direction_of_travel():
    _, cart, physics = make_scene()
    physics.bind(cart.swivel_joints).qpos = [1.2, -1.2]
    settle(physics, steps=SETTLE_STEPS // 4)
    push(cart, physics, [PUSH_FORCE, 0.0, 0.0], steps=2 * PUSH_STEPS)
    swivel = np.asarray(physics.bind(cart.swivel_joints).qpos)
    assert np.all(np.abs(np.arctan2(np.sin(swivel), np.cos(swivel))) < 0.1), swivel


def test_wheel_damping_slows_rolling():
    _, cart, physics = make_scene(wheel_damping=0.0123)
    np.testing.assert_array_equal(physics.bind(cart.wheel_joints).damping, 0.0123)
    cart.set_wheel_damping(physics, 0.02)  # in the compiled model, the other joints untouched
    np.testing.assert_array_equal(physics.bind(cart.wheel_joints).damping, 0.02)
    assert np.count_nonzero(physics.model.dof_damping == 0.02) == len(cart.wheel_joints)
    distances = [forward_displacement(damping) for damping in (0.0, 0.005, 0.02)]
    assert distances[0] > distances[1] > distances[2] > 0.0
    assert distances[0] > 1.5 * distances[2]


def test_set_mass_scale_rescales_compiled_masses_in_place():
    _, cart, physics = make_scene()
    bound = physics.bind(cart.bodies)
    mass0, inertia0 = np.array(bound.mass), np.array(bound.inertia)
    model_ptr = physics.model.ptr
    cart.set_mass_scale(physics, 1.0)
    np.testing.assert_allclose(physics.bind(cart.bodies).mass, mass0, rtol=1e-12)
    np.testing.assert_allclose(physics.bind(cart.bodies).inertia, inertia0, rtol=1e-12)
    # Scales apply to the nominal values, not to the current ones: 1.5 then 0.5 gives 0.5.
    for scale in (1.5, 0.5):
        cart.set_mass_scale(physics, scale)
        assert physics.model.ptr is model_ptr
        np.testing.assert_allclose(physics.bind(cart.bodies).mass, scale * mass0, rtol=1e-12)
        np.testing.assert_allclose(physics.bind(cart.bodies).inertia, scale * inertia0, rtol=1e-12)
        assert physics.bind(cart.bodies).mass.sum() == pytest.approx(scale * cart.mass, rel=1e-12)
    # And it matters dynamically: a heavier cart rolls less under the same push.
    assert forward_displacement(mass_scale=1.5) < forward_displacement(mass_scale=0.5)


@pytest.mark.parametrize("bodies_before", [0, 2])
def test_pose_and_velocity_writes_match_composers_entity_methods(bodies_before):
    """The cached free-joint writes give composer.Entity's qpos, qvel and dirty flag, wherever the joint sits."""
    scenes = []
    for _ in range(2):
        arena = floors.Floor(size=(6, 6))
        for k in range(bodies_before):  # free bodies ahead of the cart move its joint's addresses
            arena.mjcf_model.worldbody.add("body", name=f"box{k}").add("freejoint")
            arena.mjcf_model.find("body", f"box{k}").add("geom", type="box", size=[0.1, 0.1, 0.1])
        cart = ShoppingCart()
        arena.add_free_entity(cart)
        scenes.append((cart, mjcf.Physics.from_mjcf_model(arena.mjcf_model)))
    (cart, physics), (reference_cart, reference) = scenes
    quaternion = np.array([0.9, 0.1, -0.2, 0.3])  # not unit: both normalize it
    writes = (("set_pose", {"position": np.array([0.4, -0.3, 0.05]), "quaternion": quaternion}),
              ("set_pose", {"quaternion": quaternion[::-1]}),  # orientation only: the position stays
              ("set_pose", {"position": [0.4, -0.3, 0.05]}),
              ("set_velocity", {"velocity": np.array([0.2, 0.1, 0.0])}),
              ("set_velocity", {"angular_velocity": np.array([0.0, 0.0, 0.7])}),
              ("set_pose", {}), ("set_velocity", {}))  # nothing to write: composer leaves the physics clean
    for target, entity, own in ((physics, cart, True), (reference, reference_cart, False)):
        for method, arguments in writes:
            target.forward()
            getattr(ShoppingCart if own else composer.Entity, method)(entity, target, **arguments)
            assert target.is_dirty == bool(arguments), (own, method, arguments)
    np.testing.assert_array_equal(physics.data.qpos, reference.data.qpos)
    np.testing.assert_array_equal(physics.data.qvel, reference.data.qvel)
    np.testing.assert_array_equal(np.asarray(cart.get_pose(physics)[0]), [0.4, -0.3, 0.05])


def test_pose_writes_follow_a_recompiled_model():
    """The addresses are looked up again for a new model: a body inserted ahead of the cart moves its joint."""
    arena, cart, physics = make_scene()
    cart.set_pose(physics, position=np.array([0.5, 0.0, 0.0]))
    box = arena.mjcf_model.worldbody.insert("body", 0, name="box")
    box.add("freejoint")
    box.add("geom", type="box", size=[0.1, 0.1, 0.1])
    recompiled = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    cart.set_pose(recompiled, position=np.array([-0.5, 1.0, 0.0]))
    np.testing.assert_array_equal(recompiled.bind(mjcf.get_frame_freejoint(cart.mjcf_model)).qpos[:3], [-0.5, 1.0, 0.0])
    np.testing.assert_array_equal(recompiled.bind(box.freejoint).qpos[:3], [0.0, 0.0, 0.0])


def test_mass_and_damping_writes_follow_a_recompiled_model():
    """The body ids and dof addresses are looked up again for a new model (a body inserted ahead of the cart)."""
    arena, cart, physics = make_scene()
    cart.set_mass_scale(physics, 1.2)
    cart.set_wheel_damping(physics, 0.03)
    box = arena.mjcf_model.worldbody.insert("body", 0, name="box")
    box.add("freejoint")
    box.add("geom", type="box", size=[0.1, 0.1, 0.1], mass=1.0)
    recompiled = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    box_inertia = np.array(recompiled.bind(box).inertia)
    recompiled.forward()
    cart.set_mass_scale(recompiled, 2.0)
    assert recompiled.is_dirty
    recompiled.forward()
    cart.set_wheel_damping(recompiled, 0.05)
    assert recompiled.is_dirty
    assert recompiled.bind(cart.bodies).mass.sum() == pytest.approx(2.0 * cart.mass, rel=1e-12)
    np.testing.assert_array_equal(recompiled.bind(box).inertia, box_inertia)
    assert float(recompiled.bind(box).mass) == 1.0
    np.testing.assert_array_equal(recompiled.bind(cart.wheel_joints).damping, 0.05)
    assert np.count_nonzero(recompiled.model.dof_damping == 0.05) == len(cart.wheel_joints)


def test_pose_of_an_entity_without_a_free_joint_moves_its_attachment_frame():
    arena = floors.Floor(size=(6, 6))
    cart = ShoppingCart()
    arena.attach(cart)  # welded to the world: no free joint
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    cart.set_pose(physics, position=np.array([1.0, 2.0, 0.0]), quaternion=np.array([0.0, 0.0, 0.0, 2.0]))
    frame = physics.bind(mjcf.get_attachment_frame(cart.mjcf_model))
    np.testing.assert_array_equal(frame.pos, [1.0, 2.0, 0.0])
    np.testing.assert_array_equal(frame.quat, [0.0, 0.0, 0.0, 1.0])
    assert physics.model.nq == len(cart.wheel_joints) + len(cart.swivel_joints)


def test_bad_values_raise_naming_the_field():
    _, cart, physics = make_scene()
    with pytest.raises(ValueError, match="mass_scale"):
        cart.set_mass_scale(physics, -0.5)
    with pytest.raises(ValueError, match="mass_scale"):
        cart.set_mass_scale(physics, 0.0)
    with pytest.raises(ValueError, match="wheel_damping"):
        cart.set_wheel_damping(physics, -1e-3)
    with pytest.raises(ValueError, match="wheel_damping"):
        cart.set_wheel_damping(physics, float("nan"))
    with pytest.raises(ValueError, match="mass"):
        ShoppingCart(mass=-3.0)
    with pytest.raises(ValueError, match="wheel_damping"):
        ShoppingCart(wheel_damping=-0.01)
    with pytest.raises(ValueError, match="handle_height"):
        ShoppingCart(handle_height=0.3)
    with pytest.raises(ValueError, match="name"):
        ShoppingCart(name="cart/one")


def test_planar_helpers_and_observables_follow_the_pose():
    _, cart, physics = make_scene(handle_height=0.6)
    yaw = 0.7
    cart.set_pose(physics, position=[1.0, -2.0, 0.0], quaternion=[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    cart.set_velocity(physics, velocity=0.4 * heading, angular_velocity=[0.0, 0.0, 0.3])
    physics.forward()
    x, y, measured_yaw = cart.cart_pose_2d(physics)
    assert (x, y, measured_yaw) == pytest.approx((1.0, -2.0, yaw), abs=1e-9)
    v_forward, yaw_rate = cart.cart_velocity_2d(physics)
    assert v_forward == pytest.approx(0.4, abs=1e-9)
    assert yaw_rate == pytest.approx(0.3, abs=1e-9)
    assert cart.handle_height(physics) == pytest.approx(0.6, abs=1e-9)

    observables = cart.observables
    assert isinstance(observables, ShoppingCartObservables)
    np.testing.assert_allclose(observables.position(physics), [1.0, -2.0, RACK_Z], atol=1e-9)
    np.testing.assert_allclose(
        np.abs(observables.orientation(physics)), np.abs([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]), atol=1e-9
    )
    np.testing.assert_allclose(observables.linear_velocity(physics), 0.4 * heading, atol=1e-9)
    np.testing.assert_allclose(observables.yaw_rate(physics), [0.3], atol=1e-9)
    handle_world = physics.bind(cart.handle_site).xpos
    np.testing.assert_allclose(observables.handle_position(physics), handle_world, atol=1e-12)
    # The handle is behind the cart centre along the heading.
    assert np.dot(handle_world[:2] - [1.0, -2.0], heading[:2]) < -0.2


def test_handle_height_reveals_a_tipped_cart():
    _, cart, physics = make_scene()
    settle(physics, steps=SETTLE_STEPS // 4)
    upright = cart.handle_height(physics)
    # Lying on its side (rolled 90 degrees about its forward axis) the handle drops to bar level.
    cart.set_pose(physics, position=[0.0, 0.0, 0.2], quaternion=[math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0])
    settle(physics, steps=SETTLE_STEPS // 2)
    assert cart.handle_height(physics) < upright - 0.2


def test_render_shows_handle_and_wheels():
    _, cart, physics = make_scene()
    settle(physics, steps=SETTLE_STEPS // 4)
    try:
        segmentation = physics.render(240, 240, camera_id="cart_view", segmentation=True)
    except Exception as err:  # no OpenGL context on this machine
        pytest.skip(f"rendering unavailable ({type(err).__name__}: {err})")
    visible_geoms = set(np.unique(segmentation[..., 0]))
    assert physics.bind(cart.handle).element_id in visible_geoms
    assert len(visible_geoms & set(physics.bind(cart.wheel_geoms).element_id)) >= 3

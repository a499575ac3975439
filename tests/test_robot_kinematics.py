"""aegis_gym.envs.robot on small MuJoCo arms: twist maps by finite differences, link geometry, grasps, errors."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from aegis_gym.envs.robot import ArmKinematics, body_points, geom_points, held_object

AXES = ["0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1"]


def seven_dof_arm() -> tuple[mujoco.MjModel, mujoco.MjData]:
    """A 7-joint chain with alternating axes (a redundant arm, like the Panda) and an EE site."""
    xml, close = "<mujoco><option timestep='0.002'/><worldbody>", ""
    for index, axis in enumerate(AXES, start=1):
        xml += (f"<body name='link{index}' pos='0 0 {0.0 if index == 1 else 0.12}'>"
                f"<joint name='joint{index}' type='hinge' axis='{axis}' damping='1'/>"
                f"<geom type='capsule' fromto='0 0 0 0 0 0.12' size='0.03' mass='1'/>")
        close += "</body>"
    xml += "<site name='ee' pos='0 0 0.15'/>" + close + "</worldbody></mujoco>"
    model = mujoco.MjModel.from_xml_string(xml)
    return model, mujoco.MjData(model)


JOINTS = [f"joint{i}" for i in range(1, 8)]
LINKS = ["link4", "link5", "link6"]


def _pose(model, data, body):
    return np.array(data.xpos[body]), np.array(data.xmat[body]).reshape(3, 3)


@pytest.mark.parametrize("seed", range(5))
def test_link_twists_from_the_ee_twist_match_finite_differences(seed):
    model, data = seven_dof_arm()
    rng = np.random.default_rng(seed)
    data.qpos[:] = rng.uniform(-1.2, 1.2, 7)
    mujoco.mj_forward(model, data)
    arm = ArmKinematics(model, data, "ee", JOINTS, LINKS)
    at_rest = arm.compute()
    assert np.all(at_rest.drift == 0.0) and np.all(at_rest.ee_twist == 0.0)
    # the pseudo-inverse: the EE twist J J⁺ ξ = ξ, the link twists T_L ξ, and a null-space motion on top
    ee_twist = rng.normal(size=6)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacSite(model, data, jacp, jacr, model.site("ee").id)
    jacobian = np.vstack([jacp, jacr])
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, mass, data.qM)
    inverse_mass_jt = np.linalg.solve(mass, jacobian.T)
    pseudo_inverse = inverse_mass_jt @ np.linalg.inv(jacobian @ inverse_mass_jt)
    null_motion = (np.eye(7) - pseudo_inverse @ jacobian) @ rng.normal(size=7)
    joint_velocity = pseudo_inverse @ ee_twist + null_motion
    scale = 1.0 / np.linalg.norm(joint_velocity)  # moderate joint speeds near singular poses: linear in the twist
    ee_twist, joint_velocity = scale * ee_twist, scale * joint_velocity
    data.qvel[:] = joint_velocity
    mujoco.mj_forward(model, data)
    kinematics = arm.compute()
    np.testing.assert_allclose(kinematics.ee_twist, ee_twist, atol=1e-9)
    dt = 1e-6
    before = [_pose(model, data, model.body(link).id) for link in LINKS]
    data.qpos[:] += dt * joint_velocity
    mujoco.mj_kinematics(model, data)
    for index, link in enumerate(LINKS):
        (p0, r0), (p1, r1) = before[index], _pose(model, data, model.body(link).id)
        linear = (p1 - p0) / dt
        skew = (r1 @ r0.T - np.eye(3)) / dt
        angular = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
        measured = np.concatenate([linear, angular])
        predicted = kinematics.twist_maps[index] @ ee_twist + kinematics.drift[index]
        scale = 1e-4 * (1.0 + np.abs(measured).max())  # first-order finite differences
        np.testing.assert_allclose(predicted, measured, atol=scale)
        # the map alone is the link's motion driven by the EE twist; the drift is the null-space rest
        np.testing.assert_allclose(kinematics.twist_maps[index] @ ee_twist, measured - kinematics.drift[index], atol=scale)
    np.testing.assert_allclose(kinematics.positions, [p for p, _ in before], atol=1e-12)


def test_a_singular_configuration_gives_finite_maps():
    model, data = seven_dof_arm()
    data.qpos[:] = 0.0  # stretched straight up: rank-deficient Jacobian
    mujoco.mj_forward(model, data)
    kinematics = ArmKinematics(model, data, "ee", JOINTS, LINKS).compute()
    assert np.all(np.isfinite(kinematics.twist_maps)) and np.all(np.isfinite(kinematics.drift))


@pytest.mark.parametrize("at_limit", [False, True])
def test_a_subset_of_links_gets_exactly_its_rows_of_the_full_computation(at_limit):
    model, data = seven_dof_arm()
    model.jnt_limited[3], model.jnt_range[3] = True, (-0.5, 0.5)
    rng = np.random.default_rng(3)
    data.qpos[:], data.qvel[:] = rng.uniform(-0.4, 0.4, 7), rng.normal(size=7)
    if at_limit:  # joint 4 locked: its column leaves every map
        data.qpos[3] = 0.5
    mujoco.mj_forward(model, data)
    full = ArmKinematics(model, data, "ee", JOINTS, LINKS).compute()
    for subset in (["link5"], ["link4", "link6"]):
        part = ArmKinematics(model, data, "ee", JOINTS, subset).compute()
        rows = [LINKS.index(link) for link in subset]
        assert part.names == tuple(subset)
        for field in ("positions", "rotations", "twist_maps", "drift"):
            np.testing.assert_array_equal(getattr(part, field), getattr(full, field)[rows])  # bit for bit
        np.testing.assert_array_equal(part.ee_twist, full.ee_twist)


def test_each_computation_returns_fresh_arrays():
    model, data = seven_dof_arm()
    arm = ArmKinematics(model, data, "ee", JOINTS, LINKS)
    data.qpos[:], data.qvel[:] = np.linspace(0.1, 0.7, 7), 0.3
    mujoco.mj_forward(model, data)
    first = arm.compute()
    kept = {field: np.array(getattr(first, field)) for field in ("positions", "rotations", "twist_maps", "drift")}
    positions, _ = arm.poses()
    data.qpos[:] += 0.2
    mujoco.mj_forward(model, data)
    second = arm.compute()
    assert not np.array_equal(second.twist_maps, kept["twist_maps"])
    for field, value in kept.items():
        np.testing.assert_array_equal(getattr(first, field), value)  # the buffers reused inside stay inside
    np.testing.assert_array_equal(positions, kept["positions"])


def test_missing_links_joints_or_site_name_what_the_robot_has():
    model, data = seven_dof_arm()
    with pytest.raises(ValueError, match=r"the robot has no body 'robot0_link5'; its bodies are \['world', 'link1'"):
        ArmKinematics(model, data, "ee", JOINTS, ["robot0_link5"])
    with pytest.raises(ValueError, match=r"the robot has no joint 'j9'"):
        ArmKinematics(model, data, "ee", ["j9"], LINKS)
    with pytest.raises(ValueError, match=r"the robot has no site 'grip'; its sites are \['ee'\]"):
        ArmKinematics(model, data, "grip", JOINTS, LINKS)


def test_geom_and_body_points_bound_the_shapes():
    model, data = seven_dof_arm()
    capsule = geom_points(model, 0)  # link1's capsule from 0 to 0.12 along z, radius 0.03
    assert capsule[:, 2].min() == pytest.approx(-0.03) and capsule[:, 2].max() == pytest.approx(0.15)
    assert np.abs(capsule[:, :2]).max() == pytest.approx(0.03)
    data.qpos[:] = np.linspace(0.2, 1.0, 7)
    mujoco.mj_forward(model, data)
    body = model.body("link3").id
    local, world = body_points(model, None, body), body_points(model, data, body)
    position, rotation = _pose(model, data, body)
    np.testing.assert_allclose(world, local @ rotation.T + position, atol=1e-12)
    subtree = body_points(model, data, model.body("link6").id, subtree=True)
    assert len(subtree) == 2 * len(local)  # link6 and link7, one capsule each
    with pytest.raises(ValueError, match="subtree=True needs data"):
        body_points(model, None, body, subtree=True)


def test_held_object_needs_both_fingers():
    left = np.array([True, False, False, False, False])
    right = np.array([False, True, False, False, False])
    owner = np.array([-1, -1, 0, 1, 1])
    assert held_object(np.zeros((0, 2)), left, right, owner) == -1
    assert held_object(np.array([[0, 2], [4, 1]]), left, right, owner) == -1  # different objects per finger
    assert held_object(np.array([[0, 3], [4, 1], [1, 2]]), left, right, owner) == 1
    assert held_object(np.array([[2, 0], [1, 2], [0, 3], [3, 1], [4, 1]]), left, right, owner) == 1  # most contacts


def arm_among_other_dofs() -> tuple[mujoco.MjModel, mujoco.MjData]:
    """:func:`seven_dof_arm` after a free box (dofs 0-5) and with two finger slides under its last link: the arm's
    dofs are a block in the middle, and its inertia entries are a part of the sparse ``qM``."""
    model = mujoco.MjModel.from_xml_string(_arm_xml_with_box_and_fingers())
    return model, mujoco.MjData(model)


def _arm_xml_with_box_and_fingers() -> str:
    xml = ("<mujoco><worldbody><body name='box' pos='1 0 0.1'><freejoint/><geom type='box' size='0.05 0.05 0.05'/>"
           "</body>")
    close = ""
    for index, axis in enumerate(AXES, start=1):
        xml += (f"<body name='link{index}' pos='0 0 {0.0 if index == 1 else 0.12}'>"
                f"<joint name='joint{index}' type='hinge' axis='{axis}' damping='1'/>"
                f"<geom type='capsule' fromto='0 0 0 0 0 0.12' size='0.03' mass='1'/>")
        close += "</body>"
    fingers = "".join(f"<body name='finger{side}' pos='0 {0.02 * sign} 0.14'><joint name='slide{side}' type='slide' "
                      f"axis='0 1 0'/><geom type='box' size='0.01 0.01 0.02' mass='0.1'/></body>"
                      for side, sign in (("l", 1), ("r", -1)))
    return xml + "<site name='ee' pos='0 0 0.15'/>" + fingers + close + "</worldbody></mujoco>"


def test_the_compiled_maps_equal_the_dense_numpy_maths_on_mujocos_jacobians_and_inertia():
    model, data = arm_among_other_dofs()
    rng = np.random.default_rng(7)
    arm = ArmKinematics(model, data, "ee", JOINTS, LINKS)
    dofs = arm.dofs
    assert dofs.min() == 6 and model.nv == 15  # the box's six dofs first, the fingers' two after the arm's
    for _ in range(5):
        data.qpos[7:14], data.qvel[:] = rng.uniform(-1.2, 1.2, 7), rng.normal(size=model.nv)
        mujoco.mj_forward(model, data)
        kinematics = arm.compute()
        jacobians = []
        for body in [None] + [model.body(link).id for link in LINKS]:
            jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
            if body is None:
                mujoco.mj_jacSite(model, data, jacp, jacr, model.site("ee").id)
            else:
                mujoco.mj_jacBody(model, data, jacp, jacr, body)
            jacobians.append(np.vstack([jacp, jacr])[:, dofs])
        mass = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, mass, data.qM)
        inverse_mass_jt = np.linalg.solve(mass[np.ix_(dofs, dofs)], jacobians[0].T)
        values, vectors = np.linalg.eigh(jacobians[0] @ inverse_mass_jt)
        kept = values > 1e-10 * values[-1]
        pseudo_inverse = (vectors[:, kept] / values[kept]) @ vectors[:, kept].T
        ee_twist = jacobians[0] @ data.qvel[dofs]
        np.testing.assert_allclose(kinematics.ee_twist, ee_twist, rtol=0, atol=1e-13)
        for index, jacobian in enumerate(jacobians[1:]):
            twist_map = jacobian @ inverse_mass_jt @ pseudo_inverse
            scale = 1e-10 * (1.0 + np.abs(twist_map).max())  # rounding, amplified by the pose's conditioning
            np.testing.assert_allclose(kinematics.twist_maps[index], twist_map, rtol=0, atol=scale)
            np.testing.assert_allclose(kinematics.drift[index], jacobian @ data.qvel[dofs] - twist_map @ ee_twist,
                                       rtol=0, atol=scale * (1.0 + np.abs(ee_twist).max()))

"""The built-in robots: kinematics, ranges, actuation, the real-Allegro FK check, and user MJCF robots."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dp3_toolkit import collect
from dp3_toolkit.collect.errors import RobotModelError, UnknownRobotError
from dp3_toolkit.collect.sim.robots import allegro, get_robot, gripper, list_robots, panda, robot_from_mjcf


def test_registry_lists_builtin_robots():
    assert {"gripper", "allegro"} <= set(list_robots())
    with pytest.raises(UnknownRobotError, match="unknown robot 'ur5'.*allegro.*gripper"):
        get_robot("ur5")


@pytest.mark.parametrize(("name", "nq", "nu"), [("gripper", 9, 8), ("allegro", 23, 23)])
def test_dof_and_actuators(name, nq, nu):
    m = get_robot(name).spec().compile()
    assert (m.nq, m.nu) == (nq, nu)
    assert m.nmesh == 0  # mesh-free: primitives only


def test_panda_ranges_and_home_flange_pose():
    robot = get_robot("gripper")
    m = robot.spec().compile()
    d = mujoco.MjData(m)
    for j, (lo, hi) in zip(panda.ARM_JOINTS, panda.JOINT_RANGES):
        np.testing.assert_allclose(m.joint(j).range, [lo, hi])
    for j, q in zip(panda.ARM_JOINTS, panda.HOME):
        d.joint(j).qpos = q
    mujoco.mj_kinematics(m, d)
    # Franka "ready" pose: flange 0.5545 m ahead of the base at 0.6245 m, pointing straight down.
    np.testing.assert_allclose(d.site("flange").xpos, [0.5545, 0.0, 0.6245], atol=1e-4)
    np.testing.assert_allclose(d.site("tcp").xmat.reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(d.site("tcp").xpos[2], 0.6245 - gripper.TCP_OFFSET, atol=1e-4)


def test_gripper_opening_is_commanded_in_metres():
    robot = get_robot("gripper")
    m = robot.spec().compile()
    d = mujoco.MjData(m)
    np.testing.assert_allclose(m.actuator("gripper").ctrlrange, [0.0, 0.08])
    for target in (0.08, 0.03, 0.0):
        d.ctrl[m.actuator("gripper").id] = target
        for _ in range(500):
            mujoco.mj_step(m, d)
        opening = d.joint("finger_joint1").qpos[0] + d.joint("finger_joint2").qpos[0]
        assert opening == pytest.approx(target, abs=2e-3)


def test_allegro_ranges_and_tip_sites():
    m = mujoco.MjModel.from_xml_string(allegro.hand_xml())
    assert m.nq == 16 and m.nu == 16 and m.nmesh == 0
    for j, (lo, hi) in zip(allegro.JOINTS, allegro.JOINT_RANGES):
        np.testing.assert_allclose(m.joint(j).range, [lo, hi])
    assert sum(m.body_mass) == pytest.approx(0.6444, abs=1e-3)
    # one tip site per finger, each on the last body of its own finger chain, beyond that body's origin
    bodies = [int(m.site_bodyid[m.site(s).id]) for s in allegro.TIP_SITES]
    assert len(set(bodies)) == len(allegro.TIP_SITES) == 4
    for s, b in zip(allegro.TIP_SITES, bodies):
        assert not any(m.body_parentid[c] == b for c in range(m.nbody)), f"{s} is not on a finger's last body"
        assert m.site(s).pos[2] > 0.03


def test_allegro_fingertip_fk_matches_real_model(shared):
    """Our mesh-free hand's fingertips agree with the real Allegro MJCF within 1 mm over 200 random poses."""
    real_path = shared / "models" / "wonik_allegro" / "right_hand.xml"
    if not real_path.is_file():
        pytest.skip("real Allegro model not present")
    ours = mujoco.MjModel.from_xml_string(allegro.hand_xml())
    real = mujoco.MjModel.from_xml_path(str(real_path))
    od, rd = mujoco.MjData(ours), mujoco.MjData(real)
    offsets = {f: _vendor_tip_extent(real, rd, f) for f in ("ff", "mf", "rf", "th")}
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(allegro.JOINT_RANGES[:, 0], allegro.JOINT_RANGES[:, 1])
        for j, v in zip(allegro.JOINTS, q):
            od.joint(j).qpos = v
            rd.joint(j).qpos = v
        mujoco.mj_kinematics(ours, od)
        mujoco.mj_kinematics(real, rd)
        r_palm = rd.body("palm").xmat.reshape(3, 3)
        for f, off in offsets.items():
            tip = rd.body(f"{f}_tip")
            real_tip = r_palm.T @ (tip.xpos + tip.xmat.reshape(3, 3) @ [0, 0, off] - rd.body("palm").xpos)
            our_tip = od.site(f"{f}_tip").xpos - od.body("palm").xpos
            worst = max(worst, float(np.linalg.norm(real_tip - our_tip)))
    assert worst < 1e-3


def _vendor_tip_extent(model: mujoco.MjModel, data: mujoco.MjData, finger: str) -> float:
    """The vendor model has no tip sites: its fingertip is where the *_tip body's visual mesh ends along the body's
    z axis (the finger's length direction), read from the mesh vertices themselves."""
    mujoco.mj_forward(model, data)
    body = model.body(f"{finger}_tip").id
    r_body, p_body = data.xmat[body].reshape(3, 3), data.xpos[body]
    best = 0.0
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body or model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mesh = model.geom_dataid[g]
        v = model.mesh_vert[model.mesh_vertadr[mesh]: model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
        in_body = (v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g] - p_body) @ r_body
        best = max(best, float(in_body[:, 2].max()))
    assert best > 0.02, f"no tip mesh found on {finger}_tip"
    return best


def test_ik_model_has_only_arm_joints():
    for name in ("gripper", "allegro"):
        m = get_robot(name).ik_spec().compile()
        assert m.nq == 7 and m.nu == 0


def _write_user_robot(tmp_path):
    path = tmp_path / "my_robot.xml"
    path.write_text(panda.arm_xml("my_arm", gripper.gripper_parts()).replace('name="tcp"', 'name="tool_centre"'))
    return path


def test_user_mjcf_robot_with_role_mapping(tmp_path):
    path = _write_user_robot(tmp_path)
    robot = robot_from_mjcf(
        "my_robot",
        path,
        kind="gripper",
        arm_joints=panda.ARM_JOINTS,
        arm_actuators=panda.ARM_ACTUATORS,
        tcp_site="tool_centre",
        tool_joints=gripper.FINGER_JOINTS,
        tool_actuators=gripper.ACTUATORS,
        tool_names=("gripper_opening",),
        tool_state=[[1.0, 1.0]],
        arm_home=panda.HOME,
        tool_home=[0.08],
    )
    task = collect.make_task("lift", robot, collect.TaskConfig(render=False))
    obs, _ = task.reset(seed=0)
    assert obs["agent_pos"].shape == (7,)
    expert = task.make_expert()
    expert.reset()
    info = {}
    while not expert.done:
        *_, term, trunc, info = task.step(expert.act())
        if term or trunc:
            break
    assert info["success"]


def test_user_mjcf_robot_with_wrong_role_is_refused(tmp_path):
    path = _write_user_robot(tmp_path)
    with pytest.raises(RobotModelError, match="no site named 'tcp'"):
        robot_from_mjcf(
            "bad",
            path,
            kind="gripper",
            arm_joints=panda.ARM_JOINTS,
            arm_actuators=panda.ARM_ACTUATORS,
            tcp_site="tcp",
            tool_joints=gripper.FINGER_JOINTS,
            tool_actuators=gripper.ACTUATORS,
            tool_state=[[1.0, 1.0]],
            tool_names=("gripper_opening",),
            arm_home=panda.HOME,
            tool_home=[0.08],
        )
    with pytest.raises(RobotModelError, match="does not exist"):
        robot_from_mjcf(
            "missing", tmp_path / "nope.xml", kind="gripper", arm_joints=(), arm_actuators=(), tcp_site="t",
            tool_joints=(), tool_actuators=(), arm_home=(), tool_home=(),
        )

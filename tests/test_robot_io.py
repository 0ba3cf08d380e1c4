"""The robot interface: the MuJoCo workcell behind it moves exactly as a task step does, the safety layer clamps,
rate-limits, clips and stops (watchdog within one period, operator stop latched), the SDK conventions convert
against hand-computed values, and the real SDKs' connection failures become one clear error."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from dp3_toolkit.collect.connect import open_robot
from dp3_toolkit.collect.hardware.robot_io import RobotIOError, SafeRobot, SafetyLimits
from dp3_toolkit.collect.sim import SimRobot
from dp3_toolkit.collect.hardware.robot_io.convert import (
    XARM_GRIPPER_PULSES_PER_M,
    from_ur,
    from_xarm_aa,
    from_xarm_rpy,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    to_ur,
    to_xarm_aa,
)
from dp3_toolkit.collect.hardware.robot_io.safety import RobotStopped
from dp3_toolkit.collect.rotations import rotvec_to_matrix
from dp3_toolkit.collect.sim.tasks import TaskConfig, make_task


def test_sim_robot_moves_as_the_task_steps():
    """Driving the interface with the expert's targets reproduces `Task.step` state for state."""
    task = make_task("lift", "gripper", TaskConfig(render=False))
    task.reset(seed=3)
    expert = task.make_expert()
    expert.reset()
    robot = SimRobot("gripper", "lift", seed=3)
    for _ in range(25):
        a = expert.act()
        task.step(a)
        pos, rot, tool = robot.task._targets(a)
        robot.command_tcp(pos, rot)
        robot.command_tool(tool)
        robot.tick()
    s = robot.state()
    np.testing.assert_array_equal(s.joint_pos, task.arm_q())
    np.testing.assert_array_equal(s.tcp_position, task.tcp_pose()[0])
    np.testing.assert_array_equal(robot.task.data.qpos, task.data.qpos)  # the cube too
    assert s.timestamp == task.data.time and s.timestamp == pytest.approx(0.2 + 25 * 0.1)  # settle + 25 periods
    task.close()
    robot.close()


def test_safety_clamps_the_workspace_rate_limits_jumps_and_clips_the_tool():
    inner = SimRobot("gripper")
    limits = SafetyLimits(workspace=((0.3, -0.2, 0.05), (0.7, 0.2, 0.5)), max_tcp_speed=0.2, period=0.1,
                          tool_low=(0.0,), tool_high=(0.06,))
    robot = SafeRobot(inner, limits)
    s0 = robot.state()
    R = s0.tcp_rotation
    # A target 1 m away and outside the box: clamped into the box, then cut to 2 cm (0.2 m/s × 0.1 s).
    robot.command_tcp(np.array([1.5, 0.0, s0.tcp_position[2]]), R)
    target = robot._tcp[0]
    assert np.linalg.norm(target - s0.tcp_position) == pytest.approx(0.02, abs=1e-9)
    assert robot.events["workspace"] == 1 and robot.events["tcp_speed"] == 1
    for _ in range(60):  # keep asking for the far point: the TCP walks to the box face, never past it
        robot.command_tcp(np.array([1.5, 0.0, 0.0]), R)
        inner.tick()
    tcp = robot.state().tcp_position
    assert tcp[0] == pytest.approx(0.7, abs=5e-3) and tcp[2] == pytest.approx(0.05, abs=5e-3)
    assert np.all(robot._tcp[0] <= np.array([0.7, 0.2, 0.5]) + 1e-12)
    # A 60° turn in one command becomes 9° (90°/s × 0.1 s).
    before = robot._tcp[1]
    robot.command_tcp(robot._tcp[0], rotvec_to_matrix(np.array([0.0, 0.0, math.radians(60)])) @ before)
    turned = math.degrees(np.linalg.norm(__import__("cv2").Rodrigues(robot._tcp[1] @ before.T)[0]))
    assert turned == pytest.approx(9.0, abs=1e-6) and robot.events["rot_speed"] == 1
    robot.command_tool(np.array([0.09]))
    assert inner.targets[1][0] == pytest.approx(0.06) and robot.events["tool"] == 1
    # Joint targets move at most max_joint_step per command.
    q = robot.state().joint_pos
    robot.command_joints(q + 1.0)
    np.testing.assert_allclose(inner.targets[0], q + 0.1)
    assert robot.events["joint_step"] == 1
    robot.close()


def test_a_paused_watchdog_holds_the_robot_while_the_caller_is_busy_and_watches_again_after():
    """Opening cameras before the first command, saving an episode or waiting for the operator sends no command for
    longer than the watchdog allows: before the first command and inside `pause_watchdog` (the robot held) the
    watchdog does not latch; it watches again once commands flow, and an operator stop made during a pause stays in
    force."""
    inner = SimRobot("gripper", realtime=True)
    robot = SafeRobot(inner, SafetyLimits(max_tcp_speed=0.3, watchdog=0.2))
    try:
        robot.start_watchdog()
        time.sleep(0.5)  # setting up: nothing drives the robot yet
        assert robot.stopped_by is None
        start, R = robot.state().tcp_position, robot.state().tcp_rotation
        goal = start + np.array([0.0, 0.3, -0.1])
        for _ in range(3):
            robot.command_tcp(goal, R)
            time.sleep(0.05)
        with robot.pause_watchdog():
            time.sleep(0.3)  # the arm settles on its hold target
            held = robot.state().tcp_position
            time.sleep(0.5)  # 2.5 watchdog periods of silence
            assert robot.stopped_by is None
            assert np.linalg.norm(robot.state().tcp_position - held) < 1e-3  # held still meanwhile
        robot.command_tcp(goal, R)  # accepted: the pause is over
        deadline = time.monotonic() + 2.0
        while robot.stopped_by is None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert robot.stopped_by == "watchdog"  # silence after the pause is a fault again
        robot.release()
        with robot.pause_watchdog():
            robot.emergency_stop()
        assert robot.stopped_by == "operator" and robot.events["watchdog_paused"] == 2
        with pytest.raises(RobotStopped, match="stopped by the operator"):
            robot.command_tcp(goal, R)
    finally:
        robot.close()


def test_watchdog_stops_a_silent_commander_within_one_period_and_latches():
    inner = SimRobot("gripper", realtime=True)  # physics runs on the wall clock, as a controller does
    robot = SafeRobot(inner, SafetyLimits(max_tcp_speed=0.3, watchdog=0.3))
    try:
        robot.start_watchdog()
        start = robot.state().tcp_position
        goal = start + np.array([0.0, 0.3, -0.1])
        R = robot.state().tcp_rotation
        for _ in range(3):  # three commands, then the "policy" dies mid-motion
            robot.command_tcp(goal, R)
            time.sleep(0.1)
        last = time.monotonic()
        while robot.stopped_by is None and time.monotonic() - last < 2.0:
            time.sleep(0.005)
        waited = time.monotonic() - last
        assert robot.stopped_by == "watchdog"
        assert waited <= 0.3 + 0.05  # within one watchdog period (plus the watchdog's 10 ms poll and jitter)
        time.sleep(0.3)  # let the arm settle on its hold target
        held = robot.state().tcp_position
        time.sleep(0.5)
        assert np.linalg.norm(robot.state().tcp_position - held) < 1e-3  # not moving any more
        assert np.linalg.norm(held - goal) > 0.15  # it stopped short of the goal it was heading for
        with pytest.raises(RobotStopped, match="stopped by the watchdog"):
            robot.command_tcp(goal, R)
        robot.release()
        robot.command_tcp(goal, R)  # accepted again
        robot.emergency_stop()
        assert robot.stopped_by == "operator" and robot.events["stop:operator"] == 1
        with pytest.raises(RobotStopped, match="stopped by the operator"):
            robot.command_tool(np.array([0.02]))
    finally:
        robot.close()


def test_sdk_conventions_against_hand_computed_values():
    # franky: quaternion x, y, z, w — (1, 0, 0, 0) is a half turn about x.
    np.testing.assert_allclose(quat_xyzw_to_matrix([1, 0, 0, 0]), np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quat_xyzw_to_matrix([0, 0, s, s]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat_xyzw([[0, -1, 0], [1, 0, 0], [0, 0, 1]]), [0, 0, s, s], atol=1e-12)
    # xArm: millimetres; axis-angle in radians; rpy about fixed X, Y, Z in degrees.
    pos, R = from_xarm_aa([300.0, -50.0, 200.0, math.pi, 0.0, 0.0])
    np.testing.assert_allclose(pos, [0.3, -0.05, 0.2])
    np.testing.assert_allclose(R, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(to_xarm_aa([0.3, -0.05, 0.2], np.diag([1.0, -1.0, -1.0])),
                               [300.0, -50.0, 200.0, math.pi, 0.0, 0.0], atol=1e-9)
    pos, R = from_xarm_rpy([100.0, 0.0, 0.0, 0.0, 0.0, 90.0])  # yaw 90°: x → y
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    _, R = from_xarm_rpy([0, 0, 0, 90.0, 90.0, 0.0])  # Rz·Ry·Rx: roll first, then pitch, about fixed axes
    np.testing.assert_allclose(R, [[0, 1, 0], [0, 0, -1], [-1, 0, 0]], atol=1e-12)
    assert 0.085 * XARM_GRIPPER_PULSES_PER_M == pytest.approx(850)
    # UR: metres and a rotation vector.
    pos, R = from_ur([0.4, 0.1, 0.3, 0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(pos, [0.4, 0.1, 0.3])
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(to_ur(pos, R), [0.4, 0.1, 0.3, 0.0, 0.0, math.pi / 2], atol=1e-12)


@pytest.mark.parametrize("spec, message", [
    ("franka:127.0.0.1", "cannot reach the Franka at 127.0.0.1"),
    ("xarm:127.0.0.1", "cannot reach the xArm at 127.0.0.1"),
    ("ur:127.0.0.1", "cannot reach the UR robot at 127.0.0.1"),
])
def test_real_sdks_report_an_unreachable_robot_as_one_error(spec, message):
    """Each adapter drives its real SDK, which fails at once without a robot; the error says what to check."""
    with pytest.raises(RobotIOError, match=message):
        open_robot(spec)


def test_bad_robot_specs_and_limits_are_refused():
    with pytest.raises(RobotIOError, match="unknown robot 'kuka:1.2.3.4'"):
        open_robot("kuka:1.2.3.4")
    with pytest.raises(RobotIOError, match="needs the robot's address"):
        open_robot("ur")
    with pytest.raises(RobotIOError, match="low < high"):
        SafetyLimits(workspace=((0.5, 0, 0), (0.4, 1, 1)))
    with pytest.raises(RobotIOError, match="watchdog must be positive"):
        SafetyLimits(watchdog=0.0)

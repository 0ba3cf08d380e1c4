"""`XArmRobot`: a UFACTORY xArm (and its gripper) through xarm-python-sdk (``pip install 'dp3-toolkit[xarm]'``).

Servo mode (mode 1): the arm executes only the latest target, so commands stream at the control rate. The SDK
reports failures as return codes, not exceptions; every non-zero code becomes a `RobotIOError` naming the call.
Poses go through the axis-angle calls in radians (no roll-pitch-yaw ambiguity), positions in millimetres.
"""

from __future__ import annotations

import time

import numpy as np
from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError, RobotState
from dp3_toolkit.collect.hardware.robot_io.convert import XARM_GRIPPER_PULSES_PER_M, from_xarm_aa, to_xarm_aa


def check(result, what: str):
    """The value of an SDK call ``(code, value)`` or ``code``; a non-zero code raises."""
    code, value = (result[0], result[1]) if isinstance(result, tuple) else (result, None)
    if code != 0:
        raise RobotIOError(f"xArm {what} failed with code {code} (see the SDK's API code table; a disconnected "
                           f"arm returns -1)")
    return value


class XArmRobot(RobotInterface):
    tool_kind = "gripper"
    tool_low, tool_high = np.zeros(1), np.array([850 / XARM_GRIPPER_PULSES_PER_M])  # 0…850 pulses = 0…85 mm

    def __init__(self, ip: str, n_joints: int | None = None) -> None:
        try:
            from xarm.wrapper import XArmAPI
        except ImportError:
            raise RobotIOError("the xArm adapter needs xarm-python-sdk: pip install 'dp3-toolkit[xarm]'") from None
        self.name = f"xarm:{ip}"
        try:
            self.arm = XArmAPI(ip, is_radian=True)
        except Exception as exc:  # noqa: BLE001  (the SDK raises a bare Exception("connect socket failed"))
            raise RobotIOError(f"cannot reach the xArm at {ip}: {exc} — check the address and that the controller "
                               f"is on") from None
        check(self.arm.motion_enable(True), "motion_enable")
        check(self.arm.clean_error(), "clean_error")
        check(self.arm.set_mode(1), "set_mode(1) (servo)")
        check(self.arm.set_state(0), "set_state(0)")
        check(self.arm.set_gripper_enable(True), "set_gripper_enable")
        self.n_joints = n_joints or int(getattr(self.arm, "axis", 7) or 7)  # the SDK reports 7 angles for any arm
        self.joint_names = (*(f"joint{i}" for i in range(1, self.n_joints + 1)), "gripper_opening")

    def state(self) -> RobotState:
        pos, rot = from_xarm_aa(check(self.arm.get_position_aa(is_radian=True), "get_position_aa"))
        q = np.asarray(check(self.arm.get_servo_angle(is_radian=True), "get_servo_angle"), float)
        if self.n_joints:
            q = q[: self.n_joints]
        pulses = float(check(self.arm.get_gripper_position(), "get_gripper_position"))
        return RobotState(time.monotonic(), q, pos, rot, np.array([pulses / XARM_GRIPPER_PULSES_PER_M]))

    def command_tcp(self, position: np.ndarray, rotation: np.ndarray) -> None:
        check(self.arm.set_servo_cartesian_aa(to_xarm_aa(position, rotation), is_radian=True), "set_servo_cartesian_aa")

    def command_joints(self, q: np.ndarray) -> None:
        check(self.arm.set_servo_angle_j(np.asarray(q, float).tolist(), is_radian=True), "set_servo_angle_j")

    def command_tool(self, tool: np.ndarray) -> None:
        pulses = float(np.atleast_1d(tool)[0]) * XARM_GRIPPER_PULSES_PER_M
        check(self.arm.set_gripper_position(pulses, wait=False), "set_gripper_position")

    def stop(self) -> None:
        check(self.arm.set_state(4), "set_state(4) (stop)")

    def close(self) -> None:
        self.arm.disconnect()

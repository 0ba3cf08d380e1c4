"""`URRobot`: a Universal Robots arm through ur-rtde (``pip install 'dp3-toolkit[ur]'``).

TCP targets stream with ``servoL`` (blocking for one control period, with the SDK's look-ahead and gain), joint
targets with ``servoJ``. Poses are UR's own convention: metres and a rotation vector. UR has no built-in gripper
over RTDE; a gripper (e.g. Robotiq over its URCap) is not driven yet, and tool commands say so.
"""

from __future__ import annotations

import numpy as np
from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError, RobotState
from dp3_toolkit.collect.hardware.robot_io.convert import from_ur, to_ur


class URRobot(RobotInterface):
    tool_kind = "gripper"
    tool_low, tool_high = np.zeros(0), np.zeros(0)  # no gripper over RTDE: the state and action have no tool part
    joint_names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")

    def __init__(self, ip: str, period: float = 0.1, lookahead: float = 0.1, gain: float = 300.0) -> None:
        try:
            import rtde_control
            import rtde_receive
        except ImportError:
            raise RobotIOError("the UR adapter needs ur-rtde: pip install 'dp3-toolkit[ur]'") from None
        self.name = f"ur:{ip}"
        try:
            self.receive = rtde_receive.RTDEReceiveInterface(ip)
            self.control = rtde_control.RTDEControlInterface(ip)
        except RuntimeError as exc:
            raise RobotIOError(f"cannot reach the UR robot at {ip}: {exc} — check the address and that the robot "
                               f"is in remote control") from None
        self.period, self.lookahead, self.gain = period, lookahead, gain

    def state(self) -> RobotState:
        pos, rot = from_ur(self.receive.getActualTCPPose())
        return RobotState(float(self.receive.getTimestamp()), np.asarray(self.receive.getActualQ(), float), pos, rot,
                          np.zeros(0))

    def command_tcp(self, position: np.ndarray, rotation: np.ndarray) -> None:
        self.control.servoL(to_ur(position, rotation), 0.5, 0.5, self.period, self.lookahead, self.gain)

    def command_joints(self, q: np.ndarray) -> None:
        self.control.servoJ(np.asarray(q, float).tolist(), 0.5, 0.5, self.period, self.lookahead, self.gain)

    def command_tool(self, tool: np.ndarray) -> None:
        raise RobotIOError("the UR adapter drives no gripper yet (UR has none over RTDE; Robotiq needs its URCap)")

    def stop(self) -> None:
        self.control.servoStop()

    def close(self) -> None:
        self.control.stopScript()

"""`FrankaRobot`: a Franka arm and gripper through franky (``pip install 'dp3-toolkit[franka]'``).

Commands are sent asynchronously: a new target replaces the running motion (franky replans with Ruckig), so
targets can stream at the control rate. ``dynamics`` scales franky's velocity, acceleration and jerk limits.
"""

from __future__ import annotations

import time

import numpy as np
from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError, RobotState
from dp3_toolkit.collect.hardware.robot_io.convert import matrix_to_quat_xyzw, quat_xyzw_to_matrix


class FrankaRobot(RobotInterface):
    tool_kind = "gripper"
    tool_low, tool_high = np.zeros(1), np.array([0.08])  # the Franka Hand's opening (m)
    joint_names = (*(f"panda_joint{i}" for i in range(1, 8)), "gripper_opening")

    def __init__(self, host: str, dynamics: float = 0.15, gripper_speed: float = 0.05) -> None:
        try:
            import franky
        except ImportError:
            raise RobotIOError("the Franka adapter needs franky: pip install 'dp3-toolkit[franka]'") from None
        self._f = franky
        self.name = f"franka:{host}"
        try:
            self.robot = franky.Robot(host)
            self.robot.relative_dynamics_factor = dynamics
            self.gripper = franky.Gripper(host)
        except Exception as exc:  # noqa: BLE001  (franky raises its own types: NetworkException, ...)
            raise RobotIOError(f"cannot reach the Franka at {host}: {exc} — check the address, that FCI is "
                               f"enabled in Desk and that the brakes are open") from None
        self.gripper_speed = gripper_speed

    def state(self) -> RobotState:
        pose = self.robot.current_pose.end_effector_pose
        return RobotState(time.monotonic(), np.asarray(self.robot.current_joint_positions, float),
                          np.asarray(pose.translation, float), quat_xyzw_to_matrix(pose.quaternion),
                          np.array([float(self.gripper.width)]))

    def command_tcp(self, position: np.ndarray, rotation: np.ndarray) -> None:
        target = self._f.Affine(np.asarray(position, float).tolist(), matrix_to_quat_xyzw(rotation).tolist())
        self.robot.move(self._f.CartesianMotion(target), asynchronous=True)

    def command_joints(self, q: np.ndarray) -> None:
        self.robot.move(self._f.JointMotion(np.asarray(q, float).tolist()), asynchronous=True)

    def command_tool(self, tool: np.ndarray) -> None:
        self.gripper.move_async(float(np.atleast_1d(tool)[0]), self.gripper_speed)

    def stop(self) -> None:
        self.robot.stop()

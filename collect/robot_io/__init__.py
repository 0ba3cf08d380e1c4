"""One robot interface for simulation and hardware: read the state, command TCP or joint targets and the tool,
stop — the MuJoCo workcell and the Franka, xArm and UR adapters implement it, and `SafeRobot` wraps any of them.

    robot = SafeRobot(open_robot("sim"), SafetyLimits(...))   # or "franka:HOST", "xarm:IP", "ur:IP"
    s = robot.state()                                        # timestamped joints, TCP pose (m, 3×3), tool
    robot.command_tcp(position, rotation); robot.command_tool(opening)
    robot.stop()

The hardware adapters import their SDK only when chosen (extras ``franka``, ``xarm``, ``ur``).
"""

from dp3_toolkit.collect.robot_io.base import RobotInterface, RobotIOError, RobotState, open_robot
from dp3_toolkit.collect.robot_io.safety import SafeRobot, SafetyLimits
from dp3_toolkit.collect.sim.sim_robot import SimRobot

__all__ = ["RobotIOError", "RobotInterface", "RobotState", "SafeRobot", "SafetyLimits", "SimRobot", "open_robot"]

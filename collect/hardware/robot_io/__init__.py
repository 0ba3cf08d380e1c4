"""One robot interface for simulation and hardware: read the state, command TCP or joint targets and the tool,
stop — the Franka, xArm and UR adapters here and the MuJoCo workcell (`collect.sim.SimRobot`) implement it, and
`SafeRobot` wraps any of them. `collect.connect.open_robot` opens one from a ``--robot`` value.

    robot = SafeRobot(open_robot("sim"), SafetyLimits(...))   # or "franka:HOST", "xarm:IP", "ur:IP"
    s = robot.state()                                        # timestamped joints, TCP pose (m, 3×3), tool
    robot.command_tcp(position, rotation); robot.command_tool(opening)
    robot.stop()

The hardware adapters import their SDK only when chosen (extras ``franka``, ``xarm``, ``ur``).
"""

from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError, RobotState
from dp3_toolkit.collect.hardware.robot_io.safety import SafeRobot, SafetyLimits

__all__ = ["RobotIOError", "RobotInterface", "RobotState", "SafeRobot", "SafetyLimits"]

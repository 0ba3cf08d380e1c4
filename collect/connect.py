"""`open_robot`: the robot a ``--robot`` value names — the MuJoCo workcell behind the robot interface (``sim``,
``sim:ROBOT``) or a hardware adapter (``franka:HOST``, ``xarm:IP``, ``ur:IP``, each importing its SDK only when
chosen). It lists both rooms, so it lives above them, where nothing it lists imports it back."""

from __future__ import annotations

from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError
from dp3_toolkit.collect.sim.sim_robot import SimRobot


def open_robot(spec: str, **kwargs) -> RobotInterface:
    """A robot from a ``--robot`` value: ``sim`` / ``sim:ROBOT`` (the MuJoCo workcell, ROBOT gripper or allegro),
    ``franka:HOST``, ``xarm:IP``, ``ur:IP``."""
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        return SimRobot(robot=arg or "gripper", **kwargs)
    if kind in ("franka", "xarm", "ur"):
        if not arg:
            raise RobotIOError(f"--robot {kind}:ADDRESS needs the robot's address (e.g. {kind}:172.16.0.2)")
        if kind == "franka":
            from dp3_toolkit.collect.hardware.robot_io.franka import FrankaRobot as cls
        elif kind == "xarm":
            from dp3_toolkit.collect.hardware.robot_io.xarm import XArmRobot as cls
        else:
            from dp3_toolkit.collect.hardware.robot_io.ur import URRobot as cls
        return cls(arg, **kwargs)
    raise RobotIOError(f"unknown robot {spec!r}: use sim, sim:allegro, franka:HOST, xarm:IP or ur:IP")

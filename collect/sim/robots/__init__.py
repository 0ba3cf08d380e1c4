"""The robot registry: the built-in `gripper` and `allegro` robots, and user robots loaded from their own MJCF."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dp3_toolkit.collect.errors import UnknownRobotError
from dp3_toolkit.collect.sim.robots import allegro, gripper, panda
from dp3_toolkit.collect.sim.robots.base import Robot, RobotRoles, load_spec

_REGISTRY: dict[str, Robot] = {}


def register_robot(robot: Robot, *, replace: bool = False) -> Robot:
    """Add a robot to the registry (validated first) so tasks can be built with it by name."""
    if robot.name in _REGISTRY and not replace:
        raise ValueError(f"a robot named {robot.name!r} is already registered; pass replace=True to override it")
    robot.validate()
    _REGISTRY[robot.name] = robot
    return robot


def get_robot(name: str) -> Robot:
    """The registered robot called ``name``."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownRobotError(
            f"unknown robot {name!r}; choose one of: {', '.join(sorted(_REGISTRY))}"
        ) from None


def list_robots() -> list[str]:
    return sorted(_REGISTRY)


def robot_from_mjcf(
    name: str,
    mjcf: str | Path,
    *,
    kind: str,
    arm_joints: Sequence[str],
    arm_actuators: Sequence[str],
    tcp_site: str,
    tool_joints: Sequence[str],
    tool_actuators: Sequence[str],
    tool_names: Sequence[str] | None = None,
    tool_state: Sequence[Sequence[float]] | None = None,
    arm_home: Sequence[float],
    tool_home: Sequence[float],
    fingertip_sites: Sequence[str] = (),
) -> Robot:
    """A `Robot` from a user's MJCF file (e.g. a MuJoCo Menagerie model) and a name→role mapping.

    The model must have position actuators for the arm joints and the tool. For a hand, ``tool_names`` defaults to
    the tool joint names and ``tool_state`` to the identity.
    """
    src = str(mjcf)
    tool_names = tuple(tool_names) if tool_names is not None else tuple(tool_joints)
    if tool_state is None:
        tool_state = np.eye(len(tool_joints)).tolist()
    roles = RobotRoles(
        arm_joints=tuple(arm_joints),
        arm_actuators=tuple(arm_actuators),
        tcp_site=tcp_site,
        tool_joints=tuple(tool_joints),
        tool_actuators=tuple(tool_actuators),
        tool_names=tool_names,
        tool_state=tuple(tuple(float(v) for v in row) for row in tool_state),
        arm_home=tuple(float(v) for v in arm_home),
        tool_home=tuple(float(v) for v in tool_home),
        fingertip_sites=tuple(fingertip_sites),
    )
    robot = Robot(name=name, kind=kind, roles=roles, _build=lambda: load_spec(src), description=f"user MJCF {src}")
    robot.validate()
    return robot


def _gripper_spec():
    return load_spec(panda.arm_xml("panda_gripper", gripper.gripper_parts()))


def _allegro_spec():
    return load_spec(panda.arm_xml("panda_allegro", allegro.allegro_parts()))


register_robot(
    Robot(
        name="gripper",
        kind="gripper",
        description="7-DoF Panda-like arm with a 0-80 mm parallel-jaw gripper",
        roles=RobotRoles(
            arm_joints=panda.ARM_JOINTS,
            arm_actuators=panda.ARM_ACTUATORS,
            tcp_site="tcp",
            tool_joints=gripper.FINGER_JOINTS,
            tool_actuators=gripper.ACTUATORS,
            tool_names=("gripper_opening",),
            tool_state=((1.0, 1.0),),
            arm_home=tuple(panda.HOME),
            tool_home=tuple(gripper.HOME),
        ),
        _build=_gripper_spec,
    )
)
register_robot(
    Robot(
        name="allegro",
        kind="hand",
        description="7-DoF Panda-like arm with a 16-DoF right Allegro hand (23 DoF)",
        roles=RobotRoles(
            arm_joints=panda.ARM_JOINTS,
            arm_actuators=panda.ARM_ACTUATORS,
            tcp_site="tcp",
            tool_joints=allegro.JOINTS,
            tool_actuators=allegro.ACTUATORS,
            tool_names=allegro.JOINTS,
            tool_state=tuple(tuple(row) for row in np.eye(16).tolist()),
            arm_home=tuple(panda.HOME),
            tool_home=tuple(allegro.HOME),
            fingertip_sites=allegro.TIP_SITES,
        ),
        _build=_allegro_spec,
    )
)

__all__ = ["Robot", "RobotRoles", "get_robot", "list_robots", "register_robot", "robot_from_mjcf"]

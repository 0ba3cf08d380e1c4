"""`Robot`: a robot's MJCF together with the roles the workcell needs (arm joints, tool, TCP), and its IK model."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from dp3_toolkit.collect.errors import RobotModelError


@dataclass(frozen=True)
class RobotRoles:
    """Names, in a robot's MJCF, of the elements each role of the workcell uses.

    ``tool_state`` maps the tool's joints to the tool part of ``agent_pos``: a (D, len(tool_joints)) matrix. A parallel
    gripper's opening is the sum of its two finger slides, ``[[1, 1]]``; a hand reports each joint, the identity.
    """

    arm_joints: tuple[str, ...]
    arm_actuators: tuple[str, ...]
    tcp_site: str
    tool_joints: tuple[str, ...]
    tool_actuators: tuple[str, ...]
    tool_names: tuple[str, ...]
    tool_state: tuple[tuple[float, ...], ...]
    arm_home: tuple[float, ...]
    tool_home: tuple[float, ...]
    fingertip_sites: tuple[str, ...] = ()


@dataclass(frozen=True)
class Robot:
    """A robot the workcell can load: where its MJCF comes from and what its parts are called.

    ``kind`` is ``"gripper"`` (the tool part of an action is the opening in metres) or ``"hand"`` (one joint target
    per finger joint, in radians).
    """

    name: str
    kind: str
    roles: RobotRoles
    _build: Callable[[], mujoco.MjSpec] = field(repr=False)
    description: str = ""

    def spec(self) -> mujoco.MjSpec:
        """A fresh MjSpec of the whole robot, base at the origin."""
        return self._build()

    def ik_spec(self) -> mujoco.MjSpec:
        """The robot with every joint but the arm's removed (tool frozen at its reference pose), for arm IK."""
        spec = self.spec()
        arm = set(self.roles.arm_joints)
        for act in list(spec.actuators):
            spec.delete(act)
        for eq in list(spec.equalities):
            spec.delete(eq)
        for ten in list(spec.tendons):
            spec.delete(ten)
        for joint in list(spec.joints):
            if joint.name not in arm:
                spec.delete(joint)
        for key in list(spec.keys):
            spec.delete(key)
        return spec

    @property
    def action_names(self) -> tuple[str, ...]:
        """Names of the action dimensions: TCP position, TCP rotation vector, then the tool (targets)."""
        return ("ee_x", "ee_y", "ee_z", "ee_rx", "ee_ry", "ee_rz", *self.roles.tool_names)

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the ``agent_pos`` dimensions: the same quantities as the action, measured."""
        return self.action_names

    def validate(self) -> None:
        """Compile the robot and check that every role names an element of the right kind; raise `RobotModelError`."""
        try:
            model = self.spec().compile()
        except Exception as exc:  # mujoco raises ValueError with the compiler's message
            raise RobotModelError(f"robot {self.name!r}: its MJCF does not compile: {exc}") from exc
        r = self.roles
        for j in (*r.arm_joints, *r.tool_joints):
            _id(model, mujoco.mjtObj.mjOBJ_JOINT, j, self.name)
        for a in (*r.arm_actuators, *r.tool_actuators):
            _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a, self.name)
        for s in (r.tcp_site, *r.fingertip_sites):
            _id(model, mujoco.mjtObj.mjOBJ_SITE, s, self.name)
        if len(r.arm_home) != len(r.arm_joints):
            raise RobotModelError(
                f"robot {self.name!r}: arm_home has {len(r.arm_home)} values for {len(r.arm_joints)} arm joints"
            )
        state = np.asarray(r.tool_state, dtype=float)
        if state.ndim != 2 or state.shape[1] != len(r.tool_joints) or state.shape[0] != len(r.tool_names):
            raise RobotModelError(
                f"robot {self.name!r}: tool_state must be a {len(r.tool_names)}x{len(r.tool_joints)} matrix"
            )
        if len(r.tool_home) != len(r.tool_actuators):
            raise RobotModelError(f"robot {self.name!r}: tool_home needs one value per tool actuator")


def _id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, robot: str) -> int:
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        kind = str(obj).split("mjOBJ_")[-1].lower()
        raise RobotModelError(f"robot {robot!r}: its MJCF has no {kind} named {name!r} (check the role mapping)")
    return i


def load_spec(source: str | Path) -> mujoco.MjSpec:
    """An MjSpec from an MJCF path or an XML string."""
    text = str(source)
    if text.lstrip().startswith("<"):
        return mujoco.MjSpec.from_string(text)
    path = Path(text)
    if not path.is_file():
        raise RobotModelError(f"robot MJCF {path} does not exist")
    return mujoco.MjSpec.from_file(str(path))

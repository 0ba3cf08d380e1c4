"""`RobotInterface`: what every robot offers the teleop and deployment loops, in SI units and the base frame."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from dp3_toolkit.collect.errors import WorkcellError


class RobotIOError(WorkcellError, RuntimeError):
    """A robot that cannot be reached, refuses a command, or reports an error."""


@dataclass(frozen=True)
class RobotState:
    """One reading: ``timestamp`` (s, monotonic), joints (rad), TCP position (m) and rotation (3×3) in the base
    frame, tool state (gripper opening in m, or hand joints in rad)."""

    timestamp: float
    joint_pos: np.ndarray
    tcp_position: np.ndarray
    tcp_rotation: np.ndarray
    tool: np.ndarray
    #: Every joint the robot reports (arm then tool, as a dataset's ``joint_pos``) and their velocities, if known.
    joints: np.ndarray | None = None
    joint_vel: np.ndarray | None = None

    @property
    def tcp_matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.tcp_rotation, self.tcp_position
        return T


class RobotInterface(ABC):
    """A robot arm with a tool. Commands are targets the robot moves toward; the latest one wins."""

    name: str = "robot"
    tool_kind: str = "gripper"  # or "hand"
    #: The tool's command range (gripper opening in m, or hand joints in rad); empty for an arm without a tool.
    tool_low: np.ndarray = np.zeros(1)
    tool_high: np.ndarray = np.array([0.08])
    #: Names of the arm joints, in `RobotState.joint_pos` order, then of the tool's.
    joint_names: tuple[str, ...] = ()

    @abstractmethod
    def state(self) -> RobotState:
        """The current reading."""

    @abstractmethod
    def command_tcp(self, position: np.ndarray, rotation: np.ndarray) -> None:
        """Move the TCP toward ``position`` (m) with ``rotation`` (3×3), base frame."""

    @abstractmethod
    def command_joints(self, q: np.ndarray) -> None:
        """Move the arm joints toward ``q`` (rad)."""

    @abstractmethod
    def command_tool(self, tool: np.ndarray) -> None:
        """Gripper opening (m) or hand joint targets (rad)."""

    @abstractmethod
    def stop(self) -> None:
        """Stop moving now and hold the current pose."""

    def close(self) -> None:
        """Release the connection."""

    def __enter__(self) -> RobotInterface:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

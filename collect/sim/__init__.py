"""The simulated workcell: a MuJoCo scene with a Franka-class arm and a parallel gripper or an Allegro hand
(`robots`), the tabletop tasks and their scripted experts (`tasks`), the rendered depth camera (`camera`), the arm's
mink IK (`ik`), the OpenGL back-end choice (`gl`), the workcell drawn in viser (`scene3d`), the ChArUco calibration
rig (`calibration_rig`) and synthetic board views with a real arm's pose error (`board_views`), and the workcell
behind the hardware interfaces — `SimRobot` (in this process) and `ProcessSimRobot` (its own real-time process) as a
`RobotInterface`, `MujocoCameraSource` as a `CameraSource`.

It may import `dp3_toolkit.dataset`, `collect.errors`, `collect.rotations` and `collect.hardware` (the interfaces
it implements, and a real camera a task can observe through); nothing here imports the recording front-ends at
`collect/`'s root, `retarget`, `policy` or `viewer`. The OpenGL back-end is chosen on import, before anything here
imports ``mujoco``; the names below are imported on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from dp3_toolkit.collect.sim.gl import choose_gl_backend

choose_gl_backend()

if TYPE_CHECKING:
    from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera
    from dp3_toolkit.collect.sim.robots import Robot, get_robot, list_robots, register_robot
    from dp3_toolkit.collect.sim.sim_robot import SimRobot
    from dp3_toolkit.collect.sim.tasks import Task, TaskConfig, default_task, list_tasks, make_task

_EXPORTS = {
    **dict.fromkeys(("CameraConfig", "DepthCamera"), "dp3_toolkit.collect.sim.camera"),
    **dict.fromkeys(("Robot", "get_robot", "list_robots", "register_robot"), "dp3_toolkit.collect.sim.robots"),
    "SimRobot": "dp3_toolkit.collect.sim.sim_robot",
    **dict.fromkeys(("Task", "TaskConfig", "default_task", "list_tasks", "make_task"), "dp3_toolkit.collect.sim.tasks"),
}
__all__ = ["choose_gl_backend", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

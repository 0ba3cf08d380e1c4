"""dp3-toolkit's demonstration recording, in three rooms.

- `collect.sim` — the simulated workcell: robots, tasks and experts, the rendered depth camera, IK, the GL back-end,
  and the workcell behind the hardware interfaces (`SimRobot`, `MujocoCameraSource`).
- `collect.hardware` — the real rig: camera sources (RealSense, MCAP recordings), hand–eye calibration, and the
  robot interface with its safety layer and the Franka, xArm and UR adapters.
- the recording front-ends, here at the root: `dp3-collect` (`cli`), the live collector (`live`), keyboard teleop
  (`teleop`, `terminal`), hand-tracking teleop (`hand_teleop`), scripted recording (`scripted`), episodes to the
  store (`recording`), a robot and camera presented as a task (`robot_task`), the ``--robot`` registry (`connect`)
  and `dp3-calibrate` (`calibrate_cli`).

Two leaves are shared by all three rooms: `errors` (every collect exception) and `rotations`. The dependencies run
one way — hardware → the leaves and `dp3_toolkit.dataset`; sim → hardware too; the front-ends → everything,
`dp3_toolkit.retarget` included — and nothing in `collect` imports `policy` or `viewer` (`tests/test_architecture.py`
checks it). The OpenGL back-end is chosen when `collect.sim` is first imported, before anything imports ``mujoco``.
The names below are the workcell's most used ones; they are imported on first use, so a command that needs none of
them (`dp3-train --help`, `dp3-dataset`) does not load MuJoCo.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from dp3_toolkit.collect.sim import choose_gl_backend  # noqa: F401  (importing collect.sim chooses the back-end)

if TYPE_CHECKING:
    from dp3_toolkit.collect.sim import (
        CameraConfig,
        DepthCamera,
        Robot,
        Task,
        TaskConfig,
        get_robot,
        list_robots,
        list_tasks,
        make_task,
        register_robot,
    )
    from dp3_toolkit.dataset.pointcloud import CropBox, PointCloudConfig, PointCloudProcessor

_EXPORTS = {
    **dict.fromkeys(("CameraConfig", "DepthCamera", "Robot", "Task", "TaskConfig", "get_robot", "list_robots",
                     "list_tasks", "make_task", "register_robot"), "dp3_toolkit.collect.sim"),
    **dict.fromkeys(("CropBox", "PointCloudConfig", "PointCloudProcessor"), "dp3_toolkit.dataset.pointcloud"),
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

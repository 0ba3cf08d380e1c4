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
checks it). The OpenGL back-end is chosen on import (`collect.sim`), before anything imports ``mujoco``; the names
below are the workcell's most used ones.
"""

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

__all__ = [
    "CameraConfig",
    "CropBox",
    "DepthCamera",
    "PointCloudConfig",
    "PointCloudProcessor",
    "Robot",
    "Task",
    "TaskConfig",
    "get_robot",
    "list_robots",
    "list_tasks",
    "make_task",
    "register_robot",
]

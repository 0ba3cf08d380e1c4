"""dp3-toolkit's simulated workcell and demonstration recording.

The workcell is a Franka-class arm with a parallel gripper or an Allegro hand, one fixed depth camera and a few
tabletop tasks with scripted experts. Import order matters for headless rendering, so the OpenGL backend is chosen
here, before anything imports ``mujoco``.
"""

from dp3_toolkit.collect.sim.gl import choose_gl_backend

choose_gl_backend()

from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera  # noqa: E402
from dp3_toolkit.dataset.pointcloud import CropBox, PointCloudConfig, PointCloudProcessor  # noqa: E402
from dp3_toolkit.collect.sim.robots import Robot, get_robot, list_robots, register_robot  # noqa: E402
from dp3_toolkit.collect.sim.tasks import Task, TaskConfig, list_tasks, make_task  # noqa: E402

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

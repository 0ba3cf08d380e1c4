"""The simulated workcell: a MuJoCo scene with a Franka-class arm and a parallel gripper or an Allegro hand
(`robots`), the tabletop tasks and their scripted experts (`tasks`), the rendered depth camera (`camera`), the arm's
mink IK (`ik`), the OpenGL back-end choice (`gl`), the workcell drawn in viser (`scene3d`), the ChArUco calibration
rig (`calibration_rig`), and the workcell behind the hardware interfaces — `SimRobot` (in this process) and
`ProcessSimRobot` (its own real-time process) as a `RobotInterface`, `MujocoCameraSource` as a `CameraSource`.

It may import `dp3_toolkit.dataset`, `collect.errors`, `collect.rotations` and `collect.hardware` (the interfaces
it implements, and a real camera a task can observe through); nothing here imports the recording front-ends at
`collect/`'s root, `retarget`, `policy` or `viewer`. The OpenGL back-end is chosen on import, before anything here
imports ``mujoco``.
"""

from dp3_toolkit.collect.sim.gl import choose_gl_backend

choose_gl_backend()

from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera  # noqa: E402
from dp3_toolkit.collect.sim.robots import Robot, get_robot, list_robots, register_robot  # noqa: E402
from dp3_toolkit.collect.sim.sim_robot import SimRobot  # noqa: E402
from dp3_toolkit.collect.sim.tasks import Task, TaskConfig, default_task, list_tasks, make_task  # noqa: E402

__all__ = ["CameraConfig", "DepthCamera", "Robot", "SimRobot", "Task", "TaskConfig", "choose_gl_backend", "default_task",
           "get_robot", "list_robots", "list_tasks", "make_task", "register_robot"]

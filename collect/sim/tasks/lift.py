"""`lift`: grasp a cube from the table and lift it — the short task for fast tests and the default demo.

Randomization: cube centre x ∈ [0.47, 0.58] m, y ∈ [−0.10, 0.10] m, yaw ∈ [−30°, 30°] (inside ±45°, so the
four-fold symmetric cube never looks the same at two grasp yaws).
Success: the cube's centre is more than 8 cm above its resting height.
"""

from __future__ import annotations

import numpy as np

from dp3_toolkit.collect.rotations import rotvec_to_matrix, yaw_quat
from dp3_toolkit.collect.sim.tasks.base import Task, WaypointExpert

HALF = 0.0225


class Lift(Task):
    name = "lift"
    robots = ("gripper",)
    description = "grasp a 4.5 cm cube and lift it"
    default_max_steps = 60
    randomization = {"cube_x": [0.47, 0.58], "cube_y": [-0.10, 0.10], "cube_yaw_deg": [-30, 30]}

    def objects_xml(self) -> str:
        return f"""
    <body name="cube" pos="0.5 0 {HALF}">
      <freejoint name="cube"/>
      <geom name="cube" class="object" type="box" size="{HALF} {HALF} {HALF}" mass="0.08" rgba="0.85 0.15 0.12 1"/>
    </body>"""

    def randomize(self, rng: np.random.Generator) -> None:
        r = self.randomization
        x = rng.uniform(*r["cube_x"])
        y = rng.uniform(*r["cube_y"])
        yaw = np.deg2rad(rng.uniform(*r["cube_yaw_deg"]))
        self.set_free_body("cube", np.array([x, y, HALF]), yaw_quat(yaw))

    def is_success(self) -> bool:
        return bool(self.data.body("cube").xpos[2] > HALF + 0.08)

    def make_expert(self) -> LiftExpert:
        return LiftExpert(self)


def top_down(task: Task, yaw: float) -> np.ndarray:
    """The home (pointing down) TCP orientation turned by ``yaw`` about the world z axis."""
    return rotvec_to_matrix(np.array([0.0, 0.0, yaw])) @ task.home_rotation


def grasp_yaw(rot: np.ndarray) -> float:
    """The yaw, within ±45°, that aligns the gripper's closing axis with a face normal of a box rotated by ``rot``."""
    yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
    return (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4


class LiftExpert(WaypointExpert):
    def phases(self) -> list:
        t = self.task
        pos, rot = t.body_pose("cube")
        r = top_down(t, grasp_yaw(rot))
        open_, closed = t.tool_high, t.tool_low
        above = pos + [0.0, 0.0, 0.12]
        grasp = pos + [0.0, 0.0, 0.002]
        return [
            lambda: (above, r, open_, 14),
            lambda: (grasp, r, open_, 10),
            lambda: (grasp, r, closed, 5),
            lambda: (grasp + [0.0, 0.0, 0.16], r, closed, 14),
            lambda: (grasp + [0.0, 0.0, 0.16], r, closed, 3),
        ]

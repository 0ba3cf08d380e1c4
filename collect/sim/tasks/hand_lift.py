"""`hand_lift` (allegro): wrap the hand around a standing can and lift it — the Allegro's short task.

The hand comes from above with its fingers pointing down and back toward the robot (60° from vertical) and its
palm facing down and forward, fingertips on the near side of the can and thumb on the far side, and squeezes the
can between them (a claw grasp the arm reaches without running into its wrist limit). Randomization: can centre x ∈ [0.46, 0.56] m,
y ∈ [−0.06, 0.06] m. Success: the can's centre is more than 8 cm above its resting height.
"""

from __future__ import annotations

import numpy as np

from dp3_toolkit.collect.sim.tasks.base import Task, WaypointExpert

CAN_R = 0.025
CAN_H = 0.06  # half height


#: Yaw of the claw about the world z axis: fingers pointing back toward the robot's base.
CLAW_YAW = np.pi


def claw_rotation(phi_deg: float = 60.0, yaw: float = CLAW_YAW) -> np.ndarray:
    """Palm orientation for a claw grasp: fingers (palm z) tilted ``phi`` from straight down toward +x, turned by
    ``yaw`` about the world z axis; the palm normal (palm x) faces down and back, the thumb opposes the fingers."""
    p = np.deg2rad(phi_deg)
    fingers = np.array([np.sin(p), 0.0, -np.cos(p)])
    normal = np.array([-np.cos(p), 0.0, -np.sin(p)])
    rot = np.stack([normal, np.cross(fingers, normal), fingers], axis=1)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ rot


#: Where the grasped object's centre sits relative to the palm, in the palm frame rotated back to the world at
#: phi = 60°, yaw = 0: between the curled fingertips and the opposed thumb.
CLAW_OFFSET = np.array([-0.03, 0.015, -0.085])
#: Open: fingertips 6 cm beyond the grasp centre, thumb tip 4.5 cm before it, all at its height.
HAND_OPEN = np.array([0.0, 0.0, 0.85, 1.6] * 3 + [1.396, 0.3, 0.6, 0.0])
#: Closed targets lie inside the object, so the position-controlled joints squeeze it.
HAND_CLOSED = np.array([0.0, 0.6, 1.7, 0.0] * 3 + [1.396, 0.2, 1.34, 0.0])


def claw_palm_position(center: np.ndarray, yaw: float = CLAW_YAW) -> np.ndarray:
    """Palm-origin position that puts a grasped object's centre at ``center`` (world) for `claw_rotation`."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.asarray(center, float) - rz @ CLAW_OFFSET


class HandLift(Task):
    name = "hand_lift"
    robots = ("allegro",)
    description = "wrap the Allegro hand around a can and lift it"
    default_max_steps = 70
    randomization = {"can_x": [0.46, 0.56], "can_y": [-0.06, 0.06]}

    def objects_xml(self) -> str:
        return f"""
    <body name="can" pos="0.5 0 {CAN_H}">
      <freejoint name="can"/>
      <geom name="can" class="object" type="cylinder" size="{CAN_R} {CAN_H}" mass="0.15" rgba="0.2 0.5 0.85 1"
            friction="1.2 0.02 0.001"/>
    </body>"""

    def randomize(self, rng: np.random.Generator) -> None:
        r = self.randomization
        pos = np.array([rng.uniform(*r["can_x"]), rng.uniform(*r["can_y"]), CAN_H])
        self.set_free_body("can", pos, np.array([1.0, 0.0, 0.0, 0.0]))

    def is_success(self) -> bool:
        return bool(self.data.body("can").xpos[2] > CAN_H + 0.08)

    def make_expert(self) -> HandLiftExpert:
        return HandLiftExpert(self)


class HandLiftExpert(WaypointExpert):
    def grasp_position(self) -> np.ndarray:
        """Where the palm closes around the can, from the can's current pose."""
        return claw_palm_position(self.task.body_pose("can")[0])

    def phases(self) -> list:
        rot = claw_rotation()
        grasp = self.grasp_position()
        above = grasp + [0.0, 0.0, 0.10]
        return [
            lambda: (above, rot, HAND_OPEN, 16),
            lambda: (grasp, rot, HAND_OPEN, 10),
            lambda: (grasp, rot, HAND_CLOSED, 8),
            lambda: (grasp, rot, HAND_CLOSED, 2),
            lambda: (grasp + [0.0, 0.0, 0.14], rot, HAND_CLOSED, 14),
            lambda: (grasp + [0.0, 0.0, 0.14], rot, HAND_CLOSED, 3),
        ]

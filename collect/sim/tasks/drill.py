"""`drill` (allegro): grasp a drill-shaped object by its barrel, lift it and touch a cube with the drill's tip.

The drill stands on its battery pack with the handle up and the barrel pointing +y. The hand takes the barrel in a
claw grasp from above (fingers beyond it, thumb in front), lifts the drill clear of the table and brings the bit's
tip against the cube, which sits on a pedestal. Randomization: drill x ∈ [0.47, 0.55], y ∈ [−0.16, −0.08];
pedestal x ∈ [0.47, 0.56], y ∈ [0.13, 0.19] (m). Success: the tip touches the cube while no part of the drill
touches the table (the drill is held in the air).
"""

from __future__ import annotations

import numpy as np

from dp3_toolkit.collect.sim.tasks.base import Task, WaypointExpert
from dp3_toolkit.collect.sim.tasks.hand_lift import HAND_CLOSED, HAND_OPEN, claw_palm_position, claw_rotation

BARREL_Z = 0.145
BARREL_R = 0.024
GRASP_Y = 0.02  # where along the barrel the hand takes it (drill frame): above the centre of mass
CUBE_HALF = 0.025
CUBE_Z = 0.20  # cube centre height
PEDESTAL_H = CUBE_Z - CUBE_HALF


class Drill(Task):
    name = "drill"
    robots = ("allegro",)
    description = "grasp a drill, lift it and touch the cube with its tip"
    default_max_steps = 110
    randomization = {
        "drill_x": [0.47, 0.55],
        "drill_y": [-0.16, -0.08],
        "cube_x": [0.47, 0.56],
        "cube_y": [0.13, 0.19],
    }

    def objects_xml(self) -> str:
        return f"""
    <body name="drill" pos="0.5 -0.12 0">
      <freejoint name="drill"/>
      <geom name="drill_battery" class="object" type="box" size="0.03 0.045 0.018" pos="0 0.01 0.018" mass="0.15"
            material="drill_dark"/>
      <geom name="drill_handle" class="object" type="cylinder" size="0.016 0.043" pos="0 0 0.078" mass="0.06"
            material="drill"/>
      <geom name="drill_barrel" class="object" type="cylinder" size="{BARREL_R} 0.0675" pos="0 0.0325 {BARREL_Z}"
            euler="1.5707963 0 0" mass="0.12" material="drill" friction="1.2 0.02 0.001"/>
      <geom name="drill_bit" class="object" type="cylinder" size="0.006 0.0225" pos="0 0.1225 {BARREL_Z}"
            euler="1.5707963 0 0" mass="0.01" material="drill_dark"/>
      <site name="drill_tip" pos="0 0.145 {BARREL_Z}" size="0.004" group="4"/>
    </body>
    <body name="pedestal" pos="0.5 0.16 0">
      <geom name="pedestal" class="object" type="box" size="0.03 0.03 {PEDESTAL_H / 2}" pos="0 0 {PEDESTAL_H / 2}"
            rgba="0.5 0.5 0.55 1"/>
    </body>
    <body name="cube" pos="0.5 0.16 {CUBE_Z}">
      <freejoint name="cube"/>
      <geom name="cube" class="object" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="0.2"
            rgba="0.85 0.15 0.12 1"/>
    </body>"""

    def assets_xml(self) -> str:
        return '<material name="drill" rgba="0.95 0.55 0.1 1"/><material name="drill_dark" rgba="0.15 0.15 0.15 1"/>'

    def randomize(self, rng: np.random.Generator) -> None:
        r = self.randomization
        ident = np.array([1.0, 0.0, 0.0, 0.0])
        self.set_free_body("drill", np.array([rng.uniform(*r["drill_x"]), rng.uniform(*r["drill_y"]), 0.0]), ident)
        cube = np.array([rng.uniform(*r["cube_x"]), rng.uniform(*r["cube_y"]), 0.0])
        self.model.body("pedestal").pos = cube
        self.set_free_body("cube", cube + [0.0, 0.0, CUBE_Z], ident)

    def on_reset(self) -> None:
        self._drill_geoms = self.body_geoms("drill")
        self._bit = {self.model.geom("drill_bit").id}
        self._cube = {self.model.geom("cube").id}
        self._table = {self.model.geom("table").id}

    def is_success(self) -> bool:
        if not hasattr(self, "_bit"):
            self.on_reset()
        held = not self.geoms_touch(self._drill_geoms, self._table) and self.data.body("drill").xpos[2] > 0.02
        return bool(held and self.geoms_touch(self._bit, self._cube))

    def make_expert(self) -> DrillExpert:
        return DrillExpert(self)


class DrillExpert(WaypointExpert):
    lift = 0.06

    def grasp_position(self) -> np.ndarray:
        """Where the palm closes on the barrel, from the drill's current pose."""
        drill, _ = self.task.body_pose("drill")
        return claw_palm_position(drill + [0.0, GRASP_Y, BARREL_Z])

    def phases(self) -> list:
        t = self.task
        rot = claw_rotation()
        grasp = self.grasp_position()
        lifted = grasp + [0.0, 0.0, self.lift]

        def to_cube(push: float):
            def phase():
                tip = t.data.site("drill_tip").xpos
                palm, _ = t.tcp_pose()
                cube = t.data.body("cube").xpos
                goal_tip = cube + [0.0, -CUBE_HALF + push, 0.0]
                return palm + (goal_tip - tip), rot, HAND_CLOSED, 10 if push < -0.02 else 4

            return phase

        return [
            lambda: (grasp + [0.0, 0.0, 0.10], rot, HAND_OPEN, 16),
            lambda: (grasp, rot, HAND_OPEN, 10),
            lambda: (grasp, rot, HAND_CLOSED, 8),
            lambda: (grasp, rot, HAND_CLOSED, 2),
            lambda: (lifted, rot, HAND_CLOSED, 10),
            to_cube(-0.03),
            to_cube(-0.01),
            to_cube(-0.005),
            to_cube(0.004),
            to_cube(0.008),
            to_cube(0.008),
        ]

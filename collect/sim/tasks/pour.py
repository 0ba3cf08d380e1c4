"""`pour` (gripper): pick up a bowl holding small balls, pour them into a container, set the bowl down beside it.

The bowl (r 5.5 cm, 6 cm walls of 12 segments) is grasped by its rim on the side away from the container, carried over the
container, tilted about the world x axis to pour, then turned upright while it is carried to the table beside the
container (on the bowl's side, 2 cm from the container) and released — the paper's "pick the bowl, pour, and place".

Randomization: bowl centre x ∈ [0.46, 0.56], y ∈ [−0.17, −0.11]; container centre x ∈ [0.46, 0.58],
y ∈ [0.11, 0.17] (m). Success: ≥ 80 % of the 8 balls inside the container, and the bowl upright (tilt < 15°) on the
table.

The expert never retraces its way: the bowl is set down at least 5.8 cm from where it was picked up (the two ranges
of y do not overlap), and every phase moves the tool, so no observation of the return leg repeats one of the way
out with a different next action — a policy that sees two frames could not tell those apart (a bowl put back where
it was picked up made the trained policy lift and lower the bowl at its start for the whole episode).
"""

from __future__ import annotations

import numpy as np

from dp3_toolkit.collect.rotations import rotvec_to_matrix
from dp3_toolkit.collect.sim.tasks.base import Task, WaypointExpert
from dp3_toolkit.collect.sim.tasks.lift import top_down

BOWL_R = 0.055
WALL_T = 0.004  # half thickness
WALL_H = 0.03  # half height
BASE_H = 0.004  # half thickness of the base disc
BALL_R = 0.01
N_BALLS = 8
N_WALL = 12
BOX_IN = 0.075  # container inner half size
BOX_H = 0.035  # container wall half height


class Pour(Task):
    name = "pour"
    robots = ("gripper",)
    description = "pour the balls from a bowl into a container and set the bowl down upright beside it"
    default_max_steps = 150
    randomization = {
        "bowl_x": [0.46, 0.56],
        "bowl_y": [-0.17, -0.11],
        "container_x": [0.46, 0.58],
        "container_y": [0.11, 0.17],
        "ball_jitter_m": 0.002,
    }

    def objects_xml(self) -> str:
        walls = []
        half_w = BOWL_R * np.tan(np.pi / N_WALL) + 0.001
        for i in range(N_WALL):
            a = 2 * np.pi * i / N_WALL
            walls.append(
                f'<geom class="object" type="box" size="{WALL_T} {half_w:.5f} {WALL_H}" '
                f'pos="{BOWL_R * np.cos(a):.5f} {BOWL_R * np.sin(a):.5f} {WALL_H + 0.002}" '
                f'euler="0 0 {a:.5f}" mass="0.008" material="bowl"/>'
            )
        balls = "".join(
            f"""
    <body name="ball{i}" pos="0 0 -1">
      <freejoint name="ball{i}"/>
      <geom name="ball{i}" class="object" type="sphere" size="{BALL_R}" mass="0.004" rgba="0.15 0.45 0.95 1"
            friction="0.6 0.005 0.0001" condim="3"/>
    </body>"""
            for i in range(N_BALLS)
        )
        cwalls = "".join(
            f'<geom class="object" type="box" size="{sx} {sy} {BOX_H}" pos="{px} {py} {BOX_H + 0.002}" mass="0.3" '
            f'material="container"/>'
            for (sx, sy, px, py) in [
                (0.004, BOX_IN + 0.008, BOX_IN + 0.004, 0),
                (0.004, BOX_IN + 0.008, -BOX_IN - 0.004, 0),
                (BOX_IN, 0.004, 0, BOX_IN + 0.004),
                (BOX_IN, 0.004, 0, -BOX_IN - 0.004),
            ]
        )
        return f"""
    <body name="bowl" pos="0.5 -0.14 0">
      <freejoint name="bowl"/>
      <geom name="bowl_base" class="object" type="cylinder" size="{BOWL_R + WALL_T} {BASE_H}" pos="0 0 {BASE_H}"
            mass="0.04" material="bowl"/>
      {"".join(walls)}
    </body>
    <body name="container" pos="0.5 0.14 0">
      <freejoint name="container"/>
      <geom name="container_base" class="object" type="box" size="{BOX_IN + 0.008} {BOX_IN + 0.008} 0.003"
            pos="0 0 0.003" mass="0.4" material="container"/>
      {cwalls}
    </body>{balls}"""

    def assets_xml(self) -> str:
        return '<material name="bowl" rgba="0.95 0.75 0.2 1"/><material name="container" rgba="0.3 0.65 0.35 1"/>'

    def randomize(self, rng: np.random.Generator) -> None:
        r = self.randomization
        bowl = np.array([rng.uniform(*r["bowl_x"]), rng.uniform(*r["bowl_y"]), 0.0])
        box = np.array([rng.uniform(*r["container_x"]), rng.uniform(*r["container_y"]), 0.0])
        ident = np.array([1.0, 0.0, 0.0, 0.0])
        self.set_free_body("bowl", bowl, ident)
        self.set_free_body("container", box, ident)
        ring = 0.026
        for i in range(N_BALLS):
            if i == 0:
                off = np.zeros(2)
            else:
                a = 2 * np.pi * (i - 1) / (N_BALLS - 1)
                off = ring * np.array([np.cos(a), np.sin(a)])
            off = off + rng.uniform(-r["ball_jitter_m"], r["ball_jitter_m"], 2)
            self.set_free_body(f"ball{i}", bowl + [off[0], off[1], 2 * BASE_H + BALL_R + 0.001], ident)

    def balls_in_container(self) -> int:
        c = self.data.body("container")
        rot = c.xmat.reshape(3, 3)
        n = 0
        for i in range(N_BALLS):
            local = rot.T @ (self.data.body(f"ball{i}").xpos - c.xpos)
            if abs(local[0]) < BOX_IN and abs(local[1]) < BOX_IN and -0.01 < local[2] < 2 * BOX_H + 0.01:
                n += 1
        return n

    def bowl_upright_on_table(self) -> bool:
        b = self.data.body("bowl")
        up = b.xmat.reshape(3, 3)[:, 2]
        return bool(up[2] > np.cos(np.deg2rad(15)) and b.xpos[2] < 0.01)

    def is_success(self) -> bool:
        return self.balls_in_container() >= int(np.ceil(0.8 * N_BALLS)) and self.bowl_upright_on_table()

    def make_expert(self) -> PourExpert:
        return PourExpert(self)


class PourExpert(WaypointExpert):
    tilt_deg = 125.0  # reached by the end of the tilt phase; the pour phase keeps turning, to tilt_deg + 10
    gap = 0.02  # between the container's outer wall and the set-down bowl's wall

    def phases(self) -> list:
        t = self.task
        bowl, _ = t.body_pose("bowl")
        box, _ = t.body_pose("container")
        grip = top_down(t, np.pi / 2)  # closing axis along world y, across the rim
        rim_dz = 2 * WALL_H - 0.013
        rim = bowl + [0.0, -BOWL_R, rim_dz]
        place = np.array([box[0], box[1] - (BOX_IN + 0.008) - self.gap - (BOWL_R + WALL_T), 0.0])
        place_rim = place + [0.0, -BOWL_R, rim_dz]
        open_, closed = 0.035, t.tool_low
        carry_z = 0.24
        pour_at = np.array([box[0], box[1] + 0.015, carry_z])

        def tilted(deg: float) -> np.ndarray:
            return rotvec_to_matrix(np.array([-np.deg2rad(deg), 0.0, 0.0])) @ grip

        return [
            lambda: (rim + [0, 0, 0.1], grip, open_, 12),
            lambda: (rim, grip, open_, 9),
            lambda: (rim, grip, closed, 5),
            lambda: (rim + [0, 0, 0.12], grip, closed, 8),
            lambda: (pour_at, grip, closed, 12),
            lambda: (pour_at, tilted(self.tilt_deg), closed, 14),
            lambda: (pour_at, tilted(self.tilt_deg + 10.0), closed, 6),
            lambda: (place_rim + [0, 0, 0.1], grip, closed, 14),
            lambda: (place_rim + [0, 0, 0.003], grip, closed, 8),
            lambda: (place_rim + [0, 0, 0.003], grip, open_, 4),
            lambda: (place_rim + [0, 0, 0.1], grip, open_, 6),
        ]

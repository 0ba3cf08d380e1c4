"""A Franka Hand–like parallel-jaw gripper: 0–80 mm opening, position-controlled, with a tool-centre site ``tcp``.

Both fingers slide on one tendon (their sum is the opening) and are held equal by a joint equality, so one actuator
commands the opening in metres. Pads are high-friction boxes so that a closed grasp holds a small object.
"""

from __future__ import annotations

import numpy as np

from dp3_toolkit.collect.sim.robots.panda import ToolParts

#: Mount rotation on the flange (−45° about z, as on the real Franka Hand) and the TCP offset along the flange axis.
MOUNT_QUAT: tuple[float, float, float, float] = (0.9238795, 0.0, 0.0, -0.3826834)
TCP_OFFSET: float = 0.1034
MAX_OPENING: float = 0.08
FINGER_JOINTS: tuple[str, ...] = ("finger_joint1", "finger_joint2")
ACTUATORS: tuple[str, ...] = ("gripper",)
HOME: np.ndarray = np.array([MAX_OPENING])


def gripper_parts() -> ToolParts:
    """The gripper's MJCF pieces; its root body ``hand`` mounts on the arm's flange."""
    finger = """
        <joint name="{j}" type="slide" axis="0 1 0" range="0 0.04" damping="8" armature="0.01"/>
        <geom class="finger" type="box" size="0.0105 0.006 0.023" pos="0 0.012 0.021" mass="0.015"/>
        <geom class="pad" name="{pad}" type="box" size="0.0095 0.003 0.0105" pos="0 0.003 0.045" mass="0.002"/>
    """
    defaults = """
    <default class="gripper">
      <geom contype="2" conaffinity="1" group="1" rgba="0.95 0.95 0.97 1"/>
      <default class="finger"><geom rgba="0.25 0.25 0.28 1"/></default>
      <default class="pad"><geom friction="1.5 0.02 0.001" condim="4" rgba="0.1 0.1 0.1 1" solref="0.004 1"/></default>
    </default>"""
    body = f"""
    <body name="hand" quat="{" ".join(map(str, MOUNT_QUAT))}" childclass="gripper" gravcomp="1">
      <geom type="box" size="0.022 0.1 0.027" pos="0 0 0.031" mass="0.63"/>
      <geom type="cylinder" size="0.045 0.004" pos="0 0 0.004" mass="0.1"/>
      <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.004" group="4"/>
      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">{finger.format(j="finger_joint1", pad="left_pad")}</body>
      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">{finger.format(j="finger_joint2", pad="right_pad")}</body>
    </body>"""
    sections = """
  <tendon>
    <fixed name="opening"><joint joint="finger_joint1" coef="1"/><joint joint="finger_joint2" coef="1"/></fixed>
  </tendon>
  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solimp="0.95 0.99 0.001" solref="0.005 1"/>
  </equality>"""
    actuators = f'<position name="gripper" tendon="opening" kp="1000" ctrlrange="0 {MAX_OPENING}" forcerange="-70 70"/>'
    return ToolParts(defaults=defaults, body=body, sections=sections, actuators=actuators)

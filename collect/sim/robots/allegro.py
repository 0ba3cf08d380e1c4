"""A mesh-free 16-DoF right Allegro hand (Wonik Robotics v3): real finger kinematics, joint ranges and link masses.

Body offsets, joint axes and ranges are the published Allegro v3 right-hand values; collision and visual geometry
are the same boxes and capsules. Fingertip sites sit where the vendor's URDF places its tip links (38.7 mm past the
distal joint, 54.3 mm for the thumb). The palm mounts 95 mm above the arm flange with the flange's −45° twist, so at
the arm's home pose its axes line up with the world's.
"""

from __future__ import annotations

import numpy as np

from dp3_toolkit.collect.sim.robots.panda import ToolParts

FINGERS: tuple[str, ...] = ("ff", "mf", "rf", "th")
JOINTS: tuple[str, ...] = tuple(f"{f}j{i}" for f in FINGERS for i in range(4))
ACTUATORS: tuple[str, ...] = tuple(f"{f}a{i}" for f in FINGERS for i in range(4))
TIP_SITES: tuple[str, ...] = tuple(f"{f}_tip" for f in FINGERS)
MOUNT_POS: tuple[float, float, float] = (0.0, 0.0, 0.095)
MOUNT_QUAT: tuple[float, float, float, float] = (0.9238795, 0.0, 0.0, -0.3826834)

_FINGER_RANGES = [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)]
_THUMB_RANGES = [(0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)]
#: Joint ranges (rad), in ``JOINTS`` order.
JOINT_RANGES: np.ndarray = np.array(_FINGER_RANGES * 3 + _THUMB_RANGES)
#: An open hand with the thumb swung into opposition: the pose a grasp starts from.
HOME: np.ndarray = np.array([0.0, 0.0, 0.0, 0.0] * 3 + [0.263, 0.0, 0.0, 0.0])

_FINGER_BASES = {
    "ff": ((0.0, 0.0435, -0.001542), (0.999048, -0.0436194, 0.0, 0.0)),
    "mf": ((0.0, 0.0, 0.0007), (1.0, 0.0, 0.0, 0.0)),
    "rf": ((0.0, -0.0435, -0.001542), (0.999048, 0.0436194, 0.0, 0.0)),
}
_BOX = "0.0098 0.01375"


def _finger(f: str) -> str:
    (pos, quat) = _FINGER_BASES[f]
    p = " ".join(map(str, pos))
    q = " ".join(map(str, quat))
    (r0, r1, r2, r3) = _FINGER_RANGES
    return f"""
      <body name="{f}_base" gravcomp="1" pos="{p}" quat="{q}">
        <joint name="{f}j0" axis="0 0 1" range="{r0[0]} {r0[1]}"/>
        <geom type="box" size="{_BOX} 0.0082" pos="0 0 0.0082" mass="0.0072"/>
        <body name="{f}_proximal" gravcomp="1" pos="0 0 0.0164">
          <joint name="{f}j1" range="{r1[0]} {r1[1]}"/>
          <geom type="box" size="{_BOX} 0.027" pos="0 0 0.027" mass="0.0273"/>
          <body name="{f}_medial" gravcomp="1" pos="0 0 0.054">
            <joint name="{f}j2" range="{r2[0]} {r2[1]}"/>
            <geom type="box" size="{_BOX} 0.0192" pos="0 0 0.0192" mass="0.0185"/>
            <body name="{f}_distal" gravcomp="1" pos="0 0 0.0384">
              <joint name="{f}j3" range="{r3[0]} {r3[1]}"/>
              <geom type="box" size="{_BOX} 0.008" pos="0 0 0.008" mass="0.0075"/>
              <body name="{f}_tip" gravcomp="1">
                <geom class="tip" type="capsule" size="0.012 0.01" pos="0 0 0.019" mass="0.0068"/>
                <site name="{f}_tip" pos="0 0 0.0387" size="0.003" group="4"/>
              </body>
            </body>
          </body>
        </body>
      </body>"""


def _thumb() -> str:
    (r0, r1, r2, r3) = _THUMB_RANGES
    return f"""
      <body name="th_base" gravcomp="1" pos="-0.0182 0.019333 -0.045987" quat="0.477714 -0.521334 -0.521334 -0.477714">
        <joint name="thj0" axis="-1 0 0" range="{r0[0]} {r0[1]}"/>
        <geom type="box" size="0.0179 0.017 0.02275" pos="-0.0179 0.009 0.0145" mass="0.0383"/>
        <body name="th_proximal" gravcomp="1" pos="-0.027 0.005 0.0399">
          <joint name="thj1" axis="0 0 1" range="{r1[0]} {r1[1]}"/>
          <geom type="box" size="{_BOX} 0.00885" pos="0 0 0.00885" mass="0.0072"/>
          <body name="th_medial" gravcomp="1" pos="0 0 0.0177">
            <joint name="thj2" range="{r2[0]} {r2[1]}"/>
            <geom type="box" size="{_BOX} 0.0257" pos="0 0 0.0257" mass="0.0225"/>
            <body name="th_distal" gravcomp="1" pos="0 0 0.0514">
              <joint name="thj3" range="{r3[0]} {r3[1]}"/>
              <geom type="box" size="{_BOX} 0.0157" pos="0 0 0.0157" mass="0.0163"/>
              <body name="th_tip" gravcomp="1">
                <geom class="tip" type="capsule" size="0.012 0.008" pos="0 0 0.035" mass="0.0068"/>
                <site name="th_tip" pos="0 0 0.0543" size="0.003" group="4"/>
              </body>
            </body>
          </body>
        </body>
      </body>"""


def allegro_parts(mount: bool = True) -> ToolParts:
    """The hand's MJCF pieces. With ``mount`` the palm sits at its flange offset; without, the palm is the origin."""
    pos = " ".join(map(str, MOUNT_POS)) if mount else "0 0 0"
    quat = " ".join(map(str, MOUNT_QUAT)) if mount else "1 0 0 0"
    actuators = "".join(
        f'<position class="allegro" name="{a}" joint="{j}" ctrlrange="{lo} {hi}"/>'
        for a, j, (lo, hi) in zip(ACTUATORS, JOINTS, JOINT_RANGES)
    )
    defaults = """
    <default class="allegro">
      <joint axis="0 1 0" damping="0.1" armature="0.01" frictionloss="0.001"/>
      <position kp="2.0" forcerange="-1.2 1.2"/>
      <geom contype="2" conaffinity="1" group="1" rgba="0.22 0.22 0.24 1" friction="1.2 0.02 0.001" condim="4"/>
      <default class="tip"><geom rgba="0.92 0.92 0.92 1" friction="1.5 0.02 0.001"/></default>
    </default>"""
    body = f"""
    <body name="palm" pos="{pos}" quat="{quat}" childclass="allegro" gravcomp="1">
      <geom type="box" size="0.0204 0.0565 0.0475" pos="-0.0093 0 -0.0475" mass="0.3514"/>
      <site name="tcp" size="0.004" group="4"/>
      <site name="wrist" pos="0 0 -0.095" size="0.004" group="4"/>
      {_finger("ff")}{_finger("mf")}{_finger("rf")}{_thumb()}
    </body>"""
    return ToolParts(defaults=defaults, body=body, actuators=actuators)


def hand_xml() -> str:
    """MJCF of the hand alone, palm at the origin (for tests and retargeting)."""
    p = allegro_parts(mount=False)
    return f"""<mujoco model="allegro_right">
  <compiler angle="radian" autolimits="true"/>
  <default>{p.defaults}</default>
  <worldbody>{p.body}</worldbody>
  <actuator>{p.actuators}</actuator>
</mujoco>"""

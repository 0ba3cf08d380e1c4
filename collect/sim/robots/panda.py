"""A mesh-free Franka Panda–like 7-DoF arm: the real link offsets, joint ranges, home pose and joint gains.

Kinematics follow Franka's published modified-DH chain (link offsets 0.333 / 0.316 / 0.0825 / 0.384 / 0.088 / 0.107 m).
Links are drawn and collide as capsules between successive joint origins; masses are Franka's published link masses.
Bodies are gravity-compensated, as the real robot's controller does. The tool mounts on the ``flange`` site.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARM_JOINTS: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
ARM_ACTUATORS: tuple[str, ...] = tuple(f"actuator{i}" for i in range(1, 8))

#: Joint ranges in radians (Franka datasheet).
JOINT_RANGES: np.ndarray = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ]
)

#: Franka's "ready" pose: the flange 0.59 m in front of the base, pointing down.
HOME: np.ndarray = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853])

# (child position in parent, child quaternion wxyz in parent, mass kg, link radius m)
_LINKS = [
    ((0.0, 0.0, 0.333), (1.0, 0.0, 0.0, 0.0), 4.97, 0.060),
    ((0.0, 0.0, 0.0), (1.0, -1.0, 0.0, 0.0), 0.65, 0.060),
    ((0.0, -0.316, 0.0), (1.0, 1.0, 0.0, 0.0), 3.23, 0.055),
    ((0.0825, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), 3.59, 0.055),
    ((-0.0825, 0.384, 0.0), (1.0, -1.0, 0.0, 0.0), 1.23, 0.050),
    ((0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), 1.67, 0.050),
    ((0.088, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), 0.74, 0.045),
]
_FLANGE = (0.0, 0.0, 0.107)
# Position gains (N·m/rad) and torque limits as on the real arm; damping is set for a ~25 ms time constant so that
# the arm settles within one 10 Hz control period.
_KP = (4500, 4500, 3500, 3500, 2000, 2000, 2000)
_KV = (120, 120, 90, 90, 50, 50, 50)
_TORQUE = (87, 87, 87, 87, 12, 12, 12)


def _fmt(v) -> str:
    return " ".join(f"{float(x):.7g}" for x in v)


@dataclass(frozen=True)
class ToolParts:
    """The MJCF pieces of a tool that mounts on the flange: default classes, the body tree, and top-level sections."""

    defaults: str = ""
    body: str = ""
    sections: str = ""
    actuators: str = ""


def arm_xml(model_name: str = "panda_arm", tool: ToolParts | None = None) -> str:
    """MJCF of the arm, base at the origin, with ``tool`` mounted in a frame at the ``flange`` site."""
    tool = tool or ToolParts()
    bodies = []
    closing = []
    for i, (pos, quat, mass, radius) in enumerate(_LINKS):
        nxt = _LINKS[i + 1][0] if i + 1 < len(_LINKS) else _FLANGE
        lo, hi = JOINT_RANGES[i]
        segment = (
            f'<geom class="arm" type="capsule" fromto="0 0 0 {_fmt(nxt)}" size="{radius}" mass="{mass}"/>'
            if np.linalg.norm(nxt) > 1e-9
            else f'<geom class="arm" type="sphere" size="{radius}" mass="{mass}"/>'
        )
        bodies.append(
            f'<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">'
            f'<joint name="joint{i + 1}" range="{lo} {hi}"/>'
            f"{segment}"
        )
        closing.append("</body>")
    flange_site = (
        f'<site name="flange" pos="{_fmt(_FLANGE)}" size="0.005" group="4"/>'
        f'<frame pos="{_fmt(_FLANGE)}">{tool.body}</frame>'
    )
    actuators = "".join(
        f'<position name="{a}" joint="{j}" kp="{kp}" kv="{kv}" ctrlrange="{lo} {hi}" forcerange="-{f} {f}"/>'
        for a, j, kp, kv, f, (lo, hi) in zip(ARM_ACTUATORS, ARM_JOINTS, _KP, _KV, _TORQUE, JOINT_RANGES)
    )
    return f"""<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="arm">
      <joint axis="0 0 1" armature="0.1" damping="1"/>
      <geom contype="2" conaffinity="1" rgba="0.92 0.92 0.95 1" group="1"/>
    </default>
    {tool.defaults}
  </default>
  <worldbody>
    <body name="link0" childclass="arm">
      <geom type="cylinder" size="0.07 0.06" pos="0 0 0.06" mass="2.9"/>
      {"".join(bodies)}{flange_site}{"".join(closing)}
    </body>
  </worldbody>
  {tool.sections}
  <actuator>{actuators}{tool.actuators}</actuator>
</mujoco>"""

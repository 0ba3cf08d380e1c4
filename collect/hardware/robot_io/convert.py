"""Unit and orientation conventions of the robot SDKs, converted to ours (metres, 3×3 rotation, base frame).

- franky (Franka): metres; orientation a quaternion in **x, y, z, w** order (``Affine(t, q).quaternion``).
- xarm-python-sdk (UFACTORY): **millimetres**; ``*_aa`` calls take an axis-angle (rotation vector) in radians with
  ``is_radian=True``; ``get_position`` gives roll, pitch, yaw about the fixed X, Y, Z axes (R = Rz·Ry·Rx),
  degrees by default. The gripper position is in pulses.
- ur-rtde (Universal Robots): metres and a rotation vector (rad): ``[x, y, z, rx, ry, rz]``.
"""

from __future__ import annotations

import numpy as np
from dp3_toolkit.collect.rotations import matrix_to_rotvec, rotvec_to_matrix

#: xArm Gripper: about 0 (closed) … 850 (open, 85 mm) pulses; opening in metres = pulses / this.
XARM_GRIPPER_PULSES_PER_M = 10_000.0


def quat_xyzw_to_matrix(q) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat_xyzw(R) -> np.ndarray:
    import mujoco

    wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, np.asarray(R, float).reshape(-1))
    return np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])


def from_xarm_aa(pose) -> tuple[np.ndarray, np.ndarray]:
    """``[x, y, z (mm), rx, ry, rz (rad)]`` → position (m), rotation."""
    p = np.asarray(pose, float)
    return p[:3] / 1000.0, rotvec_to_matrix(p[3:6])


def to_xarm_aa(position, rotation) -> list[float]:
    return [*(np.asarray(position, float) * 1000.0).tolist(), *matrix_to_rotvec(rotation).tolist()]


def from_xarm_rpy(pose, degrees: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``[x, y, z (mm), roll, pitch, yaw]`` (fixed X, Y, Z; degrees unless told) → position (m), rotation."""
    p = np.asarray(pose, float)
    r, pi, y = np.radians(p[3:6]) if degrees else p[3:6]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(pi), np.sin(pi), np.cos(y), np.sin(y)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return p[:3] / 1000.0, Rz @ Ry @ Rx


def from_ur(pose) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pose, float)
    return p[:3].copy(), rotvec_to_matrix(p[3:6])


def to_ur(position, rotation) -> list[float]:
    return [*np.asarray(position, float).tolist(), *matrix_to_rotvec(rotation).tolist()]

"""`SimCalibrationRig`: the simulated workcell with a ChArUco board, for calibrating against known ground truth.

Eye-to-hand: the board is a textured plate on the robot's hand, facing the task's fixed ``front`` camera.
Eye-in-hand: a ``wrist`` camera rides on the hand looking along the tool axis, and the board lies on the table.
The arm is placed kinematically (IK solution written to the joints, no physics), so each capture is exactly the
commanded pose; the flange pose handed to the solver is the TCP pose the robot reports. The scene has no task
objects. `ground_truth` is the transform the calibration should recover, read from the model.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from dp3_toolkit.collect.hardware.calibration import SETUPS, CharucoBoard
from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera
from dp3_toolkit.collect.errors import CalibrationError
from dp3_toolkit.collect.rotations import rotvec_to_matrix
from dp3_toolkit.collect.sim.tasks import TaskConfig, make_task
from dp3_toolkit.collect.sim.tasks.base import ROBOT_PREFIX

#: The boards the rig carries: small enough to ride on the hand, large enough to fill the wrist camera's view.
HAND_BOARD = CharucoBoard((6, 5), 0.035, 0.026, "DICT_4X4_50")
TABLE_BOARD = CharucoBoard((7, 5), 0.04, 0.03, "DICT_4X4_50")


class SimCalibrationRig:
    """Poses the simulated arm and renders what the calibration camera sees."""

    def __init__(self, setup: str, robot: str = "gripper", board: CharucoBoard | None = None, width: int = 640,
                 height: int = 480, task: str | None = None) -> None:
        if setup not in SETUPS:
            raise CalibrationError(f"unknown set-up {setup!r}; use one of {', '.join(SETUPS)}")
        self.setup = setup
        self.board = board or (HAND_BOARD if setup == "eye_to_hand" else TABLE_BOARD)
        self.task = make_task(task or ("lift" if robot == "gripper" else "hand_lift"), robot, TaskConfig(render=False))
        tcp = ROBOT_PREFIX + self.task.robot.roles.tcp_site
        probe = self.task.build_spec(objects=False).compile()
        hand_body = probe.body(probe.site_bodyid[probe.site(tcp).id]).name
        R_hand_tcp, p_hand_tcp = _site_in_body(probe, tcp)
        spec = self.task.build_spec(objects=False)
        img = self.board.image(px_per_square=160)
        tex = spec.add_texture(name="charuco", type=mujoco.mjtTexture.mjTEXTURE_2D, width=img.shape[1],
                               height=img.shape[0], nchannel=3)
        tex.data = np.repeat(img[:, :, None], 3, axis=2).tobytes()
        mat = spec.add_material(name="charuco")
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "charuco"
        half = [self.board.size[0] / 2, self.board.size[1] / 2, 0.002]
        home = self.task.home_rotation  # the TCP's world orientation at home: its z axis points down
        if setup == "eye_to_hand":
            # At home the plate sits 13 cm in front of the TCP (toward the camera, past the hand's own 10 cm) and
            # faces the camera, tilted up by its 36° elevation.
            e = math.radians(36.0)
            x, z = np.array([0.0, -1.0, 0.0]), np.array([math.cos(e), 0.0, math.sin(e)])
            R_tcp_board = home.T @ np.stack([x, np.cross(z, x), z], axis=1)
            p_tcp = home.T @ np.array([0.13, 0.0, 0.04])
            spec.body(hand_body).add_geom(
                name="charuco", type=mujoco.mjtGeom.mjGEOM_BOX, size=half, material="charuco", contype=0,
                conaffinity=0, pos=p_hand_tcp + R_hand_tcp @ p_tcp, quat=_quat(R_hand_tcp @ R_tcp_board))
            self.camera_name = "front"
        else:
            spec.worldbody.add_geom(name="charuco", type=mujoco.mjtGeom.mjGEOM_BOX, size=half, material="charuco",
                                    contype=0, conaffinity=0, pos=[0.47, 0.06, 0.002])  # under the camera
            # MuJoCo cameras look along their −z: this one looks along the TCP's +z (down at home), 6 cm off axis.
            R_cam_tcp = np.diag([1.0, -1.0, -1.0])
            spec.body(hand_body).add_camera(name="wrist", fovy=70.0, pos=p_hand_tcp + R_hand_tcp @ [0.06, 0.0, -0.05],
                                            quat=_quat(R_hand_tcp @ R_cam_tcp))
            self.camera_name = "wrist"
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._tcp = self.model.site(tcp).id
        self._arm_qadr = np.array([self.model.jnt_qposadr[self.model.joint(ROBOT_PREFIX + j).id]
                                   for j in self.task.robot.roles.arm_joints])
        self.camera = DepthCamera(self.model, self.camera_name, CameraConfig(width, height, rgb=True))
        self.width, self.height = width, height
        self.move(self.centre, self.task.home_rotation)

    @property
    def intrinsics(self) -> np.ndarray:
        return self.camera.intrinsics

    @property
    def centre(self) -> np.ndarray:
        """Where the TCP sits for the middle view."""
        return np.array([0.55, 0.0, 0.20]) if self.setup == "eye_to_hand" else np.array([0.47, 0.0, 0.38])

    def move(self, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Put the TCP at ``position``/``rotation`` (as near as IK reaches); returns the reached ``T_base_flange``."""
        self.task.ik.reset()
        q = self.task.ik.solve(np.asarray(position, float), np.asarray(rotation, float))
        self.data.qpos[self._arm_qadr] = q
        mujoco.mj_forward(self.model, self.data)
        return self.flange_pose()

    def flange_pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self._tcp].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self._tcp]
        return T

    def render(self) -> np.ndarray:
        """What the calibration camera sees now (RGB uint8)."""
        return self.camera.render_rgb(self.data)

    def ground_truth(self) -> np.ndarray:
        """The transform a calibration should find: ``T_base_camera`` or ``T_flange_camera``."""
        T_base_camera = self.camera.extrinsics(self.data)
        if self.setup == "eye_to_hand":
            return T_base_camera
        return np.linalg.inv(self.flange_pose()) @ T_base_camera

    def poses(self, n: int, seed: int = 0, tilt_deg: float = 20.0, reach: float = 0.05
              ) -> list[tuple[np.ndarray, np.ndarray]]:
        """``n`` TCP targets (position, rotation) around `centre`, tilted up to ``tilt_deg`` about random axes
        (``tilt_deg=0``: translations only — a degenerate calibration motion)."""
        rng = np.random.default_rng(seed)
        out = []
        for _ in range(n):
            pos = self.centre + rng.uniform(-reach, reach, 3)
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = math.radians(tilt_deg) * rng.uniform(0.5, 1.0)
            out.append((pos, rotvec_to_matrix(axis * angle) @ self.task.home_rotation))
        return out

    def close(self) -> None:
        self.camera.close()
        self.task.close()


def _site_in_body(model: mujoco.MjModel, site: str) -> tuple[np.ndarray, np.ndarray]:
    """A site's rotation and position in its body's frame."""
    s = model.site(site)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, s.quat)
    return R.reshape(3, 3), s.pos.copy()


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, float).reshape(-1))
    return q

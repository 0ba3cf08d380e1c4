"""The arm half of retargeting: the operator's wrist pose moves the end effector, with a clutch; mink solves the arm.

`WristMapper` turns wrist poses in the operator's frame (camera or headset) into end-effector targets in the robot's
base frame: the wrist's translation and rotation since the clutch last engaged are rotated into the robot frame
(``operator_to_robot``), the translation scaled (``workspace_scale``), and applied to where the end effector was at
that moment; the target is kept inside ``workspace``. Disengaging the clutch (or losing tracking) holds the robot;
re-engaging re-anchors, so the operator can reposition without moving the robot.

`ArmSolver` is a mink `FrameTask` on the end-effector frame of the arm-only model (fingers rigid), warm-started
from the previous solution, with joint limits and a posture pull toward the start pose.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from dp3_toolkit.retarget.config import RetargetConfig


class WristMapper:
    """Operator wrist pose → end-effector target; ``clutch(False)`` holds, ``clutch(True)`` re-anchors."""

    def __init__(self, config: RetargetConfig | None = None) -> None:
        self.config = config or RetargetConfig()
        self.m = np.asarray(self.config.operator_to_robot, dtype=float)
        self.engaged = True
        self._anchor: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    def clutch(self, engaged: bool) -> None:
        if engaged and not self.engaged:
            self._anchor = None
        self.engaged = bool(engaged)

    def release(self) -> None:
        """Forget the anchor (tracking lost): the next wrist pose re-anchors."""
        self._anchor = None

    def target(self, wrist_pose: np.ndarray | None, ee_pos: np.ndarray, ee_rot: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """End-effector target (position, 3×3 rotation); ``ee_pos``/``ee_rot`` is where the robot is now."""
        if not self.engaged or wrist_pose is None:
            return ee_pos.copy(), ee_rot.copy()
        wp = np.asarray(wrist_pose, dtype=float)
        if self._anchor is None:
            self._anchor = (wp[:3, 3].copy(), wp[:3, :3].copy(), ee_pos.copy(), ee_rot.copy())
        h_pos, h_rot, r_pos, r_rot = self._anchor
        m = self.m
        pos = r_pos + self.config.workspace_scale * (m @ (wp[:3, 3] - h_pos))
        rot = m @ (wp[:3, :3] @ h_rot.T) @ m.T @ r_rot
        if self.config.workspace is not None:
            lo, hi = (np.asarray(v, dtype=float) for v in self.config.workspace)
            pos = np.clip(pos, lo, hi)
        return pos, rot


class ArmSolver:
    """Arm joints that put the end-effector frame at a target pose (mink, arm-only model)."""

    def __init__(self, model: mujoco.MjModel, joints: tuple[str, ...], frame: str, frame_type: str,
                 iterations: int = 4, solver: str = "daqp") -> None:
        self.model = model
        self.joints = joints
        self._qadr = np.array([model.joint(j).qposadr[0] for j in joints])
        self.configuration = mink.Configuration(model)
        self.frame, self.frame_type = frame, frame_type
        self.task = mink.FrameTask(frame, frame_type, position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
        self.posture = mink.PostureTask(model, cost=1e-2)
        self.limits = [mink.ConfigurationLimit(model, gain=0.95)]
        self.iterations = iterations
        self.solver = solver
        self.reset()

    def reset(self, q: np.ndarray | None = None) -> None:
        full = self.model.qpos0.copy()
        if q is not None:
            full[self._qadr] = q
        self.configuration.update(full)
        self.posture.set_target(full)

    @property
    def q(self) -> np.ndarray:
        return self.configuration.q[self._qadr].copy()

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The end-effector frame's position and rotation at the current solution."""
        t = self.configuration.get_transform_frame_to_world(self.frame, self.frame_type)
        return t.translation().copy(), t.rotation().as_matrix().copy()

    def solve(self, pos: np.ndarray, rot: np.ndarray, iterations: int | None = None) -> np.ndarray:
        self.task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos))
        tasks = [self.task, self.posture]
        for _ in range(iterations or self.iterations):
            err = self.task.compute_error(self.configuration)
            if np.linalg.norm(err[:3]) < 2e-4 and np.linalg.norm(err[3:]) < 2e-3:
                break
            vel = mink.solve_ik(self.configuration, tasks, 1.0, self.solver, damping=1e-3, limits=self.limits)
            self.configuration.integrate_inplace(vel, 1.0)
        return self.q

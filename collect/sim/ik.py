"""`ArmIK`: the arm's inverse kinematics with mink — a TCP pose target to arm joint targets.

It solves on the robot's IK model (the arm's joints only; the tool is rigid there), so object free joints and tool
joints never enter the QP. Each call warm-starts from the previous solution, iterates a few damped steps with joint
limits, and keeps the redundant elbow near the home posture.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from dp3_toolkit.collect.sim.robots.base import Robot


class ArmIK:
    """Maps a TCP pose in the robot base frame to the arm's joint positions."""

    def __init__(
        self,
        robot: Robot,
        *,
        max_iters: int = 15,
        pos_tol: float = 5e-4,
        rot_tol: float = 5e-3,
        posture_cost: float = 1e-2,
        solver: str = "daqp",
    ) -> None:
        self.robot = robot
        self.model = robot.ik_spec().compile()
        self.configuration = mink.Configuration(self.model)
        self.home = np.asarray(robot.roles.arm_home, dtype=float)
        self.frame = mink.FrameTask(
            frame_name=robot.roles.tcp_site,
            frame_type="site",
            position_cost=1.0,
            orientation_cost=0.5,
            lm_damping=1e-3,
        )
        self.posture = mink.PostureTask(self.model, cost=posture_cost)
        self.posture.set_target(self.home)
        self.limits = [mink.ConfigurationLimit(self.model, gain=0.95)]
        self.max_iters = max_iters
        self.pos_tol = pos_tol
        self.rot_tol = rot_tol
        self.solver = solver
        self.configuration.update(self.home)

    def reset(self, q: np.ndarray | None = None) -> None:
        self.configuration.update(self.home if q is None else np.asarray(q, dtype=float))

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and rotation matrix for arm joints ``q`` (does not move the warm start)."""
        data = mujoco.MjData(self.model)
        data.qpos[:] = q
        mujoco.mj_kinematics(self.model, data)
        site = data.site(self.robot.roles.tcp_site)
        return site.xpos.copy(), site.xmat.reshape(3, 3).copy()

    def solve(self, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Arm joint positions that put the TCP at ``position`` with ``rotation`` (3×3), as close as reachable."""
        target = mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rotation), np.asarray(position, float))
        self.frame.set_target(target)
        tasks = [self.frame, self.posture]
        for _ in range(self.max_iters):
            err = self.frame.compute_error(self.configuration)
            if np.linalg.norm(err[:3]) < self.pos_tol and np.linalg.norm(err[3:]) < self.rot_tol:
                break
            vel = mink.solve_ik(self.configuration, tasks, dt=1.0, solver=self.solver, damping=1e-3, limits=self.limits)
            self.configuration.integrate_inplace(vel, 1.0)
        return self.configuration.q.copy()

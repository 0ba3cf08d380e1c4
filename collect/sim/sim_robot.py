"""`SimRobot`: the MuJoCo workcell behind the robot interface.

Commands set targets; each control period of physics (`tick`) moves the arm toward the latest ones exactly as a
task step does (IK once per TCP command, targets ramped over 60 % of the period). In-process and stepped by the
caller (``realtime=False``), the robot is deterministic — a `dp3-eval` rollout and a loop over this interface see
the same states. With ``realtime=True`` a thread ticks at the control rate on the wall clock whether or not
anything commands it, as a real controller does, so a slow or silent commander shows up as it would on hardware.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotState
from dp3_toolkit.collect.sim.tasks import TaskConfig, default_task, make_task


class SimRobot(RobotInterface):
    """The workcell's arm and tool. ``task`` picks the scene (default: the robot's short task); ``seed`` its
    placement; ``config`` the task settings (camera, control rate)."""

    def __init__(self, robot: str = "gripper", task: str | None = None, seed: int = 0,
                 config: TaskConfig | None = None, realtime: bool = False) -> None:
        self.task = make_task(task or default_task(robot), robot, config or TaskConfig(render=False))
        self._setup(seed, realtime)

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode of the task (objects placed from ``seed``), the arm at home, holding."""
        with self._lock:
            self.task.reset(seed=seed)
            self._q_target = self.task.arm_q()
            self._tool_target = self.task.agent_pos()[6:].astype(float)
            self.ticks = 0

    # ---- the interface -----------------------------------------------------------------------------------------
    @classmethod
    def from_task(cls, task, seed: int = 0, realtime: bool = False) -> SimRobot:
        """A robot on an existing task (e.g. one rebuilt from a checkpoint's dataset metadata)."""
        self = cls.__new__(cls)
        self.task = task
        self._setup(seed, realtime)
        return self

    def _setup(self, seed: int, realtime: bool) -> None:
        self.name = f"sim:{self.task.robot.name}"
        self.tool_kind = self.task.robot.kind
        self.tool_low, self.tool_high = self.task.tool_low.copy(), self.task.tool_high.copy()
        self.joint_names = (*self.task.robot.roles.arm_joints, *self.task.robot.roles.tool_joints)
        self.period = 1.0 / self.task.config.control_hz
        self._lock = threading.RLock()
        self.reset(seed)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        if realtime:
            self._running.set()
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()

    def state(self) -> RobotState:
        with self._lock:
            pos, rot = self.task.tcp_pose()
            d = self.task.data
            return RobotState(float(d.time), self.task.arm_q(), pos, rot, self.task.agent_pos()[6:].astype(float),
                              d.qpos[self.task._joint_qadr].astype(np.float32),
                              d.qvel[self.task._joint_dadr].astype(np.float32))

    def camera(self, name: str | None = None):
        """The task camera (or the one ``name`` d) as a `CameraSource` that renders under the robot's lock (safe
        beside `realtime`)."""
        from dp3_toolkit.collect.sim.sim_camera import MujocoCameraSource

        robot = self

        class _Locked(MujocoCameraSource):
            def _read(self):
                with robot._lock:
                    return super()._read()

        return _Locked(self.task, name)

    def command_tcp(self, position: np.ndarray, rotation: np.ndarray) -> None:
        with self._lock:
            self._q_target = self.task.ik.solve(np.asarray(position, float), np.asarray(rotation, float))

    def command_joints(self, q: np.ndarray) -> None:
        with self._lock:
            q = np.asarray(q, float)
            if q.shape != self._q_target.shape:
                raise ValueError(f"{len(self._q_target)} arm joint targets expected, got shape {q.shape}")
            self._q_target = q.copy()
            self.task.ik.reset(q)

    def command_tool(self, tool: np.ndarray) -> None:
        with self._lock:
            self._tool_target = np.clip(np.atleast_1d(np.asarray(tool, float)), self.task.tool_low,
                                        self.task.tool_high)

    def stop(self) -> None:
        with self._lock:
            self._q_target = self.task.arm_q()
            self._tool_target = self.task.agent_pos()[6:].astype(float)
            self.task.ik.reset(self._q_target)

    # ---- time -----------------------------------------------------------------------------------------------------
    def tick(self) -> None:
        """One control period of physics toward the latest targets (in-process, caller-stepped robots)."""
        with self._lock:
            self.task.drive(self._q_target, self._tool_target)
            self.task.steps += 1
            self.task.after_step()
            self.ticks += 1

    @property
    def targets(self) -> tuple[np.ndarray, np.ndarray]:
        """The arm joint and tool targets the robot is moving toward."""
        with self._lock:
            return self._q_target.copy(), self._tool_target.copy()

    def _loop(self) -> None:
        nxt = time.perf_counter()
        while self._running.is_set():
            self.tick()
            nxt += self.period
            delay = nxt - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                nxt = time.perf_counter()  # fell behind: do not try to catch up in a burst

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self.task.close()

"""`ProcessSimRobot`: the MuJoCo workcell in its own process, ticking on the wall clock — a robot that runs whether
or not anyone commands it, reached over a pipe, so a deployment loop meets the timing it would meet on hardware.

The server process owns a real-time `SimRobot` (and its task camera); the client forwards every call. If the
process dies (crash, ``kill``), the next call raises `RobotIOError` instead of hanging: a deployment loop stops
cleanly and decides what to keep.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
from typing import Any

import numpy as np
from dp3_toolkit.collect.hardware.camera_source import CameraFrame, CameraSource
from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError, RobotState

TIMEOUT = 5.0  # s without an answer: the robot process is considered gone


def _serve(conn, robot: str, task: str | None, config, seed: int) -> None:
    from dp3_toolkit.collect.sim.gl import choose_gl_backend

    choose_gl_backend()
    from dp3_toolkit.collect.sim.sim_robot import SimRobot
    from dp3_toolkit.collect.sim.tasks import TaskConfig

    sim = SimRobot(robot, task, seed=seed, config=config or TaskConfig(), realtime=True)
    camera = sim.camera() if sim.task.camera is not None else None
    camera_info = camera.info if camera is not None else {}
    conn.send(("ready", {"name": sim.name, "tool_kind": sim.tool_kind, "period": sim.period,
                         "max_steps": sim.task.max_steps, "home_rotation": sim.task.home_rotation,
                         "tool_low": sim.tool_low, "tool_high": sim.tool_high, "joint_names": sim.joint_names,
                         "crop": sim.task.crop.as_list(),
                         "camera_info": camera_info,
                         "metadata": {k: v for k, v in sim.task.metadata().items()
                                      if k in ("randomization", "mujoco_version")}}))
    while True:
        try:
            op, *args = conn.recv()
        except EOFError:
            break
        try:
            if op == "state":
                out: Any = sim.state()
            elif op == "tcp":
                out = sim.command_tcp(*args)
            elif op == "joints":
                out = sim.command_joints(*args)
            elif op == "tool":
                out = sim.command_tool(*args)
            elif op == "stop":
                out = sim.stop()
            elif op == "reset":
                out = sim.reset(*args)
            elif op == "success":
                with sim._lock:
                    out = bool(sim.task.is_success())
            elif op == "frame":
                f = camera.read()
                out = (f.depth, f.intrinsics, f.timestamp, f.color, f.extrinsics, f.index)
            elif op == "close":
                conn.send(("ok", None))
                break
            else:
                raise RobotIOError(f"unknown request {op!r}")
            conn.send(("ok", out))
        except Exception as exc:  # noqa: BLE001  (sent back to the caller, which raises it)
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
    sim.close()


class ProcessSimRobot(RobotInterface):
    """A real-time simulated robot in a child process: ``robot`` in ``task`` built with ``config`` (a `TaskConfig`;
    default: the task camera at 84×84)."""

    def __init__(self, robot: str = "gripper", task: str | None = None, config=None, seed: int = 0) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child, robot, task, config, seed), daemon=True)
        self.process.start()
        self._lock = threading.Lock()
        for _ in range(1200):  # up to 120 s: the child imports MuJoCo and builds the scene
            if self._conn.poll(0.1):
                break
            if not self.process.is_alive():
                raise RobotIOError(f"the simulated robot process exited while starting (code {self.process.exitcode})")
        else:
            self.process.kill()
            raise RobotIOError("the simulated robot process did not start within 120 s")
        kind, info = self._conn.recv()
        self.name, self.tool_kind = f"{info['name']} (process {self.process.pid})", info["tool_kind"]
        self.period, self.max_steps = info["period"], info["max_steps"]
        self.home_rotation = np.asarray(info["home_rotation"])
        self.tool_low, self.tool_high = np.asarray(info["tool_low"]), np.asarray(info["tool_high"])
        self.joint_names = tuple(info["joint_names"])
        self.crop = info["crop"]  # the task's crop box, (low, high)
        self._camera_info = {**info["camera_info"], "process": self.process.pid}
        self.task_metadata = info["metadata"]  # the task's randomization and MuJoCo version, for datasets

    def _call(self, op: str, *args: Any) -> Any:
        with self._lock:
            try:
                self._conn.send((op, *args))
                if not self._conn.poll(TIMEOUT):
                    raise RobotIOError(f"the simulated robot process (pid {self.process.pid}) did not answer "
                                       f"{op!r} within {TIMEOUT:.0f} s")
                status, out = self._conn.recv()
            except (EOFError, BrokenPipeError, ConnectionResetError, OSError) as exc:
                raise RobotIOError(f"the simulated robot process (pid {self.process.pid}) is gone "
                                   f"(exit code {self.process.exitcode}): {type(exc).__name__}") from None
        if status == "error":
            raise RobotIOError(f"the simulated robot refused {op!r}: {out}")
        return out

    def state(self) -> RobotState:
        return self._call("state")

    def command_tcp(self, position: np.ndarray, rotation: np.ndarray) -> None:
        self._call("tcp", np.asarray(position, float), np.asarray(rotation, float))

    def command_joints(self, q: np.ndarray) -> None:
        self._call("joints", np.asarray(q, float))

    def command_tool(self, tool: np.ndarray) -> None:
        self._call("tool", np.asarray(tool, float))

    def stop(self) -> None:
        self._call("stop")

    def reset(self, seed: int | None = None) -> None:
        self._call("reset", seed)

    def is_success(self) -> bool:
        return bool(self._call("success"))

    def camera(self) -> CameraSource:
        robot = self

        class _Remote(CameraSource):
            info = robot._camera_info  # the task camera's, as in process (kind "mujoco", its name)

            def _read(self) -> CameraFrame:
                return CameraFrame(*robot._call("frame"))

        return _Remote()

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self._call("close")
            except RobotIOError:
                pass
            self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()

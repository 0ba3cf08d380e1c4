"""`RobotTask`: a robot interface and a camera presented as a task — what `dp3-collect` records on a real arm.

`LiveCollector` drives tasks; a built-in task is the simulator in this process. `RobotTask` offers the same surface
over any `RobotInterface` behind the safety layer (`SafeRobot`) and a `CameraSource`, so keyboard and hand-tracking
teleop record a real Franka, xArm or UR arm — or the simulated workcell in its own real-time process, which is how
this path is tested — into the layout the simulated tasks write. Each control tick `observe` reads the newest camera
frame and the robot state, places the frame's points in the base frame (the calibration, or the frame's own
extrinsics), processes the cloud with the dataset's `PointCloudConfig`, and builds ``agent_pos`` exactly as a
simulated task does (TCP position, TCP rotation vector relative to ``home_rotation``, tool). `step` commands the
action's TCP pose and tool and returns at once: time passes in the collector's loop, as it does on hardware.
Success comes from the robot's detector where it has one (the simulated workcell); on hardware the operator's save
key marks it. `reset` drives the arm back to where the session started (rate-limited by the safety layer).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import numpy as np

from dp3_toolkit.collect.sim.camera import CameraConfig
from dp3_toolkit.collect.hardware.camera_rig import MAX_SKEW, CameraRig
from dp3_toolkit.collect.hardware.camera_source import (CameraFrame, CameraSource, camera_metadata, cameras_metadata,
                                                        frame_points, merge_points)
from dp3_toolkit.collect.errors import CameraSourceError, WorkcellError
from dp3_toolkit.collect.hardware.robot_io.base import RobotIOError, RobotState
from dp3_toolkit.collect.hardware.robot_io.safety import SafeRobot
from dp3_toolkit.collect.rotations import matrix_to_rotvec, rotvec_to_matrix
from dp3_toolkit.collect.sim.tasks.base import TaskConfig
from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY, CropBox, PointCloudConfig, PointCloudProcessor

EE_NAMES = ("ee_x", "ee_y", "ee_z", "ee_rx", "ee_ry", "ee_rz")


@dataclass(frozen=True)
class _Roles:
    arm_joints: tuple[str, ...]
    tool_joints: tuple[str, ...]


@dataclass(frozen=True)
class RobotInfo:
    """What the collector and the session log read about the robot (a built-in task's `Robot` offers the same)."""

    name: str
    kind: str
    roles: _Roles


class RobotTask:
    """``robot`` (already behind `SafeRobot`) recorded with ``camera``.

    ``extrinsics(state, frame)`` gives a frame's camera-to-base transform (None: the frame's own, as a simulated
    camera reports it). ``reset_scene(seed)`` re-places a simulated scene (None on hardware: the operator does);
    ``detector()`` says whether the task succeeded (None: the operator decides). ``home_rotation`` is the
    reference of the recorded rotation vectors (default: the TCP orientation when the session starts);
    ``processing`` the cloud settings (default: FPS to ``num_points`` inside ``crop``), ``extra_metadata`` dataset
    attributes to add (e.g. the simulated scene's randomization).

    Several cameras: ``camera`` (and ``extrinsics``, ``camera_spec``, ``calibration``, ``calibration_path``) given
    as lists, one entry per camera. Their frames are matched by timestamp (`CameraRig`, at most ``max_camera_skew``
    seconds apart; the skew is recorded per frame as ``camera_skew``), each placed by its own pose and the points
    processed together once; the first camera's depth is ``depth``, the others' ``depth_cam1``, ``depth_cam2``, ….
    """

    realtime = True  # the collector reads a fresh observation at the start of every tick
    model = data = None  # no MuJoCo scene to draw in the browser

    def __init__(self, name: str, robot: SafeRobot, camera: CameraSource | list[CameraSource], *, crop: CropBox,
                 control_hz: float = 10.0, num_points: int = 1024, robot_name: str | None = None,
                 extrinsics: Callable[[RobotState, CameraFrame], np.ndarray] | None | list = None,
                 home_rotation: np.ndarray | None = None, reset_scene: Callable[[int | None], None] | None = None,
                 detector: Callable[[], bool] | None = None, max_steps: int = 600, rgb: bool = False,
                 camera_spec: str = "", calibration: Any = None, calibration_path: str | None = None,
                 processing: PointCloudConfig | None = None, extra_metadata: dict[str, Any] | None = None,
                 max_camera_skew: float = MAX_SKEW) -> None:
        if not isinstance(robot, SafeRobot):
            raise WorkcellError("RobotTask records through the safety layer: wrap the robot in SafeRobot")
        cams = list(camera) if isinstance(camera, (list, tuple)) else [camera]
        n = len(cams)

        def each(v: Any) -> list:
            out = list(v) if isinstance(v, (list, tuple)) else [v] * n if n == 1 or v in (None, "") else None
            if out is None or len(out) != n:
                raise WorkcellError(f"{n} cameras need one extrinsics, spec and calibration each")
            return out

        self.name, self.safe, self.cameras = name, robot, cams
        self.camera = cams[0]
        self._extrinsics, self.reset_scene, self.detector = each(extrinsics), reset_scene, detector
        self.extrinsics = self._extrinsics[0]
        self.crop, self.max_steps, self.steps, self.seed = crop, max_steps, 0, None
        self._specs, self._cals, self._cal_paths = each(camera_spec), each(calibration), each(calibration_path)
        self.camera_spec, self.calibration, self.calibration_path = self._specs[0], self._cals[0], self._cal_paths[0]
        #: the cameras' names in the dataset: the first one's depth is ``depth``, the others' ``depth_<name>``
        self.camera_names = ["cam0", *(f"cam{i}" for i in range(1, n))]
        self.rig = CameraRig(cams, self.camera_names, max_camera_skew) if n > 1 else None
        state = robot.state()
        n_tool = len(np.atleast_1d(state.tool))
        self.tool_low = np.asarray(robot.tool_low, float).reshape(-1)
        self.tool_high = np.asarray(robot.tool_high, float).reshape(-1)
        if len(self.tool_low) != n_tool:
            raise WorkcellError(f"robot {robot.name} reports {n_tool} tool value(s) but a tool range of "
                                f"{len(self.tool_low)}")
        kind = robot.tool_kind
        tool_names = ("gripper_opening",) if kind == "gripper" and n_tool == 1 else tuple(
            robot.joint_names[-n_tool:] if n_tool and len(robot.joint_names) >= n_tool else
            (f"tool_{i}" for i in range(n_tool)))
        self.state_names = self.action_names = (*EE_NAMES, *tool_names)
        n_arm = len(state.joint_pos)
        names = tuple(robot.joint_names)
        arm = names[:n_arm] if len(names) >= n_arm else tuple(f"joint_{i}" for i in range(n_arm))
        tool_joints = names[n_arm:] if len(names) > n_arm else tool_names
        self.robot = RobotInfo(robot_name or robot.name.split(":")[0], "hand" if kind == "hand" else "gripper",
                               _Roles(arm, tool_joints))
        for cam, spec in zip(cams, self._specs):
            peeked = cam.peek()
            if peeked is None:
                raise CameraSourceError(f"camera {spec or cam.info.get('kind', '')!r} delivered no frame")
            if rgb and peeked.color is None:
                raise CameraSourceError(f"camera {spec!r} gives no colour on the depth grid: drop --rgb")
        first = self.camera.peek()
        self.config = TaskConfig(control_hz=control_hz, num_points=num_points, crop=crop, render=False,
                                 camera=CameraConfig(first.depth.shape[1], first.depth.shape[0], rgb=rgb))
        self.pointcloud = PointCloudProcessor(processing or PointCloudConfig(num_points=num_points, crop=crop))
        self.extra_metadata = dict(extra_metadata or {})
        self._start = (state.tcp_position.copy(), state.tcp_rotation.copy(), np.atleast_1d(state.tool).copy())
        self.home_rotation = np.asarray(home_rotation if home_rotation is not None else state.tcp_rotation, float)
        self._state = state
        self._obs: dict[str, np.ndarray] | None = None

    # ---- the task surface ----------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A new episode: the simulated scene re-placed from ``seed``, or on hardware the arm driven back to where
        the session started (the operator re-arranges the objects)."""
        self.seed = seed
        self.steps = 0
        with self.safe.pause_watchdog():  # however long the scene takes to re-place
            if self.safe.stopped_by is not None:
                self.safe.release()
            if self.reset_scene is not None:
                self.reset_scene(seed)
                self.safe.stop()  # the next TCP step starts from the measured (reset) pose
            else:
                self._go_to_start()
            return self.observe(), self._info()

    def pause_watchdog(self) -> AbstractContextManager[None]:
        """Hold the robot, the watchdog waiting, while the caller writes an episode or waits for the operator."""
        return self.safe.pause_watchdog()

    def _go_to_start(self, timeout: float = 20.0) -> None:
        pos, rot, tool = self._start
        period = 1.0 / self.config.control_hz
        t_end = time.monotonic() + timeout
        while True:
            s = self.safe.state()
            angle = float(np.linalg.norm(matrix_to_rotvec(rot @ s.tcp_rotation.T)))
            if np.linalg.norm(s.tcp_position - pos) < 0.005 and angle < np.radians(2.0):
                return
            if time.monotonic() > t_end:
                raise RobotIOError(f"the arm did not return to the session's start pose within {timeout:.0f} s "
                                   f"(still {1e3 * np.linalg.norm(s.tcp_position - pos):.0f} mm away)")
            self.safe.command_tcp(pos, rot)
            if len(tool):
                self.safe.command_tool(tool)
            time.sleep(period)

    def observe(self) -> dict[str, np.ndarray]:
        """The newest frame (of every camera, matched by timestamp) and robot reading as a simulated task's
        observation."""
        skew = None
        if self.rig is None:
            frames = [self.camera.read()]
        else:
            matched = self.rig.read()
            frames = matched.frames if matched is not None else [None]
            skew = matched.skew if matched is not None else None
        if any(f is None for f in frames):
            raise CameraSourceError(f"camera {', '.join(self._specs)!r} stopped delivering frames")
        s = self.safe.state()
        self._state = s
        parts = []
        for frame, ext, spec in zip(frames, self._extrinsics, self._specs):
            T = ext(s, frame) if ext is not None else frame.extrinsics
            if T is None:
                raise CameraSourceError(f"camera {spec!r} has no pose in the base frame: pass --calibration")
            parts.append(frame_points(frame, T, False))
        points, colors = merge_points(parts)
        frame = frames[0]
        tool = np.atleast_1d(s.tool).astype(float)
        joints = s.joints if s.joints is not None else np.concatenate([s.joint_pos, tool])
        vel = s.joint_vel if s.joint_vel is not None else np.zeros(len(joints))
        obs = {"agent_pos": self.agent_pos(s), "joint_pos": np.asarray(joints, np.float32),
               "joint_vel": np.asarray(vel, np.float32), "depth": frame.depth,
               "point_cloud": self.pointcloud(points, colors)}
        if self.config.camera.rgb:
            obs["rgb"] = frame.color
        for name, f in zip(self.camera_names[1:], frames[1:]):
            obs[f"depth_{name}"] = f.depth
            if self.config.camera.rgb:
                obs[f"rgb_{name}"] = f.color
        if skew is not None:
            obs["camera_skew"] = np.float32(skew)
        self._obs = obs
        return obs

    def agent_pos(self, s: RobotState | None = None) -> np.ndarray:
        s = s or self._state
        rv = matrix_to_rotvec(s.tcp_rotation @ self.home_rotation.T)
        return np.concatenate([s.tcp_position, rv, np.atleast_1d(s.tool)]).astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Command ``action`` (absolute TCP pose and tool, the dataset's layout) and return without waiting."""
        action = np.asarray(action, float).reshape(-1)
        if action.shape != (len(self.action_names),) or not np.isfinite(action).all():
            raise WorkcellError(f"action must be {len(self.action_names)} finite values {self.action_names}, got "
                                f"{action}")
        self.safe.command_tcp(action[:3], rotvec_to_matrix(action[3:6]) @ self.home_rotation)
        if len(action) > 6:
            self.safe.command_tool(action[6:])
        self.steps += 1
        success = self.is_success()
        return self._obs, float(success), False, False, self._info(success)

    def is_success(self) -> bool:
        return bool(self.detector()) if self.detector is not None else False

    @property
    def has_detector(self) -> bool:
        return self.detector is not None

    def _info(self, success: bool | None = None) -> dict[str, Any]:
        return {"success": self.is_success() if success is None else success, "seed": self.seed,
                "step": self.steps}

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self._state.tcp_position.copy(), self._state.tcp_rotation.copy()

    def tool_q(self) -> np.ndarray:
        return np.atleast_1d(self._state.tool).astype(float)

    def pose_action(self, pos: np.ndarray, rot: np.ndarray, tool: np.ndarray) -> np.ndarray:
        rv = matrix_to_rotvec(np.asarray(rot) @ self.home_rotation.T)
        return np.concatenate([pos, rv, np.atleast_1d(tool)[: len(self.tool_low)]]).astype(np.float64)

    def metadata(self) -> dict[str, Any]:
        """The dataset attributes, in the keys a simulated task writes (what the trainer and deployment check)."""
        return {
            "task": self.name,
            "robot": self.robot.name,
            "robot_spec": self.safe.name,
            "control_hz": self.config.control_hz,
            "action_mode": "absolute",
            "camera": camera_metadata(self.camera, self.camera_spec, self.calibration, self.calibration_path),
            **({"cameras": self._cameras_metadata()} if self.rig is not None else {}),
            "crop_box": self.crop.as_list(),
            "num_points": self.config.num_points,
            "point_channels": self.pointcloud.config.channels,
            PROCESSING_KEY: self.pointcloud.config.to_record(),
            "state_names": list(self.state_names),
            "action_names": list(self.action_names),
            "joint_names": [*self.robot.roles.arm_joints, *self.robot.roles.tool_joints],
            "home_rotation": self.home_rotation.tolist(),
            "tool_range": [self.tool_low.tolist(), self.tool_high.tolist()],
            "safety": {"workspace": [list(v) for v in self.safe.limits.workspace],
                       "max_tcp_speed": self.safe.limits.max_tcp_speed,
                       "watchdog": self.safe.limits.watchdog},
            "randomization": {},
            **self.extra_metadata,
        }

    def _cameras_metadata(self) -> list[dict[str, Any]]:
        return cameras_metadata(self.cameras, self._specs, self.camera_names, self._cals, self._cal_paths)

    def close(self) -> None:
        try:
            self.safe.stop()
        except RobotIOError:
            pass  # the robot is gone; nothing left to stop
        for cam in self.cameras:
            cam.close()
        self.safe.close()

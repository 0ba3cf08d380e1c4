"""`Task`: one tabletop workcell scene (robot, table, objects, camera) with a Gymnasium-style API.

A task owns the MuJoCo model and data, the camera, the point-cloud processor and the arm IK. Actions are absolute
targets in the layout of ``agent_pos`` — TCP position (m, robot base frame = world), TCP rotation vector relative to
the robot's home TCP orientation (``R = exp(r) · R_home``, world frame), then the tool (gripper opening in m, or 16
hand joint targets in rad) — or, with ``action_mode="delta"``, offsets from the current ``agent_pos``. Each control
step runs IK once and several physics sub-steps, ramping the joint targets over the first 60 % of the period.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, ClassVar

import mujoco
import numpy as np

from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera
from dp3_toolkit.collect.hardware.camera_source import CameraSource, camera_metadata, frame_points as _frame_points
from dp3_toolkit.collect.errors import CalibrationError, CameraSourceError, UnknownTaskError, WorkcellError
from dp3_toolkit.collect.sim.ik import ArmIK
from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY, CropBox, PointCloudConfig, PointCloudProcessor
from dp3_toolkit.collect.sim.robots import Robot, get_robot
from dp3_toolkit.collect.rotations import look_at_xyaxes, matrix_to_rotvec, rotvec_to_matrix

if TYPE_CHECKING:
    from dp3_toolkit.collect.hardware.calibration import Calibration

ROBOT_PREFIX = "robot/"


@dataclass(frozen=True)
class TaskSnapshot:
    """A task's state at one moment (`Task.snapshot`), opaque to callers: put it back with `Task.restore`."""

    data: mujoco.MjData
    ik_q: np.ndarray
    q_cmd: np.ndarray
    tool_cmd: np.ndarray
    steps: int


@dataclass(frozen=True)
class TaskConfig:
    """Settings shared by every task. ``crop=None`` uses the task's default crop box."""

    control_hz: float = 10.0
    camera: CameraConfig = field(default_factory=CameraConfig)
    num_points: int = 1024
    crop: CropBox | None = None
    use_rgb_cloud: bool = False
    voxel_size: float | None = None
    outlier_neighbors: int = 0
    outlier_std: float = 2.0
    fps: str = "kdline"
    action_mode: str = "absolute"
    max_steps: int | None = None
    physics_dt: float = 0.002
    render: bool = True
    terminate_on_success: bool = True
    #: A real camera instead of the simulated one (`hardware.cameras.open_camera`: ``realsense``, ``realsense:SERIAL``,
    #: ``realsense-file:PATH``), placed in the base frame by ``calibration`` (a dp3-calibrate file).
    camera_source: str | None = None
    calibration: str | None = None
    camera_filters: tuple[str, ...] = ()
    #: The workcell cameras whose clouds are fused into ``point_cloud`` (`CAMERAS`): ``("front",)``, or
    #: ``("front", "side")`` where the tool hides the object from the front. The first one's depth is ``depth``,
    #: the others' ``depth_<name>``.
    cameras: tuple[str, ...] = ("front",)

    def __post_init__(self) -> None:
        if not (self.control_hz > 0) or self.control_hz > 1.0 / self.physics_dt:
            raise WorkcellError(
                f"control_hz must be in (0, {1.0 / self.physics_dt:g}] (one physics step of {self.physics_dt} s "
                f"at most per control step), got {self.control_hz!r}"
            )
        if self.action_mode not in ("absolute", "delta"):
            raise WorkcellError(f"action_mode must be 'absolute' or 'delta', got {self.action_mode!r}")
        if self.max_steps is not None and self.max_steps <= 0:
            raise WorkcellError(f"max_steps must be positive, got {self.max_steps!r}")
        if self.camera_source and not self.calibration:
            raise WorkcellError(f"the real camera {self.camera_source!r} needs a calibration file (dp3-calibrate) "
                                f"so that its clouds are in the robot base frame: pass --calibration calib.json")
        if self.use_rgb_cloud and not self.camera.rgb:
            object.__setattr__(self, "camera", replace(self.camera, rgb=True))
        cams = tuple(self.cameras)
        object.__setattr__(self, "cameras", cams)
        unknown = [c for c in cams if c not in CAMERAS]
        if not cams or unknown or len(set(cams)) != len(cams):
            raise WorkcellError(f"cameras must be distinct names of the workcell's cameras ({', '.join(CAMERAS)}), "
                                f"got {', '.join(cams) or 'none'}")
        if self.camera_source and len(cams) > 1:
            raise WorkcellError(f"a real camera ({self.camera_source!r}) replaces the simulated one; it cannot be fused "
                                f"with the simulated cameras {', '.join(cams[1:])}")


#: The workcell's cameras: ``front`` faces the robot across the table; ``side`` looks from the robot's left, where
#: the front camera sees the back of the tool.
CAMERAS: tuple[str, ...] = ("front", "side")


class Task(ABC):
    """Base class of the built-in tasks. Subclasses describe objects, randomization, success and an expert."""

    name: ClassVar[str]
    robots: ClassVar[tuple[str, ...]]
    description: ClassVar[str] = ""
    default_max_steps: ClassVar[int] = 100
    default_crop: ClassVar[CropBox] = CropBox((0.2, -0.4, 0.005), (0.9, 0.4, 0.6))
    camera_pos: ClassVar[tuple[float, float, float]] = (1.0, 0.0, 0.48)
    camera_target: ClassVar[tuple[float, float, float]] = (0.5, 0.0, 0.1)
    camera_fovy: ClassVar[float] = 58.0
    side_camera_pos: ClassVar[tuple[float, float, float]] = (0.45, 0.5, 0.75)
    side_camera_target: ClassVar[tuple[float, float, float]] = (0.52, -0.05, 0.05)
    randomization: ClassVar[dict[str, Any]] = {}

    def __init__(self, robot: str | Robot = "gripper", config: TaskConfig | None = None) -> None:
        self.robot = robot if isinstance(robot, Robot) else get_robot(robot)
        if self.robot.name not in self.robots and self.robot.kind not in self.robots:
            raise UnknownTaskError(
                f"task {self.name!r} is for robot {' or '.join(self.robots)}, not {self.robot.name!r}"
            )
        self.config = config or TaskConfig()
        self.max_steps = self.config.max_steps or self.default_max_steps
        self.crop = self.config.crop or self.default_crop
        self.model = self._build_model()
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.n_substeps = max(1, int(round(1.0 / (self.config.control_hz * self.model.opt.timestep))))
        r = self.robot.roles
        jid = lambda n: self.model.joint(ROBOT_PREFIX + n).id  # noqa: E731
        self._arm_qadr = np.array([self.model.jnt_qposadr[jid(j)] for j in r.arm_joints])
        self._arm_dadr = np.array([self.model.jnt_dofadr[jid(j)] for j in r.arm_joints])
        self._tool_qadr = np.array([self.model.jnt_qposadr[jid(j)] for j in r.tool_joints], dtype=int)
        self._tool_dadr = np.array([self.model.jnt_dofadr[jid(j)] for j in r.tool_joints], dtype=int)
        self._arm_act = np.array([self.model.actuator(ROBOT_PREFIX + a).id for a in r.arm_actuators])
        self._tool_act = np.array([self.model.actuator(ROBOT_PREFIX + a).id for a in r.tool_actuators])
        self._tool_state = np.asarray(r.tool_state, dtype=float)
        self._joint_qadr = np.concatenate([self._arm_qadr, self._tool_qadr])  # full joint state, arm then tool
        self._joint_dadr = np.concatenate([self._arm_dadr, self._tool_dadr])
        self._tcp = self.model.site(ROBOT_PREFIX + r.tcp_site).id
        self.tool_low, self.tool_high = self.model.actuator_ctrlrange[self._tool_act].T.copy()
        self.ik = ArmIK(self.robot)
        _, self.home_rotation = self.ik.forward(np.asarray(r.arm_home))
        self.camera: DepthCamera | None = None  # the first of `cameras`: what one-camera callers draw and check
        self.cameras: list[DepthCamera] = []
        self.external: CameraSource | None = None  # a real camera, when the config names one
        self.calibration: Calibration | None = None
        if self.config.render and not self.config.camera_source:
            self.cameras = [DepthCamera(self.model, name, self.config.camera) for name in self.config.cameras]
            self.camera = self.cameras[0]
        # the fixed cameras' description, kept for the metadata after the renderers are closed
        self._camera_specs = [
            {"name": c.camera_name, "width": self.config.camera.width, "height": self.config.camera.height,
             "intrinsics": c.intrinsics.tolist(), "extrinsics": c.extrinsics(self.data).tolist(),
             "depth_key": "depth" if i == 0 else f"depth_{c.camera_name}"} for i, c in enumerate(self.cameras)]
        self.pointcloud = PointCloudProcessor(
            PointCloudConfig(
                num_points=self.config.num_points,
                crop=self.crop,
                use_rgb=self.config.use_rgb_cloud,
                voxel_size=self.config.voxel_size,
                outlier_neighbors=self.config.outlier_neighbors,
                outlier_std=self.config.outlier_std,
                fps=self.config.fps,
            )
        )
        if self.config.render and self.config.camera_source:
            self._open_external()
        self.rng = np.random.default_rng()
        self.seed: int | None = None
        self.steps = 0
        self._q_cmd = np.asarray(r.arm_home, dtype=float)
        self._tool_cmd = np.asarray(r.tool_home, dtype=float)

    # ---- what subclasses provide ------------------------------------------------------------------------------
    @abstractmethod
    def objects_xml(self) -> str:
        """MJCF worldbody elements (bodies, geoms) of the task's objects."""

    def assets_xml(self) -> str:
        return ""

    @abstractmethod
    def randomize(self, rng: np.random.Generator) -> None:
        """Place the objects for a new episode (write ``self.data.qpos``)."""

    @abstractmethod
    def is_success(self) -> bool:
        """Whether the current state satisfies the task's success condition."""

    @abstractmethod
    def make_expert(self) -> Expert:
        """A scripted expert for this task, acting in the task's action space."""

    # ---- scene ------------------------------------------------------------------------------------------------
    def _scene_xml(self, objects: bool = True) -> str:
        xy = " ".join(f"{v:.6f}" for v in look_at_xyaxes(np.array(self.camera_pos), np.array(self.camera_target)))
        pos = " ".join(map(str, self.camera_pos))
        side_xy = " ".join(f"{v:.6f}" for v in look_at_xyaxes(np.array(self.side_camera_pos),
                                                              np.array(self.side_camera_target)))
        side = " ".join(map(str, self.side_camera_pos))
        return f"""<mujoco model="dp3_{self.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{self.config.physics_dt}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <map znear="0.01" zfar="20"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <statistic extent="1.5" center="0.45 0 0.2"/>
  <default>
    <default class="object">
      <geom contype="1" conaffinity="3" condim="4" friction="1.0 0.01 0.001" solref="0.004 1"/>
    </default>
  </default>
  <asset>
    <material name="table" rgba="0.55 0.42 0.3 1"/>
    {self.assets_xml()}
  </asset>
  <worldbody>
    <light pos="0.6 0.3 1.8" dir="-0.2 -0.1 -1" directional="true" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="box" pos="0 0 -0.81" size="4 4 0.05" rgba="0.35 0.36 0.38 1" contype="1" conaffinity="3"/>
    <geom name="table" type="box" size="0.62 0.75 0.02" pos="0.42 0 -0.02" material="table"
          contype="1" conaffinity="3" friction="0.8 0.005 0.0001"/>
    <camera name="front" pos="{pos}" xyaxes="{xy}" fovy="{self.camera_fovy}"/>
    <camera name="side" pos="{side}" xyaxes="{side_xy}" fovy="{self.camera_fovy}"/>
    {self.objects_xml() if objects else ""}
  </worldbody>
</mujoco>"""

    def build_spec(self, objects: bool = True) -> mujoco.MjSpec:
        """The workcell's MuJoCo spec — table, camera, the robot under ``robot/`` and (unless ``objects=False``)
        the task's objects — for callers that add to the scene before compiling (e.g. a calibration board)."""
        spec = mujoco.MjSpec.from_string(self._scene_xml(objects))
        frame = spec.worldbody.add_frame(pos=[0.0, 0.0, 0.0])
        spec.attach(self.robot.spec(), prefix=ROBOT_PREFIX, frame=frame)
        return spec

    def _build_model(self) -> mujoco.MjModel:
        return self.build_spec().compile()

    # ---- Gymnasium-style API ------------------------------------------------------------------------------------
    @property
    def action_names(self) -> tuple[str, ...]:
        return self.robot.action_names

    @property
    def state_names(self) -> tuple[str, ...]:
        """The layout of ``agent_pos`` (what a policy's state input must match)."""
        return self.robot.state_names

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode. A seed makes the object placement (and so the whole episode) reproducible."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.seed = int(seed)
        mujoco.mj_resetData(self.model, self.data)
        r = self.robot.roles
        self.data.qpos[self._arm_qadr] = r.arm_home
        tool_home = np.asarray(r.tool_home, dtype=float)
        if len(self._tool_qadr):
            self.data.qpos[self._tool_qadr] = np.linalg.pinv(self._tool_state) @ tool_home
        self.data.ctrl[self._arm_act] = r.arm_home
        self.data.ctrl[self._tool_act] = tool_home
        self.randomize(self.rng)
        mujoco.mj_forward(self.model, self.data)
        for _ in range(int(0.2 / self.model.opt.timestep)):  # let objects settle on the table
            mujoco.mj_step(self.model, self.data)
        self.ik.reset(np.asarray(r.arm_home))
        self._q_cmd = np.asarray(r.arm_home, dtype=float).copy()
        self._tool_cmd = tool_home.copy()
        self.steps = 0
        self.on_reset()
        return self.observe(), self._info()

    def scene_vector(self, seed: int) -> np.ndarray:
        """Where in its randomization ``reset(seed)`` would place the scene: each range declared in
        `randomization` (``name: [low, high]``) as the drawn value's position in it, 0…1, in declaration order.
        Leaves the simulation reset (call `reset` before stepping)."""
        ranges = {k: tuple(v) for k, v in self.randomization.items() if isinstance(v, (list, tuple)) and len(v) == 2}
        draws = _DrawRecorder(np.random.default_rng(seed), ranges)
        mujoco.mj_resetData(self.model, self.data)
        self.randomize(draws)
        missing = [k for k in ranges if k not in draws.values]
        if missing:
            raise WorkcellError(f"task {self.name!r} declares randomization ranges {missing} that randomize() does "
                                f"not draw with rng.uniform(low, high)")
        return np.array([draws.values[k] for k in ranges], dtype=float)

    def on_reset(self) -> None:
        """Hook for subclasses that track state across an episode."""

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply one action for one control period; returns obs, reward, terminated, truncated, info."""
        action = np.asarray(action, dtype=float).reshape(-1)
        if action.shape != (self.action_dim,):
            raise WorkcellError(f"action must have {self.action_dim} values {self.action_names}, got {action.shape}")
        if not np.isfinite(action).all():
            raise WorkcellError("action contains NaN or inf")
        self.apply(action)
        success = self.is_success()
        terminated = bool(success and self.config.terminate_on_success)
        truncated = bool(self.steps >= self.max_steps and not terminated)
        return self.observe(), float(success), terminated, truncated, self._info(success)

    def apply(self, action: np.ndarray) -> None:
        """The physics of one `step` (IK, one control period, the step count), without rendering or checks."""
        pos, rot, tool = self._targets(np.asarray(action, dtype=float).reshape(-1))
        self.drive(self.ik.solve(pos, rot), tool)
        self.steps += 1
        self.after_step()

    def snapshot(self) -> TaskSnapshot:
        """Everything an episode continues from: the whole `MjData` (state, controls, warm start and the
        quantities derived from them), the IK's configuration, the last targets and the step count. After
        `restore`, the same actions give the same states bit for bit — a look-ahead in a copy of the episode.
        A subclass that keeps its own state across steps (`after_step`) adds it here."""
        return TaskSnapshot(copy.copy(self.data), self.ik.configuration.q.copy(), np.array(self._q_cmd, float),
                            np.array(self._tool_cmd, float), self.steps)

    def restore(self, snap: TaskSnapshot) -> None:
        """Put back a `snapshot` of this task (the same `MjData` object, so cameras and robots keep theirs)."""
        mujoco.mj_copyData(self.data, self.model, snap.data)
        self.ik.configuration.update(snap.ik_q)
        self._q_cmd, self._tool_cmd, self.steps = snap.q_cmd.copy(), snap.tool_cmd.copy(), snap.steps

    def drive(self, q_target: np.ndarray, tool: np.ndarray) -> None:
        """One control period of physics toward arm joint targets ``q_target`` and tool targets ``tool`` (clipped
        to the tool's range): the targets ramp from the previous ones over the first 60 % of the period, then
        hold. `step` is IK plus this; `SimRobot` drives the workcell with it."""
        tool = np.clip(np.asarray(tool, dtype=float), self.tool_low, self.tool_high)
        q_target = np.asarray(q_target, dtype=float)
        q_prev, tool_prev = self._q_cmd, self._tool_cmd
        n = self.n_substeps
        ramp = max(1, int(0.6 * n))  # reach the new targets within the period, then let the arm settle
        for i in range(1, ramp + 1):
            a = i / ramp
            self.data.ctrl[self._arm_act] = q_prev + a * (q_target - q_prev)
            self.data.ctrl[self._tool_act] = tool_prev + a * (tool - tool_prev)
            mujoco.mj_step(self.model, self.data)
        if n > ramp:  # targets reached: hold them for the rest of the period in one call
            mujoco.mj_step(self.model, self.data, nstep=n - ramp)
        self._q_cmd, self._tool_cmd = q_target, tool

    def after_step(self) -> None:
        """Hook for subclasses that track state across steps (e.g. whether an object was ever lifted)."""

    def _targets(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos, rotvec, tool = action[:3], action[3:6], action[6:]
        if self.config.action_mode == "delta":
            cur = self.agent_pos()
            pos = cur[:3] + pos
            rot = rotvec_to_matrix(rotvec) @ rotvec_to_matrix(cur[3:6]) @ self.home_rotation
            return pos, rot, cur[6:] + tool
        return pos, rotvec_to_matrix(rotvec) @ self.home_rotation, tool

    # ---- a real camera ------------------------------------------------------------------------------------------
    def _open_external(self) -> None:
        from dp3_toolkit.collect.hardware.calibration import Calibration
        from dp3_toolkit.collect.hardware.cameras import open_camera

        cal = Calibration.load(self.config.calibration)
        fixed = cal.camera_to_base() if cal.setup == "eye_to_hand" else None
        src = open_camera(self.config.camera_source, fixed, self.config.camera_filters)
        first = src.peek()
        if first is None:
            src.close()
            raise CameraSourceError(f"camera {self.config.camera_source!r} delivered no frame")
        h, w = first.depth.shape
        if (w, h) != (cal.width, cal.height) or not np.allclose(first.intrinsics, cal.intrinsics, rtol=0.01, atol=0.5):
            src.close()
            raise CalibrationError(
                f"calibration {self.config.calibration} was made for a {cal.width}×{cal.height} image with "
                f"fx {cal.intrinsics[0, 0]:.1f}, fy {cal.intrinsics[1, 1]:.1f}, but camera "
                f"{self.config.camera_source!r} delivers depth on a {w}×{h} grid with fx {first.intrinsics[0, 0]:.1f}, "
                f"fy {first.intrinsics[1, 1]:.1f}: calibrate that stream (dp3-calibrate) or record at the "
                f"calibrated resolution and alignment")
        if self.config.camera.rgb and first.color is None:
            src.close()
            raise CameraSourceError(f"camera {self.config.camera_source!r} gives no colour on the depth grid (no "
                                    f"colour stream, or alignment off): drop --rgb or record colour")
        self.external, self.calibration, self._external_frames = src, cal, 0

    def _observe_external(self, obs: dict[str, np.ndarray]) -> None:
        frame = self.external.read()
        if frame is None:
            raise CameraSourceError(f"camera {self.config.camera_source!r}: the recording ended after "
                                    f"{self._external_frames} frames")
        self._external_frames += 1
        pos, rot = self.tcp_pose()
        flange = np.eye(4)
        flange[:3, :3], flange[:3, 3] = rot, pos
        T = self.calibration.camera_to_base(flange)
        obs["depth"] = frame.depth
        if self.config.camera.rgb:
            obs["rgb"] = frame.color
        obs["point_cloud"] = self.pointcloud(*_frame_points(frame, T, self.pointcloud.config.use_rgb))

    # ---- observation --------------------------------------------------------------------------------------------
    def arm_q(self) -> np.ndarray:
        """The arm's joint positions, in the robot's ``arm_joints`` order."""
        return self.data.qpos[self._arm_qadr].copy()

    def tool_q(self) -> np.ndarray:
        """The tool's joint positions, in the robot's ``tool_joints`` order."""
        return self.data.qpos[self._tool_qadr].copy()

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self._tcp].copy(), self.data.site_xmat[self._tcp].reshape(3, 3).copy()

    def agent_pos(self) -> np.ndarray:
        """Measured TCP position, TCP rotation vector (relative to home orientation) and tool state."""
        pos, rot = self.tcp_pose()
        rv = matrix_to_rotvec(rot @ self.home_rotation.T)
        tool = self._tool_state @ self.data.qpos[self._tool_qadr] if len(self._tool_qadr) else np.zeros(0)
        return np.concatenate([pos, rv, tool]).astype(np.float32)

    def pose_action(self, pos: np.ndarray, rot: np.ndarray, tool: np.ndarray) -> np.ndarray:
        """The absolute action that commands TCP ``pos``/``rot`` (3×3) and ``tool``."""
        rv = matrix_to_rotvec(np.asarray(rot) @ self.home_rotation.T)
        return np.concatenate([pos, rv, np.atleast_1d(tool)]).astype(np.float64)

    def observe(self) -> dict[str, np.ndarray]:
        obs = {
            "agent_pos": self.agent_pos(),
            "joint_pos": self.data.qpos[self._joint_qadr].astype(np.float32),
            "joint_vel": self.data.qvel[self._joint_dadr].astype(np.float32),
        }
        if self.external is not None:
            self._observe_external(obs)
        elif self.cameras:
            points, colors = [], []
            for i, cam in enumerate(self.cameras):
                suffix = "" if i == 0 else f"_{cam.camera_name}"
                depth = cam.render_depth(self.data)
                p, valid = cam.backproject(depth, cam.extrinsics(self.data))
                points.append(p[valid])
                if self.config.camera.rgb:
                    rgb = cam.render_rgb(self.data)
                    obs["rgb" + suffix] = rgb
                    colors.append(rgb.reshape(-1, 3)[valid])
                obs["depth" + suffix] = depth
            # every camera's points in the base frame, cropped, voxelized and sampled together once
            obs["point_cloud"] = self.pointcloud(np.concatenate(points) if len(points) > 1 else points[0],
                                                 (np.concatenate(colors) if len(colors) > 1 else colors[0])
                                                 if colors else None)
        return obs

    def _info(self, success: bool | None = None) -> dict[str, Any]:
        return {"success": self.is_success() if success is None else success, "seed": self.seed, "step": self.steps}

    # ---- metadata for datasets ----------------------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        """What a dataset needs to interpret and regenerate this task's observations."""
        cam: dict[str, Any] = {"name": self.config.cameras[0], "width": self.config.camera.width,
                               "height": self.config.camera.height}
        if self._camera_specs:
            cam["intrinsics"] = self._camera_specs[0]["intrinsics"]
            cam["extrinsics"] = self._camera_specs[0]["extrinsics"]
        if self.external is not None:
            cam = camera_metadata(self.external, self.config.camera_source, self.calibration, self.config.calibration)
        joint_names = [*self.robot.roles.arm_joints, *self.robot.roles.tool_joints]
        extra: dict[str, Any] = {}
        if len(self._camera_specs) > 1:  # every camera, in fusion order: the first is ``camera`` (depth ``depth``)
            extra["cameras"] = [dict(c) for c in self._camera_specs]
        return {
            "task": self.name,
            "robot": self.robot.name,
            "control_hz": self.config.control_hz,
            "action_mode": self.config.action_mode,
            "camera": cam,
            "crop_box": self.crop.as_list(),
            "num_points": self.config.num_points,
            "point_channels": self.pointcloud.config.channels,
            PROCESSING_KEY: self.pointcloud.config.to_record(),
            "state_names": list(self.state_names),
            "action_names": list(self.action_names),
            "joint_names": joint_names,
            "home_rotation": self.home_rotation.tolist(),
            "randomization": self.randomization,
            "mujoco_version": mujoco.__version__,
            **extra,
        }

    def close(self) -> None:
        for cam in self.cameras:
            cam.close()
        self.cameras = []
        self.camera = None
        if self.external is not None:
            self.external.close()
            self.external = None

    def __enter__(self) -> Task:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- helpers for subclasses ---------------------------------------------------------------------------------
    def set_free_body(self, joint: str, pos: np.ndarray, quat: np.ndarray) -> None:
        adr = self.model.jnt_qposadr[self.model.joint(joint).id]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = quat

    def body_pose(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        b = self.data.body(body)
        return b.xpos.copy(), b.xmat.reshape(3, 3).copy()

    def geoms_touch(self, geoms_a: set[int], geoms_b: set[int]) -> bool:
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            if (c.geom1 in geoms_a and c.geom2 in geoms_b) or (c.geom2 in geoms_a and c.geom1 in geoms_b):
                return True
        return False

    def body_geoms(self, *bodies: str) -> set[int]:
        ids = {self.model.body(b).id for b in bodies}
        return {g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in ids}


class _DrawRecorder:
    """A random generator that notes every scalar ``uniform(low, high)`` draw over a declared range, as its
    position in that range (for `Task.scene_vector`); other draws pass through unrecorded."""

    def __init__(self, rng: np.random.Generator, ranges: dict[str, tuple[float, float]]) -> None:
        self.rng = rng
        self.ranges = ranges
        self.values: dict[str, float] = {}

    def uniform(self, low=0.0, high=1.0, size=None):
        v = self.rng.uniform(low, high, size)
        if size is None:
            for key, (lo, hi) in self.ranges.items():
                if key not in self.values and (low, high) == (lo, hi):
                    self.values[key] = (float(v) - lo) / (hi - lo)
                    break
        return v

    def __getattr__(self, name: str):
        return getattr(self.rng, name)


class Expert(ABC):
    """A scripted demonstrator: reads the task's privileged state, returns actions in the task's action space."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self.done = False

    def reset(self) -> None:
        self.done = False

    @abstractmethod
    def act(self) -> np.ndarray:
        """The next absolute action; sets ``done`` once the demonstration is over."""


class WaypointExpert(Expert):
    """An expert that moves through phases; each phase computes its goal when it starts (from the current state)
    and is interpolated over its number of control steps with a smooth profile."""

    def phases(self) -> list:
        """A list of callables ``() -> (position, rotation 3×3, tool, steps)``."""
        raise NotImplementedError

    def reset(self) -> None:
        super().reset()
        self.retries: list[int] = [0]
        self._phases = self.phases()
        self._k = -1
        pos, rot = self.task.tcp_pose()
        self._goal = (pos, rot, np.asarray(self.task._tool_cmd, dtype=float))
        self._start = self._goal
        self._n = 0
        self._i = 0

    def resume(self, tolerance: float = 0.03, start: np.ndarray | None = None, phase: int | None = None) -> int:
        """Take over from the current state, mid-episode: plan the phases from the scene as it is now and continue at
        the phase whose path the TCP is nearest (the segment into that phase's goal, with the tool open or closed as
        that phase wants it), so a held object is not let go and a reached pose not redone; a tool closed on nothing
        opens and grasps again. ``start`` is where the
        episode's TCP began (the plan's first point; default: where it is now). A TCP further than ``tolerance`` m
        from that path first goes back to the segment's first waypoint (the phase before: e.g. the approach pose
        above the object) rather than cutting across to the path near the object. ``phase`` continues at that
        phase instead, one of `retries`: the chosen phase, then the earlier ones that want the tool as it is now,
        nearest first (backing off to try again: e.g. the approach pose above an object the grasp missed). Returns
        the phase it continues at."""
        self.reset()
        pos, _ = self.task.tcp_pose()
        tool = np.asarray(self.task._tool_cmd, dtype=float)
        lo, hi = np.asarray(self.task.tool_low, float), np.asarray(self.task.tool_high, float)
        goals = [phase() for phase in self._phases]

        def unit(v) -> np.ndarray:  # a tool command as a share of each joint's range
            return (np.atleast_1d(np.asarray(v, float)) - lo) / np.maximum(hi - lo, 1e-9)

        # the tool's state is the nearest of the postures the phases command (open, grasp, ...): the side of the
        # range's midpoint would not do for a hand whose grasp closes some joints and opens others
        postures = [unit(g[2]) for g in goals]
        now = postures[int(np.argmin([np.linalg.norm(q - unit(tool)) for q in postures]))]

        def rms(a: np.ndarray, b: np.ndarray) -> float:
            return float(np.sqrt(np.mean((a - b) ** 2)))

        def as_now(k: int) -> bool:  # phase k wants the tool as it is now
            return rms(postures[k], now) < 0.05

        # a grasp that closed on nothing: the fingers reached their command (an object in them stops them short:
        # 0.09-0.55 of the range on the built-in tasks, against under 0.001 with nothing in them, bench/stand_in.py),
        # so the grasp starts again with the tool as the first phase wants it instead of lifting an empty hand
        measured = unit(self.task.agent_pos()[-len(lo):])
        if not as_now(0) and rms(measured, unit(tool)) < 0.03:
            now = postures[0]

        points = [np.asarray(start, float) if start is not None else self._start[0]] + [np.asarray(g[0], float)
                                                                                        for g in goals]
        best, best_d = 0, np.inf
        for k in range(len(goals)):
            if not as_now(k):
                continue
            a, b = points[k], points[k + 1]
            ab = b - a
            t = float(np.clip(np.dot(pos - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
            d = float(np.linalg.norm(a + t * ab - pos))
            if d < best_d:
                best, best_d = k, d
        if best_d > tolerance and best > 0 and as_now(best - 1):
            best -= 1  # back to the segment's first waypoint, the tool as it is
        self.retries = [best]
        while self.retries[-1] > 0 and as_now(self.retries[-1] - 1):
            self.retries.append(self.retries[-1] - 1)
        if phase is not None:
            if phase not in self.retries:
                raise ValueError(f"phase {phase} does not continue from here (the tool as it is now): {self.retries}")
            best = phase
        self._phases = self.phases()  # fresh callables: the goals are computed again when each phase starts
        self._k = best - 1
        return best

    def act(self) -> np.ndarray:
        if self._i >= self._n:
            self._k += 1
            if self._k >= len(self._phases):
                self.done = True
                return self.task.pose_action(*self._goal)
            self._start = self._goal
            pos, rot, tool, n = self._phases[self._k]()
            self._goal = (np.asarray(pos, float), np.asarray(rot, float), np.atleast_1d(np.asarray(tool, float)))
            self._n, self._i = max(1, int(n)), 0
        self._i += 1
        a = self._i / self._n
        s = a * a * (3.0 - 2.0 * a)  # smoothstep
        p0, r0, t0 = self._start
        p1, r1, t1 = self._goal
        pos = p0 + s * (p1 - p0)
        rot = rotvec_to_matrix(s * matrix_to_rotvec(r1 @ r0.T)) @ r0
        tool = t0 + s * (t1 - t0)
        if self._k == len(self._phases) - 1 and self._i >= self._n:
            self.done = True
        return self.task.pose_action(pos, rot, tool)

"""`DatasetViewer`: a viser app that browses every episode of a DP3 dataset — ours or the official code's.

Opening is lazy: only metadata and ``episode_ends`` are read, then the selected episode is loaded into memory in
one read per key, so frame changes during playback cost no storage access. The scene shows the frame's cloud
(coloured by height or stored RGB), the crop box and camera frustum from the metadata, and the robot posed by the
recorded joint state when the dataset names a built-in robot; the panel shows the depth (and RGB) image and plots
of state and action over the episode (time in seconds) with a marker at the current frame.

Planned chunks: with a checkpoint (``dp3-view DATASET --policy CHECKPOINT``) the viewer asks the policy for the chunk
it would plan at the current frame — from that frame's observation window, exactly as deployment builds it — and
draws it beside the recorded actions: the planned TCP path (orange) and the recorded actions' TCP path over the same
frames (green) in 3-D, and dashed planned values in the action plot. Rollouts recorded by ``dp3-eval --record``
carry the chunk each step executed (``data/plan``), which is drawn the same way without a checkpoint.

Hotkeys (chosen not to clash with the viewer's W/A/S/D/Q/E and arrow camera keys): N next frame, P previous
frame, space play/pause, J / K previous / next episode.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import mujoco
import numpy as np
import viser
import viser.uplot as uplot

from dp3_toolkit.collect.sim.robots import get_robot, list_robots
from dp3_toolkit.collect.sim.scene3d import (
    CloudView,
    MujocoView,
    add_camera_frustum,
    add_crop_box,
    crop_box_segments,
    depth_to_rgb,
    frame_workcell,
    matrix_to_wxyz,
)
from dp3_toolkit.dataset import interventions
from dp3_toolkit.dataset.pointcloud import CropBox, PointCloudProcessor, backproject, processing_from_attrs
from dp3_toolkit.dataset.store import Dataset
from dp3_toolkit.dataset.tools import moving_camera_pose

SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")
_COLORS = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#46f0f0", "#f032e6", "#bcf60c",
           "#008080", "#9a6324", "#800000", "#808000", "#000075", "#808080"]


class RobotPoser:
    """Forward kinematics of a built-in robot from recorded joint positions (names from the dataset)."""

    def __init__(self, robot_name: str, joint_names: list[str]) -> None:
        self.robot = get_robot(robot_name)
        self.model = self.robot.spec().compile()
        self.data = mujoco.MjData(self.model)
        self.qadr = []
        for j in joint_names:
            jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, j)
            self.qadr.append(self.model.jnt_qposadr[jid] if jid >= 0 else -1)
        self.qadr = np.array(self.qadr)

    def pose(self, joint_pos: np.ndarray) -> mujoco.MjData:
        ok = self.qadr >= 0
        self.data.qpos[self.qadr[ok]] = np.asarray(joint_pos)[: len(self.qadr)][ok]
        mujoco.mj_kinematics(self.model, self.data)
        return self.data


def _polyline(points: np.ndarray) -> np.ndarray:
    """(K, 3) points → the (K − 1, 2, 3) line segments joining them in order."""
    p = np.asarray(points, np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


class DatasetViewer:
    def __init__(self, dataset: Dataset, server: viser.ViserServer, policy: Any = None, calibration: Any = None,
                 calibration_path: str | None = None) -> None:
        """``policy``: an optional `dp3_toolkit.policy.deploy.Policy` whose planned chunks are drawn;
        ``calibration``: a `Calibration` that places the camera instead of the dataset's metadata."""
        self.ds = dataset
        self.server = server
        self.attrs = dataset.attrs
        self.calibration = calibration
        if calibration is not None:  # the file's camera pose replaces the recording's, for this view only
            cam = {**(self.attrs.get("camera") or {})}
            cam.pop("extrinsics", None)
            cam.pop("T_flange_camera", None)
            cam.setdefault("intrinsics", calibration.intrinsics.tolist())
            cam.setdefault("width", calibration.width)
            cam.setdefault("height", calibration.height)
            if calibration.setup == "eye_to_hand":
                cam["extrinsics"] = calibration.camera_to_base().tolist()
            else:
                cam["T_flange_camera"] = calibration.T.tolist()
            self.attrs = {**self.attrs, "camera": cam}
        self.calibration_path = calibration_path
        self.policy = policy
        action_names = list(self.attrs.get("action_names") or [])
        self.ee = [action_names.index(n) for n in ("ee_x", "ee_y", "ee_z")] if {"ee_x", "ee_y", "ee_z"} <= set(
            action_names) else None
        self.has_plans = policy is not None or "plan" in dataset.keys
        self.plan_obs_steps = int(policy.config.n_obs_steps if policy is not None
                                  else self.attrs.get("plan_n_obs_steps") or 2)
        self.episode_index = 0
        self.frame_index = 0
        self.playing = False
        self.frames: dict[str, np.ndarray] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        frame_workcell(server)
        server.scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, position=(0.4, 0.0, 0.0))
        crop = self.attrs.get("crop_box")
        self.crop_box = add_crop_box(server, crop[0], crop[1]) if crop else None
        cam = self.attrs.get("camera") or {}
        self.frustum = None
        # An eye-in-hand camera (calibrated as T_flange_camera) moves with the TCP: its pose is set per frame.
        self.flange_camera = (np.asarray(cam["T_flange_camera"], float) if "T_flange_camera" in cam
                              and "home_rotation" in self.attrs and "state" in dataset.keys else None)
        if "intrinsics" in cam and ("extrinsics" in cam or self.flange_camera is not None):
            self.frustum = add_camera_frustum(server, cam["intrinsics"], cam.get("extrinsics", np.eye(4)),
                                              cam["width"], cam["height"])
        # A fused recording: every further camera's frustum, and its points alone on request (from its own depth,
        # processed as the dataset's clouds were)
        self.cameras = [c for c in self.attrs.get("cameras") or [] if c.get("depth_key") in dataset.keys]
        self.extra_frusta = [add_camera_frustum(server, c["intrinsics"], c["extrinsics"], c["width"], c["height"],
                                                name=f"/camera_{c['name']}") for c in self.cameras[1:]]
        proc = processing_from_attrs(self.attrs)
        self._camera_processor = PointCloudProcessor(proc) if proc is not None else None
        z = (crop[0][2], crop[1][2]) if crop else None
        self.cloud = CloudView(server, "/cloud", point_size=0.006, z_range=z)
        # Editing the crop needs the depth and the camera to back-project it: the uncropped cloud is drawn in grey.
        self.can_edit_crop = bool(crop) and "depth" in dataset.keys and "intrinsics" in cam and (
            "extrinsics" in cam or self.flange_camera is not None)
        self.raw_cloud = server.scene.add_point_cloud("/raw_cloud", np.zeros((1, 3), np.float32), (150, 150, 150),
                                                      point_size=0.004, visible=False) if self.can_edit_crop else None
        self.crop = [list(map(float, crop[0])), list(map(float, crop[1]))] if crop else None
        self.poser: RobotPoser | None = None
        self.robot_view: MujocoView | None = None
        robot = self.attrs.get("robot")
        if robot in list_robots() and "joint_pos" in dataset.keys and self.attrs.get("joint_names"):
            self.poser = RobotPoser(robot, list(self.attrs["joint_names"]))
            self.robot_view = MujocoView(server, self.poser.model, root="/robot", opacity=0.6)
        self.plan_path = self.recorded_path = None
        if self.has_plans and self.ee is not None:
            h = int(policy.config.horizon if policy is not None else dataset.data["plan"].shape[1])
            zeros = np.zeros((h - 1, 2, 3), np.float32)
            self.plan_path = server.scene.add_line_segments("/plan/planned", zeros, colors=(255, 120, 0),
                                                            thickness=4.0, thickness_units="screen")
            self.recorded_path = server.scene.add_line_segments("/plan/recorded", zeros, colors=(30, 170, 60),
                                                                thickness=4.0, thickness_units="screen")
        self.last_plan: np.ndarray | None = None
        self._build_gui()
        self.select_episode(0)

    # ---- GUI ---------------------------------------------------------------------------------------------------
    def _episode_label(self, i: int) -> str:
        e = self.ds.episode_info(i)
        ok = "ok" if e.success else "failed"
        takeovers = ""
        if self._takeovers is not None and self._takeovers["per_episode"][i]["takeovers"]:
            takeovers = f" · {self._takeovers['per_episode'][i]['takeovers']} takeover(s)"
        return f"{i} · {e.length} frames · {ok}{takeovers}"

    def takeover_timeline(self, t: int, width: int = 60) -> str:
        """The episode's frames as a strip — █ the operator drove, · the policy — with ▲ under the current frame,
        and the takeover segments by frame number."""
        flags = np.asarray(self.frames[interventions.KEY]).astype(bool)
        n = len(flags)
        cells = [flags[int(k * n / width): max(int((k + 1) * n / width), int(k * n / width) + 1)].any()
                 for k in range(min(width, n))]
        strip = "".join("█" if c else "·" for c in cells)
        mark = " " * int(t * len(cells) / max(n, 1)) + "▲"
        segs = interventions.segments(flags)
        listed = ", ".join(f"{a}–{b - 1}" for a, b in segs) or "none"
        return (f"**takeovers**: {len(segs)} ({int(flags.sum())} of {n} frames by the operator): frames {listed}\n\n"
                f"`{strip}`  \n`{mark}`")

    def _build_gui(self) -> None:
        gui = self.server.gui
        name = self.attrs.get("task") or "dataset"
        robot = self.attrs.get("robot") or "unknown robot"
        gui.add_markdown(f"**{name}** · {robot} · {self.ds.n_episodes} episodes · {self.ds.n_frames} frames")
        if self.calibration is not None:
            r = self.calibration.residuals
            gui.add_markdown(f"camera placed by `{self.calibration_path}` ({self.calibration.setup}, "
                             f"{self.calibration.date}, hand–eye {r.get('hand_eye_mm', float('nan')):.2f} mm): the "
                             f"frustum and the grey uncropped depth use it; the stored clouds keep the recording's")
        self._takeovers = interventions.summary(self.ds)
        labels = [self._episode_label(i) for i in range(self.ds.n_episodes)]
        self.labels = labels
        self.episode_dd = gui.add_dropdown("Episode", labels, initial_value=labels[0])
        self.episode_dd.on_update(lambda _e: self.select_episode(self.labels.index(self.episode_dd.value)))
        self.frame_slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
        self.frame_slider.on_update(lambda _e: self.show_frame(int(self.frame_slider.value)))
        self.play_button = gui.add_button("Play / pause (space)")
        self.play_button.on_click(lambda _e: self.toggle_play())
        self.speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1x")
        self.info_md = gui.add_markdown("")
        self.takeover_md = gui.add_markdown("") if self._takeovers is not None else None
        with gui.add_folder("Display"):
            self.point_size = gui.add_slider("Point size", min=0.001, max=0.03, step=0.001, initial_value=0.006)
            self.point_size.on_update(lambda _e: self._set_point_size())
            has_rgb = "point_cloud" in self.ds.keys and self.ds.data["point_cloud"].shape[-1] >= 6
            self.color = gui.add_dropdown("Colour", ("height", "rgb") if has_rgb else ("height",),
                                          initial_value="height")
            self.color.on_update(lambda _e: self._set_color())
            self.points_dd = None
            if len(self.cameras) > 1 and self._camera_processor is not None:
                self.points_dd = gui.add_dropdown("Points", ("fused", *(c["name"] for c in self.cameras)),
                                                  initial_value="fused")
                self.points_dd.on_update(lambda _e: self.show_frame(self.frame_index))
            self.show_robot = gui.add_checkbox("Robot", initial_value=True, disabled=self.robot_view is None)
            self.show_robot.on_update(lambda _e: self._set_visibility())
            self.show_crop = gui.add_checkbox("Crop box", initial_value=True, disabled=self.crop_box is None)
            self.show_crop.on_update(lambda _e: self._set_visibility())
        if self.can_edit_crop:
            with gui.add_folder("Crop box (edit)", expand_by_default=False):
                self.crop_inputs = []
                for b, bound in enumerate(("low", "high")):
                    for a, axis in enumerate("xyz"):
                        h_in = gui.add_number(f"{bound} {axis} (m)", initial_value=self.crop[b][a], step=0.005)
                        h_in.on_update(lambda _e, b=b, a=a, h_in=h_in: self.set_crop(b, a, float(h_in.value)))
                        self.crop_inputs.append(h_in)
                self.show_raw = gui.add_checkbox("Uncropped depth (grey)", initial_value=False)
                self.show_raw.on_update(lambda _e: self._show_raw())
                self.write_button = gui.add_button("Write a copy with this crop")
                self.write_button.on_click(lambda _e: self.write_crop())
                self.crop_md = gui.add_markdown("")
        h, w = self._image_shape("depth")
        self.depth_img = gui.add_image(np.zeros((h, w, 3), np.uint8), label="depth", format="png") \
            if "depth" in self.ds.keys else None
        h, w = self._image_shape("img")
        self.rgb_img = gui.add_image(np.zeros((h, w, 3), np.uint8), label="rgb", format="png") \
            if "img" in self.ds.keys else None
        self.plots: dict[str, Any] = {}
        for key in ("state", "action"):
            if key in self.ds.keys:
                names = self.attrs.get(f"{key}_names") or [f"{key}_{i}" for i in range(self.ds.data[key].shape[1])]
                planned = key == "action" and self.has_plans
                series = [uplot.Series(label="t (s)"),
                          *[uplot.Series(label=n, stroke=_COLORS[i % len(_COLORS)], width=1)
                            for i, n in enumerate(names)],
                          uplot.Series(label="now", stroke="red", width=0, points={"show": True, "size": 9})]
                if planned:
                    series += [uplot.Series(label=f"planned {n}", stroke=_COLORS[i % len(_COLORS)], width=2,
                                            dash=(4, 3)) for i, n in enumerate(names)]
                self.plots[key] = (gui.add_uplot(
                    data=tuple(np.zeros(2) for _ in series), series=tuple(series), title=key, aspect=1.6,
                    scales={"x": uplot.Scale(time=False, auto=True)},  # seconds, not calendar dates
                    axes=(uplot.Axis(label="time (s)"), uplot.Axis())), names)
        gui.add_markdown("**Keys**: `N` next frame · `P` previous frame · `space` play/pause · "
                         "`J`/`K` previous/next episode")
        for label, hotkey, fn in (("Next frame", "N", lambda: self.step_frame(1)),
                                  ("Previous frame", "P", lambda: self.step_frame(-1)),
                                  ("Play / pause", "space", self.toggle_play),
                                  ("Previous episode", "J", lambda: self.step_episode(-1)),
                                  ("Next episode", "K", lambda: self.step_episode(1))):
            self.server.gui.add_command(label, hotkey=hotkey).on_trigger(lambda _e, f=fn: f())

    def _image_shape(self, key: str) -> tuple[int, int]:
        if key in self.ds.keys:
            return tuple(self.ds.data[key].shape[1:3])
        return (1, 1)

    def _set_point_size(self) -> None:
        self.cloud.point_size = float(self.point_size.value)
        self.show_frame(self.frame_index)

    def _set_color(self) -> None:
        self.cloud.color_mode = self.color.value
        self.show_frame(self.frame_index)

    def _set_visibility(self) -> None:
        if self.robot_view is not None:
            for f in self.robot_view.frames.values():
                f.visible = bool(self.show_robot.value)
        if self.crop_box is not None:
            self.crop_box.visible = bool(self.show_crop.value)

    # ---- crop box --------------------------------------------------------------------------------------------
    def set_crop(self, bound: int, axis: int, value: float) -> None:
        """Move one face of the crop box (``bound`` 0 = low, 1 = high; ``axis`` 0–2) and redraw it."""
        self.crop[bound][axis] = value
        if self.crop_box is not None:
            self.crop_box.points = crop_box_segments(*self.crop)
        self._show_raw()

    def camera_pose(self, t: int) -> np.ndarray:
        """Camera-to-base at frame ``t``: fixed, or the TCP pose from the state times T_flange_camera."""
        if self.flange_camera is None:
            return np.asarray(self.attrs["camera"]["extrinsics"], float)
        return moving_camera_pose(self.frames["state"][t], self.attrs["home_rotation"], self.flange_camera)

    def camera_cloud(self, name: str, t: int) -> np.ndarray:
        """One camera's points alone at frame ``t``: its stored depth back-projected from its pose and processed
        with the dataset's settings (what that camera would have given without the others)."""
        c = next(c for c in self.cameras if c["name"] == name)
        pts, valid = backproject(self.frames[c["depth_key"]][t], np.asarray(c["intrinsics"]),
                                 np.asarray(c["extrinsics"], float))
        return self._camera_processor(pts[valid])

    def _raw_points(self, t: int) -> np.ndarray:
        cam = self.attrs["camera"]
        pts, valid = backproject(self.frames["depth"][t], np.asarray(cam["intrinsics"]), self.camera_pose(t))
        pts = pts[valid]
        return pts[:: max(1, len(pts) // 30000)]  # at most ~30k points in the browser

    def _show_raw(self) -> None:
        if self.raw_cloud is None:
            return
        on = bool(self.show_raw.value)
        self.raw_cloud.visible = on
        if on and self.frame_index >= 0:
            pts = self._raw_points(self.frame_index)
            lo, hi = np.asarray(self.crop[0]), np.asarray(self.crop[1])
            inside = int(((pts >= lo) & (pts <= hi)).all(axis=1).sum())
            self.raw_cloud.points = np.ascontiguousarray(pts, np.float32)
            self.raw_cloud.colors = np.full((len(pts), 3), 150, np.uint8)
            self.crop_md.content = f"{len(pts)} depth points shown, {inside} inside the box"

    def write_crop(self) -> str:
        """Re-process every cloud with the edited crop into a new dataset beside this one (this one is unchanged);
        returns its path."""
        from dp3_toolkit.dataset.errors import DatasetError
        from dp3_toolkit.dataset.tools import reprocess

        src = str(self.ds.path).rstrip("/")
        stem = src[:-5] if src.endswith(".zarr") else src
        k = 1
        while True:
            out = f"{stem}.crop{k}.zarr"
            if not __import__("os").path.exists(out):
                break
            k += 1
        old = processing_from_attrs(self.attrs)
        cam = self.attrs["camera"] if self.calibration is not None else None
        try:
            reprocess(src, out, crop=CropBox(tuple(self.crop[0]), tuple(self.crop[1])),
                      use_rgb=bool(old and old.use_rgb), voxel_size=old.voxel_size if old else None,
                      outlier_neighbors=old.outlier_neighbors if old else 0, camera=cam)
        except (DatasetError, ValueError) as exc:
            self.crop_md.content = f"not written: {exc}"
            raise
        lo, hi = self.crop
        self.crop_md.content = (f"wrote `{out}` — crop {lo} … {hi}; open it with `dp3-view {out}` "
                                f"(or `dp3-dataset reprocess {src} OUT --crop {' '.join(map(str, lo + hi))}`)")
        return out

    # ---- navigation --------------------------------------------------------------------------------------------
    def select_episode(self, i: int) -> None:
        with self._lock:
            i = max(0, min(self.ds.n_episodes - 1, i))
            self.episode_index = i
            self.frames = self.ds.episode(i)
            n = len(next(iter(self.frames.values())))
            self.length = n
            if self.episode_dd.value != self.labels[i]:
                self.episode_dd.value = self.labels[i]
            self.frame_slider.max = max(n - 1, 1)
            self.frame_index = -1
            self._plot_series = {}
            for key, (_handle, _names) in self.plots.items():
                self._plot_series[key] = [self.frames[key][:, d].astype(np.float64) for d in range(len(_names))]
            hz = float(self.attrs.get("control_hz") or 10.0)
            ts = self.frames.get("timestamp")
            self._time = (np.asarray(ts, np.float64) - float(ts[0]) if ts is not None and len(ts)
                          else np.arange(n, dtype=np.float64) / hz)
            self.show_frame(0)

    def step_episode(self, d: int) -> None:
        self.select_episode(self.episode_index + d)

    def step_frame(self, d: int) -> None:
        self.show_frame(max(0, min(self.length - 1, self.frame_index + d)))

    def toggle_play(self) -> None:
        self.playing = not self.playing

    def show_frame(self, t: int) -> None:
        with self._lock:
            t = max(0, min(self.length - 1, int(t)))
            self.frame_index = t
            if int(self.frame_slider.value) != t:
                self.frame_slider.value = t
            f = {k: v[t] for k, v in self.frames.items()}
            with self.server.atomic():
                if self.points_dd is not None and self.points_dd.value != "fused":
                    self.cloud.update(self.camera_cloud(self.points_dd.value, t))
                elif "point_cloud" in f:
                    self.cloud.update(f["point_cloud"])
                if self.raw_cloud is not None and self.show_raw.value:
                    self._show_raw()
                if self.flange_camera is not None and self.frustum is not None:
                    T = self.camera_pose(t)
                    self.frustum.position = tuple(T[:3, 3])
                    self.frustum.wxyz = matrix_to_wxyz(T[:3, :3])
                if self.poser is not None and "joint_pos" in f:
                    d = self.poser.pose(f["joint_pos"])
                    self.robot_view.set_poses(d.xpos, d.xquat)
                if self.depth_img is not None:
                    self.depth_img.image = depth_to_rgb(f["depth"])
                if self.rgb_img is not None:
                    self.rgb_img.image = np.asarray(f["img"], np.uint8)
                plan = self._plan(t) if self.has_plans else None
                for key, (handle, _names) in self.plots.items():
                    series = self._plot_series[key]
                    now = np.full(self.length, np.nan)
                    now[t] = max(s[t] for s in series)
                    extra = []
                    if key == "action" and self.has_plans:
                        extra = [np.full(self.length, np.nan) for _ in series]
                        if plan is not None:
                            values, frames = plan
                            keep = (frames >= 0) & (frames < self.length)
                            for d, s in enumerate(extra):
                                s[frames[keep]] = values[keep, d]
                    handle.data = (self._time, *series, now, *extra)
                if plan is not None and self.plan_path is not None:
                    values, frames = plan
                    recorded = self.frames["action"][np.clip(frames, 0, self.length - 1)][:, self.ee]
                    self.plan_path.points = _polyline(values[:, self.ee])
                    self.recorded_path.points = _polyline(recorded)
            e = self.ds.episode_info(self.episode_index)
            ts = f.get("timestamp")
            when = f" · t = {float(ts):.2f} s" if ts is not None else ""
            who = ""
            if interventions.KEY in f:
                who = " · **driven by the operator**" if f[interventions.KEY] else " · driven by the policy"
                self.takeover_md.content = self.takeover_timeline(t)
            self.info_md.content = (f"episode {e.index} · frame {t + 1}/{self.length}{when} · seed {e.seed} · "
                                    f"{'success' if e.success else 'failed'} · {e.source or 'unknown source'} · "
                                    f"{self.cloud.count} points{who}")

    def _plan(self, t: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The chunk planned at frame ``t`` (the policy's, or the recorded one in effect) and the frames its (H, Da)
        values belong to: value j is for frame ``plan_frame − (To − 1) + j`` (may lie outside the episode)."""
        to = self.plan_obs_steps
        if interventions.KEY in self.frames and self.frames[interventions.KEY][t] and self.policy is None:
            return None  # the operator drove this frame: no plan was executed
        if self.policy is not None:
            p = self.policy
            p.reset()
            p.seed(0)
            for s in range(max(0, t - to + 1), t + 1):  # the observation window deployment would hold at frame t
                p.observe({"point_cloud": self.frames["point_cloud"][s], "agent_pos": self.frames["state"][s]})
            p.plan()
            values, planned_at = p.last_plan, t
        elif "plan" in self.frames:
            values = np.asarray(self.frames["plan"][t], np.float64)
            planned_at = t - int(self.frames["plan_index"][t]) if "plan_index" in self.frames else t
        else:
            return None
        self.last_plan = values
        return values, planned_at - (to - 1) + np.arange(len(values))

    def play_loop(self) -> None:
        """Advance frames while playing, at the dataset's control rate times the chosen speed."""
        hz = float(self.attrs.get("control_hz") or 10.0)
        while not self._stop.is_set():
            speed = float(self.speed.value.rstrip("x"))
            time.sleep(1.0 / (hz * speed))
            if self.playing:
                if self.frame_index >= self.length - 1:
                    self.show_frame(0)
                else:
                    self.step_frame(1)

    def stop(self) -> None:
        self._stop.set()

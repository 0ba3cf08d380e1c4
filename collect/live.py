"""`LiveCollector`: interactive recording at a fixed control rate, driven from the terminal and the browser.

Each control tick: drain key events (terminal reader, browser hotkeys and buttons) → (a robot on its own clock,
`robot_task.RobotTask`: read its newest observation) → integrate the teleop target (held keys, or a 6-DoF device's
newest reading through `device_teleop.DeviceTeleop`, whose buttons also drive the lifecycle) → step the task with it
→ append the observation/action to the episode buffer while recording → refresh the browser view (policy cloud,
robot and objects, depth image, status, the device's live state). The episode lifecycle is start (B), save (Enter),
discard (X), re-record the last saved one (Z), reset the scene with a new seed (P), quit (Esc). When the task's
detector reports success during a recording, the episode is saved automatically and marked successful; a manual
save of an unsuccessful episode is kept (marked failed) only with ``keep_failures``; a task without a detector (a
real robot) is judged by the operator: a manual save marks the episode successful. With a `terminal.StatusLine`
(terminal-only mode) one line shows TCP, tool, recording state, frame count and the detector, redrawn in place.
A device that fails or is unplugged (`DeviceError`) holds the robot at its last target, discards the unsaved
episode and keeps every saved one; a recorded device stream then ends the session with the error.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from dp3_toolkit.collect.device_teleop import DeviceTeleop
from dp3_toolkit.collect.errors import DeviceError
from dp3_toolkit.collect.recording import EpisodeBuffer, log_step
from dp3_toolkit.collect.sim.tasks.base import Task
from dp3_toolkit.collect.teleop import COMMAND_KEYS, KEY_HELP, MOTION_KEYS, HeldKeys, TeleopTarget
from dp3_toolkit.dataset.mcap_log import McapLogger
from dp3_toolkit.dataset.store import DatasetWriter

BROWSER_HOTKEYS = {  # viser hotkey name -> our key name (no W/A/S/D/Q/E or arrows: those move the camera)
    **{k.upper(): k for k in MOTION_KEYS if len(k) == 1},
    "space": "space", "C": "c", "V": "v", "M": "m", "N": "n", "B": "b", "enter": "enter", "X": "x", "Z": "z",
    "P": "p",
}


@dataclass
class Status:
    recording: bool = False
    episode: int = 0
    length: int = 0
    success: bool = False
    saved: int = 0
    seed: int = 0
    message: str = ""
    quit: bool = False
    error: str = ""  # why the session ended early (a failed device)


class LiveCollector:
    """Runs the teleop loop until quit (or ``max_episodes`` saved)."""

    def __init__(
        self,
        task: Task,
        writer: DatasetWriter,
        log: McapLogger | None,
        *,
        first_seed: int = 0,
        source: str = "keyboard",
        instruction: str = "",
        keep_failures: bool = False,
        max_episodes: int | None = None,
        port: int | None = 8080,
        host: str = "127.0.0.1",
        terminal=None,
        out=print,
        driver=None,
        status_line=None,
        device: DeviceTeleop | None = None,
    ) -> None:
        self.task = task
        self.writer = writer
        self.log = log
        self.source = source
        self.instruction = instruction
        self.keep_failures = keep_failures
        self.max_episodes = max_episodes
        self.terminal = terminal
        self.out = out
        self.driver = driver  # a HandDriver: hand tracking instead of the keyboard target
        self.device = device  # a DeviceTeleop: a SpaceMouse or gamepad moves the target, its buttons the lifecycle
        self.device_error: str | None = None
        self.status_line = status_line  # a terminal.StatusLine: the one-line live status (terminal-only mode)
        if status_line is not None:
            self.out = status_line.print
        self.autostart = driver is not None and not driver.live  # recorded source: record it, start to end
        self.events: queue.Queue[tuple[str, str]] = queue.Queue()
        self.held = HeldKeys()
        self.status = Status(episode=writer.n_episodes, seed=first_seed)
        self.buffer: EpisodeBuffer | None = None
        self.obs: dict[str, np.ndarray] | None = None
        self.target: TeleopTarget | None = None
        self.server = None
        self.view = None
        self.tcp_frame = None
        self.tick_times: list[float] = []
        self._lock = threading.Lock()
        self._reset_scene(first_seed)
        if port is not None:
            self._start_browser(host, port)
        if self.autostart:
            self._handle("start")

    # ---- scene and lifecycle ----------------------------------------------------------------------------------
    def _reset_scene(self, seed: int) -> None:
        self.obs, _ = self.task.reset(seed=seed)
        pos, rot = self.task.tcp_pose()
        self.target = TeleopTarget(position=pos, rotation=rot, tool_open=self.task.tool_high.copy(),
                                   tool_closed=self.task.tool_low.copy())
        self.status.seed = seed
        self.status.success = False
        if self.driver is not None:
            self.driver.reset()

    def handle(self, command: str) -> None:
        before = self.status.message
        self._handle(command)
        if self.status.message != before:
            self.out(self.status.message)

    def _handle(self, command: str) -> None:
        st = self.status
        if command == "start_save":  # a device's one button for both
            command = "save" if st.recording else "start"
        if command == "start":
            if not st.recording:
                self.buffer = EpisodeBuffer()
                st.recording, st.length, st.success = True, 0, False
                st.message = f"recording episode {st.episode} (seed {st.seed})"
                if self.log:
                    self.log.log_event(time.time(), "start", st.episode, st.seed)
        elif command == "save":
            self._save(auto=False)
        elif command == "discard":
            if st.recording:
                st.recording = False
                self.buffer = None
                st.message = f"discarded episode {st.episode}"
                if self.log:
                    self.log.log_event(time.time(), "discard", st.episode, st.seed)
        elif command == "rerecord":
            if st.recording:
                self._handle("discard")
            elif self.writer.n_episodes:
                with self._pause():
                    remaining = self.writer.pop_episode()
                st.saved = max(0, st.saved - 1)
                st.episode = remaining
                st.message = f"dropped episode {remaining}; record it again (B)"
                if self.log:
                    self.log.log_event(time.time(), "discard", remaining, -1)
        elif command == "reset":
            if st.recording:
                self._handle("discard")
            self._reset_scene(st.seed + 1)
            st.message = f"new scene, seed {st.seed}"
        elif command == "quit":
            if st.recording:
                self._handle("discard")
            st.quit = True
        elif self.driver is not None and command == "toggle_tool":
            self.key("space")
        else:
            self.target.command(command)

    def _pause(self) -> contextlib.AbstractContextManager:
        """Hold a robot behind the safety layer, its watchdog waiting, while the store is written (a simulated task
        has neither)."""
        pause = getattr(self.task, "pause_watchdog", None)
        return pause() if pause is not None else contextlib.nullcontext()

    def _save(self, auto: bool) -> None:
        st = self.status
        if not st.recording or self.buffer is None or len(self.buffer) == 0:
            st.message = "nothing to save: press B to start an episode"
            return
        st.recording = False
        if not auto and not getattr(self.task, "has_detector", True):
            st.success = True  # no success detector (a real robot): saving is the operator's verdict
        if not st.success and not self.keep_failures:
            st.message = f"episode {st.episode} failed the task's check: dropped (use --keep-failures to keep)"
            if self.log:
                self.log.log_event(time.time(), "discard", st.episode, st.seed)
            self.buffer = None
            if auto:
                self.out(st.message)
            return
        frames = self.buffer.arrays()
        with self._pause():  # however long the store takes to write
            idx = self.writer.add_episode(frames, seed=st.seed, success=st.success, source=self.source,
                                          start_time=self.buffer.start_time, instruction=self.instruction,
                                          duration=len(self.buffer) / self.task.config.control_hz)
        if self.log:
            self.log.log_event(time.time(), "save", idx, st.seed, st.success)
        st.saved += 1
        st.episode = self.writer.n_episodes
        st.message = f"saved episode {idx} ({len(frames['action'])} steps, {'success' if st.success else 'failed'})"
        self.buffer = None
        if auto:
            self.out(st.message)
        if self.max_episodes is not None and st.saved >= self.max_episodes:
            st.quit = True
        else:
            self._reset_scene(st.seed + 1)
            if self.autostart and not self.driver.exhausted:
                self._handle("start")

    # ---- input -------------------------------------------------------------------------------------------------
    def key(self, name: str, nudge: bool = False) -> None:
        """A key press from any input. A motion key's first press moves one step, its auto-repeats hold it;
        ``nudge`` (an on-screen button) always moves one step."""
        if self.driver is not None and name in ("space", *MOTION_KEYS):
            if name == "space":  # the clutch: hold the robot while the operator repositions
                engaged = self.driver.clutch()
                self.status.message = "clutch engaged: the robot follows the hand" if engaged else \
                    "clutch released: the robot holds; move freely, press space to re-engage"
            return
        if self.device is not None and name == "space":  # the device's clutch, from the keyboard too
            self.device.clutch = not self.device.clutch
            self.status.message = "clutch engaged: the device moves the robot" if self.device.clutch else \
                "clutch released: the robot holds; press space to re-engage"
            return
        if name in MOTION_KEYS:
            with self._lock:
                if nudge or self.held.press(name):
                    self.target.nudge(name)
        elif name in COMMAND_KEYS:
            self.events.put(("command", COMMAND_KEYS[name]))
        elif name == "q" and not nudge:
            self.events.put(("command", "quit"))

    # ---- the loop -----------------------------------------------------------------------------------------------
    def tick(self) -> None:
        """One control period of work (without the sleep)."""
        if self.terminal is not None:
            for k in self.terminal.poll():
                self.key(k)
        while True:
            try:
                kind, name = self.events.get_nowait()
            except queue.Empty:
                break
            self.handle(name)
        if self.status.quit:
            return
        if getattr(self.task, "realtime", False):  # a robot that moves on its own clock: observe it now
            self.obs = self.task.observe()
        dt = 1.0 / self.task.config.control_hz
        if self.driver is not None:
            action = self.driver.action()
            if self.driver.exhausted and self.autostart:
                if self.status.recording:
                    self.status.success = self.status.success or bool(self.task.is_success())
                    self._save(auto=True)
                self.status.quit = True
                return
        else:
            if self.device is not None:
                self._device_tick(dt)
                if self.status.quit:
                    return
            with self._lock:
                self.target.integrate(self.held.held(), dt)
                action = self.task.pose_action(self.target.position, self.target.rotation, self.target.tool)
        if self.status.recording:
            t = time.time()
            self.buffer.add(self.obs, action, t)
            if self.log:
                log_step(self.log, self.task, self.obs, action, t)
        self.obs, _, _, _, info = self.task.step(action)
        if self.status.recording:
            self.status.length = len(self.buffer)
            if info["success"]:
                self.status.success = True
                self._save(auto=True)
            elif self.task.steps >= self.task.max_steps * 3:
                self.status.message = "episode is long: save (Enter) or discard (X)"
        self._refresh()
        if self.status_line is not None:
            self.status_line.update(self.status_text())

    def _device_tick(self, dt: float) -> None:
        """The device's motion into the target and its buttons into commands; a failed device holds the robot."""
        if self.device_error is not None:
            return
        try:
            commands = self.device.step(self.target, dt, self.task.home_rotation)
        except DeviceError as exc:
            self._device_lost(exc)
            return
        for name in commands:
            self.handle(name)
        if self.device.device.ended and not self.status.quit:  # a recorded stream has been played to its end
            if self.status.recording:
                self.status.success = self.status.success or bool(self.task.is_success())
                if self.status.success:
                    self._save(auto=True)
                else:
                    self.handle("discard")
            self.status.quit = True

    def _device_lost(self, exc: DeviceError) -> None:
        st = self.status
        if st.recording:
            self._handle("discard")
        self.device.clutch = False
        n = self.writer.n_episodes
        self.device_error = (f"{exc}; the robot held still at its last target; {n} saved episode"
                             f"{'' if n == 1 else 's'} kept, the unsaved episode (if any) discarded")
        st.message = self.device_error
        self.out(st.message)
        if self.device.device.info.get("path", "").startswith("file:"):
            st.error, st.quit = self.device_error, True

    def status_text(self) -> str:
        """One line: TCP, tool, recording state, frame count and the success detector."""
        st = self.status
        pos, _ = self.task.tcp_pose()
        tool = self.obs["agent_pos"][6:] if self.obs is not None else np.zeros(0)
        tool_s = f"{tool[0] * 1e3:.0f} mm" if len(tool) == 1 else (f"{np.degrees(tool).mean():.0f}° mean" if len(tool)
                                                                    else "none")
        rec = f"REC ep {st.episode} · {st.length} frames" if st.recording else f"idle · {st.saved} saved"
        if getattr(self.task, "has_detector", True):
            det = "success: YES" if st.success else "success: not yet"
        else:
            det = "success: operator (Enter saves as success)"
        hand = ""
        if self.driver is not None:
            hand = " · hand " + ("tracked" if self.driver.tracked else "LOST") + (
                "" if self.driver.engaged else " (clutch released)")
        dev = ""
        if self.device is not None:
            dev = " · DEVICE LOST: holding" if self.device_error else f" · {self.device.status_text()}"
        return (f"{rec} · TCP {pos[0]:+.3f} {pos[1]:+.3f} {pos[2]:+.3f} m · tool {tool_s} · {det}{hand}{dev} · "
                f"seed {st.seed}")

    def run(self) -> Status:
        period = 1.0 / self.task.config.control_hz
        nxt = time.perf_counter()
        try:
            while not self.status.quit:
                t0 = time.perf_counter()
                self.tick()
                self.tick_times.append(time.perf_counter() - t0)
                nxt += period
                delay = nxt - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                else:
                    nxt = time.perf_counter()
        finally:
            if self.server is not None:
                self.server.stop()
        return self.status

    # ---- browser ---------------------------------------------------------------------------------------------
    def _start_browser(self, host: str, port: int) -> None:
        import viser

        from dp3_toolkit.collect.sim.scene3d import (
            CloudView,
            MujocoView,
            add_camera_frustum,
            add_crop_box,
            depth_to_rgb,
            frame_workcell,
            matrix_to_wxyz,
        )

        self._depth_to_rgb, self._matrix_to_wxyz = depth_to_rgb, matrix_to_wxyz
        server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server = server
        self.url = f"http://{host}:{server.get_port()}"
        frame_workcell(server)
        if self.task.model is not None:
            self.view = MujocoView(server, self.task.model, root="/scene")
        else:  # a real robot: its TCP frame (the cloud shows the rest)
            self.tcp_frame = server.scene.add_frame("/tcp", axes_length=0.08, axes_radius=0.004)
        self.cloud = CloudView(server, "/policy_cloud", z_range=(self.task.crop.low[2], self.task.crop.high[2]))
        add_crop_box(server, self.task.crop.low, self.task.crop.high)
        meta = self.task.metadata()["camera"]
        if "intrinsics" in meta and "extrinsics" in meta:  # (an eye-in-hand camera moves: no fixed frustum)
            add_camera_frustum(server, meta["intrinsics"], meta["extrinsics"], meta["width"], meta["height"])
        gui = server.gui
        self.status_md = gui.add_markdown("")
        self.success_md = gui.add_markdown("")
        with gui.add_folder("Episode"):
            for label, cmd in (("Start (B)", "start"), ("Save (Enter)", "save"), ("Discard (X)", "discard"),
                               ("Re-record last (Z)", "rerecord"), ("Reset scene (P)", "reset"), ("Quit", "quit")):
                b = gui.add_button(label)
                b.on_click(lambda _e, c=cmd: self.events.put(("command", c)))
        if self.driver is not None:
            with gui.add_folder("Hand tracking"):
                gui.add_button("Clutch (space)").on_click(lambda _e: self.key("space"))
        elif self.device is not None:
            with gui.add_folder(f"Device: {self.device.device.name}"):
                self.device_md = gui.add_markdown("")
                gui.add_button("Clutch (space)").on_click(lambda _e: self.key("space"))
                gui.add_button("Base / tool frame").on_click(lambda _e: self.device._setting("frame"))
        else:
            with gui.add_folder("Gripper / hand"):
                gui.add_button("Toggle (space)").on_click(lambda _e: self.events.put(("command", "toggle_tool")))
            with gui.add_folder("Move (hold keys or click)"):
                for key, label in (("i", "+x (I)"), ("k", "-x (K)"), ("j", "+y (J)"), ("l", "-y (L)"),
                                   ("u", "up (U)"), ("o", "down (O)")):
                    gui.add_button(label).on_click(lambda _e, k=key: self.key(k, nudge=True))
        self.depth_img = gui.add_image(np.zeros((self.task.config.camera.height, self.task.config.camera.width, 3),
                                                np.uint8), label="depth", format="png")
        if self.device is not None:
            gui.add_markdown(f"**{self.device.device.name}**\n\n" + "\n".join(
                f"- `{b}` {what}" for b, what in self.device.map.lines(self.device.labels)))
        keys = KEY_HELP if self.driver is None else [("space", "clutch: hold the robot / re-anchor"),
                                                      *[(k, v) for k, v in KEY_HELP if k in ("B", "Enter", "X", "Z", "P",
                                                                                              "Esc")]]
        gui.add_markdown("**Keys** (browser and terminal)\n\n" + "\n".join(f"- `{k}` {v}" for k, v in keys))
        for hotkey, name in BROWSER_HOTKEYS.items():
            cmd = gui.add_command(f"key {name}", hotkey=hotkey)
            cmd.on_trigger(lambda _e, n=name: self.key(n))
        self._refresh()

    def device_markdown(self) -> str:
        """The device's live state for the browser: axes, buttons, clutch, frame, lock, speed."""
        if self.device_error:
            return f"**device lost — holding**  \n{self.device_error}"
        d = self.device.status
        bars = "  \n".join(f"`{n:>2}` {v:+.2f} " + "▮" * int(round(abs(v) * 10))
                            for n, v in zip(("x", "y", "z", "rx", "ry", "rz"), d.axes))
        lab = self.device.labels
        buttons = ", ".join(sorted(lab.get(b, b) for b in d.buttons)) or "none"
        motion = "moving" if d.moving else ("still" if d.engaged else "**held: clutch off or dead-man released**")
        return (f"{bars}  \nbuttons: {buttons}  \n{motion} · frame **{d.frame}** · lock {d.lock} · speed ×{d.scale:g}"
                f" · {d.reports} reports")

    def _refresh(self) -> None:
        if self.server is None:
            return
        st = self.status
        state = "RECORDING" if st.recording else "idle"
        self.status_md.content = (f"**{self.task.name}** · {self.task.robot.name} · {state}  \n"
                                  f"episode {st.episode} · length {st.length} · saved {st.saved} · seed {st.seed}  \n"
                                  f"{st.message}")
        if self.driver is not None:
            st_hand = ("hand tracked" if self.driver.tracked else "**hand lost: holding**") + \
                (" · clutch engaged" if self.driver.engaged else " · **clutch released**")
            self.status_md.content += f"  \n{st_hand} · {self.driver.frames_used} frames"
        self.success_md.content = "**task success: yes**" if st.success else "task success: not yet"
        if self.device is not None:
            self.device_md.content = self.device_markdown()
        if "point_cloud" in self.obs:
            self.cloud.update(self.obs["point_cloud"])
        if self.view is not None:
            self.view.update(self.task.data)
        else:
            pos, rot = self.task.tcp_pose()
            self.tcp_frame.position, self.tcp_frame.wxyz = tuple(pos), self._matrix_to_wxyz(rot)
        if "depth" in self.obs:
            self.depth_img.image = self._depth_to_rgb(self.obs["depth"])

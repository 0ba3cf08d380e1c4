"""`DeployView`: the browser view of a running deployment — the cloud the policy sees, the TCP path it plans, the
TCP now, per-stage latency, who is driving — with a STOP button and, with a takeover operator, a Take over / Hand
back button (and the keyboard operator's keys as hotkeys); and `TerminalStop`, the same stop from the terminal (Esc
or space), which passes every other key to the operator (Enter takes over and hands back). Both only set the
runner's stop request and call the robot's own emergency stop when it has one (the safety layer's), so the arm
stops at once even if the loop is busy planning.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import viser

from dp3_toolkit.collect.sim.scene3d import CloudView, add_crop_box, frame_workcell


def _stopper(runner: Any, robot: Any, by: str):
    def stop() -> None:
        runner.stop_event.set()
        if hasattr(robot, "emergency_stop"):
            robot.emergency_stop(by)

    return stop


class DeployView:
    """Served on ``host:port``; `update` is called by the loop after every step."""

    def __init__(self, runner: Any, robot: Any, host: str = "127.0.0.1", port: int = 8081,
                 crop: list | None = None) -> None:
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        frame_workcell(self.server)
        self.cloud = CloudView(self.server, "/policy_cloud", point_size=0.006,
                               z_range=(crop[0][2], crop[1][2]) if crop else None)
        if crop:
            add_crop_box(self.server, crop[0], crop[1])
        zeros = np.zeros((1, 2, 3), np.float32)
        self.plan = self.server.scene.add_line_segments("/plan", zeros, colors=(255, 120, 0), thickness=4.0,
                                                        thickness_units="screen")
        self.tcp = self.server.scene.add_icosphere("/tcp", radius=0.012, color=(40, 120, 255))
        self.stop_button = self.server.gui.add_button("STOP", color="red")
        self.request_stop = _stopper(runner, robot, "operator (browser)")
        self.stop_button.on_click(lambda _e: self.request_stop())
        self.status = self.server.gui.add_markdown("waiting for the first step")
        self.driver_md = None
        operator = getattr(runner, "operator", None)
        if operator is not None:
            self.takeover_button = self.server.gui.add_button("Take over / hand back (Enter)")
            self.takeover_button.on_click(lambda _e: operator.request_takeover())
            self.driver_md = self.server.gui.add_markdown("**driving: policy**")
            from dp3_toolkit.collect.live import BROWSER_HOTKEYS

            keys = {**BROWSER_HOTKEYS, "enter": "enter"}
            for hotkey, name in keys.items():
                if hotkey in ("B", "X", "Z", "P"):  # recording keys: nothing to record here
                    continue
                cmd = self.server.gui.add_command(f"key {name}", hotkey=hotkey)
                cmd.on_trigger(lambda _e, n=name: operator.key(n))
        self.url = f"http://{host}:{self.server.get_port()}"
        self.steps = 0

    def update(self, info: dict[str, Any]) -> None:
        self.steps += 1
        with self.server.atomic():
            self.cloud.update(info["point_cloud"])
            plan = info.get("plan")
            if plan is not None and len(plan) > 1:
                pts = np.asarray(plan, np.float32)[:, :3]
                self.plan.points = np.stack([pts[:-1], pts[1:]], axis=1)
            self.tcp.position = tuple(float(v) for v in info["agent_pos"][:3])
        t = info["stage_ms"]
        self.status.content = (f"rollout {info['rollout']} · step {info['step'] + 1} · "
                               + " · ".join(f"{k} {v:.1f} ms" for k, v in t.items()))
        if self.driver_md is not None:
            who = info.get("driver", "policy")
            self.driver_md.content = ("**driving: the policy**" if who == "policy" else
                                      f"**driving: human** ({info.get('operator')})")

    def close(self) -> None:
        self.server.stop()


class TerminalStop:
    """Esc or space in the terminal stops the robot (reads keys in a thread while the loop runs)."""

    def __init__(self, runner: Any, robot: Any) -> None:
        from dp3_toolkit.collect.terminal import TerminalKeys

        self.keys = TerminalKeys()
        self.request_stop = _stopper(runner, robot, "operator (terminal)")
        self.operator = getattr(runner, "operator", None)
        self._running = threading.Event()

    def __enter__(self) -> TerminalStop:
        self.keys.__enter__()
        self._running.set()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        import time

        while self._running.is_set():
            for k in self.keys.poll():
                if k in ("esc", "space"):
                    self.request_stop()
                elif self.operator is not None:
                    self.operator.key(k)
            time.sleep(0.02)

    def __exit__(self, *exc: object) -> None:
        self._running.clear()
        self._thread.join(timeout=1)
        self.keys.__exit__(*exc)

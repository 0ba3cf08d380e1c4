"""`SafeRobot`: the safety layer every robot goes through — workspace box, TCP speed, joint step, tool limits, a
watchdog and an operator stop.

- TCP targets outside ``workspace`` are clamped into it; a TCP target farther than ``max_tcp_speed · period``
  (or turned more than ``max_rot_speed · period``) from the last commanded one is cut to that step — a jump in the
  policy's output becomes a bounded motion, not a lunge.
- Joint targets move at most ``max_joint_step`` rad per command from the last commanded (or measured) ones.
- Tool targets are clipped to ``tool_low``…``tool_high`` (default: the robot's own tool range).
- The watchdog (`start_watchdog`) stops the robot when no command has arrived for ``watchdog`` seconds while it is
  being driven — a crashed or hung policy must not leave the arm moving — and latches: further commands are refused
  until `release`. A robot held by `stop` is not being driven; `pause_watchdog` holds it while the caller is busy on
  purpose (saving an episode, resetting the scene, asking the operator), however long that takes.
- `emergency_stop` (the operator's key, in the terminal or the browser) stops and latches the same way.

Limits are checked when built; every clamp is counted in ``events`` so a deployment log shows what was limited.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError, RobotState
from dp3_toolkit.collect.rotations import matrix_to_rotvec, rotvec_to_matrix


class RobotStopped(RobotIOError):
    """A command to a robot that the watchdog or the operator stopped (call `release` to resume)."""


@dataclass(frozen=True)
class SafetyLimits:
    """``workspace``: (low, high) corners of the allowed TCP box in the base frame (m)."""

    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.2, -0.45, 0.0), (0.85, 0.45, 0.7))
    max_tcp_speed: float = 0.25  # m/s
    max_rot_speed: float = math.radians(90.0)  # rad/s
    max_joint_step: float = 0.1  # rad per command
    period: float = 0.1  # s, the control period the speeds are converted with
    tool_low: tuple[float, ...] | None = None
    tool_high: tuple[float, ...] | None = None
    watchdog: float = 0.5  # s without a command before the robot is stopped

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace[0], float), np.asarray(self.workspace[1], float)
        if lo.shape != (3,) or hi.shape != (3,) or not (lo < hi).all():
            raise RobotIOError(f"workspace must be two corners (low, high) with low < high on x, y, z; got "
                               f"{self.workspace}")
        for name in ("max_tcp_speed", "max_rot_speed", "max_joint_step", "period", "watchdog"):
            if not getattr(self, name) > 0:
                raise RobotIOError(f"safety limit {name} must be positive, got {getattr(self, name)!r}")


class SafeRobot(RobotInterface):
    """``inner`` behind `SafetyLimits`."""

    def __init__(self, inner: RobotInterface, limits: SafetyLimits | None = None) -> None:
        self.inner = inner
        self.limits = limits or SafetyLimits()
        self.name, self.tool_kind = inner.name, inner.tool_kind
        self.tool_low, self.tool_high, self.joint_names = inner.tool_low, inner.tool_high, inner.joint_names
        self.events: Counter[str] = Counter()
        self.stopped_by: str | None = None
        self._last_command = time.monotonic()
        self._tcp: tuple[np.ndarray, np.ndarray] | None = None  # last commanded (safe) TCP target
        self._q: np.ndarray | None = None
        self._lock = threading.RLock()
        self._watch: threading.Thread | None = None
        self._watching = threading.Event()
        self._pauses = 0  # open pause_watchdog() blocks
        self._driving = False  # commands have arrived since the last stop: what the watchdog watches

    # ---- commands --------------------------------------------------------------------------------------------
    def _admit(self) -> None:
        if self.stopped_by is not None:
            raise RobotStopped(f"the robot was stopped by the {self.stopped_by}; call release() (or restart) to "
                               f"command it again")
        self._last_command = time.monotonic()
        self._driving = True

    def command_tcp(self, position: np.ndarray, rotation: np.ndarray) -> None:
        L = self.limits
        with self._lock:
            self._admit()
            p = np.asarray(position, float)
            R = np.asarray(rotation, float)
            lo, hi = np.asarray(L.workspace[0]), np.asarray(L.workspace[1])
            clamped = np.clip(p, lo, hi)
            if not np.array_equal(clamped, p):
                self.events["workspace"] += 1
            if self._tcp is None:
                s = self.inner.state()
                self._tcp = (s.tcp_position.copy(), s.tcp_rotation.copy())
            last_p, last_R = self._tcp
            step = clamped - last_p
            dist = float(np.linalg.norm(step))
            max_step = L.max_tcp_speed * L.period
            if dist > max_step:
                clamped = last_p + step * (max_step / dist)
                self.events["tcp_speed"] += 1
            rv = matrix_to_rotvec(R @ last_R.T)
            angle = float(np.linalg.norm(rv))
            max_rot = L.max_rot_speed * L.period
            if angle > max_rot:
                R = rotvec_to_matrix(rv * (max_rot / angle)) @ last_R
                self.events["rot_speed"] += 1
            self._tcp = (clamped, R)
            self._q = None
            self.inner.command_tcp(clamped, R)

    def command_joints(self, q: np.ndarray) -> None:
        with self._lock:
            self._admit()
            q = np.asarray(q, float)
            last = self._q if self._q is not None else self.inner.state().joint_pos
            step = np.clip(q - last, -self.limits.max_joint_step, self.limits.max_joint_step)
            if not np.array_equal(step, q - last):
                self.events["joint_step"] += 1
            self._q = last + step
            self._tcp = None
            self.inner.command_joints(self._q)

    def command_tool(self, tool: np.ndarray) -> None:
        with self._lock:
            self._admit()
            t = np.atleast_1d(np.asarray(tool, float))
            lo = np.asarray(self.inner.tool_low if self.limits.tool_low is None else self.limits.tool_low, float)
            hi = np.asarray(self.inner.tool_high if self.limits.tool_high is None else self.limits.tool_high, float)
            c = np.clip(t, lo, hi)
            if not np.array_equal(c, t):
                self.events["tool"] += 1
            self.inner.command_tool(c)

    # ---- stopping ----------------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Hold the robot where it is; the watchdog waits for the next command (a held robot is not left moving)."""
        with self._lock:
            self.inner.stop()
            self._tcp = self._q = None
            self._driving = False

    def emergency_stop(self, by: str = "operator") -> None:
        """Stop now and refuse further commands until `release`."""
        with self._lock:
            self.stopped_by = by
            self.events[f"stop:{by}"] += 1
            self.inner.stop()
            self._tcp = self._q = None
            self._driving = False

    def release(self) -> None:
        """Accept commands again after a stop (the next TCP step starts from the measured pose)."""
        with self._lock:
            self.stopped_by = None
            self._last_command = time.monotonic()

    @contextlib.contextmanager
    def pause_watchdog(self) -> Iterator[None]:
        """Stop the robot and let the watchdog wait while the caller is busy on purpose (writing an episode,
        resetting the scene, waiting for the operator's answer). Commands sent meanwhile are still admitted (a reset
        drives the arm home), and an operator stop stays in force. On leaving, the watchdog counts from now and the
        next TCP step starts from the measured pose."""
        with self._lock:
            self._pauses += 1
            self.events["watchdog_paused"] += 1
            self.stop()
        try:
            yield
        finally:
            with self._lock:
                self._pauses -= 1
                self._last_command = time.monotonic()

    def start_watchdog(self) -> None:
        """Stop the robot whenever ``limits.watchdog`` seconds pass without a command while it is being driven
        (from its first command after a start or a stop: setting up cameras or a view before the first command, or
        holding the robot with `stop`, is not a silent commander)."""
        if self._watch is not None:
            return
        self._watching.set()
        self._last_command = time.monotonic()
        self._watch = threading.Thread(target=self._watchdog, daemon=True)
        self._watch.start()

    def _watchdog(self) -> None:
        tick = min(0.01, self.limits.watchdog / 10)
        while self._watching.is_set():
            with self._lock:  # not while a pause begins or ends
                if self.stopped_by is None and self._driving and not self._pauses and \
                        time.monotonic() - self._last_command > self.limits.watchdog:
                    self.emergency_stop("watchdog")
            time.sleep(tick)

    # ---- passthrough -----------------------------------------------------------------------------------------
    def state(self) -> RobotState:
        return self.inner.state()

    def close(self) -> None:
        self._watching.clear()
        if self._watch is not None:
            self._watch.join(timeout=1)
        self.inner.close()

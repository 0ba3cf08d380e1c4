"""Operators for taking over from a running policy: who drives the robot when a human (or, in simulation, the task's
expert standing in for one) takes control in ``dp3-deploy``, and back.

An `Operator` is polled once per control step by the deployment loop. `requests()` says whether the operator asked
to take over or hand back since the last step (a key, a device button, or — for the expert — the intervention rule);
`begin(state, home)` starts a takeover at the robot's current TCP pose and tool (bumpless: the target is where the
robot is); `command(state, dt)` gives the step's action in the dataset's layout (TCP position, rotation vector
relative to ``home``, tool). The loop keeps the safety layer in force and restarts the policy's observation history
when control comes back.

- `KeyboardOperator`: the keyboard teleop keys (I/K J/L U/O, R/F T/G Y/H, space/C/V for the tool); Enter takes over
  and hands back.
- `DeviceOperator`: a SpaceMouse or gamepad (`device_teleop.DeviceTeleop`); its start · save button takes over and
  hands back, its tool and clutch buttons work as when recording.
- `HandOperator`: hand tracking on the simulated workcell (`hand_teleop`); Enter takes over and hands back.
- `ExpertOperator`: simulation only — the task's scripted expert, restarted from the current state when it takes
  over (`WaypointExpert.resume`: at the phase the robot is on, so a held object is not let go), and
  `InterventionRule`, which decides when: the TCP further than ``distance`` from the expert's plan (made at the
  rollout's start) for ``patience`` steps, the arm and the tool standing still (less than ``stuck_distance`` of TCP motion over ``stuck_steps``
  steps), or no success by ``stall`` of the episode's steps.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from dp3_toolkit.collect.device_teleop import DeviceTeleop
from dp3_toolkit.collect.rotations import matrix_to_rotvec
from dp3_toolkit.collect.teleop import COMMAND_KEYS, MOTION_KEYS, HeldKeys, TeleopTarget

TAKEOVER_KEY = "enter"


def _action(pos: np.ndarray, rot: np.ndarray, tool: np.ndarray, home: np.ndarray) -> np.ndarray:
    return np.concatenate([pos, matrix_to_rotvec(np.asarray(rot) @ np.asarray(home).T), np.atleast_1d(tool)])


class Operator(ABC):
    """A source of takeover requests and, while it drives, of actions."""

    name = "operator"

    def __init__(self) -> None:
        self._requests: list[str] = []
        self._lock = threading.Lock()

    def request_takeover(self) -> None:
        """Take over (or hand back, when driving): from a key, a browser button or a device button."""
        with self._lock:
            self._requests.append("toggle")

    def requests(self, state: Any, step: int) -> list[str]:
        """The requests since the last step (``toggle``)."""
        with self._lock:
            out, self._requests = self._requests, []
        return out

    def key(self, name: str) -> None:
        """A key press from the terminal or the browser."""
        if name == TAKEOVER_KEY:
            self.request_takeover()

    @abstractmethod
    def begin(self, state: Any, home: np.ndarray) -> None:
        """Start driving from the robot's current state."""

    @abstractmethod
    def command(self, state: Any, dt: float) -> np.ndarray:
        """This step's action (dataset layout)."""

    def end(self) -> None:
        """Control went back to the policy."""

    def status_text(self) -> str:
        return self.name

    def close(self) -> None:
        """Release the device or source."""


class KeyboardOperator(Operator):
    name = "keyboard"

    def __init__(self, tool_open: np.ndarray, tool_closed: np.ndarray) -> None:
        super().__init__()
        self.held = HeldKeys()
        self.tool_open, self.tool_closed = np.asarray(tool_open, float), np.asarray(tool_closed, float)
        self.target: TeleopTarget | None = None
        self._pending: list[str] = []

    def key(self, name: str) -> None:
        super().key(name)
        with self._lock:
            if name in MOTION_KEYS and self.target is not None:
                if self.held.press(name):
                    self.target.nudge(name)
            elif name in COMMAND_KEYS and name not in ("esc", "ctrl-c", "enter"):
                self._pending.append(COMMAND_KEYS[name])

    def begin(self, state: Any, home: np.ndarray) -> None:
        closed = bool(np.linalg.norm(np.atleast_1d(state.tool) - self.tool_closed)
                      < np.linalg.norm(np.atleast_1d(state.tool) - self.tool_open))
        with self._lock:
            self.target = TeleopTarget(np.array(state.tcp_position, float), np.array(state.tcp_rotation, float),
                                       self.tool_open, self.tool_closed, closed=closed)
            self._pending.clear()
        self.home = np.asarray(home, float)

    def command(self, state: Any, dt: float) -> np.ndarray:
        with self._lock:
            for c in self._pending:
                self.target.command(c)
            self._pending.clear()
            self.target.integrate(self.held.held(), dt)
            return _action(self.target.position, self.target.rotation, self.target.tool, self.home)


class DeviceOperator(Operator):
    name = "device"

    def __init__(self, teleop: DeviceTeleop, tool_open: np.ndarray, tool_closed: np.ndarray) -> None:
        super().__init__()
        self.teleop = teleop
        self.name = teleop.device.name
        self.tool_open, self.tool_closed = np.asarray(tool_open, float), np.asarray(tool_closed, float)
        self.target: TeleopTarget | None = None
        self.home = np.eye(3)
        self._driving = False
        self._idle = TeleopTarget(np.zeros(3), np.eye(3), self.tool_open, self.tool_closed)

    def requests(self, state: Any, step: int) -> list[str]:
        if not self._driving:  # read the buttons (only the takeover button counts) without moving anything
            self._idle.position, self._idle.rotation = np.array(state.tcp_position), np.array(state.tcp_rotation)
            for c in self.teleop.step(self._idle, 0.0, self.home):
                if c == "start_save":
                    self.request_takeover()
        return super().requests(state, step)

    def begin(self, state: Any, home: np.ndarray) -> None:
        self.home = np.asarray(home, float)
        closed = bool(np.linalg.norm(np.atleast_1d(state.tool) - self.tool_closed)
                      < np.linalg.norm(np.atleast_1d(state.tool) - self.tool_open))
        self.target = TeleopTarget(np.array(state.tcp_position, float), np.array(state.tcp_rotation, float),
                                   self.tool_open, self.tool_closed, closed=closed)
        self._driving = True

    def command(self, state: Any, dt: float) -> np.ndarray:
        for c in self.teleop.step(self.target, dt, self.home):
            if c == "start_save":
                self.request_takeover()
            elif c == "toggle_tool":
                self.target.command(c)
        return _action(self.target.position, self.target.rotation, self.target.tool, self.home)

    def end(self) -> None:
        self._driving = False

    def status_text(self) -> str:
        return self.teleop.status_text()

    def close(self) -> None:
        self.teleop.device.close()


class HandOperator(Operator):
    """Hand tracking through a `hand_teleop` driver on the simulated workcell's task."""

    name = "hand"

    def __init__(self, driver: Any) -> None:
        super().__init__()
        self.driver = driver

    def begin(self, state: Any, home: np.ndarray) -> None:
        self.driver.reset()  # anchors the wrist at the robot's current pose and hand

    def command(self, state: Any, dt: float) -> np.ndarray:
        return np.asarray(self.driver.action(), float)

    def status_text(self) -> str:
        return "hand " + ("tracked" if self.driver.tracked else "LOST: holding")

    def close(self) -> None:
        self.driver.close()


@dataclass
class InterventionRule:
    """When the stand-in operator takes over: the TCP more than ``distance`` m from the expert's plan (the polyline
    through its waypoints, planned at the rollout's start) for ``patience`` consecutive steps; the TCP moving less
    than ``stuck_distance`` m over the last ``stuck_steps`` steps with the task unsolved (no progress); or the task
    not solved after ``stall`` × the episode's steps. ``distance=0`` or ``stuck_steps=0`` turns that rule off (an
    operator who steps in only when the policy stalls). With ``give_up`` the operator first plays its correction
    out in a copy of the simulation, backs off to an earlier phase where continuing would fail (the approach
    above an object the grasp would miss), and where nothing it can do finishes the scene (the policy knocked the
    target off its stand, say) leaves the rollout to the policy instead of recording a failed correction — what
    an operator who sees the scene is past saving does."""

    distance: float = 0.04
    patience: int = 3
    stuck_distance: float = 0.01
    stuck_steps: int = 15
    stall: float = 0.9
    give_up: bool = True


class ExpertOperator(Operator):
    """The task's scripted expert standing in for the operator (simulation): it takes over when the rule fires and
    drives to the end of the rollout, restarted from the state it finds. With ``rule.give_up`` it first plays its
    correction out in a snapshot of the simulation (`foresee`); where that would not solve the task within the
    rollout's budget it backs off to an earlier phase and tries again (the approach above an object its grasp
    would miss), and where nothing it can do solves it, it gives up (`gave_up`) and watches no more that rollout."""

    name = "expert"

    def __init__(self, task: Any, rule: InterventionRule | None = None, max_steps: int | None = None) -> None:
        super().__init__()
        self.task = task
        self.rule = rule or InterventionRule()
        self.max_steps = int(max_steps or task.max_steps)
        self.expert = task.make_expert()
        self._off = 0
        self._trail: list[np.ndarray] = []
        self._driving = False
        self._origin: np.ndarray | None = None  # where this rollout's TCP began
        self._plan: np.ndarray | None = None  # the expert's waypoints as planned at the rollout's start
        self.reason = ""
        self.gave_up = False  # this rollout: the rule fired, but the expert's correction would not have finished
        self._phase: int | None = None  # where the look-ahead found the correction that finishes (None: resume's)

    def plan_path(self) -> np.ndarray:
        """The expert's waypoints planned from the current scene, from the TCP's episode start."""
        probe = self.task.make_expert()
        probe.reset()
        points = [self._origin if self._origin is not None else probe._start[0]]
        for phase in getattr(probe, "_phases", []):
            points.append(np.asarray(phase()[0], float))
        return np.asarray(points)

    def deviation(self) -> float:
        """How far the TCP is from the plan the expert made at the rollout's start (m): the object may move later
        — the policy pushing or lifting it — without moving the plan the policy is measured against."""
        p, _ = self.task.tcp_pose()
        path = self._plan if self._plan is not None else self.plan_path()
        if len(path) < 2:
            return 0.0
        a, b = path[:-1], path[1:]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0, 1)
        return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))

    def foresee(self) -> int | None:
        """The phase the expert, taking over now, should continue at to solve the task within the rollout's
        budget — the one `resume` picks, else an earlier one of its `retries` (backing off to try again) — each
        correction played out in a snapshot of the simulation (bit for bit what taking over would do), the state
        put back after; None when none solves it. An expert without ``resume`` starts over (phase 0)."""
        snap = self.task.snapshot()
        try:
            probe = self.task.make_expert()
            resume = getattr(probe, "resume", None)
            if resume is not None:
                resume(start=self._origin)
            options = list(getattr(probe, "retries", [0])) if resume is not None else [0]
            for k in options:
                self.task.restore(snap)
                resume(start=self._origin, phase=k) if resume is not None else probe.reset()
                for _ in range(self.max_steps):
                    self.task.apply(probe.act())
                    if self.task.is_success():
                        return k
            return None
        finally:
            self.task.restore(snap)

    def requests(self, state: Any, step: int) -> list[str]:
        out = super().requests(state, step)
        if self._driving or out or self.gave_up:
            return out
        if step == 0:
            self._off, self._trail, self._origin = 0, [], self.task.tcp_pose()[0].copy()
            self._plan = self.plan_path()
        wants = self._rule_fires(state, step)
        if wants and self.rule.give_up:
            self._phase = self.foresee()
            if self._phase is None:
                self.gave_up = True
                self.reason = f"gave up ({self.reason}): its correction would not finish this scene"
                return []
        return wants

    def _rule_fires(self, state: Any, step: int) -> list[str]:
        if self.rule.distance > 0:  # the distance rule (0: off, and the plan is not measured)
            dev = self.deviation()
            self._off = self._off + 1 if dev > self.rule.distance else 0
            if self._off >= self.rule.patience:
                self.reason = f"{dev * 100:.1f} cm off the expert's plan for {self._off} steps"
                return ["toggle"]
        self._trail.append(np.concatenate([self.task.tcp_pose()[0], np.atleast_1d(state.tool)]))
        n = self.rule.stuck_steps
        if n > 0 and len(self._trail) > n and not self.task.is_success():
            window = np.asarray(self._trail[-1 - n:])
            moved = float(np.linalg.norm(window[-1, :3] - window[0, :3]))
            span = np.asarray(self.task.tool_high, float) - np.asarray(self.task.tool_low, float)
            tool_moved = float(np.max(np.ptp(window[:, 3:], axis=0) / np.maximum(span, 1e-9))) if window.shape[1] > 3 \
                else 0.0
            if moved < self.rule.stuck_distance and tool_moved < 0.1:  # neither the arm nor the tool moves
                self.reason = f"stuck: the TCP moved {moved * 100:.1f} cm and the tool stood still in {n} steps"
                return ["toggle"]
        if step >= self.rule.stall * self.max_steps and not self.task.is_success():
            self.reason = f"no success after {step} of {self.max_steps} steps"
            return ["toggle"]
        return []

    def begin(self, state: Any, home: np.ndarray) -> None:
        # plans from the current state and continues at the phase the robot is on (a grasp is not let go)
        resume = getattr(self.expert, "resume", None)
        self.phase = resume(start=self._origin, phase=self._phase) if resume is not None else self.expert.reset()
        self._driving = True

    def command(self, state: Any, dt: float) -> np.ndarray:
        return np.asarray(self.expert.act(), float)

    def end(self) -> None:
        self._driving = False

    def reset(self) -> None:
        """A new rollout."""
        self._driving, self._off, self._trail, self._origin, self._plan, self.reason = False, 0, [], None, None, ""
        self.gave_up, self._phase = False, None

    def status_text(self) -> str:
        return f"expert ({self.reason})" if self.reason else "expert"


KINDS = ("keyboard", "spacemouse", "gamepad", "hand", "expert")


def make_operator(kind: str, robot: Any, task: Any = None, device: str = "auto", hand_source: str | None = None,
                  rule: InterventionRule | None = None, max_steps: int | None = None) -> Operator:
    """The operator a ``--takeover`` value names, for ``robot`` (its tool range) and, in simulation, ``task`` (the
    expert's and hand tracking's view of the workcell). Refuses what needs the simulator without one."""
    from dp3_toolkit.collect.errors import WorkcellError

    lo, hi = np.asarray(robot.tool_low, float), np.asarray(robot.tool_high, float)
    if kind == "keyboard":
        return KeyboardOperator(tool_open=hi, tool_closed=lo)
    if kind in ("spacemouse", "gamepad"):
        from dp3_toolkit.collect.hardware.devices import open_device

        dev = open_device(kind, device)
        dev.start()
        return DeviceOperator(DeviceTeleop(dev), tool_open=hi, tool_closed=lo)
    if kind not in KINDS:
        raise WorkcellError(f"unknown takeover {kind!r}: use {', '.join(KINDS)}")
    if task is None:
        raise WorkcellError(f"--takeover {kind} needs the simulated robot in this process (--robot sim, without "
                            f"--realtime): " + ("the expert reads the simulator's state" if kind == "expert" else
                                                "hand tracking retargets onto the workcell's model; on a real arm "
                                                "take over with the keyboard, a SpaceMouse or a gamepad"))
    if kind == "hand":
        from dp3_toolkit.collect.hand_teleop import make_hand_driver
        from dp3_toolkit.retarget import RetargetError, open_source

        try:
            return HandOperator(make_hand_driver(task, open_source(hand_source or "webcam:0")))
        except RetargetError as exc:
            raise WorkcellError(f"--hand-source {hand_source or 'webcam:0'}: {exc}") from exc
    return ExpertOperator(task, rule, max_steps=max_steps)

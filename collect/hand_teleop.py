"""`HandDriver`: the hand-tracking source of ``dp3-collect`` — a human hand drives the arm and the Allegro hand;
`GripperHandDriver`: the same for an arm with a parallel gripper (the wrist moves the TCP, the pinch sets the opening).

Each control tick it feeds the retargeter (`retarget.Retargeter`, built on the task's own robot model) every source
frame up to the tick's time — in source time for recorded sources (a landmark file or a video: deterministic and
headless), as they arrive for live ones (webcam, Vision Pro: read on a background thread) — and turns the result
into the task's absolute action: the TCP pose the retargeted arm reaches, and the hand's joint targets. Lost
tracking holds the robot; the clutch (space) holds it while the operator repositions, and re-anchors on release.
For a gripper there are no fingers to retarget: the wrist's motion since the clutch engaged moves the TCP (the
retargeter's `WristMapper`, with its workspace scale), the robot's own controller solves the arm, and the
thumb–index distance maps linearly onto the gripper's opening (closed below 2 cm, fully open above 7 cm).
`make_hand_driver` picks the driver for the task's tool.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator

import numpy as np

from dp3_toolkit.collect.errors import WorkcellError
from dp3_toolkit.collect.sim.tasks.base import Task
from dp3_toolkit.retarget import HandFrame, HandSource, Retargeter, RetargetConfig
from dp3_toolkit.retarget.arm import WristMapper


class HandDriver:
    """Turns a hand-tracking source into the task's actions, one control period at a time."""

    def __init__(self, task: Task, source: HandSource, config: RetargetConfig | None = None) -> None:
        if task.robot.kind != "hand":
            raise WorkcellError(f"hand tracking drives a robot hand; robot {task.robot.name!r} has a "
                                f"{task.robot.kind} (use --robot allegro, or --source keyboard)")
        self.task = task
        self.source = source
        self.retargeter = Retargeter(task.robot.spec(), config=config)
        hand = set(self.retargeter.hand_joint_names)
        missing = [n for n in task.robot.roles.tool_names if n not in hand]
        if missing:
            raise WorkcellError(f"robot {task.robot.name!r}: hand joints {missing} are not below its palm")
        self._tool_index = [self.retargeter.hand_joint_names.index(n) for n in task.robot.roles.tool_names]
        self.live = bool(getattr(source, "live", False))
        self.exhausted = False
        self.engaged = True
        self.tracked = False
        self.frames_used = 0
        self._frames: Iterator[HandFrame] = iter(source)
        self._pending: HandFrame | None = None
        self._queue: queue.Queue[HandFrame | None] = queue.Queue()
        self._t = None  # source time the next tick runs up to
        self._last = None
        if self.live:
            threading.Thread(target=self._read, daemon=True).start()
        self.reset()

    def _read(self) -> None:
        for f in self._frames:
            self._queue.put(f)
        self._queue.put(None)

    def reset(self) -> None:
        """Align the retargeter with the robot as the task now is (after a scene reset)."""
        self.retargeter.reset(arm_q=self.task.arm_q(), hand_q=self.task.tool_q())
        self.retargeter.clutch(self.engaged)
        self._last = None

    def clutch(self, engaged: bool | None = None) -> bool:
        """Engage/disengage (``None`` toggles); returns the new state."""
        self.engaged = (not self.engaged) if engaged is None else bool(engaged)
        self.retargeter.clutch(self.engaged)
        return self.engaged

    def _next_frames(self) -> list[HandFrame]:
        if self.live:
            out = []
            while True:
                try:
                    f = self._queue.get_nowait()
                except queue.Empty:
                    return out
                if f is None:
                    self.exhausted = True
                    return out
                out.append(f)
        out = []
        if self._pending is None:
            self._pending = next(self._frames, None)
            if self._pending is None:
                self.exhausted = True
                return out
        if self._t is None:
            self._t = self._pending.t
        self._t += 1.0 / self.task.config.control_hz
        while self._pending is not None and self._pending.t < self._t:
            out.append(self._pending)
            self._pending = next(self._frames, None)
        if self._pending is None:
            self.exhausted = True
        return out

    def action(self) -> np.ndarray:
        """The action for the next control period (holds the last targets when no new frame arrived)."""
        out = None
        for f in self._next_frames():
            out = self.retargeter.step(f)
            self.frames_used += 1
        out = out or self._last
        if out is None:
            pos, rot = self.task.tcp_pose()
            return self.task.pose_action(pos, rot, self.task.tool_q())
        self._last = out
        self.tracked = out.tracked
        return self.task.pose_action(out.ee_position, out.ee_rotation, out.hand_q[self._tool_index])

    def close(self) -> None:
        self.source.close()


class GripperHandDriver(HandDriver):
    """Hand tracking for an arm with a parallel gripper: wrist → TCP target, pinch → opening."""

    PINCH_CLOSED, PINCH_OPEN = 0.02, 0.07  # m between the thumb and index tips

    def __init__(self, task, source: HandSource, config: RetargetConfig | None = None) -> None:
        if task.robot.kind != "gripper" or len(task.tool_low) != 1:
            raise WorkcellError(f"GripperHandDriver drives a one-value gripper; robot {task.robot.name!r} has a "
                                f"{task.robot.kind} with {len(task.tool_low)} tool values")
        self.task = task
        self.source = source
        self.config = config or RetargetConfig()
        self.wrist = WristMapper(self.config)
        self.live = bool(getattr(source, "live", False))
        self.exhausted = False
        self.engaged = True
        self.tracked = False
        self.frames_used = 0
        self._frames = iter(source)
        self._pending = None
        self._queue = queue.Queue()
        self._t = None
        self._last = None
        if self.live:
            threading.Thread(target=self._read, daemon=True).start()
        self.reset()

    def reset(self) -> None:
        self.wrist = WristMapper(self.config)
        self.wrist.clutch(self.engaged)
        pos, rot = self.task.tcp_pose()
        self._last = (pos, rot, np.asarray(self.task.agent_pos()[6:7], float))

    def clutch(self, engaged: bool | None = None) -> bool:
        self.engaged = (not self.engaged) if engaged is None else bool(engaged)
        self.wrist.clutch(self.engaged)
        return self.engaged

    def opening(self, landmarks: np.ndarray) -> np.ndarray:
        """The gripper opening for a hand: linear in the thumb–index tip distance."""
        d = float(np.linalg.norm(landmarks[4] - landmarks[8]))
        a = np.clip((d - self.PINCH_CLOSED) / (self.PINCH_OPEN - self.PINCH_CLOSED), 0.0, 1.0)
        return self.task.tool_low + a * (self.task.tool_high - self.task.tool_low)

    def action(self) -> np.ndarray:
        pos, rot, tool = self._last
        for f in self._next_frames():
            self.frames_used += 1
            self.tracked = f.tracked
            if not f.tracked:
                self.wrist.release()
                continue
            pos, rot = self.wrist.target(f.wrist_pose, pos, rot)
            if self.engaged:
                tool = self.opening(np.asarray(f.landmarks, float))
        self._last = (pos, rot, tool)
        return self.task.pose_action(pos, rot, tool)


def make_hand_driver(task, source: HandSource, config: RetargetConfig | None = None) -> HandDriver:
    """The hand-tracking driver for the task's tool: retargeting onto a robot hand, or wrist and pinch for a
    gripper."""
    if task.robot.kind == "gripper":
        return GripperHandDriver(task, source, config)
    return HandDriver(task, source, config)

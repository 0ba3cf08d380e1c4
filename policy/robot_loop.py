"""`RobotRunner`: a trained policy driving a robot from a camera — the deployment loop of `dp3-deploy`.

Every control step: read the camera frame and the robot state, place the frame's points in the base frame (the
calibration, or the simulator's camera pose), build ``agent_pos`` exactly as the dataset did (TCP position, TCP
rotation vector relative to the dataset's home orientation, tool), `Policy.observe` it (the policy applies the
dataset's recorded cloud processing), plan a new chunk when the current one is used up, and command the action's
TCP pose and tool. Then time passes: a caller-stepped simulated robot is ticked one control period, any other robot
is left to move while the loop sleeps until the next period. Each stage is timed (sensor, cloud, network,
command), and so is the loop period, so achieved rate and jitter are measured, not assumed. With a caller-stepped
`SimRobot` the loop produces exactly the actions `dp3-eval` does on the same scene (tests/test_deploy.py).

With an ``operator`` (`collect.takeover`: keyboard, SpaceMouse, gamepad, hand tracking, or the task's expert in
simulation) the loop asks it every step whether it wants control. A takeover discards the current chunk and starts
the operator's target at the robot's pose (bumpless); while the operator drives, its actions go to the robot
through the same commands (the safety layer stays in force) and the policy keeps observing; on hand-back the policy
restarts its observation history from the current frame and plans anew. A takeover restarts the rollout's step
budget: the operator gets the full ``max_steps`` to finish. Recorded rollouts carry ``intervention`` (1 where the
operator produced the action) per frame.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from dp3_toolkit.collect.hardware.camera_rig import CameraRig, RigFrame
from dp3_toolkit.collect.hardware.camera_source import CameraSource, frame_points, merge_points
from dp3_toolkit.collect.errors import CameraSourceError
from dp3_toolkit.collect.hardware.robot_io.base import RobotInterface, RobotIOError, RobotState
from dp3_toolkit.collect.rotations import matrix_to_rotvec, rotvec_to_matrix
from dp3_toolkit.policy.deploy import Policy
from dp3_toolkit.policy.errors import DeploymentError

STAGES = ("sensor", "cloud", "network", "command")


@dataclass
class Timing:
    """Seconds per control step for each stage, and the loop's period from one step's start to the next."""

    stages: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})
    periods: list[float] = field(default_factory=list)
    planned: list[bool] = field(default_factory=list)  # whether the step planned a new chunk

    def summary(self, target_period: float | None = None) -> dict[str, float]:
        out = {f"{s}_ms_median": 1e3 * float(np.median(v)) for s, v in self.stages.items() if v}
        out.update({f"{s}_ms_p95": 1e3 * float(np.percentile(v, 95)) for s, v in self.stages.items() if v})
        if self.periods:
            p = np.asarray(self.periods)
            out["rate_hz"] = float(1.0 / p.mean())
            out["jitter_ms"] = 1e3 * float(p.std())
            if target_period:
                out["late_steps"] = int((p > 1.5 * target_period).sum())
        return out


@dataclass
class Outcome:
    steps: int
    success: bool | None
    timing: Timing
    frames: dict[str, np.ndarray] | None = None
    takeovers: int = 0
    human_steps: int = 0


class RolloutInterrupted(DeploymentError):
    """The robot or the camera failed mid-rollout; ``partial`` holds what was recorded up to then."""

    def __init__(self, message: str, partial: Outcome) -> None:
        super().__init__(message)
        self.partial = partial


#: A frame's camera-to-base transform from the robot's state at that frame (eye-in-hand: through the TCP pose).
Extrinsics = Callable[[RobotState, object], np.ndarray]


class RobotRunner:
    """``extrinsics(state, frame)`` gives the camera-to-base transform of a frame (None: the frame's own); with a
    `CameraRig`, a list of them, one per camera in the rig's order (each camera placed by its own calibration)."""

    def __init__(self, policy: Policy, robot: RobotInterface, camera: CameraSource | CameraRig,
                 home_rotation: np.ndarray,
                 extrinsics: Extrinsics | list[Extrinsics | None] | None = None,
                 tick: Callable[[], None] | None = None, operator: Any = None) -> None:
        self.policy, self.robot, self.camera = policy, robot, camera
        self.operator = operator  # a collect.takeover.Operator, or None (the policy drives throughout)
        self.driver = "policy"  # who drives now: "policy" or "human"
        self.on_switch: Callable[[int, str], None] | None = None  # (step, new driver), e.g. a line in the terminal
        self.home = np.asarray(home_rotation, float)
        self.extrinsics = extrinsics
        self.tick = tick
        self.stop_event = threading.Event()  # set by the operator's stop (browser button, terminal key)
        self.on_step: Callable[[dict], None] | None = None  # e.g. the browser view's update
        hz = policy.meta.get("control_hz")
        self.period = 1.0 / float(hz) if hz else 0.1
        n_tool = len(policy.state_names) - 6
        if n_tool < 0 or policy.state_names[:3] != ["ee_x", "ee_y", "ee_z"]:
            raise DeploymentError(f"this checkpoint's state {policy.state_names} is not a TCP-pose layout (ee_x, ee_y, "
                                  f"ee_z, rotation vector, tool); the robot loop drives TCP-pose policies only")
        have = len(np.atleast_1d(robot.state().tool))
        if have != n_tool:
            raise DeploymentError(f"robot {robot.name} reports {have} tool value(s); this checkpoint was trained on "
                                  f"{n_tool} ({', '.join(policy.state_names[6:])}): use a checkpoint trained on data "
                                  f"from this robot and tool")

    def agent_pos(self, s: RobotState) -> np.ndarray:
        """The dataset's state layout from a robot reading (float32, as recorded)."""
        rv = matrix_to_rotvec(s.tcp_rotation @ self.home.T)
        return np.concatenate([s.tcp_position, rv, np.atleast_1d(s.tool)]).astype(np.float32)

    def run_episode(self, max_steps: int, done: Callable[[], bool] | None = None, record: bool = False,
                    seed: int | None = None) -> Outcome:
        """One rollout: until ``done()`` says so or ``max_steps`` control steps."""
        p = self.policy
        p.reset()
        if seed is not None:
            p.seed(seed)
        self.driver = "policy"
        self._takeovers = self._human_steps = 0
        if self.operator is not None and hasattr(self.operator, "reset"):
            self.operator.reset()
        timing = Timing()
        frames: dict[str, list] = {}
        start = last = time.perf_counter()
        try:
            return self._loop(max_steps, done, record, timing, frames, start, last)
        except (RobotIOError, CameraSourceError) as exc:
            n = len(timing.stages["sensor"])
            raise RolloutInterrupted(f"the rollout stopped after {n} steps: {exc}",
                                     Outcome(n, False, timing, _stack(frames) if record and frames else None,
                                             self._takeovers, self._human_steps)) from exc

    def _switch(self, step: int, state: RobotState) -> None:
        """Hand control to the operator (bumpless) or back to the policy (a fresh observation history)."""
        if self.driver == "policy":
            self.operator.begin(state, self.home)
            self.driver = "human"
            self._takeovers += 1
        else:
            self.operator.end()
            self.policy.reset()
            self.driver = "policy"
        if self.on_switch is not None:
            self.on_switch(step, self.driver)

    def _loop(self, max_steps, done, record, timing, frames, start, last) -> Outcome:
        p = self.policy
        chunk: list[np.ndarray] = []
        plan_index = 0
        step, limit = -1, max_steps
        while step + 1 < limit:
            step += 1
            if self.stop_event.is_set():
                self.robot.stop()
                raise RobotIOError("stopped by the operator")
            t0 = time.perf_counter()
            if step:
                timing.periods.append(t0 - last)
            last = t0
            rig = self.camera.read()
            state = self.robot.state()
            if rig is None:
                raise DeploymentError("the camera stopped delivering frames")
            shots = rig.frames if isinstance(rig, RigFrame) else [rig]
            frame = shots[0]
            t1 = time.perf_counter()
            if self.operator is not None and len(self.operator.requests(state, step)) % 2:
                self._switch(step, state)
                chunk = []
                if self.driver == "human":
                    limit = step + max_steps
            human = self.driver == "human"
            use_rgb = p.processing is not None and p.processing.use_rgb
            poses = self.extrinsics if isinstance(self.extrinsics, list) else [self.extrinsics] * len(shots)
            parts = [frame_points(f, ext(state, f) if ext is not None else f.extrinsics, use_rgb)
                     for f, ext in zip(shots, poses, strict=True)]
            points, colors = merge_points(parts)
            obs = {"points": points, "colors": colors, "agent_pos": self.agent_pos(state)}
            p.observe(obs)
            t2 = time.perf_counter()
            if human:
                action = np.asarray(self.operator.command(state, self.period), np.float64)
                plan_index = 0
                self._human_steps += 1
            else:
                if chunk:
                    plan_index += 1
                else:
                    chunk = list(p.plan())
                    plan_index = 0
                action = chunk.pop(0)
            t3 = time.perf_counter()
            self.robot.command_tcp(action[:3], rotvec_to_matrix(action[3:6]) @ self.home)
            self.robot.command_tool(action[6:])
            t4 = time.perf_counter()
            for name, dt in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                timing.stages[name].append(dt)
            timing.planned.append(plan_index == 0)
            if self.on_step is not None:
                self.on_step({"step": step, "point_cloud": p.history[-1]["point_cloud"], "agent_pos": obs["agent_pos"],
                              "plan": None if human else p.last_plan, "action": action, "driver": self.driver,
                              "operator": self.operator.status_text() if self.operator is not None else None,
                              "stage_ms": {k: 1e3 * timing.stages[k][-1] for k in STAGES}})
            if record:
                row = {"state": obs["agent_pos"], "action": action.astype(np.float32),
                       "point_cloud": p.history[-1]["point_cloud"], "depth": frame.depth,
                       "joint_pos": state.joints if state.joints is not None else state.joint_pos.astype(np.float32),
                       "joint_vel": (state.joint_vel if state.joint_vel is not None
                                     else np.zeros_like(state.joint_pos, dtype=np.float32)),
                       "timestamp": np.float64(t0 - start),
                       "plan": (p.last_plan if p.last_plan is not None and not human else
                                np.zeros((p.config.horizon, len(action)))).astype(np.float32),
                       "plan_index": np.int32(plan_index)}
                if isinstance(rig, RigFrame):  # every fused camera's depth, as the training data had it, and the skew
                    for name, f in zip(self.camera.names[1:], shots[1:]):
                        row[f"depth_{name}"] = f.depth
                    row["camera_skew"] = np.float32(rig.skew)
                if self.operator is not None:
                    row["intervention"] = np.uint8(human)
                for k, v in row.items():
                    frames.setdefault(k, []).append(np.asarray(v))
            if self.tick is not None:
                self.tick()
            else:
                delay = t0 + self.period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            if done is not None and done():
                return Outcome(step + 1, True, timing, _stack(frames) if record else None, self._takeovers,
                               self._human_steps)
        return Outcome(step + 1, False if done is not None else None, timing, _stack(frames) if record else None,
                       self._takeovers, self._human_steps)


def _stack(frames: dict[str, list]) -> dict[str, np.ndarray]:
    return {k: np.stack(v) for k, v in frames.items()}

"""`Retargeter`: one hand-tracking frame → joint targets for the whole arm + hand robot, and the workcell action.

It owns a `HandRetargeter` (fingers, on the hand-only model), a `WristMapper` and an `ArmSolver` (arm, on the
arm-only model; absent for a hand without an arm). ``step(frame)`` returns a `RetargetOutput`; ``action(output,
names)`` lays it out as the workcell's action (``ee_x … ee_rz`` as the TCP position and rotation vector reached by the
arm solution, then joint targets by joint name).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import mink
import mujoco
import numpy as np

from dp3_toolkit.retarget.arm import ArmSolver, WristMapper
from dp3_toolkit.retarget.config import ALLEGRO_RIGHT, HandModel, RetargetConfig
from dp3_toolkit.retarget.errors import RetargetError
from dp3_toolkit.retarget.hand import HandRetargeter
from dp3_toolkit.retarget.landmarks import HandFrame
from dp3_toolkit.retarget.model import split_model

EE_NAMES = ("ee_x", "ee_y", "ee_z", "ee_rx", "ee_ry", "ee_rz")


@dataclass(frozen=True)
class RetargetOutput:
    """The robot targets for one frame. ``arm_q`` is None for a hand without an arm."""

    t: float
    tracked: bool
    hand_q: np.ndarray
    arm_q: np.ndarray | None
    ee_position: np.ndarray
    ee_rotation: np.ndarray


class Retargeter:
    """Human hand frames → arm and hand joint targets, with mink IK in MuJoCo."""

    def __init__(self, model: mujoco.MjSpec | str | Path, hand: HandModel = ALLEGRO_RIGHT,
                 config: RetargetConfig | None = None) -> None:
        self.config = config or RetargetConfig()
        self.split = split_model(model, hand)
        self.hand = HandRetargeter(self.split, hand, self.config)
        self.wrist = WristMapper(self.config)
        self.arm: ArmSolver | None = None
        if self.split.arm is not None:
            m = self.split.arm
            has_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, hand.ee_site) >= 0
            self.arm = ArmSolver(m, self.split.arm_joints, hand.ee_site if has_site else hand.palm,
                                 "site" if has_site else "body", self.config.arm_iterations, self.config.solver)
        self._last_t: float | None = None
        self._ee: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.eye(3))
        self.reset()

    @property
    def hand_joint_names(self) -> tuple[str, ...]:
        return self.split.hand_joints

    @property
    def arm_joint_names(self) -> tuple[str, ...]:
        return self.split.arm_joints

    def reset(self, arm_q: np.ndarray | None = None, hand_q: np.ndarray | None = None) -> None:
        """Start a new sequence with the robot at ``arm_q`` / ``hand_q`` (defaults: the model's reference pose and
        mid-range fingers); the clutch engages and the wrist re-anchors on the next tracked frame."""
        self.hand.reset(hand_q)
        self.wrist = WristMapper(self.config)
        if self.arm is not None:
            self.arm.reset(arm_q)
            self._ee = self.arm.pose()
        self._last_t = None

    def clutch(self, engaged: bool) -> None:
        """Engage (follow the wrist) or disengage (hold the arm while the operator repositions)."""
        self.wrist.clutch(engaged)

    def step(self, frame: HandFrame) -> RetargetOutput:
        dt = None if self._last_t is None else frame.t - self._last_t
        self._last_t = frame.t
        hand_q = self.hand.step(frame.landmarks, dt, frame.handedness)
        if not frame.tracked:
            self.wrist.release()
        pos, rot = self.wrist.target(frame.wrist_pose if frame.tracked else None, *self._ee)
        arm_q = None
        if self.arm is not None:
            arm_q = self.arm.solve(pos, rot)
            pos, rot = self.arm.pose()
        self._ee = (pos, rot)
        return RetargetOutput(frame.t, frame.tracked, hand_q, arm_q, pos.copy(), rot.copy())

    def run(self, frames: Iterable[HandFrame]) -> Iterator[RetargetOutput]:
        for f in frames:
            yield self.step(f)

    def action(self, out: RetargetOutput, names: Sequence[str]) -> np.ndarray:
        """``out`` in an action layout given by channel names (``ee_*``, then joint names)."""
        values: dict[str, float] = dict(zip(self.hand_joint_names, out.hand_q))
        if out.arm_q is not None:
            values.update(zip(self.arm_joint_names, out.arm_q))
        rv = mink.SO3.from_matrix(out.ee_rotation).log()
        values.update(zip(EE_NAMES, (*out.ee_position, *rv)))
        missing = [n for n in names if n not in values]
        if missing:
            raise RetargetError(f"the retargeter has no value for action channels {missing}; it provides "
                                f"{', '.join(values)}")
        return np.array([values[n] for n in names])

"""Per-operator scale: fit the human → robot hand size ratio from one flat-hand pose."""

from __future__ import annotations

import numpy as np

from dp3_toolkit.retarget.hand import HandRetargeter
from dp3_toolkit.retarget.landmarks import check_landmarks, hand_lengths


def calibrate_scale(hand: HandRetargeter, flat_hand: np.ndarray, open_q: np.ndarray | None = None) -> float:
    """The scale that maps this operator's flat hand (landmarks, fingers straight) onto the robot's open hand.

    It is the median over fingers of (robot wrist→tip length at ``open_q``, default all-zero joints clipped to the
    ranges) / (human wrist→tip length). Pass it as ``RetargetConfig(scale=...)``.
    """
    lm = check_landmarks(flat_hand, "flat-hand landmarks")
    human = hand_lengths(lm, hand.names.human_tips)
    q = np.clip(np.zeros(len(hand.joint_names)) if open_q is None else open_q, hand.lower, hand.upper)
    robot = np.linalg.norm(hand.tip_vectors(q), axis=1)
    return float(np.median(robot / np.maximum(human, 1e-6)))

"""Synthetic human hands made from known Allegro poses, for retargeting tests (no camera, no data files).

A synthetic hand's wrist → joint and wrist → fingertip geometry is the robot's at a joint configuration, divided
by the retargeting scale, in a palm frame whose axes equal MANO's; retargeting it should give that configuration
back. Landmarks that the retargeter does not use (pinky, knuckles) are filled in plausibly.
"""

from __future__ import annotations

import numpy as np

from dp3_toolkit.retarget import HandFrame, HandRetargeter


def synthetic_landmarks(hand: HandRetargeter, q: np.ndarray, scale: float | None = None) -> np.ndarray:
    scale = scale or hand.config.scale
    data = hand.forward(q)
    rot = data.body(hand.names.palm).xmat.reshape(3, 3)
    w = data.site(hand.names.wrist_site).xpos
    lm = np.zeros((21, 3))
    for i, s in zip(hand.names.human_tips, hand.names.tip_sites):
        lm[i] = (data.site(s).xpos - w) @ rot
    for i, b in zip(hand.names.human_joints, hand.names.joint_bodies):
        lm[i] = (data.body(b).xpos - w) @ rot
    lm[9] = [0.0, 0.0, 0.095]  # middle knuckle straight up the palm
    lm[5] = [0.0, 0.043, 0.093]  # index knuckle toward the thumb side
    lm[13] = [0.0, -0.043, 0.093]
    lm[17] = [0.0, -0.075, 0.085]
    lm[1], lm[2] = 0.3 * lm[3], 0.6 * lm[3]
    for knuckle, pip, dip in ((5, 6, 7), (9, 10, 11), (13, 14, 15)):
        lm[pip] = 0.5 * (lm[knuckle] + lm[dip])
    lm[18], lm[19], lm[20] = lm[17] + [0, 0, 0.03], lm[17] + [0, 0, 0.05], lm[17] + [0, 0, 0.065]
    return lm / scale


def rigid(lm: np.ndarray, rot: np.ndarray, shift: np.ndarray) -> np.ndarray:
    return lm @ rot.T + shift


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def smooth_poses(hand: HandRetargeter, n: int, rng: np.random.Generator, keys: int = 4) -> np.ndarray:
    """(n, dof) joint trajectories through ``keys`` random in-range poses (cosine blends)."""
    lo, hi = hand.lower, hand.upper
    key = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), size=(keys, len(lo)))
    s = np.linspace(0, keys - 1, n)
    i = np.minimum(s.astype(int), keys - 2)
    u = (1 - np.cos(np.pi * (s - i))) / 2
    return key[i] * (1 - u[:, None]) + key[i + 1] * u[:, None]


def frames_from_poses(hand: HandRetargeter, poses: np.ndarray, fps: float = 30.0,
                      wrist_path: np.ndarray | None = None) -> list[HandFrame]:
    out = []
    for k, q in enumerate(poses):
        pose = None
        if wrist_path is not None:
            pose = np.eye(4)
            pose[:3, 3] = wrist_path[k]
        out.append(HandFrame(k / fps, synthetic_landmarks(hand, q), pose))
    return out

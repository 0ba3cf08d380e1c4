"""retarget/landmarks.py: the wrist frame, handedness, and landmark checks."""

from __future__ import annotations

import numpy as np
import pytest

from dp3_toolkit.collect.sim.robots.allegro import hand_xml
from dp3_toolkit.retarget import HandRetargeter, LandmarkError, RetargetConfig, check_landmarks, wrist_frame
from dp3_toolkit.retarget.landmarks import hand_lengths
from tests.hand_helpers import random_rotation, rigid, synthetic_landmarks


@pytest.fixture(scope="module")
def hand() -> HandRetargeter:
    return HandRetargeter(hand_xml(), config=RetargetConfig(method="vector"))


def test_wrist_frame_is_palm_frame_and_rigid_invariant(hand):
    lm = synthetic_landmarks(hand, hand.q)
    kp, rot = wrist_frame(lm)
    np.testing.assert_allclose(rot, np.eye(3), atol=1e-9)  # built in MANO axes: x palm normal, z to the fingers
    rng = np.random.default_rng(3)
    for _ in range(5):
        r = random_rotation(rng)
        kp2, rot2 = wrist_frame(rigid(lm, r, rng.normal(size=3)))
        np.testing.assert_allclose(kp2, kp, atol=1e-9)
        np.testing.assert_allclose(rot2, r, atol=1e-9)


def test_left_hand_frame_is_the_mirrored_right_frame(hand):
    lm = synthetic_landmarks(hand, hand.q)
    mirrored = lm * [1.0, -1.0, 1.0]  # a left hand is the right hand reflected
    kp_l, rot_l = wrist_frame(mirrored, "left")
    kp_r, _ = wrist_frame(lm, "right")
    # MANO's left frame is the right one reflected in y (as left robot hands are built): the same fingers, mirrored
    np.testing.assert_allclose(kp_l, kp_r * [1.0, -1.0, 1.0], atol=1e-9)
    assert np.linalg.det(rot_l) == pytest.approx(1.0)


def test_bad_landmarks_are_refused_clearly():
    with pytest.raises(LandmarkError, match=r"21 landmarks × 3 .* got shape \(20, 3\)"):
        check_landmarks(np.zeros((20, 3)))
    bad = np.ones((21, 3))
    bad[8, 1] = np.nan
    with pytest.raises(LandmarkError, match="index_tip"):
        check_landmarks(bad)
    with pytest.raises(LandmarkError, match="handedness"):
        wrist_frame(np.random.default_rng(0).normal(size=(21, 3)), "both")


def test_hand_lengths(hand):
    lm = synthetic_landmarks(hand, np.clip(np.zeros(16), hand.lower, hand.upper))
    lengths = hand_lengths(lm) * hand.config.scale
    np.testing.assert_allclose(lengths, np.linalg.norm(hand.tip_vectors(np.clip(np.zeros(16), hand.lower,
                                                                                hand.upper)), axis=1), atol=1e-9)

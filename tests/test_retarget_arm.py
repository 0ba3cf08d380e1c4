"""retarget/arm.py and retarget/retargeter.py: wrist → end effector with a clutch, the arm + hand output."""

from __future__ import annotations

import numpy as np
import pytest

from dp3_toolkit.collect.sim.robots import get_robot
from dp3_toolkit.collect.sim.robots.allegro import hand_xml
from dp3_toolkit.retarget import HandFrame, RetargetConfig, RetargetError, Retargeter, WristMapper
from dp3_toolkit.retarget.retargeter import EE_NAMES
from tests.hand_helpers import synthetic_landmarks


def _pose(p, rot=None) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = p
    if rot is not None:
        t[:3, :3] = rot
    return t


def test_wrist_mapper_translation_rotation_and_clutch():
    cfg = RetargetConfig(workspace=None, workspace_scale=2.0)
    m = WristMapper(cfg)
    ee_p, ee_r = np.array([0.5, 0.0, 0.4]), np.eye(3)
    p, r = m.target(_pose([0.0, 0.0, 0.6]), ee_p, ee_r)  # anchors
    np.testing.assert_allclose(p, ee_p)
    p, _ = m.target(_pose([0.0, 0.0, 0.5]), ee_p, ee_r)  # 10 cm toward the camera → 20 cm forward
    np.testing.assert_allclose(p, ee_p + [0.2, 0.0, 0.0], atol=1e-12)
    p, _ = m.target(_pose([0.05, -0.05, 0.6]), ee_p, ee_r)  # +x and up in the camera → left and up
    np.testing.assert_allclose(p, ee_p + [0.0, 0.1, 0.1], atol=1e-12)
    c, s = np.cos(0.3), np.sin(0.3)
    _, r = m.target(_pose([0.0, 0.0, 0.6], [[1, 0, 0], [0, c, -s], [0, s, c]]), ee_p, ee_r)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    assert np.arccos((np.trace(r) - 1) / 2) == pytest.approx(0.3)
    # clutch: released, the robot holds wherever it is; re-engaged, motion continues from there, no jump
    moved = ee_p + [0.1, 0.0, 0.0]
    m.clutch(False)
    p, _ = m.target(_pose([0.3, 0.3, 0.2]), moved, ee_r)
    np.testing.assert_allclose(p, moved)
    m.clutch(True)
    p, _ = m.target(_pose([0.3, 0.3, 0.2]), moved, ee_r)
    np.testing.assert_allclose(p, moved)
    p, _ = m.target(_pose([0.3, 0.3, 0.15]), moved, ee_r)
    np.testing.assert_allclose(p, moved + [0.1, 0.0, 0.0], atol=1e-12)


def test_workspace_bounds_the_target():
    m = WristMapper(RetargetConfig(workspace=((0.3, -0.2, 0.1), (0.7, 0.2, 0.6))))
    m.target(_pose([0, 0, 0.6]), np.array([0.5, 0, 0.4]), np.eye(3))
    p, _ = m.target(_pose([0, 0, -0.4]), np.array([0.5, 0, 0.4]), np.eye(3))
    np.testing.assert_allclose(p, [0.7, 0.0, 0.4])


def test_arm_and_hand_from_one_frame_stream():
    robot = get_robot("allegro")
    r = Retargeter(robot.spec())
    assert r.arm_joint_names == robot.roles.arm_joints
    assert r.hand_joint_names == robot.roles.tool_joints
    r.reset(arm_q=np.asarray(robot.roles.arm_home))
    lm = synthetic_landmarks(r.hand, r.hand.q)
    start = r.step(HandFrame(0.0, lm, _pose([0, 0, 0.6])))
    outs = [r.step(HandFrame(k / 30, lm, _pose([0, 0, 0.6 - 0.002 * k]))) for k in range(1, 31)]
    moved = outs[-1].ee_position - start.ee_position
    np.testing.assert_allclose(moved, [0.06, 0.0, 0.0], atol=2e-3)  # 6 cm toward the camera: 6 cm forward
    np.testing.assert_allclose(outs[-1].ee_rotation, start.ee_rotation, atol=5e-3)
    names = [*EE_NAMES, *robot.roles.tool_names]
    a = r.action(outs[-1], names)
    assert a.shape == (22,)
    np.testing.assert_allclose(a[:3], outs[-1].ee_position)
    np.testing.assert_allclose(a[6:], outs[-1].hand_q)
    with pytest.raises(RetargetError, match="no value for action channels"):
        r.action(outs[-1], ["gripper_opening"])
    lost = r.step(HandFrame(1.1, None))
    np.testing.assert_allclose(lost.ee_position, outs[-1].ee_position, atol=1e-9)  # lost tracking holds
    back = r.step(HandFrame(1.2, lm, _pose([0.2, 0.2, 0.3])))  # re-acquired far away: re-anchors, no jump
    np.testing.assert_allclose(back.ee_position, outs[-1].ee_position, atol=2e-3)


def test_hand_without_arm_has_no_arm_output():
    r = Retargeter(hand_xml())
    assert r.arm is None and r.arm_joint_names == ()
    out = r.step(HandFrame(0.0, synthetic_landmarks(r.hand, r.hand.q)))
    assert out.arm_q is None and out.hand_q.shape == (16,)

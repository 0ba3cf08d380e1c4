"""retarget/hand.py: fingers from landmarks — round trips, pinches, limits, filtering, lost tracking, real model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dp3_toolkit.collect.sim.robots.allegro import hand_xml
from dp3_toolkit.retarget import ALLEGRO_RIGHT, HandModel, HandModelError, HandRetargeter, RetargetConfig, RetargetError
from dp3_toolkit.retarget import calibrate_scale, evaluate
from dp3_toolkit.retarget.metrics import jitter, limit_violations
from tests.hand_helpers import frames_from_poses, smooth_poses, synthetic_landmarks


@pytest.mark.parametrize("method", ["vector", "dexpilot"])
def test_known_poses_come_back(method):
    hand = HandRetargeter(hand_xml(), config=RetargetConfig(method=method, first_iterations=60))
    rng = np.random.default_rng(0)
    joint_err, tip_err = [], []
    for _ in range(12):
        lo, hi = hand.lower, hand.upper
        q = rng.uniform(lo + 0.15 * (hi - lo), hi - 0.15 * (hi - lo))
        hand.reset()
        out = hand.step(synthetic_landmarks(hand, q))
        joint_err.append(np.abs(out - q).max())
        tip_err.append(np.abs(hand.tip_vectors(out) - hand.tip_vectors(q)).max())
    assert np.median(joint_err) < 0.02, joint_err
    assert np.median(tip_err) < 1e-3, tip_err


def test_streaming_tracks_a_smooth_motion():
    hand = HandRetargeter(hand_xml(), config=RetargetConfig(method="vector"))
    poses = smooth_poses(hand, 90, np.random.default_rng(1))
    frames = frames_from_poses(hand, poses)
    m = evaluate(hand, frames)
    assert m.limit_violations == 0
    assert m.vector_error_mm_mean < 3.0, m  # the low-pass filter's lag included (0.02 mm without it)
    assert m.solves_per_s > 100


def _pinch(hand: HandRetargeter, n: int = 30) -> list[np.ndarray]:
    """An open hand whose thumb and index tips move together until they touch."""
    q = np.clip(np.array([0, 0.3, 0.3, 0.3] * 3 + [1.0, 0.5, 0.4, 0.4]), hand.lower, hand.upper)
    lm = synthetic_landmarks(hand, q)
    mid = (lm[4] + lm[8]) / 2
    seq = []
    for s in np.linspace(0, 1, n):
        x = lm.copy()
        x[4] = lm[4] + s * (mid - lm[4]) * 0.95
        x[8] = lm[8] + s * (mid - lm[8]) * 0.95
        seq.append(x)
    return seq


def _thumb_index(hand: HandRetargeter, q: np.ndarray) -> float:
    tips = hand.tip_positions_world(q)
    return float(np.linalg.norm(tips[0] - tips[1]))


def test_pinch_closes_with_dexpilot():
    dist = {}
    for method in ("vector", "dexpilot"):
        hand = HandRetargeter(hand_xml(), config=RetargetConfig(method=method))
        start = None
        for lm in _pinch(hand):
            out = hand.step(lm)
            start = start if start is not None else _thumb_index(hand, out)
        for _ in range(10):  # hold the pinch
            out = hand.step(lm)
        dist[method] = (start, _thumb_index(hand, out))
    assert dist["dexpilot"][1] < 0.02, dist  # the robot's thumb and index tips (nearly) touch
    assert dist["dexpilot"][1] < 0.5 * dist["vector"][1], dist
    assert dist["dexpilot"][1] < 0.5 * dist["dexpilot"][0], dist


def test_filter_and_velocity_bound_limit_jitter():
    base = HandRetargeter(hand_xml(), config=RetargetConfig(low_pass=1.0, velocity_limit=None))
    rng = np.random.default_rng(2)
    q = np.clip(np.array([0.1, 0.6, 0.5, 0.4] * 3 + [1.0, 0.4, 0.5, 0.4]), base.lower, base.upper)
    lm = synthetic_landmarks(base, q)
    noisy = [lm + rng.normal(scale=0.004, size=lm.shape) for _ in range(60)]
    out = {}
    for name, cfg in {"raw": RetargetConfig(low_pass=1.0, velocity_limit=None),
                      "filtered": RetargetConfig(low_pass=0.3, velocity_limit=None),
                      "bounded": RetargetConfig(low_pass=1.0, velocity_limit=1.5)}.items():
        hand = HandRetargeter(hand_xml(), config=cfg)
        out[name] = np.array([hand.step(x, dt=1 / 30) for x in noisy])
    j = {k: jitter(v[5:]) for k, v in out.items()}
    assert j["filtered"] < 0.5 * j["raw"], j
    step = np.abs(np.diff(out["bounded"][1:], axis=0)).max()  # after the first (unbounded) frame
    assert step <= 1.5 / 30 + 1e-6, step


def test_lost_tracking_holds_the_last_pose():
    hand = HandRetargeter(hand_xml())
    q = np.clip(np.full(16, 0.4), hand.lower, hand.upper)
    a = hand.step(synthetic_landmarks(hand, q))
    for _ in range(3):
        np.testing.assert_array_equal(hand.step(None), a)


def test_extreme_landmarks_never_violate_limits():
    """The QP's limit constraints hold on its own solutions (the final clip is only a safety net): noisy, far
    out-of-reach landmarks push many joints against their limits without crossing them."""
    hand = HandRetargeter(hand_xml())
    rng = np.random.default_rng(4)
    base = synthetic_landmarks(hand, hand.q)
    solved = []
    for k in range(40):
        hand.step(base + rng.normal(scale=0.05, size=base.shape) * (k % 3 != 0))
        solved.append(hand.q_solved)
    solved = np.array(solved)
    assert limit_violations(solved, hand.lower, hand.upper) == 0
    at_limit = (np.abs(solved - hand.lower) < 1e-3) | (np.abs(solved - hand.upper) < 1e-3)
    assert at_limit.sum() >= 10  # the limits were actually pressed, so the check above tested something
    assert limit_violations(solved, hand.lower + 0.01, hand.upper - 0.01) > 0  # and the counter counts


def test_calibrate_scale_recovers_the_hand_ratio():
    hand = HandRetargeter(hand_xml())
    flat = np.clip(np.zeros(16), hand.lower, hand.upper)
    lm = synthetic_landmarks(hand, flat, scale=1.45)
    assert calibrate_scale(hand, lm) == pytest.approx(1.45, rel=1e-6)


def test_config_and_model_errors():
    with pytest.raises(RetargetError, match="unknown retargeting method"):
        RetargetConfig(method="magic")
    with pytest.raises(RetargetError, match="low_pass"):
        RetargetConfig(low_pass=0.0)
    with pytest.raises(HandModelError, match="no body 'hand_base'"):
        HandRetargeter(hand_xml(), HandModel(palm="hand_base"))
    with pytest.raises(HandModelError, match="no site 'index_tip'"):
        HandRetargeter(hand_xml(), HandModel(tip_sites=("th_tip", "index_tip", "mf_tip", "rf_tip")))
    with pytest.raises(HandModelError, match="does not exist"):
        HandRetargeter("/nonexistent/hand.xml")


def _wonik(shared):
    path = shared / "models" / "wonik_allegro" / "right_hand.xml"
    if not path.is_file():
        pytest.skip("the Wonik Allegro model is not in ../shared")
    spec = mujoco.MjSpec.from_file(str(path))
    bodies = {b.name: b for b in spec.bodies}
    for f in ("ff", "mf", "rf"):
        bodies[f"{f}_tip"].add_site(name=f"{f}_tip", pos=[0, 0, 0.0387])
    bodies["th_tip"].add_site(name="th_tip", pos=[0, 0, 0.0543])
    bodies["palm"].add_site(name="wrist", pos=[0, 0, -0.095])
    return spec


def test_results_hold_on_the_real_allegro_model(shared):
    spec = _wonik(shared)
    ours = HandRetargeter(hand_xml())
    real = HandRetargeter(spec, ALLEGRO_RIGHT)
    assert real.joint_names == ours.joint_names
    rng = np.random.default_rng(5)
    poses = smooth_poses(ours, 60, rng)
    for q in poses[::10]:  # same kinematics: fingertip vectors agree
        np.testing.assert_allclose(real.tip_vectors(q), ours.tip_vectors(q), atol=1e-6)
    frames = frames_from_poses(ours, poses)
    m_real, m_ours = evaluate(real, frames), evaluate(ours, frames)
    assert m_real.limit_violations == 0
    assert m_real.vector_error_mm_mean == pytest.approx(m_ours.vector_error_mm_mean, abs=0.5)
    q = np.clip(np.full(16, 0.5), ours.lower, ours.upper)
    real.reset()
    out = real.step(synthetic_landmarks(ours, q))
    assert np.abs(real.tip_vectors(out) - ours.tip_vectors(q)).max() < 2e-3

"""Retargeting quality and speed, as functions of a sequence of frames and the retargeter's outputs.

- **fingertip-vector error** (mm): ‖robot wrist→tip − scale·human wrist→tip‖ per fingertip, in the palm frame;
- **pinch distance** (mm): the robot's thumb–finger tip distance on frames where the human pinches (< 3 cm);
- **joint-limit violations**: joint values of the solver's own solutions (before the retargeter's final safety clip)
  more than 1e-6 rad outside the model's ranges, counted — what the QP's limit constraints achieve;
- **jitter** (rad): mean |Δq| between consecutive outputs, over joints and frames;
- **rate**: solves per second, single-threaded, from the measured solve time alone.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from dp3_toolkit.retarget.hand import HandRetargeter
from dp3_toolkit.retarget.landmarks import HandFrame


@dataclass(frozen=True)
class RetargetMetrics:
    frames: int
    tracked: int
    vector_error_mm_mean: float
    vector_error_mm_p95: float
    pinch_frames: int
    pinch_distance_mm_mean: float
    limit_violations: int
    jitter_rad: float
    solves_per_s: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def vector_errors(hand: HandRetargeter, frames: Sequence[HandFrame], outputs: np.ndarray) -> np.ndarray:
    """(tracked frames, tips) fingertip-vector errors in metres."""
    errs = []
    for f, q in zip(frames, outputs):
        if f.landmarks is None:
            continue
        kp = hand.human_keypoints(f.landmarks, f.handedness)
        human = hand.config.scale * (kp[list(hand.names.human_tips)] - kp[0])
        errs.append(np.linalg.norm(hand.tip_vectors(q) - human, axis=1))
    return np.array(errs)


def pinch_distances(hand: HandRetargeter, frames: Sequence[HandFrame], outputs: np.ndarray,
                    threshold: float = 0.03) -> np.ndarray:
    """Robot thumb–finger tip distances (m) on every (frame, finger) where the human's is below ``threshold``."""
    out = []
    tips = list(hand.names.human_tips)
    for f, q in zip(frames, outputs):
        if f.landmarks is None:
            continue
        h = f.landmarks[tips]
        d_h = np.linalg.norm(h[1:] - h[0], axis=1)
        if (d_h < threshold).any():
            r = hand.tip_positions_world(q)
            d_r = np.linalg.norm(r[1:] - r[0], axis=1)
            out.extend(d_r[d_h < threshold])
    return np.array(out)


def limit_violations(q: np.ndarray, lower: np.ndarray, upper: np.ndarray, tol: float = 1e-6) -> int:
    """Joint values more than ``tol`` rad outside their limits."""
    q = np.asarray(q)
    return int(((q < lower - tol) | (q > upper + tol)).sum())


def jitter(q: np.ndarray) -> float:
    q = np.asarray(q)
    return float(np.abs(np.diff(q, axis=0)).mean()) if len(q) > 1 else 0.0


def evaluate(hand: HandRetargeter, frames: Sequence[HandFrame]) -> RetargetMetrics:
    """Retarget ``frames`` from a fresh start and measure the result (solve time measured per frame)."""
    hand.reset()
    outputs, solved, spent = [], [], 0.0
    prev_t = None
    for f in frames:
        dt = None if prev_t is None else f.t - prev_t
        prev_t = f.t
        t0 = time.perf_counter()
        outputs.append(hand.step(f.landmarks, dt, f.handedness))
        spent += time.perf_counter() - t0
        if f.landmarks is not None:
            solved.append(hand.q_solved)
    q = np.array(outputs)
    err = vector_errors(hand, frames, q) * 1000
    pinch = pinch_distances(hand, frames, q) * 1000
    return RetargetMetrics(
        frames=len(frames), tracked=sum(f.tracked for f in frames),
        vector_error_mm_mean=float(err.mean()) if err.size else float("nan"),
        vector_error_mm_p95=float(np.percentile(err, 95)) if err.size else float("nan"),
        pinch_frames=int(pinch.size), pinch_distance_mm_mean=float(pinch.mean()) if pinch.size else float("nan"),
        limit_violations=limit_violations(np.array(solved).reshape(-1, len(hand.lower)), hand.lower, hand.upper),
        jitter_rad=jitter(q),
        solves_per_s=len(frames) / spent if spent > 0 else float("inf"),
    )

"""Hand retargeting on the real 621-frame recording: quality and speed of each cost term, MediaPipe → retarget.

Run: python bench/retarget_speed.py [--video ../shared/data/human_hand_video.mp4] [--landmarks cached.npz]

MediaPipe runs once (here if the 'hand' extra is installed, else in the test set-up's .venv-hand) and its landmarks
are cached; retargeting is then timed single-threaded, excluding MediaPipe. Variants, each on our mesh-free Allegro
right hand, from the same landmarks:

- position baseline: one stock mink FrameTask per fingertip (the mink examples' recipe), no temporal term, no
  velocity bound, no filter — the plain fingertip-position formulation;
- vector: the same targets as one stacked `VectorTask` (wrist → tips);
- + joints: wrist → distal-joint vectors at weight 0.1;
- + temporal/velocity: the pull toward the previous frame and the per-frame velocity bound;
- dexpilot: + thumb–finger and finger–finger vectors with pinch projection;
- dexpilot + filter: the default (low-pass 0.6);
- full Retargeter: the default plus the arm (wrist → end effector, mink FrameTask on the Panda + Allegro model).

Ratios are against the position baseline in the same run. With ``--dex-python`` (see bench/dex_baseline.py)
dex-retargeting 0.5.0 runs its own Allegro vector and DexPilot configs on the same frames and the same kinematics,
scored with the same metrics.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from dp3_toolkit import collect  # noqa: E402,F401
from dp3_toolkit.collect.sim.robots import get_robot  # noqa: E402
from dp3_toolkit.collect.sim.robots.allegro import hand_xml  # noqa: E402
from dp3_toolkit.retarget import HandRetargeter, LandmarkFile, RetargetConfig, Retargeter, evaluate  # noqa: E402
from dp3_toolkit.retarget.metrics import jitter, limit_violations, pinch_distances, vector_errors  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dex_baseline import write_urdf  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def landmarks(video: Path, cache: Path | None) -> Path:
    if cache and cache.is_file():
        return cache
    out = cache or Path(tempfile.mkdtemp()) / "video.npz"
    python = sys.executable if importlib.util.find_spec("mediapipe") else str(ROOT / ".venv-hand" / "bin" / "python")
    t0 = time.perf_counter()
    r = subprocess.run([python, "-m", "dp3_toolkit.retarget.cli", "track", f"video:{video}", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        sys.exit(f"MediaPipe failed ({python}): {r.stderr[-1500:]}")
    print(f"MediaPipe: {r.stdout.strip()} (wall {time.perf_counter() - t0:.1f} s incl. start-up)")
    return out


VARIANTS = {
    "position baseline": dict(method="position"),
    "vector": dict(method="vector", joint_weight=0.0, temporal_cost=0.0, velocity_limit=None, low_pass=1.0),
    "+ joints": dict(method="vector", temporal_cost=0.0, velocity_limit=None, low_pass=1.0),
    "+ temporal/velocity": dict(method="vector", low_pass=1.0),
    "dexpilot": dict(method="dexpilot", low_pass=1.0),
    "dexpilot + filter (default)": dict(),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--video", type=Path, default=ROOT.parent / "shared" / "data" / "human_hand_video.mp4")
    ap.add_argument("--landmarks", type=Path, help="cache file for MediaPipe's landmarks")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes per variant (best is reported)")
    ap.add_argument("--dex-python", help="an interpreter with dex_retargeting installed (see bench/dex_baseline.py)")
    args = ap.parse_args()
    frames = list(LandmarkFile(landmarks(args.video, args.landmarks)))
    print(f"{len(frames)} frames, {sum(f.tracked for f in frames)} tracked\n")
    rows = []
    for name, kw in VARIANTS.items():
        hand = HandRetargeter(hand_xml(), config=RetargetConfig(**kw))
        runs = [evaluate(hand, frames) for _ in range(args.repeats)]
        m = max(runs, key=lambda r: r.solves_per_s)
        rows.append((name, m))
    base = rows[0][1].solves_per_s
    print("| variant | vector error mean / p95 (mm) | pinch distance (mm) | limit violations | jitter (rad/frame) "
          "| frames/s | × baseline |")
    print("|---|---|---|---|---|---|---|")
    for name, m in rows:
        print(f"| {name} | {m.vector_error_mm_mean:.1f} / {m.vector_error_mm_p95:.1f} | "
              f"{m.pinch_distance_mm_mean:.1f} ({m.pinch_frames}) | {m.limit_violations} | {m.jitter_rad:.4f} | "
              f"{m.solves_per_s:.0f} | {m.solves_per_s / base:.2f} |")
    robot = get_robot("allegro")
    best = 0.0
    for _ in range(args.repeats):
        r = Retargeter(robot.spec())
        r.reset(arm_q=np.asarray(robot.roles.arm_home))
        t0 = time.perf_counter()
        for f in frames:
            r.step(f)
        best = max(best, len(frames) / (time.perf_counter() - t0))
    print(f"| full Retargeter (arm + hand, default) | | | | | {best:.0f} | {best / base:.2f} |")
    if args.dex_python:
        dex(args.dex_python, frames, base)


def dex(python: str, frames: list, base: float) -> None:
    """dex-retargeting's vector and DexPilot Allegro configs on the same frames, scored with our metrics."""
    hand = HandRetargeter(hand_xml())
    tmp = Path(tempfile.mkdtemp())
    write_urdf(hand.model, tmp / "allegro_hand_right.urdf")
    kp = np.zeros((len(frames), 21, 3))
    tracked = np.array([f.tracked for f in frames])
    for k, f in enumerate(frames):
        if f.tracked:
            kp[k] = hand.human_keypoints(f.landmarks, f.handedness)
    np.savez(tmp / "kp.npz", keypoints=kp, tracked=tracked)
    r = subprocess.run([python, str(Path(__file__).resolve().parent / "dex_baseline.py"), "run", "--urdf",
                        str(tmp / "allegro_hand_right.urdf"), "--keypoints", str(tmp / "kp.npz"), "--out",
                        str(tmp / "dex.npz")], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"dex-retargeting failed: {r.stderr[-2000:]}")
    out = np.load(tmp / "dex.npz")
    labels = {"vector": "vector (its low-pass 0.2)", "vector_raw": "vector, no filter",
              "dexpilot": "DexPilot (its low-pass 0.2)", "dexpilot_raw": "DexPilot, no filter"}
    for kind, label in labels.items():
        q = out[f"{kind}_q"]
        err = vector_errors(hand, frames, q) * 1000
        pinch = pinch_distances(hand, frames, q) * 1000
        fps_wall = 1.0 / float(out[f"{kind}_wall"])
        fps_cpu = 1.0 / float(out[f"{kind}_cpu"])
        over = max(0.0, float(np.max(np.maximum(hand.lower - q, q - hand.upper))))
        viol = limit_violations(q, hand.lower, hand.upper)
        print(f"| dex-retargeting {label} | {err.mean():.1f} / {np.percentile(err, 95):.1f} | "
              f"{pinch.mean():.1f} ({pinch.size}) | {viol}" + (f" (≤ {over:.1e} rad)" if viol else "") + " | "
              f"{jitter(q):.4f} | {fps_wall:.0f} (CPU {fps_cpu:.0f}) | {fps_wall / base:.2f} |")
    print("\nJoint-limit violations count output values outside the model's ranges by any amount; dex-retargeting "
          "bounds its optimizer by the limits ± 1e-3 rad.")


if __name__ == "__main__":
    main()

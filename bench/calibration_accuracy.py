"""Hand–eye accuracy with an imperfect robot: dp3-calibrate's solve against OpenCV's closed forms on the same views.

Usage: python bench/calibration_accuracy.py [--sets 10] [--views 15] [--robot-mm 0.5] [--robot-deg 0.02] [--sim]

Per set-up and per random view set (`collect/sim/board_views.py`: 1280×720, blur, pixel noise, the robot poses
perturbed by --robot-mm and --robot-deg in random directions), every method solves the same views; the table gives
each method's mean error against the truth (mm, degrees) over the sets, the methods `auto` chose, and how the
reported jackknife uncertainty compares with the actual error. ``--sim`` also runs `dp3-calibrate sim` (the
MuJoCo workcell, whose arm reports its pose exactly) in both set-ups and prints its error against the model.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from dp3_toolkit.collect.hardware.calibration import CLOSED_FORMS, pose_error, solve_hand_eye
from dp3_toolkit.collect.sim.board_views import ViewNoise, board_views


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=10)
    ap.add_argument("--views", type=int, default=15)
    ap.add_argument("--robot-mm", type=float, default=0.5)
    ap.add_argument("--robot-deg", type=float, default=0.02)
    ap.add_argument("--sim", action="store_true", help="also the simulated workcell's guided calibration")
    args = ap.parse_args()
    if args.sim:
        with tempfile.TemporaryDirectory() as tmp:
            for setup in ("eye-to-hand", "eye-in-hand"):
                r = subprocess.run([str(Path(sys.executable).parent / "dp3-calibrate"), "sim", "--setup", setup,
                                    "--out", f"{tmp}/{setup}.json"], capture_output=True, text=True, check=True)
                print(f"dp3-calibrate sim --setup {setup}: {r.stdout.strip().splitlines()[-1]}")
    noise = ViewNoise(robot_mm=args.robot_mm, robot_deg=args.robot_deg)
    rows = [*CLOSED_FORMS, "reprojection", "joint", "auto (dp3-calibrate)"]
    for setup in ("eye_to_hand", "eye_in_hand"):
        err = {r: [] for r in rows}
        chosen, unc, took = [], [], []
        for s in range(args.sets):
            vs = board_views(setup, args.views, seed=s, noise=noise)
            for r in rows:
                t0 = time.perf_counter()
                if r == "auto (dp3-calibrate)":
                    res = solve_hand_eye(setup, vs.T_base_flange, vs.views, vs.K)
                    chosen.append(res.method)
                    took.append(time.perf_counter() - t0)
                else:
                    res = solve_hand_eye(setup, vs.T_base_flange, vs.views, vs.K, method=r)
                err[r].append(pose_error(res.T, vs.T_true))
                if r == "auto (dp3-calibrate)":
                    unc.append((res.uncertainty_mm, res.uncertainty_deg, *err[r][-1]))
        print(f"\n{setup}: {args.sets} view sets of {args.views}, robot poses off by {args.robot_mm} mm and "
              f"{args.robot_deg}° per view")
        print("| method | mean mm | mean ° | worst mm | worst ° |")
        print("|---|---|---|---|---|")
        for r in rows:
            e = np.asarray(err[r])
            print(f"| {r} | {e[:, 0].mean():.2f} | {e[:, 1].mean():.3f} | {e[:, 0].max():.2f} | {e[:, 1].max():.3f} |")
        e = {r: np.asarray(err[r]).mean(axis=0) for r in rows}
        best_mm = min(e[r][0] for r in CLOSED_FORMS)
        best_deg = min(e[r][1] for r in CLOSED_FORMS)
        ours = e["auto (dp3-calibrate)"]
        print(f"auto / best closed form: translation {ours[0] / best_mm:.2f}×, rotation {ours[1] / best_deg:.2f}× "
              f"(≤ 1 is at least as accurate); chose {', '.join(sorted(set(chosen)))} "
              f"({', '.join(f'{m} {chosen.count(m)}' for m in sorted(set(chosen)))}); "
              f"{np.median(took):.2f} s per solve (median)")
        u = np.asarray(unc)
        print(f"reported uncertainty vs actual error (means): {u[:, 0].mean():.2f} vs {u[:, 2].mean():.2f} mm, "
              f"{u[:, 1].mean():.3f} vs {u[:, 3].mean():.3f}°")


if __name__ == "__main__":
    main()

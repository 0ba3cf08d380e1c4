"""The figures behind the expert stand-in's tool state (`WaypointExpert.resume`), measured on each built-in task.

Run: python bench/stand_in.py [--episodes 5] [--tasks lift pour hand_lift drill]

For each task's expert (its first robot, rendering off) it prints, as shares of each tool joint's range:
- the mean of every posture the expert's phases command (why the side of the range's midpoint cannot tell an Allegro
  grasp from an open hand: their means lie within a hundredth of each other);
- the RMS gap between the tool's measured joints and their command once the command has been still for SETTLE steps,
  while the expert holds its object (a closed posture, over successful episodes) and while the tool moves freely (the
  open posture, and the closed posture commanded at the home pose, with nothing to grasp). `resume` reads a gap below
  0.03 as "nothing held": the holding gaps must lie above it and the free ones below.
"""

from __future__ import annotations

import argparse

import numpy as np

from dp3_toolkit import collect
from dp3_toolkit.collect.sim.tasks import TASKS

SETTLE = 8  # steps the command must have been still before the gap is read
THRESHOLD = 0.03  # resume's "the fingers reached their command" (collect/sim/tasks/base.py)


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def run(task_name: str, episodes: int) -> dict:
    cls = TASKS[task_name]
    task = collect.make_task(task_name, cls.robots[0], collect.TaskConfig(render=False))
    lo, hi = np.asarray(task.tool_low, float), np.asarray(task.tool_high, float)
    n = len(lo)

    def unit(v) -> np.ndarray:
        return (np.atleast_1d(np.asarray(v, float)) - lo) / np.maximum(hi - lo, 1e-9)

    holding, free, means = [], [], set()
    for seed in range(episodes):
        task.reset(seed=seed)
        expert = task.make_expert()
        expert.reset()
        postures = [unit(phase()[2]) for phase in expert.phases()]
        means |= {round(float(q.mean()), 3) for q in postures}
        gaps: list[tuple[bool, float]] = []  # (closed posture commanded, gap) once the command is still
        still, last = 0, None
        info = {"success": False}
        while not expert.done:
            action = expert.act()
            cmd = unit(action[-n:])
            still = still + 1 if last is not None and np.allclose(cmd, last) else 0
            last = cmd
            _, _, term, trunc, info = task.step(action)
            if still >= SETTLE:
                closed = _rms(cmd, postures[0]) > 0.05  # not the first (open) phase's posture
                gaps.append((closed, _rms(unit(task.agent_pos()[-n:]), cmd)))
            if term or trunc:
                break
        free += [g for closed, g in gaps if not closed]
        if info["success"]:
            holding += [g for closed, g in gaps if closed]
        # the closed posture at the home pose: nothing in the fingers
        task.reset(seed=seed)
        pos, rot = task.tcp_pose()
        grasp = max(postures, key=lambda q: _rms(q, postures[0]))
        tool = lo + grasp * (hi - lo)
        for _ in range(SETTLE + 15):
            task.step(task.pose_action(pos, rot, tool))
        free.append(_rms(unit(task.agent_pos()[-n:]), grasp))
    task.close()
    return {"task": task_name, "robot": cls.robots[0], "means": sorted(means),
            "holding": (min(holding), max(holding)) if holding else None, "free_max": max(free)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--tasks", nargs="+", default=sorted(TASKS))
    args = ap.parse_args()
    rows = []
    for name in args.tasks:
        r = run(name, args.episodes)
        rows.append(r)
        h = "–" if r["holding"] is None else f"{r['holding'][0]:.3f}–{r['holding'][1]:.3f}"
        print(f"{name} ({r['robot']}): posture means {r['means']}, gap holding {h}, gap free ≤ {r['free_max']:.4f}",
              flush=True)
    print("\n| task | robot | posture means | gap holding (min–max) | gap free (max) |\n|---|---|---|---|---|")
    for r in rows:
        h = "–" if r["holding"] is None else f"{r['holding'][0]:.3f}–{r['holding'][1]:.3f}"
        print(f"| {r['task']} | {r['robot']} | {', '.join(f'{m:.3f}' for m in r['means'])} | {h} | "
              f"{r['free_max']:.4f} |")
    ok = all(r["free_max"] < THRESHOLD and (r["holding"] is None or r["holding"][0] > THRESHOLD) for r in rows)
    print(f"\nthreshold {THRESHOLD}: {'separates' if ok else 'does NOT separate'} holding from free on every task")


if __name__ == "__main__":
    main()

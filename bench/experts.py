"""Scripted-expert success rates: each built-in task's expert over N seeded episodes (default 50).

Run: python bench/experts.py [--episodes 50] [--tasks lift pour hand_lift drill]
Prints one line per task with successes, rate, mean episode length and wall time, and a markdown table.
Rendering is off (the experts read privileged state), so this measures the experts, not the camera.
"""

from __future__ import annotations

import argparse
import time

from dp3_toolkit import collect
from dp3_toolkit.collect.sim.tasks import TASKS


def run(task_name: str, episodes: int, first_seed: int) -> dict:
    cls = TASKS[task_name]
    task = collect.make_task(task_name, cls.robots[0], collect.TaskConfig(render=False))
    ok, steps = 0, 0
    failed = []
    t0 = time.perf_counter()
    for seed in range(first_seed, first_seed + episodes):
        task.reset(seed=seed)
        expert = task.make_expert()
        expert.reset()
        info = {"success": False}
        while not expert.done:
            _, _, term, trunc, info = task.step(expert.act())
            if term or trunc:
                break
        ok += bool(info["success"])
        steps += task.steps
        if not info["success"]:
            failed.append(seed)
    wall = time.perf_counter() - t0
    return {"task": task_name, "robot": cls.robots[0], "ok": ok, "n": episodes, "steps": steps / episodes,
            "wall": wall, "failed": failed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--tasks", nargs="*", default=sorted(TASKS))
    args = ap.parse_args()
    rows = []
    for name in args.tasks:
        r = run(name, args.episodes, args.seed)
        rows.append(r)
        print(f"{name:10s} {r['ok']}/{r['n']} = {100 * r['ok'] / r['n']:.0f}%  mean length {r['steps']:.1f} steps  "
              f"{r['wall']:.1f} s  failed seeds {r['failed']}", flush=True)
    print("\n| task | robot | success | mean length (steps) | wall (s) |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['robot']} | {r['ok']}/{r['n']} ({100 * r['ok'] / r['n']:.0f} %) | "
              f"{r['steps']:.1f} | {r['wall']:.1f} |")


if __name__ == "__main__":
    main()

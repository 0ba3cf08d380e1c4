"""Deploy-loop latency and control rate: Simple DP3 at 512 and 1024 points driving the real-time simulated robot.

Run: python bench/deploy_loop.py [--steps 100] [--threads N] [--process] [--inference-steps K] [--checkpoints CKPT ...]
For each point count: 2 scripted lift demos, a 3-step training run (the network's cost does not depend on its
weights), then `RobotRunner` at the dataset's 10 Hz against `SimRobot(realtime=True)` — the workcell ticking on the
wall clock in its own thread, as a controller does; with ``--process`` in its own process, `ProcessSimRobot`, as
`dp3-deploy --realtime` runs it and as a robot controller is — with the task camera. Reported: observation →
first action (camera read to the chunk's first command, on the steps that plan), every stage's median, the achieved
rate and the jitter of the loop period. Baseline in the same run: the same loop with the network call replaced by
replaying the last chunk (what the loop costs without inference). With ``--checkpoints`` the given trained runs are
measured instead (e.g. a Simple DP3 and a DP3 run on the same demos: their first-action latency side by side).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from dp3_toolkit.collect.sim import SimRobot
from dp3_toolkit.policy.deploy import Policy
from dp3_toolkit.policy.evaluate import make_eval_task
from dp3_toolkit.policy.robot_loop import RobotRunner
from dp3_toolkit.policy.train import TrainConfig, train

BIN = Path(sys.executable).parent


def checkpoint(tmp: Path, points: int) -> Path:
    data = tmp / f"lift{points}.zarr"
    subprocess.run([str(BIN / "dp3-collect"), "--source", "scripted", "--episodes", "2", "--out", str(data),
                    "--no-mcap", "--num-points", str(points)], check=True, capture_output=True)
    train(str(data), tmp / f"run{points}", cfg=TrainConfig(target_steps=3, batch_size=16, eval_episodes=0,
                                                           device="cpu"), progress=False)
    return tmp / f"run{points}" / "latest.pt"


def measure(policy: Policy, steps: int, replay: bool, process: bool = False) -> dict[str, float]:
    if process:
        from dp3_toolkit.collect.sim.sim_process import ProcessSimRobot
        from dp3_toolkit.policy.evaluate import eval_task_spec

        name, robot_name, cfg = eval_task_spec(policy.meta)
        robot = ProcessSimRobot(robot_name, name, cfg, seed=1000)
        home = robot.home_rotation
    else:
        robot = SimRobot.from_task(make_eval_task(policy.meta), seed=1000, realtime=True)
        home = robot.task.home_rotation
    real_plan = policy.plan
    if replay:  # the loop without inference: plan once, then hand out the same chunk
        cached: list[np.ndarray] = []

        def plan() -> np.ndarray:
            if not cached:
                cached.append(real_plan())
            return cached[0]

        policy.plan = plan  # type: ignore[method-assign]
    try:
        runner = RobotRunner(policy, robot, robot.camera(), home)
        out = runner.run_episode(steps, seed=0)
    finally:
        policy.plan = real_plan  # type: ignore[method-assign]
        robot.close()
    t = out.timing
    idx = [i for i, planned in enumerate(t.planned) if planned][1:]  # the first plan warms torch up
    first = [sum(t.stages[s][i] for s in ("sensor", "cloud", "network", "command")) for i in idx]
    periods = np.asarray(t.periods[3:])  # from the second chunk on
    return {"first_action_ms": 1e3 * float(np.median(first)),
            "first_action_p95_ms": 1e3 * float(np.percentile(first, 95)),
            "plan_ms": 1e3 * float(np.median([t.stages["network"][i] for i in idx])),
            **t.summary(runner.period), "rate_hz": float(1 / periods.mean()), "jitter_ms": 1e3 * float(periods.std())}


def plan_alone(policy: Policy, gap: float, n: int = 15) -> float:
    """Median `Policy.plan` time (ms) on a fixed observation, calls ``gap`` seconds apart (the loop plans every Ta
    steps, so the network runs after an idle gap)."""
    import time

    task = make_eval_task(policy.meta)
    obs, _ = task.reset(1000)
    task.close()
    policy.reset()
    for _ in range(policy.config.n_obs_steps):
        policy.observe({"point_cloud": obs["point_cloud"], "agent_pos": obs["agent_pos"]})
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        policy.plan()
        times.append(time.perf_counter() - t0)
        time.sleep(gap)
    return 1e3 * float(np.median(times[3:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1, dp3-deploy's default; 0: torch's default, all cores)")
    ap.add_argument("--process", action="store_true", help="the simulated robot in its own process")
    ap.add_argument("--inference-steps", type=int,
                    help="DDIM steps per plan (default: the checkpoint's, 5 on dp3-toolkit datasets)")
    ap.add_argument("--checkpoints", nargs="+", type=Path, help="measure these trained runs (latest.pt) instead")
    args = ap.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    print("| points | loop | observation → first action (median / p95) | sensor | cloud | network (planning steps) | command | "
          "rate | jitter |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        runs = args.checkpoints or [None, None]
        for run, points in zip(runs, (512, 1024) if args.checkpoints is None else [None] * len(runs)):
            ckpt = run if run is not None else checkpoint(Path(tmp), points)
            policy = Policy.load(ckpt, device="cpu", inference_steps=args.inference_steps)
            label = f"{policy.config.num_points}" if run is None else \
                f"{policy.config.num_points} ({policy.config.variant}, {run})"
            name = {"simple_dp3": "Simple DP3", "dp3": "DP3"}[policy.config.variant]
            alone = [plan_alone(policy, gap) for gap in (0.0, 0.1, 0.3)]
            print(f"<!-- {label} points: Policy.plan alone {alone[0]:.1f} ms back to back, {alone[1]:.1f} ms 0.1 s "
                  f"apart, {alone[2]:.1f} ms 0.3 s apart -->", flush=True)
            for replay in (True, False):
                r = measure(policy, args.steps, replay, args.process)
                print(f"| {label} | {'no inference (baseline)' if replay else name} | "
                      f"{r['first_action_ms']:.1f} / {r['first_action_p95_ms']:.1f} ms | {r['sensor_ms_median']:.1f} | "
                      f"{r['cloud_ms_median']:.1f} | {r['plan_ms']:.1f} | {r['command_ms_median']:.1f} | "
                      f"{r['rate_hz']:.2f} Hz | {r['jitter_ms']:.1f} ms |", flush=True)

if __name__ == "__main__":
    main()

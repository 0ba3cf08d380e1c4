"""How fast the teleop loop can run: one `LiveCollector.tick` (keys → IK + physics → record → MCAP → browser view)
at 84×84 with recording on, versus the bare env step in the same run.

Run: python bench/collect_rate.py [--ticks 300] [--task lift]
The collector normally sleeps to hold --control-hz (10 Hz); here it runs flat out to show the headroom. Target:
≥ 30 Hz achievable on 2 cores with recording on.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from dp3_toolkit import collect
from dp3_toolkit.collect.live import LiveCollector
from dp3_toolkit.collect.recording import dataset_metadata
from dp3_toolkit.collect.sim.tasks import TASKS
from dp3_toolkit.dataset.mcap_log import McapLogger
from dp3_toolkit.dataset.store import DatasetWriter


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--task", default="lift")
    args = ap.parse_args()
    robot = TASKS[args.task].robots[0]
    tmp = Path(tempfile.mkdtemp(prefix="dp3rate-"))
    task = collect.make_task(args.task, robot, collect.TaskConfig(terminate_on_success=False))
    writer = DatasetWriter.create(tmp / "d.zarr", dataset_metadata(task))
    log = McapLogger(tmp / "d.mcap", dataset_metadata(task))
    col = LiveCollector(task, writer, log, port=8765, out=lambda *_: None, keep_failures=True)
    col.handle("start")
    keys = ["i", "j", "k", "l"]
    times = []
    for n in range(args.ticks):
        col.key(keys[(n // 20) % 4])  # a held key, changing direction now and then
        t0 = time.perf_counter()
        col.tick()
        times.append(time.perf_counter() - t0)
        if col.buffer is not None and len(col.buffer) >= 100:
            col.handle("save")
            col.handle("start")
    col.handle("save")
    col.server.stop()
    log.close()
    # baseline: the env step alone, same task, same actions
    base = collect.make_task(args.task, robot, collect.TaskConfig(terminate_on_success=False))
    obs, _ = base.reset(seed=0)
    bt = []
    for _ in range(args.ticks):
        t0 = time.perf_counter()
        obs, *_ = base.step(obs["agent_pos"])
        bt.append(time.perf_counter() - t0)
    med, p95, bmed = np.median(times) * 1e3, np.quantile(times, 0.95) * 1e3, np.median(bt) * 1e3
    print(f"task {args.task}: recording tick median {med:.2f} ms (p95 {p95:.2f} ms) -> {1000 / med:.0f} Hz "
          f"achievable (target >= 30 Hz); saved {writer.n_episodes} episodes")
    print(f"  baseline env step with rendering: {bmed:.2f} ms; recording + logging + view overhead "
          f"{med / bmed:.2f}x")


if __name__ == "__main__":
    main()

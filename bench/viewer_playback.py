"""dp3-view: time to open a 100-episode dataset, and playback frame rate with 1024-point clouds.

Run: python bench/viewer_playback.py [--episodes 100] [--length 100] [--browser]
The dataset is synthetic but laid out like a recording (robot joints, 84×84 depth, 1024-point clouds, metadata of
the built-in gripper robot). Playback rate is frames/s of `DatasetViewer.show_frame` (cloud + robot pose + depth
image + two plots). Baseline in the same run: the same update but reading each frame from the store on demand
(what a viewer without the per-episode cache does). With --browser a headless Chromium client is connected.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dp3_toolkit.dataset.store import DatasetWriter, open_dataset


def make(path: Path, episodes: int, length: int) -> None:
    from dp3_toolkit import collect

    task = collect.make_task("lift", "gripper")
    meta = task.metadata()
    w = DatasetWriter.create(path, meta)
    rng = np.random.default_rng(0)
    home = np.r_[task.robot.roles.arm_home, 0.04, 0.04].astype(np.float32)
    for e in range(episodes):
        t = np.linspace(0, 1, length)[:, None]
        w.add_episode({
            "point_cloud": rng.uniform([0.3, -0.3, 0.01], [0.8, 0.3, 0.4], (length, 1024, 3)).astype(np.float32),
            "depth": rng.uniform(0.5, 1.5, (length, 84, 84)).astype(np.float32),
            "state": rng.normal(size=(length, 7)).astype(np.float32),
            "action": rng.normal(size=(length, 7)).astype(np.float32),
            "joint_pos": (home + 0.3 * np.sin(6 * t + e)).astype(np.float32),
            "timestamp": np.arange(length) / 10.0,
        }, seed=e)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--browser", action="store_true")
    args = ap.parse_args()
    from dp3_toolkit.viewer.cli import serve

    tmp = Path(tempfile.mkdtemp(prefix="dp3view-"))
    path = tmp / "big.zarr"
    make(path, args.episodes, args.length)
    browser = None
    try:
        t0 = time.perf_counter()
        server, viewer, url = serve(str(path), port=free_port())
        t_open = time.perf_counter() - t0
        print(f"open {args.episodes}-episode dataset ({args.episodes * args.length} frames) and show frame 0: "
              f"{t_open:.2f} s (target < 2 s)")
        if args.browser:
            sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
            from cdp import Browser

            browser = Browser()
            browser.open(url, wait=8)
        n = 3 * args.length
        t0 = time.perf_counter()
        for i in range(n):
            viewer.show_frame(i % viewer.length)
        rate = n / (time.perf_counter() - t0)
        ds = open_dataset(path)
        t0 = time.perf_counter()
        m = 60
        for i in range(m):
            f = ds.frame(0, i % args.length)
            viewer.frames = {k: v[None].repeat(1, 0) for k, v in f.items()}
            viewer.length = 1
            viewer._plot_series = {k: [np.zeros(1)] * len(names) for k, (_h, names) in viewer.plots.items()}
            viewer.show_frame(0)
        base = m / (time.perf_counter() - t0)
        client = "one headless Chromium client" if browser else "no client"
        print(f"playback: {rate:.0f} frames/s with {client} (target >= 30); "
              f"baseline reading each frame from the store: {base:.0f} frames/s ({rate / base:.1f}x)")
        viewer.stop()
        server.stop()
    finally:
        if browser is not None:
            browser.close()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

"""Per-frame cost of the real-camera path against the simulated one, at the RealSense's 640×480 and 1280×720.

Run: python bench/camera_path.py [--frames 30] [--points 1024]
The scene is the lift workcell rendered by MuJoCo at each resolution; its depth (1 mm steps) and colour become a
RealSense recording written by pyrealsense2's software device, with a colour lens 15 mm beside the depth origin and
other intrinsics, so playback exercises the SDK's reader, our colour alignment and the same crop + FPS as
simulation. Stages per frame: playback decode (`RealSenseSource.read` without alignment), alignment to colour,
the SDK filters (spatial + temporal), back-projection + crop + FPS; the baseline in the same run is the simulated
path (MuJoCo depth render + back-projection + crop + FPS). Read the ratio; the machine is noisy.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from dp3_toolkit import collect
from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera
from dp3_toolkit.collect.hardware.camera_source import frame_cloud
from dp3_toolkit.collect.hardware.realsense import (RealSenseConfig, RealSenseSource, StreamIntrinsics, align_depth_to_color,
                                          rays)
from dp3_toolkit.dataset.pointcloud import PointCloudConfig, PointCloudProcessor
from realsense_helpers import intrinsics, write_recording


def ms(ts: list[float]) -> float:
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--points", type=int, default=1024)
    args = ap.parse_args()
    print("| resolution | sim: render + cloud | real: decode | align | filters | cloud (back-project, crop, FPS) | "
          "real, whole path (no filters) | frames/s | real / sim |")
    print("|---|---|---|---|---|---|---|---|---|")
    for w, h in ((640, 480), (1280, 720)):
        task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
        task.reset(seed=0)
        cam = DepthCamera(task.model, "front", CameraConfig(w, h, rgb=True))
        T_world_cam = cam.extrinsics(task.data)
        proc = PointCloudProcessor(PointCloudConfig(num_points=args.points, crop=task.crop))
        sim = []
        for _ in range(args.frames):
            t0 = time.perf_counter()
            depth = cam.render_depth(task.data)
            pts, valid = cam.backproject(depth, T_world_cam)
            proc(pts[valid])
            sim.append(time.perf_counter() - t0)
        K = cam.intrinsics
        depth_intr = intrinsics(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        color_intr = intrinsics(w, h, K[0, 0] * 1.05, K[1, 1] * 1.05, K[0, 2] + 3, K[1, 2] - 2)
        raw = np.round(depth / 0.001).astype(np.uint16)
        rgb = cam.render_rgb(task.data)
        T_cd = np.eye(4)
        T_cd[0, 3] = 0.015
        with tempfile.TemporaryDirectory() as tmp:
            n = args.frames
            path = write_recording(Path(tmp) / "bench.db3", np.repeat(raw[None], n, 0), np.repeat(rgb[None], n, 0),
                                   depth_intr, color_intr, T_cd, fps=30)
            d_i, c_i = StreamIntrinsics.from_rs(depth_intr), StreamIntrinsics.from_rs(color_intr)
            T_world_color = T_world_cam @ np.linalg.inv(T_cd)
            stage = {"decode": [], "align": [], "filters": [], "cloud": []}
            with RealSenseSource.open_recording(path, RealSenseConfig(align_to_color=False)) as src:
                while True:
                    t0 = time.perf_counter()
                    f = src.read()
                    if f is None:
                        break
                    stage["decode"].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    aligned = align_depth_to_color(f.depth, d_i, c_i, src._T_color_depth)
                    stage["align"].append(time.perf_counter() - t0)
                    f.depth, f.intrinsics, f.rays = aligned, c_i.K, rays(c_i)
                    t0 = time.perf_counter()
                    frame_cloud(f, proc, T_world_color)
                    stage["cloud"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()  # the whole path as dp3-collect runs it: playback, alignment, cloud
            with RealSenseSource.open_recording(path, extrinsics=T_world_color) as src:
                for f in src:
                    frame_cloud(f, proc)
            whole = (time.perf_counter() - t0) / n
            with RealSenseSource.open_recording(path, RealSenseConfig(align_to_color=False,
                                                                      filters=("spatial", "temporal"))) as src:
                while True:
                    t0 = time.perf_counter()
                    f = src.read()
                    if f is None:
                        break
                    stage["filters"].append(time.perf_counter() - t0)
        filt = max(0.0, ms(stage["filters"]) - ms(stage["decode"]))
        total = 1e3 * whole
        print(f"| {w}×{h} | {ms(sim):.1f} ms | {ms(stage['decode']):.1f} ms | {ms(stage['align']):.1f} ms | "
              f"{filt:.1f} ms | {ms(stage['cloud']):.1f} ms | {total:.1f} ms | {1e3 / total:.0f} | "
              f"{total / ms(sim):.2f}× |")
        cam.close()
        task.close()


if __name__ == "__main__":
    main()

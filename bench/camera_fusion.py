"""Per-frame cost of fusing two 640×480 depth cameras into one processed cloud, beside one camera, in the same run.

Usage: python bench/camera_fusion.py [--frames 60] [--task drill] [--points 1024] [--voxel 0.005]

Frames: the workcell's front and side cameras rendered at 640×480 over an expert episode (rendering not timed).
Timed: `camera_source.frame_cloud` on the front frame alone, and `camera_source.fused_cloud` on both (each camera's
pixels tested against the crop box, the survivors back-projected into the base frame, all of them through the
task's processing once: crop, FPS to --points), and the same two cameras with a --voxel grid (m) between the crop
and FPS (`--voxel-size` of dp3-collect; it changes the cloud, so the processing record says so). Target: ≥ 30
fused frames/s on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from dp3_toolkit.collect.hardware.camera_source import CameraFrame, frame_cloud, fused_cloud
from dp3_toolkit.collect.sim.camera import CameraConfig
from dp3_toolkit.collect.sim.tasks import make_task
from dp3_toolkit.collect.sim.tasks.base import TaskConfig
from dp3_toolkit.dataset.pointcloud import PointCloudProcessor


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--task", default="drill")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--voxel", type=float, default=0.005, help="voxel size (m) of the third measurement")
    args = ap.parse_args()
    robot = {"drill": "allegro", "hand_lift": "allegro"}.get(args.task, "gripper")
    task = make_task(args.task, robot, TaskConfig(cameras=("front", "side"), camera=CameraConfig(640, 480),
                                                  num_points=args.points))
    expert = task.make_expert()
    obs, _ = task.reset(seed=0)
    expert.reset()
    sets = []
    for _ in range(args.frames):
        sets.append([CameraFrame(obs[k], c.intrinsics, 0.0, extrinsics=c.extrinsics(task.data))
                     for k, c in zip(("depth", "depth_side"), task.cameras)])
        obs, *_ = task.step(expert.act())
    proc = task.pointcloud
    voxel = PointCloudProcessor(dataclasses.replace(proc.config, voxel_size=args.voxel))
    task.close()
    for p in (proc, voxel):  # imports and first-call set-up (open3d's) are not timed
        fused_cloud(sets[0], p)
    for rep in range(3):
        t0 = time.perf_counter()
        for fs in sets:
            frame_cloud(fs[0], proc)
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        for fs in sets:
            fused_cloud(fs, proc)
        two = time.perf_counter() - t0
        t0 = time.perf_counter()
        for fs in sets:
            fused_cloud(fs, voxel)
        grid = time.perf_counter() - t0
        n = len(sets)
        print(f"run {rep}: one camera {n / one:6.1f} frames/s ({1e3 * one / n:.1f} ms), two cameras fused "
              f"{n / two:6.1f} frames/s ({1e3 * two / n:.1f} ms) — {two / one:.2f}× one camera's time; with a "
              f"{1e3 * args.voxel:g} mm voxel grid {n / grid:6.1f} frames/s ({1e3 * grid / n:.1f} ms) "
              f"(640×480 each, {args.task}, FPS to {args.points} points)")


if __name__ == "__main__":
    main()

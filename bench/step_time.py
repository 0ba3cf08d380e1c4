"""Per-step cost of the workcell at 84×84: env step (IK + physics) + depth render + back-projection + crop + FPS.

Run: python bench/step_time.py [--steps 200] [--task lift]
Replays the task's scripted expert so the scene is realistic (robot and object in view), times each stage, and
compares the full pipeline with a baseline in the same run: the same step with a plain-numpy exact FPS (the loop a
re-implementation without fpsample would use). Machines are noisy: read the ratio, and the medians.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dp3_toolkit import collect
from dp3_toolkit.dataset.pointcloud import PointCloudConfig, PointCloudProcessor
from dp3_toolkit.collect.sim.tasks import TASKS


def numpy_fps(points: np.ndarray, k: int) -> np.ndarray:
    """Exact FPS, the vectorized numpy loop (baseline)."""
    n = len(points)
    if k >= n:
        return np.arange(n)
    idx = np.empty(k, np.int64)
    idx[0] = 0
    dist = np.full(n, np.inf, np.float32)
    for i in range(1, k):
        d = np.sum((points - points[idx[i - 1]]) ** 2, axis=1)
        np.minimum(dist, d, out=dist)
        idx[i] = int(np.argmax(dist))
    return idx


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--task", default="lift")
    ap.add_argument("--points", type=int, default=1024)
    args = ap.parse_args()
    robot = TASKS[args.task].robots[0]
    task = collect.make_task(args.task, robot, collect.TaskConfig(render=False, num_points=args.points))
    cam_task = collect.make_task(args.task, robot, collect.TaskConfig(num_points=args.points))
    cam = cam_task.camera
    proc = PointCloudProcessor(PointCloudConfig(num_points=args.points, crop=cam_task.crop))
    t_step, t_render, t_proj, t_cloud, t_base, n_in = [], [], [], [], [], []
    seed, done = 0, True
    expert = None
    for _ in range(args.steps):
        if done:
            task.reset(seed=seed)
            expert = task.make_expert()
            expert.reset()
            seed += 1
        action = expert.act()
        t0 = time.perf_counter()
        _, _, term, trunc, _ = task.step(action)
        t1 = time.perf_counter()
        depth = cam.render_depth(task.data)
        t2 = time.perf_counter()
        pts, valid = cam.backproject(depth, cam.extrinsics(task.data))
        pts = pts[valid]
        t3 = time.perf_counter()
        cloud = proc(pts)
        t4 = time.perf_counter()
        cropped = pts[cam_task.crop.mask(pts)]
        numpy_fps(cropped, args.points)
        t5 = time.perf_counter()
        done = term or trunc or expert.done
        t_step.append(t1 - t0)
        t_render.append(t2 - t1)
        t_proj.append(t3 - t2)
        t_cloud.append(t4 - t3)
        t_base.append(t5 - t4)
        n_in.append(len(cropped))
        assert cloud.shape == (args.points, 3)
    ms = lambda x: 1000 * float(np.median(x))  # noqa: E731
    total = ms(np.add(np.add(t_step, t_render), np.add(t_proj, t_cloud)))
    base_total = ms(np.add(np.add(t_step, t_render), np.add(t_proj, t_base)))
    print(f"task {args.task} ({robot}), 84x84 depth, {args.points} points, {args.steps} steps, "
          f"median cropped points {np.median(n_in):.0f}")
    print(f"  env step (IK + {task.n_substeps} physics sub-steps)       {ms(t_step):6.2f} ms")
    print(f"  depth render                               {ms(t_render):6.2f} ms")
    print(f"  back-projection                            {ms(t_proj):6.2f} ms")
    print(f"  crop + FPS (fpsample kdline)               {ms(t_cloud):6.2f} ms")
    print(f"  total per step                             {total:6.2f} ms   (target <= 10 ms)")
    print(f"  baseline crop + numpy exact FPS            {ms(t_base):6.2f} ms")
    print(f"  baseline total per step                    {base_total:6.2f} ms")
    print(f"  ratio baseline / ours: FPS stage {ms(t_base) / ms(t_cloud):.1f}x, whole step {base_total / total:.2f}x")


if __name__ == "__main__":
    main()

"""Rollouts of a policy in the built-in simulated task its dataset was recorded in; success rates with confidence.

Each episode k uses scene seed ``seed + k`` (the same scenes for every checkpoint) and a policy noise seed derived
from it, so evaluations are reproducible; ``workers`` processes split the episodes. The success rate comes with a
95 % Wilson score interval.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from pathlib import Path
from typing import Any

import numpy as np

from dp3_toolkit.policy.deploy import Policy


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def make_eval_task(meta: dict[str, Any], render_rgb: bool = False):
    """The dataset's task with its camera, point count and crop, for closed-loop evaluation."""
    from dp3_toolkit import collect
    from dp3_toolkit.collect.camera import CameraConfig
    from dp3_toolkit.collect.tasks import TASKS
    from dp3_toolkit.dataset.pointcloud import CropBox

    task_name, robot = meta.get("task"), meta.get("robot")
    if task_name not in TASKS:
        raise ValueError(f"the checkpoint's dataset names no built-in task (task={task_name!r}); "
                         f"evaluate it on your robot with the deployment API")
    cam = meta.get("camera") or {}
    crop = meta.get("crop_box")
    cfg = collect.TaskConfig(
        control_hz=float(meta.get("control_hz") or 10.0),
        camera=CameraConfig(int(cam.get("width", 84)), int(cam.get("height", 84)), rgb=render_rgb),
        num_points=int(meta["layout"]["num_points"]),
        crop=CropBox(tuple(crop[0]), tuple(crop[1])) if crop else None,
        action_mode=meta.get("action_mode") or "absolute",
    )
    return collect.make_task(task_name, robot, cfg)


def rollout(policy: Policy, task, seed: int, frames: list | None = None, video_camera=None) -> tuple[bool, int]:
    """One closed-loop episode; returns (success, steps)."""
    obs, info = task.reset(seed=seed)
    policy.reset()
    policy.seed(seed)
    while True:
        for action in policy.act(obs):
            obs, _, terminated, truncated, info = task.step(action)
            if frames is not None and video_camera is not None:
                frames.append(video_camera.render_rgb(task.data))
            if terminated or truncated:
                return bool(info["success"]), task.steps


def evaluate_policy(policy: Policy, task, seeds: list[int]) -> list[bool]:
    policy.check_layout(task.action_names, task.action_names, where=f"task {task.name!r}")
    return [rollout(policy, task, s)[0] for s in seeds]


def _worker(args) -> list[tuple[int, bool, int]]:
    path, device, seeds = args
    from dp3_toolkit.collect._gl import choose_gl_backend

    choose_gl_backend()
    import torch

    torch.set_num_threads(1)
    policy = Policy.load(path, device=device)
    task = make_eval_task(policy.meta)
    out = [(s, *rollout(policy, task, s)) for s in seeds]
    task.close()
    return out


def evaluate_checkpoint(
    path: str | Path, episodes: int = 20, seed: int = 0, workers: int = 1, device: str = "auto",
    video: str | None = None,
) -> dict[str, Any]:
    policy = Policy.load(path, device=device)
    task = make_eval_task(policy.meta, render_rgb=False)
    policy.check_layout(task.action_names, task.action_names, where=f"task {task.name!r}")
    seeds = list(range(seed, seed + episodes))
    if workers <= 1:
        results = [(s, *rollout(policy, task, s)) for s in seeds]
    else:
        chunks = [seeds[i::workers] for i in range(workers)]
        with mp.get_context("spawn").Pool(workers) as pool:
            parts = pool.map(_worker, [(str(path), device, c) for c in chunks if c])
        results = sorted((r for part in parts for r in part), key=lambda r: r[0])
    if video:
        _write_video(policy, path, seeds[0], video)
    task.close()
    ok = sum(r[1] for r in results)
    lo, hi = wilson_interval(ok, len(results))
    return {"checkpoint": str(path), "task": policy.meta.get("task"), "robot": policy.meta.get("robot"),
            "episodes": len(results), "successes": ok, "success_rate": ok / max(1, len(results)),
            "ci95": [lo, hi], "per_episode": [{"seed": s, "success": bool(k), "steps": n} for s, k, n in results],
            "step": policy.meta.get("step")}


def _write_video(policy: Policy, path, seed: int, out: str) -> None:
    import cv2

    from dp3_toolkit.collect.camera import CameraConfig, DepthCamera

    task = make_eval_task(policy.meta)
    cam = DepthCamera(task.model, "front", CameraConfig(320, 240, rgb=True))
    frames: list[np.ndarray] = []
    rollout(policy, task, seed, frames=frames, video_camera=cam)
    writer = cv2.VideoWriter(out, cv2.VideoWriter_fourcc(*"mp4v"), float(policy.meta.get("control_hz") or 10), (320, 240))
    for f in frames:
        writer.write(f[..., ::-1])
    writer.release()
    cam.close()
    task.close()

"""Rollouts of a policy in the built-in simulated task its dataset was recorded in; success rates with confidence.

The task is rebuilt from the checkpoint's dataset metadata (control rate, camera, point-cloud processing, action
mode) and checked against it before anything runs: state and action layouts, processing and camera must be the
training data's. Every control step's observation goes to `Policy.step`, exactly as a deployment does.

Each episode k uses scene seed ``seed + k`` (the same scenes for every checkpoint) and a policy noise seed derived
from it, so evaluations are reproducible; ``workers`` processes split the episodes. The success rate comes with a
95 % Wilson score interval. ``record`` writes every rollout as an episode of a dataset (observations, executed
actions, and in ``data/plan`` the (H, Da) chunk each step's action came from, ``data/plan_index`` its position
in it), which ``dp3-view`` browses like demonstrations.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np

from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY, PointCloudConfig
from dp3_toolkit.policy.deploy import Policy
from dp3_toolkit.policy.errors import DeploymentError


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def make_eval_task(meta: dict[str, Any], render_rgb: bool = False, render: bool = True):
    """The dataset's task with its camera, control rate, action mode and point-cloud processing. ``render=False``:
    the scene and the arm without the workcell's cameras (real cameras watch it, as in a dry run of a real-camera
    policy on the simulated arm)."""
    from dp3_toolkit import collect

    return collect.make_task(*eval_task_spec(meta, render_rgb, render))


def eval_task_spec(meta: dict[str, Any], render_rgb: bool = False, render: bool = True):
    """(task name, robot, `TaskConfig`) of the dataset's task — what `make_eval_task` builds, in picklable form."""
    from dp3_toolkit import collect
    from dp3_toolkit.collect.sim.camera import CameraConfig
    from dp3_toolkit.collect.sim.tasks import TASKS

    task_name, robot = meta.get("task"), meta.get("robot")
    if task_name not in TASKS:
        raise DeploymentError(f"the checkpoint's dataset names no built-in task (task={task_name!r}); "
                              f"evaluate it on your robot with the deployment API")
    record = meta.get(PROCESSING_KEY)
    if not record:
        raise DeploymentError("the checkpoint records no point-cloud processing; retrain it on a dataset recorded "
                              "by dp3-collect")
    proc = PointCloudConfig.from_record(record)
    cam = (meta.get("camera") or {}) if render else {}
    cfg = collect.TaskConfig(
        control_hz=float(meta.get("control_hz") or 10.0),
        camera=CameraConfig(int(cam.get("width", 84)), int(cam.get("height", 84)), rgb=render_rgb or proc.use_rgb),
        num_points=proc.num_points, crop=proc.crop, use_rgb_cloud=proc.use_rgb, voxel_size=proc.voxel_size,
        outlier_neighbors=proc.outlier_neighbors, outlier_std=proc.outlier_std, fps=proc.fps,
        action_mode=meta.get("action_mode") or "absolute",
        cameras=tuple(c["name"] for c in meta.get("cameras") or []) if render and meta.get("cameras") else ("front",),
        render=render,
    )
    return task_name, robot, cfg


def check_task(policy: Policy, task, cameras: bool = True) -> None:
    """Refuse a task that would feed the policy something other than its training data's stream (``cameras=False``:
    real cameras watch the task; they are checked where they are opened)."""
    where = f"task {task.name!r} ({task.robot.name})"
    policy.check_layout(task.state_names, task.action_names, where=where)
    if task.config.action_mode != (policy.meta.get("action_mode") or "absolute"):
        raise DeploymentError(f"{where} takes {task.config.action_mode} actions; the policy was trained on "
                              f"{policy.meta.get('action_mode')} actions")
    have, want = task.pointcloud.config.to_record(), policy.meta.get(PROCESSING_KEY)
    if want and have != want:
        raise DeploymentError(f"{where} processes clouds as {have}; the training data was processed as {want}")
    if not cameras:
        return
    want_cams = [c["name"] for c in policy.meta.get("cameras") or []] or None
    have_cams = [c.camera_name for c in getattr(task, "cameras", [])]
    if want_cams and have_cams != want_cams:
        raise DeploymentError(f"{where} fuses the clouds of camera(s) {', '.join(have_cams) or 'none'}; the training "
                              f"data fused {', '.join(want_cams)} (the policy must see what it was trained on)")
    for c, spec in zip(getattr(task, "cameras", []), policy.meta.get("cameras") or []):
        if not np.allclose(c.extrinsics(task.data), np.asarray(spec["extrinsics"]), atol=1e-6):
            raise DeploymentError(f"{where}'s camera {c.camera_name!r} is placed differently from the training "
                                  f"data's")
    cam = policy.meta.get("camera") or {}
    if task.camera is not None and "intrinsics" in cam:
        k = np.asarray(cam["intrinsics"])
        if k.shape != (3, 3) or not np.allclose(task.camera.intrinsics, k, atol=1e-6):
            raise DeploymentError(f"{where}'s camera intrinsics {task.camera.intrinsics.tolist()} differ from the "
                                  f"training data's {k.tolist()}")


def rollout(policy: Policy, task, seed: int, record=None, frames: list | None = None,
            video_camera=None) -> tuple[bool, int]:
    """One closed-loop episode, one observation per control step; returns (success, steps). ``record`` (an
    `EpisodeBuffer`) receives every step's observation, action and planned chunk."""
    obs, info = task.reset(seed=seed)
    policy.reset()
    policy.seed(seed)
    dt = 1.0 / task.config.control_hz
    while True:
        action = policy.step(obs)
        if record is not None:
            record.add(obs, action, task.steps * dt,
                       extra={"plan": policy.last_plan.astype(np.float32),
                              "plan_index": np.int32(policy.chunk_step)})
        obs, _, terminated, truncated, info = task.step(action)
        if frames is not None and video_camera is not None:
            frames.append(video_camera.render_rgb(task.data))
        if terminated or truncated:
            return bool(info["success"]), task.steps


def evaluate_policy(policy: Policy, task, seeds: list[int]) -> list[bool]:
    check_task(policy, task)
    return [rollout(policy, task, s)[0] for s in seeds]


def _run(policy: Policy, task, seeds: list[int], record: bool) -> list[tuple]:
    from dp3_toolkit.collect.recording import EpisodeBuffer

    out = []
    for s in seeds:
        buf = EpisodeBuffer() if record else None
        t0 = time.time()
        ok, n = rollout(policy, task, s, record=buf)
        out.append((s, ok, n, buf.arrays() if buf is not None else None, t0))
    return out


def _worker(args) -> list[tuple]:
    path, device, seeds, record, inference_steps = args
    from dp3_toolkit.collect.sim.gl import choose_gl_backend

    choose_gl_backend()
    import torch

    torch.set_num_threads(1)
    policy = Policy.load(path, device=device, inference_steps=inference_steps)
    task = make_eval_task(policy.meta)
    try:
        return _run(policy, task, seeds, record)
    finally:
        task.close()


def evaluate_checkpoint(
    path: str | Path, episodes: int = 20, seed: int = 0, workers: int = 1, device: str = "auto",
    video: str | None = None, record: str | None = None, inference_steps: int | None = None,
) -> dict[str, Any]:
    """Roll the checkpoint out on scenes ``seed … seed + episodes − 1``; optionally write a video of the first one
    and record every rollout into a new dataset at ``record``."""
    from dp3_toolkit.collect.recording import dataset_metadata
    from dp3_toolkit.dataset.errors import DatasetError
    from dp3_toolkit.dataset.store import DatasetWriter

    if record and Path(record).exists():
        raise DatasetError(f"{record} already exists; --record writes a new dataset, choose another path")
    policy = Policy.load(path, device=device, inference_steps=inference_steps)
    task = make_eval_task(policy.meta, render_rgb=False)
    check_task(policy, task)
    seeds = list(range(seed, seed + episodes))
    if workers <= 1:
        results = _run(policy, task, seeds, bool(record))
    else:
        chunks = [seeds[i::workers] for i in range(workers)]
        with mp.get_context("spawn").Pool(workers) as pool:
            parts = pool.map(_worker, [(str(path), device, c, bool(record), inference_steps) for c in chunks if c])
        results = sorted((r for part in parts for r in part), key=lambda r: r[0])
    if record:
        meta = {**dataset_metadata(task), "recorded_by": "dp3-eval", "checkpoint": str(path),
                "checkpoint_step": policy.meta.get("step"), "plan_names": policy.action_names,
                "plan_n_obs_steps": policy.config.n_obs_steps}
        writer = DatasetWriter.create(record, meta)
        for s, ok, _n, frames, t0 in results:
            writer.add_episode(frames, seed=s, success=ok, source="policy", start_time=t0)
    if video:
        _write_video(policy, seeds[0], video)
    task.close()
    ok = sum(r[1] for r in results)
    lo, hi = wilson_interval(ok, len(results))
    return {"checkpoint": str(path), "task": policy.meta.get("task"), "robot": policy.meta.get("robot"),
            "episodes": len(results), "successes": ok, "success_rate": ok / max(1, len(results)),
            "ci95": [lo, hi], "per_episode": [{"seed": r[0], "success": bool(r[1]), "steps": r[2]} for r in results],
            "step": policy.meta.get("step"), "record": record,
            "inference_steps": policy.config.num_inference_steps}


def _write_video(policy: Policy, seed: int, out: str) -> None:
    import cv2

    from dp3_toolkit.collect.sim.camera import CameraConfig, DepthCamera

    task = make_eval_task(policy.meta)
    cam = DepthCamera(task.model, "front", CameraConfig(320, 240, rgb=True))
    frames: list[np.ndarray] = []
    rollout(policy, task, seed, frames=frames, video_camera=cam)
    writer = cv2.VideoWriter(out, cv2.VideoWriter_fourcc(*"mp4v"), float(policy.meta.get("control_hz") or 10),
                             (320, 240))
    for f in frames:
        writer.write(f[..., ::-1])
    writer.release()
    cam.close()
    task.close()

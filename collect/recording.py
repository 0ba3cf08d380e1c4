"""From task steps to dataset episodes: the per-episode frame buffer, dataset metadata, and the MCAP step log.

One control step becomes one frame: the observation the policy saw before acting (point cloud, depth, optional RGB,
``agent_pos`` as ``state``, full joint state) and the action commanded at that observation, with its timestamp.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from dp3_toolkit.collect.sim.tasks.base import Task
from dp3_toolkit.dataset.mcap_log import McapLogger


class EpisodeBuffer:
    """Frames of the episode being recorded, kept in memory until it is saved or discarded."""

    def __init__(self) -> None:
        self.frames: dict[str, list[np.ndarray]] = {}
        self.start_time = time.time()
        self.t0: float | None = None

    def __len__(self) -> int:
        return len(self.frames.get("action", []))

    def add(self, obs: dict[str, np.ndarray], action: np.ndarray, t: float,
            extra: dict[str, np.ndarray] | None = None) -> None:
        """One frame: the observation before acting, the action taken, its time, and any ``extra`` per-frame
        arrays (e.g. the chunk a policy planned)."""
        if self.t0 is None:
            self.t0 = t
        row = {
            "state": obs["agent_pos"],
            "action": np.asarray(action, dtype=np.float32),
            "joint_pos": obs["joint_pos"],
            "joint_vel": obs["joint_vel"],
            "timestamp": np.float64(t - self.t0),
        }
        for key, value in obs.items():  # the cloud, and every camera's depth and colour
            if key in ("point_cloud", "depth", "camera_skew") or key.startswith("depth_"):
                row[key] = value
            elif key == "rgb" or key.startswith("rgb_"):
                row["img" + key[3:]] = value
        row.update(extra or {})
        for k, v in row.items():
            self.frames.setdefault(k, []).append(np.asarray(v).copy())

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.stack(v) for k, v in self.frames.items()}


def dataset_metadata(task: Task) -> dict[str, Any]:
    """The dataset attributes for recordings of ``task`` (what a trainer and the viewer read back)."""
    meta = task.metadata()
    meta["source_format"] = "dp3-toolkit"
    extra = [c["depth_key"] for c in meta.get("cameras", [])[1:]]
    meta["observation_keys"] = ["point_cloud", "depth", *extra, "state"] + (
        ["img", *(("img" + k[5:]) for k in extra)] if task.config.camera.rgb else [])
    meta["state_key_is"] = "agent_pos"
    return meta


def mcap_path_for(dataset: str | Path) -> str:
    """The session log beside a dataset: ``data/lift.zarr`` → ``data/lift.<date-time>.mcap`` (an object store's
    URL keeps its scheme: ``s3://lab/lift.zarr`` → ``s3://lab/lift.<date-time>.mcap``)."""
    head, _, name = str(dataset).rstrip("/").rpartition("/")
    stem = name[:-5] if name.endswith(".zarr") else name
    log = f"{stem}.{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    return f"{head}/{log}" if head else log


def log_step(log: McapLogger, task: Task, obs: dict[str, np.ndarray], action: np.ndarray, t: float) -> None:
    """One control step on the MCAP log: images, cloud, joint state, agent_pos and the action."""
    names = [*task.robot.roles.arm_joints, *task.robot.roles.tool_joints]
    frame = {"state": obs["agent_pos"], "action": action, "joint_pos": obs["joint_pos"], "joint_vel": obs["joint_vel"],
             **{k: obs[k] for k in ("point_cloud", "depth") if k in obs}}
    if "rgb" in obs:
        frame["img"] = obs["rgb"]
    log.log_frame(t, frame, names, task.state_names, task.action_names)
    pos, rot = task.tcp_pose()
    tcp = np.eye(4)
    tcp[:3, :3], tcp[:3, 3] = rot, pos
    log.log_transform(t, "world", "tcp", tcp)


def log_episode(log: McapLogger, task: Task, frames: dict[str, np.ndarray], episode: int, seed: int,
                success: bool, t0: float) -> float:
    """Log a finished episode's frames (used when episodes are produced by worker processes)."""
    names = [*task.robot.roles.arm_joints, *task.robot.roles.tool_joints]
    log.log_event(t0, "start", episode, seed)
    n = len(frames["action"])
    for i in range(n):
        log.log_frame(t0 + float(frames["timestamp"][i]), {k: v[i] for k, v in frames.items()}, names,
                      task.state_names, task.action_names)
    t_end = t0 + (float(frames["timestamp"][-1]) if n else 0.0) + 1.0 / task.config.control_hz
    log.log_event(t_end, "save", episode, seed, success)
    return t_end

"""Synthetic episodes and small utilities shared by the dataset tests (deterministic from a seed)."""

from __future__ import annotations

import numpy as np

META = {
    "robot": "gripper",
    "task": "lift",
    "control_hz": 10.0,
    "num_points": 64,
    "point_channels": 3,
    "state_names": [f"s{i}" for i in range(7)],
    "action_names": [f"a{i}" for i in range(7)],
    "crop_box": [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]],
    "camera": {"name": "front", "width": 16, "height": 12,
               "intrinsics": [[10.0, 0, 7.5], [0, 10.0, 5.5], [0, 0, 1]],
               "extrinsics": np.eye(4).tolist()},
    "action_mode": "absolute",
}


def episode(seed: int, length: int = 20, points: int = 64, img: bool = True) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {
        "point_cloud": rng.uniform(-0.5, 0.5, (length, points, 3)).astype(np.float32),
        "depth": rng.uniform(0.3, 2.0, (length, 12, 16)).astype(np.float32),
        "state": rng.normal(size=(length, 7)).astype(np.float32),
        "action": rng.normal(size=(length, 7)).astype(np.float32),
        "timestamp": np.arange(length, dtype=np.float64) / 10.0,
        "joint_pos": rng.normal(size=(length, 9)).astype(np.float32),
    }
    out["state"][:, 0] = seed  # makes every frame traceable to its episode
    if img:
        out["img"] = rng.integers(0, 255, (length, 12, 16, 3), dtype=np.uint8)
    return out

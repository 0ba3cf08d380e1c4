"""Synthetic episodes and small utilities shared by the dataset tests (deterministic from a seed)."""

from __future__ import annotations

import textwrap
from pathlib import Path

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


ZARR2 = Path(__file__).resolve().parents[1] / ".venv-zarr2" / "bin" / "python"
#: Not the official code (it is not on PyPI and tests fetch nothing): our reading of what the official
#: `ReplayBuffer.copy_from_path(path, keys=...)` does with its numpy backend, run under the zarr 2.12 /
#: numcodecs 0.11 that its INSTALL.md pins. Reproduced: `zarr.open(path, "r")` of the store with zarr 2's format
#: auto-detection and codecs; every `meta/` array read into numpy (0-d arrays as scalars); each requested `data/`
#: key read whole; the invariant `ReplayBuffer.__init__` asserts (every key's first dimension equals
#: `episode_ends[-1]`). Not reproduced: its re-chunking and re-compression into memory, which change no values.
OFFICIAL_LOADER = textwrap.dedent(
    """
    # The official ReplayBuffer.copy_from_path(path, keys=...) numpy-backend semantics, with zarr 2.x calls.
    import sys, json, zarr, numpy as np
    path, keys = sys.argv[1], sys.argv[2].split(",")
    src = zarr.open(path, "r")
    meta = {}
    for key, value in src["meta"].items():
        meta[key] = np.array(value) if len(value.shape) == 0 else value[:]
    data = {key: src["data"][key][:] for key in keys}
    ends = meta["episode_ends"]
    for key, value in data.items():
        assert value.shape[0] == ends[-1], (key, value.shape, ends[-1])
    print(json.dumps({"zarr": zarr.__version__, "n_episodes": len(ends),
                      "lengths": np.diff(np.concatenate([[0], ends])).tolist(),
                      "sums": {k: float(np.asarray(v, dtype=np.float64).sum()) for k, v in data.items()},
                      "meta": sorted(meta)}))
    """
)

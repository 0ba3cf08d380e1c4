"""Runs inside .venv-lerobot (lerobot-dataset 0.4.4, which pins opencv < 4.13): LeRobot's own reader and writer for
tests/test_lerobot.py. Not imported by the suite itself.

    python lerobot_env.py load ROOT OUT.npz      every frame through LeRobotDataset.__getitem__, plus its metadata
    python lerobot_env.py write IN.npz ROOT      a dataset written by LeRobotDataset.create/add_frame/save_episode
"""

from __future__ import annotations

import json
import sys

import numpy as np


def load(root: str, out: str) -> None:
    from ledataset.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/dp3-export", root=root)
    keys = [k for k in ds.meta.features]
    arrays: dict[str, list] = {k: [] for k in keys}
    tasks = []
    for i in range(len(ds)):
        item = ds[i]
        for k in keys:
            arrays[k].append(np.asarray(item[k]))
        tasks.append(item["task"])
    hf = ds.hf_dataset.with_format("numpy")
    exact = {f"hf.{k}": np.asarray(hf[k]) for k in ("timestamp", "dp3.timestamp") if k in hf.column_names}
    episodes = [{k: v for k, v in row.items() if not k.startswith("stats/")} for row in ds.meta.episodes]
    meta = {"fps": ds.fps, "robot_type": ds.meta.robot_type, "num_episodes": ds.num_episodes,
            "features": ds.meta.features, "episodes": episodes, "tasks": tasks,
            "stats_keys": sorted(ds.meta.stats or {}), "camera_keys": ds.meta.camera_keys}
    np.savez(out, meta=json.dumps(meta, default=lambda o: np.asarray(o).tolist()), **exact,
             **{k: np.stack(v) for k, v in arrays.items()})


def write(src: str, root: str) -> None:
    from ledataset.datasets.lerobot_dataset import LeRobotDataset

    d = np.load(src)
    h, w = d["depth"].shape[1:]
    features = {
        "observation.state": {"dtype": "float32", "shape": (d["state"].shape[1],), "names": None},
        "action": {"dtype": "float32", "shape": (d["action"].shape[1],), "names": None},
        "observation.images.wrist": {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "observation.depth": {"dtype": "uint16", "shape": (h, w), "names": ["height", "width"]},
    }
    if "rgb_only" in d:
        del features["observation.depth"]
    ds = LeRobotDataset.create("local/native", fps=int(d["fps"]), root=root, features=features,
                               robot_type="so101", use_videos=True)
    ends = d["episode_ends"]
    start = 0
    for e, end in enumerate(ends):
        for t in range(start, end):
            frame = {"observation.state": d["state"][t], "action": d["action"][t],
                     "observation.images.wrist": d["rgb"][t], "task": str(d["tasks"][e])}
            if "observation.depth" in features:
                frame["observation.depth"] = d["depth"][t]
            ds.add_frame(frame)
        ds.save_episode()
        start = end
    ds.finalize()


if __name__ == "__main__":
    {"load": load, "write": write}[sys.argv[1]](*sys.argv[2:])

"""Checkpoint files, and what a checkpoint records about the dataset it was trained on.

A checkpoint (``latest.pt``) holds the network, EMA, optimizer and scheduler states for resuming, and the dataset's
identity for deployment: its layout (shapes and state/action names), its fingerprint (a hash of the arrays the
trainer read, to refuse resuming on changed data) and the metadata a deployment must reproduce (control rate,
camera, point-cloud processing, action mode). The trainer writes it, `deploy.Policy` and the trainer's resume
read it; neither imports the other.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY, processing_from_attrs
from dp3_toolkit.dataset.store import Dataset
from dp3_toolkit.policy.errors import CheckpointError, TrainingError

#: Version 2 adds the fingerprint summary, the point-cloud processing record and the state names' check.
CHECKPOINT_FORMAT = "dp3-toolkit/checkpoint-2"
READABLE_FORMATS = ("dp3-toolkit/checkpoint-1", CHECKPOINT_FORMAT)
#: Dataset metadata copied into a checkpoint (what deployment and evaluation need from the dataset).
DATASET_META_KEYS = ("task", "robot", "control_hz", "camera", "crop_box", "action_mode", "mujoco_version",
                     "source_format", "home_rotation", "joint_names", "cameras")


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` → CUDA when present, else the CPU; an unavailable CUDA device is refused."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise CheckpointError(f"--device {device}: CUDA is not available on this machine; use --device cpu")
    return torch.device(device)


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write atomically (a kill during the write leaves the previous checkpoint intact)."""
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    torch.save({"format": CHECKPOINT_FORMAT, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"{p}: cannot be read as a checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") not in READABLE_FORMATS:
        raise CheckpointError(f"{p}: not a dp3-toolkit checkpoint (official state dicts load with "
                              f"dp3_toolkit.policy.dp3.load_official_state_dict)")
    return ckpt


def dataset_layout(ds: Dataset) -> dict[str, Any]:
    """What a checkpoint must agree with to be used on (or resumed with) a dataset."""
    for key in ("point_cloud", "state", "action"):
        if key not in ds.keys:
            raise TrainingError(f"{ds.path}: DP3 needs data/point_cloud, data/state and data/action")
    a = ds.attrs
    return {
        "state_dim": int(ds.data["state"].shape[1]),
        "action_dim": int(ds.data["action"].shape[1]),
        "num_points": int(ds.data["point_cloud"].shape[1]),
        "point_channels": int(ds.data["point_cloud"].shape[2]),
        "state_names": list(a.get("state_names") or []),
        "action_names": list(a.get("action_names") or []),
    }


def dataset_meta(ds: Dataset) -> dict[str, Any]:
    """The dataset metadata a checkpoint carries, with the point-cloud processing resolved (None if unknown)."""
    meta = {k: ds.attrs.get(k) for k in DATASET_META_KEYS}
    meta["action_mode"] = meta["action_mode"] or "absolute"
    proc = processing_from_attrs(ds.attrs)
    meta[PROCESSING_KEY] = proc.to_record() if proc is not None else None
    return meta


def fingerprint(episode_ends: np.ndarray, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """A summary and per-key hashes of exactly the data a run trains on."""
    keys = {}
    for key in sorted(arrays):
        h = hashlib.sha256(np.ascontiguousarray(arrays[key]).tobytes())
        h.update(str(arrays[key].shape).encode())
        keys[key] = h.hexdigest()[:16]
    ends = np.asarray(episode_ends, np.int64)
    return {"episodes": int(len(ends)), "frames": int(ends[-1]) if len(ends) else 0,
            "episode_ends": hashlib.sha256(ends.tobytes()).hexdigest()[:16], "keys": keys}


def fingerprint_change(old: Any, new: dict[str, Any]) -> str | None:
    """What differs between a run's recorded fingerprint and the dataset's now, in words (None: the same data)."""
    if not isinstance(old, dict):
        return "the run was started by an older dp3-toolkit that recorded no comparable fingerprint"
    if old == new:
        return None
    parts = []
    if old["episodes"] != new["episodes"] or old["frames"] != new["frames"]:
        parts.append(f"{old['episodes']} → {new['episodes']} episodes, {old['frames']} → {new['frames']} frames")
    elif old["episode_ends"] != new["episode_ends"]:
        parts.append("the episode boundaries moved")
    changed = [k for k in sorted(set(old["keys"]) | set(new["keys"])) if old["keys"].get(k) != new["keys"].get(k)]
    if changed:
        parts.append("different values in " + ", ".join(f"data/{'state' if k == 'agent_pos' else k}"
                                                          for k in changed))
    return "; ".join(parts) or "the data differs"

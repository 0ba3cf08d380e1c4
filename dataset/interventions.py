"""Who produced each action: the per-frame ``data/intervention`` array of corrected rollouts, and its summaries.

A rollout recorded by ``dp3-deploy --takeover …`` holds ``intervention`` (uint8, one value per frame): 1 where a
human (or, in simulation, the task's expert standing in for one) produced the frame's action, 0 where the policy
did. A takeover is a run of consecutive 1s. Episodes without the array are taken as their ``source`` says: every
frame human for demonstrations, every frame the policy's for a plain policy rollout (``policy-…`` sources). The
array is one more key beside DP3's, so the official loader, which reads the keys it names, reads the dataset
unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dp3_toolkit.dataset.store import Dataset

KEY = "intervention"
POLICY, HUMAN = 0, 1


def segments(flags: np.ndarray) -> list[tuple[int, int]]:
    """``(start, end)`` frame ranges (end exclusive) of the runs of human frames."""
    f = np.asarray(flags).astype(bool).astype(np.int8)
    edges = np.diff(np.concatenate([[0], f, [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def human_frames(ds: Dataset, episode_sources: list[str] | None = None) -> np.ndarray:
    """(n_frames,) bool over the committed frames: True where a human produced the action."""
    if KEY in ds.keys:
        return np.asarray(ds.data[KEY][: ds.n_frames]).astype(bool)
    out = np.ones(ds.n_frames, bool)
    sources = episode_sources if episode_sources is not None else [e.source for e in ds.episodes()]
    starts = np.concatenate([[0], ds.episode_ends[:-1]]).astype(int)
    for s, e, src in zip(starts, np.asarray(ds.episode_ends, int), sources):
        if str(src).startswith("policy"):
            out[s:e] = False
    return out


def summary(ds: Dataset) -> dict[str, Any] | None:
    """Takeovers in a dataset: episodes with any, their count, human and policy frames, and the corrected episodes
    marked failed (``failed_corrections``, episode indices: what an operator deletes before training on the round)
    — None without the array."""
    if KEY not in ds.keys:
        return None
    flags = np.asarray(ds.data[KEY][: ds.n_frames]).astype(bool)
    starts = np.concatenate([[0], ds.episode_ends[:-1]]).astype(int)
    per_episode = [segments(flags[s:e]) for s, e in zip(starts, np.asarray(ds.episode_ends, int))]
    failed = [e.index for e, p in zip(ds.episodes(), per_episode) if p and not e.success]
    return {"episodes_with_takeovers": int(sum(bool(p) for p in per_episode)),
            "takeovers": int(sum(len(p) for p in per_episode)), "failed_corrections": failed,
            "human_frames": int(flags.sum()), "policy_frames": int((~flags).sum()),
            "per_episode": [{"takeovers": len(p), "human_frames": int(sum(e - s for s, e in p)),
                             "segments": p} for p in per_episode]}

"""Training windows over episodes with DP3's `SequenceSampler` semantics, from memory or lazily from the store.

A window is ``horizon`` consecutive frames of one episode. Windows may start up to ``pad_before`` frames before the
episode and end up to ``pad_after`` frames after it; the missing frames repeat the first / last real frame (edge
replication, for observations and actions alike). Per episode of length L there are
``L - horizon + pad_before + pad_after + 1`` windows. `SequenceWindows` returns identical windows whether it holds
the arrays in memory (``in_memory=True``, DP3's behaviour) or reads each window from the store.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from dp3_toolkit.dataset.store import Dataset


def window_index(
    episode_ends: np.ndarray,
    horizon: int,
    pad_before: int = 0,
    pad_after: int = 0,
    episodes: Iterable[int] | None = None,
) -> np.ndarray:
    """(n, 4) int64 rows ``buffer_start, buffer_end, sample_start, sample_end`` for every window."""
    if horizon <= 0:
        raise ValueError(f"horizon must be positive, got {horizon}")
    pad_before = min(max(pad_before, 0), horizon - 1)
    pad_after = min(max(pad_after, 0), horizon - 1)
    ends = np.asarray(episode_ends, dtype=np.int64)
    chosen = range(len(ends)) if episodes is None else sorted(set(int(e) for e in episodes))
    rows = []
    for i in chosen:
        start = int(ends[i - 1]) if i > 0 else 0
        length = int(ends[i]) - start
        first, last = -pad_before, length - horizon + pad_after
        if last < first:
            continue
        idx = np.arange(first, last + 1)
        b0 = np.maximum(idx, 0) + start
        b1 = np.minimum(idx + horizon, length) + start
        s0 = b0 - (idx + start)
        s1 = horizon - ((idx + horizon + start) - b1)
        rows.append(np.stack([b0, b1, s0, s1], axis=1))
    return np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 4), np.int64)


def window_frames(rows: np.ndarray, horizon: int) -> np.ndarray:
    """(n, horizon) absolute frame indices of `window_index` rows, edge padding included: position ``j`` of a
    window reads frame ``clip(buffer_start + j - sample_start, buffer_start, buffer_end - 1)``. The trainer gathers
    its batches with exactly these indices."""
    rows = np.asarray(rows, dtype=np.int64).reshape(-1, 4)
    b0, b1, s0 = rows[:, 0:1], rows[:, 1:2], rows[:, 2:3]
    return np.clip(b0 + np.arange(horizon)[None] - s0, b0, b1 - 1)


class SequenceWindows(Sequence):
    """Indexable windows ``{key: (horizon, ...)}`` over a dataset's committed episodes."""

    def __init__(
        self,
        dataset: Dataset,
        keys: Iterable[str],
        horizon: int,
        pad_before: int = 0,
        pad_after: int = 0,
        episodes: Iterable[int] | None = None,
        in_memory: bool = True,
    ) -> None:
        self.dataset = dataset
        self.keys = list(keys)
        missing = [k for k in self.keys if k not in dataset.keys]
        if missing:
            raise KeyError(f"{dataset.path}: no data/{', data/'.join(missing)} (keys: {', '.join(dataset.keys)})")
        self.horizon = int(horizon)
        self.index = window_index(dataset.episode_ends, self.horizon, pad_before, pad_after, episodes)
        self.in_memory = in_memory
        self._arrays = dataset.load(self.keys) if in_memory else None

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:  # type: ignore[override]
        b0, b1 = (int(v) for v in self.index[i, :2])
        frames = window_frames(self.index[i], self.horizon)[0] - b0  # positions within the real frames
        out = {}
        for key in self.keys:
            data = self._arrays[key][b0:b1] if self._arrays is not None else self.dataset._read(key, b0, b1)
            out[key] = data[frames]
        return out

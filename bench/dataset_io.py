"""Dataset I/O: append throughput, full load of a 20k-frame dataset, and windowed random reads per second.

Run: python bench/dataset_io.py [--frames 20000] [--episode-length 100]
Frames carry a 1024×3 cloud, 84×84 depth and 7-d state/action, shaped like real recordings (a moving box scene
plus noise, depth quantised to mm) so the codec sees realistic data. Baselines in the same run: DP3's own writer
settings (100-frame chunks), appended the same way, and a per-frame (unbuffered) append.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import zarr

from dp3_toolkit.dataset.store import TIME_CHUNK, DatasetWriter, open_dataset
from dp3_toolkit.dataset.windows import SequenceWindows

META = {"robot": "gripper", "task": "bench", "control_hz": 10.0, "num_points": 1024, "point_channels": 3}


def make_episode(rng: np.random.Generator, length: int) -> dict[str, np.ndarray]:
    t = np.arange(length)[:, None, None]
    base = rng.uniform(-0.3, 0.3, (1, 1024, 3)).astype(np.float32)
    pc = base + 0.001 * t + rng.normal(0, 0.002, (length, 1024, 3)).astype(np.float32)
    yy, xx = np.mgrid[0:84, 0:84]
    depth = 0.9 + 0.002 * yy[None] + 0.0 * xx[None] + 0.0005 * t
    box = (np.abs(xx - 40) < 10) & (np.abs(yy - 50) < 8)
    depth = np.where(box[None], depth - 0.1, depth)
    depth = np.round(depth * 1000) / 1000
    return {
        "point_cloud": pc.astype(np.float32),
        "depth": depth.astype(np.float32),
        "state": rng.normal(size=(length, 7)).astype(np.float32),
        "action": rng.normal(size=(length, 7)).astype(np.float32),
        "timestamp": np.arange(length, dtype=np.float64) / 10.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--episode-length", type=int, default=100)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dp3bench-"))
    rng = np.random.default_rng(0)
    n_eps = args.frames // args.episode_length
    episodes = [make_episode(rng, args.episode_length) for _ in range(min(n_eps, 20))]
    try:
        # 1. append throughput, whole episodes (how dp3-collect writes)
        w = DatasetWriter.create(tmp / "ours.zarr", META)
        t0 = time.perf_counter()
        for i in range(n_eps):
            w.add_episode(episodes[i % len(episodes)], seed=i)
        t_ours = time.perf_counter() - t0
        fps = args.frames / t_ours
        # baseline: DP3's generator chunking (100 frames) written through zarr the same way
        root = zarr.open_group(str(tmp / "dp3.zarr"), mode="w", zarr_format=2)
        import numcodecs

        comp = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)
        arrays = {k: root.create_array(k, shape=(0, *v.shape[1:]), chunks=(100, *v.shape[1:]), dtype=v.dtype,
                                       compressors=comp) for k, v in episodes[0].items()}
        t0 = time.perf_counter()
        for i in range(n_eps):
            for k, v in episodes[i % len(episodes)].items():
                arrays[k].append(v)
        t_dp3 = time.perf_counter() - t0
        # baseline: one frame at a time (a naive recorder)
        w1 = DatasetWriter.create(tmp / "perframe.zarr", META)
        n1 = min(200, args.frames)
        t0 = time.perf_counter()
        for f in range(n1):
            ep = episodes[0]
            w1.add_episode({k: v[f % len(v) : f % len(v) + 1] for k, v in ep.items()}, seed=f)
        t_frame = time.perf_counter() - t0
        print(f"append: {fps:7.0f} frames/s  ({args.frames} frames in {t_ours:.2f} s; target >= 500)")
        print(f"  baseline DP3 100-frame chunks, zarr append: {args.frames / t_dp3:7.0f} frames/s  "
              f"(ours / baseline {t_dp3 / t_ours:.2f}x)")
        print(f"  baseline one committed frame per append:     {n1 / t_frame:7.0f} frames/s  "
              f"(ours / baseline {(n1 / t_frame) and fps / (n1 / t_frame):.1f}x)")

        # 2. full load, best of 2 (warm page cache)
        ds = open_dataset(tmp / "ours.zarr")
        keys = ["point_cloud", "depth", "state", "action"]
        loads = []
        for _ in range(2):
            t0 = time.perf_counter()
            ds.load(keys)
            loads.append(time.perf_counter() - t0)
        dp3 = zarr.open_group(str(tmp / "dp3.zarr"), mode="r")
        base_loads = []
        for _ in range(2):
            t0 = time.perf_counter()
            for k in keys:
                dp3[k][:]
            base_loads.append(time.perf_counter() - t0)
        print(f"full load of {args.frames} frames ({', '.join(keys)}): {min(loads):.2f} s  (target <= 3 s); "
              f"DP3 100-frame chunks: {min(base_loads):.2f} s")

        # 3. windowed random reads, lazy (from the store) and in memory
        lazy = SequenceWindows(ds, ["point_cloud", "state", "action"], horizon=4, pad_before=1, pad_after=2,
                               in_memory=False)
        order = np.random.default_rng(1).integers(0, len(lazy), 400)
        t0 = time.perf_counter()
        for i in order:
            lazy[int(i)]
        lazy_rate = len(order) / (time.perf_counter() - t0)
        mem = SequenceWindows(ds, ["point_cloud", "state", "action"], horizon=4, pad_before=1, pad_after=2)
        t0 = time.perf_counter()
        for i in np.random.default_rng(1).integers(0, len(mem), 20000):
            mem[int(i)]
        mem_rate = 20000 / (time.perf_counter() - t0)
        print(f"windowed random reads (H=4, cloud+state+action): lazy {lazy_rate:7.0f} windows/s, "
              f"in memory {mem_rate:7.0f} windows/s; time chunk {TIME_CHUNK}")
        disk = sum(f.stat().st_size for f in (tmp / "ours.zarr").rglob("*") if f.is_file()) / 1e6
        raw = args.frames * (1024 * 3 * 4 + 84 * 84 * 4 + 14 * 4 + 8) / 1e6
        print(f"disk: {disk:.0f} MB for {raw:.0f} MB raw ({disk / raw:.2f})")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

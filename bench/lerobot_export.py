"""LeRobotDataset v3.0 export and import: time per frame, RGB fidelity through AV1, and what comes back exactly.

Run: python bench/lerobot_export.py [--episodes 4] [--crf 30]
Records scripted lift demos with both workcell cameras and RGB (84×84), exports them (`export_lerobot`), imports the
folder back (`import_lerobot`, clouds recomputed from depth), and prints per-frame times beside a baseline in the
same run: copying the same store episode by episode (`tools.copy_episodes`: read + write of every array, no encoding); then the RGB
error (mean absolute grey levels, PSNR) and whether every other array round-trips bit for bit.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dp3_toolkit.dataset.lerobot import export_lerobot, import_lerobot
from dp3_toolkit.dataset.store import DatasetWriter, open_dataset
from dp3_toolkit.dataset.tools import copy_episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--crf", type=int, default=30)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "lift.zarr"
        subprocess.run([str(Path(sys.executable).parent / "dp3-collect"), "--source", "scripted", "--episodes",
                        str(args.episodes), "--out", str(src), "--no-mcap", "--rgb", "--camera", "sim", "--camera",
                        "sim:side"], check=True, capture_output=True)
        ds = open_dataset(src)
        n = ds.n_frames
        t = time.perf_counter()
        copy_episodes(ds, DatasetWriter.create(Path(tmp) / "copy.zarr", ds.attrs), range(ds.n_episodes))
        t_copy = time.perf_counter() - t
        t = time.perf_counter()
        export_lerobot(src, Path(tmp) / "lr", crf=args.crf)
        t_export = time.perf_counter() - t
        t = time.perf_counter()
        import_lerobot(Path(tmp) / "lr", Path(tmp) / "back.zarr")
        t_import = time.perf_counter() - t
        back = open_dataset(Path(tmp) / "back.zarr")
        print(f"{ds.n_episodes} episodes, {n} frames, two 84×84 cameras with RGB, {ds.attrs['num_points']} points")
        print(f"baseline: copy the store         {1e3 * t_copy / n:6.2f} ms/frame")
        print(f"export-lerobot                    {1e3 * t_export / n:6.2f} ms/frame ({t_export / t_copy:.1f}× the copy)")
        print(f"import-lerobot (clouds from depth) {1e3 * t_import / n:5.2f} ms/frame ({t_import / t_copy:.1f}× the copy)")
        for key in ds.keys:
            a, b = ds.data[key][:], back.data[key][:]
            if key.startswith("img"):
                err = np.abs(a.astype(np.float64) - b.astype(np.float64))
                psnr = 10 * np.log10(255.0**2 / np.mean(err**2))
                print(f"{key:12s} AV1 crf {args.crf}: mean abs error {err.mean():.2f} grey levels, "
                      f"99th percentile {np.percentile(err, 99):.0f}, PSNR {psnr:.1f} dB")
            else:
                print(f"{key:12s} {'identical' if a.dtype == b.dtype and np.array_equal(a, b) else 'DIFFERS'}")


if __name__ == "__main__":
    main()

"""Wall time of `dp3-collect --robot R --source scripted --episodes 10` (whole command, fresh process), then
`dp3-dataset validate` on the result; and the same with --workers 2 for comparison.

Run: python bench/scripted_collection.py [--robot gripper] [--task lift] [--episodes 10]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def timed(cmd: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    return time.perf_counter() - t0, r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="gripper")
    ap.add_argument("--task")
    ap.add_argument("--episodes", type=int, default=10)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dp3collect-"))
    try:
        for workers in (1, 2):
            out = tmp / f"w{workers}.zarr"
            cmd = [str(BIN / "dp3-collect"), "--robot", args.robot, "--source", "scripted", "--episodes",
                   str(args.episodes), "--out", str(out), "--workers", str(workers)]
            if args.task:
                cmd += ["--task", args.task]
            wall, r = timed(cmd)
            if r.returncode != 0:
                raise SystemExit(r.stderr)
            _, v = timed([str(BIN / "dp3-dataset"), "validate", str(out)])
            print(f"workers={workers}: {wall:.1f} s for {args.episodes} episodes ({args.robot}"
                  f"{', ' + args.task if args.task else ''}); validate: {v.stdout.strip() or v.stderr.strip()}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

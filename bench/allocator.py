"""Training step time with and without `retain_freed_memory` (glibc keeping freed memory in the process).

Run: python bench/allocator.py [--data DATASET.zarr] [--steps 60] [--rounds 2]
Each round trains `dp3-train`'s Trainer (Simple DP3, batch 128, CPU, the dataset's defaults) for ``--steps`` steps in
a fresh process twice — the baseline with the allocator setting skipped, then as shipped — and prints seconds per
step (from step 10 on, the first steps warm up), kernel (sys) time and minor page faults of each process, the
ratio, and whether the two runs' final losses are bit-identical (the setting changes where memory comes from, not
the arithmetic). Without ``--data`` it records 10 scripted lift demonstrations at 512 points first. Run nothing
else beside it.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

BIN = Path(sys.executable).parent


def worker(data: str, out: str, steps: int, retain: bool) -> None:
    import dp3_toolkit.policy.train as train_module

    if not retain:  # the baseline: glibc's default behaviour (mmap per large block, unmapped on free)
        train_module.retain_freed_memory = lambda: False
    cfg = train_module.TrainConfig(target_steps=steps, eval_episodes=0, device="cpu", log_every=1)
    train_module.train(data, out, cfg=cfg, progress=False)
    rows = [json.loads(line) for line in open(Path(out) / "metrics.jsonl") if '"train"' in line]
    a = next(r for r in rows if r["step"] >= 10)
    b = rows[-1]
    use = resource.getrusage(resource.RUSAGE_SELF)
    steps = b["step"] - a["step"]
    print(json.dumps({"s_per_step": (b["wall_s"] - a["wall_s"]) / steps, "steps": steps,
                      "sys_s": use.ru_stime, "user_s": use.ru_utime, "minflt": use.ru_minflt,
                      "loss": b["loss"]}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="a dataset (default: 10 scripted lift demos recorded now)")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--worker", nargs=3, metavar=("DATA", "OUT", "MODE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        data, out, mode = args.worker
        worker(data, out, args.steps, mode == "retain")
        return
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = str(Path(tmp) / "lift.zarr")
            subprocess.run([str(BIN / "dp3-collect"), "--source", "scripted", "--episodes", "10", "--num-points", "512",
                            "--out", data, "--no-mcap"], check=True, capture_output=True)
        print("| round | glibc default: s/step · sys s · minor faults | retained: s/step · sys s · minor faults | "
              "speed-up | same loss |")
        print("|---|---|---|---|---|")
        for r in range(args.rounds):
            res = {}
            for mode in ("plain", "retain"):
                out = subprocess.run([sys.executable, __file__, "--steps", str(args.steps), "--worker", data,
                                      str(Path(tmp) / f"run-{r}-{mode}"), mode], check=True, capture_output=True,
                                     text=True).stdout
                res[mode] = json.loads(out.strip().splitlines()[-1])
            p, q = res["plain"], res["retain"]
            print(f"| {r + 1} | {p['s_per_step']:.3f} · {p['sys_s']:.0f} · {p['minflt']:,} | {q['s_per_step']:.3f} · "
                  f"{q['sys_s']:.0f} · {q['minflt']:,} | {p['s_per_step'] / q['s_per_step']:.2f}× | "
                  f"{p['loss'] == q['loss']} |", flush=True)


if __name__ == "__main__":
    main()

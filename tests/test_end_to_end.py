"""Slow, end to end (``pytest -m slow``): 10 scripted demos of lift → dp3-train (Simple DP3, CPU) → dp3-eval, and the
same checkpoint through dp3-deploy against the real-time simulated robot in its own process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


@pytest.mark.slow
def test_lift_demos_train_eval(tmp_path):
    data, run = tmp_path / "lift.zarr", tmp_path / "run"
    steps = os.environ.get("DP3_E2E_STEPS", "1500")
    r = subprocess.run([str(BIN / "dp3-collect"), "--source", "scripted", "--episodes", "10", "--num-points", "512",
                        "--out", str(data), "--no-mcap"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(BIN / "dp3-train"), str(data), "--out", str(run), "--steps", steps, "--eval-episodes",
                        "0"], capture_output=True, text=True, env={**os.environ, "DP3_PROGRESS": "0"})
    assert r.returncode == 0, r.stderr
    out = tmp_path / "eval.json"
    r = subprocess.run([str(BIN / "dp3-eval"), str(run / "latest.pt"), "--episodes", "20", "--seed", "1000",
                        "--workers", "2", "--json", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["success_rate"] >= 0.8, r.stdout
    # The same checkpoint through dp3-deploy against the workcell in its own real-time process, on the same 20
    # scenes: a success rate inside dp3-eval's 95 % interval (or dp3-eval's inside the deploy run's).
    dep = tmp_path / "deploy.json"
    r = subprocess.run([str(BIN / "dp3-deploy"), str(run / "latest.pt"), "--robot", "sim", "--realtime",
                        "--episodes", "20", "--seed", "1000", "--json", str(dep)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ev, dp = json.loads(out.read_text()), json.loads(dep.read_text())
    from dp3_toolkit.policy.evaluate import wilson_interval

    lo, hi = ev["ci95"]
    rate = dp["successes"] / dp["episodes"]
    dlo, dhi = wilson_interval(dp["successes"], dp["episodes"])
    assert lo <= rate <= hi or dlo <= ev["success_rate"] <= dhi, (ev["success_rate"], rate)
    assert all(x["steps"] > 0 and "rate_hz" in x for x in dp["rollouts"])  # the rate is measured: bench/RESULTS.md

"""policy/allocator.py: with `retain_freed_memory` training steps reuse their freed activations' pages instead of
faulting them in again, and CPU training turns it on. Each measurement runs in a fresh interpreter (the setting is
process-wide)."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from pathlib import Path

import pytest

PROBE = """
import json, resource, sys
import torch
from dp3_toolkit.policy.allocator import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "retain" else False
torch.manual_seed(0)
torch.set_num_threads(1)
# a point encoder's shape: 65,536 points -> 64 -> 128 -> 256 channels, activations of 64 MiB (above any mmap threshold)
net = torch.nn.Sequential(torch.nn.Linear(3, 64), torch.nn.ReLU(), torch.nn.Linear(64, 128), torch.nn.ReLU(),
                          torch.nn.Linear(128, 256))
x = torch.randn(65536, 3)
faults = []
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    net(x).max(0).values.sum().backward()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"applied": applied, "faults": faults}))
"""

glibc_only = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting exists on glibc only")


def _probe(mode: str) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@glibc_only
def test_freed_memory_is_reused_without_page_faults():
    plain, kept = _probe("plain"), _probe("retain")
    assert not plain["applied"] and kept["applied"]
    # from the third step on: glibc's default maps every large activation afresh and faults it in page by page
    # (~45,000 faults a step here); retained, the heap already holds most of those pages
    later_plain, later_kept = sum(plain["faults"][2:]), sum(kept["faults"][2:])
    assert later_plain > 6 * 16384, plain
    assert later_kept < later_plain / 4, (plain, kept)


@glibc_only
def test_cpu_training_retains_freed_memory(tmp_path):
    code = ("import sys, subprocess\n"
            "from dp3_toolkit.policy import allocator\n"
            "from dp3_toolkit.policy.train import TrainConfig, Trainer\n"
            "subprocess.run([sys.argv[1], '--source', 'scripted', '--episodes', '1', '--out', sys.argv[2], "
            "'--no-mcap', '--num-points', '64'], check=True, capture_output=True)\n"
            "assert not allocator._applied\n"
            "Trainer(sys.argv[2], sys.argv[3], None, TrainConfig(target_steps=1, eval_episodes=0, device='cpu'), "
            "False)\n"
            "print(allocator._applied)\n")
    collect = str(Path(sys.executable).parent / "dp3-collect")
    r = subprocess.run([sys.executable, "-c", code, collect, str(tmp_path / "d.zarr"), str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "True"

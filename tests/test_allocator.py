"""policy/allocator.py: a CPU Trainer keeps freed memory in the process, and then training-shaped steps reuse their
freed activations' pages instead of faulting them in again. Each measurement runs in a fresh interpreter (the
setting is process-wide)."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

PROBE = """
import json, resource, sys
import torch
from dp3_toolkit.policy import allocator
applied_before = allocator._applied
if sys.argv[1] != "plain":  # a CPU training run turns the setting on
    from dp3_toolkit.policy.train import TrainConfig, Trainer
    Trainer(sys.argv[1], sys.argv[2], None, TrainConfig(target_steps=1, eval_episodes=0, device="cpu"), False)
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
print(json.dumps({"before": applied_before, "applied": allocator._applied, "faults": faults}))
"""


def _probe(*args: str) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="the setting exists on glibc only")
def test_cpu_training_reuses_freed_memory_without_page_faults(lift_run, tmp_path):
    data, _ = lift_run
    plain, kept = _probe("plain"), _probe(str(data), str(tmp_path / "run"))
    assert not plain["applied"] and not kept["before"] and kept["applied"]
    # from the third step on: glibc's default maps every large activation afresh and faults it in page by page
    # (~45,000 faults a step here); retained, the heap already holds most of those pages
    later_plain, later_kept = sum(plain["faults"][2:]), sum(kept["faults"][2:])
    assert later_plain > 6 * 16384, plain
    assert later_kept < later_plain / 4, (plain, kept)

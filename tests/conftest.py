"""Shared fixtures — the path to ../shared (tests that need it skip cleanly when it is absent), recorded demos and a
trained checkpoint built once per session (under pytest-xdist too) — and the CI guards."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

# Several pytest-xdist workers share the cores: each worker's torch (and every command it starts, which inherits the
# variable) gets its share of them instead of one thread per core — with four OpenMP threads on two cores the
# threads spin waiting for descheduled peers (tests/test_train.py and test_policy_model.py: 132 s → 84 s with a
# training running beside them). Before anything imports torch.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // _WORKERS)))

import pytest

from dp3_toolkit import collect  # noqa: F401  (chooses the headless GL backend before anything imports mujoco)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is not present")
    return SHARED


def shared_once(tmp_path_factory, name: str, make):
    """``make(folder)`` run once per test session, also under pytest-xdist: the first worker to get here builds it
    in a folder beside every worker's temporary directory (under a file lock), the others reuse it."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder, done = root / f"shared-{name}", root / f"shared-{name}.done"
    with FileLock(str(root / f"shared-{name}.lock")):
        if not done.exists():
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir()
            make(folder)
            done.touch()
    return folder


def _record_lift_demos(folder: Path) -> None:
    r = subprocess.run([str(Path(sys.executable).parent / "dp3-collect"), "--source", "scripted", "--episodes", "2",
                        "--out", str(folder / "lift.zarr"), "--no-mcap", "--num-points", "128"], capture_output=True,
                       text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="session")
def lift_demos(tmp_path_factory) -> Path:
    """Two recorded lift demos (depth, 128 points, no MCAP log): read-only, shared by every test that trains or
    views a real dataset (copy it before changing it)."""
    return shared_once(tmp_path_factory, "lift-demos", _record_lift_demos) / "lift.zarr"


@pytest.fixture(scope="session")
def lift_run(tmp_path_factory, lift_demos):
    """A 3-step training run on `lift_demos` with the default recipe: a real checkpoint of the real pipeline, shared
    by the deployment and evaluation tests (its weights need not be good)."""

    def make(folder: Path) -> None:
        from dp3_toolkit.policy.train import TrainConfig, train

        train(str(lift_demos), folder / "run", cfg=TrainConfig(target_steps=3, batch_size=16, eval_episodes=0,
                                                                device="cpu"), progress=False)

    return lift_demos, shared_once(tmp_path_factory, "lift-run", make) / "run" / "latest.pt"


_DESELECTED: list = []


def pytest_deselected(items):
    _DESELECTED.extend(items)


def _accidentally_deselected(config) -> list:
    """Deselected tests that neither half of `.ci/run` (``-m 'not slow'``, then ``-m slow``) runs: under CI a -k
    filter or another marker expression would leave them out silently."""
    expr = (config.option.markexpr or "").strip()
    out = []
    for item in _DESELECTED:
        slow = item.get_closest_marker("slow") is not None
        if (expr == "not slow" and slow) or (expr == "slow" and not slow):
            continue
        out.append(item)
    return out


_WORKER_MISSED: list[str] = []


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """pytest-xdist's controller: what a worker found deselected (workers collect and deselect; see below)."""
    _WORKER_MISSED.extend(getattr(node, "workeroutput", {}).get("dp3_missed", []))


def pytest_sessionfinish(session, exitstatus):
    """Under CI=true a skipped test fails the run: CI's set-up installs everything every test needs (../shared,
    Chromium, the zarr 2.12, MediaPipe and wheel environments, onnxruntime), so a skip there means something broke.
    Under pytest-xdist the workers collect (and deselect) and the controller reports: each worker hands its list of
    accidentally deselected tests to the controller, which receives every test's report, skips included."""
    if os.environ.get("CI", "").lower() != "true":
        return
    config = session.config
    missed = [item.nodeid for item in _accidentally_deselected(config)]
    if hasattr(config, "workerinput"):  # an xdist worker
        config.workeroutput["dp3_missed"] = missed
        return
    missed = sorted(set(missed) | set(_WORKER_MISSED))
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    if skipped:
        reporter.write_line(f"CI=true: {len(skipped)} test(s) skipped; a skip in CI is a failure:", red=True)
        for rep in skipped:
            reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
            reporter.write_line(f"  {rep.nodeid}: {reason}")
        session.exitstatus = 1
    if missed:
        if reporter:
            reporter.write_line(f"CI=true: {len(missed)} test(s) deselected that no CI run covers:", red=True)
            for nodeid in missed[:20]:
                reporter.write_line(f"  {nodeid}")
        session.exitstatus = 1

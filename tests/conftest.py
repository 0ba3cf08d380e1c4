"""Shared fixtures: the path to ../shared (tests that need it skip cleanly when it is absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dp3_toolkit import collect  # noqa: F401  (chooses the headless GL backend before anything imports mujoco)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared() -> Path:
    if not SHARED.is_dir():
        pytest.skip("../shared is not present")
    return SHARED


@pytest.fixture(scope="session")
def lift_run(tmp_path_factory):
    """Two recorded lift demos (with depth, 128 points) and a 3-step training run on them with the default recipe:
    a real checkpoint of the real pipeline, shared by the deployment tests (its weights need not be good)."""
    import subprocess
    import sys

    from dp3_toolkit.policy.train import TrainConfig, train

    root = tmp_path_factory.mktemp("lift_run")
    data = root / "lift.zarr"
    r = subprocess.run([str(Path(sys.executable).parent / "dp3-collect"), "--source", "scripted", "--episodes", "2",
                        "--out", str(data), "--no-mcap", "--num-points", "128"], capture_output=True, text=True,
                       timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    train(str(data), root / "run", cfg=TrainConfig(target_steps=3, batch_size=16, eval_episodes=0, device="cpu"),
          progress=False)
    return data, root / "run" / "latest.pt"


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


def pytest_sessionfinish(session, exitstatus):
    """Under CI=true a skipped test fails the run: CI's set-up installs everything every test needs (../shared,
    Chromium, the zarr 2.12, MediaPipe and wheel environments, onnxruntime), so a skip there means something broke."""
    import os

    if os.environ.get("CI", "").lower() != "true":
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    if skipped:
        reporter.write_line(f"CI=true: {len(skipped)} test(s) skipped; a skip in CI is a failure:", red=True)
        for rep in skipped:
            reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
            reporter.write_line(f"  {rep.nodeid}: {reason}")
        session.exitstatus = 1
    missed = _accidentally_deselected(session.config)
    if missed and reporter:
        reporter.write_line(f"CI=true: {len(missed)} test(s) deselected that no CI run covers:", red=True)
        for item in missed[:20]:
            reporter.write_line(f"  {item.nodeid}")
        session.exitstatus = 1

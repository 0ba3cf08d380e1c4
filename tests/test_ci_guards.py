"""The CI guards of tests/conftest.py: under CI=true a skip, or a test that no half of `.ci/run` selects, fails."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

CONFTEST = Path(__file__).with_name("conftest.py")

SUITE = '''
import pytest

def test_runs():
    pass

def test_skips():
    pytest.skip("no widget here")

@pytest.mark.slow
def test_slow():
    pass
'''


def run(tmp_path: Path, *args: str, ci: bool) -> subprocess.CompletedProcess:
    shutil.copy(CONFTEST, tmp_path / "conftest.py")
    (tmp_path / "test_suite.py").write_text(SUITE)
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    slow: slow\n")
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci:
        env["CI"] = "true"
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)


def test_a_skip_passes_locally_with_its_reason_and_fails_under_ci(tmp_path):
    local = run(tmp_path, "-rs", "-m", "not slow", ci=False)
    assert local.returncode == 0, local.stdout
    assert "no widget here" in local.stdout
    ci = run(tmp_path, "-rs", "-m", "not slow", ci=True)
    assert ci.returncode == 1, ci.stdout
    assert "a skip in CI is a failure" in ci.stdout and "test_skips: " in ci.stdout


def test_under_xdist_a_skip_and_a_stray_deselection_still_fail_under_ci(tmp_path):
    """The README's suite runs on two pytest-xdist workers: the workers collect and deselect, the controller
    reports, and both guards still hold there."""
    ci = run(tmp_path, "-rs", "-m", "not slow", "-n", "2", ci=True)
    assert ci.returncode == 1 and "a skip in CI is a failure" in ci.stdout and "test_skips: " in ci.stdout, ci.stdout
    filtered = run(tmp_path, "-m", "slow or not slow", "-k", "not test_skips and not test_runs", "-n", "2", ci=True)
    assert filtered.returncode == 1 and "deselected that no CI run covers" in filtered.stdout, filtered.stdout
    assert "test_runs" in filtered.stdout


def test_the_two_ci_halves_may_deselect_each_other_but_nothing_else(tmp_path):
    slow = run(tmp_path, "-m", "slow", ci=True)  # deselects the two fast tests: the other half runs them
    assert slow.returncode == 0, slow.stdout
    filtered = run(tmp_path, "-m", "slow or not slow", "-k", "not test_skips and not test_runs", ci=True)
    assert filtered.returncode == 1, filtered.stdout
    assert "deselected that no CI run covers" in filtered.stdout and "test_runs" in filtered.stdout

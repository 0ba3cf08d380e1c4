"""The wheel installs one import namespace, `dp3_toolkit`, and works beside the PyPI package `dataset`.

The five source folders (collect/ retarget/ dataset/ policy/ viewer/) are mapped onto `dp3_toolkit.<folder>` by
pyproject.toml; these tests build the real wheel from the working tree and install it (not editable) into a fresh
virtual environment that already holds PyPI's `dataset` 2.0.0, whose import name our `dataset` folder would shadow
if it were installed as a top-level package.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import urllib.request
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("collect", "retarget", "dataset", "policy", "viewer")
WHEELHOUSE = ROOT / ".wheelhouse"  # PyPI's `dataset` and its dependencies, downloaded by .ci/setup.sh --test
COMMANDS = ("dp3-collect", "dp3-train", "dp3-eval", "dp3-view", "dp3-dataset", "dp3-retarget", "dp3-calibrate",
            "dp3-deploy")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The project's wheel, built from a copy of the working tree (the build leaves nothing in the checkout)."""
    src = tmp_path_factory.mktemp("src")
    for name in PACKAGES:
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    dist = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "--disable-pip-version-check", "-q", "-w", str(dist), str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    (whl,) = dist.glob("dp3_toolkit-*.whl")
    return whl


def test_wheel_has_one_top_level_name_and_every_module(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"dp3_toolkit"}, f"the wheel installs top-level names {sorted(top)}"
    # Every source module is in the wheel under its namespaced path (the package list in pyproject.toml is
    # explicit, so a new sub-package that is not added to it would be missing here).
    want = {f"dp3_toolkit/{p.relative_to(ROOT).as_posix()}" for name in PACKAGES
            for p in (ROOT / name).rglob("*.py") if "__pycache__" not in p.parts}
    assert want - set(names) == set()
    entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    scripts = dict(re.findall(r"^(dp3-\w+) = (\S+)$", zipfile.ZipFile(wheel).read(entry).decode(), re.M))
    assert sorted(scripts) == sorted(COMMANDS)
    assert all(target.startswith("dp3_toolkit.") for target in scripts.values()), scripts


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh virtual environment with PyPI's `dataset`, then our wheel installed with `pip install` (not
    editable). The heavy third-party dependencies (torch, mujoco, ...) are reused from the test environment by a
    .pth line appended after the new environment's own site-packages, which does not run that environment's
    editable-install hook: `dp3_toolkit` can only come from the wheel."""
    if not WHEELHOUSE.is_dir():
        pytest.skip(f"{WHEELHOUSE} is missing: run `bash .ci/setup.sh --test` (it downloads PyPI's dataset)")
    env = tmp_path_factory.mktemp("venv") / "env"
    subprocess.run([sys.executable, "-m", "venv", str(env)], check=True)
    py = env / "bin" / "python"
    pip = [str(py), "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    r = subprocess.run([*pip, "--no-index", "--find-links", str(WHEELHOUSE), "-r",
                        str(ROOT / ".ci" / "requirements-wheel.lock")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    site = subprocess.check_output([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                   text=True).strip()
    deps = subprocess.check_output([sys.executable, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                   text=True).strip()
    Path(site, "zz_dp3_test_deps.pth").write_text(deps + "\n")
    r = subprocess.run([*pip, "--no-deps", str(wheel)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return env


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    return env


def test_both_dataset_packages_import_side_by_side(venv, tmp_path):
    code = (
        "import dataset, dp3_toolkit.dataset.store as s, dp3_toolkit.policy.deploy, dp3_toolkit.viewer.app, "
        "dp3_toolkit.retarget, dp3_toolkit.collect, sys\n"
        "db = dataset.connect('sqlite:///:memory:'); db['t'].insert({'a': 1}); assert db['t'].count() == 1\n"
        "assert 'site-packages' in dataset.__file__ and 'site-packages' in s.__file__, (dataset.__file__, s.__file__)\n"
        "ours = sorted(m for m in sys.modules if m.split('.')[0] in ('collect', 'retarget', 'policy', 'viewer'))\n"
        "assert not ours, ours\n"
        "print(dataset.__file__); print(s.__file__)\n"
    )
    r = subprocess.run([str(venv / "bin" / "python"), "-c", code], capture_output=True, text=True, cwd=tmp_path,
                       env=_clean_env())
    assert r.returncode == 0, r.stdout + r.stderr
    pypi_dataset, ours = r.stdout.split()
    assert str(venv) in pypi_dataset and pypi_dataset.endswith("dataset/__init__.py")
    assert str(venv) in ours and ours.endswith("dp3_toolkit/dataset/store.py")


@pytest.mark.parametrize("command", COMMANDS)
def test_console_script_help(venv, tmp_path, command):
    r = subprocess.run([str(venv / "bin" / command), "--help"], capture_output=True, text=True, cwd=tmp_path,
                       env=_clean_env())
    assert r.returncode == 0 and "usage" in r.stdout.lower(), r.stdout + r.stderr


@pytest.mark.slow  # the whole main job from a fresh wheel install (~1.5 min): .ci/run's slow half
def test_main_job_runs_from_the_wheel(venv, tmp_path):
    """The README's main job (.ci/demo.sh), miniaturised, with the wheel's commands: record → validate → train with
    in-training rollouts → evaluate → viewer serving its page."""
    env = {**_clean_env(), "DP3_BIN": str(venv / "bin"), "DP3_DEMO_DIR": str(tmp_path / "demo"),
           "DP3_DEMO_STEPS": "2", "DP3_DEMO_EPISODES": "2", "DP3_DEMO_EVAL": "2", "DP3_DEMO_TRAIN_EVAL": "2", "DP3_VIEW_PORT": str(_free_port())}
    proc = subprocess.Popen(["bash", str(ROOT / ".ci" / "demo.sh")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, start_new_session=True)
    lines: list[str] = []
    try:
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"at (http://\S+)", line)
            if m:
                page = urllib.request.urlopen(m.group(1), timeout=30).read()
                assert b"<html" in page.lower()
                break
        else:
            pytest.fail("the main job ended before the viewer served:\n" + "".join(lines))
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    out = "".join(lines)
    assert "trained 2 steps" in out and "success rate" in out and re.search(r"lift \(gripper\): \d/2 successful", out), out
    assert (tmp_path / "demo" / "eval.json").is_file()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]

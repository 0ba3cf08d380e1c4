"""Every ``dp3-dataset`` verb, including its refusals: clear message, non-zero exit, the store unchanged."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import META, episode

from dp3_toolkit.dataset.cli import main
from dp3_toolkit.dataset.store import DatasetWriter, open_dataset

BIN = Path(sys.executable).parent


@pytest.fixture
def store(tmp_path):
    path = tmp_path / "d.zarr"
    w = DatasetWriter.create(path, META)
    for s in range(4):
        w.add_episode(episode(s, 10 + s), seed=s, success=s != 2, source="scripted")
    return path


def _snapshot(path):
    ds = open_dataset(path)
    return ds.n_episodes, {k: v.copy() for k, v in ds.load().items()}


def _same(path, snap):
    n, arrays = _snapshot(path)
    assert n == snap[0]
    for k in arrays:
        np.testing.assert_array_equal(arrays[k], snap[1][k])


def test_info(store, capsys):
    assert main(["info", str(store)]) == 0
    out = capsys.readouterr().out
    assert "episodes: 4" in out and "success rate: 75.0 %" in out and "point_cloud" in out
    assert main(["info", str(store), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["episodes"] == 4 and d["arrays"]["depth"]["shape"] == [46, 12, 16]


def test_validate_accepts_a_good_store_and_reports_problems(store, tmp_path, capsys):
    assert main(["validate", str(store)]) == 0
    assert "valid (4 episodes" in capsys.readouterr().out
    bad = tmp_path / "bad.zarr"
    shutil.copytree(store, bad)
    import zarr

    root = zarr.open_group(str(bad), mode="r+")
    root.attrs["num_points"] = 999
    root["data"]["depth"][3, 0, 0] = np.nan
    assert main(["validate", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "num_points=999" in err and "data/depth has NaN/inf at frame 3" in err
    assert main(["validate", str(tmp_path / "nothing.zarr")]) == 1


def test_stats(store, capsys):
    assert main(["stats", str(store), "--keys", "state", "point_cloud"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert len(s["state"]["mean"]) == 7 and s["point_cloud"]["padding_fraction"] == 0.0


def test_delete_dry_run_then_yes_keeps_a_backup(store, capsys):
    snap = _snapshot(store)
    assert main(["delete", str(store), "1", "2"]) == 0
    assert "dry run" in capsys.readouterr().out
    _same(store, snap)
    assert main(["delete", str(store), "1", "2", "--yes"]) == 0
    out = capsys.readouterr().out
    ds = open_dataset(store)
    assert ds.n_episodes == 2 and [e.seed for e in ds.episodes()] == [0, 3]
    np.testing.assert_array_equal(ds.episode(1)["state"], episode(3, 13)["state"])
    backups = list(store.parent.glob("d.zarr.bak-*"))
    assert len(backups) == 1 and str(backups[0]) in out
    _same(backups[0], snap)


def test_a_killed_delete_leaves_nothing_behind_for_the_next_verb(tmp_path):
    """kill -9 of `dp3-dataset delete` while it builds the replacement: the dataset is intact, and the next verb on
    it removes the half-built DATASET.tmp-* (saying so); a kill between the two renames of the swap is undone."""
    import os
    import signal
    import time

    path = tmp_path / "big.zarr"
    w = DatasetWriter.create(path, META)
    for s in range(60):
        w.add_episode(episode(s, 40), seed=s)
    snap = _snapshot(path)
    proc = subprocess.Popen([str(BIN / "dp3-dataset"), "delete", str(path), "0", "--yes"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not list(tmp_path.glob("big.zarr.tmp-*/data")):
        time.sleep(0.01)
    time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list(tmp_path.glob("big.zarr.tmp-*")), "the kill came too late to test anything"
    _same(path, snap)
    r = subprocess.run([str(BIN / "dp3-dataset"), "info", str(path)], capture_output=True, text=True)
    assert r.returncode == 0 and "removed big.zarr.tmp-" in r.stderr and "interrupted rewrite" in r.stderr
    assert not list(tmp_path.glob("big.zarr.tmp-*"))
    _same(path, snap)
    # between the renames: the dataset is at its backup name and the new copy is still the tmp folder
    dead = subprocess.run(["true"]).returncode or proc.pid  # a process id that no longer runs
    bak, tmp = tmp_path / f"big.zarr.bak-20260101-000000-{dead}", tmp_path / f"big.zarr.tmp-20260101-000000-{dead}"
    os.replace(path, bak)
    shutil.copytree(bak, tmp)
    r = subprocess.run([str(BIN / "dp3-dataset"), "validate", str(path)], capture_output=True, text=True)
    assert r.returncode == 0 and f"restored {path} from {bak.name}" in r.stderr, r.stderr
    assert not tmp.exists() and not bak.exists()
    _same(path, snap)


def test_delete_refuses_bad_indices_and_changes_nothing(store, capsys):
    snap = _snapshot(store)
    assert main(["delete", str(store), "1", "7", "--yes"]) == 1
    assert "episodes [7] do not exist (valid: 0-3); nothing was deleted" in capsys.readouterr().err
    _same(store, snap)
    assert main(["delete", str(store), "-1", "--yes"]) == 1
    _same(store, snap)


def test_merge_and_its_refusals(store, tmp_path, capsys):
    out = tmp_path / "m.zarr"
    assert main(["merge", str(store), str(store), "-o", str(out)]) == 0
    assert open_dataset(out).n_episodes == 8
    assert main(["merge", str(store), str(store), "-o", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err
    other = tmp_path / "other.zarr"
    DatasetWriter.create(other, {**META, "robot": "allegro"}).add_episode(episode(0))
    assert main(["merge", str(store), str(other), "-o", str(tmp_path / "x.zarr")]) == 1
    assert "robot is 'gripper' but the new data's is 'allegro'" in capsys.readouterr().err
    assert not (tmp_path / "x.zarr").exists()


def test_reprocess_regenerates_clouds_from_depth(store, tmp_path):
    out = tmp_path / "r.zarr"
    assert main(["reprocess", str(store), "-o", str(out), "--num-points", "32", "--crop", "-5", "-5", "0.5",
                 "5", "5", "5"]) == 0
    ds = open_dataset(out)
    pc = ds.load(["point_cloud"])["point_cloud"]
    assert pc.shape == (46, 32, 3) and ds.attrs["num_points"] == 32
    real = pc[np.abs(pc).sum(-1) > 0]
    assert (real[:, 2] >= 0.5).all()  # identity extrinsics: z is the depth, cropped at 0.5 m
    assert main(["reprocess", str(store), "-o", str(tmp_path / "rgb.zarr"), "--rgb"]) == 0
    assert open_dataset(tmp_path / "rgb.zarr").data["point_cloud"].shape[-1] == 6
    assert main(["reprocess", str(store), "-o", str(out)]) == 1  # exists


def test_export_import_mcap_and_export_ply(store, tmp_path, capsys):
    mcap = tmp_path / "d.mcap"
    assert main(["export-mcap", str(store), "-o", str(mcap)]) == 0
    back = tmp_path / "back.zarr"
    assert main(["import-mcap", str(mcap), "-o", str(back)]) == 0
    assert open_dataset(back).n_episodes == 4
    assert main(["import-mcap", str(mcap), "-o", str(back)]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["import-mcap", str(tmp_path / "none.mcap"), "-o", str(tmp_path / "n.zarr")]) == 1
    assert main(["export-ply", str(store), "-o", str(tmp_path / "ply"), "--episodes", "1"]) == 0
    files = sorted((tmp_path / "ply").glob("*.ply"))
    assert len(files) == 11
    import open3d as o3d

    assert len(o3d.io.read_point_cloud(str(files[0])).points) == 64
    assert main(["export-ply", str(store), "-o", str(tmp_path / "pcd"), "--episodes", "0", "--format", "pcd"]) == 0
    assert len(list((tmp_path / "pcd").glob("*.pcd"))) == 10
    assert main(["export-ply", str(store), "-o", str(tmp_path / "x"), "--episodes", "9"]) == 1


def test_console_script_exit_codes(store, tmp_path):
    ok = subprocess.run([str(BIN / "dp3-dataset"), "validate", str(store)], capture_output=True, text=True)
    assert ok.returncode == 0 and "valid" in ok.stdout
    bad = subprocess.run([str(BIN / "dp3-dataset"), "info", str(tmp_path / "nope")], capture_output=True, text=True)
    assert bad.returncode == 1 and "no such file or directory" in bad.stderr
    assert bad.stderr.count("\n") == 1  # one clear line, no traceback

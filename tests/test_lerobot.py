"""dataset/lerobot.py: LeRobotDataset v3.0 export opened by LeRobot's own loader (lerobot-dataset 0.4.4 in its own
environment), import of our export and of a dataset written by LeRobot's own writer, and the round trip. The tests
that run LeRobot's own code (in .venv-lerobot) are marked slow: `.ci/run` runs them after the suite."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dp3_toolkit.dataset.cli import main
from dp3_toolkit.dataset.errors import InvalidEpisodeError
from dp3_toolkit.dataset.pointcloud import CropBox, PointCloudConfig, PointCloudProcessor, backproject
from dp3_toolkit.dataset.store import DatasetWriter, open_dataset

ROOT = Path(__file__).resolve().parents[1]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"
HELPER = Path(__file__).with_name("lerobot_env.py")
INSTRUCTIONS = ("pick up the cube", "lift the cube above the table")


def _lerobot(*args: str) -> None:
    if not LEROBOT_PY.exists():
        pytest.skip(".venv-lerobot is missing: bash .ci/setup.sh --test makes it")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(Path(args[-1]).parent / "hf")}
    r = subprocess.run([str(LEROBOT_PY), str(HELPER), *args], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]


def _collect(out: Path, instruction: str, seed: int) -> None:
    r = subprocess.run([str(Path(sys.executable).parent / "dp3-collect"), "--source", "scripted", "--episodes", "1",
                        "--seed", str(seed), "--out", str(out), "--no-mcap", "--num-points", "128", "--rgb",
                        "--camera", "sim", "--camera", "sim:side", "--instruction", instruction],
                       capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """Two recorded lift episodes, two cameras with RGB, one instruction each; the second marked failed."""
    tmp = tmp_path_factory.mktemp("lerobot")
    raw = tmp / "raw.zarr"
    for i, text in enumerate(INSTRUCTIONS):
        _collect(raw, text, seed=i)
    ds = open_dataset(raw)
    out = tmp / "lift.zarr"
    w = DatasetWriter.create(out, ds.attrs)
    for e in ds.episodes():
        w.add_episode(ds.episode(e.index), seed=e.seed, success=e.index == 0, source=e.source,
                      start_time=e.start_time, duration=e.duration, instruction=e.instruction)
    return out


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


def test_collect_stores_the_instruction_per_episode(store, capsys):
    assert [e.instruction for e in open_dataset(store).episodes()] == list(INSTRUCTIONS)
    assert main(["info", str(store)]) == 0
    assert f'instructions: "{INSTRUCTIONS[0]}" (1); "{INSTRUCTIONS[1]}" (1)' in capsys.readouterr().out


@pytest.mark.slow
def test_export_opens_in_lerobot_with_every_value(store, tmp_path):
    out = tmp_path / "lift_lerobot"
    assert main(["export-lerobot", str(store), str(out)]) == 0
    _lerobot("load", str(out), str(tmp_path / "loaded.npz"))
    got = np.load(tmp_path / "loaded.npz")
    meta = json.loads(str(got["meta"]))
    ds = open_dataset(store)
    data = ds.load()
    assert meta["fps"] == 10 and meta["robot_type"] == "gripper" and meta["num_episodes"] == 2
    exact = {"observation.state": "state", "action": "action", "observation.point_cloud": "point_cloud",
             "observation.depth.front": "depth", "observation.depth.side": "depth_side",
             "dp3.joint_pos": "joint_pos", "dp3.joint_vel": "joint_vel"}
    for feature, key in exact.items():
        assert got[feature].dtype == data[key].dtype, feature
        np.testing.assert_array_equal(got[feature], data[key], err_msg=feature)
    np.testing.assert_array_equal(got["hf.dp3.timestamp"], data["timestamp"])  # float64, exactly
    for cam, key in (("front", "img"), ("side", "img_side")):
        rgb = np.round(got[f"observation.images.{cam}"].transpose(0, 2, 3, 1) * 255.0)
        assert rgb.shape == data[key].shape
        err = np.abs(rgb - data[key].astype(np.float64))
        assert err.mean() < 4.0 and _psnr(rgb, data[key]) > 28.0, (cam, err.mean(), _psnr(rgb, data[key]))
    ends = ds.episode_ends
    assert meta["tasks"] == [INSTRUCTIONS[0]] * int(ends[0]) + [INSTRUCTIONS[1]] * int(ends[1] - ends[0])
    assert [e["success"] for e in meta["episodes"]] == [True, False]
    assert [e["tasks"] for e in meta["episodes"]] == [[t] for t in INSTRUCTIONS]
    f = meta["features"]
    cams = ds.attrs["cameras"]
    assert f["observation.depth.side"]["info"]["unit"] == "m" and f["observation.depth.side"]["dtype"] == "float32"
    assert f["observation.depth.side"]["info"]["intrinsics"] == cams[1]["intrinsics"]
    assert f["observation.depth.side"]["info"]["extrinsics"] == cams[1]["extrinsics"]
    assert f["observation.images.front"]["info"]["camera"]["intrinsics"] == cams[0]["intrinsics"]
    assert f["observation.point_cloud"]["shape"] == [128, 3] and f["observation.point_cloud"]["info"]["unit"] == "m"
    assert {"observation.state", "action", "observation.point_cloud"} <= set(meta["stats_keys"])
    assert meta["camera_keys"] == ["observation.images.front", "observation.images.side"]


def test_round_trip_gives_the_same_arrays(store, tmp_path):
    out = tmp_path / "x_lerobot"
    assert main(["export-lerobot", str(store), str(out)]) == 0
    back = tmp_path / "back.zarr"
    assert main(["import-lerobot", str(out), str(back)]) == 0
    a, b = open_dataset(store), open_dataset(back)
    assert sorted(a.keys) == sorted(b.keys)
    for k in a.keys:
        x, y = a.data[k][:], b.data[k][:]
        assert x.dtype == y.dtype and x.shape == y.shape, k
        if k.startswith("img"):
            assert _psnr(x, y) > 28.0, k
        else:  # the clouds are recomputed from the depth of both cameras: the same points, bit for bit
            np.testing.assert_array_equal(x, y, err_msg=k)
    assert a.episodes() == b.episodes()
    assert {k: v for k, v in b.attrs.items() if k != "imported_from"} == a.attrs
    assert main(["validate", str(back)]) == 0


def test_reprocess_fuses_every_recorded_camera(store, tmp_path):
    """`dp3-dataset reprocess` with the recording's own settings gives back the stored two-camera clouds exactly."""
    out = tmp_path / "re.zarr"
    assert main(["reprocess", str(store), "-o", str(out)]) == 0
    np.testing.assert_array_equal(open_dataset(out).data["point_cloud"][:], open_dataset(store).data["point_cloud"][:])
    assert open_dataset(out).attrs["cameras"] == open_dataset(store).attrs["cameras"]


def _native(store: Path, tmp_path: Path, rgb_only: bool = False) -> Path:
    """A dataset written by LeRobot's own writer: uint16 millimetre depth, an RGB video, no camera model."""
    ds = open_dataset(store)
    d = ds.load(["state", "action", "depth", "img"])
    ends = ds.episode_ends
    if rgb_only:  # one short episode is enough to be refused
        d, ends = {k: v[:10] for k, v in d.items()}, np.array([10])
    npz = tmp_path / ("native_rgb.npz" if rgb_only else "native.npz")
    extra = {"rgb_only": np.array(1)} if rgb_only else {}
    np.savez(npz, state=d["state"], action=d["action"], rgb=d["img"], fps=np.array(10),
             depth=np.round(d["depth"] * 1000).astype(np.uint16), episode_ends=ends,
             tasks=np.array(INSTRUCTIONS), **extra)
    root = tmp_path / ("native_rgb" if rgb_only else "native")
    _lerobot("write", str(npz), str(root))
    return root


@pytest.mark.slow
def test_import_of_a_dataset_written_by_lerobot(store, tmp_path):
    src = _native(store, tmp_path)
    ds = open_dataset(store)
    cam = ds.attrs["cameras"][0]
    K = np.asarray(cam["intrinsics"])
    (tmp_path / "pose.json").write_text(json.dumps({"T_base_camera": cam["extrinsics"]}))
    lo, hi = ds.attrs["crop_box"]
    out = tmp_path / "imported.zarr"
    assert main(["import-lerobot", str(src), str(out), "--depth-scale", "0.001", "--intrinsics",
                 *map(str, (K[0, 0], K[1, 1], K[0, 2], K[1, 2])), "--extrinsics", str(tmp_path / "pose.json"),
                 "--crop", *map(str, [*lo, *hi]), "--num-points", "128"]) == 0
    got = open_dataset(out)
    assert got.n_episodes == 2 and got.attrs["robot"] == "so101" and got.attrs["control_hz"] == 10.0
    assert [(c["name"], c["depth_key"]) for c in got.attrs["cameras"]] == [("wrist", "depth")]  # as recording writes
    assert [e.instruction for e in got.episodes()] == list(INSTRUCTIONS)
    src_d = ds.load(["state", "action", "depth", "img", "point_cloud"])
    np.testing.assert_array_equal(got.data["state"][:], src_d["state"])
    np.testing.assert_array_equal(got.data["action"][:], src_d["action"])
    depth = got.data["depth"][:]
    np.testing.assert_array_equal(depth, np.round(src_d["depth"] * 1000).astype(np.uint16).astype(np.float32)
                                  * np.float32(0.001))
    assert _psnr(got.data["img"][:], src_d["img"]) > 28.0
    proc = PointCloudProcessor(PointCloudConfig(num_points=128, crop=CropBox(tuple(lo), tuple(hi))))
    for t in (0, len(depth) // 2, len(depth) - 1):
        p, valid = backproject(depth[t], K, np.asarray(cam["extrinsics"]))
        np.testing.assert_array_equal(got.data["point_cloud"][t], proc(p[valid]))
        # and millimetre depth lands on the recorded surface: every point within 1 mm of the float depth's points
        ref, ok = backproject(src_d["depth"][t], K, np.asarray(cam["extrinsics"]))
        ref = ref[ok][proc.config.crop.mask(ref[ok])]
        pts = got.data["point_cloud"][t]
        pts = pts[np.any(pts != 0, axis=1)]  # less of the scene than 128 points is zero-padded, as DP3 does
        assert len(pts) > 32
        dist = np.linalg.norm(pts[:, None] - ref[None], axis=-1).min(1)
        assert dist.max() < 0.001, dist.max()


def test_bad_inputs_are_refused_and_change_nothing(store, tmp_path, capsys):
    out = tmp_path / "never.zarr"
    exists = tmp_path / "exists"
    exists.mkdir()
    (exists / "keep.txt").write_text("mine")
    assert main(["export-lerobot", str(store), str(exists)]) == 1
    assert "already exists" in capsys.readouterr().err and (exists / "keep.txt").read_text() == "mine"
    old = tmp_path / "old"
    (old / "meta").mkdir(parents=True)
    (old / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "features": {}}))
    assert main(["import-lerobot", str(old), str(out)]) == 1
    assert "convert_dataset_v21_to_v30" in capsys.readouterr().err and not out.exists()
    assert main(["import-lerobot", str(tmp_path / "nowhere"), str(out)]) == 1
    assert "not a LeRobotDataset v3.0 folder" in capsys.readouterr().err and not out.exists()


@pytest.mark.slow
def test_rgb_only_and_a_missing_camera_model_are_refused(store, tmp_path, capsys):
    src = _native(store, tmp_path, rgb_only=True)
    out = tmp_path / "never.zarr"
    assert main(["import-lerobot", str(src), str(out)]) == 1
    err = capsys.readouterr().err
    assert "no depth feature" in err and "DP3 learns from point clouds" in err and "observation.images.wrist" in err
    assert not out.exists()
    native = _native(store, tmp_path)
    assert main(["import-lerobot", str(native), str(out), "--depth-scale", "0.001"]) == 1
    assert "--intrinsics FX FY CX CY" in capsys.readouterr().err and not out.exists()
    assert main(["import-lerobot", str(native), str(out), "--intrinsics", "70", "70", "42", "42"]) == 1  # no unit
    assert "--depth-scale" in capsys.readouterr().err and not out.exists()


def test_instruction_appends_to_a_store_without_the_field(tmp_path):
    """Stores older than the instruction field gain it on the next append; their episodes read ''."""
    import shutil

    path = tmp_path / "old.zarr"
    frames = {"state": np.zeros((3, 2), np.float32), "action": np.zeros((3, 2), np.float32)}
    DatasetWriter.create(path, {"task": "t", "control_hz": 10.0}).add_episode(frames)
    shutil.rmtree(path / "meta" / "instruction")
    assert open_dataset(path).episode_info(0).instruction == ""
    DatasetWriter.append(path).add_episode(frames, instruction="stack the cups")
    assert [e.instruction for e in open_dataset(path).episodes()] == ["", "stack the cups"]
    with pytest.raises(InvalidEpisodeError, match="at most 256"):
        DatasetWriter.append(path).add_episode(frames, instruction="x" * 300)

"""The zarr episode store: round trips, refusals, crash safety, concurrent readers, official layouts, fsspec."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr
from helpers import META, OFFICIAL_LOADER, ZARR2, episode

from dp3_toolkit.dataset.errors import CorruptDatasetError, IncompatibleDatasetError, InvalidEpisodeError, NotADatasetError
from dp3_toolkit.dataset.store import DatasetWriter, open_dataset
from dp3_toolkit.dataset.tools import validate
from dp3_toolkit.dataset.windows import SequenceWindows, window_index

ROOT = Path(__file__).resolve().parents[1]


def _write(path, n=3, **kw):
    w = DatasetWriter.create(path, META, **kw)
    for s in range(n):
        w.add_episode(episode(s, 10 + s), seed=100 + s, success=bool(s % 2 == 0), source="scripted",
                      start_time=1000.0 + s)
    return w


def test_round_trip_of_every_key_and_metadata(tmp_path):
    path = tmp_path / "d.zarr"
    _write(path)
    ds = open_dataset(path)
    assert ds.n_episodes == 3 and ds.n_frames == 10 + 11 + 12
    assert ds.keys == sorted(episode(0))
    for s in range(3):
        got = ds.episode(s)
        want = episode(s, 10 + s)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k])
            assert got[k].dtype == want[k].dtype
        info = ds.episode_info(s)
        assert (info.seed, info.success, info.source, info.start_time) == (100 + s, s % 2 == 0, "scripted", 1000 + s)
        assert info.duration == pytest.approx((10 + s) / 10.0)
    for k, v in META.items():
        assert ds.attrs[k] == v
    assert ds.attrs["schema_version"] == 1
    assert {"zarr", "numpy", "numcodecs"} <= set(ds.attrs["software"])
    frame = ds.frame(1, 3)
    np.testing.assert_array_equal(frame["depth"], episode(1, 11)["depth"][3])
    # zarr format 2 with DP3's codec
    assert ds.root.metadata.zarr_format == 2
    comp = ds.data["point_cloud"].compressors[0]
    assert (comp.cname, comp.clevel, comp.shuffle) == ("zstd", 3, numcodecs.Blosc.SHUFFLE)
    with pytest.raises(IndexError, match="episode 5 does not exist"):
        ds.episode(5)


def test_zarr_format_3_option(tmp_path):
    path = tmp_path / "v3.zarr"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. zarr's "no Zarr V3 specification" for fixed-length strings
        w = _write(path, zarr_format=3)
        w.add_episode(episode(3, 9), source="keyboard", instruction="lift the red cube " * 10)
        ds = open_dataset(path)
        infos = ds.episodes()
    assert ds.root.metadata.zarr_format == 3 and ds.n_episodes == 4
    np.testing.assert_array_equal(ds.episode(2)["action"], episode(2, 12)["action"])
    assert [i.source for i in infos] == ["scripted"] * 3 + ["keyboard"]
    assert infos[3].instruction == "lift the red cube " * 10 and infos[0].instruction == ""
    # the string fields use v3's registered `string` data type, which other v3 readers know
    for name in ("source", "instruction"):
        assert ds.root["meta"][name].metadata.to_dict()["data_type"] == "string"


def test_create_refuses_existing_and_append_checks_compatibility(tmp_path):
    path = tmp_path / "d.zarr"
    _write(path, n=1)
    with pytest.raises(IncompatibleDatasetError, match="already exists"):
        DatasetWriter.create(path, META)
    with pytest.raises(IncompatibleDatasetError, match="its robot is 'gripper' but the new data's is 'allegro'"):
        DatasetWriter.append(path, {**META, "robot": "allegro"})
    with pytest.raises(IncompatibleDatasetError, match="its task is 'lift'"):
        DatasetWriter.append(path, {**META, "task": "pour"})
    w = DatasetWriter.append(path, META)
    bad = episode(5)
    bad["point_cloud"] = bad["point_cloud"][:, :32]
    with pytest.raises(IncompatibleDatasetError, match="data/point_cloud frames are"):
        w.add_episode(bad)
    missing = episode(5)
    del missing["img"]
    with pytest.raises(IncompatibleDatasetError, match="missing: \\['img'\\]"):
        w.add_episode(missing)
    assert open_dataset(path).n_episodes == 1


def test_invalid_episodes_are_refused_and_the_store_is_unchanged(tmp_path):
    path = tmp_path / "d.zarr"
    w = _write(path, n=2)
    before = open_dataset(path).load()
    nan = episode(7)
    nan["depth"][4, 2, 2] = np.nan
    with pytest.raises(InvalidEpisodeError, match="data/depth has NaN or inf \\(first at frame 4\\)"):
        w.add_episode(nan)
    short = episode(7)
    short["action"] = short["action"][:-1]
    with pytest.raises(InvalidEpisodeError, match="mismatched lengths"):
        w.add_episode(short)
    after = open_dataset(path)
    assert after.n_episodes == 2 and not after.has_partial
    for k, v in after.load().items():
        np.testing.assert_array_equal(v, before[k])


_WRITER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from helpers import META, OFFICIAL_LOADER, ZARR2, episode
    from dp3_toolkit.dataset.store import DatasetWriter
    w = DatasetWriter.open_or_create({path!r}, dict(META, num_points=4096))
    print("ready", flush=True)
    s = w.n_episodes
    while s < {limit}:
        w.add_episode(episode(s, 40, points=4096), seed=s)
        print("committed", s, flush=True)
        s += 1
    """
)


def _spawn_writer(path, limit=10**6):
    code = _WRITER.format(tests=str(ROOT / "tests"), path=str(path), limit=limit)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)


def _check_episodes(ds):
    for i in range(ds.n_episodes):
        got = ds.episode(i, ["state", "point_cloud"])
        want = episode(i, 40, points=4096)
        np.testing.assert_array_equal(got["state"], want["state"])
        np.testing.assert_array_equal(got["point_cloud"], want["point_cloud"])


def test_kill_9_during_append_keeps_every_committed_episode(tmp_path):
    path = tmp_path / "crash.zarr"
    for trial, delay in enumerate((0.35, 0.8)):
        proc = _spawn_writer(path)
        assert proc.stdout.readline().startswith("ready")
        proc.stdout.readline()  # at least one episode committed in this run
        time.sleep(delay)  # then die mid-episode
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        ds = open_dataset(path)
        assert ds.n_episodes >= 1 + trial
        _check_episodes(ds)
        assert all("cannot be decoded" not in p and "NaN" not in p for p in validate(path))
    # the next run resumes: appends after the committed episodes, overwriting the partial tail
    n = open_dataset(path).n_episodes
    proc = _spawn_writer(path, limit=n + 2)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    ds = open_dataset(path)
    assert ds.n_episodes == n + 2 and not ds.has_partial
    _check_episodes(ds)
    assert validate(path) == []


def test_concurrent_reader_never_sees_half_an_episode(tmp_path):
    path = tmp_path / "live.zarr"
    DatasetWriter.create(path, {**META, "num_points": 4096})
    proc = _spawn_writer(path, limit=12)
    assert proc.stdout.readline().startswith("ready")
    seen = set()
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        ds = open_dataset(path)
        seen.add(ds.n_episodes)
        _check_episodes(ds)
    proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert len(seen) >= 3  # the reader really overlapped the writer
    _check_episodes(open_dataset(path))


def _official_store(path, dtype="float64", with_img=True):
    """A store written the way DP3's generators write it: zarr 2 layout, no metadata, 100-frame chunks."""
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    rng = np.random.default_rng(0)
    comp = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=1)
    arrays = {
        "point_cloud": rng.uniform(0, 1, (50, 1024, 6)).astype(dtype),
        "depth": rng.uniform(0, 1, (50, 84, 84)).astype(dtype),
        "state": rng.normal(size=(50, 22)).astype(np.float32),
        "action": rng.normal(size=(50, 22)).astype(np.float32),
    }
    if with_img:
        arrays["img"] = rng.integers(0, 255, (50, 84, 84, 3), dtype=np.uint8)
    for k, v in arrays.items():
        a = data.create_array(k, shape=v.shape, chunks=(100, *v.shape[1:]), dtype=v.dtype, compressors=comp)
        a[:] = v
    ends = meta.create_array("episode_ends", shape=(2,), chunks=(100,), dtype="int64", compressors=None)
    ends[:] = [20, 50]
    return arrays


def test_reads_official_layout_with_sensible_defaults(tmp_path):
    path = tmp_path / "realdex_drill.zarr"
    arrays = _official_store(path)
    ds = open_dataset(path)
    assert ds.n_episodes == 2 and list(ds.episode_lengths) == [20, 30]
    assert ds.attrs["source_format"] == "dp3-official"
    assert ds.attrs["num_points"] == 1024 and ds.attrs["point_channels"] == 6
    assert ds.attrs["state_names"][0] == "state_0" and len(ds.attrs["action_names"]) == 22
    np.testing.assert_array_equal(ds.episode(1)["point_cloud"], arrays["point_cloud"][20:])
    assert ds.episode_info(0).seed == -1
    windows = SequenceWindows(ds, ["point_cloud", "state", "action"], horizon=4, pad_before=1, pad_after=2)
    assert len(windows) == (20 - 4 + 3 + 1) + (30 - 4 + 3 + 1)
    assert validate(path) == []


@pytest.mark.skipif(not ZARR2.exists(), reason=".venv-zarr2 (zarr 2.12 + numcodecs 0.11) is made by .ci/setup.sh --test")
def test_official_loader_reading_under_zarr2_reads_our_dataset(tmp_path):
    """zarr 2.12 and our reading of the official ReplayBuffer loader (`OFFICIAL_LOADER`) read our store."""
    import json

    path = tmp_path / "ours.zarr"
    _write(path)
    keys = ["state", "action", "point_cloud", "img"]
    out = subprocess.run([str(ZARR2), "-c", OFFICIAL_LOADER, str(path), ",".join(keys)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["zarr"].startswith("2.") and got["n_episodes"] == 3 and got["lengths"] == [10, 11, 12]
    ours = open_dataset(path).load(keys)
    for k in keys:
        assert got["sums"][k] == pytest.approx(float(np.asarray(ours[k], np.float64).sum()), rel=1e-9)
    assert {"episode_ends", "seed", "success", "source"} <= set(got["meta"])


def test_fsspec_urls(tmp_path):
    url = "file://" + str(tmp_path / "remote.zarr")
    w = DatasetWriter.create(url, META)
    w.add_episode(episode(0), seed=1)
    ds = open_dataset(url)
    assert ds.n_episodes == 1
    np.testing.assert_array_equal(ds.episode(0)["depth"], episode(0)["depth"])
    mem = DatasetWriter.create("memory://bucket/data.zarr", META)
    mem.add_episode(episode(3), seed=3)
    assert open_dataset("memory://bucket/data.zarr").episode_info(0).seed == 3
    # an existing remote store is appended to, never recreated
    with pytest.raises(IncompatibleDatasetError, match="already exists"):
        DatasetWriter.create(url, META)
    again = DatasetWriter.open_or_create(url, META)
    again.add_episode(episode(1), seed=2)
    assert [e.seed for e in open_dataset(url).episodes()] == [1, 2]


def test_windows_follow_dp3_sampler_semantics_in_memory_and_lazily(tmp_path):
    path = tmp_path / "w.zarr"
    _write(path)
    ds = open_dataset(path)
    idx = window_index(ds.episode_ends, horizon=4, pad_before=1, pad_after=2)
    assert len(idx) == sum(length - 4 + 1 + 2 + 1 for length in (10, 11, 12))
    mem = SequenceWindows(ds, ["state", "point_cloud"], 4, 1, 2, in_memory=True)
    lazy = SequenceWindows(ds, ["state", "point_cloud"], 4, 1, 2, in_memory=False)
    assert len(mem) == len(lazy) == len(idx)
    for i in range(len(mem)):
        a, b = mem[i], lazy[i]
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    first = mem[0]["state"]  # starts one frame before episode 0: the first frame is repeated
    ep0 = episode(0, 10)["state"]
    np.testing.assert_array_equal(first, np.stack([ep0[0], ep0[0], ep0[1], ep0[2]]))
    last = mem[len(mem) - 1]["state"]  # ends two frames past episode 2: the last frame is repeated
    ep2 = episode(2, 12)["state"]
    np.testing.assert_array_equal(last, np.stack([ep2[-2], ep2[-1], ep2[-1], ep2[-1]]))
    # every window stays inside one episode
    assert all(len(set(mem[i]["state"][:, 0])) == 1 for i in range(len(mem)))
    only = SequenceWindows(ds, ["action"], 4, episodes=[1])
    assert len(only) == 11 - 4 + 1


def test_bad_paths_and_corrupt_chunks(tmp_path):
    with pytest.raises(NotADatasetError, match="no such file or directory"):
        open_dataset(tmp_path / "missing.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(NotADatasetError):
        open_dataset(tmp_path / "plain")
    g = zarr.open_group(str(tmp_path / "nodata.zarr"), mode="w", zarr_format=2)
    g.create_group("data")
    with pytest.raises(NotADatasetError, match="missing meta"):
        open_dataset(tmp_path / "nodata.zarr")
    path = tmp_path / "corrupt.zarr"
    _write(path)
    chunk = path / "data" / "depth" / "0.0.0"
    chunk.write_bytes(b"garbage" * 10)
    with pytest.raises(CorruptDatasetError, match="data/depth frames 0-10 cannot be read"):
        open_dataset(path).episode(0)
    problems = validate(path)
    assert any("data/depth" in p and "corrupt chunk" in p for p in problems)

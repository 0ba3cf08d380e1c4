"""Datasets on object storage, against a real S3 endpoint on localhost (moto's server, started here in its own
process, read through s3fs; both tests marked slow, run by `.ci/run` after the suite): a writer killed in the middle
of an episode leaves the stored dataset valid — the committed episodes intact, the next append overwriting the
partial one; `dp3-collect` records to ``s3://`` (with its MCAP session log) and appends, `dp3-dataset
validate/stats`, `dp3-train`, `dp3-deploy --record` and `dp3-view` work on it."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

BIN = Path(sys.executable).parent
BUCKET = "lab"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on a free local port with one bucket; the AWS variables every tool (and s3fs) reads."""
    boto3 = pytest.importorskip("boto3")
    pytest.importorskip("moto.server")
    port = _free_port()
    # its own process: a server thread in this one would share the interpreter lock with the clients under test
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            assert server.poll() is None and time.monotonic() < deadline, "moto's S3 server did not start"
            time.sleep(0.1)
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    client = boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"])
    client.create_bucket(Bucket=BUCKET)
    try:
        yield {"env": {**os.environ, **env, "MUJOCO_GL": "egl"}, "client": client}
    finally:
        server.terminate()
        server.wait(timeout=30)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _keys(client, prefix: str) -> list[str]:
    pages = client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix)
    return [o["Key"] for page in pages for o in page.get("Contents", [])]


def run(s3, *args, timeout=600):
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=s3["env"],
                          check=False)


@pytest.mark.slow  # every tool against the server: about a minute of S3 round trips; .ci/run runs it after the suite
def test_record_inspect_train_and_view_on_s3(s3, tmp_path, capsys):
    url = f"s3://{BUCKET}/lift.zarr"
    r = run(s3, BIN / "dp3-collect", "--robot", "gripper", "--task", "lift", "--source", "scripted", "--episodes", "1",
            "--num-points", "256", "--out", url)
    assert r.returncode == 0, r.stderr
    assert f"to {url} (1 in total)" in r.stdout
    assert not Path("s3:").exists() and not (tmp_path / "s3:").exists()  # nothing went to a local look-alike folder
    keys = _keys(s3["client"], "lift.")
    assert any(k.endswith(".mcap") for k in keys), keys  # the session log beside the dataset, in the bucket
    assert any(k.startswith("lift.zarr/data/point_cloud/") for k in keys)
    # appending to the stored dataset, as on local disk
    from dp3_toolkit.collect.cli import main as collect_main

    assert collect_main(["--robot", "gripper", "--task", "lift", "--source", "scripted", "--episodes", "1",
                         "--num-points", "256", "--out", url, "--no-mcap"]) == 0
    assert "(2 in total)" in capsys.readouterr().out

    # the dataset verbs and the trainer in this process (their command lines are the same functions)
    from dp3_toolkit.dataset.cli import main as dataset_main
    from dp3_toolkit.dataset.store import open_dataset
    from dp3_toolkit.policy.cli import train_main

    assert dataset_main(["validate", url]) == 0
    assert "valid (2 episodes" in capsys.readouterr().out
    assert dataset_main(["stats", url]) == 0
    assert "action" in capsys.readouterr().out

    ds = open_dataset(url)
    assert ds.n_episodes == 2 and ds.load(["point_cloud"])["point_cloud"].shape[1:] == (256, 3)

    run_dir = tmp_path / "run"
    assert train_main([url, "--out", str(run_dir), "--steps", "2", "--batch-size", "8", "--eval-episodes", "0"]) == 0
    assert (run_dir / "latest.pt").exists()
    assert url in json.dumps(json.loads((run_dir / "config.json").read_text()))  # the run names where it trained
    from dp3_toolkit.policy.deploy_cli import main as deploy_main

    rollouts = f"s3://{BUCKET}/rollouts.zarr"
    deploy = [str(run_dir / "latest.pt"), "--robot", "sim", "--episodes", "1", "--max-steps", "4", "--record", rollouts,
              "--no-browser", "--device", "cpu"]
    assert deploy_main(deploy) == 0
    assert f"in {rollouts}" in capsys.readouterr().out
    assert open_dataset(rollouts).n_frames == 4
    assert deploy_main(deploy) == 1  # a second run does not touch what is stored
    assert "already exists" in capsys.readouterr().err and open_dataset(rollouts).n_frames == 4

    from dp3_toolkit.viewer.cli import serve

    server, viewer, view_url = serve(url, port=_free_port())
    try:
        assert viewer.ds.n_episodes == 2 and viewer.cloud.count > 20  # the first frame's cloud, read from the bucket
        with urllib.request.urlopen(view_url, timeout=30) as resp:
            assert resp.status == 200
    finally:
        viewer.stop()
        server.stop()


WRITER = textwrap.dedent("""
    import sys, numpy as np
    from dp3_toolkit.dataset.store import DatasetWriter
    url, n = sys.argv[1], int(sys.argv[2])
    w = DatasetWriter.open_or_create(url, {"task": "kill", "control_hz": 10.0})
    rng = np.random.default_rng(0)
    for e in range(n):
        T = 60
        w.add_episode({"point_cloud": rng.random((T, 1024, 3), dtype=np.float32),
                       "depth": rng.random((T, 84, 84), dtype=np.float32),
                       "state": np.full((T, 7), e, np.float32), "action": np.full((T, 7), e, np.float32)}, seed=e)
        print("committed", e + 1, flush=True)
""")


@pytest.mark.slow  # a writer process killed against the S3 server (~25 s): .ci/run's slow half
def test_a_writer_killed_mid_episode_leaves_the_stored_dataset_valid(s3, tmp_path):
    from dp3_toolkit.dataset.store import DatasetWriter, open_dataset

    url = f"s3://{BUCKET}/killed.zarr"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    child = subprocess.Popen([sys.executable, str(script), url, "5"], stdout=subprocess.PIPE, text=True,
                             env=s3["env"])
    try:
        assert child.stdout.readline().strip() == "committed 1"
        # the second episode's first chunks are in the bucket: the writer is inside add_episode; kill it there
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if any(k.endswith(("/6.0.0", "/6/0/0")) for k in _keys(s3["client"], "killed.zarr/data/")):
                break
            time.sleep(0.005)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(timeout=30)
    ds = open_dataset(url)
    assert ds.n_episodes == 1, "the kill landed between episodes; the test needs it inside one"
    r = run(s3, BIN / "dp3-dataset", "validate", url)
    assert r.returncode == 0 and "valid (1 episodes, 60 frames)" in r.stdout, r.stdout + r.stderr
    assert "past the last committed episode (an interrupted append" in r.stdout
    np.testing.assert_array_equal(ds.load(["state"])["state"], np.zeros((60, 7), np.float32))
    # the next writer resumes: the partial episode is overwritten, the committed one kept
    w = DatasetWriter.open_or_create(url, {"task": "kill", "control_hz": 10.0})
    T = 30
    w.add_episode({"point_cloud": np.ones((T, 1024, 3), np.float32), "depth": np.ones((T, 84, 84), np.float32),
                   "state": np.full((T, 7), 9, np.float32), "action": np.full((T, 7), 9, np.float32)}, seed=9)
    ds = open_dataset(url)
    assert ds.n_episodes == 2 and ds.n_frames == 90
    state = ds.load(["state"])["state"]
    assert (state[:60] == 0).all() and (state[60:] == 9).all()
    r = run(s3, BIN / "dp3-dataset", "validate", url)
    assert r.returncode == 0 and "valid (2 episodes, 90 frames)" in r.stdout, r.stdout + r.stderr

"""retarget/sources.py: landmark files, the Vision Pro adapter, source strings, MediaPipe on the shared video."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dp3_toolkit.collect.sim.robots.allegro import hand_xml
from dp3_toolkit.retarget import (HandFrame, HandRetargeter, LandmarkFile, Retargeter, SourceError, VisionProSource, evaluate,
                      open_source, save_landmarks)
from dp3_toolkit.retarget.sources import AVP_TO_MEDIAPIPE
from tests.hand_helpers import synthetic_landmarks


@pytest.fixture(scope="module")
def hand() -> HandRetargeter:
    return HandRetargeter(hand_xml())


def test_landmark_file_round_trip_with_lost_frames(tmp_path, hand):
    lm = synthetic_landmarks(hand, hand.q)
    pose = np.eye(4)
    frames = [HandFrame(0.0, lm, pose), HandFrame(0.033, None), HandFrame(0.067, lm + 0.001, pose)]
    path = tmp_path / "hand.npz"
    assert save_landmarks(path, frames) == 3
    back = list(open_source(f"file:{path}"))
    assert [f.tracked for f in back] == [True, False, True]
    np.testing.assert_allclose(back[2].landmarks, lm + 0.001)
    np.testing.assert_allclose(back[0].wrist_pose, pose)
    assert back[1].wrist_pose is None and back[1].t == pytest.approx(0.033)


def test_bad_landmark_files_are_refused(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        LandmarkFile(tmp_path / "missing.npz")
    np.savez(tmp_path / "shape.npz", landmarks=np.zeros((5, 20, 3)))
    with pytest.raises(SourceError, match=r"\(T, 21, 3\)"):
        LandmarkFile(tmp_path / "shape.npz")
    lm = np.zeros((3, 21, 3))
    lm[1, 4] = np.nan
    np.savez(tmp_path / "partial.npz", landmarks=lm)
    with pytest.raises(SourceError, match="frame 1 has NaN"):
        LandmarkFile(tmp_path / "partial.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(SourceError, match="not a readable"):
        LandmarkFile(tmp_path / "junk.npz")


def test_source_strings_are_checked(tmp_path):
    with pytest.raises(SourceError, match="unknown hand source 'kinect:0'"):
        open_source("kinect:0")
    with pytest.raises(SourceError, match="unknown hand source"):
        open_source("hand.npz")
    with pytest.raises(SourceError, match="device number"):
        open_source("webcam:front")
    with pytest.raises(SourceError, match="does not exist"):
        open_source(f"video:{tmp_path / 'none.mp4'}")
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(SourceError, match="cannot open video"):
        open_source(f"video:{bad}")


def _avp_sample(lm: np.ndarray, wrist: np.ndarray) -> dict:
    """An avp_stream-format sample whose joints sit at ``lm`` (MediaPipe order) relative to ``wrist``."""
    fingers = np.tile(np.eye(4), (25, 1, 1))
    inv = np.linalg.inv(wrist)
    for mp_index, avp_index in enumerate(AVP_TO_MEDIAPIPE):
        world = wrist[:3, 3] + lm[mp_index]
        fingers[avp_index, :3, 3] = (inv @ np.append(world, 1.0))[:3]
    for meta in (5, 10, 15, 20):  # metacarpals: between the wrist and the knuckle
        fingers[meta, :3, 3] = 0.5 * fingers[meta + 1, :3, 3]
    return {"right_wrist": wrist[None], "right_fingers": fingers, "head": np.eye(4)[None]}


def test_vision_pro_adapter(hand):
    lm = synthetic_landmarks(hand, hand.q)
    wrist = np.eye(4)
    c, s = np.cos(0.4), np.sin(0.4)
    wrist[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    wrist[:3, 3] = [0.3, -0.1, 1.2]
    samples = [_avp_sample(lm, wrist), {"head": np.eye(4)[None]}, _avp_sample(lm, wrist)]
    frames = list(VisionProSource(samples=samples))
    assert [f.tracked for f in frames] == [True, False, True]
    np.testing.assert_allclose(frames[0].landmarks, lm, atol=1e-12)
    np.testing.assert_allclose(frames[0].wrist_pose, wrist)
    r = Retargeter(hand_xml())
    out = [r.step(f) for f in frames]
    assert out[1].tracked is False
    np.testing.assert_array_equal(out[1].hand_q, out[0].hand_q)
    with pytest.raises(SourceError, match=r"\(25, 4, 4\)"):
        list(VisionProSource(samples=[{"right_wrist": wrist[None], "right_fingers": np.zeros((21, 4, 4))}]))


ROOT = Path(__file__).resolve().parents[1]


def _tracker_python() -> Path | None:
    """An interpreter with the 'hand' extra: this one, or the test set-up's .venv-hand (MediaPipe needs protobuf<5,
    which the main environment's onnx does not accept)."""
    if importlib.util.find_spec("mediapipe") is not None:
        return Path(sys.executable)
    side = ROOT / ".venv-hand" / "bin" / "python"
    return side if side.is_file() else None


def test_mediapipe_on_the_shared_video(shared, tmp_path):
    video = shared / "data" / "human_hand_video.mp4"
    if not video.is_file():
        pytest.skip("the shared hand video is absent")
    python = _tracker_python()
    if python is None:
        pytest.skip("the 'hand' extra (MediaPipe) is not installed here or in .venv-hand")
    out = tmp_path / "video.npz"
    run = subprocess.run([str(python), "-m", "dp3_toolkit.retarget.cli", "track", f"video:{video}", "--out", str(out),
                          "--max-frames", "45"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "45 frames" in run.stdout
    frames = list(LandmarkFile(out))
    assert len(frames) == 45
    tracked = [f for f in frames if f.tracked]
    assert len(tracked) >= 40
    assert all(f.wrist_pose is not None for f in tracked)
    depth = np.array([f.wrist_pose[2, 3] for f in tracked])
    assert 0.2 < np.median(depth) < 2.0  # a hand about an arm's length from the camera
    hand = HandRetargeter(hand_xml())
    m = evaluate(hand, frames)
    assert m.limit_violations == 0
    assert m.vector_error_mm_mean < 80


def test_dp3_retarget_cli(tmp_path, hand):
    from dp3_toolkit.collect.sim.robots.allegro import hand_xml as xml

    lm = synthetic_landmarks(hand, hand.q)
    save_landmarks(tmp_path / "in.npz", [HandFrame(k / 30, lm) for k in range(10)])
    (tmp_path / "hand.xml").write_text(xml())
    exe = [sys.executable, "-m", "dp3_toolkit.retarget.cli"]
    r = subprocess.run([*exe, "track", f"file:{tmp_path / 'in.npz'}", "--out", str(tmp_path / "out.npz")],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "10 frames (10 tracked)" in r.stdout, r.stderr
    r = subprocess.run([*exe, "eval", f"file:{tmp_path / 'out.npz'}", "--model", str(tmp_path / "hand.xml"),
                        "--json", str(tmp_path / "m.json")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "limit_violations         0" in r.stdout and (tmp_path / "m.json").is_file()
    r = subprocess.run([*exe, "eval", "kinect:0", "--model", "x.xml"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1 and "unknown hand source 'kinect:0'" in r.stderr and "Traceback" not in r.stderr

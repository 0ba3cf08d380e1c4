"""Building datasets from MCAP files: our own collection logs, and ROS 2 bags decoded without a ROS install.

- `import_dp3_log` replays a log written by `McapLogger`: every saved episode becomes a dataset episode, frame for
  frame (discarded episodes are skipped).
- `import_ros2` reads a ROS 2 bag (CDR messages, decoded by ``mcap-ros2-support``) through a `TopicMap`, resamples
  every mapped stream to the control rate by holding the latest message, and turns each bag into one episode.
  Depth (``sensor_msgs/Image`` 16UC1 mm or 32FC1 m) with ``sensor_msgs/CameraInfo``, ``sensor_msgs/PointCloud2``,
  ``sensor_msgs/JointState`` and an action topic (``JointState`` positions or ``std_msgs/Float*MultiArray`` data)
  are understood. Clouds go through the same crop and FPS as simulated ones; when no cloud topic is mapped they are
  back-projected from depth.
"""

from __future__ import annotations

import base64
import json
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from dp3_toolkit.dataset.errors import DatasetError
from dp3_toolkit.dataset.pointcloud import (
    PROCESSING_KEY,
    CropBox,
    PointCloudConfig,
    PointCloudProcessor,
    backproject,
)
from dp3_toolkit.dataset.store import DatasetWriter

FIELDS = ("depth", "camera_info", "point_cloud", "rgb", "joint_states", "action")


class McapImportError(DatasetError):
    """An MCAP file that cannot become a dataset (unreadable, or without the mapped topics)."""


# ---- our own logs ----------------------------------------------------------------------------------------------


def _decode_json(data: bytes) -> dict[str, Any]:
    return json.loads(data)


def _b64_array(s: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), dtype=dtype).reshape(shape).copy()


def read_dp3_log(path: str | os.PathLike) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The metadata and the saved episodes (frames as arrays, plus seed/success) of a `McapLogger` file."""
    p = str(path)
    try:
        f = open(p, "rb")  # noqa: SIM115
    except OSError as exc:
        raise McapImportError(f"{p}: cannot open ({exc.strerror})") from exc
    with f:
        reader = make_reader(f)
        try:
            meta = {}
            for m in reader.iter_metadata():
                if m.name == "dp3":
                    meta = {k: json.loads(v) for k, v in m.metadata.items()}
            episodes: list[dict[str, Any]] = []
            current: dict[int, dict[str, Any]] | None = None
            for _schema, channel, message in reader.iter_messages(log_time_order=True):
                msg = _decode_json(message.data)
                t = message.log_time
                if channel.topic == "/episode":
                    if msg["event"] == "start":
                        current = defaultdict(dict)
                    elif current is not None:
                        if msg["event"] == "save":
                            episodes.append({"steps": current, "seed": msg["seed"], "success": msg["success"]})
                        current = None
                    continue
                if current is None:
                    continue
                step = current[t]
                if channel.topic == "/camera/points":
                    n = len(base64.b64decode(msg["data"])) // msg["point_stride"]
                    step["point_cloud"] = _b64_array(msg["data"], "<f4", (n, 3))
                elif channel.topic == "/camera/depth":
                    step["depth"] = _b64_array(msg["data"], "<f4", (msg["height"], msg["width"]))
                elif channel.topic == "/camera/rgb":
                    step["img"] = _b64_array(msg["data"], "u1", (msg["height"], msg["width"], 3))
                elif channel.topic == "/robot/state":
                    step["state"] = np.asarray(msg["values"], np.float32)
                elif channel.topic == "/robot/action":
                    step["action"] = np.asarray(msg["values"], np.float32)
                elif channel.topic == "/robot/joint_states":
                    step["joint_pos"] = np.asarray(msg["position"], np.float32)
                    if msg["velocity"]:
                        step["joint_vel"] = np.asarray(msg["velocity"], np.float32)
        except Exception as exc:
            if isinstance(exc, McapImportError):
                raise
            raise McapImportError(f"{p}: not a readable dp3-toolkit MCAP log ({type(exc).__name__}: {exc})") from exc
    out = []
    for ep in episodes:
        times = sorted(t for t, s in ep["steps"].items() if "action" in s and "state" in s)
        if not times:
            continue
        keys = set.intersection(*(set(ep["steps"][t]) for t in times))
        frames = {k: np.stack([ep["steps"][t][k] for t in times]) for k in sorted(keys)}
        frames["timestamp"] = (np.asarray(times, np.float64) - times[0]) / 1e9
        out.append({"frames": frames, "seed": ep["seed"], "success": ep["success"],
                    "start_time": times[0] / 1e9})
    return meta, out


def import_dp3_log(path: str | os.PathLike, out: str | os.PathLike, *, overwrite: bool = False) -> int:
    """Write the saved episodes of one of our MCAP logs to a new dataset; returns the episode count."""
    meta, episodes = read_dp3_log(path)
    if not episodes:
        raise McapImportError(f"{path}: the log holds no saved episode (no /episode 'save' with frames)")
    writer = DatasetWriter.create(out, {**meta, "imported_from": str(path)}, overwrite=overwrite)
    for ep in episodes:
        writer.add_episode(ep["frames"], seed=ep["seed"], success=ep["success"], source="mcap",
                           start_time=ep["start_time"])
    return writer.n_episodes


# ---- ROS 2 bags ----------------------------------------------------------------------------------------------


@dataclass
class TopicMap:
    """Which ROS 2 topic feeds which dataset field, and how to build the episode.

    ``topics`` maps fields (``depth``, ``camera_info``, ``point_cloud``, ``rgb``, ``joint_states``, ``action``) to
    topic names. ``joints`` selects and orders joint names for the state (default: the message's order).
    ``camera_extrinsics`` is the camera-to-world 4×4 used to express depth-derived clouds in the world frame.
    """

    topics: dict[str, str]
    control_hz: float = 10.0
    num_points: int = 1024
    crop: CropBox | None = None
    joints: list[str] | None = None
    camera_extrinsics: list[list[float]] | None = None
    robot: str = "ros2"
    task: str = "imported"
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any]) -> TopicMap:
        m = dict(m)
        topics = {k: v for k, v in dict(m.pop("topics", {})).items()}
        bad = sorted(set(topics) - set(FIELDS))
        if bad:
            raise McapImportError(f"unknown field(s) {bad} in the topic mapping; known fields: {', '.join(FIELDS)}")
        crop = m.pop("crop", None)
        if crop is not None:
            crop = CropBox(tuple(crop[0]), tuple(crop[1]))
        known = {k: m.pop(k) for k in list(m) if k in cls.__dataclass_fields__}
        return cls(topics=topics, crop=crop, extra=m, **known)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> TopicMap:
        text = Path(path).read_text()
        try:
            data = json.loads(text)
        except json.JSONDecodeError:
            import yaml

            data = yaml.safe_load(text)
        if not isinstance(data, dict):
            raise McapImportError(f"{path}: a topic mapping file must hold a mapping (JSON or YAML)")
        return cls.from_mapping(data)

    @classmethod
    def from_pairs(cls, pairs: Iterable[str], **kwargs: Any) -> TopicMap:
        topics = {}
        for pair in pairs:
            if "=" not in pair:
                raise McapImportError(f"--topic {pair!r}: write FIELD=/topic, e.g. depth=/camera/depth/image_raw")
            k, v = pair.split("=", 1)
            topics[k.strip()] = v.strip()
        return cls.from_mapping({"topics": topics, **kwargs})


def _stamp_ns(msg: Any, log_time: int) -> int:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is not None and (stamp.sec or stamp.nanosec):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return int(log_time)


def decode_image(msg: Any, where: str) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an array: depth in metres (float32; 16UC1 is millimetres), colour as RGB uint8."""
    enc = msg.encoding.lower()
    dtype = {"16uc1": "<u2", "mono16": "<u2", "32fc1": "<f4", "rgb8": "u1", "bgr8": "u1"}.get(enc)
    if dtype is None:
        raise McapImportError(f"{where}: image encoding {msg.encoding!r} is not supported (16UC1, 32FC1, rgb8, bgr8)")
    if msg.is_bigendian:
        dtype = dtype.replace("<", ">")
    ch = 3 if enc in ("rgb8", "bgr8") else 1
    item = np.dtype(dtype).itemsize * ch
    raw = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.step)[:, : msg.width * item]
    img = raw.copy().view(dtype).reshape(msg.height, msg.width, ch) if ch == 3 else raw.copy().view(dtype).reshape(
        msg.height, msg.width)
    if enc == "bgr8":
        img = img[..., ::-1]
    if enc in ("16uc1", "mono16"):
        return img.astype(np.float32) / 1000.0
    return img.astype(np.float32) if ch == 1 else np.ascontiguousarray(img, dtype=np.uint8)


_PF_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _pointcloud2(msg: Any, where: str) -> np.ndarray:
    fields = {f.name: f for f in msg.fields}
    if not all(k in fields for k in "xyz"):
        raise McapImportError(f"{where}: PointCloud2 lacks x/y/z fields (has {sorted(fields)})")
    end = ">" if msg.is_bigendian else "<"
    dtype = np.dtype({"names": list("xyz"),
                      "formats": [end + _PF_TYPES[fields[k].datatype] for k in "xyz"],
                      "offsets": [fields[k].offset for k in "xyz"],
                      "itemsize": msg.point_step})
    n = msg.width * msg.height
    raw = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if msg.height > 1 and msg.row_step != msg.width * msg.point_step:
        raw = raw.reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step].reshape(-1)
    pts = raw[: n * msg.point_step].view(dtype)
    return np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float32)


def _vector(msg: Any, where: str, joints: list[str] | None = None) -> tuple[np.ndarray, list[str]]:
    if hasattr(msg, "position") and hasattr(msg, "name"):
        names = list(msg.name)
        pos = np.asarray(msg.position, dtype=np.float32)
        if joints:
            missing = [j for j in joints if j not in names]
            if missing:
                raise McapImportError(f"{where}: joints {missing} are not in the JointState (has {names})")
            idx = [names.index(j) for j in joints]
            return pos[idx], list(joints)
        return pos, names
    if hasattr(msg, "data"):
        data = np.asarray(msg.data, dtype=np.float32).reshape(-1)
        return data, [f"a{i}" for i in range(len(data))]
    raise McapImportError(f"{where}: cannot read a vector from this message type (use JointState or *MultiArray)")


def read_ros2(path: str | os.PathLike, mapping: TopicMap) -> dict[str, list[tuple[int, Any]]]:
    """(stamp_ns, decoded message) lists per mapped field."""
    from mcap_ros2.decoder import DecoderFactory

    p = str(path)
    try:
        f = open(p, "rb")  # noqa: SIM115
    except OSError as exc:
        raise McapImportError(f"{p}: cannot open ({exc.strerror})") from exc
    by_topic = {v: k for k, v in mapping.topics.items()}
    streams: dict[str, list[tuple[int, Any]]] = {k: [] for k in mapping.topics}
    with f:
        try:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            present = {c.topic for c in summary.channels.values()} if summary else None
            if present is not None and not (set(by_topic) & present):
                raise McapImportError(
                    f"{p}: none of the mapped topics ({', '.join(sorted(by_topic))}) is in the file; it has "
                    f"{', '.join(sorted(present)) or 'no topics'} — fix the topic mapping"
                )
            for _s, channel, message, decoded in reader.iter_decoded_messages(topics=list(by_topic)):
                streams[by_topic[channel.topic]].append((_stamp_ns(decoded, message.log_time), decoded))
        except McapImportError:
            raise
        except Exception as exc:
            raise McapImportError(f"{p}: cannot decode as a ROS 2 MCAP ({type(exc).__name__}: {exc})") from exc
    for k in streams:
        streams[k].sort(key=lambda x: x[0])
    return streams


def ros2_episode(path: str | os.PathLike, mapping: TopicMap) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """One bag → (frames at the control rate, metadata)."""
    p = str(path)
    streams = read_ros2(p, mapping)
    for required in ("joint_states", "action"):
        if required not in mapping.topics:
            raise McapImportError(f"the topic mapping needs a {required!r} topic (e.g. {required}=/joint_states)")
    if "point_cloud" not in mapping.topics and not {"depth", "camera_info"} <= set(mapping.topics):
        raise McapImportError("the topic mapping needs point_cloud, or depth and camera_info to make clouds")
    for k, msgs in streams.items():
        if not msgs:
            raise McapImportError(f"{p}: no messages on {mapping.topics[k]!r} (field {k}); fix the topic mapping")
    timed = [k for k in streams if k != "camera_info"]
    t0 = max(streams[k][0][0] for k in timed)
    t1 = min(streams[k][-1][0] for k in timed)
    if t1 < t0:
        raise McapImportError(f"{p}: the mapped topics do not overlap in time")
    period = int(round(1e9 / mapping.control_hz))
    grid = np.arange(t0, t1 + 1, period, dtype=np.int64)

    def held(k: str) -> list[Any]:
        stamps = np.array([s for s, _ in streams[k]], dtype=np.int64)
        idx = np.searchsorted(stamps, grid, side="right") - 1
        return [streams[k][max(i, 0)][1] for i in idx]

    frames: dict[str, list[np.ndarray]] = defaultdict(list)
    proc = PointCloudProcessor(PointCloudConfig(num_points=mapping.num_points, crop=mapping.crop))
    intr = None
    if "camera_info" in streams:
        intr = np.asarray(streams["camera_info"][0][1].k, dtype=float).reshape(3, 3)
    ext = np.asarray(mapping.camera_extrinsics, float) if mapping.camera_extrinsics is not None else np.eye(4)
    state_names: list[str] = []
    action_names: list[str] = []
    for k in mapping.topics:
        if k == "camera_info":
            continue
        where = f"{p} {mapping.topics[k]} ({k})"
        for msg in held(k):
            if k == "depth":
                frames["depth"].append(decode_image(msg, where))
            elif k == "rgb":
                frames["img"].append(decode_image(msg, where))
            elif k == "point_cloud":
                pts = _pointcloud2(msg, where)
                frames["point_cloud"].append(proc(pts @ ext[:3, :3].T + ext[:3, 3]))
            elif k == "joint_states":
                v, state_names = _vector(msg, where, mapping.joints)
                frames["state"].append(v)
            elif k == "action":
                v, action_names = _vector(msg, where)
                frames["action"].append(v)
    if "point_cloud" not in mapping.topics:
        for depth in frames["depth"]:
            pts, valid = backproject(depth, intr, ext)
            frames["point_cloud"].append(proc(pts[valid]))
    out = {k: np.stack(v) for k, v in frames.items()}
    out["timestamp"] = (grid - grid[0]).astype(np.float64) / 1e9
    for k, v in out.items():
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise McapImportError(f"{p}: field {k} has NaN or inf values after decoding; clean the bag first")
    meta: dict[str, Any] = {
        "robot": mapping.robot,
        "task": mapping.task,
        "control_hz": mapping.control_hz,
        "num_points": mapping.num_points,
        "point_channels": 3,
        "state_names": state_names,
        "action_names": action_names,
        "crop_box": mapping.crop.as_list() if mapping.crop else None,
        PROCESSING_KEY: proc.config.to_record(),
        "topics": mapping.topics,
    }
    if intr is not None and "depth" in out:
        meta["camera"] = {"name": mapping.topics.get("depth"), "width": int(out["depth"].shape[2]),
                          "height": int(out["depth"].shape[1]), "intrinsics": intr.tolist(), "extrinsics": ext.tolist()}
    return out, meta


def import_ros2(
    paths: Iterable[str | os.PathLike], out: str | os.PathLike, mapping: TopicMap, *, overwrite: bool = False
) -> int:
    """Each bag becomes one episode of a new dataset at ``out``. Everything is decoded before anything is written."""
    decoded = [ros2_episode(p, mapping) for p in paths]
    if not decoded:
        raise McapImportError("no input files")
    writer = DatasetWriter.create(out, {**decoded[0][1], "imported_from": [str(p) for p in paths]},
                                  overwrite=overwrite)
    for frames, _ in decoded:
        writer.add_episode(frames, source="ros2")
    return writer.n_episodes


def is_dp3_log(path: str | os.PathLike) -> bool:
    """Whether an MCAP file was written by `McapLogger` (has our /episode channel)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return bool(summary) and any(c.topic == "/episode" for c in summary.channels.values())

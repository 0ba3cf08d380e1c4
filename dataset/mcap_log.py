"""`McapLogger`: the raw-stream log written beside a dataset during collection, readable in Foxglove.

Streams use JSON encoding with Foxglove's well-known schemas (``foxglove.RawImage``, ``foxglove.PointCloud``,
``foxglove.FrameTransform``, ``foxglove.CameraCalibration``) so Foxglove draws the depth and RGB images, the
clouds and the transforms; robot signals use small self-describing ``dp3.*`` schemas. Binary fields are base64, as
Foxglove's JSON encoding requires. Topics:

=====================  ======================  =====================================================
topic                  schema                  content
=====================  ======================  =====================================================
/camera/depth          foxglove.RawImage       32FC1 metric depth (m)
/camera/rgb            foxglove.RawImage       rgb8
/camera/points         foxglove.PointCloud     the policy's cloud (x, y, z float32, world frame)
/camera/calibration    foxglove.CameraCalibration  intrinsics (once per episode)
/tf                    foxglove.FrameTransform world → camera, world → tcp
/robot/joint_states    dp3.JointState          names, positions, velocities
/robot/state           dp3.Vector              agent_pos, with names
/robot/action          dp3.Vector              commanded action, with names
/hand/landmarks        dp3.HandLandmarks       21 × 3 points (m), tracking flag
/episode               dp3.EpisodeEvent        start / save / discard markers with episode index and seed
=====================  ======================  =====================================================
"""

from __future__ import annotations

import base64
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_BYTES = {"type": "string", "contentEncoding": "base64"}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.RawImage": {
        "title": "foxglove.RawImage",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "width": {"type": "integer"},
            "height": {"type": "integer"},
            "encoding": {"type": "string"},
            "step": {"type": "integer"},
            "data": _BYTES,
        },
    },
    "foxglove.PointCloud": {
        "title": "foxglove.PointCloud",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
            "point_stride": {"type": "integer"},
            "fields": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "name": {"type": "string"},
                        "offset": {"type": "integer"},
                        "type": {"type": "integer", "description": "numeric type, 7 = FLOAT32"},
                    },
                },
            },
            "data": _BYTES,
        },
    },
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VEC3,
            "rotation": _QUAT,
        },
    },
    "foxglove.CameraCalibration": {
        "title": "foxglove.CameraCalibration",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "width": {"type": "integer"},
            "height": {"type": "integer"},
            "distortion_model": {"type": "string"},
            "D": {"type": "array", "items": {"type": "number"}},
            "K": {"type": "array", "items": {"type": "number"}},
            "R": {"type": "array", "items": {"type": "number"}},
            "P": {"type": "array", "items": {"type": "number"}},
        },
    },
    "dp3.JointState": {
        "title": "dp3.JointState",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "name": {"type": "array", "items": {"type": "string"}},
            "position": {"type": "array", "items": {"type": "number"}},
            "velocity": {"type": "array", "items": {"type": "number"}},
        },
    },
    "dp3.Vector": {
        "title": "dp3.Vector",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "names": {"type": "array", "items": {"type": "string"}},
            "values": {"type": "array", "items": {"type": "number"}},
        },
    },
    "dp3.HandLandmarks": {
        "title": "dp3.HandLandmarks",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "tracked": {"type": "boolean"},
            "points": {"type": "array", "items": _VEC3, "description": "21 MediaPipe landmarks (m)"},
        },
    },
    "dp3.EpisodeEvent": {
        "title": "dp3.EpisodeEvent",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "event": {"type": "string", "enum": ["start", "save", "discard"]},
            "episode": {"type": "integer"},
            "seed": {"type": "integer"},
            "success": {"type": "boolean"},
        },
    },
}

TOPICS: dict[str, str] = {
    "/camera/depth": "foxglove.RawImage",
    "/camera/rgb": "foxglove.RawImage",
    "/camera/points": "foxglove.PointCloud",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransform",
    "/robot/joint_states": "dp3.JointState",
    "/robot/state": "dp3.Vector",
    "/robot/action": "dp3.Vector",
    "/hand/landmarks": "dp3.HandLandmarks",
    "/episode": "dp3.EpisodeEvent",
}


def _stamp(t: float) -> dict[str, int]:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def matrix_to_quat(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    r = np.asarray(r, dtype=float)
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    x = np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2.0
    y = np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2.0
    z = np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2.0
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    return float(x), float(y), float(z), float(w)


class McapLogger:
    """Writes the session's raw streams. Times are seconds (wall clock or simulation); each call logs one message."""

    def __init__(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> None:
        self.path = str(path)
        if "://" in self.path:  # an object store: fsspec buffers and uploads the log when it is closed
            import fsspec

            self._file = fsspec.open(self.path, "wb").open()
        else:
            self._file = open(self.path, "wb")  # noqa: SIM115  (closed in close())
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="dp3-toolkit")
        self._channels: dict[str, int] = {}
        schema_ids = {}
        for topic, schema in TOPICS.items():
            if schema not in schema_ids:
                schema_ids[schema] = self._writer.register_schema(
                    name=schema, encoding="jsonschema", data=json.dumps(SCHEMAS[schema]).encode()
                )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_ids[schema]
            )
        if metadata:
            self._writer.add_metadata("dp3", {k: json.dumps(v) for k, v in metadata.items()})
        self._closed = False

    def _write(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        ns = int(round(t * 1e9))
        self._writer.add_message(self._channels[topic], log_time=ns, publish_time=ns, data=json.dumps(msg).encode())

    def log_depth(self, t: float, depth: np.ndarray, frame_id: str = "camera") -> None:
        d = np.ascontiguousarray(depth, dtype="<f4")
        self._write("/camera/depth", t, {"timestamp": _stamp(t), "frame_id": frame_id, "width": d.shape[1],
                                         "height": d.shape[0], "encoding": "32FC1", "step": 4 * d.shape[1],
                                         "data": _b64(d)})

    def log_rgb(self, t: float, rgb: np.ndarray, frame_id: str = "camera") -> None:
        a = np.ascontiguousarray(rgb, dtype=np.uint8)
        self._write("/camera/rgb", t, {"timestamp": _stamp(t), "frame_id": frame_id, "width": a.shape[1],
                                       "height": a.shape[0], "encoding": "rgb8", "step": 3 * a.shape[1],
                                       "data": _b64(a)})

    def log_point_cloud(self, t: float, points: np.ndarray, frame_id: str = "world") -> None:
        p = np.ascontiguousarray(np.asarray(points)[:, :3], dtype="<f4")
        fields = [{"name": n, "offset": 4 * i, "type": 7} for i, n in enumerate("xyz")]
        self._write("/camera/points", t, {
            "timestamp": _stamp(t), "frame_id": frame_id,
            "pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
            "point_stride": 12, "fields": fields, "data": _b64(p)})

    def log_calibration(self, t: float, intrinsics: np.ndarray, width: int, height: int,
                        frame_id: str = "camera") -> None:
        k = np.asarray(intrinsics, dtype=float)
        p = np.zeros((3, 4))
        p[:, :3] = k
        self._write("/camera/calibration", t, {
            "timestamp": _stamp(t), "frame_id": frame_id, "width": int(width), "height": int(height),
            "distortion_model": "plumb_bob", "D": [0.0] * 5, "K": k.reshape(-1).tolist(),
            "R": np.eye(3).reshape(-1).tolist(), "P": p.reshape(-1).tolist()})

    def log_transform(self, t: float, parent: str, child: str, transform: np.ndarray) -> None:
        m = np.asarray(transform, dtype=float)
        x, y, z, w = matrix_to_quat(m[:3, :3])
        self._write("/tf", t, {"timestamp": _stamp(t), "parent_frame_id": parent, "child_frame_id": child,
                               "translation": dict(zip("xyz", map(float, m[:3, 3]))),
                               "rotation": {"x": x, "y": y, "z": z, "w": w}})

    def log_joint_state(self, t: float, names: Sequence[str], position: np.ndarray,
                        velocity: np.ndarray | None = None) -> None:
        self._write("/robot/joint_states", t, {"timestamp": _stamp(t), "name": list(names),
                                               "position": np.asarray(position, float).tolist(),
                                               "velocity": [] if velocity is None else
                                               np.asarray(velocity, float).tolist()})

    def log_vector(self, topic: str, t: float, names: Sequence[str], values: np.ndarray) -> None:
        self._write(topic, t, {"timestamp": _stamp(t), "names": list(names),
                               "values": np.asarray(values, float).tolist()})

    def log_hand_landmarks(self, t: float, points: np.ndarray | None) -> None:
        pts = [] if points is None else [dict(zip("xyz", map(float, p))) for p in np.asarray(points)]
        self._write("/hand/landmarks", t, {"timestamp": _stamp(t), "tracked": points is not None, "points": pts})

    def log_event(self, t: float, event: str, episode: int, seed: int = -1, success: bool = False) -> None:
        self._write("/episode", t, {"timestamp": _stamp(t), "event": event, "episode": int(episode),
                                    "seed": int(seed), "success": bool(success)})

    def log_frame(self, t: float, frame: dict[str, np.ndarray], joint_names: Sequence[str] = (),
                  state_names: Sequence[str] = (), action_names: Sequence[str] = ()) -> None:
        """One dataset frame (keys as in the store: point_cloud, depth, img, joint_pos/vel, state, action)."""
        if "point_cloud" in frame:
            self.log_point_cloud(t, frame["point_cloud"])
        if "depth" in frame:
            self.log_depth(t, frame["depth"])
        if "img" in frame:
            self.log_rgb(t, frame["img"])
        if "joint_pos" in frame:
            self.log_joint_state(t, joint_names, frame["joint_pos"], frame.get("joint_vel"))
        if "state" in frame:
            self.log_vector("/robot/state", t, state_names, frame["state"])
        if "action" in frame:
            self.log_vector("/robot/action", t, action_names, frame["action"])

    def close(self) -> None:
        if not self._closed:
            self._writer.finish()
            self._file.close()
            self._closed = True

    def __enter__(self) -> McapLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

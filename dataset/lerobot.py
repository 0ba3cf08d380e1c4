"""LeRobotDataset v3.0 both ways: `export_lerobot` writes a store as a v3.0 folder (parquet frames, one AV1 MP4 per
camera and episode, JSON metadata) that LeRobot's own loader opens, with every camera's depth and the processed
cloud as array features and the cameras' intrinsics and extrinsics in ``meta/info.json``; `import_lerobot` reads a
v3.0 folder that has depth into a DP3 store, computing the clouds with `dataset.pointcloud`.

Feature names (DP3 store → LeRobot):

    data/state → observation.state          data/action → action            data/point_cloud → observation.point_cloud
    data/depth[_<cam>] → observation.depth.<cam>      data/img[_<cam>] → observation.images.<cam> (video)
    data/<other> → dp3.<other> (joint_pos, actor, the recorded wall-clock timestamp, ...)

Per episode (``meta/episodes``): ``tasks`` (the episode's instruction, else the task name), ``success`` and the
store's seed, source, duration and start time as ``dp3/<field>``. ``info.json`` gains a ``dp3`` block with the
store's metadata, so that an import gives back the same store. LeRobot's own ``timestamp`` is frame_index / fps, as
its loader requires. Needs the ``lerobot`` extra (pyarrow, av).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from dp3_toolkit.dataset.errors import LeRobotFormatError
from dp3_toolkit.dataset.pointcloud import (
    PROCESSING_KEY,
    CropBox,
    PointCloudConfig,
    PointCloudProcessor,
    processing_from_attrs,
)
from dp3_toolkit.dataset.store import EPISODE_FIELDS, DatasetWriter, _jsonable, open_dataset
from dp3_toolkit.dataset.tools import CloudCamera, Progress, _no_progress, camera_arrays, depth_clouds

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DEFAULT_CRF = 30  # LeRobot's default AV1 quality

def _need(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise LeRobotFormatError(f"LeRobot datasets need {module.split('.')[0]}: pip install 'dp3-toolkit[lerobot]'"
                                 ) from exc


# ---- cameras of a store ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Camera:
    name: str
    depth_key: str  # data/<key> in the store
    img_key: str
    record: dict[str, Any]  # intrinsics, extrinsics or T_flange_camera, width, height


def _store_cameras(attrs: Mapping[str, Any], keys: Sequence[str]) -> list[_Camera]:
    records = list(attrs.get("cameras") or ([attrs["camera"]] if attrs.get("camera") else []))
    cams = []
    for i, rec in enumerate(records):
        cams.append(_Camera(str(rec.get("name") or f"cam{i}"), *camera_arrays(rec, i), dict(rec)))
    if not cams and "depth" in keys:
        cams.append(_Camera("cam0", "depth", "img", {}))
    return cams


# ---- arrow columns ---------------------------------------------------------------------------------------------


def _hf_feature(dtype: str, shape: tuple[int, ...]) -> dict[str, Any]:
    """A feature in Hugging Face datasets' serialised form, as LeRobot's loader casts it."""
    if shape == (1,):
        return {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "List"}
    return {"shape": list(shape), "dtype": dtype, "_type": f"Array{len(shape)}D"}


def _arrow_column(values: np.ndarray, shape: tuple[int, ...]):
    """(T, *shape) values as the arrow column LeRobot's parquet files hold: scalars, fixed-size lists for vectors,
    nested lists tagged as Hugging Face's ArrayND extension for arrays."""
    pa = _need("pyarrow")
    t = len(values)
    if shape == (1,):
        return pa.array(values.reshape(t)), None
    flat = pa.array(np.ascontiguousarray(values).reshape(-1))
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, shape[0]), None
    arr = flat
    count = int(np.prod(shape)) * t
    for n in reversed(shape):
        count //= n
        arr = pa.ListArray.from_arrays(pa.array(np.arange(0, count * n + 1, n, dtype=np.int32)), arr)
    ext = {b"ARROW:extension:name": f"datasets.features.features.Array{len(shape)}DExtensionType".encode(),
           b"ARROW:extension:metadata": json.dumps([list(shape), str(values.dtype)]).encode()}
    return arr, ext


def _write_table(path: Path, columns: dict[str, np.ndarray], features: dict[str, dict[str, Any]]) -> None:
    pa, pq = _need("pyarrow"), _need("pyarrow.parquet")
    fields, arrays = [], []
    for name, values in columns.items():
        shape = tuple(features[name]["shape"])
        arr, ext = _arrow_column(values, shape)
        fields.append(pa.field(name, arr.type, metadata=ext))
        arrays.append(arr)
    hf = {"info": {"features": {n: _hf_feature(features[n]["dtype"], tuple(features[n]["shape"])) for n in columns}}}
    schema = pa.schema(fields, metadata={b"huggingface": json.dumps(hf).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_arrays(arrays, schema=schema), path)


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet: the task strings as the (pandas) index, ``task_index`` as the column."""
    pa, pq = _need("pyarrow"), _need("pyarrow.parquet")
    pandas_meta = {"index_columns": ["__index_level_0__"],
                   "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str",
                                       "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
                   "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(table, path)


# ---- video -----------------------------------------------------------------------------------------------------


def _fps_fraction(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1001)


def _encode_video(path: Path, frames: np.ndarray, fps: float, crf: int) -> dict[str, Any]:
    """(T, H, W, 3) uint8 RGB as an AV1 (SVT-AV1, yuv420p) MP4 with one frame per 1/fps, as LeRobot writes them."""
    av = _need("av")
    t, h, w, _ = frames.shape
    if h % 2 or w % 2:
        raise LeRobotFormatError(f"{path.parent.parent.name}: {w}×{h} images cannot be encoded as yuv420p video "
                                 f"(odd size); crop or resize the camera to an even width and height")
    path.parent.mkdir(parents=True, exist_ok=True)
    rate = _fps_fraction(fps)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libsvtav1", rate=rate, options={"crf": str(crf), "g": "2", "preset": "8"})
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.time_base = 1 / rate
        for i in range(t):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frames[i]), format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return {"video.height": h, "video.width": w, "video.codec": "av1", "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False, "video.fps": float(fps), "video.channels": 3, "has_audio": False}


def _decode_video(path: Path, start: float, n: int, fps: float) -> np.ndarray:
    """``n`` RGB frames of ``path`` from time ``start`` on (one per 1/fps), as (n, H, W, 3) uint8."""
    av = _need("av")
    out: list[np.ndarray] = []
    tol = 0.5 / fps
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if start > 0:
            container.seek(int(start / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.time is None or frame.time < start - tol:
                continue
            out.append(frame.to_ndarray(format="rgb24"))
            if len(out) == n:
                break
    if len(out) != n:
        raise LeRobotFormatError(f"{path}: {len(out)} frames from {start:.3f} s, the episode has {n}")
    return np.stack(out)


# ---- statistics ------------------------------------------------------------------------------------------------


class _Stats:
    """LeRobot's per-feature statistics, accumulated episode by episode: per dimension for vectors, per channel for
    clouds and images (images in [0, 1], shaped (3, 1, 1)), one value for depth; quantiles from an even subsample of
    at most ``keep`` values per episode."""

    def __init__(self, kind: str, keep: int = 20_000) -> None:
        self.kind, self.keep = kind, keep
        self.n = 0
        self.count = 0
        self.lo = self.hi = self.sum = self.sq = None
        self.samples: list[np.ndarray] = []

    def add(self, values: np.ndarray) -> None:
        x = np.asarray(values, np.float64)
        self.count += len(x)
        if self.kind == "image":
            x = x.reshape(-1, 3) / 255.0
        elif self.kind == "depth" or x.ndim == 1:
            x = x.reshape(-1, 1)
        else:
            x = x.reshape(-1, x.shape[-1]) if x.ndim > 2 else x
        lo, hi = x.min(0), x.max(0)
        self.lo = lo if self.lo is None else np.minimum(self.lo, lo)
        self.hi = hi if self.hi is None else np.maximum(self.hi, hi)
        self.sum = x.sum(0) + (0 if self.sum is None else self.sum)
        self.sq = (x * x).sum(0) + (0 if self.sq is None else self.sq)
        self.n += len(x)
        self.samples.append(x if len(x) <= self.keep else x[np.linspace(0, len(x) - 1, self.keep).astype(int)])

    def result(self, scalar: bool = False) -> dict[str, list]:
        mean = self.sum / self.n
        out = {"min": self.lo, "max": self.hi, "mean": mean,
               "std": np.sqrt(np.maximum(self.sq / self.n - mean * mean, 0.0))}
        sample = np.concatenate(self.samples)
        for q in QUANTILES:
            out[f"q{round(q * 100):02d}"] = np.quantile(sample, q, axis=0)
        res: dict[str, list] = {k: (np.asarray(v).reshape(3, 1, 1) if self.kind == "image" else np.asarray(v)
                                    ).tolist() for k, v in out.items()}
        res["count"] = [int(self.count)]
        return res


# ---- export ----------------------------------------------------------------------------------------------------


def _prepare_out(out: str, what: str) -> Path:
    """``out`` as a path that does not exist yet (its parent made); refuses an existing one, which stays untouched."""
    o = Path(out)
    if o.exists():
        raise LeRobotFormatError(f"{o} already exists; {what} writes a new one, choose another path")
    o.parent.mkdir(parents=True, exist_ok=True)
    return o


def export_lerobot(path: str | os.PathLike, out: str | os.PathLike, *, crf: int = DEFAULT_CRF,
                   progress: Progress = _no_progress) -> int:
    """Write the store at ``path`` as a LeRobotDataset v3.0 folder at ``out`` (which must not exist); returns the
    number of episodes. The folder is built beside ``out`` and renamed into place, so a failure leaves nothing."""
    ds = open_dataset(path)
    o = _prepare_out(str(out), "the export")
    if not ds.n_episodes:
        raise LeRobotFormatError(f"{path}: the dataset has no episodes to export")
    attrs = dict(ds.attrs)
    missing = [k for k in ("state", "action") if k not in ds.keys]
    if missing:
        raise LeRobotFormatError(f"{path}: no data/{' or data/'.join(missing)}; LeRobot datasets need both")
    fps = float(attrs.get("control_hz") or 10.0)
    cams = _store_cameras(attrs, ds.keys)
    features: dict[str, dict[str, Any]] = {}
    key_of: dict[str, str] = {}  # feature -> store key
    videos: dict[str, str] = {}  # video feature -> store key

    def spec(key: str) -> tuple[tuple[int, ...], str]:
        shape, dtype = ds.frame_spec()[key]
        return (tuple(shape) or (1,)), str(np.dtype(dtype))

    def add(feature: str, key: str, names: Any = None, info: dict | None = None) -> None:
        shape, dtype = spec(key)
        features[feature] = {"dtype": dtype, "shape": list(shape), "names": names}
        if info:
            features[feature]["info"] = info
        key_of[feature] = key

    add("observation.state", "state", list(attrs.get("state_names") or []) or None)
    add("action", "action", list(attrs.get("action_names") or []) or None)
    if "point_cloud" in ds.keys:
        n, c = spec("point_cloud")[0]
        add("observation.point_cloud", "point_cloud", {"axes": ["points", "channels"]},
            {"unit": "m", "frame": "robot base", "channels": ["x", "y", "z", "r", "g", "b"][:c],
             "colour_range": [0, 255] if c >= 6 else None, "padding": "zeros",
             "processing": attrs.get(PROCESSING_KEY)})
    for cam in cams:
        model = {k: cam.record[k] for k in ("intrinsics", "extrinsics", "T_flange_camera", "width", "height")
                 if k in cam.record}
        if cam.depth_key in ds.keys:
            add(f"observation.depth.{cam.name}", cam.depth_key, ["height", "width"],
                {"unit": "m", "model": "pinhole z-depth (OpenCV intrinsics); 0 or non-finite: no return",
                 "extrinsics_are": "camera-to-base (4x4)", **model})
        if cam.img_key in ds.keys:
            shape, _ = spec(cam.img_key)
            features[f"observation.images.{cam.name}"] = {"dtype": "video", "shape": list(shape),
                                                          "names": ["height", "width", "channels"],
                                                          "info": {"camera": model}}
            videos[f"observation.images.{cam.name}"] = cam.img_key
    used = set(key_of.values()) | set(videos.values())
    for key in sorted(set(ds.keys) - used):
        shape, dtype = spec(key)
        if np.dtype(dtype).kind not in "biuf":
            continue
        add(f"dp3.{key}", key)
    defaults = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                "task_index": "int64"}
    for name, dtype in defaults.items():
        features[name] = {"dtype": dtype, "shape": [1], "names": None}

    episodes = ds.episodes()
    tasks: list[str] = []
    task_of: list[int] = []
    for e in episodes:
        text = e.instruction or str(attrs.get("task") or "")
        if text not in tasks:
            tasks.append(text)
        task_of.append(tasks.index(text))

    tmp = o.parent / f".{o.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        rows: dict[str, list] = {k: [] for k in ("episode_index", "tasks", "length", "data/chunk_index",
                                                 "data/file_index", "dataset_from_index", "dataset_to_index")}
        for v in videos:
            for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
                rows[f"videos/{v}/{c}"] = []
        extra_rows: dict[str, list] = {"success": [], **{f"dp3/{f}": [] for f in EPISODE_FIELDS if f != "success"}}
        pending: dict[str, list[np.ndarray]] = {}
        pending_bytes, file_index = 0, 0
        stats = {f: _Stats("image" if f in videos else "depth" if f.startswith("observation.depth.") else "array")
                 for f in [*key_of, *videos]}

        def flush() -> None:
            nonlocal pending, pending_bytes, file_index
            if not pending:
                return
            cols = {k: np.concatenate(v) for k, v in pending.items()}
            _write_table(tmp / DATA_PATH.format(chunk_index=file_index // CHUNKS_SIZE,
                                                file_index=file_index % CHUNKS_SIZE), cols, features)
            pending, pending_bytes, file_index = {}, 0, file_index + 1

        for e in progress(episodes, len(episodes), "export-lerobot"):
            frames = ds.episode(e.index)
            length = e.length
            cols = {f: frames[k] for f, k in key_of.items()}
            cols["timestamp"] = (np.arange(length) / fps).astype(np.float32)
            cols["frame_index"] = np.arange(length, dtype=np.int64)
            cols["episode_index"] = np.full(length, e.index, np.int64)
            cols["index"] = np.arange(e.start, e.end, dtype=np.int64)
            cols["task_index"] = np.full(length, task_of[e.index], np.int64)
            size = sum(v.nbytes for v in cols.values())
            if pending and pending_bytes + size > DATA_FILE_MB * 2**20:
                flush()
            rows["data/chunk_index"].append(file_index // CHUNKS_SIZE)
            rows["data/file_index"].append(file_index % CHUNKS_SIZE)
            for k, v in cols.items():
                pending.setdefault(k, []).append(v)
            pending_bytes += size
            for v, key in videos.items():
                info = _encode_video(tmp / VIDEO_PATH.format(video_key=v, chunk_index=e.index // CHUNKS_SIZE,
                                                             file_index=e.index % CHUNKS_SIZE), frames[key], fps, crf)
                features[v]["info"] = {**info, **features[v]["info"]}
                rows[f"videos/{v}/chunk_index"].append(e.index // CHUNKS_SIZE)
                rows[f"videos/{v}/file_index"].append(e.index % CHUNKS_SIZE)
                rows[f"videos/{v}/from_timestamp"].append(0.0)
                rows[f"videos/{v}/to_timestamp"].append(length / fps)
            for f, acc in stats.items():
                acc.add(frames[key_of.get(f) or videos[f]])
            rows["episode_index"].append(e.index)
            rows["tasks"].append([tasks[task_of[e.index]]])
            rows["length"].append(length)
            rows["dataset_from_index"].append(e.start)
            rows["dataset_to_index"].append(e.end)
            extra_rows["success"].append(bool(e.success))
            for f in EPISODE_FIELDS:
                if f != "success":
                    extra_rows[f"dp3/{f}"].append(getattr(e, f))
        flush()
        _write_episodes(tmp / EPISODES_PATH, rows, extra_rows)
        _write_tasks(tmp / "meta/tasks.parquet", tasks)
        stats_json = {f: acc.result() for f, acc in stats.items()}
        index_cols = {"frame_index": np.concatenate([np.arange(e.length) for e in episodes]),
                      "episode_index": np.concatenate([np.full(e.length, e.index) for e in episodes]),
                      "index": np.arange(ds.n_frames), "task_index": np.concatenate(
                          [np.full(e.length, task_of[e.index]) for e in episodes])}
        index_cols["timestamp"] = index_cols["frame_index"] / fps
        for f, v in index_cols.items():
            acc = _Stats("array")
            acc.add(np.asarray(v, np.float64))
            stats_json[f] = acc.result()
        (tmp / "meta/stats.json").write_text(json.dumps(stats_json, indent=1))
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": str(attrs.get("robot") or "unknown"),
                "total_episodes": ds.n_episodes, "total_frames": ds.n_frames, "total_tasks": len(tasks),
                "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": 200,
                "fps": int(fps) if float(fps).is_integer() else fps, "splits": {"train": f"0:{ds.n_episodes}"},
                "data_path": DATA_PATH, "video_path": VIDEO_PATH if videos else None, "features": features,
                "dp3": {"format": "dp3-toolkit", "attrs": _jsonable(attrs), "keys": {**key_of, **videos}}}
        (tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
        os.replace(tmp, o)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ds.n_episodes


def _write_episodes(path: Path, rows: dict[str, list], extra: dict[str, list]) -> None:
    pa, pq = _need("pyarrow"), _need("pyarrow.parquet")
    cols: dict[str, Any] = {}
    for k, v in rows.items():
        if k == "tasks":
            cols[k] = pa.array(v, pa.list_(pa.string()))
        elif k.endswith("timestamp"):
            cols[k] = pa.array(v, pa.float64())
        else:
            cols[k] = pa.array(v, pa.int64())
    n = len(rows["episode_index"])
    cols["meta/episodes/chunk_index"] = pa.array([0] * n, pa.int64())
    cols["meta/episodes/file_index"] = pa.array([0] * n, pa.int64())
    for k, v in extra.items():
        cols[k] = pa.array(v)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), path)


# ---- import ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthCamera:
    """How to turn one depth feature into points: its key, OpenCV intrinsics, camera-to-base extrinsics (or the
    flange-to-camera transform of an eye-in-hand camera), and the factor from its stored unit to metres."""

    feature: str
    intrinsics: np.ndarray
    extrinsics: np.ndarray | None
    scale: float = 1.0
    T_flange_camera: np.ndarray | None = None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise LeRobotFormatError(f"{path.parent.parent}: no {path.relative_to(path.parent.parent)}; not a "
                                 f"LeRobotDataset v3.0 folder") from exc


def _table(paths: Sequence[Path]):
    pq, pa = _need("pyarrow.parquet"), _need("pyarrow")
    return pa.concat_tables([pq.read_table(p) for p in paths])


def _column(table, name: str, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    """A parquet column as (T, *shape) numpy: scalars, fixed-size lists and nested lists alike."""
    pa = _need("pyarrow")
    col = table.column(name).combine_chunks()
    t = len(col)
    if isinstance(col, pa.ExtensionArray):
        col = col.storage
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        col = col.flatten()
    values = np.asarray(col.to_numpy(zero_copy_only=False))
    return values.reshape(t, *shape) if shape != (1,) else values.reshape(t)


def _depth_features(features: Mapping[str, Any], given: Sequence[str]) -> list[str]:
    if given:
        bad = [g for g in given if g not in features]
        if bad:
            raise LeRobotFormatError(f"--depth {', '.join(bad)}: no such feature (features: {', '.join(features)})")
        return list(given)
    found = []
    for name, ft in features.items():
        if "depth" not in name.lower():
            continue
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            if ft.get("info", {}).get("video.is_depth_map"):
                raise LeRobotFormatError(f"{name}: depth stored as video is not read here; re-export it as an array "
                                         f"feature (lossless)")
            continue
        if len(shape) == 2 or (len(shape) == 3 and shape[-1] == 1):
            found.append(name)
    return found


def import_lerobot(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    depth: Sequence[str] = (),
    intrinsics: Sequence[Sequence[float]] = (),
    extrinsics: Sequence[np.ndarray] = (),
    depth_scale: float | None = None,
    crop: CropBox | None = None,
    num_points: int | None = None,
    use_rgb: bool | None = None,
    progress: Progress = _no_progress,
    notes: list[str] | None = None,
) -> int:
    """Build a DP3 store at ``out`` (must not exist) from the LeRobotDataset v3.0 folder ``src``; returns the number
    of episodes. Every frame's cloud is computed from the depth features (all cameras together, in the base frame)
    with `PointCloudProcessor`; the camera model, crop and point count come from the arguments, else from the
    folder's metadata (what `export_lerobot` writes). An RGB-only dataset is refused."""
    root = Path(src)
    notes = notes if notes is not None else []
    info = _read_json(root / "meta/info.json")
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise LeRobotFormatError(f"{root}: LeRobotDataset {version}; this reads v3.0 (convert older ones with "
                                 f"LeRobot's convert_dataset_v21_to_v30)")
    features: dict[str, Any] = info["features"]
    ours = info.get("dp3") or {}
    attrs_in: dict[str, Any] = dict(ours.get("attrs") or {})
    names = _depth_features(features, depth)
    if not names:
        rgb = [n for n, f in features.items() if f["dtype"] in ("video", "image")]
        raise LeRobotFormatError(
            f"{root}: no depth feature (it has {', '.join(rgb) or 'no cameras'}"
            f"{' as RGB only' if rgb else ''}). DP3 learns from point clouds, which are depth images back-projected "
            f"with the camera's intrinsics: an RGB-only dataset cannot give them. Record depth (e.g. a RealSense), "
            f"or pass --depth KEY if a feature holds depth under another name")
    for k in ("observation.state", "action"):
        if k not in features:
            raise LeRobotFormatError(f"{root}: no '{k}' feature; DP3 needs the robot state and the action")
    if intrinsics and len(intrinsics) != len(names):
        raise LeRobotFormatError(f"{len(intrinsics)} --intrinsics for {len(names)} depth feature(s) "
                                 f"({', '.join(names)}): one per depth feature, in that order")
    if extrinsics and len(extrinsics) != len(names):
        raise LeRobotFormatError(f"{len(extrinsics)} --extrinsics for {len(names)} depth feature(s): one per depth "
                                 f"feature, in that order")
    cams: list[DepthCamera] = []
    for i, name in enumerate(names):
        finfo = features[name].get("info") or {}
        if intrinsics:
            fx, fy, cx, cy = (float(v) for v in intrinsics[i])
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
        elif "intrinsics" in finfo:
            K = np.asarray(finfo["intrinsics"], float)
        else:
            raise LeRobotFormatError(f"{root}: {name} has no camera intrinsics in meta/info.json; pass --intrinsics "
                                     f"FX FY CX CY (pixels) for it")
        flange = None
        if extrinsics:
            T = np.asarray(extrinsics[i], float)
        elif "extrinsics" in finfo:
            T = np.asarray(finfo["extrinsics"], float)
        elif "T_flange_camera" in finfo and "home_rotation" in attrs_in:
            T, flange = None, np.asarray(finfo["T_flange_camera"], float)
        else:
            T = np.eye(4)
            notes.append(f"{name}: no extrinsics given or stored; its points stay in the camera frame (pass "
                         f"--extrinsics FILE for the base frame)")
        unit = str(finfo.get("unit", "")).lower()
        dtype = np.dtype(features[name]["dtype"])
        scale = depth_scale if depth_scale is not None else {"m": 1.0, "mm": 1e-3}.get(unit)
        if scale is None:
            if dtype.kind in "iu":
                raise LeRobotFormatError(f"{name} holds {dtype} depth with no unit in meta/info.json; pass "
                                         f"--depth-scale (e.g. 0.001 for millimetres)")
            scale = 1.0
        cams.append(DepthCamera(name, K, T, float(scale), flange))

    stored = processing_from_attrs(attrs_in) if attrs_in else None
    cfg = PointCloudConfig(
        num_points=int(num_points or (stored.num_points if stored else 1024)),
        crop=crop or (stored.crop if stored else None),
        use_rgb=bool(use_rgb if use_rgb is not None else (stored.use_rgb if stored else False)),
        fps=stored.fps if stored else "kdline",
        voxel_size=stored.voxel_size if stored else None,
        outlier_neighbors=stored.outlier_neighbors if stored else 0,
        outlier_std=stored.outlier_std if stored else 2.0)
    if cfg.crop is None:
        notes.append("no crop box given or stored: the clouds sample the whole scene (pass --crop for DP3's "
                     "workspace crop)")
    processor = PointCloudProcessor(cfg)
    cam_names = [n.removeprefix("observation.depth.").removeprefix("observation.") for n in names]
    all_videos = [f for f, ft in features.items() if ft["dtype"] == "video" and f.startswith("observation.images.")]
    videos = {n: f"observation.images.{c}" for n, c in zip(names, cam_names) if f"observation.images.{c}" in all_videos}
    if not videos and len(names) == 1 and len(all_videos) == 1:  # one depth camera, one RGB camera: the same one
        videos = {names[0]: all_videos[0]}
        cam_names = [all_videos[0].removeprefix("observation.images.")]
    if cfg.use_rgb and len(videos) != len(names):
        raise LeRobotFormatError(f"{root}: coloured clouds need an RGB video per depth camera "
                                 f"(observation.images.<camera>); {', '.join(n for n in names if n not in videos)} "
                                 f"has none")
    keys_map: dict[str, str] = dict(ours.get("keys") or {})
    key_of = {"observation.state": "state", "action": "action"}
    for i, n in enumerate(names):
        key_of[n] = keys_map.get(n) or ("depth" if i == 0 else f"depth_{cam_names[i]}")
    img_of = {v: keys_map.get(v) or ("img" if i == 0 else f"img_{cam_names[i]}")
              for i, (n, v) in enumerate(videos.items())}
    for f in features:
        if f.startswith("dp3."):
            key_of[f] = keys_map.get(f) or f.removeprefix("dp3.")
    ignored = [f for f in features if f not in key_of and f not in img_of and f != "observation.point_cloud"
               and f not in ("timestamp", "frame_index", "episode_index", "index", "task_index")]
    if ignored:
        notes.append(f"not imported (no DP3 meaning): {', '.join(ignored)}")

    episodes = _table(sorted((root / "meta/episodes").glob("*/*.parquet"))).to_pylist()
    episodes.sort(key=lambda r: r["episode_index"])
    tasks = _table([root / "meta/tasks.parquet"]).to_pylist()
    fps = float(info["fps"])
    data_files = sorted((root / "data").glob("*/*.parquet"))
    if not data_files:
        raise LeRobotFormatError(f"{root}: no data/*/*.parquet files")

    if attrs_in:
        attrs = {**attrs_in, "imported_from": str(root)}
    else:
        attrs = {"task": str(tasks[0].get("__index_level_0__") if tasks else "lerobot"),
                 "robot": info.get("robot_type"), "control_hz": fps, "action_mode": "absolute",
                 "source_format": "lerobot", "imported_from": str(root),
                 "state_names": features["observation.state"].get("names"),
                 "action_names": features["action"].get("names")}
    records = [{"name": c, "intrinsics": cam.intrinsics.tolist(),
                **({"extrinsics": cam.extrinsics.tolist()} if cam.extrinsics is not None else
                   {"T_flange_camera": cam.T_flange_camera.tolist()}),
                "height": int(features[cam.feature]["shape"][0]), "width": int(features[cam.feature]["shape"][1]),
                "depth_key": key_of[cam.feature]} for c, cam in zip(cam_names, cams)]
    if not attrs_in or intrinsics or extrinsics:
        attrs.update({"camera": records[0], "cameras": records})
    attrs.update({"num_points": cfg.num_points, "point_channels": cfg.channels,
                  "crop_box": cfg.crop.as_list() if cfg.crop else None, PROCESSING_KEY: cfg.to_record()})

    o = _prepare_out(str(out), "the import")
    tmp = o.parent / f".{o.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    sources = [CloudCamera(key_of[n], img_of.get(videos.get(n, ""), ""), cam.intrinsics, cam.extrinsics,
                           cam.T_flange_camera) for n, cam in zip(names, cams)]
    want = [*key_of, "episode_index", "timestamp"]
    try:
        writer = DatasetWriter.create(tmp, attrs)
        rows_by_file: dict[tuple[int, int], list[dict]] = {}
        for r in episodes:
            rows_by_file.setdefault((r["data/chunk_index"], r["data/file_index"]), []).append(r)
        bar = iter(progress(range(len(episodes)), len(episodes), "import-lerobot"))
        for (chunk, file), rows in sorted(rows_by_file.items()):
            table = _table([root / DATA_PATH.format(chunk_index=chunk, file_index=file)])
            present = [c for c in want if c in table.column_names]
            cols = {c: _column(table, c, tuple(features[c]["shape"]), features[c]["dtype"]) for c in present}
            for r in rows:
                sel = np.flatnonzero(cols["episode_index"] == r["episode_index"])
                frames = {key_of[f]: cols[f][sel] for f in key_of if f in cols}
                for n, cam in zip(names, cams):  # depth in metres, float32, (T, H, W)
                    d = frames[key_of[n]]
                    d = d[..., 0] if d.ndim == 4 else d
                    if cam.scale != 1.0 or d.dtype != np.float32:
                        d = d.astype(np.float32) * np.float32(cam.scale)
                    frames[key_of[n]] = d
                for n, v in videos.items():
                    frames[img_of[v]] = _decode_video(
                        root / info["video_path"].format(video_key=v, chunk_index=r[f"videos/{v}/chunk_index"],
                                                         file_index=r[f"videos/{v}/file_index"]),
                        float(r[f"videos/{v}/from_timestamp"]), len(sel), fps)
                if "timestamp" not in frames:
                    frames["timestamp"] = cols["timestamp"][sel].astype(np.float64)
                frames["point_cloud"] = depth_clouds(frames, sources, processor, attrs.get("home_rotation"))
                meta = _episode_meta(r, frames, tasks)
                writer.add_episode(frames, **meta)
                next(bar, None)
        for _ in bar:
            pass
        os.replace(tmp, o)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return len(episodes)


def _episode_meta(row: Mapping[str, Any], frames: Mapping[str, np.ndarray], tasks: list[dict]) -> dict[str, Any]:
    task = (row.get("tasks") or [""])[0]
    meta: dict[str, Any] = {"instruction": str(task)[:256]}
    if "success" in row and row["success"] is not None:
        meta["success"] = bool(row["success"])
    elif "next.success" in frames:
        meta["success"] = bool(np.asarray(frames["next.success"]).any())
    for f in ("seed", "source", "duration", "start_time", "instruction"):
        v = row.get(f"dp3/{f}")
        if v is not None:
            meta[f] = v
    meta.setdefault("source", "lerobot")
    return meta

"""The episode store: DP3's zarr layout, crash-safe appends, and read access to ours and the official datasets.

Layout (zarr format 2 by default, Blosc zstd clevel 3 with byte shuffle, time chunks of 10 frames)::

    data/point_cloud (T, N, 3|6) float32    data/depth (T, H, W) float32     data/img (T, H, W, 3) uint8 (optional)
    data/state (T, Ds) float32              data/action (T, Da) float32      data/timestamp (T,) float64
    data/<extra> (T, ...)                   e.g. joint_pos, joint_vel
    meta/episode_ends (E,) int64            cumulative exclusive ends — the commit record
    meta/seed, success, source, duration, start_time, instruction (E,)      per-episode metadata
    .zattrs                                 dataset metadata (schema, robot, task, camera, crop, layouts, versions)

Commit protocol: an append writes the episode's frames past the committed end of every data array, then the
per-episode meta rows, and only then extends ``meta/episode_ends`` (resize, then write the new end). Chunk and
metadata files are replaced atomically by the store, so a process killed at any instant leaves every committed
episode readable; a reader trusts only the longest valid prefix of ``episode_ends`` and the frames below its last
value, and the next append overwrites whatever partial data lies beyond.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

from dp3_toolkit.dataset.errors import (
    CorruptDatasetError,
    IncompatibleDatasetError,
    InvalidEpisodeError,
    NotADatasetError,
)

SCHEMA_VERSION = 1
TIME_CHUNK = 10
#: Per-episode metadata arrays and their dtypes in zarr format 2, where DP3's zarr 2.12 reads fixed-length strings.
#: ``source`` is a short string ("scripted", "keyboard", "hand", ...). Format 3 stores the two string fields in its
#: ``string`` data type (variable-length UTF-8, `_meta_dtype`), which other v3 readers know.
EPISODE_FIELDS: dict[str, str] = {
    "seed": "int64",
    "success": "bool",
    "source": "<U16",
    "duration": "float64",
    "start_time": "float64",
    "instruction": "<U256",
}
#: Metadata keys that must agree between a store and what is appended to it.
COMPATIBILITY_KEYS = (
    "schema_version",
    "robot",
    "task",
    "control_hz",
    "num_points",
    "point_channels",
    "state_names",
    "action_names",
    "crop_box",
    "point_cloud_processing",
    "camera",
    "action_mode",
    "home_rotation",
)


def _meta_dtype(name: str, zarr_format: int = 2) -> Any:
    """The dtype of per-episode field NAME in a store of that zarr format (`EPISODE_FIELDS`)."""
    dtype = EPISODE_FIELDS[name]
    return str if zarr_format == 3 and dtype.startswith("<U") else dtype


def compressor(zarr_format: int = 2) -> Any:
    """DP3's codec: Blosc zstd clevel 3 with byte shuffle (readable by the official code's numcodecs)."""
    if zarr_format == 3:
        from zarr.codecs import BloscCodec

        return BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
    return numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)


def _chunks(frame_shape: tuple[int, ...], itemsize: int) -> tuple[int, ...]:
    """Time chunking: 10 frames for per-frame arrays of ≥ 1 KB (clouds, images), else ~64 KB chunks."""
    frame_bytes = int(np.prod(frame_shape, dtype=np.int64)) * itemsize if frame_shape else itemsize
    t = TIME_CHUNK if frame_bytes >= 1024 else max(TIME_CHUNK, min(4096, (64 * 1024) // max(frame_bytes, 1)))
    return (t, *frame_shape)


def is_url(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an fsspec URL (``s3://bucket/x.zarr``, ``file://…``) rather than a local path."""
    return "://" in str(path)


_is_url = is_url


def _storage_options(path: str, options: dict | None) -> dict | None:
    """fsspec's local file system does not create folders unless asked; object stores need nothing."""
    if path.startswith("file://") and options is None:
        return {"auto_mkdir": True}
    return options


@dataclass(frozen=True)
class EpisodeInfo:
    """Per-episode metadata. ``seed`` is −1 when unknown; ``duration`` is seconds of recorded time; ``instruction``
    is the task in words the operator was given ("" in stores older than the field)."""

    index: int
    start: int
    end: int
    seed: int = -1
    success: bool = True
    source: str = ""
    duration: float = 0.0
    start_time: float = 0.0
    instruction: str = ""

    @property
    def length(self) -> int:
        return self.end - self.start


def _open_group(path: str | os.PathLike, mode: str, storage_options: dict | None = None) -> zarr.Group:
    p = str(path)
    if not _is_url(p) and mode == "r" and not Path(p).exists():
        raise NotADatasetError(f"{p}: no such file or directory; give the path of a .zarr dataset")
    try:
        return zarr.open_group(
            p, mode=mode, storage_options=_storage_options(p, storage_options) if _is_url(p) else None,
            use_consolidated=False,
        )
    except (FileNotFoundError, KeyError, ValueError, TypeError) as exc:
        raise NotADatasetError(f"{p}: not a zarr store ({exc}); give the path of a DP3 .zarr dataset") from exc
    except Exception as exc:  # zarr raises its own GroupNotFoundError etc.
        if type(exc).__name__ in ("GroupNotFoundError", "NodeNotFoundError", "ContainsArrayError"):
            raise NotADatasetError(f"{p}: not a zarr group; give the path of a DP3 .zarr dataset") from exc
        raise


def dataset_exists(path: str | os.PathLike, storage_options: dict | None = None) -> bool:
    """Whether a zarr group already lives at ``path`` (local folder or fsspec URL)."""
    return _store_exists(str(path), storage_options)


def _store_exists(path: str, storage_options: dict | None = None) -> bool:
    """Whether a zarr group already lives at ``path`` (local folder or fsspec URL)."""
    if not _is_url(path):
        return (Path(path) / ".zgroup").exists() or (Path(path) / "zarr.json").exists()
    try:
        zarr.open_group(path, mode="r", storage_options=_storage_options(path, storage_options))
        return True
    except Exception:
        return False


def _array_names(group: zarr.Group) -> list[str]:
    """Array names of a group. A concurrent writer's atomic-rename temp files may show up in a listing; zarr warns
    about them and skips them, which is right."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sorted(group.array_keys())


def committed_ends(ends: np.ndarray, n_frames: int) -> np.ndarray:
    """The longest prefix of ``episode_ends`` that is strictly increasing, positive and within ``n_frames``."""
    ends = np.asarray(ends, dtype=np.int64)
    k = 0
    prev = 0
    for e in ends:
        if e <= prev or e > n_frames:
            break
        prev = int(e)
        k += 1
    return ends[:k].copy()


class Dataset:
    """Read access to a DP3-layout zarr store — ours, or one written by the official generators.

    Only committed episodes are visible: trailing frames of an interrupted append are ignored. Arrays stay lazy;
    `load` reads whole keys into memory (as DP3's ``copy_from_path`` does) and `episode` reads one episode.
    """

    def __init__(self, root: zarr.Group, path: str) -> None:
        self.path = path
        self.root = root
        missing = [k for k in ("data", "meta") if k not in root]
        if not missing and "episode_ends" not in root["meta"]:
            missing = ["meta/episode_ends"]
        if missing:
            raise NotADatasetError(
                f"{path}: not a DP3 dataset (missing {', '.join(missing)}); a DP3 store has data/<key> arrays and "
                f"meta/episode_ends"
            )
        self.data: zarr.Group = root["data"]
        self.meta: zarr.Group = root["meta"]
        self.keys: list[str] = _array_names(self.data)
        self._arrays: dict[str, zarr.Array] = {k: self.data[k] for k in self.keys}  # opened once
        lengths = {k: a.shape[0] for k, a in self._arrays.items()}
        self._raw_frames = min(lengths.values()) if lengths else 0
        raw_ends = self.meta["episode_ends"][:]
        self.episode_ends = committed_ends(raw_ends, self._raw_frames)
        self.n_episodes = len(self.episode_ends)
        self.n_frames = int(self.episode_ends[-1]) if self.n_episodes else 0
        self.has_partial = bool(len(raw_ends) > self.n_episodes or max(lengths.values(), default=0) > self.n_frames)
        self.attrs: dict[str, Any] = self._metadata()
        meta_names = set(_array_names(self.meta))
        # Per-episode metadata is small: read it once.
        self._episode_meta = {n: self.meta[n][: self.n_episodes] for n in EPISODE_FIELDS if n in meta_names}

    # ---- metadata -----------------------------------------------------------------------------------------------
    def _metadata(self) -> dict[str, Any]:
        attrs = dict(self.root.attrs)
        if "schema_version" in attrs:
            return attrs
        # An official DP3 store: infer what we can from the arrays.
        out: dict[str, Any] = {"schema_version": 0, "source_format": "dp3-official", "robot": None, "task": None}
        if "point_cloud" in self.keys:
            n, c = self._arrays["point_cloud"].shape[1:3]
            out.update(num_points=int(n), point_channels=int(c))
        for key, names in (("state", "state_names"), ("action", "action_names")):
            if key in self.keys:
                out[names] = [f"{key}_{i}" for i in range(self._arrays[key].shape[1])]
        out["control_hz"] = 10.0
        return out

    def frame_spec(self) -> dict[str, tuple[tuple[int, ...], str]]:
        """Per-key frame shape and dtype."""
        return {k: (tuple(a.shape[1:]), str(np.dtype(a.dtype))) for k, a in self._arrays.items()}

    # ---- episodes -----------------------------------------------------------------------------------------------
    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.concatenate([[0], self.episode_ends])).astype(np.int64)

    def _check_index(self, i: int) -> int:
        if not -self.n_episodes <= i < self.n_episodes:
            raise IndexError(f"{self.path}: episode {i} does not exist (the dataset has {self.n_episodes} episodes)")
        return i % self.n_episodes

    def episode_info(self, i: int) -> EpisodeInfo:
        i = self._check_index(i)
        start = int(self.episode_ends[i - 1]) if i else 0
        fields: dict[str, Any] = {}
        for name, values in self._episode_meta.items():
            if len(values) > i:
                v = values[i]
                fields[name] = v.item() if hasattr(v, "item") else v
        if "success" in fields:
            fields["success"] = bool(fields["success"])
        for name in ("source", "instruction"):
            if name in fields:
                fields[name] = str(fields[name])
        return EpisodeInfo(index=i, start=start, end=int(self.episode_ends[i]), **fields)

    def episodes(self) -> list[EpisodeInfo]:
        return [self.episode_info(i) for i in range(self.n_episodes)]

    def episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        info = self.episode_info(i)
        return {k: self._read(k, info.start, info.end) for k in (keys or self.keys)}

    def frame(self, i: int, t: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        info = self.episode_info(i)
        if not 0 <= t < info.length:
            raise IndexError(f"{self.path}: episode {i} has {info.length} frames, no frame {t}")
        return {k: self._read(k, info.start + t, info.start + t + 1)[0] for k in (keys or self.keys)}

    def _read(self, key: str, start: int, end: int) -> np.ndarray:
        if key not in self.keys:
            raise KeyError(f"{self.path}: no data/{key} (keys: {', '.join(self.keys)})")
        try:
            return np.asarray(self._arrays[key][start:end])
        except Exception as exc:
            raise CorruptDatasetError(
                f"{self.path}: data/{key} frames {start}-{end} cannot be read ({type(exc).__name__}: {exc}); "
                f"the chunk files are damaged — restore them from a backup or delete the affected episodes"
            ) from exc

    def load(self, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Whole committed arrays in memory (the official ``copy_from_path`` numpy backend)."""
        return {k: self._read(k, 0, self.n_frames) for k in (keys or self.keys)}

    def __repr__(self) -> str:
        return f"Dataset({self.path!r}, episodes={self.n_episodes}, frames={self.n_frames}, keys={self.keys})"


def open_dataset(path: str | os.PathLike, storage_options: dict | None = None) -> Dataset:
    """Open a dataset read-only. ``path`` may be a local path or an fsspec URL (``s3://…``, ``file://…``)."""
    p = str(path)
    return Dataset(_open_group(p, "r", storage_options), p)


class DatasetWriter:
    """Appends whole episodes to a store, committing each one atomically (see the module docstring).

    Use `create` for a new store (refuses an existing one unless ``overwrite``) and `append` to add to an existing
    store after checking compatibility. A writer is meant to be the only one; readers may open the store any time.
    """

    def __init__(self, root: zarr.Group, path: str) -> None:
        self.root = root
        self.path = path
        self.data: zarr.Group = root["data"]
        self.meta: zarr.Group = root["meta"]
        self.zarr_format = int(root.metadata.zarr_format)
        # Array handles are opened once: each lookup in a group re-reads its metadata file.
        self._arrays: dict[str, zarr.Array] = {k: self.data[k] for k in _array_names(self.data)}
        self._meta_arrays: dict[str, zarr.Array] = {k: self.meta[k] for k in _array_names(self.meta)}
        ends = self._meta_arrays["episode_ends"][:]
        lengths = [a.shape[0] for a in self._arrays.values()]
        self._ends = committed_ends(ends, min(lengths) if lengths else 0)
        self._truncate_partial()

    # ---- construction -------------------------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        path: str | os.PathLike,
        metadata: Mapping[str, Any],
        *,
        zarr_format: int = 2,
        overwrite: bool = False,
        storage_options: dict | None = None,
    ) -> DatasetWriter:
        p = str(path)
        if zarr_format not in (2, 3):
            raise ValueError(f"zarr_format must be 2 or 3, got {zarr_format!r}")
        if not overwrite and _store_exists(p, storage_options):
            raise IncompatibleDatasetError(f"{p} already exists; append to it, or pass overwrite=True to replace it")
        root = zarr.open_group(
            p, mode="w", zarr_format=zarr_format,
            storage_options=_storage_options(p, storage_options) if _is_url(p) else None,
        )
        attrs = {"schema_version": SCHEMA_VERSION, **dict(metadata)}
        attrs.setdefault("created", time.time())
        attrs.setdefault("software", software_versions())
        root.attrs.update(_jsonable(attrs))
        root.create_group("data")
        meta = root.create_group("meta")
        meta.create_array("episode_ends", shape=(0,), chunks=(4096,), dtype="int64", compressors=None, fill_value=0)
        w = cls(root, p)
        for name in EPISODE_FIELDS:
            w._meta_arrays[name] = w._create_meta(name, 0)
        return w

    def _create_meta(self, name: str, n: int) -> zarr.Array:
        arr = self.meta.create_array(name, shape=(n,), chunks=(4096,), dtype=_meta_dtype(name, self.zarr_format),
                                     compressors=compressor(self.zarr_format))
        if n:
            arr[:] = np.zeros((n,), dtype=EPISODE_FIELDS[name])
        return arr

    @classmethod
    def append(
        cls,
        path: str | os.PathLike,
        metadata: Mapping[str, Any] | None = None,
        *,
        storage_options: dict | None = None,
    ) -> DatasetWriter:
        """Open an existing store for appending; with ``metadata``, refuse if it differs from the store's."""
        p = str(path)
        ds = open_dataset(p, storage_options)  # validates the layout
        if metadata is not None:
            check_compatible(ds.attrs, metadata, where=p)
        root = _open_group(p, "r+", storage_options)
        return cls(root, p)

    @classmethod
    def open_or_create(
        cls, path: str | os.PathLike, metadata: Mapping[str, Any], *, zarr_format: int = 2,
        storage_options: dict | None = None,
    ) -> DatasetWriter:
        p = str(path)
        exists = _store_exists(p, storage_options)
        if not _is_url(p) and Path(p).exists() and not exists:
            raise NotADatasetError(f"{p} exists but is not a zarr dataset; choose another --out path")
        if exists:
            return cls.append(p, metadata, storage_options=storage_options)
        return cls.create(p, metadata, zarr_format=zarr_format, storage_options=storage_options)

    # ---- state --------------------------------------------------------------------------------------------------
    @property
    def n_episodes(self) -> int:
        return len(self._ends)

    @property
    def n_frames(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.root.attrs)

    def _truncate_partial(self) -> None:
        t, e = self.n_frames, self.n_episodes
        for arr in self._arrays.values():
            if arr.shape[0] != t:
                arr.resize((t, *arr.shape[1:]))
        for name in [*EPISODE_FIELDS, "episode_ends"]:
            arr = self._meta_arrays.get(name)
            if arr is not None and arr.shape[0] != e:
                arr.resize((e,))

    # ---- appending ----------------------------------------------------------------------------------------------
    def add_episode(
        self,
        frames: Mapping[str, np.ndarray],
        *,
        seed: int | None = None,
        success: bool = True,
        source: str = "",
        start_time: float | None = None,
        duration: float | None = None,
        instruction: str = "",
    ) -> int:
        """Append one episode (a dict of (T, ...) arrays, the same keys as the store) and commit it.

        Returns the new episode's index. Frames are validated first; nothing is written if they are invalid.
        ``instruction`` (at most 256 characters) is the task in words, e.g. "put the red cube in the bowl".
        """
        if len(str(instruction)) > 256:
            raise InvalidEpisodeError(f"{self.path}: the instruction has {len(str(instruction))} characters; at most "
                                      f"256 are stored, shorten it")
        frames = {k: np.asarray(v) for k, v in frames.items()}
        length = self._validate(frames)
        t0 = self.n_frames
        for key, value in frames.items():
            if key not in self._arrays:
                self._arrays[key] = self.data.create_array(
                    key,
                    shape=(0, *value.shape[1:]),
                    chunks=_chunks(value.shape[1:], value.dtype.itemsize),
                    dtype=value.dtype,
                    compressors=compressor(self.zarr_format),
                    fill_value=0,
                )
            arr = self._arrays[key]
            arr.resize((t0 + length, *arr.shape[1:]))
            arr[t0 : t0 + length] = value
        e = self.n_episodes
        row = {
            "seed": -1 if seed is None else int(seed),
            "success": bool(success),
            "source": str(source)[:16],
            "duration": float(duration if duration is not None else length / float(self.attrs.get("control_hz", 10))),
            "start_time": float(start_time if start_time is not None else time.time()),
            "instruction": str(instruction),
        }
        for name, value in row.items():
            if name not in self._meta_arrays:  # a field newer than the store: earlier episodes get its default
                self._meta_arrays[name] = self._create_meta(name, e)
            arr = self._meta_arrays[name]
            arr.resize((e + 1,))
            arr[e] = value
        ends = self._meta_arrays["episode_ends"]
        ends.resize((e + 1,))
        ends[e] = t0 + length  # the commit point
        self._ends = np.append(self._ends, t0 + length)
        return e

    def pop_episode(self) -> int:
        """Remove the last committed episode (for "re-record the last one"); returns the remaining count.

        ``episode_ends`` shrinks first — that is the commit point — so a kill leaves either the old or the new
        state; the episode's frames become trailing partial data that the next append overwrites.
        """
        if not self.n_episodes:
            raise InvalidEpisodeError(f"{self.path}: there is no episode to remove")
        e = self.n_episodes - 1
        self._meta_arrays["episode_ends"].resize((e,))
        self._ends = self._ends[:e]
        self._truncate_partial()
        return e

    def _validate(self, frames: dict[str, np.ndarray]) -> int:
        where = self.path
        if not frames:
            raise InvalidEpisodeError(f"{where}: the episode has no arrays")
        lengths = {k: (v.shape[0] if v.ndim else -1) for k, v in frames.items()}
        length = next(iter(lengths.values()))
        if len(set(lengths.values())) != 1:
            detail = ", ".join(f"{k}={n}" for k, n in lengths.items())
            raise InvalidEpisodeError(f"{where}: episode arrays have mismatched lengths ({detail}); all need T frames")
        if length <= 0:
            raise InvalidEpisodeError(f"{where}: the episode has no frames")
        existing = set(self._arrays)
        if existing and set(frames) != existing:
            missing = sorted(existing - set(frames))
            extra = sorted(set(frames) - existing)
            raise IncompatibleDatasetError(
                f"{where}: episode keys differ from the store's (missing: {missing or 'none'}, extra: {extra or 'none'})"
            )
        for key, value in frames.items():
            if key in existing:
                arr = self._arrays[key]
                if tuple(arr.shape[1:]) != value.shape[1:] or np.dtype(arr.dtype) != value.dtype:
                    raise IncompatibleDatasetError(
                        f"{where}: data/{key} frames are {value.shape[1:]} {value.dtype}, the store has "
                        f"{tuple(arr.shape[1:])} {np.dtype(arr.dtype)}"
                    )
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                bad = int(np.argwhere(~np.isfinite(value.reshape(length, -1)).all(axis=1))[0, 0])
                raise InvalidEpisodeError(f"{where}: data/{key} has NaN or inf (first at frame {bad}); not written")
        return length


def check_compatible(have: Mapping[str, Any], want: Mapping[str, Any], where: str) -> None:
    """Raise `IncompatibleDatasetError` naming the first metadata field in which ``want`` differs from ``have``."""
    for key in COMPATIBILITY_KEYS:
        if key in want and key in have and _normalise(have[key]) != _normalise(want[key]):
            raise IncompatibleDatasetError(
                f"{where}: its {key} is {have[key]!r} but the new data's is {want[key]!r}; "
                f"record into a new dataset (another --out) instead"
            )


def _normalise(v: Any) -> Any:
    if isinstance(v, Mapping):
        # A real camera's device record and calibration summary (file path, options, date) describe the session;
        # its name, size, intrinsics and extrinsics are what must match for clouds to be comparable.
        return {k: _normalise(x) for k, x in v.items() if k not in ("extrinsics_note", "source", "calibration")}
    if isinstance(v, (list, tuple)):
        return [_normalise(x) for x in v]
    if isinstance(v, float):
        return round(v, 6)
    if isinstance(v, np.generic):
        return _normalise(v.item())
    return v


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def software_versions() -> dict[str, str]:
    """Versions of the packages that shape recorded data (MuJoCo physics changes between releases)."""
    from importlib import metadata

    out = {}
    for name in ("dp3-toolkit", "mujoco", "mink", "numpy", "zarr", "numcodecs", "fpsample", "open3d"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out

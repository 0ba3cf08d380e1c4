"""Dataset tools behind ``dp3-dataset``: info, validate, stats, delete, merge, reprocess and exports.

Every tool that changes data writes a complete new store first and only then swaps it in (keeping the original as
a backup unless told otherwise), so a failure or a kill leaves the original untouched.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dp3_toolkit.dataset import interventions
from dp3_toolkit.dataset.errors import CorruptDatasetError, DatasetError, IncompatibleDatasetError
from dp3_toolkit.dataset.mcap_log import McapLogger
from dp3_toolkit.dataset.pointcloud import (
    PROCESSING_KEY,
    CropBox,
    PointCloudConfig,
    PointCloudProcessor,
    backproject,
    processing_from_attrs,
)
from dp3_toolkit.dataset.store import COMPATIBILITY_KEYS, Dataset, DatasetWriter, check_compatible, open_dataset

Progress = Callable[[Iterable[Any], int, str], Iterable[Any]]


def _no_progress(it: Iterable[Any], total: int, desc: str) -> Iterable[Any]:
    return it


def tqdm_progress(it: Iterable[Any], total: int, desc: str) -> Iterable[Any]:
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, unit="ep", leave=False)


# ---- inspection -------------------------------------------------------------------------------------------------


def info(ds: Dataset) -> dict[str, Any]:
    lengths = ds.episode_lengths
    eps = ds.episodes()
    succ = [e.success for e in eps]
    return {
        "path": ds.path,
        "zarr_format": int(ds.root.metadata.zarr_format),
        "episodes": ds.n_episodes,
        "frames": ds.n_frames,
        "length": {"min": int(lengths.min()), "mean": float(lengths.mean()), "max": int(lengths.max())}
        if len(lengths) else None,
        "success_rate": float(np.mean(succ)) if succ else None,
        "sources": sorted({e.source for e in eps if e.source}),
        "instructions": {t: sum(e.instruction == t for e in eps) for t in dict.fromkeys(e.instruction for e in eps)
                         if t},
        "interventions": interventions.summary(ds),
        "partial_data_ignored": ds.has_partial,
        "arrays": {
            k: {"shape": list(ds.data[k].shape), "dtype": str(np.dtype(ds.data[k].dtype)),
                "chunks": list(ds.data[k].chunks)}
            for k in ds.keys
        },
        "metadata": ds.attrs,
    }


def validate(path: str | os.PathLike, storage_options: dict | None = None, notes: list[str] | None = None
             ) -> list[str]:
    """Problems found in a store (an empty list means it is valid). Reads every chunk once.

    The trailing frames and rows of an interrupted append (a writer killed inside an episode) are not problems:
    every reader ignores them and the next append overwrites them; they are added to ``notes`` when given."""
    p = str(path)
    try:
        ds = open_dataset(p, storage_options)
    except DatasetError as exc:
        return [str(exc)]
    problems: list[str] = []
    notes = [] if notes is None else notes
    raw_ends = np.asarray(ds.meta["episode_ends"][:])
    if len(raw_ends) != ds.n_episodes:
        notes.append(
            f"{p}: meta/episode_ends has {len(raw_ends) - ds.n_episodes} entries after the last valid one "
            f"(not increasing, or beyond the data); an interrupted append? they are ignored, and the next append "
            f"overwrites them"
        )
    if ds.n_episodes == 0:
        problems.append(f"{p}: the dataset has no episodes")
    for k in ds.keys:
        n = ds.data[k].shape[0]
        if n < ds.n_frames:
            problems.append(f"{p}: data/{k} has {n} frames but episode_ends says {ds.n_frames}")
        elif n > ds.n_frames:
            notes.append(f"{p}: data/{k} has {n - ds.n_frames} frames past the last committed episode (an "
                         f"interrupted append; ignored, and the next append overwrites them)")
    for name in ("seed", "success", "source", "duration", "start_time"):
        if name in ds.meta and ds.meta[name].shape[0] < ds.n_episodes:
            problems.append(f"{p}: meta/{name} has {ds.meta[name].shape[0]} rows for {ds.n_episodes} episodes")
    for k in ds.keys:
        arr = ds.data[k]
        step = max(arr.chunks[0], 1) * 10
        for s in range(0, ds.n_frames, step):
            e = min(s + step, ds.n_frames)
            try:
                block = np.asarray(arr[s:e])
            except Exception as exc:
                problems.append(f"{p}: data/{k} frames {s}-{e} cannot be decoded ({type(exc).__name__}): corrupt chunk")
                continue
            if block.dtype.kind == "f":
                bad = ~np.isfinite(block.reshape(len(block), -1)).all(axis=1)
                if bad.any():
                    problems.append(f"{p}: data/{k} has NaN/inf at frame {s + int(np.argmax(bad))}")
    meta = ds.attrs
    spec = ds.frame_spec()
    if "point_cloud" in spec and meta.get("num_points") not in (None, spec["point_cloud"][0][0]):
        problems.append(f"{p}: metadata num_points={meta['num_points']} but data/point_cloud has "
                        f"{spec['point_cloud'][0][0]} points")
    for key, names in (("state", "state_names"), ("action", "action_names")):
        if key in spec and meta.get(names) is not None and len(meta[names]) != spec[key][0][0]:
            problems.append(f"{p}: metadata {names} has {len(meta[names])} names but data/{key} has "
                            f"{spec[key][0][0]} dimensions")
    cam = meta.get("camera") or {}
    if "depth" in spec and cam.get("width") and tuple(spec["depth"][0]) != (cam["height"], cam["width"]):
        problems.append(f"{p}: metadata camera is {cam['width']}x{cam['height']} but data/depth frames are "
                        f"{spec['depth'][0][1]}x{spec['depth'][0][0]}")
    return problems


def stats(ds: Dataset, keys: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
    """Per-dimension min / max / mean / std of each key; clouds are summarised per xyz axis without padding; a
    dataset of corrected rollouts also gets its takeover counts (``interventions``)."""
    out: dict[str, dict[str, Any]] = {}
    takeovers = interventions.summary(ds)
    if takeovers is not None:
        out["interventions"] = {k: v for k, v in takeovers.items() if k != "per_episode"}
    for k in keys or ds.keys:
        a = ds.load([k])[k]
        if a.dtype.kind not in "fiub" or a.ndim == 0:
            continue
        if k == "point_cloud":
            flat = a.reshape(-1, a.shape[-1])
            real = np.abs(flat[:, :3]).sum(axis=1) > 0
            out[k] = {"padding_fraction": float(1.0 - real.mean()), **_moments(flat[real][:, :3])}
        elif a.ndim <= 2:
            out[k] = _moments(a.reshape(len(a), -1).astype(np.float64))
        else:
            out[k] = _moments(a.reshape(-1, 1).astype(np.float64))
    return out


def _moments(a: np.ndarray) -> dict[str, list[float]]:
    if len(a) == 0:
        return {"min": [], "max": [], "mean": [], "std": []}
    return {"min": a.min(0).tolist(), "max": a.max(0).tolist(), "mean": a.mean(0).tolist(), "std": a.std(0).tolist()}


# ---- rewriting ----------------------------------------------------------------------------------------------


def copy_episodes(
    src: Dataset,
    writer: DatasetWriter,
    indices: Sequence[int],
    transform: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None,
    progress: Progress = _no_progress,
    desc: str = "copy",
) -> None:
    for i in progress(indices, len(indices), desc):
        frames = src.episode(i)
        if transform is not None:
            frames = transform(frames)
        e = src.episode_info(i)
        writer.add_episode(frames, seed=e.seed, success=e.success, source=e.source, start_time=e.start_time,
                           duration=e.duration, instruction=e.instruction)


def _sibling(path: str, tag: str) -> str:
    p = Path(path)
    return str(p.with_name(f"{p.name}.{tag}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"))


def recover_interrupted(path: str | os.PathLike) -> list[str]:
    """Clean up after a rewrite (delete, merge, reprocess) that was killed: remove the half-built
    ``DATASET.tmp-*`` folders whose process is gone, and if the kill fell between the two renames of a swap (the
    dataset moved to its backup, the new copy not yet in place) put the backup — the original — back. Returns one
    line per action, for the user. Folders of a rewrite still running are left alone."""
    p = Path(str(path))
    if "://" in str(path) or not p.parent.is_dir():
        return []
    notes: list[str] = []

    def dead(sibling: Path) -> bool:
        try:
            pid = int(sibling.name.rsplit("-", 1)[1])
        except (IndexError, ValueError):
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
        return False

    tmps = sorted(s for s in p.parent.glob(f"{p.name}.tmp-*") if dead(s))
    if not p.exists() and tmps:
        baks = sorted(s for s in p.parent.glob(f"{p.name}.bak-*") if dead(s))
        if baks:
            os.replace(baks[-1], p)
            notes.append(f"restored {p} from {baks[-1].name}: a rewrite was interrupted between its two renames")
    for s in tmps:
        shutil.rmtree(s, ignore_errors=True)
        notes.append(f"removed {s.name}, left beside {p.name} by an interrupted rewrite (the dataset is intact)")
    return notes


def _build_beside(path: str, build: Callable[[str], None]) -> str:
    """Build a store in a temporary folder beside ``path`` (removed again if building fails); returns it."""
    tmp = _sibling(path, "tmp")
    try:
        build(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp


def _rewrite(path: str, build: Callable[[str], None], backup: bool) -> str | None:
    """Build a replacement store beside ``path``, then swap it in. Returns the backup path (or None)."""
    tmp = _build_beside(path, build)
    bak = _sibling(path, "bak")
    os.replace(path, bak)
    os.replace(tmp, path)
    if not backup:
        shutil.rmtree(bak)
        return None
    return bak


def delete_episodes(
    path: str | os.PathLike, episodes: Iterable[int], *, backup: bool = True, progress: Progress = _no_progress
) -> tuple[list[int], str | None]:
    """Remove exactly the named episodes (indices as shown by ``info``). Returns (deleted, backup path)."""
    p = str(path)
    ds = open_dataset(p)
    wanted = sorted(set(int(e) for e in episodes))
    if not wanted:
        raise DatasetError(f"{p}: name at least one episode to delete")
    bad = [e for e in wanted if not 0 <= e < ds.n_episodes]
    if bad:
        raise DatasetError(f"{p}: episodes {bad} do not exist (valid: 0-{ds.n_episodes - 1}); nothing was deleted")
    keep = [i for i in range(ds.n_episodes) if i not in set(wanted)]

    def build(tmp: str) -> None:
        w = DatasetWriter.create(tmp, ds.attrs, zarr_format=int(ds.root.metadata.zarr_format))
        copy_episodes(ds, w, keep, progress=progress, desc="rewrite")

    return wanted, _rewrite(p, build, backup)


def merge(inputs: Sequence[str | os.PathLike], out: str | os.PathLike, *, progress: Progress = _no_progress) -> int:
    """Concatenate datasets with the same layout and metadata into a new store at ``out``."""
    if len(inputs) < 2:
        raise DatasetError("merge needs at least two input datasets")
    o = str(out)
    if Path(o).exists():
        raise DatasetError(f"{o} already exists; merge writes a new dataset, choose another -o path")
    sets = [open_dataset(p) for p in inputs]
    first = sets[0]
    for ds in sets[1:]:
        check_compatible(first.attrs, {k: v for k, v in ds.attrs.items() if k in COMPATIBILITY_KEYS}, where=ds.path)
        if ds.frame_spec() != first.frame_spec():
            raise IncompatibleDatasetError(
                f"{ds.path}: its arrays {ds.frame_spec()} differ from {first.path}'s {first.frame_spec()}"
            )

    def build(tmp: str) -> None:
        w = DatasetWriter.create(tmp, {**first.attrs, "merged_from": [str(p) for p in inputs]})
        for ds in sets:
            copy_episodes(ds, w, list(range(ds.n_episodes)), progress=progress, desc=f"merge {Path(ds.path).name}")

    os.replace(_build_beside(o, build), o)
    return sum(ds.n_episodes for ds in sets)


def moving_camera_pose(state: np.ndarray, home_rotation, T_flange_camera) -> np.ndarray:
    """Camera-to-base of an eye-in-hand camera at one frame: the TCP pose in ``state`` (position, rotation vector
    relative to ``home_rotation``) times the calibrated ``T_flange_camera``."""
    import cv2

    s = np.asarray(state, np.float64)
    tcp = np.eye(4)
    tcp[:3, :3] = cv2.Rodrigues(s[3:6])[0] @ np.asarray(home_rotation, np.float64)
    tcp[:3, 3] = s[:3]
    return tcp @ np.asarray(T_flange_camera, np.float64)


@dataclass(frozen=True)
class CloudCamera:
    """One stored camera for regenerating clouds: its depth (and RGB) arrays, OpenCV intrinsics, and either a fixed
    camera-to-base ``extrinsics`` or the eye-in-hand ``T_flange_camera`` placed per frame by the TCP."""

    depth_key: str
    img_key: str
    intrinsics: np.ndarray
    extrinsics: np.ndarray | None = None
    T_flange_camera: np.ndarray | None = None


def camera_arrays(record: Mapping[str, Any], index: int) -> tuple[str, str]:
    """The data keys of a stored camera's depth and RGB: the record's ``depth_key`` (records older than it: ``depth``
    for the first camera, ``depth_<name>`` for the others) and the matching ``img`` key."""
    depth = str(record.get("depth_key") or ("depth" if index == 0 else f"depth_{record.get('name')}"))
    return depth, "img" + depth[len("depth"):]


def depth_clouds(frames: Mapping[str, np.ndarray], cameras: Sequence[CloudCamera], processor: PointCloudProcessor,
                 home_rotation=None) -> np.ndarray:
    """Each frame's cloud from stored depth: every camera's valid pixels in the base frame, in camera order (with
    their colours when the processor uses RGB), processed once — what recording computed."""
    use_rgb = processor.config.use_rgb
    out = []
    for t in range(len(frames[cameras[0].depth_key])):
        pts, cols = [], []
        for cam in cameras:
            T = cam.extrinsics if cam.extrinsics is not None else moving_camera_pose(
                frames["state"][t], home_rotation, cam.T_flange_camera)
            p, valid = backproject(frames[cam.depth_key][t], cam.intrinsics, T)
            pts.append(p[valid])
            if use_rgb:
                cols.append(frames[cam.img_key][t].reshape(-1, 3)[valid])
        out.append(processor(np.concatenate(pts), np.concatenate(cols) if use_rgb else None))
    return np.stack(out)


def reprocess(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    crop: CropBox | None = None,
    num_points: int | None = None,
    use_rgb: bool = False,
    voxel_size: float | None = None,
    outlier_neighbors: int | None = None,
    camera: dict[str, Any] | None = None,
    progress: Progress = _no_progress,
) -> int:
    """Regenerate every frame's cloud from stored depth and camera metadata into a new store at ``out``: every
    camera the recording fused, in the base frame, processed once; the new processing settings are recorded in its
    ``point_cloud_processing`` attribute. A setting not given (None) is the recording's own (its processing record:
    voxel grid, outlier filter, sampling, colour), so no option gives back the stored clouds; ``voxel_size=0`` and
    ``outlier_neighbors=0`` turn those filters off. ``camera`` replaces the (first) camera's record (e.g. a new
    calibration's extrinsics) and is written to the new store."""
    p, o = str(path), str(out)
    ds = open_dataset(p)
    if Path(o).exists():
        raise DatasetError(f"{o} already exists; reprocess writes a new dataset, choose another output path")
    recorded = processing_from_attrs(ds.attrs)
    use_rgb = use_rgb or bool(recorded is not None and recorded.use_rgb)
    stored = list(ds.attrs.get("cameras") or [ds.attrs.get("camera") or {}])
    records = [camera if camera is not None else stored[0], *stored[1:]]  # every camera the recording fused
    sources = []
    for i, cam in enumerate(records):
        depth_key, img_key = camera_arrays(stored[i], i)
        moving = "T_flange_camera" in cam and "home_rotation" in ds.attrs and "state" in ds.keys  # eye-in-hand
        if depth_key not in ds.keys or "intrinsics" not in cam or not ("extrinsics" in cam or moving):
            raise DatasetError(f"{p}: reprocessing needs data/{depth_key} and camera intrinsics/extrinsics in the "
                               f"metadata")
        if use_rgb and img_key not in ds.keys:
            raise DatasetError(f"{p}: --rgb needs data/{img_key} (record with RGB on)")
        sources.append(CloudCamera(depth_key, img_key, np.asarray(cam["intrinsics"]),
                                   None if moving else np.asarray(cam["extrinsics"]),
                                   np.asarray(cam["T_flange_camera"]) if moving else None))
    cam = records[0]
    old_crop = ds.attrs.get("crop_box")
    crop = crop or (CropBox(tuple(old_crop[0]), tuple(old_crop[1])) if old_crop else None)
    n = num_points or int(ds.attrs.get("num_points") or ds.data["point_cloud"].shape[1])
    was = recorded or PointCloudConfig(num_points=n)
    voxel = was.voxel_size if voxel_size is None else (voxel_size or None)
    proc = PointCloudProcessor(PointCloudConfig(
        num_points=n, crop=crop, use_rgb=use_rgb, fps=was.fps, voxel_size=voxel,
        outlier_neighbors=was.outlier_neighbors if outlier_neighbors is None else outlier_neighbors,
        outlier_std=was.outlier_std))
    def transform(frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {**frames, "point_cloud": depth_clouds(frames, sources, proc, ds.attrs.get("home_rotation"))}

    meta = {**ds.attrs, "camera": cam, **({"cameras": records} if "cameras" in ds.attrs else {}), "num_points": n, "point_channels": proc.config.channels,
            "crop_box": crop.as_list() if crop else None, PROCESSING_KEY: proc.config.to_record(),
            "reprocessed_from": p}
    def build(tmp: str) -> None:
        w = DatasetWriter.create(tmp, meta)
        copy_episodes(ds, w, list(range(ds.n_episodes)), transform=transform, progress=progress, desc="reprocess")

    os.replace(_build_beside(o, build), o)
    return ds.n_episodes


# ---- exports ------------------------------------------------------------------------------------------------


def export_mcap(path: str | os.PathLike, out: str | os.PathLike, *, progress: Progress = _no_progress) -> int:
    """Write the dataset as one of our MCAP logs (opens in Foxglove; `import-mcap` reads it back)."""
    ds = open_dataset(path)
    hz = float(ds.attrs.get("control_hz") or 10.0)
    state_names = ds.attrs.get("state_names") or []
    action_names = ds.attrs.get("action_names") or []
    cam = ds.attrs.get("camera") or {}
    tmp = f"{out}.tmp-{os.getpid()}"
    t = 0.0
    with McapLogger(tmp, {k: v for k, v in ds.attrs.items()}) as log:
        for i in progress(range(ds.n_episodes), ds.n_episodes, "export"):
            e = ds.episode_info(i)
            frames = ds.episode(i)
            log.log_event(t, "start", i, e.seed)
            if "intrinsics" in cam:
                log.log_calibration(t, np.asarray(cam["intrinsics"]), cam["width"], cam["height"])
            names = ds.attrs.get("joint_names") or []
            for f in range(e.length):
                log.log_frame(t + f / hz, {k: v[f] for k, v in frames.items()}, names, state_names, action_names)
            t += e.length / hz
            log.log_event(t, "save", i, e.seed, e.success)
            t += 1.0
    os.replace(tmp, out)
    return ds.n_episodes


def export_ply(
    path: str | os.PathLike,
    out_dir: str | os.PathLike,
    episodes: Sequence[int] | None = None,
    *,
    fmt: str = "ply",
    progress: Progress = _no_progress,
) -> list[str]:
    """Write each frame's cloud (padding removed) as PLY or PCD through open3d; returns the file names."""
    import open3d as o3d

    if fmt not in ("ply", "pcd"):
        raise DatasetError(f"format must be ply or pcd, got {fmt!r}")
    ds = open_dataset(path)
    if "point_cloud" not in ds.keys:
        raise DatasetError(f"{path}: no data/point_cloud to export")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen = list(range(ds.n_episodes)) if episodes is None else [int(e) for e in episodes]
    for e in chosen:
        ds.episode_info(e)  # raises IndexError for a bad index
    files = []
    for e in progress(chosen, len(chosen), "export"):
        clouds = ds.episode(e, ["point_cloud"])["point_cloud"]
        for f, cloud in enumerate(clouds):
            real = cloud[np.abs(cloud[:, :3]).sum(axis=1) > 0]
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(real[:, :3].astype(np.float64)))
            if cloud.shape[1] >= 6:
                pc.colors = o3d.utility.Vector3dVector(np.clip(real[:, 3:6] / 255.0, 0, 1).astype(np.float64))
            name = out / f"episode{e:04d}_frame{f:05d}.{fmt}"
            if not o3d.io.write_point_cloud(str(name), pc, write_ascii=False):
                raise CorruptDatasetError(f"open3d could not write {name}")
            files.append(str(name))
    return files

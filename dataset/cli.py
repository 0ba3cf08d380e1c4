"""``dp3-dataset``: inspect, check and edit DP3 zarr datasets, and move them to and from MCAP, LeRobot v3 and PLY."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dp3_toolkit.dataset import tools
from dp3_toolkit.dataset.errors import DatasetError
from dp3_toolkit.dataset.mcap_import import TopicMap, import_dp3_log, import_ros2, is_dp3_log
from dp3_toolkit.dataset.pointcloud import CropBox
from dp3_toolkit.dataset.store import open_dataset


def _crop(values: list[float] | None) -> CropBox | None:
    if values is None:
        return None
    return CropBox(tuple(values[:3]), tuple(values[3:]))


def _pose_file(path: str):
    """A camera-to-base 4×4 from a dp3-calibrate file (eye-to-hand) or a JSON matrix."""
    import numpy as np

    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"--extrinsics {path}: cannot be read as JSON ({exc})") from None
    if isinstance(doc, dict):
        if "T_flange_camera" in doc:
            raise DatasetError(f"--extrinsics {path} is an eye-in-hand calibration; the import needs a fixed camera's "
                               f"camera-to-base pose")
        doc = doc.get("T_base_camera", doc.get("extrinsics"))
    T = np.asarray(doc, dtype=float) if doc is not None else np.zeros(0)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DatasetError(f"--extrinsics {path}: expected a 4x4 rigid transform (a list of 4 rows, or a "
                           f"dp3-calibrate file), got shape {T.shape}")
    return T


def _print_info(d: dict) -> None:
    print(f"{d['path']}  (zarr format {d['zarr_format']})")
    print(f"  episodes: {d['episodes']}   frames: {d['frames']}", end="")
    if d["length"]:
        lg = d["length"]
        print(f"   length min/mean/max: {lg['min']}/{lg['mean']:.1f}/{lg['max']}", end="")
    print()
    if d["success_rate"] is not None:
        print(f"  success rate: {100 * d['success_rate']:.1f} %   sources: {', '.join(d['sources']) or '-'}")
    if d.get("instructions"):
        print("  instructions: " + "; ".join(f'"{t}" ({n})' for t, n in d["instructions"].items()))
    iv = d.get("interventions")
    if iv is not None:
        print(f"  takeovers: {iv['takeovers']} in {iv['episodes_with_takeovers']} of {d['episodes']} episodes; "
              f"{iv['human_frames']} of {iv['human_frames'] + iv['policy_frames']} frames by the operator")
        if iv["failed_corrections"]:
            bad = " ".join(map(str, iv["failed_corrections"]))
            print(f"  failed corrections (marked unsuccessful): episodes {bad} — `dp3-dataset delete {d['path']} "
                  f"{bad} --yes` leaves them out of training")
    if d["partial_data_ignored"]:
        print("  note: trailing data of an interrupted append is ignored (the next append overwrites it)")
    print("  arrays:")
    for k, a in d["arrays"].items():
        print(f"    {k:12s} {str(tuple(a['shape'])):22s} {a['dtype']:8s} chunks {tuple(a['chunks'])}")
    m = d["metadata"]
    keys = ("robot", "task", "control_hz", "num_points", "point_channels", "action_mode", "crop_box")
    print("  metadata: " + ", ".join(f"{k}={m[k]}" for k in keys if m.get(k) is not None))
    if m.get("state_names"):
        print(f"  state:  {', '.join(m['state_names'])}")
    if m.get("action_names"):
        print(f"  action: {', '.join(m['action_names'])}")
    if m.get("software"):
        print("  recorded with: " + ", ".join(f"{k} {v}" for k, v in m["software"].items()))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dp3-dataset", description=__doc__)
    sub = ap.add_subparsers(dest="verb", required=True)

    p = sub.add_parser("info", help="episodes, lengths, shapes, success rate, metadata")
    p.add_argument("dataset")
    p.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("validate", help="check shapes, dtypes, NaN/inf, episode_ends, metadata (exit 1 on problems)")
    p.add_argument("dataset")

    p = sub.add_parser("stats", help="per-dimension min/max/mean/std")
    p.add_argument("dataset")
    p.add_argument("--keys", nargs="*")

    p = sub.add_parser("delete", help="delete episodes (dry run unless --yes)")
    p.add_argument("dataset")
    p.add_argument("episodes", nargs="+", type=int)
    p.add_argument("--yes", action="store_true", help="really delete")
    p.add_argument("--no-backup", action="store_true", help="do not keep the original as DATASET.bak-*")

    p = sub.add_parser("merge", help="concatenate compatible datasets into a new one")
    p.add_argument("inputs", nargs="+")
    p.add_argument("-o", "--out", required=True)

    p = sub.add_parser("reprocess", help="regenerate point clouds from stored depth into a new dataset")
    p.add_argument("dataset")
    p.add_argument("-o", "--out", required=True)
    p.add_argument("--crop", nargs=6, type=float, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"))
    p.add_argument("--num-points", type=int)
    p.add_argument("--rgb", action="store_true", help="6-channel clouds coloured from data/img")
    p.add_argument("--voxel-size", type=float, metavar="M",
                   help="voxel downsampling (m) before sampling (default: the recording's; 0: none)")
    p.add_argument("--outliers", type=int, metavar="K",
                   help="statistical outlier removal over K neighbours (2 std) before sampling (default: the "
                        "recording's; 0: none)")

    p = sub.add_parser("export-mcap", help="write the dataset as an MCAP log (Foxglove)")
    p.add_argument("dataset")
    p.add_argument("-o", "--out", required=True)

    p = sub.add_parser("import-mcap", help="build a dataset from our MCAP logs or ROS 2 bags")
    p.add_argument("inputs", nargs="+")
    p.add_argument("-o", "--out", required=True)
    p.add_argument("--topic", action="append", default=[], metavar="FIELD=/topic",
                   help="ROS 2: map a field (depth, camera_info, point_cloud, rgb, joint_states, action) to a topic")
    p.add_argument("--mapping", help="ROS 2: a JSON or YAML file with 'topics' and options")
    p.add_argument("--control-hz", type=float)
    p.add_argument("--num-points", type=int)
    p.add_argument("--crop", nargs=6, type=float, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"))

    p = sub.add_parser("export-lerobot", help="write the dataset as a LeRobotDataset v3.0 folder (depth, clouds)")
    p.add_argument("dataset")
    p.add_argument("out", help="the new folder (must not exist)")
    p.add_argument("--crf", type=int, default=30, help="AV1 quality of the RGB videos (lower is better; LeRobot's "
                                                       "default 30)")

    p = sub.add_parser("import-lerobot", help="build a dataset from a LeRobotDataset v3.0 folder with depth")
    p.add_argument("src", help="the LeRobotDataset folder (meta/info.json, data/, videos/)")
    p.add_argument("out", help="the new DP3 dataset (must not exist)")
    p.add_argument("--depth", action="append", default=[], metavar="FEATURE",
                   help="a depth feature to back-project (repeatable; default: every feature named *depth*)")
    p.add_argument("--intrinsics", action="append", nargs=4, type=float, default=[],
                   metavar=("FX", "FY", "CX", "CY"), help="pinhole intrinsics (pixels), one per depth feature, "
                                                          "when the metadata has none")
    p.add_argument("--extrinsics", action="append", default=[], metavar="FILE",
                   help="camera-to-base pose, one per depth feature: a dp3-calibrate file (eye-to-hand) or a JSON "
                        "4x4 matrix")
    p.add_argument("--depth-scale", type=float, help="metres per stored depth unit (e.g. 0.001 for millimetres)")
    p.add_argument("--crop", nargs=6, type=float, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"))
    p.add_argument("--num-points", type=int)
    p.add_argument("--rgb", action="store_true", help="6-channel clouds coloured from the RGB videos")

    p = sub.add_parser("export-ply", help="write frames' clouds as PLY or PCD files (open3d)")
    p.add_argument("dataset")
    p.add_argument("-o", "--out", required=True, help="output folder")
    p.add_argument("--episodes", nargs="*", type=int)
    p.add_argument("--format", choices=("ply", "pcd"), default="ply")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    progress = tools.tqdm_progress if sys.stderr.isatty() else tools._no_progress
    try:
        return _run(args, progress)
    except (DatasetError, ValueError, IndexError, KeyError, FileExistsError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"dp3-dataset {args.verb}: error: {msg}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace, progress) -> int:
    for path in {getattr(args, "dataset", None), getattr(args, "out", None), *(getattr(args, "inputs", None) or [])}:
        for note in tools.recover_interrupted(path) if path else []:
            print(f"dp3-dataset: {note}", file=sys.stderr)
    if args.verb == "info":
        d = tools.info(open_dataset(args.dataset))
        if args.json:
            print(json.dumps(d, indent=2, default=str))
        else:
            _print_info(d)
        return 0
    if args.verb == "validate":
        notes: list[str] = []
        problems = tools.validate(args.dataset, notes=notes)
        for note in notes:
            print(f"note: {note}")
        if problems:
            for pr in problems:
                print(f"problem: {pr}", file=sys.stderr)
            print(f"{args.dataset}: {len(problems)} problem(s)", file=sys.stderr)
            return 1
        ds = open_dataset(args.dataset)
        print(f"{args.dataset}: valid ({ds.n_episodes} episodes, {ds.n_frames} frames)")
        return 0
    if args.verb == "stats":
        print(json.dumps(tools.stats(open_dataset(args.dataset), args.keys), indent=2))
        return 0
    if args.verb == "delete":
        ds = open_dataset(args.dataset)
        bad = [e for e in args.episodes if not 0 <= e < ds.n_episodes]
        if bad:
            raise DatasetError(f"{args.dataset}: episodes {bad} do not exist (valid: 0-{ds.n_episodes - 1}); "
                               f"nothing was deleted")
        lengths = ds.episode_lengths
        for e in sorted(set(args.episodes)):
            print(f"episode {e}: {lengths[e]} frames")
        if not args.yes:
            print(f"dry run: would delete {len(set(args.episodes))} of {ds.n_episodes} episodes; "
                  f"add --yes to delete them")
            return 0
        deleted, backup = tools.delete_episodes(args.dataset, args.episodes, backup=not args.no_backup,
                                                progress=progress)
        print(f"deleted {len(deleted)} episode(s); {ds.n_episodes - len(deleted)} remain"
              + (f"; the original is kept as {backup}" if backup else ""))
        return 0
    if args.verb == "merge":
        n = tools.merge(args.inputs, args.out, progress=progress)
        print(f"wrote {args.out} with {n} episodes")
        return 0
    if args.verb == "reprocess":
        n = tools.reprocess(args.dataset, args.out, crop=_crop(args.crop), num_points=args.num_points,
                            use_rgb=args.rgb, voxel_size=args.voxel_size, outlier_neighbors=args.outliers,
                            progress=progress)
        print(f"wrote {args.out} with {n} reprocessed episodes")
        return 0
    if args.verb == "export-mcap":
        n = tools.export_mcap(args.dataset, args.out, progress=progress)
        print(f"wrote {args.out} ({n} episodes)")
        return 0
    if args.verb == "import-mcap":
        for path in args.inputs:
            if not Path(path).is_file():
                raise DatasetError(f"{path}: no such file")
        if Path(args.out).exists():
            raise DatasetError(f"{args.out} already exists; import writes a new dataset, choose another -o path")
        if not args.topic and not args.mapping and all(is_dp3_log(p) for p in args.inputs):
            if len(args.inputs) != 1:
                raise DatasetError("import one dp3-toolkit log at a time (merge the results afterwards)")
            n = import_dp3_log(args.inputs[0], args.out)
        else:
            opts = {k: v for k, v in (("control_hz", args.control_hz), ("num_points", args.num_points)) if v}
            if args.crop:
                opts["crop"] = [args.crop[:3], args.crop[3:]]
            if args.mapping:
                mapping = TopicMap.from_file(args.mapping)
                for k, v in opts.items():
                    setattr(mapping, k, _crop(args.crop) if k == "crop" else v)
                mapping.topics.update(TopicMap.from_pairs(args.topic).topics)
            else:
                if not args.topic:
                    raise DatasetError("a ROS 2 bag needs a topic mapping: --topic FIELD=/topic ... or --mapping FILE")
                mapping = TopicMap.from_pairs(args.topic, **opts)
            n = import_ros2(args.inputs, args.out, mapping)
        print(f"wrote {args.out} with {n} episode(s)")
        return 0
    if args.verb == "export-lerobot":
        from dp3_toolkit.dataset.lerobot import export_lerobot

        n = export_lerobot(args.dataset, args.out, crf=args.crf, progress=progress)
        print(f"wrote {args.out}: LeRobotDataset v3.0 with {n} episode(s)")
        return 0
    if args.verb == "import-lerobot":
        from dp3_toolkit.dataset.lerobot import import_lerobot

        notes: list[str] = []
        n = import_lerobot(args.src, args.out, depth=args.depth, intrinsics=args.intrinsics,
                           extrinsics=[_pose_file(f) for f in args.extrinsics], depth_scale=args.depth_scale,
                           crop=_crop(args.crop), num_points=args.num_points, use_rgb=True if args.rgb else None,
                           progress=progress, notes=notes)
        for note in notes:
            print(f"note: {note}")
        print(f"wrote {args.out} with {n} episode(s)")
        return 0
    if args.verb == "export-ply":
        files = tools.export_ply(args.dataset, args.out, args.episodes, fmt=args.format, progress=progress)
        print(f"wrote {len(files)} {args.format.upper()} files to {args.out}")
        return 0
    raise AssertionError(args.verb)


if __name__ == "__main__":
    sys.exit(main())

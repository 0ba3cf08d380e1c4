"""``dp3-collect``: record demonstrations into a DP3 dataset, by keyboard, by hand tracking or by scripted expert.

Examples::

    dp3-collect --robot gripper --source scripted --episodes 10          # headless, the task's expert
    dp3-collect --robot gripper                                           # keyboard teleop, browser view
    dp3-collect --robot allegro --task drill --source scripted --workers 2
    dp3-collect --robot allegro --hand-source webcam:0                   # hand tracking, browser view
    dp3-collect --robot allegro --hand-source video:hand.mp4 --no-browser --keep-failures   # headless replay
    dp3-collect --robot gripper --source spacemouse                      # a 3Dconnexion SpaceMouse
    dp3-collect --robot sim:gripper --source gamepad --frame tool         # an Xbox / PlayStation pad
    dp3-collect --robot franka:172.16.0.2 --camera realsense --calibration calib.json --no-browser
                --workspace 0.3 -0.3 0.02 0.75 0.3 0.5 --task pick_cube   # a real arm, over SSH
    dp3-collect --robot sim:gripper --no-browser      # the workcell in its own real-time process, as a real arm

``--robot gripper|allegro`` is the simulated task in this process. ``--robot sim[:ROBOT]``, ``franka:HOST``,
``xarm:IP`` and ``ur:IP`` go through the robot interface and its safety layer (workspace box, TCP speed, watchdog):
the same teleop and the same dataset layout; without a success detector (hardware) saving an episode (Enter) marks
it successful.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from dp3_toolkit.collect.sim.gl import choose_gl_backend

choose_gl_backend()

from dp3_toolkit.collect.sim.camera import CameraConfig  # noqa: E402
from dp3_toolkit.collect.errors import WorkcellError  # noqa: E402
from dp3_toolkit.collect.recording import dataset_metadata, log_episode, mcap_path_for  # noqa: E402
from dp3_toolkit.collect.sim.robots import get_robot, list_robots  # noqa: E402
from dp3_toolkit.collect.sim.tasks import default_task, list_tasks, make_task  # noqa: E402
from dp3_toolkit.collect.sim.tasks.base import TaskConfig  # noqa: E402
from dp3_toolkit.dataset.errors import DatasetError  # noqa: E402
from dp3_toolkit.dataset.mcap_log import McapLogger  # noqa: E402
from dp3_toolkit.dataset.store import DatasetWriter, dataset_exists, is_url, open_dataset  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dp3-collect", description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                                 epilog=device_help())
    ap.add_argument("--robot", default="gripper",
                    help=f"robot: {', '.join(list_robots())} (the simulated task, default gripper), or through the "
                         f"robot interface: sim[:ROBOT] (the workcell in its own real-time process), franka:HOST, "
                         f"xarm:IP, ur:IP")
    ap.add_argument("--task", help="task (default: the robot's short task: lift for gripper, hand_lift for allegro)")
    ap.add_argument("--instruction", metavar="TEXT",
                    help="the task in words, stored with every episode of this session (default: the built-in "
                         "task's description, else the task name); LeRobot exports carry it as the episode's task")
    ap.add_argument("--out", help="dataset path (default data/<task>.zarr); an existing dataset is appended to")
    ap.add_argument("--source", choices=("keyboard", "hand", "scripted", "spacemouse", "gamepad"),
                    help="who drives the robot (default: keyboard for gripper, hand for allegro); spacemouse and "
                         "gamepad: a 6-DoF teleop device (buttons below), the keyboard keys still work beside it")
    ap.add_argument("--episodes", type=int, help="episodes to save (scripted: default 10; teleop: until quit)")
    ap.add_argument("--seed", type=int, help="first scene seed (default 0, or after the dataset's last seed)")
    ap.add_argument("--control-hz", type=float, default=10.0)
    ap.add_argument("--port", type=int, default=8080, help="browser view port (teleop)")
    ap.add_argument("--host", default="127.0.0.1", help="browser view address (default: this machine only)")
    ap.add_argument("--no-browser", action="store_true", help="teleop from the terminal only")
    ap.add_argument("--workers", type=int, default=1, help="scripted: parallel worker processes")
    ap.add_argument("--keep-failures", action="store_true", help="also keep episodes the task's detector failed")
    ap.add_argument("--scenes", choices=("cover", "spread", "sequential"), default="cover",
                    help="scripted: which scene seeds to record — 'cover' (default): the seeds (from a pool of 20 "
                         "per episode, starting at --seed) whose placements spread most evenly over the task's "
                         "randomization; 'spread': as evenly, and also out to both ends of every randomization range "
                         "(a Latin hypercube from the same pool); 'sequential': consecutive seeds from --seed")
    ap.add_argument("--scripted-until", choices=("done", "success"), default="done",
                    help="scripted: end each demonstration when the expert has finished its motion ('done', the "
                         "default), or at the instant the task's success detector fires ('success'; a policy "
                         "trained on those demonstrations learns to stop exactly at the detector's threshold)")
    ap.add_argument("--expert-noise", type=float, default=0.0, metavar="M",
                    help="scripted: execute the expert's actions with a smooth random TCP offset of M metres (std) "
                         "while recording its own actions (noise-injected demonstrations)")
    ap.add_argument("--no-mcap", action="store_true", help="do not write the raw MCAP session log")
    ap.add_argument("--camera", action="append", metavar="CAMERA",
                    help="depth camera, repeatable to fuse several into one cloud: sim or sim:front (default, the "
                         "workcell's front camera), sim:side (the workcell's side camera; --camera sim --camera "
                         "sim:side fuses both), realsense (the first connected "
                         "RealSense), realsense:SERIAL, realsense-file:PATH (a RealSense recording played back), or "
                         "mcap:PATH[,DEPTH_TOPIC,INFO_TOPIC] (a ROS 2 recording); a real camera needs --calibration")
    ap.add_argument("--calibration", metavar="FILE", action="append",
                    help="dp3-calibrate file placing a real camera in the base frame; with several real --camera, one "
                         "--calibration each, in the same order")
    ap.add_argument("--max-camera-skew", type=float, default=0.05, metavar="S",
                    help="several real cameras: the most their matched frames may be apart, seconds (default 0.05)")
    ap.add_argument("--camera-filters", default="", metavar="LIST",
                    help="real camera: comma-separated RealSense post-processing filters applied to depth, in order "
                         "(decimation, threshold, spatial, temporal, hole_filling)")
    ap.add_argument("--width", type=int, default=84, help="depth camera width (px)")
    ap.add_argument("--height", type=int, default=84, help="depth camera height (px)")
    ap.add_argument("--rgb", action="store_true", help="also record RGB images (data/img)")
    ap.add_argument("--num-points", type=int, default=1024, help="points per cloud after FPS (512 or 1024)")
    ap.add_argument("--voxel-size", type=float, metavar="M",
                    help="voxel grid (m) between the crop and FPS: dense real cameras (640×480, several fused) "
                         "sample faster and more evenly; stored in the processing record, so training, evaluation "
                         "and deployment repeat it")
    ap.add_argument("--hand-source", help="hand tracking input (implies --source hand): webcam:N (default), "
                                          "video:PATH, file:PATH (.npz landmarks), visionpro:IP")
    ap.add_argument("--retarget", choices=("dexpilot", "vector"), default="dexpilot",
                    help="finger retargeting cost (hand source)")
    ap.add_argument("--workspace-scale", type=float, default=1.0,
                    help="hand source: robot motion per metre of wrist motion")
    ap.add_argument("--workspace", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                    help="robot interface: the box the TCP is kept in (m, base frame; needed for real arms; "
                         "default for sim: the task's crop box)")
    ap.add_argument("--crop", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                    help="real arms: the point-cloud crop box (m, base frame; default: --workspace)")
    ap.add_argument("--max-speed", type=float, default=0.25, help="robot interface: TCP speed limit (m/s)")
    dev = ap.add_argument_group("teleop device (--source spacemouse | gamepad)")
    dev.add_argument("--device", default="auto",
                     help="auto (the first one connected, default), its path (/dev/hidrawN for a SpaceMouse, "
                          "/dev/input/eventN for a gamepad), or file:PATH (a recorded report stream, replayed)")
    dev.add_argument("--device-log", metavar="PATH", help="write the live device's raw reports to a stream file")
    dev.add_argument("--frame", choices=("base", "tool"), default="base",
                     help="motion in the robot's base frame (default) or turning with the tool")
    dev.add_argument("--lock", choices=("none", "translation", "rotation"), default="none",
                     help="axis lock: translation only, rotation only, or none (default)")
    dev.add_argument("--speed", type=float, default=0.15, help="TCP speed at full deflection (m/s, default 0.15)")
    dev.add_argument("--turn-speed", type=float, default=0.8, help="turn rate at full deflection (rad/s, default 0.8)")
    dev.add_argument("--speed-scale", type=float, default=1.0, help="a factor on both speeds (default 1)")
    dev.add_argument("--deadband", type=float, default=0.1, help="no motion below this deflection (0–1, default 0.1)")
    dev.add_argument("--curve", type=float, default=2.0,
                     help="sensitivity curve: speed ∝ deflection^curve past the deadband (default 2; 1 = linear)")
    dev.add_argument("--no-deadman", action="store_true", help="gamepad: move without holding the dead-man button")
    dev.add_argument("--invert-axes", default="", metavar="LIST",
                     help="comma-separated device axes to flip (x, y, z, rx, ry, rz)")
    return ap


def device_help() -> str:
    """The teleop devices' buttons, for --help (the README has the same table)."""
    from dp3_toolkit.collect.device_teleop import GAMEPAD, SPACEMOUSE_PRO, SPACEMOUSE_TWO_BUTTONS
    from dp3_toolkit.collect.hardware.gamepad import PLAYSTATION, XBOX

    labels = {p: f"{XBOX.labels[p]} / {PLAYSTATION.labels[p]}" for p in XBOX.labels}
    blocks = [("SpaceMouse Compact, Wireless, SpaceNavigator (two buttons)", SPACEMOUSE_TWO_BUTTONS.lines()),
              ("SpaceMouse Pro, Pro Wireless, Universal Receiver", SPACEMOUSE_PRO.lines()),
              ("gamepad (Xbox / PlayStation): left stick x/y, right stick up/down z and left/right yaw, D-pad "
               "pitch/roll, right trigger closes the tool", GAMEPAD.lines(labels))]
    out = ["teleop device buttons (the keyboard's keys work too; space is the clutch):"]
    for title, rows in blocks:
        out.append(f"  {title}:")
        out += [f"    {b:<22} {what}" for b, what in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        _cameras(args)
        return _run(args)
    except (WorkcellError, DatasetError, ValueError) as exc:
        print(f"dp3-collect: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("dp3-collect: interrupted; every saved episode is in the dataset", file=sys.stderr)
        return 130


def _cameras(args: argparse.Namespace) -> None:
    """--camera, repeated: ``args.sim_cameras`` (the workcell cameras to fuse) or one real ``args.camera``."""
    specs = args.camera or ["sim"]
    sim = [s for s in specs if s == "sim" or s.startswith("sim:")]
    names = [("front" if s == "sim" else s.split(":", 1)[1]) for s in sim]
    if sim and len(sim) != len(specs):
        raise ValueError(f"--camera {' --camera '.join(specs)}: the simulated cameras cannot be fused with a real one "
                         f"here; record the simulated workcell's cameras together, or one real camera")
    cals = args.calibration or []
    if not sim and len(specs) > 1:
        if not _is_interface(args.robot):
            raise ValueError(f"--camera given {len(specs)} times: several real cameras are fused through the robot "
                             f"interface (--robot sim, franka:HOST, xarm:IP, ur:IP), not beside the in-process workcell")
        if len(cals) != len(specs):
            raise ValueError(f"{len(specs)} real cameras need {len(specs)} --calibration files, one per --camera in "
                             f"the same order; got {len(cals)}")
    if len(cals) > max(1, len(specs) if not sim else 1):
        raise ValueError(f"{len(cals)} --calibration files for {len(specs)} camera(s): one per real camera")
    args.cameras, args.calibrations = (specs, cals) if not sim else ([], cals)
    args.calibration = cals[0] if cals else None
    from dp3_toolkit.collect.sim.tasks.base import CAMERAS

    bad = [n for n in names if n not in CAMERAS]
    if bad or len(set(names)) != len(names):
        raise ValueError(f"--camera: the workcell's cameras are {', '.join('sim:' + c for c in CAMERAS)}, each once; "
                         f"got {', '.join(specs)}")
    args.sim_cameras = tuple(names) if sim else ("front",)
    args.camera = "sim" if sim else specs[0]


def _is_interface(spec: str) -> bool:
    return spec == "sim" or ":" in spec


def _run(args: argparse.Namespace) -> int:
    if _is_interface(args.robot):
        return _run_interface(args)
    robot = get_robot(args.robot)
    task_name = args.task or default_task(robot.name)
    if task_name not in list_tasks(robot.name):
        make_task(task_name, robot.name, TaskConfig(render=False))  # raises the precise error
    source = args.source or ("hand" if robot.kind == "hand" or args.hand_source else "keyboard")
    if args.hand_source and source != "hand":
        raise ValueError(f"--hand-source needs --source hand (got --source {source})")
    if args.episodes is not None and args.episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {args.episodes}")
    if args.workers <= 0:
        raise ValueError(f"--workers must be positive, got {args.workers}")
    if not 0 <= args.expert_noise < 0.1:
        raise ValueError(f"--expert-noise must be in [0, 0.1) metres, got {args.expert_noise}")
    if args.expert_noise and source != "scripted":
        raise ValueError("--expert-noise perturbs the scripted expert; it needs --source scripted")
    camera_source = None if args.camera == "sim" else args.camera
    if camera_source and args.workers > 1:
        raise ValueError(f"--camera {args.camera} is one device: record with --workers 1")
    if args.calibration and not camera_source:
        raise ValueError("--calibration places a real camera; the simulated camera (--camera sim) needs none")
    out = _out_path(args.out or f"data/{task_name}.zarr")
    config = TaskConfig(control_hz=args.control_hz, camera=CameraConfig(args.width, args.height, rgb=args.rgb),
                        num_points=args.num_points, voxel_size=args.voxel_size,
                        terminate_on_success=source == "scripted" and args.scripted_until == "success",
                        camera_source=camera_source, calibration=args.calibration,
                        camera_filters=tuple(f for f in args.camera_filters.split(",") if f),
                        cameras=args.sim_cameras)
    task = make_task(task_name, robot.name, config)
    args.instruction = _instruction(args.instruction, getattr(task, "description", "") or task_name)
    driver = _hand_driver(args, task) if source == "hand" else None  # before the store: a bad source changes nothing
    device = _device(args, source)
    meta = dataset_metadata(task)
    if args.expert_noise:
        meta["expert_noise"] = args.expert_noise
    if source == "scripted":
        meta["scripted_until"] = args.scripted_until
    _make_parent(out)
    writer = DatasetWriter.open_or_create(out, meta)
    first_seed = args.seed
    if first_seed is None:
        first_seed = 0
        if writer.n_episodes:
            seeds = [e.seed for e in open_dataset(out).episodes()]
            first_seed = max(seeds) + 1
    resumed = writer.n_episodes
    log = None if args.no_mcap else McapLogger(mcap_path_for(out), meta)
    try:
        if source == "scripted":
            task.close()
            return _scripted(args, task_name, robot.name, config, writer, log, first_seed, out, resumed)
        return _teleop(args, task, writer, log, first_seed, out, source, driver, device)
    finally:
        if log is not None:
            log.close()
        if device is not None:
            device.device.close()


def _instruction(given: str | None, default: str) -> str:
    """--instruction, checked (one line of at most 256 characters), else ``default``."""
    text = default if given is None else given.strip()
    if not text or "\n" in text or len(text) > 256:
        raise ValueError(f"--instruction must be one non-empty line of at most 256 characters, got {given!r}")
    return text


def _out_path(out: str) -> str | Path:
    """--out as given: a local path, or an object store's URL (s3://bucket/x.zarr) kept as a string."""
    return out.rstrip("/") if is_url(out) else Path(out)


def _make_parent(out: str | Path) -> None:
    if not is_url(out):
        Path(out).parent.mkdir(parents=True, exist_ok=True)


def _device(args, source: str):
    """The teleop device and its motion settings, for --source spacemouse | gamepad (else None)."""
    if source not in ("spacemouse", "gamepad"):
        return None
    from dp3_toolkit.collect.device_teleop import DeviceTeleop, MotionSettings
    from dp3_toolkit.collect.hardware.devices import open_device

    if not args.speed > 0 or not args.turn_speed > 0:
        raise ValueError(f"--speed and --turn-speed must be positive, got {args.speed} and {args.turn_speed}")
    settings = MotionSettings(speed=args.speed, turn_speed=args.turn_speed, deadband=args.deadband, curve=args.curve,
                              frame=args.frame, lock=args.lock, scale=args.speed_scale, deadman=not args.no_deadman,
                              invert=tuple(a.strip() for a in args.invert_axes.split(",") if a.strip()))
    return DeviceTeleop(open_device(source, args.device, args.device_log), settings)


def _scripted(args, task_name, robot, config, writer, log, first_seed, out, resumed) -> int:
    from tqdm import tqdm

    from dp3_toolkit.collect.scripted import scripted_episodes

    n = args.episodes or 10
    t_start = time.perf_counter()
    attempts = {"n": 0, "failed": 0}

    def on_attempt(r):
        attempts["n"] += 1
        attempts["failed"] += not r.success

    bar = tqdm(total=n, desc=f"{task_name} ({robot})", unit="ep", disable=None)
    log_task = make_task(task_name, robot, TaskConfig(render=False)) if log else None
    t_log = 0.0
    if args.scenes in ("cover", "spread"):
        from dp3_toolkit.collect.scripted import covering_seeds, spread_seeds

        probe = make_task(task_name, robot, TaskConfig(render=False))
        seeds = (covering_seeds if args.scenes == "cover" else spread_seeds)(probe, first_seed, n)
        probe.close()
    else:
        seeds = range(first_seed, first_seed + max(n * 3, n + 10))
    for r in scripted_episodes(task_name, robot, config, seeds=seeds, episodes=n, workers=args.workers,
                               keep_failures=args.keep_failures, on_attempt=on_attempt, noise=args.expert_noise):
        idx = writer.add_episode(r.frames, seed=r.seed, success=r.success,
                                 source="scripted-noise" if args.expert_noise else "scripted",
                                 start_time=r.start_time, duration=r.duration, instruction=args.instruction)
        if log is not None:
            t_log = log_episode(log, log_task, r.frames, idx, r.seed, r.success, t_log) + 1.0
        bar.update(1)
        bar.set_postfix(failed=attempts["failed"])
    bar.close()
    wall = time.perf_counter() - t_start
    saved = writer.n_episodes - resumed
    print(f"saved {saved} episodes to {out} ({writer.n_episodes} in total) in {wall:.1f} s; "
          f"{attempts['failed']} of {attempts['n']} expert attempts failed and were "
          f"{'kept' if args.keep_failures else 'skipped'}")
    if log is not None:
        print(f"session log: {log.path}")
    if saved < n:
        print(f"dp3-collect: error: only {saved} of {n} episodes succeeded", file=sys.stderr)
        return 1
    return 0


def _run_interface(args: argparse.Namespace) -> int:
    """Teleop of a robot behind the robot interface (a real arm, or the simulated workcell in its own process)."""
    from dp3_toolkit.collect.connect import open_robot
    from dp3_toolkit.collect.hardware.robot_io import SafeRobot, SafetyLimits
    from dp3_toolkit.collect.robot_task import RobotTask
    from dp3_toolkit.dataset.pointcloud import CropBox, PointCloudConfig

    kind, _, arg = args.robot.partition(":")
    sim = kind == "sim"
    source = args.source or ("hand" if args.hand_source else "keyboard")
    if args.hand_source and source != "hand":
        raise ValueError(f"--hand-source needs --source hand (got --source {source})")
    if source == "scripted":
        raise ValueError(f"--source scripted runs the simulated expert in process: use --robot "
                         f"{arg or 'gripper'}, not --robot {args.robot}")
    if args.episodes is not None and args.episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {args.episodes}")
    if args.sim_cameras != ("front",):
        raise ValueError(f"--robot {args.robot}: through the robot interface the workcell streams its front camera "
                         f"only; fuse the workcell's cameras in process (--robot gripper|allegro --camera sim "
                         f"--camera sim:side)")
    if not sim and args.camera == "sim":
        raise ValueError(f"--robot {args.robot} is a real arm: it needs a real camera (--camera realsense[:SERIAL] "
                         f"--calibration calib.json)")
    if args.camera != "sim" and not args.calibration:
        raise ValueError(f"--camera {args.camera} needs --calibration FILE (dp3-calibrate) to place its clouds in "
                         f"the robot's base frame")
    if not sim and args.workspace is None:
        raise ValueError(f"--robot {args.robot}: give the box the TCP must stay in, --workspace XMIN YMIN ZMIN XMAX "
                         f"YMAX ZMAX (m, robot base frame)")
    if not args.max_speed > 0 or args.max_speed > 1.0:
        raise ValueError(f"--max-speed must be in (0, 1] m/s, got {args.max_speed}")
    out = _out_path(args.out or f"data/{args.task or (default_task(arg or 'gripper') if sim else 'real')}.zarr")
    home = None
    if dataset_exists(out):  # appending: keep the dataset's rotation reference, or its rotation vectors would mix frames
        home = open_dataset(out).attrs.get("home_rotation")
    if sim:
        from dp3_toolkit.collect.sim.sim_process import ProcessSimRobot

        robot_name = arg or "gripper"
        task_name = args.task or default_task(robot_name)
        probe = make_task(task_name, robot_name, TaskConfig(render=False))  # a bad task name: the precise error
        args.instruction = _instruction(args.instruction, probe.description or task_name)
        probe.close()
        cfg = TaskConfig(control_hz=args.control_hz, camera=CameraConfig(args.width, args.height, rgb=args.rgb),
                         num_points=args.num_points, render=args.camera == "sim")
        inner = ProcessSimRobot(robot_name, task_name, cfg, seed=args.seed or 0)
        crop = CropBox(*map(tuple, inner.crop))
    else:
        robot_name, task_name = kind, args.task or "real"
        args.instruction = _instruction(args.instruction, task_name)
        inner = open_robot(args.robot)
        box = args.crop or args.workspace
        crop = CropBox(tuple(box[:3]), tuple(box[3:]))
    try:
        if source == "hand" and inner.tool_kind == "hand":
            raise ValueError(f"hand tracking through the robot interface drives a gripper; for the Allegro hand use "
                             f"the in-process task (--robot {arg or 'allegro'}); a real hand needs an SDK adapter")
        workspace = (tuple(args.workspace[:3]), tuple(args.workspace[3:])) if args.workspace else (crop.low, crop.high)
        safe = SafeRobot(inner, SafetyLimits(workspace=workspace, max_tcp_speed=args.max_speed,
                                             period=1.0 / args.control_hz))
        camera, extrinsics, cal = _interface_camera(args, inner, sim)
        processing = PointCloudConfig(num_points=args.num_points, crop=crop, voxel_size=args.voxel_size)
        task = RobotTask(task_name, safe, camera, crop=crop, control_hz=args.control_hz, num_points=args.num_points,
                         processing=processing,
                         robot_name=robot_name, extrinsics=extrinsics,
                         home_rotation=home if home is not None else (inner.home_rotation if sim else None),
                         reset_scene=inner.reset if sim else None, detector=inner.is_success if sim else None,
                         max_steps=inner.max_steps if sim else 600, rgb=args.rgb,
                         camera_spec=args.cameras if len(args.cameras) > 1 else args.camera,
                         calibration=cal, calibration_path=args.calibrations if len(args.cameras) > 1 else
                         args.calibration, extra_metadata=inner.task_metadata if sim else None,
                         max_camera_skew=args.max_camera_skew)
    except BaseException:
        inner.close()
        raise
    device = None
    try:
        driver = _hand_driver(args, task) if source == "hand" else None
        device = _device(args, source)
        meta = dataset_metadata(task)
        _make_parent(out)
        writer = DatasetWriter.open_or_create(out, meta)
        first_seed = args.seed if args.seed is not None else (
            max([e.seed for e in open_dataset(out).episodes()], default=-1) + 1)
        safe.start_watchdog()
        log = None if args.no_mcap else McapLogger(mcap_path_for(out), meta)
        try:
            return _teleop(args, task, writer, log, first_seed, out, source, driver, device)
        finally:
            if log is not None:
                log.close()
    finally:
        if device is not None:
            device.device.close()
        task.close()


def _interface_camera(args, robot, sim: bool):
    """The cameras, how each one's frames are placed in the base frame, and their calibrations (one of each per
    real --camera, in order; the simulated camera alone needs no calibration)."""
    if args.camera == "sim":
        return robot.camera(), None, None
    opened = []
    try:
        for spec, path in zip(args.cameras, args.calibrations):
            opened.append(_real_camera(args, spec, path))
    except BaseException:
        for cam, _, _ in opened:
            cam.close()
        raise
    if len(opened) == 1:
        return opened[0]
    return [o[0] for o in opened], [o[1] for o in opened], [o[2] for o in opened]


def _real_camera(args, spec: str, path: str):
    from dp3_toolkit.collect.errors import CalibrationError
    from dp3_toolkit.collect.hardware.calibration import Calibration
    from dp3_toolkit.collect.hardware.cameras import open_camera

    cal = Calibration.load(path)
    fixed = cal.camera_to_base() if cal.setup == "eye_to_hand" else None
    cam = open_camera(spec, fixed, tuple(f for f in args.camera_filters.split(",") if f))
    first = cam.peek()
    if first is None:
        cam.close()
        raise ValueError(f"camera {spec} delivered no frame")
    h, w = first.depth.shape
    if (w, h) != (cal.width, cal.height) or not np.allclose(first.intrinsics, cal.intrinsics, rtol=0.01, atol=0.5):
        cam.close()
        raise CalibrationError(f"calibration {path} was made for a {cal.width}×{cal.height} image with "
                               f"fx {cal.intrinsics[0, 0]:.1f}; camera {spec} delivers {w}×{h} with fx "
                               f"{first.intrinsics[0, 0]:.1f}: calibrate that stream (dp3-calibrate)")
    return cam, (lambda state, frame: cal.camera_to_base(state.tcp_matrix)), cal


def _hand_driver(args, task):
    from dp3_toolkit.collect.hand_teleop import make_hand_driver
    from dp3_toolkit.retarget import RetargetConfig, RetargetError, open_source

    try:
        source = open_source(args.hand_source or "webcam:0")
        config = RetargetConfig(method=args.retarget, workspace_scale=args.workspace_scale)
        return make_hand_driver(task, source, config)
    except RetargetError as exc:
        raise ValueError(f"--hand-source {args.hand_source or 'webcam:0'}: {exc}") from exc


def _teleop(args, task, writer, log, first_seed, out, source, driver=None, device=None) -> int:
    from dp3_toolkit.collect.live import LiveCollector
    from dp3_toolkit.collect.terminal import TerminalKeys

    from dp3_toolkit.collect.terminal import StatusLine

    recorded = driver is not None and not driver.live
    use_terminal = TerminalKeys.available()
    status_line = StatusLine() if args.no_browser and use_terminal else None
    if args.no_browser and not use_terminal and not recorded and device is None:
        raise ValueError("keyboard teleop needs a terminal (stdin is not a TTY) or the browser view")
    terminal = TerminalKeys() if use_terminal else None
    collector = LiveCollector(task, writer, log, first_seed=first_seed, source=source, instruction=args.instruction,
                              keep_failures=args.keep_failures, max_episodes=args.episodes,
                              port=None if args.no_browser else args.port, host=args.host, terminal=terminal,
                              driver=driver, status_line=status_line, device=device)
    if collector.server is not None:
        print(f"browser view: {collector.url}", flush=True)
    if recorded:
        print(f"replaying {args.hand_source} onto {task.robot.name} in {task.name} into {out} "
              f"({writer.n_episodes} episodes so far); recording starts now and ends with the source", flush=True)
    elif device is not None:
        print(f"recording {task.name} with {task.robot.name} into {out} ({writer.n_episodes} episodes so far) from "
              f"{device.device.name} ({device.device.info.get('path', '')}); its buttons: "
              + " · ".join(f"{b} {what}" for b, what in device.map.lines(device.labels))
              + "; keys B/Enter/X/Z/P/Esc and space (clutch) work too", flush=True)
    else:
        print(f"recording {task.name} with {task.robot.name} into {out} ({writer.n_episodes} episodes so far); "
              f"B start · Enter save · X discard · Z re-record · P reset · Esc quit"
              + (" · space clutch" if driver else ""), flush=True)
    if device is not None:
        device.device.start()
    try:
        if terminal is not None:
            with terminal:
                status = collector.run()
        else:
            status = collector.run()
    finally:
        if status_line is not None:
            status_line.close()
    if driver is not None:
        driver.close()
        print(f"retargeted {driver.frames_used} hand frames", flush=True)
    print(f"saved {status.saved} episodes to {out} ({writer.n_episodes} in total)", flush=True)
    if status.error:
        print(f"dp3-collect: error: {status.error} in {out}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

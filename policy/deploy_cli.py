"""`dp3-deploy CHECKPOINT --robot R --camera C`: run a trained policy on a robot at the dataset's control rate.

    dp3-deploy runs/lift/latest.pt --robot sim --episodes 5 --record rollouts.zarr
    dp3-deploy runs/real/latest.pt --robot franka:172.16.0.2 --camera realsense --calibration calib.json

``--robot sim`` is the MuJoCo workcell of the checkpoint's task, stepped with the loop (``--realtime``: ticking on
the wall clock in its own thread, as hardware does); its camera is the task camera unless ``--camera`` names a
real one. Real robots go through the safety layer (workspace box, TCP speed, watchdog) and need a real camera with
its calibration; after each rollout the operator types whether it succeeded. Each rollout can be recorded as an
episode of a new dataset (observations, actions and the planned chunks) for `dp3-view` and fine-tuning; the
per-stage latency, achieved rate and jitter are printed per rollout and stored in the dataset's metadata.

``--takeover keyboard|spacemouse|gamepad|hand`` lets the operator take control from the policy and give it back
(Enter, the browser's button, or the device's start · save button); ``--takeover expert`` (simulation) lets the
task's expert stand in for the operator, stepping in when the rollout goes wrong. Recorded rollouts then carry a
per-frame ``intervention`` array (1 = the operator's action): corrections that ``dp3-train --train-on human`` learns
from.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from dp3_toolkit.collect.errors import WorkcellError
from dp3_toolkit.dataset.errors import DatasetError
from dp3_toolkit.policy.errors import PolicyError


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dp3-deploy", description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--robot", default="sim", help="sim (the checkpoint's simulated task), franka:HOST, xarm:IP, ur:IP")
    ap.add_argument("--camera", action="append", metavar="CAMERA",
                    help="sim (the task's cameras; only with --robot sim; the default), realsense[:SERIAL], "
                         "realsense-file:PATH, mcap:PATH; repeat it for a policy trained on several fused cameras, "
                         "in the training data's order")
    ap.add_argument("--calibration", action="append", metavar="FILE",
                    help="dp3-calibrate file for a real camera; one per real --camera, in the same order")
    ap.add_argument("--max-camera-skew", type=float, default=0.05, metavar="S",
                    help="several real cameras: the most their matched frames may be apart, seconds (default 0.05)")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="first scene seed (sim) and policy noise seed")
    ap.add_argument("--max-steps", type=int, help="control steps per rollout (default: the task's limit, or 300)")
    ap.add_argument("--realtime", action="store_true",
                    help="sim: the robot runs in its own process on the wall clock, as hardware does (default: "
                         "stepped with the loop, deterministic)")
    ap.add_argument("--keep-partial", action="store_true",
                    help="with --record: keep a rollout that the robot or camera cut short (marked failed)")
    ap.add_argument("--record", metavar="OUT.zarr", help="write every rollout as an episode of a new dataset")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=1,
                    help="CPU threads for torch (default 1: the robot's controller, the SDK's threads or the "
                         "simulated robot's process, keeps a core; on 2 cores a second torch thread made the first "
                         "action slower and its p95 twice as long, bench/RESULTS.md)")
    ap.add_argument("--inference-steps", type=int,
                    help="DDIM steps per plan (default: the checkpoint's); fewer plan faster — check with dp3-eval "
                         "--inference-steps first")
    ap.add_argument("--max-speed", type=float, default=0.25, help="real robots: TCP speed limit (m/s)")
    ap.add_argument("--workspace", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                    help="real robots: the TCP box (m, base frame; default: the dataset's crop box)")
    ap.add_argument("--json", help="also write the results (success, timing) as JSON")
    ap.add_argument("--port", type=int, default=8081, help="browser view: the cloud, the planned path and a STOP button")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--no-browser", action="store_true", help="no browser view (Esc or space in the terminal stops)")
    tk = ap.add_argument_group("takeover (corrections)")
    tk.add_argument("--takeover", choices=("keyboard", "spacemouse", "gamepad", "hand", "expert"),
                    help="who can take over from the policy: Enter (terminal or browser) or the device's start · "
                         "save button switches; expert: the task's scripted expert steps in by a rule (simulation)")
    tk.add_argument("--takeover-device", default="auto", metavar="SPEC",
                    help="spacemouse / gamepad: auto, a device path, or file:PATH (a recorded report stream)")
    tk.add_argument("--hand-source", help="hand: webcam:N, video:PATH, file:PATH, visionpro:IP (simulated robot)")
    tk.add_argument("--intervene-distance", type=float, default=0.04, metavar="M",
                    help="expert: step in when the TCP is this far from the expert's plan (default 0.04 m; 0: never "
                         "for distance) ...")
    tk.add_argument("--intervene-patience", type=int, default=3, metavar="N", help="... for N steps (default 3)")
    tk.add_argument("--intervene-stuck", type=int, default=15, metavar="N",
                    help="expert: also step in when the TCP moved under 1 cm and the tool stood still for N steps "
                         "with the task unsolved (default 15; 0: never)")
    tk.add_argument("--intervene-stall", type=float, default=0.9, metavar="F",
                    help="expert: also step in when the task is not solved after F of the steps (default 0.9)")
    tk.add_argument("--intervene-always", action="store_true",
                    help="expert: step in whenever the rule fires; by default the expert first plays its correction "
                         "out in a copy of the simulation and gives up on a scene it would not finish (as an "
                         "operator leaves a rollout that is past saving), so no failed correction is recorded")
    tk.add_argument("--until-corrected", type=int, metavar="N",
                    help="stop once N rollouts needed the operator (a round of N corrections); --episodes is then "
                         "the most rollouts to run. Rollouts the policy solved alone are recorded too (policy "
                         "frames only, which --train-on human skips)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except (PolicyError, DatasetError, WorkcellError, ValueError) as exc:
        print(f"dp3-deploy: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("dp3-deploy: interrupted; the robot was stopped", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    from dp3_toolkit.collect.connect import open_robot
    from dp3_toolkit.collect.hardware.robot_io import SafeRobot, SafetyLimits
    from dp3_toolkit.collect.sim import SimRobot
    from dp3_toolkit.policy.deploy import Policy
    from dp3_toolkit.policy.errors import DeploymentError
    from dp3_toolkit.policy.evaluate import check_task, make_eval_task, wilson_interval
    from dp3_toolkit.policy.robot_loop import Outcome, RobotRunner, RolloutInterrupted, Timing

    if args.episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {args.episodes}")
    args.cameras, args.calibrations = args.camera or ["sim"], args.calibration or []
    if "sim" in args.cameras and len(args.cameras) > 1:
        raise ValueError(f"--camera {' --camera '.join(args.cameras)}: 'sim' renders every camera the policy was "
                         f"trained on by itself; give it once, or only real cameras")
    if len(args.calibrations) > max(1, len(args.cameras)) or (args.cameras == ["sim"] and args.calibrations):
        raise ValueError(f"{len(args.calibrations)} --calibration file(s) for --camera {' --camera '.join(args.cameras)}"
                         f": one per real camera, in the same order (the simulated cameras need none)")
    args.camera, args.calibration = args.cameras[0], (args.calibrations[0] if args.calibrations else None)
    if args.until_corrected is not None and (args.until_corrected <= 0 or not args.takeover):
        raise ValueError("--until-corrected N needs a positive N and --takeover (who corrects the rollouts)"
                         if args.takeover else "--until-corrected counts corrected rollouts: give --takeover too")
    if args.intervene_distance < 0 or args.intervene_patience <= 0 or args.intervene_stuck < 0 \
            or not 0 < args.intervene_stall <= 1:
        raise ValueError("--intervene-distance and --intervene-stuck must be >= 0 (0 turns that rule off), "
                         "--intervene-patience positive, and --intervene-stall a share of the steps in (0, 1]")
    from dp3_toolkit.dataset.store import dataset_exists, is_url

    if args.record and (dataset_exists(args.record) if is_url(args.record) else Path(args.record).exists()):
        raise DatasetError(f"{args.record} already exists; --record writes a new dataset, choose another path")
    if args.threads <= 0:
        raise ValueError(f"--threads must be positive, got {args.threads}")
    if args.takeover in ("hand", "expert") and (args.realtime or args.robot.split(":")[0] != "sim"):
        raise ValueError(f"--takeover {args.takeover} reads the simulated task in this process: use --robot sim "
                         f"without --realtime" + ("" if args.takeover == "expert" else
                                                  "; on a real arm take over with the keyboard, a SpaceMouse or a "
                                                  "gamepad"))
    import torch

    torch.set_num_threads(args.threads)
    policy = Policy.load(args.checkpoint, device=args.device, inference_steps=args.inference_steps)
    meta = policy.meta
    sim = args.robot.split(":")[0] == "sim"
    task = None
    done = None
    if sim:
        rendered = args.camera == "sim"  # else real cameras watch the simulated arm (a dry run of a real set-up)
        real = _real_cameras(meta)
        if rendered and real:
            raise DeploymentError(f"the policy was trained on the real camera(s) {', '.join(real)}: the simulated "
                                  f"workcell cannot render them; give them (or their recordings) with --camera SPEC "
                                  f"--calibration FILE, once per camera in that order")
        task = make_eval_task(meta, render=rendered)
        check_task(policy, task, cameras=rendered)
        if args.realtime:
            from dp3_toolkit.collect.sim.sim_process import ProcessSimRobot
            from dp3_toolkit.policy.evaluate import eval_task_spec

            name, robot_name, cfg = eval_task_spec(meta, render=rendered)
            robot = ProcessSimRobot(robot_name, name, cfg, seed=args.seed)
            done = robot.is_success
        else:
            robot = SimRobot.from_task(task, seed=args.seed)
            done = task.is_success
        home = task.home_rotation
        print(f"robot: {robot.name}", flush=True)
    else:
        if args.camera == "sim":
            raise DeploymentError("a real robot needs a real camera: --camera realsense[:SERIAL] --calibration FILE")
        home = meta.get("home_rotation")
        if home is None:
            raise DeploymentError("the checkpoint's dataset records no home_rotation (the reference of its TCP "
                                  "rotation vectors); retrain on a dataset recorded by this dp3-toolkit")
        crop = meta.get("crop_box")
        box = (tuple(args.workspace[:3]), tuple(args.workspace[3:])) if args.workspace else (
            (tuple(crop[0]), tuple(crop[1])) if crop else None)
        if box is None:
            raise DeploymentError("give the robot's allowed TCP box: --workspace XMIN YMIN ZMIN XMAX YMAX ZMAX")
        hz = float(meta.get("control_hz") or 10.0)
        robot = SafeRobot(open_robot(args.robot), SafetyLimits(workspace=box, max_tcp_speed=args.max_speed,
                                                               period=1.0 / hz))
        robot.start_watchdog()
    camera = None
    try:
        camera, extrinsics, camera_meta = _camera(args, robot, policy, sim)
        tick = robot.tick if isinstance(robot, SimRobot) else None
        operator = _operator(args, robot, task, sim) if args.takeover else None
    except BaseException:  # refused (e.g. a camera or takeover the set-up cannot have): release what was opened
        _release(camera, robot, task)
        raise
    runner = RobotRunner(policy, robot, camera, home, extrinsics=extrinsics, tick=tick, operator=operator)
    if operator is not None:
        def announce(step: int, driver: str) -> None:
            why = f" ({operator.reason})" if getattr(operator, "reason", "") else ""
            print(f"  step {step}: {'the operator takes over' + why if driver == 'human' else 'back to the policy'}",
                  flush=True)

        runner.on_switch = announce
        print(f"takeover: {operator.status_text()} — "
              + ("steps in by its rule" if args.takeover == "expert" else
                 "Enter (terminal or browser) or the device's start · save button takes over and hands back"),
              flush=True)
    import contextlib

    from dp3_toolkit.collect.terminal import TerminalKeys
    from dp3_toolkit.policy.deploy_view import DeployView, TerminalStop

    view = None
    if not args.no_browser:
        view = DeployView(runner, robot, args.host, args.port, meta.get("crop_box"))
        print(f"browser view (STOP button): {view.url}", flush=True)
    current = {"rollout": 0}
    if view is not None:
        runner.on_step = lambda info: view.update({**info, "rollout": current["rollout"]})
    stop_keys = TerminalStop(runner, robot) if TerminalKeys.available() else contextlib.nullcontext()
    max_steps = args.max_steps or (task.max_steps if task is not None else 300)
    results, episodes = [], []
    interrupted = None
    stack = contextlib.ExitStack()
    try:
        stack.enter_context(stop_keys)
        for k in range(args.episodes):
            current["rollout"] = k
            seed = args.seed + k
            try:
                if sim:
                    try:
                        robot.reset(seed)
                    except WorkcellError as exc:
                        raise RolloutInterrupted(f"the robot could not start rollout {k}: {exc}",
                                                 Outcome(0, False, Timing())) from exc
                out = runner.run_episode(max_steps, done=done, record=bool(args.record), seed=seed)
            except RolloutInterrupted as exc:
                interrupted = exc
                if args.keep_partial and exc.partial.frames is not None:
                    episodes.append((seed, False, exc.partial.frames))
                break
            success = out.success
            if success is None:  # the operator's verdict; a held robot is not watched, however long it takes
                robot.stop()
                success = input(f"rollout {k}: did it succeed? [y/n] ").strip().lower().startswith("y")
            t = out.timing.summary(runner.period)
            gave_up = bool(getattr(operator, "gave_up", False))
            results.append({"seed": seed, "success": bool(success), "steps": out.steps, "takeovers": out.takeovers,
                            "human_steps": out.human_steps, "operator_gave_up": gave_up, **t})
            episodes.append((seed, bool(success), out.frames))
            print(f"rollout {k} (seed {seed}): {'success' if success else 'failure'} in {out.steps} steps; "
                  f"sensor {t.get('sensor_ms_median', 0):.1f} ms, cloud {t.get('cloud_ms_median', 0):.1f} ms, "
                  f"network {t.get('network_ms_median', 0):.1f} ms (p95 {t.get('network_ms_p95', 0):.1f}), command "
                  f"{t.get('command_ms_median', 0):.1f} ms; {t.get('rate_hz', 0):.1f} Hz, jitter "
                  f"{t.get('jitter_ms', 0):.1f} ms"
                  + (f"; {out.takeovers} takeover(s), {out.human_steps} operator steps" if operator is not None else "")
                  + (f"; the operator {operator.reason}" if gave_up else ""),
                  flush=True)
            if args.until_corrected and sum(r["takeovers"] > 0 for r in results) >= args.until_corrected:
                print(f"{args.until_corrected} corrected rollouts after {len(results)} rollouts", flush=True)
                break
    finally:
        stack.close()
        try:
            robot.stop()
        except WorkcellError:
            pass  # the robot is gone; nothing left to stop
        _release(camera, robot, task)
        if operator is not None:
            operator.close()
        if view is not None:
            view.close()
    if interrupted is not None:
        if args.record and episodes:
            _write_record(args, policy, task, episodes, results, camera_meta)
            print(f"recorded {len(episodes)} rollouts in {args.record}"
                  + (" (the last one cut short)" if args.keep_partial else ""), flush=True)
        raise interrupted
    ok = sum(r["success"] for r in results)
    lo, hi = wilson_interval(ok, len(results))
    print(f"{ok}/{len(results)} successful = {100 * ok / len(results):.0f} % (95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)")
    if operator is not None:
        print(f"takeovers: {sum(r['takeovers'] for r in results)} in "
              f"{sum(r['takeovers'] > 0 for r in results)} of {len(results)} rollouts; "
              f"{sum(r['human_steps'] for r in results)} operator steps of {sum(r['steps'] for r in results)}"
              + (f"; the operator gave up on {n_gave} (its correction would not finish the scene)"
                 if (n_gave := sum(r["operator_gave_up"] for r in results)) else "")
              + (f"; {n_bad} corrected rollout(s) failed (their episodes are marked failed: dp3-dataset delete "
                 f"leaves them out)" if (n_bad := sum(r["takeovers"] > 0 and not r["success"] for r in results))
                 else ""))
        corrected = sum(r["takeovers"] > 0 for r in results)
        if args.until_corrected and corrected < args.until_corrected:
            print(f"only {corrected} of the {args.until_corrected} corrected rollouts asked for in {len(results)} "
                  f"rollouts (--episodes); the policy solved the rest alone", flush=True)
    if args.record:
        _write_record(args, policy, task, episodes, results, camera_meta)
        print(f"recorded {len(episodes)} rollouts in {args.record} (dp3-view {args.record})")
    if args.json:
        Path(args.json).write_text(json.dumps({"checkpoint": args.checkpoint, "robot": args.robot,
                                               "successes": ok, "episodes": len(results), "rollouts": results},
                                              indent=2))
    return 0


def _release(camera, robot, task) -> None:
    """Close what `_run` opened: the camera (if it got that far), the robot, and the simulated task. With
    --realtime the robot's task lives in its own process and this one only made the checks; without it the robot
    has closed the same task already (closing twice is harmless)."""
    if camera is not None:
        camera.close()
    robot.close()
    if task is not None:
        task.close()


def _operator(args, robot, task, sim: bool):
    """The takeover operator of --takeover (collect.takeover)."""
    from dp3_toolkit.collect import takeover

    in_process = task if sim and not args.realtime else None
    rule = takeover.InterventionRule(distance=args.intervene_distance, patience=args.intervene_patience,
                                     stuck_steps=args.intervene_stuck, stall=args.intervene_stall,
                                     give_up=not args.intervene_always)
    return takeover.make_operator(args.takeover, robot, in_process, device=args.takeover_device,
                                  hand_source=args.hand_source, rule=rule,
                                  max_steps=args.max_steps or (task.max_steps if task is not None else None))


def _real_cameras(meta: dict) -> list[str]:
    """The names of the training data's cameras that were real devices or their recordings (not the workcell's)."""
    cams = meta.get("cameras") or ([meta["camera"]] if meta.get("camera") else [])
    return [str(c.get("device") or c.get("name")) for c in cams
            if (c.get("source") or {}).get("kind") not in (None, "mujoco")]


def _camera(args, robot, policy, sim: bool):
    """The camera source (a `CameraRig` for several), how its frames are placed in the base frame, and the real
    cameras' description for a recording (None: the simulated task's); refuses what training did not see."""
    from dp3_toolkit.collect.hardware.camera_rig import CameraRig
    from dp3_toolkit.policy.errors import DeploymentError

    fused = policy.meta.get("cameras") or []
    if args.camera == "sim":
        if not sim:
            raise DeploymentError("--camera sim renders the simulated task; a real robot needs a real camera")
        if len(fused) > 1:
            from dp3_toolkit.collect.sim import SimRobot

            if not isinstance(robot, SimRobot):
                raise DeploymentError(f"the policy was trained on the fused clouds of the workcell's cameras "
                                      f"{', '.join(c['name'] for c in fused)}: render them in this process (--robot "
                                      f"sim without --realtime)")
            names = [c["name"] for c in fused]
            return CameraRig([robot.camera(n) for n in names], names), None, None
        return robot.camera(), None, None
    want = fused if len(fused) > 1 else [policy.meta.get("camera") or {}]
    specs, cals = args.cameras, args.calibrations
    if len(specs) != len(want):
        trained = ", ".join(f"{c.get('name')} {c.get('device') or ''}".strip() for c in want)
        raise DeploymentError(f"the policy was trained on the fused clouds of {len(want)} camera(s) ({trained}); "
                              f"--camera was given {len(specs)} time(s): give each camera, in that order, with its "
                              f"--calibration")
    if len(cals) != len(specs):
        raise DeploymentError((f"--camera {specs[0]} needs --calibration FILE (dp3-calibrate)" if len(specs) == 1 else
                               f"--camera {' --camera '.join(specs)} needs {len(specs)} --calibration files "
                               f"(dp3-calibrate), one per camera in the same order")
                              + ": without it the cloud is not in the robot's base frame")
    opened: list = []
    try:
        for spec, path, trained in zip(specs, cals, want):
            opened.append(_real_camera(spec, path, trained))
        sources = [o[0] for o in opened]
        from dp3_toolkit.collect.hardware.camera_source import camera_metadata, cameras_metadata

        if len(sources) == 1:
            meta = {"camera": camera_metadata(sources[0], specs[0], opened[0][2], cals[0])}
            return sources[0], opened[0][1], meta
        names = [c["name"] for c in fused]
        metas = cameras_metadata(sources, specs, names, [o[2] for o in opened], cals)
        devices, trained_devices = [m["device"] for m in metas], [c.get("device") for c in fused]
        if sorted(map(str, devices)) == sorted(map(str, trained_devices)) and devices != trained_devices:
            raise DeploymentError(f"the cameras are given in another order than the training data's: --camera "
                                  f"{' --camera '.join(specs)} is {', '.join(devices)}, the training data fused "
                                  f"{', '.join(trained_devices)} (the fused cloud depends on the order): give the "
                                  f"--camera and --calibration options in that order")
        rig = CameraRig(sources, names, args.max_camera_skew)
        return rig, [o[1] for o in opened], {"camera": metas[0], "cameras": metas}
    except BaseException:
        for o in opened:
            o[0].close()
        raise


def _real_camera(spec: str, path: str, trained: dict):
    """A real camera opened with its calibration, refused when its stream is not the one training saw."""
    from dp3_toolkit.collect.hardware.calibration import Calibration
    from dp3_toolkit.collect.hardware.cameras import open_camera
    from dp3_toolkit.policy.errors import DeploymentError

    cal = Calibration.load(path)
    cam = open_camera(spec, cal.camera_to_base() if cal.setup == "eye_to_hand" else None)
    first = cam.peek()
    want = trained.get("intrinsics")
    if first is None:
        cam.close()
        raise DeploymentError(f"camera {spec} delivered no frame")
    if want is not None and not np.allclose(first.intrinsics, np.asarray(want), rtol=0.01, atol=0.5):
        cam.close()
        raise DeploymentError(f"camera {spec}'s intrinsics {np.round(first.intrinsics, 1).tolist()} differ "
                              f"from the training data's {np.round(np.asarray(want), 1).tolist()}"
                              f"{' (' + trained['name'] + ')' if trained.get('name') else ''}: use the camera, "
                              f"resolution and alignment the demonstrations were recorded with")
    return cam, (lambda state, frame: cal.camera_to_base(state.tcp_matrix)), cal


def _write_record(args, policy, task, episodes, results, camera_meta: dict | None = None) -> None:
    from dp3_toolkit.collect.recording import dataset_metadata
    from dp3_toolkit.dataset.store import DatasetWriter

    base = dataset_metadata(task) if task is not None else {
        k: policy.meta.get(k) for k in ("task", "robot", "control_hz", "camera", "crop_box", "action_mode",
                                        "home_rotation", "joint_names")}
    from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY

    if camera_meta is not None:  # the real cameras that watched the rollouts, not the simulated task's
        base.pop("cameras", None)
        base.update(camera_meta)
    base.setdefault(PROCESSING_KEY, policy.meta.get(PROCESSING_KEY))
    base.setdefault("num_points", policy.config.num_points)
    base.setdefault("point_channels", 3)
    meta = {**base, "recorded_by": "dp3-deploy", "checkpoint": str(args.checkpoint), "robot_spec": args.robot,
            "plan_names": policy.action_names, "plan_n_obs_steps": policy.config.n_obs_steps,
            "deploy_timing": results, "state_names": policy.state_names, "action_names": policy.action_names}
    writer = DatasetWriter.create(args.record, meta)
    for seed, ok, frames in episodes:
        corrected = "intervention" in frames and bool(np.any(frames["intervention"]))
        writer.add_episode(frames, seed=seed, success=ok, source="policy-corrected" if corrected else "policy-deploy")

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
    ap.add_argument("--camera", default="sim",
                    help="sim (the task camera; only with --robot sim), realsense[:SERIAL], realsense-file:PATH")
    ap.add_argument("--calibration", help="dp3-calibrate file for a real camera")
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
                    help="expert: step in when the TCP is this far from the expert's plan (default 0.04 m) ...")
    tk.add_argument("--intervene-patience", type=int, default=3, metavar="N", help="... for N steps (default 3)")
    tk.add_argument("--intervene-stall", type=float, default=0.9, metavar="F",
                    help="expert: also step in when the task is not solved after F of the steps (default 0.9)")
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
    if args.until_corrected is not None and (args.until_corrected <= 0 or not args.takeover):
        raise ValueError("--until-corrected N needs a positive N and --takeover (who corrects the rollouts)"
                         if args.takeover else "--until-corrected counts corrected rollouts: give --takeover too")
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
        task = make_eval_task(meta)
        check_task(policy, task)
        if args.realtime:
            from dp3_toolkit.collect.sim.sim_process import ProcessSimRobot
            from dp3_toolkit.policy.evaluate import eval_task_spec

            name, robot_name, cfg = eval_task_spec(meta)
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
    camera, extrinsics = _camera(args, robot, policy, sim)
    tick = robot.tick if isinstance(robot, SimRobot) else None
    operator = _operator(args, robot, task, sim) if args.takeover else None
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
            if success is None:
                robot.stop()
                success = input(f"rollout {k}: did it succeed? [y/n] ").strip().lower().startswith("y")
            t = out.timing.summary(runner.period)
            results.append({"seed": seed, "success": bool(success), "steps": out.steps, "takeovers": out.takeovers,
                            "human_steps": out.human_steps, **t})
            episodes.append((seed, bool(success), out.frames))
            print(f"rollout {k} (seed {seed}): {'success' if success else 'failure'} in {out.steps} steps; "
                  f"sensor {t.get('sensor_ms_median', 0):.1f} ms, cloud {t.get('cloud_ms_median', 0):.1f} ms, "
                  f"network {t.get('network_ms_median', 0):.1f} ms (p95 {t.get('network_ms_p95', 0):.1f}), command "
                  f"{t.get('command_ms_median', 0):.1f} ms; {t.get('rate_hz', 0):.1f} Hz, jitter "
                  f"{t.get('jitter_ms', 0):.1f} ms"
                  + (f"; {out.takeovers} takeover(s), {out.human_steps} operator steps" if operator is not None else ""),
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
        camera.close()
        robot.close()
        if operator is not None:
            operator.close()
        if view is not None:
            view.close()
    if interrupted is not None:
        if args.record and episodes:
            _write_record(args, policy, task, episodes, results)
            print(f"recorded {len(episodes)} rollouts in {args.record}"
                  + (" (the last one cut short)" if args.keep_partial else ""), flush=True)
        raise interrupted
    ok = sum(r["success"] for r in results)
    lo, hi = wilson_interval(ok, len(results))
    print(f"{ok}/{len(results)} successful = {100 * ok / len(results):.0f} % (95 % CI {100 * lo:.0f}-{100 * hi:.0f} %)")
    if operator is not None:
        print(f"takeovers: {sum(r['takeovers'] for r in results)} in "
              f"{sum(r['takeovers'] > 0 for r in results)} of {len(results)} rollouts; "
              f"{sum(r['human_steps'] for r in results)} operator steps of {sum(r['steps'] for r in results)}")
        corrected = sum(r["takeovers"] > 0 for r in results)
        if args.until_corrected and corrected < args.until_corrected:
            print(f"only {corrected} of the {args.until_corrected} corrected rollouts asked for in {len(results)} "
                  f"rollouts (--episodes); the policy solved the rest alone", flush=True)
    if args.record:
        _write_record(args, policy, task, episodes, results)
        print(f"recorded {len(episodes)} rollouts in {args.record} (dp3-view {args.record})")
    if args.json:
        Path(args.json).write_text(json.dumps({"checkpoint": args.checkpoint, "robot": args.robot,
                                               "successes": ok, "episodes": len(results), "rollouts": results},
                                              indent=2))
    return 0


def _operator(args, robot, task, sim: bool):
    """The takeover operator of --takeover (collect.takeover)."""
    from dp3_toolkit.collect import takeover

    in_process = task if sim and not args.realtime else None
    rule = takeover.InterventionRule(distance=args.intervene_distance, patience=args.intervene_patience,
                                     stall=args.intervene_stall)
    return takeover.make_operator(args.takeover, robot, in_process, device=args.takeover_device,
                                  hand_source=args.hand_source, rule=rule,
                                  max_steps=args.max_steps or (task.max_steps if task is not None else None))


def _camera(args, robot, policy, sim: bool):
    """The camera source and how its frames are placed in the base frame; refuses what training did not see."""
    from dp3_toolkit.collect.hardware.calibration import Calibration
    from dp3_toolkit.collect.hardware.cameras import open_camera
    from dp3_toolkit.policy.errors import DeploymentError

    fused = [c["name"] for c in policy.meta.get("cameras") or []]
    if len(fused) > 1:
        from dp3_toolkit.collect.hardware.camera_rig import CameraRig
        from dp3_toolkit.collect.sim import SimRobot

        if not isinstance(robot, SimRobot) or args.camera != "sim":
            raise DeploymentError(f"the policy was trained on the fused clouds of cameras {', '.join(fused)}: deploy "
                                  f"it on the in-process workcell (--robot sim without --realtime), which renders "
                                  f"and fuses the same cameras; several real cameras are not available yet")
        return CameraRig([robot.camera(n) for n in fused], fused), None
    if args.camera == "sim":
        if not sim:
            raise DeploymentError("--camera sim renders the simulated task; a real robot needs a real camera")
        return robot.camera(), None
    if not args.calibration:
        raise DeploymentError(f"--camera {args.camera} needs --calibration FILE (dp3-calibrate): without it the "
                              f"cloud is not in the robot's base frame")
    cal = Calibration.load(args.calibration)
    cam = open_camera(args.camera, cal.camera_to_base() if cal.setup == "eye_to_hand" else None)
    first = cam.peek()
    want = (policy.meta.get("camera") or {}).get("intrinsics")
    if first is None:
        raise DeploymentError(f"camera {args.camera} delivered no frame")
    if want is not None and not np.allclose(first.intrinsics, np.asarray(want), rtol=0.01, atol=0.5):
        cam.close()
        raise DeploymentError(f"camera {args.camera}'s intrinsics {np.round(first.intrinsics, 1).tolist()} differ "
                              f"from the training data's {np.round(np.asarray(want), 1).tolist()}: use the camera, "
                              f"resolution and alignment the demonstrations were recorded with")
    return cam, (lambda state, frame: cal.camera_to_base(state.tcp_matrix))


def _write_record(args, policy, task, episodes, results) -> None:
    from dp3_toolkit.collect.recording import dataset_metadata
    from dp3_toolkit.dataset.store import DatasetWriter

    base = dataset_metadata(task) if task is not None else {
        k: policy.meta.get(k) for k in ("task", "robot", "control_hz", "camera", "crop_box", "action_mode",
                                        "home_rotation", "joint_names")}
    from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY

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

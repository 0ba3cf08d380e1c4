"""``dp3-view DATASET [--port 8080] [--host 127.0.0.1] [--policy CHECKPOINT]``: serve the dataset viewer until
stopped (Ctrl-C); with a checkpoint, the chunk the policy would plan at each frame is drawn beside the recorded
actions."""

from __future__ import annotations

import argparse
import socket
import sys
import threading

from dp3_toolkit.collect.sim.gl import choose_gl_backend

choose_gl_backend()

from dp3_toolkit.dataset.errors import DatasetError  # noqa: E402
from dp3_toolkit.dataset.store import open_dataset  # noqa: E402


class ViewerError(Exception):
    pass


def check_port(host: str, port: int) -> None:
    """Refuse a busy port up front (viser would silently move to the next one)."""
    if not 0 < port < 65536:
        raise ViewerError(f"--port must be in 1-65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ViewerError(f"port {port} on {host} is in use ({exc.strerror}); choose another with --port") from exc


def load_policy(checkpoint: str, ds):
    """The checkpoint as a CPU `Policy`, refused unless it takes this dataset's clouds, state and actions."""
    from dp3_toolkit.policy.deploy import Policy
    from dp3_toolkit.policy.errors import PolicyError

    try:
        policy = Policy.load(checkpoint, device="cpu")
        policy.check_layout(ds.attrs.get("state_names") or [], ds.attrs.get("action_names") or [],
                            where=f"dataset {ds.path}")
    except PolicyError as exc:
        raise ViewerError(f"--policy {checkpoint}: {exc}") from exc
    n = int(ds.data["point_cloud"].shape[1]) if "point_cloud" in ds.keys else None
    if n != policy.config.num_points:
        raise ViewerError(f"--policy {checkpoint} takes {policy.config.num_points}-point clouds; {ds.path} holds "
                          f"{n}-point clouds")
    return policy


def serve(path: str, host: str = "127.0.0.1", port: int = 8080, storage_options: dict | None = None,
          policy: str | None = None, calibration: str | None = None):
    """Open the dataset and start the viewer; returns (server, viewer, url). The caller keeps it running."""
    import viser

    from dp3_toolkit.viewer.app import DatasetViewer

    ds = open_dataset(path, storage_options)
    if ds.n_episodes == 0:
        raise ViewerError(f"{path}: the dataset has no episodes to show; record some with dp3-collect first")
    planner = load_policy(policy, ds) if policy else None
    cal = None
    if calibration:
        from dp3_toolkit.collect.hardware.calibration import Calibration
        from dp3_toolkit.collect.errors import CalibrationError

        try:
            cal = Calibration.load(calibration)
        except CalibrationError as exc:
            raise ViewerError(str(exc)) from None
    check_port(host, port)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    viewer = DatasetViewer(ds, server, policy=planner, calibration=cal, calibration_path=calibration)
    threading.Thread(target=viewer.play_loop, daemon=True).start()
    return server, viewer, f"http://{host}:{server.get_port()}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dp3-view", description=__doc__)
    ap.add_argument("dataset")
    ap.add_argument("--port", type=int, default=8080)
    ap.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0 to share on the network)")
    ap.add_argument("--policy", metavar="CHECKPOINT",
                    help="draw the chunk this checkpoint would plan at each frame beside the recorded actions")
    ap.add_argument("--calibration", metavar="FILE",
                    help="place the camera by this dp3-calibrate file instead of the recording's (frustum, uncropped "
                         "depth, and the crop box's re-processed copy)")
    args = ap.parse_args(argv)
    try:
        server, viewer, url = serve(args.dataset, args.host, args.port, policy=args.policy,
                                    calibration=args.calibration)
    except (DatasetError, ViewerError) as exc:
        print(f"dp3-view: error: {exc}", file=sys.stderr)
        return 1
    print(f"dp3-view: {args.dataset} ({viewer.ds.n_episodes} episodes) at {url}  (Ctrl-C to stop)", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())

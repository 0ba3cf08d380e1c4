"""Teleop input → robot command: latency and rates of the SpaceMouse path beside the keyboard path, in one run.

Both paths drive `LiveCollector` (what dp3-collect runs) on the built-in lift task, rendering off, at the control
rate, on the wall clock:

- keyboard: a pseudo-terminal; the bench writes a key's byte and `TerminalKeys` (dp3-collect's reader) picks it up
  at the next tick;
- SpaceMouse: a SpaceMouse Compact reader (the parser and reader thread the live device uses) on a transport that
  the bench feeds with HID reports at 125 Hz, the device's own rate; at a random moment the deflection switches on.

The robot command is `Task.step(action)`; the bench wraps it to timestamp the first command that carries the input
(the commanded target differs from the one before). Latency = that time − the time the input's bytes were written.
Rates: the reader's polls per second (≥ 100 Hz required), reports parsed per second, and the interval between robot
commands against the control period.

    python bench/teleop_latency.py [--trials 30] [--hz 10 50]
"""

from __future__ import annotations

import argparse
import os
import pty
import queue
import random
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from device_helpers import COMPACT, device_to_raw, spacemouse_reports  # noqa: E402

from dp3_toolkit.collect.device_teleop import DeviceTeleop  # noqa: E402
from dp3_toolkit.collect.hardware.spacemouse import SpaceMouse  # noqa: E402
from dp3_toolkit.collect.hardware.teleop_device import Transport  # noqa: E402
from dp3_toolkit.collect.live import LiveCollector  # noqa: E402
from dp3_toolkit.collect.recording import dataset_metadata  # noqa: E402
from dp3_toolkit.collect.sim import TaskConfig, make_task  # noqa: E402
from dp3_toolkit.collect.terminal import TerminalKeys  # noqa: E402
from dp3_toolkit.dataset.store import DatasetWriter  # noqa: E402


class FedTransport(Transport):
    """Reports the bench writes, read the way a hidraw node is: one report per read, waiting up to the timeout."""

    info = dict(COMPACT)

    def __init__(self) -> None:
        self.q: queue.Queue[bytes] = queue.Queue()

    def read(self, timeout: float) -> bytes | None:
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None


def _collector(tmp: Path, hz: float, name: str, **kw) -> tuple[LiveCollector, list]:
    task = make_task("lift", "gripper", TaskConfig(render=False, control_hz=hz))
    lc = LiveCollector(task, DatasetWriter.create(tmp / f"{name}.zarr", dataset_metadata(task)), None, port=None,
                       out=lambda _m: None, **kw)
    commands: list[tuple[float, np.ndarray]] = []
    step = task.step

    def timed_step(action):
        commands.append((time.perf_counter(), np.array(action)))
        return step(action)

    task.step = timed_step
    return lc, commands


def _run(lc: LiveCollector, stop: threading.Event) -> None:
    period = 1.0 / lc.task.config.control_hz
    nxt = time.perf_counter()
    while not stop.is_set():
        lc.tick()
        nxt += period
        time.sleep(max(0.0, nxt - time.perf_counter()))


def _first_change(commands, since: float) -> float | None:
    prev = None
    for t, a in commands:
        if t >= since and prev is not None and np.abs(a[:6] - prev[:6]).max() > 1e-9:
            return t - since
        prev = a
    return None


def keyboard(tmp: Path, hz: float, trials: int, rng: random.Random) -> dict:
    master, slave = pty.openpty()
    keys = TerminalKeys(os.fdopen(slave, "rb", buffering=0))
    lc, commands = _collector(tmp, hz, f"kb{hz:g}", terminal=keys)
    stop = threading.Event()
    with keys:
        th = threading.Thread(target=_run, args=(lc, stop), daemon=True)
        th.start()
        lat = []
        for _ in range(trials):
            time.sleep(1.0 + rng.random() / hz)  # past the key-repeat window, at a random phase of the period
            t0 = time.perf_counter()
            os.write(master, b"i")
            time.sleep(3.0 / hz)
            d = _first_change(commands, t0)
            if d is not None:
                lat.append(d)
        stop.set()
        th.join()
    lc.task.close()
    return {"latency_ms": np.array(lat) * 1e3, "commands": commands}


def spacemouse(tmp: Path, hz: float, trials: int, rng: random.Random, report_hz: float = 125.0) -> dict:
    tr = FedTransport()
    dev = SpaceMouse(tr).start()
    lc, commands = _collector(tmp, hz, f"sm{hz:g}", device=DeviceTeleop(dev))
    stop = threading.Event()
    deflect = {"on": False}
    writes: list[float] = []

    def feeder():
        nxt = time.perf_counter()
        while not stop.is_set():
            axes = [0, 0.6, 0, 0, 0, 0] if deflect["on"] else np.zeros(6)
            for r in spacemouse_reports(device_to_raw(axes)):
                tr.q.put(r)
            nxt += 1.0 / report_hz
            time.sleep(max(0.0, nxt - time.perf_counter()))

    threads = [threading.Thread(target=feeder, daemon=True), threading.Thread(target=_run, args=(lc, stop),
                                                                              daemon=True)]
    for th in threads:
        th.start()
    t_start, polls0, reports0 = time.perf_counter(), dev.polls, dev.reading().reports
    lat = []
    for _ in range(trials):
        time.sleep(0.5 + rng.random() / hz)
        deflect["on"] = True
        t0 = time.perf_counter()
        writes.append(t0)
        time.sleep(3.0 / hz)
        deflect["on"] = False
        d = _first_change(commands, t0)
        if d is not None:
            lat.append(d)
        time.sleep(2.0 / hz)
    elapsed = time.perf_counter() - t_start
    polls, reports = dev.polls - polls0, dev.reading().reports - reports0
    stop.set()
    for th in threads:
        th.join()
    dev.close()
    lc.task.close()
    return {"latency_ms": np.array(lat) * 1e3, "commands": commands, "polls_hz": polls / elapsed,
            "reports_hz": reports / elapsed}


def _intervals(commands) -> np.ndarray:
    t = np.array([c[0] for c in commands])
    return np.diff(t) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--hz", type=float, nargs="+", default=[10.0, 50.0])
    args = ap.parse_args()
    import tempfile

    rng = random.Random(0)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        print(f"{'path':<22} {'control':>8} {'latency ms median / p95 / max':>32} {'command interval ms':>24} "
              f"{'polls/s':>8} {'reports/s':>10}")
        for hz in args.hz:
            kb = keyboard(tmp, hz, args.trials, rng)
            sm = spacemouse(tmp, hz, args.trials, rng)
            for name, r in (("keyboard (pty)", kb), ("SpaceMouse (125 Hz)", sm)):
                lat, iv = r["latency_ms"], _intervals(r["commands"])
                polls = f"{r['polls_hz']:8.0f}" if "polls_hz" in r else f"{'-':>8}"
                reps = f"{r['reports_hz']:10.0f}" if "reports_hz" in r else f"{'-':>10}"
                print(f"{name:<22} {hz:>6g} Hz {np.median(lat):>12.1f} / {np.percentile(lat, 95):5.1f} / "
                      f"{lat.max():5.1f} ({len(lat)}/{args.trials}) {np.median(iv):>10.1f} (p95 "
                      f"{np.percentile(iv, 95):5.1f}) {polls} {reps}")
            ratio = np.median(sm["latency_ms"]) / np.median(kb["latency_ms"])
            print(f"{'':<22} {hz:>6g} Hz SpaceMouse / keyboard median latency: {ratio:.2f}")


if __name__ == "__main__":
    main()

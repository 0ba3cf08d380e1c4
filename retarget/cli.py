"""``dp3-retarget``: record hand landmarks from a source, and measure retargeting on a robot model.

    dp3-retarget track video:hand.mp4 --out hand.npz      # MediaPipe → landmark file (the 'hand' extra)
    dp3-retarget eval file:hand.npz --model robot.xml     # fingertip-vector error, limits, jitter, solves/s

To drive the simulated Allegro hand and arm with a source, use ``dp3-collect --robot allegro --hand-source ...``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from dp3_toolkit.retarget.config import METHODS, RetargetConfig
from dp3_toolkit.retarget.errors import RetargetError
from dp3_toolkit.retarget.hand import HandRetargeter
from dp3_toolkit.retarget.metrics import evaluate
from dp3_toolkit.retarget.sources import open_source, save_landmarks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dp3-retarget", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    tr = sub.add_parser("track", help="run a hand-tracking source and save its landmarks (.npz)")
    tr.add_argument("source", help="video:PATH, webcam:N or visionpro:IP")
    tr.add_argument("--out", required=True, help="landmark file to write (.npz)")
    tr.add_argument("--max-frames", type=int)
    tr.add_argument("--hand", choices=("right", "left"), default="right")
    ev = sub.add_parser("eval", help="retarget a source onto a model and print the metrics")
    ev.add_argument("source", help="file:PATH, video:PATH, ...")
    ev.add_argument("--model", required=True, help="MJCF of the hand (or arm + hand) with palm, wrist and tip sites")
    ev.add_argument("--method", choices=METHODS, default="dexpilot")
    ev.add_argument("--json", help="also write the metrics as JSON")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "track":
            kwargs = {"max_frames": args.max_frames} if not args.source.startswith("file:") else {}
            t0 = time.perf_counter()
            with open_source(args.source, handedness=args.hand, **kwargs) as src:
                frames = list(src)
            n = save_landmarks(args.out, frames)
            tracked = sum(f.tracked for f in frames)
            print(f"{n} frames ({tracked} tracked) in {time.perf_counter() - t0:.1f} s → {args.out}")
            return 0
        with open_source(args.source) as src:
            frames = list(src)
        hand = HandRetargeter(args.model, config=RetargetConfig(method=args.method))
        m = evaluate(hand, frames)
        for k, v in m.as_dict().items():
            print(f"{k:24s} {v:.3f}" if isinstance(v, float) else f"{k:24s} {v}")
        if args.json:
            with open(args.json, "w") as f:
                json.dump(m.as_dict(), f, indent=2)
        return 0
    except RetargetError as exc:
        print(f"dp3-retarget: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

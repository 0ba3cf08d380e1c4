"""`CameraRig`: several depth cameras read as one observation — their frames matched by timestamp.

Each `read` takes the next frame of every camera; while the frames lie further apart than ``max_skew`` seconds, the
camera whose frame is oldest is read again (a live camera's next frame is newer; a recording steps forward), up to
``max_catch_up`` reads, after which the rig refuses with the cameras' offsets instead of fusing frames from
different moments. The skew of every matched set is returned with it (datasets record it per frame). Clouds are
fused by `camera_source.fused_cloud`; the rig owns only the matching.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dp3_toolkit.collect.errors import CameraSourceError
from dp3_toolkit.collect.hardware.camera_source import CameraFrame, CameraSource

#: Frames further apart than this are not one observation (half a 10 Hz control period).
MAX_SKEW = 0.05


@dataclass
class RigFrame:
    """One frame per camera, in the rig's order, and how far apart they were taken (seconds)."""

    frames: list[CameraFrame]
    skew: float


class CameraRig:
    """``sources`` (named ``names``) read together; ``max_skew`` seconds apart at most."""

    def __init__(self, sources: list[CameraSource], names: list[str], max_skew: float = MAX_SKEW,
                 max_catch_up: int = 30) -> None:
        if not sources or len(sources) != len(names):
            raise CameraSourceError(f"a camera rig needs one name per camera, got {len(sources)} camera(s) and "
                                    f"{len(names)} name(s)")
        if len(set(names)) != len(names):
            raise CameraSourceError(f"camera names must differ, got {', '.join(names)}")
        if not max_skew > 0:
            raise CameraSourceError(f"the largest frame skew must be positive, got {max_skew}")
        self.sources, self.names = list(sources), list(names)
        self.max_skew, self.max_catch_up = float(max_skew), int(max_catch_up)

    def read(self) -> RigFrame | None:
        """The next matched set of frames; None when a recording has ended."""
        frames = [s.read() for s in self.sources]
        for _ in range(self.max_catch_up + 1):
            if any(f is None for f in frames):
                return None
            t = np.array([f.timestamp for f in frames])
            skew = float(t.max() - t.min())
            if skew <= self.max_skew:
                return RigFrame(frames, skew)
            i = int(np.argmin(t))
            frames[i] = self.sources[i].read()
        offsets = ", ".join(f"{n} {1e3 * (f.timestamp - t.min()):+.0f} ms" for n, f in zip(self.names, frames))
        raise CameraSourceError(
            f"the cameras' frames stay {1e3 * skew:.0f} ms apart after {self.max_catch_up} reads of the lagging "
            f"camera ({offsets}; the limit is {1e3 * self.max_skew:.0f} ms): put the cameras on one clock (RealSense: "
            f"global time on, or hardware sync), check that every camera streams at the control rate or faster, or "
            f"raise --max-camera-skew")

    def peek(self) -> list[CameraFrame | None]:
        return [s.peek() for s in self.sources]

    def close(self) -> None:
        for s in self.sources:
            s.close()

"""Human hand landmarks: the 21-point MediaPipe layout, checks, and the conversion into the hand's wrist frame.

A frame of landmarks is a (21, 3) array in metres in any right-handed frame (MediaPipe's hand-centred world
landmarks, a Vision Pro's wrist-relative joints, a recording). `wrist_frame` expresses it in the MANO-convention
wrist frame the retargeter works in: origin at the wrist, **x** out of the palm (the side the fingers flex toward),
**y** toward the thumb/index side, **z** from the wrist toward the fingers. The palm plane comes from the wrist and
the index and middle knuckles (landmarks 0, 5, 9); the operator-to-MANO rotation depends on handedness.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dp3_toolkit.retarget.errors import LandmarkError

NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)  # fmt: skip
WRIST = 0
#: Landmark index of each fingertip.
TIPS: dict[str, int] = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "pinky": 20}
#: Rotation from the SVD palm frame [x | n | z] to MANO axes, per handedness.
OPERATOR2MANO: dict[str, np.ndarray] = {
    "right": np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "left": np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
}


@dataclass(frozen=True)
class HandFrame:
    """One sample of a hand-tracking source.

    ``landmarks`` is (21, 3) in metres, or None when tracking was lost. ``wrist_pose`` (4×4) is the wrist's pose in
    the operator's frame (camera or headset world) when the source measures it; it drives the arm.
    """

    t: float
    landmarks: np.ndarray | None
    wrist_pose: np.ndarray | None = None
    handedness: str = "right"

    @property
    def tracked(self) -> bool:
        return self.landmarks is not None


def check_landmarks(landmarks: np.ndarray, where: str = "landmarks") -> np.ndarray:
    """``landmarks`` as a float64 (21, 3) array; raises `LandmarkError` (naming ``where``) if it is not one."""
    x = np.asarray(landmarks, dtype=np.float64)
    if x.shape != (21, 3):
        raise LandmarkError(f"{where}: expected 21 landmarks × 3 coordinates in MediaPipe order, got shape "
                            f"{x.shape}")
    if not np.isfinite(x).all():
        bad = sorted({NAMES[i] for i in np.argwhere(~np.isfinite(x))[:, 0]})
        raise LandmarkError(f"{where}: NaN or inf in {', '.join(bad)}; mark the frame as lost tracking instead")
    return x


def check_handedness(handedness: str) -> str:
    if handedness not in OPERATOR2MANO:
        raise LandmarkError(f"handedness must be 'right' or 'left', got {handedness!r}")
    return handedness


def palm_rotation(landmarks: np.ndarray, handedness: str = "right") -> np.ndarray:
    """The wrist frame's axes (3×3, columns x, y, z in MANO convention) in the landmarks' frame."""
    kp = landmarks - landmarks[WRIST]
    pts = kp[[0, 5, 9]]
    x0 = pts[0] - pts[2]
    _, _, vt = np.linalg.svd(pts - pts.mean(0))
    n = vt[2]
    x = x0 - (x0 @ n) * n
    norm = np.linalg.norm(x)
    if norm < 1e-9:
        raise LandmarkError("landmarks: the wrist and the middle knuckle coincide; the hand frame is undefined")
    x /= norm
    z = np.cross(x, n)
    if z @ (pts[1] - pts[2]) < 0:
        n, z = -n, -z
    frame = np.stack([x, n, z], axis=1)
    return frame @ OPERATOR2MANO[check_handedness(handedness)]


def wrist_frame(landmarks: np.ndarray, handedness: str = "right") -> tuple[np.ndarray, np.ndarray]:
    """(keypoints in the wrist frame (21, 3), rotation R whose columns are the wrist axes in the input frame)."""
    x = check_landmarks(landmarks)
    rot = palm_rotation(x, handedness)
    return (x - x[WRIST]) @ rot, rot


def hand_lengths(keypoints: np.ndarray, tips: tuple[int, ...] = (4, 8, 12, 16)) -> np.ndarray:
    """Wrist → fingertip distances (m) of a frame of landmarks."""
    kp = np.asarray(keypoints, dtype=float)
    return np.linalg.norm(kp[list(tips)] - kp[WRIST], axis=1)

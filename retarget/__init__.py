"""Vision-based human-hand retargeting to a robot hand and its arm, with mink IK in MuJoCo.

Standalone: it takes a MuJoCo model (MJCF path, string or MjSpec) and never imports ``collect``. The path of one
frame: a source (`open_source`) yields a `HandFrame` (21 landmarks, optional wrist pose) → `Retargeter.step` puts
the landmarks in the wrist frame, solves the fingers (`HandRetargeter`: DexPilot/vector costs on a mink
`VectorTask`) and the arm (`WristMapper` + `ArmSolver`) → `RetargetOutput` → `Retargeter.action(out, names)` in the
workcell's action layout.
"""

from dp3_toolkit.retarget.arm import ArmSolver, WristMapper
from dp3_toolkit.retarget.config import ALLEGRO_RIGHT, HandModel, RetargetConfig
from dp3_toolkit.retarget.errors import HandModelError, LandmarkError, RetargetError, SourceError
from dp3_toolkit.retarget.hand import HandRetargeter
from dp3_toolkit.retarget.landmarks import HandFrame, check_landmarks, wrist_frame
from dp3_toolkit.retarget.metrics import RetargetMetrics, evaluate
from dp3_toolkit.retarget.retargeter import Retargeter, RetargetOutput
from dp3_toolkit.retarget.scale import calibrate_scale
from dp3_toolkit.retarget.sources import (HandSource, LandmarkFile, MediaPipeSource, VisionProSource, open_source,
                              save_landmarks)
from dp3_toolkit.retarget.vector_task import VectorTask

__all__ = [
    "ALLEGRO_RIGHT", "ArmSolver", "HandFrame", "HandModel", "HandModelError", "HandRetargeter", "HandSource",
    "LandmarkError", "LandmarkFile", "MediaPipeSource", "RetargetConfig", "RetargetError", "RetargetMetrics",
    "RetargetOutput", "Retargeter", "SourceError", "VectorTask", "VisionProSource", "WristMapper",
    "calibrate_scale", "check_landmarks", "evaluate", "open_source", "save_landmarks", "wrist_frame",
]

"""`RetargetConfig` (how to retarget) and `HandModel` (where the hand is in a MuJoCo model), with Allegro defaults."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dp3_toolkit.retarget.errors import RetargetError

METHODS = ("dexpilot", "vector", "position")


@dataclass(frozen=True)
class HandModel:
    """Names, in a MuJoCo model, of what the retargeter drives. Defaults fit dp3-toolkit's Allegro robots.

    ``tip_sites`` pair with ``human_tips`` (MediaPipe indices), thumb first. Hand joints are the joints below
    ``palm``; arm joints are the joints on the path from the world to ``palm``. ``ee_site`` is the frame the arm's
    action addresses (dp3-toolkit's TCP). ``hand_to_palm`` rotates the MANO wrist frame into the palm body's frame
    (identity for the Allegro right hand, whose palm axes equal MANO's).
    """

    palm: str = "palm"
    wrist_site: str = "wrist"
    tip_sites: tuple[str, ...] = ("th_tip", "ff_tip", "mf_tip", "rf_tip")
    human_tips: tuple[int, ...] = (4, 8, 12, 16)
    ee_site: str = "tcp"
    #: Bodies whose origins are the robot's distal finger joints, paired with the human DIP/IP landmarks; their
    #: vectors (weight ``RetargetConfig.joint_weight``) pin down how each finger bends, not only where its tip is.
    joint_bodies: tuple[str, ...] = ("th_distal", "ff_distal", "mf_distal", "rf_distal")
    human_joints: tuple[int, ...] = (3, 7, 11, 15)
    hand_to_palm: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def __post_init__(self) -> None:
        if len(self.tip_sites) != len(self.human_tips) or len(self.tip_sites) < 2:
            raise RetargetError("HandModel: tip_sites and human_tips must pair up (thumb first, two or more)")
        if len(self.joint_bodies) != len(self.human_joints):
            raise RetargetError("HandModel: joint_bodies and human_joints must pair up (or both be empty)")
        if any(not 0 < i < 21 for i in (*self.human_tips, *self.human_joints)):
            raise RetargetError(f"HandModel: human_tips must be MediaPipe landmark indices 1..20, got "
                                f"{self.human_tips}")


#: dp3-toolkit's mesh-free right Allegro hand (also the layout of the vendor's model once tip sites are added).
ALLEGRO_RIGHT = HandModel()


@dataclass(frozen=True)
class RetargetConfig:
    """Every retargeting parameter, with defaults that work for the Allegro hand.

    Fingers: ``method`` "dexpilot" (wrist→tip vectors plus thumb–finger and finger–finger vectors whose references
    collapse when the human pinches, so robot pinches close), "vector" (wrist→tip vectors only) or "position"
    (the plain baseline: one stock mink FrameTask per fingertip, no temporal term, velocity limit or filter);
    the first two also steer wrist→distal-joint vectors at ``joint_weight`` so each finger bends like the human's.
    Human vectors are multiplied by ``scale`` (an Allegro hand is ~1.6× a human hand; `calibrate_scale` fits it to
    an operator). Each frame runs up to ``iterations`` damped Gauss–Newton steps from the previous solution
    (``first_iterations`` on the first frame; fewer once a step moves no joint by more than ``step_tol``), with joint limits, a per-frame velocity bound and a pull of
    ``temporal_cost`` toward the previous frame; residuals beyond ``huber_delta`` count linearly (a Huber loss, as
    dex-retargeting's, by reweighting each frame), so unreachable wrist vectors do not drown the pinch terms; the
    output passes a first-order low-pass filter
    ``y ← y + low_pass·(q − y)`` (1 = off).

    Arm: the wrist's motion since the clutch engaged, rotated by ``operator_to_robot`` and multiplied by
    ``workspace_scale``, moves the end effector from where it was then; ``workspace`` (lo, hi corners, metres)
    bounds the target.
    """

    method: str = "dexpilot"
    scale: float = 1.6
    iterations: int = 5
    step_tol: float = 2e-3  # rad: stop iterating once a step moves no joint more than this
    first_iterations: int = 30
    lm_damping: float = 1.0
    huber_delta: float | None = 0.03  # m: Huber loss on vector residuals (reweighted once per frame); None = L2
    damping: float = 1e-4
    temporal_cost: float = 2e-3
    velocity_limit: float | None = 12.0  # rad/s per hand joint (≈0.4 rad per frame at 30 frames/s)
    low_pass: float = 0.6
    solver: str = "daqp"
    project_dist: float = 0.03
    escape_dist: float = 0.05
    pinch_weight: float = 200.0
    pair_weight: float = 400.0
    wrist_weight: float = 10.0
    joint_weight: float = 0.1
    default_dt: float = 1 / 30
    # arm
    workspace_scale: float = 1.0
    # camera facing the operator (x right, y down, z toward the operator) → robot base (x forward, y left, z up):
    # the operator moves as if standing behind the robot, facing its table.
    operator_to_robot: tuple[tuple[float, ...], ...] = ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0))
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = (
        (0.25, -0.45, 0.02), (0.85, 0.45, 0.75))
    arm_iterations: int = 4

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise RetargetError(f"unknown retargeting method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.iterations < 1 or self.first_iterations < 1:
            raise RetargetError("iterations and first_iterations must be at least 1")
        if not 0.0 < self.low_pass <= 1.0:
            raise RetargetError(f"low_pass must be in (0, 1] (1 = no filter), got {self.low_pass}")
        if self.scale <= 0 or self.workspace_scale <= 0:
            raise RetargetError("scale and workspace_scale must be positive")
        r = np.asarray(self.operator_to_robot, dtype=float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
            raise RetargetError("operator_to_robot must be a 3×3 rotation matrix")

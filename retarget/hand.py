"""`HandRetargeter`: human fingertip geometry → hand joint targets, solved with mink every frame.

Per frame: the landmarks go into the MANO wrist frame (`landmarks.wrist_frame`), the reference vectors are built
(scaled wrist → fingertip vectors; with DexPilot also thumb–finger and finger–finger vectors whose references
collapse while the human pinches, with hysteresis), then a few damped Gauss–Newton steps (mink `solve_ik` on a
`VectorTask`, a temporal `PostureTask` toward the previous frame, joint limits and a velocity bound) move the hand
from its previous solution; a first-order low-pass filter smooths the output. Lost tracking holds the last pose.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import mink
import mujoco
import numpy as np

from dp3_toolkit.retarget.config import ALLEGRO_RIGHT, HandModel, RetargetConfig
from dp3_toolkit.retarget.landmarks import WRIST, wrist_frame
from dp3_toolkit.retarget.model import SplitModel, split_model
from dp3_toolkit.retarget.vector_task import VectorTask


class HandRetargeter:
    """Retargets one hand; ``step(landmarks)`` → joint targets in `joint_names` order."""

    def __init__(self, model: mujoco.MjSpec | str | Path | SplitModel, hand: HandModel = ALLEGRO_RIGHT,
                 config: RetargetConfig | None = None) -> None:
        self.names = hand
        self.config = cfg = config or RetargetConfig()
        self.split = model if isinstance(model, SplitModel) else split_model(model, hand)
        self.model = self.split.hand
        self.joint_names = self.split.hand_joints
        self.lower, self.upper = self.split.hand_range[:, 0], self.split.hand_range[:, 1]
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in self.joint_names])
        self.configuration = mink.Configuration(self.model)
        self._fk_data = mujoco.MjData(self.model)
        self.hand_to_palm = np.asarray(hand.hand_to_palm, dtype=float)
        self.tips = list(hand.human_tips)
        n, m = len(hand.tip_sites), len(hand.joint_bodies)
        # Frame 0 = wrist, 1..n = fingertips (thumb = 1), n+1..n+m = distal finger joints.
        frames = ((hand.wrist_site, "site"), *((t, "site") for t in hand.tip_sites),
                  *((b, "body") for b in hand.joint_bodies))
        human = (WRIST, *hand.human_tips, *hand.human_joints)
        wrist_pairs = [(0, i) for i in range(1, n + 1)]
        joint_pairs = [(0, n + 1 + i) for i in range(m)] if cfg.method != "position" else []
        if cfg.method == "dexpilot":
            thumb_pairs = [(j, 1) for j in range(2, n + 1)]  # finger → thumb
            finger_pairs = [(b, a) for a, b in combinations(range(2, n + 1), 2)]  # later finger → earlier
            self.pairs = thumb_pairs + finger_pairs + wrist_pairs + joint_pairs
            self.n_thumb, self.n_finger = len(thumb_pairs), len(finger_pairs)
        else:
            self.pairs = wrist_pairs + joint_pairs
            self.n_thumb = self.n_finger = 0
        self.n_tips, self.n_joints = n, len(joint_pairs)
        self._human_pairs = np.array([(human[a], human[b]) for a, b in self.pairs])
        self.tasks: list[mink.Task]
        self.limits: list = [mink.ConfigurationLimit(self.model, gain=0.95)]
        if cfg.method == "position":
            self.tip_tasks = [mink.FrameTask(s, "site", position_cost=1.0, orientation_cost=0.0,
                                             lm_damping=cfg.lm_damping) for s in hand.tip_sites]
            self.tasks = list(self.tip_tasks)
            self.vel_limits = self.limits
        else:
            self.vector = VectorTask(self.model, hand.palm, [(frames[a], frames[b]) for a, b in self.pairs],
                                     lm_damping=cfg.lm_damping)
            self.temporal = mink.PostureTask(self.model, cost=cfg.temporal_cost)
            self.tasks = [self.vector, self.temporal]
            self.vel_limits = list(self.limits)
            if cfg.velocity_limit:
                self.vel_limits.append(mink.VelocityLimit(self.model, {j: cfg.velocity_limit
                                                                       for j in self.joint_names}))
        self._palm_pose = self._palm_world()
        self.reset()

    # ---- state ----

    def reset(self, q: np.ndarray | None = None) -> None:
        """Forget the history; start from ``q`` (default: mid-range, as dex-retargeting does)."""
        q0 = (self.lower + self.upper) / 2 if q is None else np.asarray(q, dtype=float)
        full = self.model.qpos0.copy()
        full[self._qadr] = q0
        self.configuration.update(full)
        self.q = q0.copy()
        self.q_solved = q0.copy()
        self.output = q0.copy()
        self.started = False
        self.projected = np.zeros(self.n_thumb, dtype=bool)

    def _palm_world(self) -> mink.SE3:
        return self.configuration.get_transform_frame_to_world(self.names.palm, "body")

    # ---- references ----

    def human_keypoints(self, landmarks: np.ndarray, handedness: str = "right") -> np.ndarray:
        """Landmarks in the palm frame's axes (21, 3), wrist at the origin, unscaled."""
        kp, _ = wrist_frame(landmarks, handedness)
        return kp @ self.hand_to_palm.T

    def references(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference vectors (K, 3) and weights (K,) for human keypoints in the palm frame."""
        cfg = self.config
        h = keypoints[self._human_pairs[:, 1]] - keypoints[self._human_pairs[:, 0]]
        ref = cfg.scale * h
        w = np.ones(len(h))
        nt, nf, nw = self.n_thumb, self.n_finger, self.n_tips
        w[nt + nf + nw:] = cfg.joint_weight
        if cfg.method != "dexpilot":
            return ref, w
        d = np.linalg.norm(h, axis=1)
        # Thumb–finger pinch flags with hysteresis: set below project_dist, cleared above escape_dist.
        self.projected = np.where(self.projected, d[:nt] < cfg.escape_dist, d[:nt] < cfg.project_dist)
        unit = h / np.maximum(d, 1e-9)[:, None]
        for k in np.flatnonzero(self.projected):
            ref[k] = unit[k] * 1e-4
            w[k] = cfg.pinch_weight
        for m in range(nf):
            k = nt + m
            a, b = self.pairs[k]  # finger indices (1-based); their thumb pairs are a − 2 and b − 2
            if self.projected[a - 2] and self.projected[b - 2] and d[k] <= cfg.project_dist:
                ref[k] = unit[k] * cfg.project_dist
                w[k] = cfg.pair_weight
        w[nt + nf:] *= cfg.wrist_weight
        return ref, w

    # ---- solving ----

    def step(self, landmarks: np.ndarray | None, dt: float | None = None, handedness: str = "right") -> np.ndarray:
        """Joint targets for one frame of landmarks ((21, 3), metres); None (lost tracking) holds the last pose."""
        if landmarks is None:
            return self.output.copy()
        kp = self.human_keypoints(landmarks, handedness)
        ref, w = self.references(kp)
        cfg = self.config
        if cfg.method == "position":
            for task, r in zip(self.tip_tasks, ref[: self.n_tips]):
                target = self._palm_pose @ mink.SE3.from_translation(self.split.wrist_in_palm + r)
                task.set_target(target)
        else:
            self.vector.set_targets(ref)
            if cfg.huber_delta:  # Huber loss by reweighting: residuals beyond δ pull linearly, not quadratically
                r = np.linalg.norm(self.vector.vectors(self.configuration) - ref, axis=1)
                w = w * np.minimum(1.0, cfg.huber_delta / np.maximum(r, 1e-12))
            self.vector.set_weights(w)
            self.temporal.set_target(self.configuration.q)
        first = not self.started
        iters = cfg.first_iterations if first else cfg.iterations
        limits = self.limits if first else self.vel_limits
        step_dt = (dt if dt and dt > 0 else cfg.default_dt) / iters
        conf = self.configuration
        tasks = self.tasks[:1] if first and cfg.method != "position" else self.tasks  # no history to hold to yet
        for _ in range(iters):
            vel = mink.solve_ik(conf, tasks, step_dt, cfg.solver, damping=cfg.damping, limits=limits)
            conf.integrate_inplace(vel, step_dt)
            if np.abs(vel).max() * step_dt < cfg.step_tol:  # converged: the last step barely moved
                break
        self.q_solved = conf.q[self._qadr].copy()  # the QP's own solution, before the safety clip below
        q = np.clip(self.q_solved, self.lower, self.upper)
        self.q = q
        a = 1.0 if first or cfg.method == "position" else cfg.low_pass
        self.output = self.output + a * (q - self.output)
        self.started = True
        return self.output.copy()

    # ---- kinematics for metrics ----

    def forward(self, q: np.ndarray) -> mujoco.MjData:
        """Kinematics of the hand model at hand joints ``q`` (a scratch MjData; the solver's state is untouched)."""
        data = self._fk_data
        data.qpos[:] = self.model.qpos0
        data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, data)
        return data

    def tip_vectors(self, q: np.ndarray) -> np.ndarray:
        """Wrist → fingertip vectors (n_tips, 3) in the palm frame at hand joints ``q``."""
        data = self.forward(q)
        rot = data.body(self.names.palm).xmat.reshape(3, 3)
        w = data.site(self.names.wrist_site).xpos
        return np.stack([(data.site(s).xpos - w) @ rot for s in self.names.tip_sites])

    def tip_positions_world(self, q: np.ndarray) -> np.ndarray:
        """Fingertip positions (n_tips, 3) in the world at hand joints ``q``."""
        data = self.forward(q)
        return np.stack([data.site(s).xpos.copy() for s in self.names.tip_sites])

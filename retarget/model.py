"""Loading the robot's MuJoCo model and splitting it into the two problems retargeting solves.

The hand problem keeps only the joints below the palm (the arm frozen where the model puts it), so fingertip vectors
in the palm frame depend on the fingers alone; the arm problem keeps only the joints between the world and the palm
(the fingers rigid), so the end-effector frame depends on the arm alone. Both are plain MuJoCo models that mink
solves on; any robot whose palm body, wrist site and fingertip sites are named in a `HandModel` works.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from dp3_toolkit.retarget.config import HandModel
from dp3_toolkit.retarget.errors import HandModelError

def load_spec(source: mujoco.MjSpec | str | Path) -> mujoco.MjSpec:
    """A fresh MjSpec from a spec (copied), an MJCF path or an MJCF string."""
    if isinstance(source, mujoco.MjSpec):
        return source.copy()
    text = str(source)
    if text.lstrip().startswith("<"):
        return mujoco.MjSpec.from_string(text)
    path = Path(text)
    if not path.is_file():
        raise HandModelError(f"robot model {path} does not exist; pass an MJCF path, an MJCF string or an MjSpec")
    return mujoco.MjSpec.from_file(str(path))


def _ancestors(model: mujoco.MjModel, body: int) -> set[int]:
    out = set()
    while body > 0:
        out.add(body)
        body = int(model.body_parentid[body])
    return out


@dataclass(frozen=True)
class SplitModel:
    """The full model's hand and arm joints, and the reduced models that solve for each."""

    hand_joints: tuple[str, ...]
    arm_joints: tuple[str, ...]
    hand: mujoco.MjModel
    arm: mujoco.MjModel | None
    hand_range: np.ndarray  # (n, 2)
    wrist_in_palm: np.ndarray  # (3,)


def split_model(source: mujoco.MjSpec | str | Path, names: HandModel) -> SplitModel:
    spec = load_spec(source)
    try:
        full = spec.compile()
    except Exception as exc:
        raise HandModelError(f"the robot model does not compile: {exc}") from exc
    palm = mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_BODY, names.palm)
    if palm < 0:
        raise HandModelError(f"the robot model has no body {names.palm!r}; set HandModel(palm=...)")
    for s in (names.wrist_site, *names.tip_sites):
        if mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_SITE, s) < 0:
            raise HandModelError(f"the robot model has no site {s!r}; add it (MjSpec) or name another in HandModel")
    above = _ancestors(full, palm)
    hand, arm = [], []
    for j in range(full.njnt):
        body = int(full.jnt_bodyid[j])
        name = mujoco.mj_id2name(full, mujoco.mjtObj.mjOBJ_JOINT, j)
        kind = int(full.jnt_type[j])
        if kind not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            continue
        if body in above:
            arm.append(name)
        elif palm in _ancestors(full, body):
            hand.append(name)
    if not hand:
        raise HandModelError(f"no hinge or slide joints below body {names.palm!r}: nothing to retarget the fingers to")
    hand_model = _reduced(spec, set(hand))
    arm_model = _reduced(spec, set(arm)) if arm else None
    rng = np.array([hand_model.jnt_range[hand_model.joint(n).id] for n in hand])
    data = mujoco.MjData(hand_model)
    mujoco.mj_kinematics(hand_model, data)
    rot = data.body(names.palm).xmat.reshape(3, 3)
    wrist = (data.site(names.wrist_site).xpos - data.body(names.palm).xpos) @ rot
    return SplitModel(tuple(hand), tuple(arm), hand_model, arm_model, rng, wrist)


def _reduced(spec: mujoco.MjSpec, keep: set[str]) -> mujoco.MjModel:
    """The model with every joint outside ``keep`` removed (and what refers to joints: actuators, tendons, ...)."""
    s = spec.copy()
    for group in (s.actuators, s.equalities, s.tendons, s.sensors, s.keys):
        for el in list(group):
            s.delete(el)
    for j in list(s.joints):
        if j.name not in keep:
            s.delete(j)
    try:
        return s.compile()
    except Exception as exc:
        raise HandModelError(f"could not build the reduced retargeting model: {exc}") from exc

"""`VectorTask`: a mink task that steers vectors between sites, measured in a root body's frame, to references.

One task holds every vector (wrist → fingertip, fingertip → fingertip), so a retargeting step assembles one stacked
residual instead of one per fingertip. For vector k from site a_k to site b_k with root rotation R:

    e_k = Rᵀ (p_b − p_a) − r_k,      J_k = Rᵀ (J_b − J_a) + Rᵀ [p_b − p_a]× J_ω(root)

(the second term vanishes when the solved joints do not move the root, e.g. a hand with its arm held still).
Per-vector weights scale the cost and can change every frame, as DexPilot's pinch projection needs.
"""

from __future__ import annotations

from collections.abc import Sequence

import mink
import mujoco
import numpy as np

from dp3_toolkit.retarget.errors import HandModelError


def _skew(v: np.ndarray) -> np.ndarray:
    """Skew matrices of (K, 3) vectors, (K, 3, 3)."""
    s = np.zeros((len(v), 3, 3))
    s[:, 0, 1], s[:, 0, 2], s[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    s[:, 1, 0], s[:, 2, 0], s[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return s


Frame = tuple[str, str]  # (name, "site" | "body"); a body stands for its frame origin


class VectorTask(mink.Task):
    """Vectors ``frame_a → frame_b`` (sites or body origins) in the frame of body ``root``, toward references."""

    def __init__(self, model: mujoco.MjModel, root: str, pairs: Sequence[tuple[Frame, Frame]], cost: float = 1.0,
                 gain: float = 1.0, lm_damping: float = 1.0) -> None:
        self.k = len(pairs)
        super().__init__(cost=np.full(3 * self.k, float(cost)), gain=gain, lm_damping=lm_damping)
        self.base_cost = float(cost)
        self.root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root)
        if self.root < 0:
            raise HandModelError(f"the model has no body {root!r} to measure hand vectors in")
        names = sorted({f for p in pairs for f in p})
        ids = []
        for name, kind in names:
            obj = mujoco.mjtObj.mjOBJ_SITE if kind == "site" else mujoco.mjtObj.mjOBJ_BODY
            i = mujoco.mj_name2id(model, obj, name)
            if i < 0:
                raise HandModelError(f"the model has no {kind} {name!r} (fingertip and wrist frames are needed)")
            ids.append(i)
        self.frames = names
        self.ids = np.array(ids)
        self.is_site = np.array([k == "site" for _, k in names])
        self._site_rows = np.flatnonzero(self.is_site)
        self._body_rows = np.flatnonzero(~self.is_site)
        self._p = np.zeros((len(names), 3))
        slot = {f: i for i, f in enumerate(names)}
        self.a = np.array([slot[a] for a, _ in pairs])
        self.b = np.array([slot[b] for _, b in pairs])
        self.targets = np.zeros((self.k, 3))
        self._jac = np.zeros((len(names), 3, model.nv))
        self._jr = np.zeros((3, model.nv))
        # Whether any dof moves the root (its rotational Jacobian is then needed).
        self._root_moves = _has_moving_ancestor(model, self.root)

    def set_targets(self, targets: np.ndarray) -> None:
        """Reference vectors (K, 3) in the root frame."""
        t = np.asarray(targets, dtype=float).reshape(self.k, 3)
        self.targets = t

    def set_weights(self, weights: np.ndarray) -> None:
        """Per-vector weights (K,); the cost of vector k is sqrt(w_k) × the task's base cost."""
        w = np.sqrt(np.asarray(weights, dtype=float).reshape(self.k))
        self.cost = np.repeat(w * self.base_cost, 3)

    def _positions(self, d: mujoco.MjData) -> np.ndarray:
        p = self._p
        p[self._site_rows] = d.site_xpos[self.ids[self._site_rows]]
        if len(self._body_rows):
            p[self._body_rows] = d.xpos[self.ids[self._body_rows]]
        return p

    def vectors(self, configuration: mink.Configuration) -> np.ndarray:
        """The current vectors (K, 3) in the root frame."""
        d = configuration.data
        p = self._positions(d)
        rot = d.xmat[self.root].reshape(3, 3)
        return (p[self.b] - p[self.a]) @ rot

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        return (self.vectors(configuration) - self.targets).reshape(-1)

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        m, d = configuration.model, configuration.data
        for i, (fid, site) in enumerate(zip(self.ids, self.is_site)):
            if site:
                mujoco.mj_jacSite(m, d, self._jac[i], None, int(fid))
            else:
                mujoco.mj_jacBody(m, d, self._jac[i], None, int(fid))
        rot_t = d.xmat[self.root].reshape(3, 3).T
        jac = rot_t @ (self._jac[self.b] - self._jac[self.a])  # (K, 3, nv)
        if self._root_moves:
            mujoco.mj_jacBody(m, d, None, self._jr, self.root)
            p = self._positions(d)
            v = p[self.b] - p[self.a]
            jac = jac + rot_t @ (_skew(v) @ self._jr)
        return jac.reshape(3 * self.k, m.nv)


def _has_moving_ancestor(model: mujoco.MjModel, body: int) -> bool:
    while body > 0:
        if model.body_dofnum[body] > 0:
            return True
        body = int(model.body_parentid[body])
    return False

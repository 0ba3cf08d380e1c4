"""`TrainingData`: a dataset's arrays in memory and DP3's training windows over them, gathered as batches.

Windows are `dataset.windows.window_index` rows (DP3's `SequenceSampler`: H frames, To − 1 frames of edge padding
before each episode and Ta − 1 after) and a batch reads exactly `dataset.windows.window_frames` of them, so the
tested window code is the training code. Only the To observation frames the encoder uses are gathered.

Several datasets (demonstrations and corrected rollouts of one task and layout) train as one: their episodes are
concatenated, and windows never cross an episode. ``train_on="human"`` keeps only the windows whose H action frames
were all produced by a human (`dataset.interventions`: every frame of a demonstration, the takeover frames of a
corrected rollout) — HG-DAgger's rule that the policy learns the operator's actions only; ``"all"`` keeps every
window.

Translation augmentation (``shift`` metres): each window's scene moves by one random x/y offset — its real points
(not the zero rows that pad clouds to N points, which deployment never moves either), its end-effector state and
its absolute end-effector actions alike.

Yaw augmentation (``rotate`` degrees): each window's scene turns by one random angle about a vertical axis through
``pivot`` (the demonstrations' mean TCP position) — real points, end-effector positions, and end-effector
orientations (the rotation vectors ``ee_rx/ry/rz``, relative to the home orientation in the world frame, are
composed with the turn) of state and absolute actions alike. It is the rotational counterpart of the translation:
a demonstration of a cube at yaw ψ grasped at yaw φ also shows the cube at ψ + θ grasped at φ + θ.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dp3_toolkit.dataset import interventions
from dp3_toolkit.dataset.store import Dataset
from dp3_toolkit.dataset.windows import window_frames, window_index
from dp3_toolkit.policy.checkpoint import fingerprint
from dp3_toolkit.policy.dp3 import PolicyConfig
from dp3_toolkit.policy.errors import TrainingError

#: Which windows train: every one, or only those whose actions a human produced (HG-DAgger).
TRAIN_ON = ("all", "human")


class TrainingData:
    """Point clouds (xyz), ``agent_pos`` (from data/state) and actions in memory — on the training device."""

    def __init__(self, ds: Dataset | Sequence[Dataset], cfg: PolicyConfig, device: torch.device, shift: float = 0.0,
                 rotate: float = 0.0, train_on: str = "all") -> None:
        datasets = [ds] if isinstance(ds, Dataset) else list(ds)
        if train_on not in TRAIN_ON:
            raise TrainingError(f"--train-on must be one of {', '.join(TRAIN_ON)}, got {train_on!r}")
        loaded, ends, human, offset = [], [], [], 0
        for d in datasets:
            for key in ("point_cloud", "state", "action"):
                if key not in d.keys:
                    raise TrainingError(f"{d.path}: no data/{key}; DP3 needs point_cloud, state and action")
            if d.n_episodes == 0:
                raise TrainingError(f"{d.path}: the dataset has no episodes; record some with dp3-collect first")
            arrays = d.load(["point_cloud", "state", "action"])
            for key, a in arrays.items():
                bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
                if bad.any():
                    raise TrainingError(f"{d.path}: data/{key} has NaN or inf at frame {int(np.argmax(bad))}; "
                                        f"fix or delete that episode (dp3-dataset validate / delete)")
            loaded.append(arrays)
            ends.append(np.asarray(d.episode_ends, np.int64) + offset)
            human.append(interventions.human_frames(d))
            offset += d.n_frames
        ds = datasets[0]
        cat = {k: np.concatenate([a[k] for a in loaded]) for k in ("point_cloud", "state", "action")}
        episode_ends = np.concatenate(ends)
        self.arrays = {"point_cloud": np.ascontiguousarray(cat["point_cloud"][..., :3], dtype=np.float32),
                       "agent_pos": cat["state"].astype(np.float32),
                       "action": cat["action"].astype(np.float32)}
        self.human = np.concatenate(human)
        self.fingerprint = fingerprint(episode_ends, self.arrays)
        self.index = window_index(episode_ends, cfg.horizon, cfg.n_obs_steps - 1, cfg.n_action_steps - 1)
        self.horizon, self.n_obs = cfg.horizon, cfg.n_obs_steps
        self.train_on = train_on
        self.windows_available = len(self.index)
        if train_on == "human":
            keep = self.human[window_frames(self.index, self.horizon)].all(axis=1)
            if not keep.any():
                raise TrainingError("--train-on human: no window of H frames was produced by a human in "
                                    + ", ".join(str(d.path) for d in datasets)
                                    + " (demonstrations, or the takeovers of dp3-deploy --takeover recordings)")
            self.index = self.index[keep]
        self.device = device
        self.tensors = {k: torch.from_numpy(v).to(device) for k, v in self.arrays.items()}
        self.shift = float(shift)
        self.shift_channels = shift_channels(ds) if self.shift > 0 else {}
        self.rotate = float(rotate)
        self.rotate_channels = rotate_channels(ds) if self.rotate > 0 else {}
        pos = self.arrays["agent_pos"][:, self.rotate_channels["agent_pos"][:2]] if self.rotate else np.zeros((1, 2))
        self.pivot = torch.from_numpy(pos.mean(0).astype(np.float32)).to(device)

    def __len__(self) -> int:
        return len(self.index)

    def normalizer_data(self) -> dict[str, np.ndarray]:
        """The arrays the normalizer is fitted on, widened to what augmentation can produce: ±shift on the translated
        channels, and the ranges the yaw turns reach (measured on the data turned to ±rotate)."""
        if not self.shift and not self.rotate:
            return self.arrays
        out = {}
        for key, a in self.arrays.items():
            flat = a.reshape(-1, a.shape[-1])
            lo, hi = flat.min(0).copy(), flat.max(0).copy()
            if self.rotate and key in self.rotate_channels:
                for sign in (-1.0, 1.0):
                    turned = self._turn(key, torch.from_numpy(flat).to(self.device)[None],
                                        torch.full((1,), sign * np.deg2rad(self.rotate), device=self.device))
                    t = turned[0].cpu().numpy()
                    if key == "point_cloud":
                        t = t[np.abs(flat).sum(1) > 0]
                    if len(t):
                        lo, hi = np.minimum(lo, t.min(0)), np.maximum(hi, t.max(0))
            for c in self.shift_channels.get(key, []):
                lo[c] -= self.shift
                hi[c] += self.shift
            out[key] = np.concatenate([flat, lo[None], hi[None]])
        return out

    def frames(self, windows: np.ndarray) -> np.ndarray:
        """(B, H) frame indices of the given window numbers."""
        return window_frames(self.index[np.asarray(windows)], self.horizon)

    def batch(self, windows: np.ndarray, rng: np.random.Generator | None = None) -> dict[str, torch.Tensor]:
        """Windows as tensors: ``point_cloud`` (B, To, N, 3), ``agent_pos`` (B, To, Ds), ``action`` (B, H, Da).
        With ``shift`` set and an ``rng``, each window is translated (see the module docstring)."""
        idx = torch.from_numpy(self.frames(windows)).to(self.device)
        obs_idx = idx[:, : self.n_obs]
        out = {"point_cloud": self.tensors["point_cloud"][obs_idx], "agent_pos": self.tensors["agent_pos"][obs_idx],
               "action": self.tensors["action"][idx]}
        if self.rotate and rng is not None:
            theta = torch.from_numpy(np.deg2rad(rng.uniform(-self.rotate, self.rotate, len(idx))).astype(np.float32))
            for key in self.rotate_channels:
                out[key] = self._turn(key, out[key], theta.to(self.device))
        if self.shift and rng is not None:
            n = len(idx)
            d = torch.from_numpy(rng.uniform(-self.shift, self.shift, (n, 2)).astype(np.float32)).to(self.device)
            for key, ch in self.shift_channels.items():  # gathered tensors are fresh copies: shift in place
                x = out[key]
                offset = d.view(n, *([1] * (x.dim() - 2)), 2)
                if key == "point_cloud":  # padding rows stay at the origin, as at deployment
                    offset = offset * x.ne(0).any(-1, keepdim=True)
                x[..., ch] += offset
        return out

    def _turn(self, key: str, x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """``x`` (B, ..., C) with window b turned by ``theta[b]`` about the vertical axis through the pivot."""
        b = x.shape[0]
        c, s = theta.cos().view(b, *([1] * (x.dim() - 1))), theta.sin().view(b, *([1] * (x.dim() - 1)))
        x = x.clone()
        ch = self.rotate_channels[key]
        px, py = ch[0], ch[1]
        dx, dy = x[..., px : px + 1] - self.pivot[0], x[..., py : py + 1] - self.pivot[1]
        nx, ny = self.pivot[0] + c * dx - s * dy, self.pivot[1] + s * dx + c * dy
        if key == "point_cloud":  # padding rows stay at the origin
            real = x.ne(0).any(-1, keepdim=True)
            nx, ny = torch.where(real, nx, x[..., px : px + 1]), torch.where(real, ny, x[..., py : py + 1])
        x[..., px : px + 1], x[..., py : py + 1] = nx, ny
        if len(ch) == 5:  # ee_rx, ee_ry, ee_rz: R ← Rz(θ)·R
            r = ch[2:]
            x[..., r] = compose_yaw(x[..., r], theta.view(b, *([1] * (x.dim() - 2))).expand(x.shape[:-1]))
        return x


def compose_yaw(rotvec: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Rotation vectors of Rz(θ)·exp(r), through quaternions (angle kept in [0, π], as `matrix_to_rotvec` does)."""
    angle = rotvec.norm(dim=-1, keepdim=True)
    axis = torch.where(angle > 1e-12, rotvec / angle.clamp_min(1e-12), torch.zeros_like(rotvec))
    w, v = torch.cos(angle / 2), axis * torch.sin(angle / 2)
    hw, hz = torch.cos(theta / 2)[..., None], torch.sin(theta / 2)[..., None]
    zv = torch.zeros_like(v)
    zv[..., 2:3] = hz
    # (hw, zv) ⊗ (w, v) = (hw·w − zv·v, hw·v + w·zv + zv × v)
    nw = hw * w - (zv * v).sum(-1, keepdim=True)
    nv = hw * v + w * zv + torch.cross(zv, v, dim=-1)
    sign = torch.where(nw < 0, -1.0, 1.0)
    nw, nv = nw * sign, nv * sign
    norm = nv.norm(dim=-1, keepdim=True)
    half = torch.atan2(norm, nw)
    return torch.where(norm > 1e-12, nv / norm.clamp_min(1e-12) * 2 * half, 2 * nv)


def demonstrated_yaw_spread(ds: Dataset) -> float:
    """How much the demonstrations' final TCP yaw (degrees, about the world z axis, relative to the home
    orientation) differs between episodes: large when the demonstrator turns the tool to each scene (a cube's
    orientation), ~0 when every demonstration ends at the same yaw. 0 without orientation channels."""
    names = list(ds.attrs.get("action_names") or [])
    if ds.n_episodes < 2 or not {"ee_rx", "ee_ry", "ee_rz"} <= set(names):
        return 0.0
    from dp3_toolkit.collect.rotations import rotvec_to_matrix  # the convention the tasks record orientations in

    actions = ds.load(["action"])["action"]
    last = actions[np.asarray(ds.episode_ends) - 1][:, [names.index(k) for k in ("ee_rx", "ee_ry", "ee_rz")]]
    mats = [rotvec_to_matrix(r) for r in last.astype(np.float64)]
    yaws = np.unwrap(np.sort([np.arctan2(m[1, 0], m[0, 0]) for m in mats]))
    return float(np.degrees(yaws.max() - yaws.min()))


def rotate_channels(ds: Dataset) -> dict[str, list[int]]:
    """Channels turned by yaw augmentation, per key: x, y (and ee_rx, ee_ry, ee_rz where the layout has them);
    refused when the layout does not name the end effector's x/y or the actions are deltas."""
    out = {"point_cloud": [0, 1]}
    names = {"agent_pos": list(ds.attrs.get("state_names") or []), "action": list(ds.attrs.get("action_names") or [])}
    if ds.attrs.get("action_mode", "absolute") != "absolute":
        raise TrainingError(f"{ds.path}: --augment-rotate needs absolute actions (action_mode is "
                            f"{ds.attrs.get('action_mode')}); train without it")
    for key, n in names.items():
        need = ["ee_x", "ee_y", "ee_rx", "ee_ry", "ee_rz"]
        if not all(k in n for k in need):
            raise TrainingError(f"{ds.path}: --augment-rotate needs the end-effector channels {need} in the "
                                f"{'state' if key == 'agent_pos' else 'action'} names ({n}); train without it")
        out[key] = [n.index(k) for k in need]
    return out


def shift_channels(ds: Dataset) -> dict[str, list[int]]:
    """Which channels hold world x/y, per key, for translation augmentation (refused when the layout has none)."""
    names = {"agent_pos": list(ds.attrs.get("state_names") or []),
             "action": list(ds.attrs.get("action_names") or [])}
    out = {"point_cloud": [0, 1]}
    for key, n in names.items():
        if key == "action" and ds.attrs.get("action_mode", "absolute") != "absolute":
            continue  # delta actions do not change under a translation of the scene
        if "ee_x" not in n or "ee_y" not in n:
            raise TrainingError(f"{ds.path}: --augment-shift needs end-effector channels ee_x/ee_y in the "
                                f"{'state' if key == 'agent_pos' else 'action'} names ({n}); train without it")
        out[key] = [n.index("ee_x"), n.index("ee_y")]
    return out

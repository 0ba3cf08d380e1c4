"""The deployment API: load a checkpoint, `reset()`, `act(obs)` → an action chunk; and an ONNX denoiser export.

    policy = Policy.load("runs/lift/latest.pt")      # CPU or CUDA ("auto")
    policy.reset()
    chunk = policy.act({"point_cloud": cloud, "agent_pos": state})   # (Ta, Da), execute in order

Observations are what the dataset stored: the processed cloud (N, 3|6) and ``agent_pos``. A raw world-frame cloud
(``points``, any number of points, e.g. from a real sensor) goes through the same crop and farthest point sampling
as the dataset's. The observation history holds the last To observations; at the start of an episode the first one
is repeated, as during training.
"""

from __future__ import annotations

import os
from collections import deque
from typing import Any

import numpy as np
import torch

from dp3_toolkit.dataset.pointcloud import CropBox, PointCloudConfig, PointCloudProcessor
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig
from dp3_toolkit.policy.train import TrainingError, load_checkpoint, resolve_device


class Policy:
    def __init__(self, net: DP3Policy, meta: dict[str, Any], device: torch.device) -> None:
        self.net = net.eval()
        self.meta = meta
        self.device = device
        self.config: PolicyConfig = net.config
        crop = meta.get("crop_box")
        self.processor = PointCloudProcessor(PointCloudConfig(
            num_points=self.config.num_points,
            crop=CropBox(tuple(crop[0]), tuple(crop[1])) if crop else None,
        ))
        self.history: deque[dict[str, np.ndarray]] = deque(maxlen=self.config.n_obs_steps)
        self.generator = torch.Generator(device=device)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "auto", use_ema: bool = True) -> Policy:
        dev = resolve_device(device)
        ckpt = load_checkpoint(path, dev)
        net = DP3Policy(PolicyConfig(**ckpt["policy_config"])).to(dev)
        net.load_state_dict(ckpt["ema"]["model"] if use_ema else ckpt["model"])
        meta = {k: ckpt.get(k) for k in ("dataset", "fingerprint", "layout", "task", "robot", "control_hz", "camera",
                                          "crop_box", "action_mode", "step", "epoch")}
        return cls(net, meta, dev)

    @property
    def action_names(self) -> list[str]:
        return list(self.config.action_names)

    def check_layout(self, state_names, action_names, where: str = "the task") -> None:
        """Refuse to drive a robot whose state/action layout differs from the training data's."""
        if list(state_names) != list(self.config.state_names) or list(action_names) != list(self.config.action_names):
            raise TrainingError(
                f"this checkpoint was trained on state {self.config.state_names} / action {self.config.action_names};"
                f" {where} has state {list(state_names)} / action {list(action_names)}"
            )

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def reset(self) -> None:
        self.history.clear()

    def _prepare(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if "point_cloud" in obs:
            pc = np.asarray(obs["point_cloud"], dtype=np.float32)
        elif "points" in obs:
            pc = self.processor(np.asarray(obs["points"], dtype=np.float32))
        else:
            raise ValueError("obs needs 'point_cloud' (processed, as in the dataset) or 'points' (raw, world frame)")
        if pc.shape[0] != self.config.num_points:
            raise ValueError(f"point_cloud has {pc.shape[0]} points; the policy takes {self.config.num_points}")
        state = np.asarray(obs["agent_pos"], dtype=np.float32).reshape(-1)
        if state.shape[0] != self.config.state_dim:
            raise ValueError(f"agent_pos has {state.shape[0]} values; the policy takes {self.config.state_dim}")
        return {"point_cloud": pc[:, :3], "agent_pos": state}

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The next (Ta, Da) action chunk for the current observation."""
        o = self._prepare(obs)
        if not self.history:
            for _ in range(self.config.n_obs_steps):
                self.history.append(o)
        else:
            self.history.append(o)
        batch = {k: torch.from_numpy(np.stack([h[k] for h in self.history]))[None].to(self.device)
                 for k in ("point_cloud", "agent_pos")}
        out = self.net.predict_action(batch, generator=self.generator)
        return out["action"][0].cpu().numpy().astype(np.float64)

    def export_onnx(self, path: str | os.PathLike) -> str:
        """The denoiser (UNet: sample, timestep, global_cond → x0) as ONNX, for robots' onboard computers."""
        from dp3_toolkit.policy import model as model_module

        cfg = self.config
        unet = _Denoiser(self.net.model).eval()
        sample = torch.zeros(1, cfg.horizon, cfg.action_dim)
        timestep = torch.zeros(1, dtype=torch.long)
        cond = torch.zeros(1, self.net.obs_encoder.output_dim * cfg.n_obs_steps)
        prev = model_module.SHORT_SEQUENCE_KERNELS
        model_module.set_short_sequence_kernels(False)  # export the plain convolution graph
        try:
            import warnings

            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(unet.cpu(), (sample, timestep, cond), str(path), dynamo=False, opset_version=17,
                                  input_names=["sample", "timestep", "global_cond"], output_names=["x0"],
                                  dynamic_axes={"sample": {0: "batch"}, "timestep": {0: "batch"},
                                                "global_cond": {0: "batch"}, "x0": {0: "batch"}})
        finally:
            model_module.set_short_sequence_kernels(prev)
            self.net.model.to(self.device)
        return str(path)


class _Denoiser(torch.nn.Module):
    def __init__(self, unet: torch.nn.Module) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        return self.unet(sample, timestep, global_cond)

"""`Policy`: a trained checkpoint driven one control step at a time, fed exactly what training fed the network.

    policy = Policy.load("runs/lift/latest.pt")   # CPU or CUDA ("auto")
    policy.reset()                                 # at the start of every episode
    while running:
        action = policy.step(obs)                  # every control step: this step's observation in, its action out

Training windows hold To *consecutive* control steps, so the policy must see every step's observation. `step`
observes each one and hands out the planned chunk one action at a time, planning a new chunk (Ta actions from the
last To observations) when the current one is used up. At the start of an episode the first observation is
repeated, as the training windows' edge padding does. Code that schedules chunks itself (e.g. planning the next
chunk while the current one executes) calls `observe` every step and `plan` when a chunk is due; an observation may
carry its ``timestamp`` (s) and the policy warns when consecutive ones are not one control period apart.

Observations are what the dataset stored — the processed cloud ``point_cloud`` (N, 3|6) and ``agent_pos`` — or a
raw world-frame cloud ``points`` (any number of points, e.g. from a real sensor), which goes through the dataset's
recorded processing (crop, voxel, outliers, farthest point sampling, zero padding) exactly as recorded.
"""

from __future__ import annotations

import os
import warnings
from collections import deque
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from dp3_toolkit.dataset.pointcloud import PROCESSING_KEY, PointCloudConfig, PointCloudProcessor
from dp3_toolkit.policy.checkpoint import DATASET_META_KEYS, load_checkpoint, resolve_device
from dp3_toolkit.policy.dp3 import DP3Policy, PolicyConfig
from dp3_toolkit.policy.errors import DeploymentError


class Policy:
    def __init__(self, net: DP3Policy, meta: dict[str, Any], device: torch.device) -> None:
        self.net = net.eval()
        self.meta = meta
        self.device = device
        self.config: PolicyConfig = net.config
        record = meta.get(PROCESSING_KEY)
        self.processing: PointCloudConfig | None = PointCloudConfig.from_record(record) if record else None
        self.processor = PointCloudProcessor(self.processing) if self.processing else None
        self.history: deque[dict[str, np.ndarray]] = deque(maxlen=self.config.n_obs_steps)
        self.chunk: deque[np.ndarray] = deque()
        self.last_plan: np.ndarray | None = None  # the (H, Da) action_pred of the latest plan
        self.chunk_step = 0  # which action of the latest plan `step` returned last (0: planned at that step)
        self.generator = torch.Generator(device=device)
        self._last_time: float | None = None
        hz = meta.get("control_hz")
        self.period = 1.0 / float(hz) if hz else None

    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "auto", use_ema: bool = True,
             inference_steps: int | None = None) -> Policy:
        """A checkpoint ready to act. ``inference_steps`` overrides the DDIM steps per plan the checkpoint was
        trained to use (fewer: a faster plan, to be checked for success with ``dp3-eval --inference-steps``)."""
        dev = resolve_device(device)
        ckpt = load_checkpoint(path, dev)
        cfg = PolicyConfig(**ckpt["policy_config"])
        if inference_steps is not None:
            if not 1 <= inference_steps <= cfg.num_train_timesteps:
                raise DeploymentError(f"inference_steps must be in 1…{cfg.num_train_timesteps} (the training "
                                      f"noise schedule's steps), got {inference_steps}")
            cfg = replace(cfg, num_inference_steps=int(inference_steps))
        net = DP3Policy(cfg).to(dev)
        net.load_state_dict(ckpt["ema"]["model"] if use_ema else ckpt["model"])
        meta = {k: ckpt.get(k) for k in ("dataset", "fingerprint", "layout", "step", "epoch", PROCESSING_KEY,
                                          *DATASET_META_KEYS)}
        if ckpt["format"].endswith("checkpoint-1") and meta.get(PROCESSING_KEY) is None and meta.get("crop_box"):
            # version-1 checkpoints came from datasets whose processing was crop + FPS only
            from dp3_toolkit.dataset.pointcloud import processing_from_attrs

            legacy = processing_from_attrs({"source_format": "dp3-toolkit", "crop_box": meta["crop_box"],
                                            "num_points": net.config.num_points,
                                            "point_channels": meta["layout"]["point_channels"]})
            meta[PROCESSING_KEY] = legacy.to_record()
        return cls(net, meta, dev)

    @property
    def state_names(self) -> list[str]:
        return list(self.config.state_names)

    @property
    def action_names(self) -> list[str]:
        return list(self.config.action_names)

    def check_layout(self, state_names, action_names, where: str = "the task") -> None:
        """Refuse to drive a robot whose state or action layout differs from the training data's."""
        for what, have, want in (("state", list(state_names), self.state_names),
                                 ("action", list(action_names), self.action_names)):
            if have != want:
                raise DeploymentError(f"this checkpoint was trained on {what} {want}; {where} has {what} {have}. "
                                      f"Use a checkpoint trained on data from this robot")

    def seed(self, seed: int) -> None:
        """Seed the sampling noise (rollouts with the same seed plan the same chunks)."""
        self.generator.manual_seed(int(seed))

    def reset(self) -> None:
        """Forget the episode: the next observation starts a new history."""
        self.history.clear()
        self.chunk.clear()
        self.last_plan = None
        self._last_time = None

    # ---- the control loop ----------------------------------------------------------------------------------------
    def step(self, obs: dict[str, Any]) -> np.ndarray:
        """Observe this control step and return its action (Da,); plans a new chunk when the current one is used up."""
        self.observe(obs)
        if self.chunk:
            self.chunk_step += 1
        else:
            self.chunk.extend(self.plan())
            self.chunk_step = 0
        return self.chunk.popleft()

    def observe(self, obs: dict[str, Any]) -> None:
        """Add one control step's observation to the history (call it for every step, executed or not)."""
        o = self._prepare(obs)
        t = obs.get("timestamp")
        if t is not None and self._last_time is not None and self.period:
            gap = float(t) - self._last_time
            if not 0.5 * self.period <= gap <= 1.5 * self.period:
                warnings.warn(f"observations {gap:.3f} s apart; the policy was trained on frames {self.period:.3f} s "
                              f"apart (control_hz {1 / self.period:g}): observe every control step", stacklevel=2)
        self._last_time = None if t is None else float(t)
        if not self.history:
            self.history.extend([o] * self.config.n_obs_steps)  # episode start: the first frame repeated
        else:
            self.history.append(o)

    def network_input(self) -> dict[str, torch.Tensor]:
        """The observation window the network receives: ``point_cloud`` (1, To, N, 3) and ``agent_pos`` (1, To, Ds),
        before normalization — the same tensors a training batch holds for this step."""
        if not self.history:
            raise DeploymentError("no observation yet: call observe(obs) (or step(obs)) first")
        return {k: torch.from_numpy(np.stack([h[k] for h in self.history]))[None].to(self.device)
                for k in ("point_cloud", "agent_pos")}

    def plan(self) -> np.ndarray:
        """A new (Ta, Da) chunk from the last To observations (the first action is for the latest one)."""
        out = self.net.predict_action(self.network_input(), generator=self.generator)
        self.last_plan = out["action_pred"][0].cpu().numpy().astype(np.float64)
        return out["action"][0].cpu().numpy().astype(np.float64)

    def _prepare(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        if "point_cloud" in obs:
            pc = np.asarray(obs["point_cloud"], dtype=np.float32)
        elif "points" in obs:
            if self.processor is None:
                raise DeploymentError("this checkpoint's dataset does not record how its clouds were processed "
                                      "(e.g. an official DP3 dataset): pass 'point_cloud' processed as its clouds were")
            pc = self.processor(np.asarray(obs["points"], dtype=np.float32), obs.get("colors"))
        else:
            raise DeploymentError("obs needs 'point_cloud' (processed, as in the dataset) or 'points' (raw, world "
                                  "frame)")
        if pc.ndim != 2 or pc.shape[0] != self.config.num_points or pc.shape[1] < 3:
            raise DeploymentError(f"point_cloud has shape {pc.shape}; the policy takes ({self.config.num_points}, 3+)")
        state = np.asarray(obs["agent_pos"], dtype=np.float32).reshape(-1)
        if state.shape[0] != self.config.state_dim:
            raise DeploymentError(f"agent_pos has {state.shape[0]} values; the policy takes {self.config.state_dim} "
                                  f"({', '.join(self.state_names)})")
        return {"point_cloud": np.ascontiguousarray(pc[:, :3]), "agent_pos": state}

    # ---- export ----------------------------------------------------------------------------------------------------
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

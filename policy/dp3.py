"""`DP3Policy`: encoder + UNet + normalizer + noise scheduler — DP3's training loss and action sampling.

Observation windows of ``n_obs_steps`` frames are normalized, encoded frame by frame and concatenated into the
global condition. Training noises the normalized action chunk at a random step of a 100-step cosine schedule and
regresses the clean chunk (``prediction_type="sample"``, plain MSE). Sampling runs the diffusers scheduler (DDIM,
10 steps by default; DDPM and DPM-Solver++ selectable) from Gaussian noise and executes
``action_pred[:, To-1 : To-1+Ta]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from dp3_toolkit.policy.model import ConditionalUnet1D, ObsEncoder
from dp3_toolkit.policy.normalizer import Normalizer

VARIANTS = {
    "dp3": {"down_dims": (512, 1024, 2048), "blocks_per_level": 2},
    "simple_dp3": {"down_dims": (128, 256, 384), "blocks_per_level": 1},
}


@dataclass
class PolicyConfig:
    """Shapes and hyperparameters; defaults are the paper's (H = 4, To = 2, Ta = 3, DDIM with 10 steps)."""

    state_dim: int
    action_dim: int
    num_points: int = 1024
    variant: str = "simple_dp3"
    down_dims: tuple[int, ...] | None = None
    blocks_per_level: int | None = None
    horizon: int = 4
    n_obs_steps: int = 2
    n_action_steps: int = 3
    encoder_output_dim: int = 64
    diffusion_step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    scheduler: str = "ddim"
    state_names: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {self.variant!r}")
        v = VARIANTS[self.variant]
        self.down_dims = tuple(self.down_dims or v["down_dims"])
        self.blocks_per_level = self.blocks_per_level or v["blocks_per_level"]
        if self.horizon <= 0 or self.horizon % 4:
            raise ValueError(f"horizon must be a positive multiple of 4 (the UNet halves it twice), got {self.horizon}")
        if not 1 <= self.n_obs_steps <= self.horizon:
            raise ValueError(f"n_obs_steps must be in 1..horizon, got {self.n_obs_steps}")
        if not 1 <= self.n_action_steps <= self.horizon - self.n_obs_steps + 1:
            raise ValueError(f"n_action_steps must be in 1..horizon-n_obs_steps+1 = "
                             f"{self.horizon - self.n_obs_steps + 1}, got {self.n_action_steps}")
        if self.scheduler not in ("ddim", "ddpm", "dpmsolver++"):
            raise ValueError(f"scheduler must be ddim, ddpm or dpmsolver++, got {self.scheduler!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["down_dims"] = list(self.down_dims)
        return d


def make_scheduler(kind: str, num_train_timesteps: int = 100):
    """DP3's noise scheduler (diffusers): cosine betas, x0 prediction, clipped samples."""
    from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler

    common = dict(num_train_timesteps=num_train_timesteps, beta_start=0.0001, beta_end=0.02,
                  beta_schedule="squaredcos_cap_v2", prediction_type="sample")
    if kind == "ddim":
        return DDIMScheduler(**common, clip_sample=True, set_alpha_to_one=True, steps_offset=0)
    if kind == "ddpm":
        return DDPMScheduler(**common, clip_sample=True, variance_type="fixed_small")
    return DPMSolverMultistepScheduler(**common, algorithm_type="dpmsolver++", thresholding=False)


class DP3Policy(nn.Module):
    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.obs_encoder = ObsEncoder(config.state_dim, 3, config.encoder_output_dim)
        self.model = ConditionalUnet1D(
            input_dim=config.action_dim,
            global_cond_dim=self.obs_encoder.output_dim * config.n_obs_steps,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
            blocks_per_level=config.blocks_per_level,
        )
        self.normalizer = Normalizer().empty_like(
            {"action": config.action_dim, "agent_pos": config.state_dim, "point_cloud": 3})
        self.noise_scheduler = make_scheduler(config.scheduler, config.num_train_timesteps)
        self._ac = torch.as_tensor(self.noise_scheduler.alphas_cumprod, dtype=torch.float32)
        #: Sample DDIM through `dp3_toolkit.policy.sampler.FlatSampler` (dense per-horizon matrices, rebuilt whenever the
        #: weights change; same outputs to ~1e-6). For models under 50 M parameters on a CPU the whole
        #: prediction is also traced by TorchScript, which removes per-op Python overhead (it dominates Simple DP3
        #: at batch 1); DP3 is bound by weight traffic instead. The flat copy of DP3's live weights takes ~360 MB.
        self.fast_sampling = True
        self._fast: dict[tuple, object] = {}

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_fast"] = {}  # built predictors (possibly TorchScript) are a cache: never copied or pickled
        return state

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ---- conditioning -----------------------------------------------------------------------------------------
    def encode(self, point_cloud: torch.Tensor, agent_pos: torch.Tensor, normalized: bool = False) -> torch.Tensor:
        """(B, T≥To, N, C) clouds and (B, T, Ds) states → (B, To · 128) global condition (first To frames)."""
        to = self.config.n_obs_steps
        pc = point_cloud[:, :to, :, :3]
        st = agent_pos[:, :to]
        if not normalized:
            pc = self.normalizer.normalize("point_cloud", pc)
            st = self.normalizer.normalize("agent_pos", st)
        b = pc.shape[0]
        feats = self.obs_encoder(pc.reshape(b * to, *pc.shape[2:]), st.reshape(b * to, -1))
        return feats.reshape(b, -1)

    # ---- training ---------------------------------------------------------------------------------------------
    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                     noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None) -> torch.Tensor:
        """MSE between the predicted and the true normalized action chunk (B, H, Da) at random noise levels. The
        noise and the timesteps are drawn from ``generator`` unless given (the training-step parity test gives the
        official run's)."""
        cond = self.encode(batch["point_cloud"], batch["agent_pos"])
        x0 = self.normalizer.normalize("action", batch["action"])
        if noise is None:
            noise = torch.randn(x0.shape, device=x0.device, generator=generator)
        if timesteps is None:
            timesteps = torch.randint(0, self.config.num_train_timesteps, (x0.shape[0],), device=x0.device,
                                      generator=generator)
        noise, t = noise.to(x0.device, x0.dtype), timesteps.to(x0.device)
        ac = self._ac.to(x0.device)[t][:, None, None]
        noisy = ac.sqrt() * x0 + (1 - ac).sqrt() * noise  # the scheduler's add_noise, in-graph
        pred = self.model(noisy, t, cond)
        return F.mse_loss(pred, x0)

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None) -> torch.Tensor:
        """The training loss (so DistributedDataParallel can wrap the policy)."""
        return self.compute_loss(batch, generator, noise, timesteps)

    # ---- sampling ---------------------------------------------------------------------------------------------
    @torch.inference_mode()
    def predict_action(
        self,
        obs: dict[str, torch.Tensor],
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Raw observations (B, To, N, C) / (B, To, Ds) → ``action`` (B, Ta, Da) and ``action_pred`` (B, H, Da)."""
        cfg = self.config
        pc, st = obs["point_cloud"], obs["agent_pos"]
        shape = (pc.shape[0], cfg.horizon, cfg.action_dim)
        dev, dtype = self.device, self.normalizer.params_dict["action"]["scale"].dtype
        x = noise.to(dev, dtype) if noise is not None else torch.randn(shape, device=dev, generator=generator)
        pc, st = pc.to(dev, dtype), st.to(dev, dtype)
        fast = self._fast_predict(pc, st, x)
        action_pred = fast(pc, st, x) if fast is not None else self._sample(pc, st, x, generator)
        start = cfg.n_obs_steps - 1
        return {"action": action_pred[:, start : start + cfg.n_action_steps], "action_pred": action_pred}

    def _sample(self, pc: torch.Tensor, st: torch.Tensor, x: torch.Tensor, generator) -> torch.Tensor:
        """The module-by-module sampling loop with the diffusers scheduler (any scheduler, any horizon)."""
        cond = self.encode(pc, st)
        b = cond.shape[0]
        sched = self.noise_scheduler
        sched.set_timesteps(self.config.num_inference_steps)
        steps = [int(t) for t in sched.timesteps]
        # The FiLM scale/bias of every block depends only on (step, condition): compute all steps in one batch.
        tt = torch.tensor(steps, device=cond.device).repeat_interleave(b)
        film_all = self.model.film_params(tt, cond.repeat(len(steps), 1))
        for k, t in enumerate(steps):
            film = [(s[k * b : (k + 1) * b], o[k * b : (k + 1) * b]) for s, o in film_all]
            x0 = self.model(x, 0, film=film)
            x = sched.step(x0, t, x, generator=generator).prev_sample
        return self.normalizer.unnormalize("action", x)

    def _fast_predict(self, pc: torch.Tensor, st: torch.Tensor, x: torch.Tensor):
        """The flat DDIM predictor for these shapes (built or traced once per weights), or None where it does not
        apply: another scheduler, a horizon over `sampler.MAX_HORIZON`, or the plain kernels switched off."""
        from dp3_toolkit.policy import model as model_module
        from dp3_toolkit.policy.sampler import MAX_HORIZON, FlatSampler

        cfg = self.config
        if not (self.fast_sampling and model_module.SHORT_SEQUENCE_KERNELS and cfg.scheduler == "ddim"
                and cfg.horizon <= MAX_HORIZON):
            return None
        version = tuple((id(p), p._version) for p in self.parameters())
        key = (tuple(pc.shape), tuple(st.shape), x.device, x.dtype)
        hit = self._fast.get(key)
        if hit is not None and hit[0] == version:
            return hit[1]
        sched = self.noise_scheduler
        sched.set_timesteps(cfg.num_inference_steps)
        try:
            sampler = FlatSampler(self.model, sched, [int(t) for t in sched.timesteps], cfg.horizon)
        except ValueError:  # a layer or scheduler it does not cover: the module path serves
            self.fast_sampling = False
            return None
        fn = _FlatPredict(self, sampler)
        if x.device.type == "cpu" and sum(p.numel() for p in self.model.parameters()) < 50_000_000:
            import warnings

            with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
                warnings.simplefilter("ignore")
                fn = torch.jit.trace(fn, (pc.clone(), st.clone(), x.clone()), check_trace=False)
        self._fast = {k: v for k, v in self._fast.items() if v[0] == version}
        self._fast[key] = (version, fn)
        return fn


class _FlatPredict(nn.Module):
    """Encoder → flat DDIM loop → unnormalized actions, as one callable (and one trace)."""

    def __init__(self, policy: DP3Policy, sampler) -> None:
        super().__init__()
        self.policy = policy
        self.sampler = sampler

    def forward(self, point_cloud: torch.Tensor, agent_pos: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        cond = self.policy.encode(point_cloud, agent_pos)
        return self.policy.normalizer.unnormalize("action", self.sampler(noise, cond))


OFFICIAL_EXTRA_KEYS = ("_dummy_variable", "mask_generator._dummy_variable")


def load_official_state_dict(policy: DP3Policy, state_dict: dict[str, torch.Tensor]) -> None:
    """Load a state dict saved by the official DP3/SimpleDP3 classes (strict, apart from two empty placeholders)."""
    sd = {k: v for k, v in state_dict.items() if k not in OFFICIAL_EXTRA_KEYS}
    # Official normalizers hold no RGB: shapes already match ours; load strictly.
    policy.load_state_dict(sd, strict=True)

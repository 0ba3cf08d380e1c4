"""The DP3 networks: the point-cloud + state encoder and the conditional 1-D temporal UNet with FiLM.

One `ConditionalUnet1D` serves both variants: DP3 (down_dims 512/1024/2048, two residual blocks per level and two
mid blocks) and Simple DP3 (128/256/384, one block each). Module names follow the official implementation's
state-dict layout, so official weights load without renaming. Behaviour matches the official code, including its
quirks: FiLM is ``scale · h + bias`` applied after the first conv block; the full-resolution skip of down level 0 is
never consumed; both up levels upsample, so the horizon must be a multiple of 4.

Speed: at DP3's horizons the deepest levels run on sequences of length 1 or 2, where a kernel-5 convolution with
padding 2 only ever multiplies its centre taps with data (the rest see zero padding). `Conv1dBlock` then uses just
those taps — the same numbers, with 5× (length 1) or 5/3× (length 2) less weight traffic and arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


#: Use only the live taps of convolutions on sequences shorter than the kernel (exact; see the module docstring).
#: `bench/policy_speed.py` turns it off to time the plain eager baseline.
SHORT_SEQUENCE_KERNELS = True


def set_short_sequence_kernels(enabled: bool) -> None:
    global SHORT_SEQUENCE_KERNELS
    SHORT_SEQUENCE_KERNELS = bool(enabled)


# ---- observation encoder -------------------------------------------------------------------------------------


class PointNetEncoder(nn.Module):
    """Shared per-point MLP 3→64→128→256 (LayerNorm, ReLU), max over points, Linear 256→out, LayerNorm."""

    def __init__(self, in_channels: int = 3, out_channels: int = 64) -> None:
        super().__init__()
        dims = [in_channels, 64, 128, 256]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(256, out_channels), nn.LayerNorm(out_channels))

    def forward(self, points: torch.Tensor) -> torch.Tensor:  # (B, N, C) -> (B, out)
        if not (SHORT_SEQUENCE_KERNELS and torch.is_grad_enabled() and self.final_projection[0].weight.requires_grad):
            return self.final_projection(self.mlp(points).amax(dim=1))
        return self.final_projection(self._max_over_winners(points))

    def _max_over_winners(self, points: torch.Tensor) -> torch.Tensor:
        """The max-pooled features, with autograd only through the points that win some channel.

        Gradients of a max reach only its arg-max, so re-running the MLP with autograd on each cloud's winning
        points (after a gradient-free pass over all of them to find the winners) gives the same values and the same
        parameter gradients as pooling over every point, for a fraction of the backward cost. Tied points (e.g.
        zero padding) are identical, so their summed gradients agree too.
        """
        b, _, c = points.shape
        with torch.no_grad():
            idx = self._winner_indices(points)  # (B, F): the winning point of every feature channel
            sorted_idx, order = idx.sort(dim=1)
            new = torch.ones_like(sorted_idx, dtype=torch.bool)
            new[:, 1:] = sorted_idx[:, 1:] != sorted_idx[:, :-1]
            rank = new.cumsum(1) - 1
            uniq = torch.zeros(b, int(rank.max()) + 1, dtype=idx.dtype, device=idx.device)
            uniq.scatter_(1, rank, sorted_idx)
            slot = torch.empty_like(idx).scatter_(1, order, rank)  # channel -> its winner's row in `uniq`
        winners = torch.gather(points, 1, uniq.unsqueeze(-1).expand(-1, -1, c))
        feats = self.mlp(winners)  # (B, U, F)
        return feats.gather(1, slot.unsqueeze(1)).squeeze(1)

    #: Rows (clouds × points) the gradient-free pass runs at a time, instead of the whole batch's activations at once
    #: (256 clouds × 512 points × 448 channels, 235 MB): less transient memory, and no page faults where freed memory
    #: is returned to the system (bench/RESULTS.md, "Policy speed": dp3-train, which keeps it, runs as fast as before).
    WINNER_ROWS = 4096

    def _winner_indices(self, points: torch.Tensor) -> torch.Tensor:
        """Each cloud's arg-max point per feature channel (no autograd), a block of clouds at a time, ReLU in
        place: the same values row for row as ``self.mlp(points)``, so the same winners."""
        b, n, _ = points.shape
        step = max(1, self.WINNER_ROWS // max(n, 1))
        out = torch.empty(b, self.final_projection[0].in_features, dtype=torch.long, device=points.device)
        for s in range(0, b, step):
            x = points[s:s + step]
            for layer in self.mlp:
                x = x.relu_() if isinstance(layer, nn.ReLU) else layer(x)
            out[s:s + step] = _first_argmax(x)
        return out


def _first_argmax(x: torch.Tensor) -> torch.Tensor:
    """``x.argmax(dim=1)`` of a (B, N, F) block: each column's first maximum over the N rows, exactly.

    PyTorch's arg-max over a middle axis runs ~10× slower than its plain max there (25 ms of a 270 ms training
    step). So the rows are cut into chunks of ~32: the chunks' maxima (a fast reduction) give the first chunk that
    holds the column's maximum, and only that chunk is searched for its first row equal to it. Without a chunk size
    that divides N, the plain arg-max.
    """
    b, n, f = x.shape
    k = min((d for d in range(8, 129) if n % d == 0), key=lambda d: abs(d - 32), default=0)
    if not k or n // k < 2:
        return x.max(dim=1).indices  # the first maximum, as argmax (documented), and faster than argmax
    c = n // k
    chunks = x.view(b, c, k, f)
    chunk_max = chunks.amax(dim=2)  # (B, C, F)
    top = chunk_max.amax(dim=1, keepdim=True)  # (B, 1, F)
    first = _first_true(chunk_max == top, c)  # the first chunk holding the maximum
    rows = chunks.gather(1, first.view(b, 1, 1, f).expand(b, 1, k, f)).view(b, k, f)
    return first * k + _first_true(rows == top, k)


def _first_true(mask: torch.Tensor, n: int) -> torch.Tensor:
    """The first True along dim 1 of a (B, n, F) mask, as a max-reduction of reversed row numbers (n − 1 where a
    column has none: only NaN features, whose loss is NaN anyway)."""
    rev = torch.arange(n, 0, -1, dtype=torch.int32, device=mask.device).view(1, n, 1)
    return (n - torch.where(mask, rev, 0).amax(dim=1).long()).clamp_(max=n - 1)


class ObsEncoder(nn.Module):
    """Per frame: [point feature (64) ‖ state feature (64)]."""

    def __init__(self, state_dim: int, point_channels: int = 3, out_channels: int = 64, state_hidden: int = 64):
        super().__init__()
        self.extractor = PointNetEncoder(point_channels, out_channels)
        self.state_mlp = nn.Sequential(nn.Linear(state_dim, state_hidden), nn.ReLU(),
                                       nn.Linear(state_hidden, state_hidden))
        self.output_dim = out_channels + state_hidden

    def forward(self, points: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.extractor(points), self.state_mlp(state)], dim=-1)


# ---- UNet building blocks ----------------------------------------------------------------------------------------


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000) / (half - 1)))
        arg = t.float()[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d (same padding) → GroupNorm → Mish. On sequences shorter than the kernel only live taps are used."""

    def __init__(self, cin: int, cout: int, kernel_size: int, n_groups: int = 8) -> None:
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, kernel_size, padding=kernel_size // 2),
                                   nn.GroupNorm(n_groups, cout), nn.Mish())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv, norm, act = self.block
        return act(norm(_conv_same(conv, x)))


def _taps(weight: torch.Tensor, start: int, stop: int, flat: bool = False) -> torch.Tensor:
    """weight[:, :, start:stop] as a contiguous tensor. Without autograd the copy is cached on the parameter and
    refreshed when the parameter changes (its version counter moves), so inference pays for it once."""
    if torch.is_grad_enabled() and weight.requires_grad:
        w = weight[:, :, start:stop]
        return w.flatten(1) if flat else w
    key = (start, stop, flat, weight._version, weight.device, weight.dtype)
    cache = getattr(weight, "_dp3_taps", None)
    if cache is None or cache[0] != key:
        w = weight.detach()[:, :, start:stop]
        w = (w.flatten(1) if flat else w).contiguous()
        cache = (key, w)
        weight._dp3_taps = cache
    return cache[1]


def _conv_same(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
    """A 'same'-padded stride-1 Conv1d as one matrix product over the live taps (exactly the convolution)."""
    if not SHORT_SEQUENCE_KERNELS:
        return conv(x)
    k = conv.kernel_size[0]
    pad = k // 2
    b, cin, length = x.shape
    lo, hi = max(0, pad - (length - 1)), min(k, pad + length)  # taps that ever meet data
    if hi - lo == 1:
        y = F.linear(x.transpose(1, 2), _taps(conv.weight, lo, hi, flat=True), conv.bias)
        return y.transpose(1, 2)
    q = pad - lo
    cols = F.pad(x, (q, q)).unfold(-1, hi - lo, 1)  # (B, Cin, L, taps)
    cols = cols.permute(0, 2, 1, 3).reshape(b, length, cin * (hi - lo))
    return F.linear(cols, _taps(conv.weight, lo, hi, flat=True), conv.bias).transpose(1, 2)


class Downsample1d(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] == 2 and SHORT_SEQUENCE_KERNELS:  # output length 1: only taps 1 and 2 see data
            return F.linear(x.flatten(1), _taps(self.conv.weight, 1, 3, flat=True), self.conv.bias)[..., None]
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] == 1 and SHORT_SEQUENCE_KERNELS:  # input length 1 -> outputs use taps 1 and 2 only
            w = _taps(self.conv.weight, 1, 3)  # (in, out, 2)
            y = (x[..., 0] @ w.flatten(1)).view(x.shape[0], w.shape[1], 2)
            return y + self.conv.bias[None, :, None]
        return self.conv(x)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, cin: int, cout: int, cond_dim: int, kernel_size: int = 5, n_groups: int = 8) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, kernel_size, n_groups),
                                     Conv1dBlock(cout, cout, kernel_size, n_groups)])
        self.out_channels = cout
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def film(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        e = self.cond_encoder(cond)
        return e[:, : self.out_channels, None], e[:, self.out_channels :, None]

    def forward(self, x: torch.Tensor, cond: torch.Tensor | tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        scale, bias = self.film(cond) if isinstance(cond, torch.Tensor) else cond
        h = self.blocks[0](x)
        h = scale * h + bias
        h = self.blocks[1](h)
        res = self.residual_conv
        if isinstance(res, nn.Conv1d) and x.shape[-1] == 1 and SHORT_SEQUENCE_KERNELS:
            return h + F.linear(x[..., 0], _taps(res.weight, 0, 1, flat=True), res.bias)[..., None]
        return h + res(x)


class ConditionalUnet1D(nn.Module):
    """(B, H, Da) noisy actions, (B,) timesteps, (B, G) global condition → (B, H, Da)."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 128,
        down_dims: Sequence[int] = (512, 1024, 2048),
        kernel_size: int = 5,
        n_groups: int = 8,
        blocks_per_level: int = 2,
    ) -> None:
        super().__init__()
        dims = [input_dim, *down_dims]
        e = diffusion_step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(SinusoidalPosEmb(e), nn.Linear(e, 4 * e), nn.Mish(),
                                                    nn.Linear(4 * e, e))
        cond_dim = e + global_cond_dim
        block = lambda a, b: ConditionalResidualBlock1D(a, b, cond_dim, kernel_size, n_groups)  # noqa: E731
        in_out = list(zip(dims[:-1], dims[1:]))
        self.down_modules = nn.ModuleList()
        for i, (a, b) in enumerate(in_out):
            last = i == len(in_out) - 1
            level = [block(a, b)] + [block(b, b) for _ in range(blocks_per_level - 1)]
            self.down_modules.append(nn.ModuleList([*level, nn.Identity() if last else Downsample1d(b)]))
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid) for _ in range(blocks_per_level)])
        self.up_modules = nn.ModuleList()
        for a, b in reversed(in_out[1:]):
            level = [block(2 * b, a)] + [block(a, a) for _ in range(blocks_per_level - 1)]
            self.up_modules.append(nn.ModuleList([*level, Upsample1d(a)]))
        self.final_conv = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                        nn.Conv1d(down_dims[0], input_dim, 1))
        self.blocks_per_level = blocks_per_level

    def resblocks(self) -> list[ConditionalResidualBlock1D]:
        """Every residual block in the order `forward` visits them."""
        out = []
        for level in self.down_modules:
            out += list(level[:-1])
        out += list(self.mid_modules)
        for level in self.up_modules:
            out += list(level[:-1])
        return out

    def condition(self, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        t = self.diffusion_step_encoder(timestep)
        return torch.cat([t, global_cond], dim=-1)

    def film_params(self, timestep: torch.Tensor, global_cond: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """FiLM (scale, bias) of every residual block; constant over a sampling step, so it can be computed once."""
        cond = self.condition(timestep, global_cond)
        return [b.film(cond) for b in self.resblocks()]

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | int,
        global_cond: torch.Tensor | None = None,
        film: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> torch.Tensor:
        x = sample.transpose(1, 2)
        if film is None:
            if not torch.is_tensor(timestep) or timestep.ndim == 0:
                timestep = torch.full((x.shape[0],), int(timestep), device=x.device, dtype=torch.long)
            film = self.film_params(timestep.expand(x.shape[0]), global_cond)
        it = iter(film)
        skips = []
        for level in self.down_modules:
            for res in level[:-1]:
                x = res(x, next(it))
            skips.append(x)
            x = level[-1](x)
        for res in self.mid_modules:
            x = res(x, next(it))
        for level in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            for res in level[:-1]:
                x = res(x, next(it))
            x = level[-1](x)
        x = self.final_conv[1](self.final_conv[0](x))
        return x.transpose(1, 2)

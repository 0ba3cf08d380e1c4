"""`FlatSampler`: DDIM sampling at short horizons as a few dense matrix products per denoising step.

At DP3's horizons every UNet convolution acts on a sequence of 1, 2 or 4 frames, so each convolution, down/up
sampling and 1×1 residual is a linear map of the flattened (channel × frame) vector, i.e. one dense matrix whose
entries are the layer's weights, placed where the layer multiplies them with data (taps that only ever meet the
zero padding drop out). A block's first convolution and its 1×1 residual read the same input and become one
product; each upsampling is multiplied into the maps that read it (in float64, rounded once). GroupNorm over ``C/G`` channels × ``L`` frames is a group norm
of the flat vector; FiLM's Mish → Linear on ``[step embedding ‖ global condition]`` splits into a part that depends
only on the denoising step (cached per weights and step list) and one matrix-vector product per inference.
DDIM with sample prediction and ``eta = 0`` is, at each step, affine in (clip(x0), x0, x_t); its three coefficients
are read off the diffusers scheduler itself and checked against its ``step``.

The result equals the module-by-module path up to float rounding order (~1e-6); the saving is the ~10 small tensor
operations per residual block and the scheduler's per-step Python, which dominate small models at batch 1.
`DP3Policy.predict_action` uses it for DDIM when the horizon is at most `MAX_HORIZON`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from dp3_toolkit.policy.model import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock

#: Longest horizon served: dense matrices grow with L², the live taps of a kernel-5 convolution with 5·L.
MAX_HORIZON = 8

Linear = tuple[torch.Tensor, torch.Tensor]  # (weight (out, in), bias (out,)) of flat vectors


def _conv_matrix(conv: nn.Conv1d | nn.ConvTranspose1d, length: int) -> tuple[torch.Tensor, int]:
    """(C_out, L_out, C_in, L_in) entries of a convolution on `length` frames (channel-major), and L_out.

    Each entry is one weight or zero, placed where the convolution multiplies that weight with that input frame.
    """
    (k,), (s,), (p,), (d,) = conv.kernel_size, conv.stride, conv.padding, conv.dilation
    if conv.groups != 1:
        raise ValueError("grouped convolutions are not supported")
    w = conv.weight.detach()
    transposed = isinstance(conv, nn.ConvTranspose1d)
    if transposed:
        out_len = (length - 1) * s - 2 * p + d * (k - 1) + conv.output_padding[0] + 1
        w = w.transpose(0, 1)  # (in, out, k) -> (out, in, k)
    else:
        out_len = (length + 2 * p - d * (k - 1) - 1) // s + 1
    m = w.new_zeros(conv.out_channels, out_len, conv.in_channels, length)
    for tap in range(k):
        for i in range(out_len if not transposed else length):
            j = i * s - p + tap * d  # conv: output i reads input j; transposed: input i writes output j
            if transposed and 0 <= j < out_len:
                m[:, j, :, i] = w[:, :, tap]
            elif not transposed and 0 <= j < length:
                m[:, i, :, j] = w[:, :, tap]
    return m, out_len


def _conv(conv: nn.Conv1d | nn.ConvTranspose1d, length: int, time_major_input: bool = False,
          time_major_output: bool = False) -> tuple[Linear, int]:
    """A convolution on sequences of `length` frames as (matrix, flat bias) of flat vectors, and its output length.

    Flat vectors are channel-major (index c·L + l) unless marked time-major (l·C + c, the sample's own layout).
    """
    m, out_len = _conv_matrix(conv, length)
    if time_major_input:
        m = m.permute(0, 1, 3, 2)
    bias = conv.bias.detach() if conv.bias is not None else m.new_zeros(conv.out_channels)
    if time_major_output:
        m, bias = m.permute(1, 0, 2, 3), bias.repeat(out_len)
    else:
        bias = bias.repeat_interleave(out_len)
    return (m.reshape(m.shape[0] * m.shape[1], -1).contiguous(), bias.contiguous()), out_len


class _Norm(nn.Module):
    def __init__(self, block: Conv1dBlock, length: int) -> None:
        super().__init__()
        _, norm, _ = block.block
        self.groups, self.eps = norm.num_groups, norm.eps
        self.weight = norm.weight.detach().repeat_interleave(length).contiguous()
        self.bias = norm.bias.detach().repeat_interleave(length).contiguous()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:  # GroupNorm → Mish on (B, C·L)
        return F.mish(F.group_norm(x, self.groups, self.weight, self.bias, self.eps))


def _compose(lin: Linear, pre: Linear | None, n: int | None = None) -> Linear:
    """`lin` applied to ``[pre(x) ‖ rest]`` as one map of ``[x ‖ rest]`` (``pre`` feeds its first n inputs)."""
    if pre is None:
        return lin
    (m, b), (p, q) = lin, pre
    n = m.shape[1] if n is None else n
    head = m[:, :n].double()
    w = torch.cat([head @ p.double(), m[:, n:].double()], dim=1)
    return w.to(m.dtype).contiguous(), (b.double() + head @ q.double()).to(m.dtype)


def _stack(a: Linear, b: Linear) -> Linear:
    """Two maps of the same input as one (outputs concatenated)."""
    return torch.cat([a[0], b[0]]).contiguous(), torch.cat([a[1], b[1]])


class _Block:
    """One conditional residual block on flat vectors, with its FiLM slice [scale (C·L) ‖ bias (C·L)].

    ``pre`` is a linear map (an upsampling) folded into the block's input maps: the block then reads
    ``[x ‖ skip]`` where the module reads ``[pre(x) ‖ skip]``.
    """

    def __init__(self, res: ConditionalResidualBlock1D, length: int, time_major_input: bool = False,
                 pre: Linear | None = None) -> None:
        tm = time_major_input
        n = None if pre is None else pre[0].shape[0]
        conv0 = _compose(_conv(res.blocks[0].block[0], length, tm)[0], pre, n)
        self.norm0 = _Norm(res.blocks[0], length)
        self.conv1, _ = _conv(res.blocks[1].block[0], length)
        self.norm1 = _Norm(res.blocks[1], length)
        self.width = res.out_channels * length
        rc = res.residual_conv
        if isinstance(rc, nn.Conv1d):  # conv0 and the 1x1 residual read the same input: one product
            self.input = _stack(conv0, _compose(_conv(rc, length, tm)[0], pre, n))
            self.identity = False
        elif (time_major_input and length > 1) or pre is not None:
            raise ValueError("an identity residual needs the block's input as the module sees it")
        else:
            self.input, self.identity = conv0, True

    def __call__(self, x: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        y = F.linear(x, *self.input)
        if self.identity:
            h, r = y, x
        else:
            h, r = y.split(self.width, dim=1)
        h = torch.addcmul(bias, scale, self.norm0(h))
        h = self.norm1(F.linear(h, *self.conv1))
        return h + r


class FlatUnet:
    """`ConditionalUnet1D` at a fixed horizon: (B, H·Da) sample, flat FiLM → (B, H·Da) x0 (time-major rows)."""

    def __init__(self, unet: ConditionalUnet1D, horizon: int) -> None:
        length, first = horizon, True
        self.blocks: list[_Block] = []
        self.down: list[tuple[list[_Block], Linear | None]] = []
        for level in unet.down_modules:
            blocks = []
            for res in level[:-1]:
                blocks.append(_Block(res, length, time_major_input=first))
                first = False
            sample = None
            if not isinstance(level[-1], nn.Identity):
                sample, length = _conv(level[-1].conv, length)
            self.down.append((blocks, sample))
            self.blocks += blocks
        self.mid = [_Block(res, length) for res in unet.mid_modules]
        self.blocks += self.mid
        self.up: list[list[_Block]] = []  # each level reads [x ‖ skip]; its upsampling is folded into the next map
        pending: Linear | None = None
        for level in unet.up_modules:
            blocks = [_Block(res, length, pre=pending if i == 0 else None) for i, res in enumerate(level[:-1])]
            pending, length = _conv(level[-1].conv, length)
            self.up.append(blocks)
            self.blocks += blocks
        if length != horizon:
            raise ValueError(f"the UNet maps horizon {horizon} to {length}")
        head, out = unet.final_conv
        self.head = _compose(_conv(head.block[0], length)[0], pending)
        self.head_norm = _Norm(head, length)
        self.out: Linear = _conv(out, length, time_major_output=True)[0]

    def __call__(self, x: torch.Tensor, film: Sequence[torch.Tensor]) -> torch.Tensor:
        """`film` holds scale, bias, scale, bias, ... of the blocks in order."""
        it = iter(film)
        skips = []
        for blocks, sample in self.down:
            for blk in blocks:
                x = blk(x, next(it), next(it))
            skips.append(x)
            if sample is not None:
                x = F.linear(x, *sample)
        for blk in self.mid:
            x = blk(x, next(it), next(it))
        for blocks in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            for blk in blocks:
                x = blk(x, next(it), next(it))
        x = self.head_norm(F.linear(x, *self.head))
        return F.linear(x, *self.out)


class FlatFilm:
    """FiLM (scale, bias) of every block for every step: cached step part + one product with the condition."""

    def __init__(self, unet: ConditionalUnet1D, flat: FlatUnet, timesteps: Sequence[int]) -> None:
        rows_t, rows_g, biases = [], [], []
        e = unet.diffusion_step_encoder[1].in_features
        for res, blk in zip(unet.resblocks(), flat.blocks):
            lin = res.cond_encoder[1]
            c, length = res.out_channels, blk.width // res.out_channels
            idx = torch.arange(2 * c, device=lin.weight.device).view(2, c).repeat_interleave(length, dim=1).flatten()
            rows_t.append(lin.weight.detach()[idx, :e])
            rows_g.append(lin.weight.detach()[idx, e:])
            biases.append(lin.bias.detach()[idx])
        w_t, self.w_g, b = torch.cat(rows_t), torch.cat(rows_g).contiguous(), torch.cat(biases)
        t = torch.tensor(list(timesteps), device=w_t.device)
        self.step_part = F.linear(F.mish(unet.diffusion_step_encoder(t)), w_t, b)  # (K, F)
        self.sizes = [w for blk in flat.blocks for w in (blk.width, blk.width)]

    def __call__(self, global_cond: torch.Tensor) -> list[Sequence[torch.Tensor]]:
        """Per step: [scale, bias] of every block in order, each (B, C·L)."""
        film = self.step_part[:, None, :] + F.linear(F.mish(global_cond), self.w_g)[None]  # (K, B, F)
        return [f.split(self.sizes, dim=1) for f in film.unbind(0)]


def ddim_coefficients(scheduler, timesteps: Sequence[int]) -> list[tuple[float, float, float]]:
    """Per step (a, c, b) with ``x_prev = a · clip(x0) + c · x0 + b · x_t``, read off ``scheduler.step``.

    Raises ValueError when the scheduler's step is not of that form (checked on random inputs).
    """
    coeffs = []
    gen = torch.Generator().manual_seed(0)
    for t in timesteps:
        def step(x0: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            return scheduler.step(x0, t, x).prev_sample.double()

        one = torch.ones(1, 1)
        p1, p2 = step(one, 0 * one), step(2 * one, 0 * one)
        a, c = float(2 * p1 - p2), float(p2 - p1)
        b = float(step(0 * one, one))
        x0, x = torch.randn(4, 8, generator=gen) * 1.5, torch.randn(4, 8, generator=gen)
        want = step(x0, x)
        got = a * x0.double().clamp(-1, 1) + c * x0.double() + b * x.double()
        if not torch.allclose(got, want, atol=1e-5, rtol=1e-5):
            raise ValueError(f"the scheduler's step at t={t} is not affine in (clip(x0), x0, x_t)")
        coeffs.append((a, c, b))
    return coeffs


class FlatSampler:
    """The whole DDIM loop of a UNet at one horizon and step list; rebuild it when the weights change."""

    def __init__(self, unet: ConditionalUnet1D, scheduler, timesteps: Sequence[int], horizon: int) -> None:
        with torch.no_grad():
            self.unet = FlatUnet(unet, horizon)
            self.film = FlatFilm(unet, self.unet, timesteps)
        self.coefficients = ddim_coefficients(scheduler, timesteps)

    @torch.no_grad()
    def __call__(self, x: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """(B, H, Da) initial noise, (B, G) condition → (B, H, Da) denoised sample (normalized actions)."""
        shape = x.shape
        x = x.reshape(shape[0], -1)
        for film, (a, c, b) in zip(self.film(global_cond), self.coefficients):
            x0 = self.unet(x, film)
            x = torch.add(x0.clamp(-1, 1).mul_(a).add_(x0, alpha=c), x, alpha=b)
        return x.view(shape)

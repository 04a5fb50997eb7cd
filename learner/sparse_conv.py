"""A convolution of a mostly-empty grid, computed at its occupied cells only.

A body grid is nearly all zeros: a paper-bipedal body occupies about 6 of the 12 x 12 grid's 144 cells (3 to
8), so a dense first convolution spends about 95% of its multiplies on zeros. `occupied_conv2d(x, weight,
bias, padding)` is `torch.nn.functional.conv2d(x, weight, bias, padding=padding)` (stride 1, within float
rounding: the sums run in another order) computed the other way round: each occupied cell's C values times
the whole kernel (one matmul for all the batch's occupied cells), added into the output cells the kernel
reaches from there. Its cost grows with the occupied cells, not the grid's area.

What it costs is memory traffic, not multiplies (a 4 x 4 kernel spreads 6 cells over most of the 11 x 11
output): the result is written once, into a buffer that starts as the bias, channels last (the layout the
additions need), and returned as an N x C x H x W view of it, not copied; the backward (hand-written: the
weight's and bias's gradients; the input is data) reads the output's gradient once into the same layout.
`benchmarks/learner_speed.py --variants autograd-conv occupied` measures it against the same computation as
differentiable torch ops.
"""

from __future__ import annotations

from typing import Callable

import torch


def occupied_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, padding: int,
                    cells: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
    """conv2d(x, weight, bias, stride 1, `padding`) of x (B x C x H x W) from its non-zero cells.

    `cells`: an elementwise map that keeps zero at zero (a normaliser without shift), applied to the
    occupied cells' values (K x C, channels last) before the convolution: conv2d of the mapped grid, with
    the map run on the few occupied cells instead of the whole grid (bit for bit the same values).
    The result is a channels-last view (strides, not a copy); gradients flow to weight and bias."""
    if bias is None:
        bias = weight.new_zeros(weight.shape[0])
    return _OccupiedConv.apply(x, weight, bias, padding, cells)


def _scatter_plan(x: torch.Tensor, kh: int, kw: int, padding: int, oh: int, ow: int
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The occupied cells (batch, row, col indices, K each) and, per cell and kernel tap (K x kh*kw), the
    output row (b, y, x flattened) it lands on, or B*oh*ow (a spare row) where it falls outside."""
    bi, ri, ci = (x != 0).any(1).nonzero(as_tuple=True)
    taps = torch.arange(kh * kw, device=x.device)
    y = ri[:, None] + padding - taps // kw
    col = ci[:, None] + padding - taps % kw
    inside = (y >= 0) & (y < oh) & (col >= 0) & (col < ow)
    target = torch.where(inside, (bi[:, None] * oh + y) * ow + col, x.shape[0] * oh * ow)
    return bi, torch.stack([ri, ci]), target


class _OccupiedConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, padding, cells):
        b, c, h, w = x.shape
        out_ch, _, kh, kw = weight.shape
        oh, ow = h + 2 * padding - kh + 1, w + 2 * padding - kw + 1
        bi, (ri, ci), target = _scatter_plan(x, kh, kw, padding, oh, ow)
        values = x[bi, :, ri, ci]
        if cells is not None:
            values = cells(values)
        z = values @ weight.permute(1, 2, 3, 0).reshape(c, kh * kw * out_ch)
        n = b * oh * ow
        out = bias.expand(n + 1, out_ch).contiguous().index_add_(0, target.flatten(), z.view(-1, out_ch))
        ctx.save_for_backward(values, target)
        ctx.shape = (b, oh, ow, out_ch, kh, kw)
        return out[:n].view(b, oh, ow, out_ch).permute(0, 3, 1, 2)

    @staticmethod
    def backward(ctx, grad):
        values, target = ctx.saved_tensors
        b, oh, ow, out_ch, kh, kw = ctx.shape
        n = b * oh * ow
        g = grad.new_empty(n + 1, out_ch)
        g[:n].view(b, oh, ow, out_ch).copy_(grad.permute(0, 2, 3, 1))
        g[n] = 0
        grad_bias = g[:n].sum(0) if ctx.needs_input_grad[2] else None
        grad_weight = None
        if ctx.needs_input_grad[1]:
            gz = g.index_select(0, target.flatten()).view(len(values), kh * kw * out_ch)
            grad_weight = (values.T @ gz).view(-1, kh, kw, out_ch).permute(3, 0, 1, 2)
        return None, grad_weight, grad_bias, None, None

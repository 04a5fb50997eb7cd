"""A convolution of a mostly-empty grid, computed at its occupied cells only.

A body grid is nearly all zeros: a paper-bipedal body occupies about 6 of the 12 x 12 grid's 144 cells (3 to
8), so a dense first convolution spends about 95% of its multiplies on zeros. `occupied_conv2d(x, weight,
bias, padding)` is `torch.nn.functional.conv2d(x, weight, bias, padding=padding)` (stride 1, within float
rounding: the sums run in another order) computed the other way round: each occupied cell's C values times
the whole kernel (one matmul for all the batch's occupied cells), scattered into the output cells the kernel
reaches from there. Its cost grows with the occupied cells, not the grid's area; the gradients (to the
weight and bias; the input is data) come from autograd through the matmul and the scatter.
"""

from __future__ import annotations

from typing import Callable

import torch


def occupied_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, padding: int,
                    cells: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
    """conv2d(x, weight, bias, stride 1, `padding`) of x (B x C x H x W) from its non-zero cells.

    `cells`: an elementwise map that keeps zero at zero (a normaliser without shift), applied to the
    occupied cells' values (K x C, channels last) before the convolution: conv2d of the mapped grid, with
    the map run on the few occupied cells instead of the whole grid (bit for bit the same values)."""
    b, c, h, w = x.shape
    out_ch, _, kh, kw = weight.shape
    oh, ow = h + 2 * padding - kh + 1, w + 2 * padding - kw + 1
    bi, ri, ci = (x != 0).any(1).nonzero(as_tuple=True)
    values = x[bi, :, ri, ci]
    z = (values if cells is None else cells(values)) @ weight.permute(1, 2, 3, 0).reshape(c, kh * kw * out_ch)
    taps = torch.arange(kh * kw, device=x.device)
    y = ri[:, None] + padding - taps // kw                  # the output row each (cell, tap) lands on
    col = ci[:, None] + padding - taps % kw
    inside = (y >= 0) & (y < oh) & (col >= 0) & (col < ow)
    cells = b * oh * ow
    target = torch.where(inside, (bi[:, None] * oh + y) * ow + col, cells)  # outside the output: a spare row
    out = x.new_zeros(cells + 1, out_ch).index_add_(0, target.flatten(), z.view(-1, out_ch))
    # NCHW, as conv2d's: a ConvLSTM's gate ops ran 2x slower on slices of a channels-last result
    out = out[:cells].view(b, oh, ow, out_ch).permute(0, 3, 1, 2).contiguous()
    return out if bias is None else out + bias[:, None, None]

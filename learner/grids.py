"""The torch side of `bodies.grid` and `bodies.grid_sparse`: the compact grid form on the learner's device, and motor-space reads.

    dense = densify(sparse, device="cuda")       # a SparseGrids of numpy arrays (a fragment's) or of tensors
    sparse = to_sparse(dense)                     # the same form as tensors, on dense's device
    mean = gather_motors(mean_grid, motor_cells)  # (..., Q, H', W') and (..., M, 3) -> (..., M)
    value = motor_value(value_grid, motor_cells, motor_mask)   # mean over each body's motors -> (...)

The compact form is `bodies.grid_sparse.SparseGrids` (index, values, count, shape), so numpy (sampler side) and
torch (learner side) interoperate: `to_sparse` here gives the same arrays as the numpy one, and `densify`
restores the dense grids bit for bit (+0.0 entries are the ones left out; -0.0 and NaN travel). Both work on
whole batches (any leading dims) with a fixed number of device operations, no Python loop over grids.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from jsonwalker.bodies.grid_sparse import SparseGrids, index_dtype

_INT_VIEW = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}


def to_sparse(grids: torch.Tensor, grid_ndim: int = 3, width: int | None = None) -> SparseGrids:
    """The compact form of `grids` (..., *shape; the last `grid_ndim` dims are one grid), as tensors on its
    device: per grid the flat positions (int16, or int32 for grids of 32768 entries or more) and values of
    the entries whose bits are not all zero, padded to `width` (default: the batch's largest count)."""
    if grids.dim() < grid_ndim:
        raise ValueError(f"grids of shape {tuple(grids.shape)} have fewer than grid_ndim={grid_ndim} dims")
    batch, shape = tuple(grids.shape[:grids.dim() - grid_ndim]), tuple(grids.shape[grids.dim() - grid_ndim:])
    n = math.prod(shape)
    flat = grids.contiguous().reshape(-1, n)
    nonzero = flat.view(_INT_VIEW[flat.element_size()]) != 0
    count = nonzero.sum(1)
    k = int(count.max()) if count.numel() else 0
    if width is not None:
        if k > width:
            raise ValueError(f"a grid has {k} non-zero entries, more than width={width}")
        k = width
    rows, cols = nonzero.nonzero(as_tuple=True)  # row-major: each grid's entries in ascending position
    starts = torch.cumsum(count, 0) - count
    slot = torch.arange(rows.numel(), device=grids.device) - torch.repeat_interleave(starts, count)
    itype = torch.int16 if index_dtype(n) is np.int16 else torch.int32
    index = torch.zeros(flat.shape[0], k, dtype=itype, device=grids.device)
    values = torch.zeros(flat.shape[0], k, dtype=grids.dtype, device=grids.device)
    index[rows, slot] = cols.to(itype)
    values[rows, slot] = flat[rows, cols]
    return SparseGrids(index.reshape(*batch, k), values.reshape(*batch, k), count.to(torch.int32).reshape(batch),
                       shape)


def _tensor(x: Any, device: torch.device | str | None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device) if device is not None else x
    return torch.as_tensor(np.ascontiguousarray(x), device=device)


def densify(sparse: SparseGrids, device: torch.device | str | None = None) -> torch.Tensor:
    """Dense grids (..., *shape) on `device` (default: where the arrays are; numpy arrays go to the CPU)
    from a SparseGrids of numpy arrays or tensors, by one scatter (padding lands in a spare column)."""
    index, values, count = (_tensor(a, device) for a in (sparse.index, sparse.values, sparse.count))
    n = math.prod(sparse.shape)
    k = index.shape[-1]
    idx = index.reshape(count.numel(), k).long()
    valid = torch.arange(k, device=idx.device) < count.reshape(-1, 1)
    idx = torch.where(valid, idx, torch.full_like(idx, n))
    out = torch.zeros(idx.shape[0], n + 1, dtype=values.dtype, device=values.device)
    out.scatter_(1, idx, values.reshape(count.numel(), k))
    return out[:, :n].reshape(*count.shape, *sparse.shape)


def motor_index(cells: torch.Tensor, motor_shape: tuple[int, int, int]) -> torch.Tensor:
    """Flat positions in a (Q, H', W') motor grid of `cells` (..., M, 3) of (depth, row, col)."""
    _, h, w = motor_shape
    cells = cells.long()
    return (cells[..., 0] * h + cells[..., 1]) * w + cells[..., 2]


def gather_motors(grid: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Motor i's entry of each motor grid: grid (..., Q, H', W'), cells (..., M, 3) -> (..., M)."""
    return torch.gather(grid.flatten(-3), -1, motor_index(cells, tuple(grid.shape[-3:])))


def motor_value(grid: torch.Tensor, cells: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """The value estimate: the mean of the value grid (..., Q, H', W') at the motors' cells where `mask`
    (..., M) is set (all M when None) -> (...)."""
    return masked_mean(gather_motors(grid, cells), mask)


def masked_mean(v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """The mean of v (..., M) over the entries where `mask` (..., M) is set (all M when None) -> (...)."""
    if mask is None:
        return v.mean(-1)
    m = mask.to(v.dtype)
    return (v * m).sum(-1) / m.sum(-1).clamp(min=1.0)

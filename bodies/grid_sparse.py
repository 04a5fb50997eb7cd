"""The compact transport form of body grids: only the non-zero entries, padded to a fixed width.

A dense grid is 46 KB, of which a few dozen cells are non-zero. `to_sparse(grids)` keeps, per grid, the flat
positions (int16 while C*H*W < 32768) and values of the non-zero entries, padded to a common width, with a
count; `densify` restores the dense array bit for bit. "Zero" means all bits zero (+0.0): such entries are not
stored, while -0.0 and NaN are, so the round trip is exact for any input.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np


class SparseGrids(NamedTuple):
    """A batch of grids without their zeros. Leading dims (...) are the batch's; K is the padded width.

    index   (..., K) int16 (int32 for grids of 32768 entries or more): flat positions in one grid
    values  (..., K) the grid's dtype: the entries there (index and value are 0 beyond `count`)
    count   (...)    int32: how many entries each grid stores
    shape   the shape of one grid, e.g. (20, 24, 24)

    `to_sparse` gives the canonical form: distinct positions, ascending, no +0.0 values. `densify` also
    takes the form `bodies.grid_batch.GridBatch` writes, which keeps a fixed entry per sensor write and
    occupancy point: a position may appear more than once (always with the same value) and values may be
    zero. Both densify to the same grid.
    """

    index: Any
    values: Any
    count: Any
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return int(self.index.nbytes + self.values.nbytes + self.count.nbytes)


def index_dtype(n: int) -> type:
    return np.int16 if n <= np.iinfo(np.int16).max else np.int32


def _bits(x: np.ndarray) -> np.ndarray:
    return x.view(np.dtype(f"u{x.dtype.itemsize}"))


def to_sparse(grids: np.ndarray, grid_ndim: int = 3, width: int | None = None) -> SparseGrids:
    """The compact form of `grids` (..., *shape), where the last `grid_ndim` dims are one grid.

    Entries whose bits are all zero (+0.0) are dropped; everything else (-0.0, NaN) is kept, so `densify`
    gives back the same bits. `width` pads every grid's entries to that many (a ValueError if one has more);
    None uses the batch's largest count.
    """
    grids = np.ascontiguousarray(grids)
    if grids.ndim < grid_ndim:
        raise ValueError(f"grids of shape {grids.shape} have fewer than grid_ndim={grid_ndim} dims")
    batch, shape = grids.shape[:grids.ndim - grid_ndim], grids.shape[grids.ndim - grid_ndim:]
    n = math.prod(shape)
    flat = grids.reshape(-1, n)
    rows, cols = np.nonzero(_bits(flat))
    count = np.bincount(rows, minlength=flat.shape[0]).astype(np.int32)
    k = int(count.max(initial=0))
    if width is not None:
        if k > width:
            raise ValueError(f"a grid has {k} non-zero entries, more than width={width}")
        k = width
    starts = np.cumsum(count) - count
    slot = np.arange(rows.size) - np.repeat(starts, count)
    index = np.zeros((flat.shape[0], k), index_dtype(n))
    values = np.zeros((flat.shape[0], k), grids.dtype)
    index[rows, slot] = cols
    values[rows, slot] = flat[rows, cols]
    return SparseGrids(index.reshape(*batch, k), values.reshape(*batch, k), count.reshape(batch), tuple(shape))


def densify(sparse: SparseGrids) -> np.ndarray:
    """The dense grids (..., *shape) of a `to_sparse` result, bit for bit."""
    index, values, count = np.asarray(sparse.index), np.asarray(sparse.values), np.asarray(sparse.count)
    n = math.prod(sparse.shape)
    k = index.shape[-1]
    index, values = index.reshape(count.size, k), values.reshape(count.size, k)
    out = np.zeros((count.size, n + 1), values.dtype)  # column n takes the padding
    idx = np.where(np.arange(k) < count.reshape(-1, 1), index, n)
    np.put_along_axis(out, idx.astype(np.intp), values, axis=1)
    return out[:, :n].reshape(*count.shape, *sparse.shape)

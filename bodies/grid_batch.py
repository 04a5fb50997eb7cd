"""Encode the body grids of many environments at once, straight into the compact form.

    batch = GridBatch(spec, n_envs=16, obs_size=24, width=entries_bound(bodies), max_motors=4)
    batch.set(i, env.grid_layout)                    # when env i's body changes (at reset)
    batch.rotations[i, :k] = env.grid_rotations()    # every step, for every env: k = 2 * len(angle_parts)
    sparse, motor_cells = batch.encode(flat_obs)     # SparseGrids (n_envs, width) and (n_envs, M, 3)

What it is for: a sampler steps N environments and then needs N grids. One grid costs a fixed ~20 numpy
calls whatever the body (`BodyGrid.encode_rotations`), each far dearer than the arithmetic it does; here
the same calls run once for the whole batch, so the per-grid cost falls with N (`benchmarks/grid_speed.py`).
And the result comes out compact, as fragments ship it (`bodies.grid_sparse.SparseGrids`), so the 46 KB
dense grids are never written, zeroed or scanned for non-zeros; densify them where a model needs them
(`learner.grids.densify` on the policy's device, `bodies.grid_sparse.densify` in numpy).

How: the slots' static maps (`BodyGrid`: the coefficients that make each cell coordinate from the
rotations, the coordinates that make each entry's flat position, the flat-observation entry each write
reads) are concatenated, with each slot's offsets, into one set of index arrays, rebuilt when a slot
changes body. Every slot has exactly `width` entries: one per feature write and per occupancy point of its
body, then padding. A step is the single-grid arithmetic (`rotation_coordinates`, `positions`,
`entry_values`) over all the entries at once, and the entries are the compact form: a grid's entries come
in its body's write order, a position appears once per writer (all with the same value), and feature
values may be 0 (the canonical form, `to_sparse`, lists each non-zero position once, ascending; both
densify to the same grid). The values are those of `BodyGrid.encode_rotations` bit for bit: the same
coordinates, the same groups, summed in the same order.
"""

from __future__ import annotations

import numpy as np

from bodies.grid import _REACH, GridSpec
from bodies.grid_layout import BodyGrid, entry_values, positions, rotation_coordinates
from bodies.grid_sparse import SparseGrids, index_dtype


class GridBatch:
    """`n_envs` slots, each encoding one body's grid per `encode`; slots are (re)assigned with `set`.

    `obs_size` is the width of the flat observations passed to `encode` (padded, as the sampler's envs give
    them); `width` the fixed number of entries per compact grid (at least the largest `BodyGrid.max_entries`
    of the bodies; `set` refuses a body that could need more); `max_motors` the motor slots per grid.
    `rotations` is the (n_envs, A) matrix the caller fills before `encode`: slot i's first
    `2 * len(layout.angle_parts)` entries from `BodyGrid.read_rotations` (A grows when a bigger body comes;
    the last column is a constant 1).
    """

    def __init__(self, spec: GridSpec, n_envs: int, obs_size: int, width: int, max_motors: int):
        self.spec, self.n, self.obs_size, self.width = spec, int(n_envs), int(obs_size), int(width)
        self.max_motors = int(max_motors)
        self.layouts: list[BodyGrid | None] = [None] * self.n
        self.rotations = np.ones((self.n, 1))  # grows with the bodies; the last column stays 1
        self._dirty = True

    def set(self, i: int, layout: BodyGrid) -> None:
        """Slot i encodes `layout`'s body from the next `encode` on."""
        if layout.spec != self.spec:
            raise ValueError(f"body '{layout.body.name}' is laid out on {layout.spec}, the batch on {self.spec}")
        if layout.max_entries > self.width:
            raise ValueError(f"body '{layout.body.name}' can fill {layout.max_entries} grid entries, more than "
                             f"the batch's width {self.width}")
        if layout.n_motors > self.max_motors:
            raise ValueError(f"body '{layout.body.name}' has {layout.n_motors} motors, the batch {self.max_motors}")
        if layout.rot_size > self.rotations.shape[1]:
            grown = np.zeros((self.n, layout.rot_size))
            grown[:, : self.rotations.shape[1] - 1] = self.rotations[:, :-1]
            grown[:, -1] = 1.0
            self.rotations = grown
            self._dirty = True
        if layout is not self.layouts[i]:
            self.layouts[i] = layout
            self._dirty = True

    def _build(self) -> None:
        """Concatenate the slots' maps, each shifted by its slot's offsets. Every slot gets exactly `width`
        entries: its body's writes and occupancy points, then padding entries, which read a coordinate
        that is always 0 and group at one spare position past the last grid (so the compact arrays are
        the entries themselves, reshaped)."""
        missing = [i for i, x in enumerate(self.layouts) if x is None]
        if missing:
            raise RuntimeError(f"grid batch slots {missing} have no body")
        size, k, a, d = self.spec.size, self.width, self.rotations.shape[1], self.spec.depths
        terms = max(g.rot_index.shape[0] for g in self.layouts)
        zero_row = sum(g.coord_index.shape[1] for g in self.layouts)  # an extra coordinate row, always 0
        dump = self.n * size
        index_, coef_, cell, base, offset, source, occupancy, real, motor_index = ([] for _ in range(9))
        rows = 0
        for i, g in enumerate(self.layouts):
            r, e, pad = g.coord_index.shape[1], g.max_entries, k - g.max_entries
            index = np.full((terms, r), i * a + a - 1, np.intp)  # padding terms: 0 x the constant 1
            index[: g.rot_index.shape[0]] = np.where(g.rot_index[:, :r] == g.rot_size - 1, i * a + a - 1,
                                                     g.rot_index[:, :r] + i * a)
            coef = np.zeros((terms, r))
            coef[: g.rot_index.shape[0]] = g.rot_coef[:, :r]
            index_.append(index)
            coef_.append(coef)
            cell.append(np.concatenate([g.entry_cell + rows, np.full((2, pad), zero_row)], 1))
            base.append(np.concatenate([g.entry_base, np.zeros(pad, np.int64)]))
            offset.append(np.concatenate([np.full(e, i * size), np.full(pad, dump)]))
            source.append(np.concatenate([g.write_sources + i * self.obs_size, np.zeros(k - g.n_writes, np.intp)]))
            occupancy.append(np.arange(k) >= g.n_writes)
            real.append(np.arange(k) < e)
            slots = np.full((self.max_motors, 3), zero_row, np.intp)  # padding: 0s
            slots[: g.n_motors, 0] = zero_row + 1 + g.motor_template[: g.n_motors, 0]  # depth group d: entry d
            slots[: g.n_motors, 1:] = (g.motor_coords + rows).T
            motor_index.append(slots)
            rows += r
        index_.append(np.full((terms, 1), a - 1, np.intp))  # the zero row: _REACH, the first segment's 0
        coef_.append(np.zeros((terms, 1)))
        coef_[-1][0] = _REACH
        self._coord_index, self._coord_coef = np.concatenate(index_, 1), np.concatenate(coef_, 1)
        self._entry_cell, self._entry_base = np.concatenate(cell, 1), np.concatenate(base)
        self._slot_offset, self._sources = np.concatenate(offset), np.concatenate(source)
        self._occupancy, self._real = np.concatenate(occupancy), np.concatenate(real)
        self._count = np.array([g.max_entries for g in self.layouts], np.int32)
        self._motor_index = np.stack(motor_index)
        self._depths = np.arange(d)
        self._entries = np.arange(self.n * k)
        self._clamp = self.layouts[0].clamp
        self._scratch = np.zeros(dump + 1, np.intp)
        self._itype = index_dtype(size)
        self._dirty = False

    def encode(self, flat_obs: np.ndarray) -> tuple[SparseGrids, np.ndarray]:
        """The compact grids (n_envs, width) and motor cells (n_envs, max_motors, 3) int64 of the slots'
        current rotations (`self.rotations`) and flat observations `flat_obs` (n_envs, obs_size)."""
        if self._dirty:
            self._build()
        flat_obs = np.asarray(flat_obs)
        if flat_obs.shape != (self.n, self.obs_size):
            raise ValueError(f"flat observations of shape {flat_obs.shape}, expected {(self.n, self.obs_size)}")
        t = rotation_coordinates(self.rotations.ravel(), self._coord_index, self._coord_coef, self._clamp)
        pos = positions(t, self._entry_cell, self._entry_base)
        value = entry_values(pos + self._slot_offset, flat_obs.ravel().take(self._sources), self._scratch,
                             self._occupancy, self._entries)
        value = np.where(self._real, value, np.float32(0.0))
        motors = np.concatenate((t, self._depths)).take(self._motor_index)
        sparse = SparseGrids(pos.astype(self._itype).reshape(self.n, -1), value.reshape(self.n, -1),
                             self._count.copy(), self.spec.shape)
        return sparse, motors

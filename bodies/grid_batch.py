"""Encode the body grids of many environments at once, straight into the compact form.

    batch = GridBatch(spec, n_envs=16, obs_size=24, width=entries_bound(bodies), max_motors=4)
    batch.set(i, env.grid_layout)                    # when env i's body changes (at reset)
    batch.rotations[i, :k] = env.grid_rotations()    # every step, for every env: k = 2 * len(angle_parts)
    sparse, motor_cells = batch.encode(flat_obs)     # SparseGrids (n_envs, width) and (n_envs, M, 3)
    sparse, motor_cells = batch.encode(flat_obs, lidar)   # with the lidar channel: (n_envs, 10, 2) hit points

What it is for: a sampler steps N environments and then needs N grids. One grid costs a fixed ~20 numpy
calls whatever the body (`BodyGrid.encode_rotations`), each far dearer than the arithmetic it does; here
the same calls run once for the whole batch, so the per-grid cost falls with N (`benchmarks/grid_speed.py`).
And the result comes out compact, as fragments ship it (`bodies.grid_sparse.SparseGrids`), so the 46 KB
dense grids are never written, zeroed or scanned for non-zeros; densify them where a model needs them
(`learner.grids.densify` on the policy's device, `bodies.grid_sparse.densify` in numpy).

How: the slots' static maps (`BodyGrid`: the coefficients that make each cell coordinate from the
rotations, the coordinates that make each entry's flat position, the flat-observation entry each write
reads) live side by side, with each slot's offsets, in one set of index arrays with a fixed room per slot;
a slot changing body rewrites its own room only. Every slot has exactly `width` entries: one per feature
write and per occupancy point of its body, then (with the lidar channel) one per lidar hit of this step,
then padding; `count` covers the body's entries and the hits. A step is the single-grid arithmetic
(`rotation_coordinates`, `positions`, `entry_values`, `lidar_positions`) over all the entries at once, and
the entries are the compact form: a grid's entries come in its body's write order, a position appears once
per writer (all with the same value), and feature values may be 0 (the canonical form, `to_sparse`, lists
each non-zero position once, ascending; both densify to the same grid). The values are those of
`BodyGrid.encode_rotations` bit for bit: the same coordinates, the same groups, summed in the same order.
"""

from __future__ import annotations

import numpy as np

from jsonwalker.bodies.grid import LIDAR_RAYS, GridSpec
from jsonwalker.bodies.grid_layout import (BodyGrid, coordinate_table, entry_values, lidar_positions, positions,
                                rotation_coordinates)
from jsonwalker.bodies.grid_sparse import SparseGrids, index_dtype


class GridBatch:
    """`n_envs` slots, each encoding one body's grid per `encode`; slots are (re)assigned with `set`.

    `obs_size` is the width of the flat observations passed to `encode` (padded, as the sampler's envs give
    them); `width` the fixed number of entries per compact grid (at least the largest `BodyGrid.max_entries`
    of the bodies; `set` refuses a body that could need more, or with `grow` widens the batch for it);
    `max_motors` the motor slots per grid.
    `rotations` is the (n_envs, A) matrix the caller fills before `encode`: slot i's first
    `2 * len(layout.angle_parts)` entries from `BodyGrid.read_rotations` (A grows when a bigger body comes;
    the last column is a constant 1).
    """

    def __init__(self, spec: GridSpec, n_envs: int, obs_size: int, width: int, max_motors: int,
                 grow: bool = False):
        self.spec, self.n, self.obs_size, self.width = spec, int(n_envs), int(obs_size), int(width)
        self.grow = grow  # a body with more entries widens the batch (instead of an error)
        self.max_motors = int(max_motors)
        self.layouts: list[BodyGrid | None] = [None] * self.n
        self.rotations = np.ones((self.n, 1))  # grows with the bodies; the last column stays 1
        self._dims = (spec.depths, 1)  # coordinate rows and terms per slot (the last `depths` rows: constants)
        self._clamp = coordinate_table(spec)[2]
        self._allocate()

    def set(self, i: int, layout: BodyGrid) -> None:
        """Slot i encodes `layout`'s body from the next `encode` on (a few slice writes; every slot is
        rewritten only when a body needs more room than any before)."""
        if layout.spec != self.spec:
            raise ValueError(f"body '{layout.body.name}' is laid out on {layout.spec}, the batch on {self.spec}")
        wider = layout.max_entries > self.width and self.grow
        if wider:
            self.width = layout.max_entries
        if layout.max_entries > self.width:
            raise ValueError(f"body '{layout.body.name}' can fill {layout.max_entries} grid entries, more than "
                             f"the batch's width {self.width}")
        if self.spec.depths - 1 > layout.constant_top:
            raise ValueError(f"{self.spec.depths} depth groups do not fit the coordinate table of {self.spec}")
        if layout.n_motors > self.max_motors:
            raise ValueError(f"body '{layout.body.name}' has {layout.n_motors} motors, the batch {self.max_motors}")
        self.layouts[i] = layout
        rows, terms = layout.coord_index.shape[1] + self.spec.depths, layout.rot_index.shape[0]
        if wider or rows > self._dims[0] or terms > self._dims[1] or layout.rot_size > self.rotations.shape[1]:
            a = max(layout.rot_size, self.rotations.shape[1])
            grown = np.zeros((self.n, a))
            grown[:, : self.rotations.shape[1] - 1] = self.rotations[:, :-1]
            grown[:, -1] = 1.0
            self.rotations = grown
            self._dims = (max(rows, self._dims[0]), max(terms, self._dims[1]))
            self._allocate()
            for k, other in enumerate(self.layouts):
                if other is not None:
                    self._fill(k, other)
        else:
            self._fill(i, layout)

    def _allocate(self) -> None:
        """Arrays of fixed room per slot: `rows` coordinate rows of `terms` terms, `width` entries, and
        `max_motors` motor slots. A slot's unused room reads a coordinate that is always 0; its padding
        entries group at one spare position past the last grid and are set to 0 (`_pad_index`)."""
        (rows, terms), n, k = self._dims, self.n, self.width
        self._dump = n * self.spec.size
        self._coord_index = np.zeros((terms, n * rows), np.intp)
        self._coord_coef = np.zeros((terms, n * rows))
        self._entry_cell = np.zeros((2, n * k), np.intp)
        self._entry_base = np.zeros(n * k, np.int64)
        self._slot_offset = np.full(n * k, self._dump, np.int64)
        self._sources = np.zeros(n * k, np.intp)
        self._occupancy = np.zeros(n * k, bool)
        self._real = np.zeros(n * k, bool)
        self._count = np.zeros(n, np.int32)
        self._lidar_start = np.zeros(n, np.intp)  # where each slot's lidar entries start (after its body's)
        self._motor_index = np.zeros((n, self.max_motors, 3), np.intp)
        self._images: dict[int, tuple[BodyGrid, tuple[np.ndarray, ...]]] = {}
        self._pad_index: np.ndarray | None = None
        self._entries = np.arange(n * k)
        self._scratch = np.zeros(self._dump + 1, np.intp)
        self._itype = index_dtype(self.spec.size)

    def _fill(self, i: int, g: BodyGrid) -> None:
        """Write slot i's room: `g`'s slot image for this batch's room, shifted by the slot's offsets."""
        rows, k, a = self._dims[0], self.width, self.rotations.shape[1]
        image = self._images.get(id(g))  # images are cleared with the room (`_allocate`)
        if image is None or image[0] is not g:
            image = self._images[id(g)] = (g, self._image(g))
        ci, cc, cell, base, real, src, occ, motors = image[1]
        c0, e0 = i * rows, i * k
        self._coord_index[:, c0: c0 + rows] = ci + i * a
        self._coord_coef[:, c0: c0 + rows] = cc
        self._entry_cell[:, e0: e0 + k] = cell + c0
        self._entry_base[e0: e0 + k] = base
        self._slot_offset[e0: e0 + k] = np.where(real, i * self.spec.size, self._dump)
        self._sources[e0: e0 + k] = src + i * self.obs_size
        self._occupancy[e0: e0 + k] = occ
        self._real[e0: e0 + k] = real
        self._count[i] = g.n_entries
        self._lidar_start[i] = e0 + g.n_entries
        self._motor_index[i] = motors + c0
        self._pad_index = None

    def _image(self, g: BodyGrid) -> tuple[np.ndarray, ...]:
        """`g`'s maps laid out in one slot's room, relative to the slot (computed once per body and room).
        The room's last `depths` coordinate rows are constants 0, 1, ...: padding entries and motor slots
        read the 0, and a motor's depth group d reads the d."""
        (rows, terms), k, a, d = self._dims, self.width, self.rotations.shape[1], self.spec.depths
        r, e, t, kf, m = g.coord_index.shape[1], g.n_entries, g.rot_index.shape[0], g.n_writes, g.n_motors
        zero = rows - d
        ci = np.full((terms, rows), a - 1, np.intp)  # unused terms and rows: 0 x the constant 1
        cc = np.zeros((terms, rows))
        cc[0, zero:] = g.constant_bias + np.arange(d)  # the table reads back 0, 1, ...
        ci[:t, :r] = np.where(g.rot_index[:, :r] == g.rot_size - 1, a - 1, g.rot_index[:, :r])
        cc[:t, :r] = g.rot_coef[:, :r]
        cell = np.full((2, k), zero, np.intp)
        cell[:, :e] = g.entry_cell
        base = np.zeros(k, np.int64)
        base[:e] = g.entry_base
        real = np.arange(k) < e
        src = np.zeros(k, np.intp)  # occupancy and padding entries read the row's entry 0 (not used)
        src[:kf] = g.write_sources
        occ = (np.arange(k) >= kf) & real
        motors = np.full((self.max_motors, 3), zero, np.intp)  # padding motor slots: 0s
        motors[:m, 0] = zero + g.motor_template[:m, 0]
        motors[:m, 1:] = g.motor_coords.T
        return ci, cc, cell, base, real, src, occ, motors

    def encode(self, flat_obs: np.ndarray, lidar: np.ndarray | None = None) -> tuple[SparseGrids, np.ndarray]:
        """The compact grids (n_envs, width) and motor cells (n_envs, max_motors, 3) int64 of the slots'
        current rotations (`self.rotations`) and flat observations `flat_obs` (n_envs, obs_size); with the
        lidar channel, `lidar` (n_envs, rays, 2) holds each env's lidar hit points as `BodyGrid.encode`
        takes them (NaN: no hit)."""
        missing = [i for i, x in enumerate(self.layouts) if x is None]
        if missing:
            raise RuntimeError(f"grid batch slots {missing} have no body")
        flat_obs = np.asarray(flat_obs)
        if flat_obs.shape != (self.n, self.obs_size):
            raise ValueError(f"flat observations of shape {flat_obs.shape}, expected {(self.n, self.obs_size)}")
        t = rotation_coordinates(self.rotations.ravel(), self._coord_index, self._coord_coef, self._clamp)
        pos = positions(t, self._entry_cell, self._entry_base)
        value = entry_values(pos + self._slot_offset, flat_obs.ravel().take(self._sources), self._scratch,
                             self._occupancy, self._entries)
        if self._pad_index is None:
            self._pad_index = np.flatnonzero(~self._real)
        value[self._pad_index] = 0.0  # padding entries
        count = self._count.copy()
        if lidar is not None and self.spec.lidar:
            lidar = np.asarray(lidar, np.float64)
            if lidar.ndim != 3 or lidar.shape[0] != self.n or lidar.shape[1] > LIDAR_RAYS:
                raise ValueError(f"lidar hit points of shape {lidar.shape}, expected ({self.n}, {LIDAR_RAYS}, 2)")
            hit, cells = lidar_positions(self.spec, lidar)
            entry = self._lidar_start[np.nonzero(hit)[0]] + (np.cumsum(hit, 1) - 1)[hit]  # hits packed per slot
            pos[entry] = cells
            value[entry] = 1.0
            count += hit.sum(1, dtype=np.int32)
        motors = t.take(self._motor_index)
        sparse = SparseGrids(pos.astype(self._itype).reshape(self.n, -1), value.reshape(self.n, -1),
                             count, self.spec.shape)
        return sparse, motors

"""Encode the body grids of many environments at once, straight into the compact form.

    batch = GridBatch(spec, n_envs=16, obs_size=24, width=entries_bound(bodies))
    batch.set(i, env.grid_layout)                    # when env i's body changes (at reset)
    batch.rotations[i, :k] = env.grid_rotations()    # every step, for every env: k = 2 * len(angle_parts)
    sparse, motor_cells = batch.encode(flat_obs)     # SparseGrids (n_envs, width) and (n_envs, M, 3)

What it is for: a sampler steps N environments and then needs N grids. Encoding them one at a time costs
a fixed ~15 numpy calls per grid, whatever the body (`BodyGrid.encode`); here the same calls run once for
the whole batch, so the per-grid cost falls with N. And the result comes out compact, as fragments ship it
(`bodies.grid_sparse.SparseGrids`, bit for bit what `to_sparse` of the dense grids gives), so the 46 KB
dense grids are never written, zeroed or scanned for non-zeros; densify them where a model needs them
(`learner.grids.densify` on the policy's device, `bodies.grid_sparse.densify` in numpy).

How: the slots' static maps (`BodyGrid`: the joint tree that gives positions from rotations, which pose
entries and coefficients make each cell coordinate,
which coordinates make each entry's flat position, which flat-observation entry each write reads) are
concatenated, with each slot's offsets, into one set of index arrays, rebuilt when a slot changes body.
A step is then the single-grid arithmetic of `BodyGrid.pose_of` and `encode` (`kinematics`,
`coordinates`, `positions`) over all the
slots' entries at once, one `group_means` over every write and occupancy entry of the batch (sorted, so
each grid's entries come out in ascending position, as `to_sparse` lists them), and one scatter into the
padded compact arrays. The means are those of `BodyGrid.encode` bit for bit: the same coordinates, the same
groups, summed in the same order.
"""

from __future__ import annotations

import numpy as np

from bodies.grid import GridSpec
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
        """Concatenate the slots' maps, each shifted by its slot's offsets."""
        missing = [i for i, x in enumerate(self.layouts) if x is None]
        if missing:
            raise RuntimeError(f"grid batch slots {missing} have no body")
        size, k, a = self.spec.size, self.width, self.rotations.shape[1]
        t = max(g.rot_index.shape[0] for g in self.layouts)
        ci, cc, ec, eb, offset, src, writes, occ, dest = ([] for _ in range(9))
        rows = entries = 0
        self._count = np.zeros(self.n, np.int32)
        motor_index = []  # into the coordinates followed by the depth groups 0, 1, ...: (depth, row, col) per slot
        for i, g in enumerate(self.layouts):
            r = g.coord_index.shape[1]  # the layout's coordinate rows (its rot maps may hold a spare column)
            index = np.full((t, r), i * a + a - 1, np.intp)  # padding terms: 0 x the constant
            index[: g.rot_index.shape[0]] = np.where(g.rot_index[:, :r] == g.rot_size - 1, i * a + a - 1,
                                                     g.rot_index[:, :r] + i * a)
            coef = np.zeros((t, r))
            coef[: g.rot_index.shape[0]] = g.rot_coef[:, :r]
            e = g.max_entries
            ci.append(index)
            cc.append(coef)
            ec.append(g.entry_cell + rows)
            eb.append(g.entry_base)
            offset.append(np.full(e, i * size))
            src.append(g.write_sources + i * self.obs_size)
            writes.append(entries + np.arange(g.n_writes))
            occ.append(np.arange(e) >= g.n_writes)
            dest.append(i * k + np.arange(e))
            self._count[i] = e
            m = g.n_motors
            slots = np.full((self.max_motors, 3), -1 - self.spec.depths, np.intp)  # padding: depth 0's entry, a 0
            slots[:m, 0] = g.motor_template[:m, 0] - 1 - self.spec.depths
            slots[:m, 1:] = (g.motor_coords + rows).T
            motor_index.append(slots)
            rows += g.coord_index.shape[1]
            entries += e
        self._coord_index, self._coord_coef = np.concatenate(ci, 1), np.concatenate(cc, 1)
        self._entry_cell, self._entry_base = np.concatenate(ec, 1), np.concatenate(eb)
        self._slot_offset, self._dest = np.concatenate(offset), np.concatenate(dest)
        self._sources, self._write_slots = np.concatenate(src), np.concatenate(writes)
        self._values = np.ones(entries)  # occupancy entries stay 1
        self._occupancy = np.concatenate(occ)
        self._motor_index = np.stack(motor_index)
        self._motor_index[self._motor_index < 0] += rows + 1 + self.spec.depths  # depth d: entry rows + d
        self._depths = np.arange(self.spec.depths)
        self._entries = np.arange(entries)
        self._clamp = self.layouts[0].clamp
        self._scratch = np.zeros(self.n * size, np.intp)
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
        values = self._values
        values[self._write_slots] = flat_obs.ravel().take(self._sources)
        value = entry_values(pos + self._slot_offset, values, self._scratch, self._occupancy, self._entries)
        index = np.zeros(self.n * self.width, index_dtype(self.spec.size))
        out = np.zeros(self.n * self.width, np.float32)
        index[self._dest] = pos
        out[self._dest] = value
        motors = np.concatenate((t, self._depths)).take(self._motor_index)
        return (SparseGrids(index.reshape(self.n, -1), out.reshape(self.n, -1), self._count.copy(), self.spec.shape),
                motors)

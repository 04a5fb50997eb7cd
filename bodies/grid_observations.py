"""The grid observation modes for a batch of environments, encoded together and kept compact.

    grid_obs = GridObservations(walkers, "grid", width=entries_bound(bodies, spec))   # envs in obs_mode "flat"
    obs = grid_obs.observe(flat)           # flat (N, D) float32: every env's flat observation this step

A sampler's N envs run in obs_mode "flat"; this builds what obs_mode "grid" or "flat+grid" would have
returned for each of them, in one `bodies.grid_batch.GridBatch` pass instead of N single encodes, and with
the body grid in its compact form ("body_grid.index", ".values", ".count": what fragments carry anyway;
`learner.observations.obs_to_torch` densifies it for the model). The grid spec is the envs' (`spec`, their
`grid_spec`: with `lidar`, the rays' hits are read from the envs too). The keys and values are those of
`JSONWalker`'s own grid observation (tests/test_grid_batch.py holds the two to the same grids bit for bit):

    "grid":      body_grid, motor_cells (N, M, 3) int64, motor_mask (N, M) int8, lidar (N, 10) float32
    "flat+grid": flat (N, D) float32, body_grid
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from jsonwalker.bodies.grid_batch import GridBatch
from jsonwalker.bodies.grid_layout import BodyGrid
from jsonwalker.bodies.grid_sparse import SparseGrids, densify
from jsonwalker.bodies.walker import LIDAR_RAYS

GRID_KEYS = ("body_grid.index", "body_grid.values", "body_grid.count")


class GridObservations:
    """The grid observations of `walkers` (JSONWalkers in obs_mode "flat"), `mode` "grid" or "flat+grid".

    `width` is the compact grids' fixed number of entries (`entries_bound` of the bodies; with `grow` a
    bigger body widens it). An env's new episode (new Box2D parts, maybe a new body) is noticed by
    `observe` itself, so callers only reset their envs.
    """

    def __init__(self, walkers: Sequence[Any], mode: str, width: int, grow: bool = False):
        if mode not in ("grid", "flat+grid"):
            raise ValueError(f"GridObservations is for obs_mode 'grid' or 'flat+grid', not {mode!r}")
        self.walkers, self.mode = list(walkers), mode
        first = self.walkers[0]
        self.obs_size, self.max_motors = first.observation_space.shape[0], first.action_space.shape[0]
        self.batch = GridBatch(first.grid_spec, len(self.walkers), self.obs_size, width, self.max_motors, grow)
        self._mask = np.zeros((len(self.walkers), self.max_motors), np.int8)
        self._lidar = np.zeros((len(self.walkers), LIDAR_RAYS), np.intp)
        self._parts: list[list[Any] | None] = [None] * len(self.walkers)  # the parts each slot reads
        self._pads: list[list[float]] = [[] for _ in self.walkers]  # each slot's rotation-row padding, then 1
        self._width = 0

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        return self.batch.spec.shape

    def _track(self, i: int) -> None:
        """Take env i's current episode: its body's layout into the batch, the parts to read."""
        w = self.walkers[i]
        layout = w.grid_layout
        self.batch.set(i, layout)
        self._parts[i] = w.grid_parts
        width = self.batch.rotations.shape[1]  # the batch's rotation rows: slot entries, padding, a 1
        if self._width != width:  # the batch grew: every slot's padding changes
            self._width = width
            self._pads = [[0.0] * (width - 1 - 2 * len(p)) + [1.0] if p is not None else [] for p in self._parts]
        else:
            self._pads[i] = [0.0] * (width - 1 - 2 * len(self._parts[i])) + [1.0]
        self._mask[i] = layout.motor_mask
        end = w.body.obs_size
        self._lidar[i] = i * self.obs_size + np.arange(end - LIDAR_RAYS, end)

    def observe(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """The grid observation of every env's current state; `flat` (N, D) their flat observations."""
        for i, w in enumerate(self.walkers):
            if w.grid_parts is not self._parts[i]:  # a new episode: new parts, maybe a new body (and room)
                self._track(i)
        rows: list[float] = []
        for parts, pad in zip(self._parts, self._pads):
            rows += BodyGrid.read_rotations(parts)
            rows += pad
        self.batch.rotations = np.array(rows).reshape(len(self._pads), -1)
        lidar = np.stack([w.lidar_points() for w in self.walkers]) if self.batch.spec.lidar else None
        sparse, motors = self.batch.encode(flat, lidar)
        out = dict(zip(GRID_KEYS, (sparse.index, sparse.values, sparse.count)))
        if self.mode == "flat+grid":
            out["flat"] = flat.copy()
        else:
            out.update(motor_cells=motors, motor_mask=self._mask.copy(), lidar=flat.take(self._lidar))
        return out

    def dense(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`observe`'s result with the body grids dense (N, C, H, W), as the envs' own obs_mode gives them."""
        out = {k: v for k, v in obs.items() if k not in GRID_KEYS}
        out["body_grid"] = densify(SparseGrids(*(obs[k] for k in GRID_KEYS), self.grid_shape))
        return out

    def observe_one(self, i: int) -> dict[str, np.ndarray]:
        """Env i's grid observation alone (dense, `JSONWalker.grid_observation`), e.g. of the final state of
        an episode before the reset that changes the slot's body."""
        return self.walkers[i].grid_observation(self.mode)

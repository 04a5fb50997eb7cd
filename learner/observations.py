"""Observations between numpy (envs, fragments) and torch (models), and the grid's compact transport.

What a model reads, by env `obs_mode` (bodies.walker):
- "flat": {"flat": D, "flat_size": ()}
- "grid": {"body_grid": C x H x W, "motor_cells": M x 3, "motor_mask": M, "lidar": 10}
  (C = 20, or 21 with `env.grid_lidar`: the lidar rays' hits as a channel of the grid too)
- "flat+grid": {"flat": D, "flat_size": (), "body_grid": C x H x W}
- "tokens": {"hull": 18, "tokens": K x 22, "token_mask": K, "motor_tokens": M, "motor_mask": M} (bodies.tokens:
  the envs run flat and the limb tokens are gathered from their flat observations; K the most tokens of the
  bodies; these travel in fragments as they are, a few KB a step)
"flat_size" (int16) is the body's own observation size: the entries past it are padding (`with_flat_size`
adds it to what the envs give; the MLPs keep the padding at exactly zero through their normaliser).

A dense body grid is 46 KB a step, nearly all zeros, so fragments carry it compactly: `compact` replaces
"body_grid" (T x N x C x H x W) by "body_grid.index", "body_grid.values" and "body_grid.count" (the
`bodies.grid_sparse.to_sparse` form, padded to a fixed width so fragments concatenate), and `obs_to_torch`
densifies it again on the learner's device, bit for bit; "motor_cells" travel as int16.
"""

from __future__ import annotations

import numpy as np
import torch

GRID = "body_grid"
_PARTS = (f"{GRID}.index", f"{GRID}.values", f"{GRID}.count")


def with_flat_size(obs: dict[str, np.ndarray], sizes: np.ndarray | int) -> dict[str, np.ndarray]:
    """`obs` with "flat_size" (the bodies' real flat entries, shaped like the batch) where it has "flat"."""
    if "flat" in obs:
        obs["flat_size"] = np.broadcast_to(np.asarray(sizes, np.int16), obs["flat"].shape[:-1]).copy()
    return obs


def compact(obs: dict[str, np.ndarray], width: int) -> dict[str, np.ndarray]:
    """The fragment form: a dense "body_grid" (..., C, H, W) becomes its sparse index/values/count arrays."""
    out = {k: (v.astype(np.int16) if k == "motor_cells" else v) for k, v in obs.items() if k != GRID}
    if GRID not in obs:
        return out
    from jsonwalker.bodies.grid_sparse import to_sparse

    sparse = to_sparse(obs[GRID], 3, width=width)
    out[_PARTS[0]], out[_PARTS[1]], out[_PARTS[2]] = sparse.index, sparse.values, sparse.count
    return out


def obs_to_torch(obs: dict[str, np.ndarray], device: torch.device | str = "cpu",
                 grid_shape: tuple[int, int, int] | None = None) -> dict[str, torch.Tensor]:
    """Tensors for a model; a compact grid is densified (its `grid_shape`, C x H x W, is needed then)."""
    out = {k: torch.as_tensor(v, device=device) for k, v in obs.items() if k not in _PARTS}
    if _PARTS[0] in obs:
        if not grid_shape or not grid_shape[0]:
            raise ValueError("densifying a compact body grid needs the grid's shape")
        from jsonwalker.bodies.grid_sparse import SparseGrids
        from jsonwalker.learner.grids import densify

        out[GRID] = densify(SparseGrids(*(obs[k] for k in _PARTS), tuple(grid_shape)), device)
    return out


def grid_model_spec(cfg, sizes):
    """ModelSpec for the grid observation modes: the config's grid (`learner.envs.grid_spec`: 24 x 24 x 20,
    or x 21 with `env.grid_lidar`) -> 23 x 23 x 2."""
    from jsonwalker.learner.envs import grid_spec
    from jsonwalker.learner.models import ModelSpec

    gs = grid_spec(cfg)
    return ModelSpec(obs_dim=sizes.obs, action_dim=sizes.action, grid_shape=gs.shape, motor_shape=gs.motor_shape,
                     occupancy_channels=gs.occupancy_channels, grid_lidar=gs.lidar)
